//! The simulator through the CLI and into the lake.

use std::process::Command;

use alldaynav_lake::{Lake, LakeOptions, Scan};
use alldaynav_schemas::{EpisodeRow, ObservationRow};

fn alldaynav(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(args)
        .env_remove("ALLDAYNAV_LAKE")
        .output()
        .unwrap()
}

fn err_line(o: &std::process::Output) -> String {
    let e = String::from_utf8_lossy(&o.stderr);
    let lines: Vec<&str> = e.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line expected:\n{e}");
    lines[0].to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn expert_episodes_are_recorded_in_the_lake() {
    let tmp = tempfile::tempdir().unwrap();
    let lake_dir = tmp.path().join("lake");
    let o = alldaynav(&[
        "--lake",
        lake_dir.to_str().unwrap(),
        "sim",
        "episodes",
        "--scene",
        "S2",
        "--episodes",
        "4",
        "--seed",
        "3",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lake = Lake::open(lake_dir.to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let episodes: Vec<EpisodeRow> = lake.read(None, &Scan::default()).await.unwrap();
    assert_eq!(episodes.len(), 4);
    assert!(episodes.iter().all(|e| e.success && e.goal_source == "viewpoint"), "{episodes:?}");
    let frames: Vec<ObservationRow> = lake.read(None, &Scan::default()).await.unwrap();
    let expected: i64 = episodes.iter().map(|e| e.length + 1).sum();
    assert_eq!(frames.len() as i64, expected, "one frame per step plus the first");
    for f in frames.iter().take(5) {
        assert_eq!(f.pose_source, "sim");
        let img = image::load_from_memory_with_format(&f.image, image::ImageFormat::Jpeg).unwrap();
        assert_eq!((img.width(), img.height()), (128, 96));
    }
    // One commit per episode and table (buffered writers), plus the run row.
    let lineage = lake.read_lineage(None).await.unwrap();
    assert_eq!(lineage.iter().filter(|l| l.table_name == "observations").count(), 4);
    // Same seed, same frames.
    let again = tmp.path().join("again");
    alldaynav(&[
        "--lake",
        again.to_str().unwrap(),
        "sim",
        "episodes",
        "--scene",
        "S2",
        "--episodes",
        "4",
        "--seed",
        "3",
    ]);
    let lake2 = Lake::open(again.to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let frames2: Vec<ObservationRow> = lake2.read(None, &Scan::default()).await.unwrap();
    assert!(frames == frames2, "recording is deterministic");
    let map = tmp.path().join("ep.png");
    let o = alldaynav(&[
        "--lake",
        lake_dir.to_str().unwrap(),
        "sim",
        "map",
        "--scene",
        "S2",
        "--episode",
        &episodes[1].episode_id,
        "--out",
        map.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = alldaynav(&[
        "--lake",
        lake_dir.to_str().unwrap(),
        "sim",
        "map",
        "--scene",
        "S2",
        "--episode",
        "nope",
        "--out",
        map.to_str().unwrap(),
    ]);
    assert!(err_line(&o).contains("episode `nope` has no observations"));
}

#[test]
fn sim_commands_and_their_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let png = tmp.path().join("f.png");
    let o = alldaynav(&[
        "sim",
        "render",
        "--scene",
        "S1",
        "--pose",
        "5,4,-90",
        "--out",
        png.to_str().unwrap(),
        "--meta",
    ]);
    if o.status.success() {
        assert!(image::open(&png).is_ok());
        assert!(String::from_utf8_lossy(&o.stdout).contains("\"room\""));
    } else {
        assert!(err_line(&o).contains("not a free position"));
    }
    let o = alldaynav(&["sim", "render", "--scene", "S1", "--out", png.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let map = tmp.path().join("m.png");
    let o = alldaynav(&["sim", "map", "--scene", "large", "--out", map.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(image::open(&map).unwrap().width() > 400);

    let o = alldaynav(&[
        "sim",
        "render",
        "--scene",
        "S1",
        "--pose",
        "100,100,0",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(err_line(&o).contains("not a free position"));
    let o = alldaynav(&["sim", "render", "--scene", "S9"]);
    assert!(err_line(&o).contains("unknown scene `S9`"));

    let bad = tmp.path().join("bad.json");
    let s1 = alldaynav_sim::scenes::BUILTIN[0].1.replacen(
        "\"category\": \"",
        "\"category\": \"hovercraft",
        1,
    );
    std::fs::write(&bad, s1).unwrap();
    let o = alldaynav(&["sim", "validate", bad.to_str().unwrap()]);
    assert!(!o.status.success());
    let e = err_line(&o);
    assert!(e.contains("objects[0]") && e.contains("unknown category"), "{e}");
    let o = alldaynav(&["sim", "validate", "S1"]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stdout).starts_with("ok: `S1`"));
}
