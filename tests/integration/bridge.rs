//! The robot bridge: the simulator driven through a loopback server over HTTP and
//! WebSocket writes a lake run the optimiser trains from and the next server acts with; bad
//! input gets 4xx answers; a silent robot does not hold up another; the Python client works.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use alldaynav_bridge::client::{BridgeClient, Link, SimRobot, drive_simulator, frame_message};
use alldaynav_bridge::{Bridge, BridgeOptions, ServeConfig};
use alldaynav_lake::{Lake, LakeOptions, Scan};
use alldaynav_schemas::{
    CheckpointRow, EpisodeRow, LineageRow, MemoryRow, ObservationRow, RunRow, TransitionRow,
};
use candle_core::Device;

const TOKEN: &str = "test-token-0123456789abcdef";

/// A server on 127.0.0.1:0 and what stops it.
struct Running {
    url: String,
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<()>,
}

impl Running {
    async fn stop(self) {
        let _ = self.stop.send(());
        self.task.await.unwrap();
    }
}

async fn start(lake_dir: &Path, config: ServeConfig) -> Running {
    let lake = Lake::create(lake_dir.to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let root = crate::repo_root();
    let policy = alldaynav_models::policy::load_policy_dir(
        &root.join(alldaynav_models::policy::SHIPPED_POLICY_DIR),
        &Device::Cpu,
    )
    .unwrap();
    let embedder = alldaynav_models::load_embedder("scene-clip", &Device::Cpu).unwrap();
    let vlm = alldaynav_models::load_vlm("builtin", &Device::Cpu).unwrap();
    let bridge = Bridge::start(BridgeOptions {
        lake,
        lake_dir: Some(lake_dir.to_path_buf()),
        embedder: Arc::from(embedder),
        vlm: Arc::from(vlm),
        policy,
        policy_version: 0,
        config,
        token: TOKEN.into(),
    })
    .await
    .unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let (stop, rx) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(async move {
        bridge
            .serve(listener, async move {
                let _ = rx.await;
            })
            .await
            .unwrap();
    });
    Running { url, stop, task }
}

fn config(max_steps: u32) -> ServeConfig {
    ServeConfig { scene: Some("S1".into()), max_steps, frame_timeout_s: 2.0, ..Default::default() }
}

async fn rows<R: alldaynav_schemas::LakeRow>(lake: &Lake, filter: &str) -> Vec<R> {
    lake.read(None, &Scan::default().filter(filter.to_string())).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn simulator_through_the_bridge_writes_a_run_the_optimiser_trains_on() {
    if !crate::have_minilm() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let server = start(dir.path(), config(12)).await;
    let client = BridgeClient::new(&server.url, TOKEN).unwrap();
    assert_eq!(client.health().await.unwrap().status, "ok");

    // Two episodes over HTTP, one over the WebSocket.
    let http = client.open("sim-http").await.unwrap();
    let mut link = Link::Http { client: client.clone(), session: http.session_id.clone() };
    let robot = |episodes, seed| SimRobot {
        scene: "S1".into(),
        episodes,
        seed,
        instructions: vec!["go to the sofa".into(), "I need to wash my hands".into()],
    };
    let mut driven = drive_simulator(&mut link, &robot(2, 1)).await.unwrap();
    let ws = client.open("sim-ws").await.unwrap();
    let mut link = Link::Ws(Box::new(client.websocket(&ws.session_id).await.unwrap()));
    driven.extend(drive_simulator(&mut link, &robot(1, 2)).await.unwrap());
    if let Link::Ws(s) = link {
        s.close().await.unwrap();
    }
    client.close(&http.session_id).await.unwrap();
    client.close(&ws.session_id).await.unwrap();
    server.stop().await;

    let lake = Lake::open(dir.path().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let f = "run_id = 'bridge'";
    let runs: Vec<RunRow> = rows(&lake, f).await;
    assert_eq!(
        (runs.len(), runs[0].kind.as_str(), runs[0].source.as_str()),
        (1, "bridge", "bridge")
    );
    let mut episodes: Vec<EpisodeRow> = rows(&lake, f).await;
    episodes.sort_by(|a, b| a.episode_id.cmp(&b.episode_id));
    let ids: Vec<_> = episodes.iter().map(|e| e.episode_id.as_str()).collect();
    assert_eq!(ids, ["bridge-ep0000", "bridge-ep0001", "bridge-ep0002"]);
    let observations: Vec<ObservationRow> = rows(&lake, f).await;
    let transitions: Vec<TransitionRow> = rows(&lake, f).await;
    for (e, d) in episodes.iter().zip(&driven) {
        assert_eq!(e.episode_id, d.episode_id);
        assert!(["memory", "gallery"].contains(&e.goal_source.as_str()), "{}", e.goal_source);
        assert_eq!(e.instruction, d.instruction);
        let frames = observations.iter().filter(|o| o.episode_id.as_deref() == Some(&e.episode_id));
        // A stop records the last frame once more, one step later.
        assert_eq!(frames.count() as u32, d.frames + u32::from(d.stopped));
        let steps: Vec<_> = transitions.iter().filter(|t| t.episode_id == e.episode_id).collect();
        assert_eq!(steps.len() as i64, e.length);
        assert_eq!(e.length as u32, d.frames - u32::from(!d.stopped));
        assert!(d.stopped || d.frames == 13, "the step cap ends an episode at frame 12");
        assert!(steps.iter().all(|t| t.similarity.is_finite() && t.goal_id == e.goal_id));
        assert!(steps.iter().all(|t| t.policy_version == 0));
        assert_eq!(steps.iter().filter(|t| t.done).count(), 1);
    }
    assert!(observations.iter().all(|o| o.pose_source == "odometry" && o.image_format == "jpeg"));
    // The memory worker offered the keyframes (S1 captions from render metadata).
    let memory: Vec<MemoryRow> = lake.read(None, &Scan::default()).await.unwrap();
    assert!(!memory.is_empty(), "the bridge's frames reached the memory");
    // Each commit names its session.
    let lineage: Vec<LineageRow> = rows(&lake, "job = 'bridge'").await;
    assert!(lineage.iter().any(|l| l.params_json.contains("sim-ws-0001")));

    // The lifelong optimiser trains on the bridge's run ...
    let cfg = dir.path().join("optimiser.json");
    std::fs::write(
        &cfg,
        r#"{"run_id": "bridge", "scene": "S1", "update_every": 10, "steps_per_update": 2,
            "max_updates_per_round": 1, "poll_seconds": 0.2,
            "cql": {"batch": 4, "history": 2, "episodes_per_group": 4, "steps_per_group": 2,
                    "critic_hidden": 32}}"#,
    )
    .unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .arg("--lake")
        .arg(dir.path())
        .args(["loop", "optimiser", "--max-rounds", "1", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(o.status.success(), "optimiser: {}", String::from_utf8_lossy(&o.stderr));
    drop(lake);
    let lake = Lake::open(dir.path().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let ckpts: Vec<CheckpointRow> =
        rows(&lake, "run_id = 'bridge-optimiser' AND kind = 'policy'").await;
    assert!(!ckpts.is_empty(), "the optimiser wrote a policy checkpoint");
    let newest = ckpts.iter().map(|c| c.version).max().unwrap();

    // ... and a server that follows it acts with its checkpoint, numbering on from the run.
    let server = start(dir.path(), ServeConfig { follow_optimiser: true, ..config(5) }).await;
    let client = BridgeClient::new(&server.url, TOKEN).unwrap();
    let s = client.open("sim-http").await.unwrap();
    let mut link = Link::Http { client: client.clone(), session: s.session_id.clone() };
    let again = drive_simulator(&mut link, &robot(1, 3)).await.unwrap();
    assert_eq!(again[0].episode_id, "bridge-ep0003");
    client.close(&s.session_id).await.unwrap();
    server.stop().await;
    let lake = Lake::open(dir.path().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let e: Vec<EpisodeRow> = rows(&lake, "episode_id = 'bridge-ep0003'").await;
    assert_eq!(e[0].policy_version, newest);
}

/// A raw request: (status, JSON body).
async fn call(
    http: &reqwest::Client,
    method: reqwest::Method,
    url: &str,
    token: Option<&str>,
    body: Option<String>,
) -> (u16, serde_json::Value) {
    let mut r = http.request(method, url);
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    if let Some(b) = body {
        r = r.header("content-type", "application/json").body(b);
    }
    let res = r.send().await.unwrap();
    let status = res.status().as_u16();
    let text = res.text().await.unwrap();
    (status, serde_json::from_str(&text).unwrap_or(serde_json::Value::Null))
}

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(w, h, image::Rgb([120, 90, 60]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_4xx_and_a_silent_robot_holds_up_no_one() {
    if !crate::have_minilm() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cfg = ServeConfig { max_frame_bytes: 64 << 10, ..config(8) };
    let server = start(dir.path(), cfg).await;
    let u = |p: &str| format!("{}{p}", server.url);
    // A connection of its own per request: the server closes one after refusing an
    // oversized body unread, and a pooled connection reused after that is a broken pipe.
    let http = reqwest::Client::builder().pool_max_idle_per_host(0).build().unwrap();
    use reqwest::Method;
    let post = Method::POST;

    // Health needs no token; everything else does.
    assert_eq!(call(&http, Method::GET, &u("/v1/health"), None, None).await.0, 200);
    let open = Some(r#"{"robot_id":"r1"}"#.to_string());
    let (s, b) = call(&http, post.clone(), &u("/v1/sessions"), None, open.clone()).await;
    assert_eq!(s, 401);
    assert!(b["error"].as_str().unwrap().contains("Bearer"));
    let wrong = Some("not-the-token-at-all!");
    assert_eq!(call(&http, post.clone(), &u("/v1/sessions"), wrong, open.clone()).await.0, 401);
    let t = Some(TOKEN);
    // Malformed JSON, unknown fields, bad ids.
    let (s, b) = call(&http, post.clone(), &u("/v1/sessions"), t, Some("{robot".into())).await;
    assert_eq!((s, b["status"].as_u64()), (400, Some(400)));
    assert!(b["error"].as_str().unwrap().contains("malformed JSON"));
    let extra = Some(r#"{"robot_id":"r1","arms":2}"#.to_string());
    assert_eq!(call(&http, post.clone(), &u("/v1/sessions"), t, extra).await.0, 400);
    let bad_id = Some(r#"{"robot_id":"r'1"}"#.to_string());
    assert_eq!(call(&http, post.clone(), &u("/v1/sessions"), t, bad_id).await.0, 400);
    assert_eq!(call(&http, Method::GET, &u("/v1/nothing"), t, None).await.0, 404);
    // Unknown sessions.
    let ins = Some(r#"{"text":"go to the sofa"}"#.to_string());
    let (s, b) =
        call(&http, post.clone(), &u("/v1/sessions/nope/instruction"), t, ins.clone()).await;
    assert_eq!(s, 404);
    assert!(b["error"].as_str().unwrap().contains("nope"));
    let (s, b) = call(&http, post.clone(), &u("/v1/sessions"), t, open.clone()).await;
    assert_eq!(s, 201);
    let a = b["session_id"].as_str().unwrap().to_string();
    let frame = |body: &alldaynav_bridge::protocol::FrameMessage| {
        Some(serde_json::to_string(body).unwrap())
    };
    let frames_url = u(&format!("/v1/sessions/{a}/frames"));
    // A frame before any instruction; an end with no episode.
    let good = frame_message(&jpeg(32, 24), 1, None, false);
    assert_eq!(call(&http, post.clone(), &frames_url, t, frame(&good)).await.0, 409);
    let end_url = u(&format!("/v1/sessions/{a}/end"));
    assert_eq!(call(&http, post.clone(), &end_url, t, Some("{}".into())).await.0, 409);
    // The server's own instructions need a memory and a round first.
    let own = Some(r#"{"text":null}"#.to_string());
    let (s, b) =
        call(&http, post.clone(), &u(&format!("/v1/sessions/{a}/instruction")), t, own).await;
    assert_eq!(s, 409, "{b}");
    // Over the WebSocket the same mistakes are `error` messages, and the socket stays open.
    let ws_session = BridgeClient::new(&server.url, TOKEN).unwrap().open("w1").await.unwrap();
    let mut ws = Link::Ws(Box::new(
        BridgeClient::new(&server.url, TOKEN)
            .unwrap()
            .websocket(&ws_session.session_id)
            .await
            .unwrap(),
    ));
    match ws.frame(good.clone()).await {
        Err(alldaynav_bridge::BridgeError::Server { status: 409, .. }) => {}
        other => panic!("a frame before an instruction over the WebSocket: {other:?}"),
    }
    assert!(ws.instruction(Some("go to the lamp")).await.is_ok());
    // Frames that are not base64, not JPEG, cut short, or too big.
    let mut m = good.clone();
    m.jpeg_b64 = "***".into();
    assert_eq!(call(&http, post.clone(), &frames_url, t, frame(&m)).await.0, 400);
    let png = {
        let mut out = std::io::Cursor::new(Vec::new());
        image::RgbImage::new(4, 4).write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    };
    let (s, b) =
        call(&http, post.clone(), &frames_url, t, frame(&frame_message(&png, 1, None, false)))
            .await;
    assert_eq!(s, 415);
    assert!(b["error"].as_str().unwrap().contains("JPEG"));
    let cut = jpeg(32, 24)[..40].to_vec();
    assert_eq!(
        call(&http, post.clone(), &frames_url, t, frame(&frame_message(&cut, 1, None, false)))
            .await
            .0,
        400
    );
    let noise: Vec<u8> =
        (0..200_000u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
    let (s, _) =
        call(&http, post.clone(), &frames_url, t, frame(&frame_message(&noise, 1, None, false)))
            .await;
    assert_eq!(s, 413, "a body over the limit");

    // Robot A begins an episode and goes silent; robot B runs a whole episode meanwhile.
    let (s, g) =
        call(&http, post.clone(), &u(&format!("/v1/sessions/{a}/instruction")), t, ins).await;
    assert_eq!(s, 200, "{g}");
    let (s, w) = call(&http, post.clone(), &frames_url, t, frame(&good)).await;
    assert_eq!((s, w["step"].as_u64()), (200, Some(0)), "{w}");
    let client = BridgeClient::new(&server.url, TOKEN).unwrap();
    let b_session = client.open("r2").await.unwrap();
    let mut link = Link::Http { client: client.clone(), session: b_session.session_id.clone() };
    let t0 = Instant::now();
    let robot = SimRobot {
        scene: "S1".into(),
        episodes: 1,
        seed: 5,
        instructions: vec!["go to the bed".into()],
    };
    let done = drive_simulator(&mut link, &robot).await.unwrap();
    assert!(done[0].frames >= 1);
    eprintln!("robot B's episode took {:?} beside a silent robot", t0.elapsed());
    // A's episode ends after the frame timeout (2 s); its next frame finds no episode.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let mut late = good.clone();
    late.t_micros = 2;
    assert_eq!(call(&http, post.clone(), &frames_url, t, frame(&late)).await.0, 409);
    // The Python client replays frames from a folder through the same server.
    python_client(&server.url, dir.path());
    let (s, _) = call(&http, Method::DELETE, &u(&format!("/v1/sessions/{a}")), t, None).await;
    assert_eq!(s, 204);
    assert_eq!(call(&http, Method::DELETE, &u(&format!("/v1/sessions/{a}")), t, None).await.0, 404);
    // A server stopped mid-episode commits that episode and stops at once.
    let (_, m) =
        call(&http, post.clone(), &u("/v1/sessions"), t, Some(r#"{"robot_id":"mid"}"#.into()))
            .await;
    let mid = m["session_id"].as_str().unwrap().to_string();
    let mid_ins = Some(r#"{"text":"go to the armchair"}"#.to_string());
    assert_eq!(
        call(&http, post.clone(), &u(&format!("/v1/sessions/{mid}/instruction")), t, mid_ins)
            .await
            .0,
        200
    );
    for k in 0..2 {
        let f = frame_message(&jpeg(32, 24), 10 + k, None, false);
        assert_eq!(
            call(&http, post.clone(), &u(&format!("/v1/sessions/{mid}/frames")), t, frame(&f))
                .await
                .0,
            200
        );
    }
    // An instruction over 2,000 bytes is refused and leaves the running episode running.
    let long = serde_json::json!({ "text": "go to the sofa ".repeat(200) }).to_string();
    let (s, b) =
        call(&http, post.clone(), &u(&format!("/v1/sessions/{mid}/instruction")), t, Some(long))
            .await;
    assert_eq!(s, 400, "{b}");
    assert!(b["error"].as_str().unwrap().contains("2,000 bytes"), "{b}");
    let f = frame_message(&jpeg(32, 24), 12, None, false);
    let (s, w) =
        call(&http, post.clone(), &u(&format!("/v1/sessions/{mid}/frames")), t, frame(&f)).await;
    assert_eq!((s, w["step"].as_u64()), (200, Some(2)), "the episode goes on: {w}");
    let t0 = Instant::now();
    server.stop().await;
    assert!(t0.elapsed() < Duration::from_secs(10), "shutdown took {:?}", t0.elapsed());

    let lake = Lake::open(dir.path().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let episodes: Vec<EpisodeRow> = rows(&lake, "run_id = 'bridge'").await;
    let silent: Vec<_> = episodes.iter().filter(|e| e.instruction == "go to the sofa").collect();
    assert_eq!(silent.len(), 1);
    assert_eq!((silent[0].outcome.as_str(), silent[0].length), ("timeout", 0));
    assert!(episodes.iter().any(|e| e.instruction == "go to the bed"));
    let cut: Vec<_> = episodes.iter().filter(|e| e.instruction == "go to the armchair").collect();
    assert_eq!((cut.len(), cut[0].outcome.as_str(), cut[0].length), (1, "interrupted", 2));
    assert!(
        episodes.iter().any(|e| e.instruction == "find the lamp"),
        "the Python client's episode"
    );
}

/// `scripts/bridge_client.py` over three JPEG files.
fn python_client(url: &str, dir: &Path) {
    let Ok(v) = std::process::Command::new("python3").arg("--version").output() else {
        assert!(!crate::required(), "python3 missing");
        eprintln!("skipped: python3 not found");
        return;
    };
    assert!(v.status.success());
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    for k in 0..3 {
        std::fs::write(frames.join(format!("f{k}.jpg")), jpeg(40 + k, 30)).unwrap();
    }
    let token = dir.join("token");
    std::fs::write(&token, TOKEN).unwrap();
    let o = std::process::Command::new("python3")
        .arg(crate::repo_root().join("scripts/bridge_client.py"))
        .args(["--url", url, "--instruction", "find the lamp", "--robot", "py"])
        .arg("--token-file")
        .arg(&token)
        .arg("--frames-dir")
        .arg(&frames)
        .output()
        .unwrap();
    assert!(o.status.success(), "python client: {}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(out.lines().filter(|l| l.starts_with("{\"waypoints\"")).count(), 3, "{out}");
    assert!(out.contains("\"ended\""), "the recording ended mid-episode: {out}");
}
