//! MCAP ingest and export: our own recordings in every layout round-trip through the lake,
//! real rosbag2 files are read and refused clearly, and damaged input never half-commits.

use std::path::Path;
use std::process::Command;

use alldaynav_lake::{Lake, LakeOptions, Scan};
use alldaynav_schemas::{ObservationRow, TransitionRow};

fn alldaynav(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_alldaynav")).args(args).output().unwrap()
}

fn ok(o: &std::process::Output) -> String {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).to_string()
}

fn err(o: &std::process::Output) -> String {
    assert!(!o.status.success(), "expected a failure: {}", String::from_utf8_lossy(&o.stdout));
    String::from_utf8_lossy(&o.stderr).to_string()
}

async fn frames(lake: &str, run: &str) -> Vec<ObservationRow> {
    let lake = Lake::open(lake, LakeOptions::default()).await.unwrap();
    let mut rows: Vec<ObservationRow> =
        lake.read(None, &Scan::default().filter(format!("run_id = '{run}'"))).await.unwrap();
    rows.sort_by_key(|r| (r.t.0, r.obs_id.clone()));
    rows
}

async fn transitions(lake: &str, run: &str) -> Vec<TransitionRow> {
    let lake = Lake::open(lake, LakeOptions::default()).await.unwrap();
    let mut rows: Vec<TransitionRow> =
        lake.read(None, &Scan::default().filter(format!("run_id = '{run}'"))).await.unwrap();
    rows.sort_by(|a, b| a.transition_id.cmp(&b.transition_id));
    rows
}

/// What a transition says, with NaN similarity made comparable.
fn transition_key(t: &TransitionRow) -> String {
    format!(
        "{} {} {} {} {:?} {} {} {} {} {}",
        t.transition_id,
        t.episode_id,
        t.obs_id,
        t.next_obs_id,
        t.action.0,
        t.done,
        t.collision,
        t.reward,
        t.reward_collision,
        t.similarity.is_nan()
    )
}

/// The action an ingest must derive for each frame of `frames` (a simulator run, in time
/// order) from its `/cmd_vel`: waypoint k is the first waypoint of the source transition
/// of the latest frame at or before `t + 0.2 k s` (zero for a frame without one), unless
/// that frame is more than 0.5 s older.
fn expected_actions(frames: &[ObservationRow], source: &[TransitionRow]) -> Vec<[f32; 24]> {
    let first: std::collections::BTreeMap<&str, [f32; 3]> = source
        .iter()
        .map(|t| (t.obs_id.as_str(), [t.action.0[0], t.action.0[1], t.action.0[2]]))
        .collect();
    frames
        .iter()
        .map(|f| {
            let mut a = [0.0f32; 24];
            for k in 0..8 {
                let at = f.t.0 + 200_000 * k as i64;
                let j = frames.partition_point(|g| g.t.0 <= at);
                let g = &frames[j - 1];
                if at - g.t.0 <= 500_000
                    && let Some(w) = first.get(g.obs_id.as_str())
                {
                    a[3 * k..3 * k + 3].copy_from_slice(w);
                }
            }
            a
        })
        .collect()
}

async fn lake_version(lake: &str) -> u64 {
    Lake::open(lake, LakeOptions::default()).await.unwrap().snapshot().await.unwrap().lake_version
}

fn fixture(name: &str) -> String {
    crate::repo_root().join("data_samples/mcap/fixtures").join(name).display().to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn simulator_runs_round_trip_through_mcap() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    let s = src.to_str().unwrap();
    crate::sim_expert_episodes(s, "S1", 2, 3);
    let original = frames(s, "sim-expert").await;
    assert!(original.len() > 20);
    let source_transitions = transitions(s, "sim-expert").await;
    assert_eq!(source_transitions.len(), original.len() - 2, "a transition per step");
    let want_actions = expected_actions(&original, &source_transitions);
    assert_eq!(
        alldaynav_ingest::commands::MAX_STEP_M as f32,
        alldaynav_sim::env::MAX_STEP_M,
        "the ingest's action scale is the simulator's"
    );
    assert_eq!(alldaynav_ingest::commands::MAX_TURN_RAD as f32, alldaynav_sim::env::MAX_TURN_RAD);

    let cases: &[(&str, &[&str])] = &[
        ("ros2-zstd", &["--ros2"]),
        ("ros2-lz4", &["--ros2", "--layout", "lz4"]),
        ("ros2-unchunked", &["--ros2", "--layout", "unchunked"]),
        ("ros2-summaryless", &["--ros2", "--layout", "summaryless"]),
        ("foxglove-uncompressed", &["--layout", "uncompressed"]),
        ("ros2-split", &["--ros2", "--split-every", "10"]),
    ];
    for (name, extra) in cases {
        let dir = tmp.path().join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join(format!("{name}.mcap"));
        let mut args = vec![
            "--lake",
            s,
            "export",
            "mcap",
            "--run",
            "sim-expert",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        ok(&alldaynav(&args));
        let input = if name.ends_with("split") {
            assert!(std::fs::read_dir(&dir).unwrap().count() >= 3, "split into several files");
            dir.display().to_string()
        } else {
            out.display().to_string()
        };
        let dst = tmp.path().join(format!("lake-{name}"));
        let d = dst.to_str().unwrap();
        let said = ok(&alldaynav(&["--lake", d, "ingest", &input, "--run", "robot"]));
        assert!(said.contains(&format!("{} frames", original.len())), "{name}: {said}");
        let got = frames(d, "robot").await;
        assert_eq!(got.len(), original.len(), "{name}");
        for (a, b) in original.iter().zip(&got) {
            assert_eq!(a.image, b.image, "{name}: JPEG bytes kept as recorded");
            assert_eq!(a.t, b.t, "{name}");
            assert_eq!((b.width, b.height, b.image_format.as_str()), (a.width, a.height, "jpeg"));
            for (p, q) in [(a.pose_x, b.pose_x), (a.pose_y, b.pose_y), (a.pose_yaw, b.pose_yaw)] {
                assert!((p.unwrap() - q.unwrap()).abs() < 1e-5, "{name}: {p:?} vs {q:?}");
            }
            assert_eq!(b.collision, a.collision && name.starts_with("ros2"), "{name}");
            let expected = if name.starts_with("ros2") { "odometry" } else { "pose_stamped" };
            assert_eq!(b.pose_source, expected);
        }
        // ROS 2 logs carry /cmd_vel: one transition per pair of consecutive frames whose
        // action is the commands that followed (Foxglove has no command schema).
        let trs = transitions(d, "robot").await;
        if !name.starts_with("ros2") {
            assert!(trs.is_empty(), "{name}");
            continue;
        }
        assert!(said.contains(&format!("{} transitions", got.len() - 1)), "{name}: {said}");
        assert_eq!(trs.len(), got.len() - 1, "{name}");
        for (i, t) in trs.iter().enumerate() {
            assert_eq!((&t.obs_id, &t.next_obs_id), (&got[i].obs_id, &got[i + 1].obs_id));
            for (x, y) in t.action.0.iter().zip(&want_actions[i]) {
                assert!(
                    (x - y).abs() < 1e-5,
                    "{name}: transition {i}: {:?} vs {:?}",
                    t.action.0,
                    want_actions[i]
                );
            }
            assert_eq!(t.done, i + 2 == got.len());
            assert_eq!(t.collision, got[i + 1].collision);
            let r = -0.01 + if t.collision { -0.1 } else { 0.0 };
            assert!((t.reward - r).abs() < 1e-6 && t.similarity.is_nan() && t.goal_id.is_empty());
        }
    }

    // An ingested simulator log (its scene named in the recording's metadata) builds a
    // captioned memory with the built-in VLM.
    let d = tmp.path().join("lake-ros2-zstd");
    let said =
        ok(&alldaynav(&["--lake", d.to_str().unwrap(), "memory", "build", "--run", "robot"]));
    assert!(said.contains("memory holds") && !said.contains("memory holds 0 "), "{said}");
    // The same name twice is refused, and nothing is written.
    let before = lake_version(d.to_str().unwrap()).await;
    let input = tmp.path().join("ros2-zstd/ros2-zstd.mcap");
    let e = err(&alldaynav(&[
        "--lake",
        d.to_str().unwrap(),
        "ingest",
        input.to_str().unwrap(),
        "--run",
        "robot",
    ]));
    assert!(e.contains("already in the lake"), "{e}");
    assert_eq!(lake_version(d.to_str().unwrap()).await, before);

    // Damaged copies: cut off, a flipped byte in a chunk. Each is refused naming the file and
    // the fix, nothing is written; --allow-truncated keeps the frames before the fault.
    let bytes = std::fs::read(&input).unwrap();
    let cut = tmp.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let mut flipped = bytes.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 0xff;
    let flip = tmp.path().join("flipped.mcap");
    std::fs::write(&flip, &flipped).unwrap();
    let junk = tmp.path().join("junk.mcap");
    std::fs::write(&junk, b"not an mcap at all").unwrap();
    let lake_e = tmp.path().join("lake-errors");
    let le = lake_e.to_str().unwrap();
    for (f, want) in
        [(&cut, "--allow-truncated"), (&flip, "flipped.mcap"), (&junk, "not an MCAP file")]
    {
        let e = err(&alldaynav(&["--lake", le, "ingest", f.to_str().unwrap()]));
        assert!(e.contains(want), "{}: {e}", f.display());
        assert!(!e.contains("panicked"), "{e}");
    }
    assert!(frames(le, "cut").await.is_empty());
    let said =
        ok(&alldaynav(&["--lake", le, "ingest", cut.to_str().unwrap(), "--allow-truncated"]));
    assert!(said.contains("warning: ") && said.contains("unreadable after"), "{said}");
    let kept = frames(le, "cut").await.len();
    assert!(kept > 0 && kept < original.len(), "{kept}");
}

/// Writes an MCAP of hand-made messages: raw images in three encodings (one corrupt), a
/// Foxglove JSON pose topic, and no laser.
fn write_raw_mcap(path: &Path) {
    use alldaynav_ingest::ros;
    let f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new().create(f).unwrap();
    let none = Default::default();
    let s = w.add_schema("sensor_msgs/msg/Image", "ros2msg", b"").unwrap();
    let img = w.add_channel(s, "/cam", "cdr", &none).unwrap();
    let s = w.add_schema("foxglove.PoseInFrame", "jsonschema", b"{}").unwrap();
    let pose = w.add_channel(s, "/pose", "json", &none).unwrap();
    let s = w.add_schema("std_msgs/msg/String", "ros2msg", b"string data").unwrap();
    let other = w.add_channel(s, "/chatter", "cdr", &none).unwrap();
    let mut seq = 0;
    let mut put = |w: &mut mcap::Writer<_>, ch: u16, t: u64, data: &[u8]| {
        seq += 1;
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ch,
                sequence: seq,
                log_time: t,
                publish_time: t,
            },
            data,
        )
        .unwrap();
    };
    for (i, enc) in ["rgb8", "bgr8", "mono8", "rgb8"].iter().enumerate() {
        let t = 1_000_000_000 + i as u64 * 200_000_000;
        let ch = if *enc == "mono8" { 1 } else { 3 };
        let mut data = vec![0u8; 4 * 3 * ch];
        data[0] = 200; // first byte: red in rgb8, blue in bgr8
        if i == 3 {
            data.truncate(5); // corrupt: too short for its size
        }
        let m = ros::Image {
            header: ros::Header { stamp_ns: t as i64, frame_id: "cam".into() },
            height: 3,
            width: 4,
            encoding: enc.to_string(),
            is_bigendian: 0,
            step: (4 * ch) as u32,
            data,
        };
        put(&mut w, img, t, &m.encode());
    }
    for k in 0..3u64 {
        let t = 900_000_000 + k * 400_000_000;
        let j = format!(
            r#"{{"timestamp":{{"sec":{},"nsec":{}}},"frame_id":"map","pose":{{"position":{{"x":{},"y":0,"z":0}},"orientation":{{"x":0,"y":0,"z":0,"w":1}}}}}}"#,
            t / 1_000_000_000,
            t % 1_000_000_000,
            k as f64
        );
        put(&mut w, pose, t, j.as_bytes());
    }
    put(&mut w, other, 5, &[0, 1, 0, 0, 3, 0, 0, 0, b'h', b'i', 0]);
    w.finish().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn raw_images_json_poses_and_bad_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let f = tmp.path().join("raw.mcap");
    write_raw_mcap(&f);
    let lake = tmp.path().join("lake");
    let l = lake.to_str().unwrap();
    let said = ok(&alldaynav(&["--lake", l, "ingest", f.to_str().unwrap()]));
    assert!(said.contains("3 frames from /cam"), "{said}");
    assert!(said.contains("/cam: 1 of 4 messages skipped"), "{said}");
    let rows = frames(l, "raw").await;
    assert_eq!(rows.len(), 3);
    let px =
        |r: &ObservationRow| image::load_from_memory(&r.image).unwrap().to_rgb8().get_pixel(0, 0).0;
    assert_eq!(px(&rows[0]), [200, 0, 0], "rgb8");
    assert_eq!(px(&rows[1]), [0, 0, 200], "bgr8 reordered");
    assert_eq!(px(&rows[2]), [200, 200, 200], "mono8");
    assert!(rows.iter().all(|r| r.image_format == "png" && r.width == 4 && r.height == 3));
    // Frames at 1.0 s and 1.4 s: poses sampled at 0.9, 1.3, 1.7 s are 0.4 s apart.
    assert_eq!(rows[0].pose_source, "interpolated");
    assert!((rows[0].pose_x.unwrap() - 0.25).abs() < 1e-5, "{:?}", rows[0].pose_x);
    assert!((rows[2].pose_x.unwrap() - 1.25).abs() < 1e-5, "{:?}", rows[2].pose_x);

    // Named topics that are not there, or not images, are clear errors.
    let e = err(&alldaynav(&[
        "--lake",
        l,
        "ingest",
        f.to_str().unwrap(),
        "--run",
        "x",
        "--image-topic",
        "/nope",
    ]));
    assert!(e.contains("no topic `/nope`") && e.contains("/cam"), "{e}");
    let e = err(&alldaynav(&[
        "--lake",
        l,
        "ingest",
        f.to_str().unwrap(),
        "--run",
        "x",
        "--image-topic",
        "/chatter",
    ]));
    assert!(e.contains("std_msgs/msg/String"), "{e}");
}

/// Real rosbag2 recordings: read, and refused for lack of a camera, naming what they hold.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_rosbag2_files_without_cameras_are_refused_clearly() {
    let tmp = tempfile::tempdir().unwrap();
    let l = tmp.path().join("lake");
    let before = {
        Lake::create(l.to_str().unwrap(), LakeOptions::default()).await.unwrap();
        lake_version(l.to_str().unwrap()).await
    };
    for (file, topic) in [
        ("talker.mcap", "/topic (std_msgs/msg/String, 10 messages)"),
        ("cdr_test_0.mcap", "/test_topic (test_msgs/msg/BasicTypes"),
    ] {
        let e = err(&alldaynav(&["--lake", l.to_str().unwrap(), "ingest", &fixture(file)]));
        assert!(e.contains("no camera image topic") && e.contains(topic), "{e}");
    }
    assert_eq!(lake_version(l.to_str().unwrap()).await, before, "nothing written");
}

/// A Foxglove camera in flatbuffer encoding is refused as such, not as a missing camera.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flatbuffer_camera_is_refused_by_its_encoding() {
    let tmp = tempfile::tempdir().unwrap();
    let f = tmp.path().join("flatbuffer.mcap");
    {
        let out = std::io::BufWriter::new(std::fs::File::create(&f).unwrap());
        let mut w = mcap::WriteOptions::new().create(out).unwrap();
        let s = w.add_schema("foxglove.CompressedImage", "flatbuffer", b"\0").unwrap();
        let ch = w.add_channel(s, "/camera/front", "flatbuffer", &Default::default()).unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: 1,
            log_time: 1,
            publish_time: 1,
        };
        w.write_to_known_channel(&header, &[0u8; 16]).unwrap();
        w.finish().unwrap();
    }
    let l = tmp.path().join("lake");
    let e = err(&alldaynav(&["--lake", l.to_str().unwrap(), "ingest", f.to_str().unwrap()]));
    assert!(
        e.contains("/camera/front (foxglove.CompressedImage in flatbuffer encoding)")
            && e.contains("does not read")
            && !e.contains("no camera image topic"),
        "{e}"
    );
}

/// The committed ROS 2 sample is what the project's writer makes today, and ingests.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn committed_sample_mcap_is_current() {
    let tmp = tempfile::tempdir().unwrap();
    let l = tmp.path().join("lake");
    let l = l.to_str().unwrap();
    crate::sim_expert_episodes(l, "S1", 3, 3);
    let out = tmp.path().join("fresh.mcap");
    ok(&alldaynav(&[
        "--lake",
        l,
        "export",
        "mcap",
        "--run",
        "sim-expert",
        "--ros2",
        "--out",
        out.to_str().unwrap(),
    ]));
    let committed = crate::repo_root().join("data_samples/mcap/sim-s1-ros2.mcap");
    assert!(
        std::fs::read(&out).unwrap() == std::fs::read(&committed).unwrap(),
        "data_samples/mcap/sim-s1-ros2.mcap is stale: run scripts/make-sample-mcap.sh"
    );
    let said =
        ok(&alldaynav(&["--lake", l, "ingest", committed.to_str().unwrap(), "--run", "robot"]));
    assert!(said.contains("89 frames") && said.contains("89 exact"), "{said}");
}

/// `--follow` on a recording that grows while it is read ends with the same frames as an
/// ingest of the finished file.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn follow_ingests_a_growing_recording() {
    let tmp = tempfile::tempdir().unwrap();
    // Unchunked, as a recorder that writes records straight out: each quarter of the file
    // brings new messages (the committed sample is a single chunk).
    let src = tmp.path().join("src");
    crate::sim_expert_episodes(src.to_str().unwrap(), "S1", 3, 3);
    let sample = tmp.path().join("live.mcap");
    let export = ["export", "mcap", "--run", "sim-expert", "--ros2", "--layout", "unchunked"];
    ok(&alldaynav(
        &[&["--lake", src.to_str().unwrap()][..], &export, &["--out", sample.to_str().unwrap()]]
            .concat(),
    ));
    let bytes = std::fs::read(&sample).unwrap();
    let growing = tmp.path().join("growing.mcap");
    std::fs::write(&growing, &bytes[..bytes.len() / 4]).unwrap();
    let l = tmp.path().join("lake");
    let child = Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(["--lake", l.to_str().unwrap(), "ingest", growing.to_str().unwrap()])
        .args(["--run", "live", "--follow", "--poll-ms", "100", "--idle-exit", "20"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Appended as a recorder does (never truncated and rewritten).
    for part in [2, 3, 4] {
        tokio::time::sleep(std::time::Duration::from_millis(700)).await;
        let mut f = std::fs::OpenOptions::new().append(true).open(&growing).unwrap();
        std::io::Write::write_all(
            &mut f,
            &bytes[bytes.len() * (part - 1) / 4..bytes.len() * part / 4],
        )
        .unwrap();
    }
    let out = child.wait_with_output().unwrap();
    let said = ok(&out);
    assert!(said.contains("89 frames"), "{said}");
    let lake = Lake::open(l.to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let lineage = lake.read_lineage(None).await.unwrap();
    let commits =
        lineage.iter().filter(|r| r.job == "ingest" && r.table_name == "observations").count();
    assert!(commits >= 2, "frames committed as they came ({commits} commits)");
    let tr_commits =
        lineage.iter().filter(|r| r.job == "ingest" && r.table_name == "transitions").count();
    assert!(tr_commits >= 2, "transitions committed as they came ({tr_commits} commits)");
    let live = frames(l.to_str().unwrap(), "live").await;
    let live_tr: Vec<String> =
        transitions(l.to_str().unwrap(), "live").await.iter().map(transition_key).collect();
    let l2 = tmp.path().join("lake2");
    ok(&alldaynav(&[
        "--lake",
        l2.to_str().unwrap(),
        "ingest",
        sample.to_str().unwrap(),
        "--run",
        "live",
    ]));
    let whole = frames(l2.to_str().unwrap(), "live").await;
    assert_eq!(live, whole);
    let whole_tr: Vec<String> =
        transitions(l2.to_str().unwrap(), "live").await.iter().map(transition_key).collect();
    assert_eq!(live_tr.len(), 88);
    assert_eq!(live_tr, whole_tr);
}

/// `export lerobot`: the LeRobot v3.0 layout, read back by pyarrow, by pandas as lerobot's
/// loader reads the tasks, and by lerobot itself where ALLDAYNAV_LEROBOT_PYTHON names it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lerobot_export_reads_back_in_pyarrow_and_as_lerobot_loads_tasks() {
    let tmp = tempfile::tempdir().unwrap();
    let l = tmp.path().join("lake");
    let l = l.to_str().unwrap();
    crate::sim_expert_episodes(l, "S1", 3, 3);
    let out = tmp.path().join("lerobot");
    let export =
        ["--lake", l, "export", "lerobot", "--run", "sim-expert", "--out", out.to_str().unwrap()];
    let said = ok(&alldaynav(&export));
    assert!(said.contains("3 episodes, 89 frames"), "{said}");
    // The same export again: refused, the folder is not overwritten.
    let e = err(&alldaynav(&export));
    assert!(e.contains("already holds"), "{e}");
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["total_frames"], 89);
    assert_eq!(info["features"]["observation.image"]["shape"], serde_json::json!([96, 128, 3]));
    let check = r#"
import sys, pyarrow.parquet as pq
root = sys.argv[1]
d = pq.read_table(f"{root}/data/chunk-000/file-000.parquet")
assert d.num_rows == 89, d.num_rows
cols = set(d.column_names)
for c in ["observation.image", "observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"]:
    assert c in cols, c
img = d.column("observation.image")[0].as_py()
assert img["bytes"][:2] == b"\xff\xd8", "a JPEG"
assert len(d.column("observation.state")[0].as_py()) == 3
e = pq.read_table(f"{root}/meta/episodes/chunk-000/file-000.parquet").to_pylist()
assert [r["length"] for r in e] == [r["dataset_to_index"] - r["dataset_from_index"] for r in e]
assert e[0]["dataset_from_index"] == 0 and e[-1]["dataset_to_index"] == 89
t = pq.read_table(f"{root}/meta/tasks.parquet").to_pylist()
assert len(t) >= 1 and all(r["task"] for r in t)
# LeRobot's loader reads a frame's task text from the tasks table's pandas index:
# `meta.tasks.iloc[task_index].name`.
import pandas as pd
tasks = pd.read_parquet(f"{root}/meta/tasks.parquet")
assert tasks.index.name == "task", tasks.index.name
for frame in range(0, d.num_rows, 7):
    task_index = d.column("task_index")[frame].as_py()
    episode = d.column("episode_index")[frame].as_py()
    text = tasks.iloc[task_index].name
    assert isinstance(text, str) and text in e[episode]["tasks"], (text, e[episode]["tasks"])
    assert int(tasks.loc[text, "task_index"]) == task_index
print("ok", d.num_rows, len(e), len(t))
"#;
    let o = Command::new("python3").args(["-c", check, out.to_str().unwrap()]).output();
    match o {
        Ok(o) if o.status.success() => {
            assert!(String::from_utf8_lossy(&o.stdout).starts_with("ok 89 3"));
        }
        Ok(o)
            if !crate::required()
                && String::from_utf8_lossy(&o.stderr).contains("No module named") =>
        {
            eprintln!("skipped: pyarrow or pandas missing (scripts/setup.sh installs them)");
        }
        Ok(o) => panic!("pyarrow check failed: {}", String::from_utf8_lossy(&o.stderr)),
        Err(e) => assert!(!crate::required(), "python3: {e}"),
    }
    // lerobot's own LeRobotDataset, where a Python with the `lerobot` package is named (it
    // brings torch and about 8 GB, so set-up does not install it).
    match std::env::var_os("ALLDAYNAV_LEROBOT_PYTHON") {
        Some(python) => {
            let script = crate::repo_root().join("scripts/check_lerobot.py");
            let o = Command::new(python).arg(script).arg(&out).args(["89", "3"]).output().unwrap();
            assert!(o.status.success(), "lerobot: {}", String::from_utf8_lossy(&o.stderr));
            assert!(String::from_utf8_lossy(&o.stdout).starts_with("ok 89 3"));
        }
        None => eprintln!("lerobot's own loader skipped: set ALLDAYNAV_LEROBOT_PYTHON"),
    }
}

/// Issue 49: concurrent ingests of one run name once all committed (three `runs` rows and
/// every frame three times). One takes the run's lease; the others are refused naming it,
/// and the lake holds the run once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_ingests_of_one_run_commit_it_once() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("lake");
    let l = lake.to_str().unwrap();
    ok(&alldaynav(&["--lake", l, "lake", "init"]));
    let mcap = crate::repo_root().join("data_samples/mcap/sim-s1-ros2.mcap");
    let children: Vec<std::process::Child> = (0..4)
        .map(|_| {
            Command::new(env!("CARGO_BIN_EXE_alldaynav"))
                .args(["--lake", l, "ingest", mcap.to_str().unwrap(), "--run", "same"])
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let outs: Vec<std::process::Output> =
        children.into_iter().map(|c| c.wait_with_output().unwrap()).collect();
    let committed = outs.iter().filter(|o| o.status.success()).count();
    assert_eq!(committed, 1, "exactly one ingest commits the run");
    for o in outs.iter().filter(|o| !o.status.success()) {
        let e = String::from_utf8_lossy(&o.stderr);
        // Refused by the lease while the winner writes, or by the run check after it.
        assert!(
            e.contains("is being written by another process") || e.contains("already in the lake"),
            "{e}"
        );
    }
    let rows = frames(l, "same").await;
    let distinct: std::collections::BTreeSet<&str> =
        rows.iter().map(|r| r.obs_id.as_str()).collect();
    assert_eq!(rows.len(), distinct.len(), "every frame once");
    let runs = alldaynav(&["--lake", l, "sql", "--format", "csv", "SELECT count(*) FROM runs"]);
    assert_eq!(ok(&runs).lines().nth(1), Some("1"));
}

/// Issue 47: a ROS 2 export to a folder is a rosbag2 bag (`metadata.yaml` beside the MCAP
/// files, QoS in every channel's metadata) that the third-party `rosbags` reader opens: its
/// `AnyReader` finds every topic with its type and count, and reads every message's
/// timestamp back as the frame's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ros2_export_folder_opens_in_rosbags() {
    let tmp = tempfile::tempdir().unwrap();
    let l = tmp.path().join("lake");
    let l = l.to_str().unwrap();
    crate::sim_expert_episodes(l, "S1", 2, 5);
    let original = frames(l, "sim-expert").await;
    let bag = tmp.path().join("sim_bag");
    let b = bag.to_str().unwrap();
    let export = ["--lake", l, "export", "mcap", "--run", "sim-expert", "--ros2", "--out", b];
    ok(&alldaynav(&[&export[..], &["--split-every", "25"]].concat()));
    assert!(bag.join("metadata.yaml").is_file() && bag.join("sim_bag_0.mcap").is_file());
    // The same folder again: refused, nothing mixed into it.
    assert!(err(&alldaynav(&export)).contains("already holds"));
    let check = r#"
import json, sys
from pathlib import Path
from rosbags.highlevel import AnyReader
with AnyReader([Path(sys.argv[1])]) as reader:
    topics = {c.topic: [c.msgtype, 0] for c in reader.connections}
    counts = {c.topic: c.msgcount for c in reader.connections}
    qos = all(c.ext.offered_qos_profiles for c in reader.connections)
    stamps = []
    for conn, t, raw in reader.messages():
        topics[conn.topic][1] += 1
        if conn.topic == "/camera/image/compressed":
            msg = reader.deserialize(raw, conn.msgtype)
            stamps.append((t, msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, msg.format))
    print(json.dumps({"topics": topics, "counts": counts, "qos": qos, "stamps": stamps,
                      "start": reader.start_time, "end": reader.end_time}))
"#;
    let o = Command::new("python3").args(["-c", check, b]).output().unwrap();
    if !o.status.success() {
        let e = String::from_utf8_lossy(&o.stderr);
        if !crate::required() && e.contains("No module named") {
            eprintln!("skipped: rosbags missing (scripts/setup.sh installs it)");
            return;
        }
        panic!("rosbags could not read the bag: {e}");
    }
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let n = original.len() as u64;
    let topics = &r["topics"];
    for (topic, ty) in [
        ("/camera/image/compressed", "sensor_msgs/msg/CompressedImage"),
        ("/odom", "nav_msgs/msg/Odometry"),
        ("/scan", "sensor_msgs/msg/LaserScan"),
        ("/cmd_vel", "geometry_msgs/msg/Twist"),
    ] {
        assert_eq!(topics[topic][0], ty, "{r}");
        assert_eq!(topics[topic][1].as_u64(), Some(n), "{topic}: every message read");
        assert_eq!(r["counts"][topic].as_u64(), Some(n), "{topic}: metadata.yaml's count");
    }
    assert_eq!(r["qos"], true, "offered_qos_profiles on every channel");
    let stamps = r["stamps"].as_array().unwrap();
    for (s, f) in stamps.iter().zip(&original) {
        let t_ns = f.t.0 as u64 * 1000;
        assert_eq!(s[0].as_u64(), Some(t_ns), "log time");
        assert_eq!(s[1].as_u64(), Some(t_ns), "header stamp");
        assert_eq!(s[2], "jpeg");
    }
    assert_eq!(r["start"].as_u64(), Some(original[0].t.0 as u64 * 1000));
}
