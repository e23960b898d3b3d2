//! `alldaynav serve` (the robot bridge), `alldaynav bridge drive|replay` (robot-side
//! clients) and `alldaynav bench bridge` (the loopback load test).
#![allow(clippy::print_stdout)] // commands print their results; logs go to stderr via tracing

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use alldaynav_bridge::client::{BridgeClient, Link, RecordedFrame, SimRobot};
use alldaynav_bridge::load::{LoadConfig, LoadReport, run_load};
use alldaynav_bridge::{Bridge, BridgeOptions, ServeConfig};
use alldaynav_lake::{Lake, LakeOptions, Scan};
use alldaynav_schemas::ObservationRow;
use anyhow::{Context, Result, bail};
use candle_core::Device;
use clap::{Args, Subcommand};

/// The environment variable that holds the bearer token when no file is given.
const TOKEN_ENV: &str = "ALLDAYNAV_BRIDGE_TOKEN";

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Listen address. Loopback by default; another address serves that network (put TLS in
    /// front of it: the token travels in every request).
    #[arg(long, default_value = "127.0.0.1:8765")]
    pub bind: String,
    /// The acting policy: a policy folder or a checkpoint id of the lake (default: the
    /// shipped pretrained policy).
    #[arg(long)]
    pub checkpoint: Option<String>,
    /// A ServeConfig JSON file (limits, timeouts, memory, goal and reward settings).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The lake run to write to (overrides the config's run_id).
    #[arg(long)]
    pub run: Option<String>,
    /// The robot is the built-in simulator of this scene (the built-in VLM captions from its
    /// render metadata). Leave unset for a real robot and serve with an image VLM.
    #[arg(long)]
    pub scene: Option<String>,
    /// Take up the newest checkpoint of `<run>-optimiser` before each episode.
    #[arg(long)]
    pub follow_optimiser: bool,
    /// A file holding the bearer token (else the ALLDAYNAV_BRIDGE_TOKEN variable). There is
    /// no default token.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    #[arg(long, default_value = "scene-clip")]
    pub embedder: String,
    #[arg(long, default_value = "builtin")]
    pub vlm: String,
    /// Write the address listened on to this file once the server is up (with --bind
    /// 127.0.0.1:0, the port the system chose).
    #[arg(long)]
    pub addr_file: Option<PathBuf>,
}

/// Where a client finds its server.
#[derive(Debug, Args)]
pub struct ClientArgs {
    #[arg(long, default_value = "http://127.0.0.1:8765")]
    pub url: String,
    /// A file holding the bearer token (else ALLDAYNAV_BRIDGE_TOKEN).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Use the session's WebSocket instead of one HTTP request per message.
    #[arg(long)]
    pub ws: bool,
    #[arg(long, default_value = "robot-1")]
    pub robot: String,
}

#[derive(Debug, Subcommand)]
pub enum BridgeCommand {
    /// Drive the built-in simulator through a bridge server, as a robot would: frames up,
    /// waypoints down, executed in the simulator.
    ///
    /// Example: alldaynav bridge drive --scene S1 --episodes 3 --instruction "go to the sofa"
    Drive {
        #[command(flatten)]
        client: ClientArgs,
        #[arg(long, default_value = "S1")]
        scene: String,
        #[arg(long, default_value_t = 3)]
        episodes: u32,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Instructions, cycled over the episodes (none: the server's own).
        #[arg(long)]
        instruction: Vec<String>,
    },
    /// Replay a recording through a bridge server (waypoints are logged, not executed): an
    /// MCAP file (ingested into a scratch lake first) or a run of the --lake.
    ///
    /// Example: alldaynav bridge replay --mcap data_samples/mcap/sim-s1-ros2.mcap --hz 5
    Replay {
        #[command(flatten)]
        client: ClientArgs,
        #[arg(long, conflicts_with = "run")]
        mcap: Option<PathBuf>,
        /// A run of the --lake whose frames to replay.
        #[arg(long)]
        run: Option<String>,
        #[arg(long)]
        instruction: Option<String>,
        /// Frames per second (default: as fast as the answers come).
        #[arg(long)]
        hz: Option<f64>,
    },
}

/// The bearer token: from `file`, else the environment. Never a default.
pub fn read_token(file: Option<&Path>) -> Result<String> {
    let token = match file {
        Some(f) => std::fs::read_to_string(f)
            .with_context(|| format!("reading the token file {}", f.display()))?
            .trim()
            .to_string(),
        None => std::env::var(TOKEN_ENV).unwrap_or_default().trim().to_string(),
    };
    if token.is_empty() {
        bail!(
            "no bearer token: set {TOKEN_ENV} or give --token-file FILE (for example `openssl rand -hex 32 > FILE`)"
        );
    }
    Ok(token)
}

pub async fn serve(args: ServeArgs, uri: &str) -> Result<()> {
    let token = read_token(args.token_file.as_deref())?;
    let mut config: ServeConfig = match &args.config {
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("{}: not a ServeConfig", p.display()))?,
        None => ServeConfig::default(),
    };
    if let Some(r) = args.run {
        config.run_id = r;
    }
    if args.scene.is_some() {
        config.scene = args.scene;
    }
    config.follow_optimiser |= args.follow_optimiser;
    let lake = Lake::create(uri, LakeOptions::from_env()).await?;
    let (policy, version) = match &args.checkpoint {
        None => {
            let dir =
                alldaynav_models::repo_root().join(alldaynav_models::policy::SHIPPED_POLICY_DIR);
            let p = alldaynav_models::policy::load_policy_dir(&dir, &Device::Cpu)
                .with_context(|| format!("the shipped policy at {}", dir.display()))?;
            (p, 0)
        }
        Some(spec) => {
            let (p, id) = crate::policy_cmd::load_policy(spec, uri, &Device::Cpu).await?;
            let v = alldaynav_jobs::checkpoints::policy_checkpoint(&lake, &id)
                .await?
                .map_or(0, |r| r.version);
            (p, v)
        }
    };
    let embedder: Arc<dyn alldaynav_models::ImageTextEmbedder> =
        Arc::from(alldaynav_models::load_embedder(&args.embedder, &Device::Cpu)?);
    let vlm: Arc<dyn alldaynav_models::vlm::Vlm> =
        Arc::from(alldaynav_models::load_vlm(&args.vlm, &Device::Cpu)?);
    let bridge = Bridge::start(BridgeOptions {
        lake,
        lake_dir: (!uri.contains("://")).then(|| PathBuf::from(uri)),
        embedder,
        vlm,
        policy,
        policy_version: version,
        config,
        token,
    })
    .await?;
    let listener = tokio::net::TcpListener::bind(&args.bind)
        .await
        .with_context(|| format!("cannot listen on {}", args.bind))?;
    let addr = listener.local_addr()?;
    if let Some(f) = &args.addr_file {
        std::fs::write(f, addr.to_string()).with_context(|| format!("writing {}", f.display()))?;
    }
    println!(
        "serving run {} on http://{addr} (protocol: GET /v1/openapi.json); Ctrl-C to stop",
        bridge.config().run_id
    );
    bridge.serve(listener, shutdown_signal()?).await?;
    println!("bridge stopped; every session's episodes are in the lake");
    Ok(())
}

/// Ctrl-C or SIGTERM (a thread waits for either and wakes the server).
fn shutdown_signal() -> Result<impl std::future::Future<Output = ()> + Send + 'static> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])
        .context("installing the SIGINT and SIGTERM handlers")?;
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    std::thread::spawn(move || {
        if signals.forever().next().is_some() {
            let _ = tx.send(());
        }
    });
    Ok(async move {
        let _ = rx.await;
    })
}

async fn link(c: &ClientArgs) -> Result<(BridgeClient, String, Link)> {
    let client = BridgeClient::new(&c.url, read_token(c.token_file.as_deref())?)?;
    let opened = client.open(&c.robot).await?;
    let link = if c.ws {
        Link::Ws(Box::new(client.websocket(&opened.session_id).await?))
    } else {
        Link::Http { client: client.clone(), session: opened.session_id.clone() }
    };
    println!("session {} (run {})", opened.session_id, opened.run_id);
    Ok((client, opened.session_id, link))
}

pub async fn bridge(cmd: BridgeCommand, uri: &str) -> Result<()> {
    match cmd {
        BridgeCommand::Drive { client, scene, episodes, seed, instruction } => {
            let (http, session, mut link) = link(&client).await?;
            let robot = SimRobot { scene, episodes, seed, instructions: instruction };
            let done = alldaynav_bridge::client::drive_simulator(&mut link, &robot).await?;
            for e in &done {
                println!(
                    "{}: {} frames, {}, {} collisions, {:.2} m walked; goal from {} for \"{}\"",
                    e.episode_id,
                    e.frames,
                    if e.stopped { "stopped" } else { "did not stop" },
                    e.collisions,
                    e.path_length_m,
                    e.goal_source,
                    e.instruction
                );
            }
            close(http, session, link).await
        }
        BridgeCommand::Replay { client, mcap, run, instruction, hz } => {
            let frames = match (mcap, run) {
                (Some(file), _) => mcap_frames(&file).await?,
                (None, Some(run)) => run_frames(&crate::commands::open(uri).await?, &run).await?,
                (None, None) => bail!("give --mcap FILE or --run RUN (a run of --lake)"),
            };
            let (http, session, mut link) = link(&client).await?;
            let eps = alldaynav_bridge::client::replay_frames(
                &mut link,
                &frames,
                instruction.as_deref(),
                hz,
            )
            .await?;
            println!(
                "replayed {} frames as {} episodes: {}",
                frames.len(),
                eps.len(),
                eps.join(", ")
            );
            close(http, session, link).await
        }
    }
}

async fn close(http: BridgeClient, session: String, link: Link) -> Result<()> {
    if let Link::Ws(ws) = link {
        ws.close().await?;
    }
    http.close(&session).await?;
    Ok(())
}

/// The frames of an MCAP file, through the ingest job into a scratch lake.
async fn mcap_frames(file: &Path) -> Result<Vec<RecordedFrame>> {
    let dir = tempfile_dir()?;
    let lake = Lake::create(dir.to_string_lossy().as_ref(), LakeOptions::default()).await?;
    let job = alldaynav_ingest::IngestJob { lake: &lake, cfg: Default::default() };
    let s = job.run(&[file.to_path_buf()]).await?;
    let frames = run_frames(&lake, &s.run_id).await;
    let _ = std::fs::remove_dir_all(&dir);
    frames
}

fn tempfile_dir() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("alldaynav-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

/// A run's frames in time order.
async fn run_frames(lake: &Lake, run: &str) -> Result<Vec<RecordedFrame>> {
    let esc = alldaynav_lake::sql_string(run);
    let mut rows: Vec<ObservationRow> =
        lake.read(None, &Scan::default().filter(format!("run_id = {esc} AND step >= 0"))).await?;
    if rows.is_empty() {
        bail!("run `{run}` has no frames in the lake");
    }
    rows.sort_by(|a, b| (a.t.0, &a.obs_id).cmp(&(b.t.0, &b.obs_id)));
    let mut out = Vec::with_capacity(rows.len());
    for r in rows {
        // The bridge takes JPEG; other stored formats are re-encoded.
        let jpeg = if r.image_format == "jpeg" {
            r.image
        } else {
            let img = alldaynav_jobs::reward::decode(&r.image, &r.obs_id)?;
            let mut buf = std::io::Cursor::new(Vec::new());
            img.write_to(&mut buf, image::ImageFormat::Jpeg)?;
            buf.into_inner()
        };
        let odometry = match (r.pose_x, r.pose_y, r.pose_yaw) {
            (Some(x), Some(y), Some(yaw)) => Some([x, y, yaw]),
            _ => None,
        };
        out.push(RecordedFrame { t_micros: r.t.0, jpeg, odometry, collision: r.collision });
    }
    Ok(out)
}

/// `alldaynav bench bridge`: a server process on loopback with a scratch lake, then for each
/// session count N robots streaming S1 frames at `hz` for `seconds`; latency per frame and
/// the server's CPU use (of one core) per phase.
pub async fn bench(
    sessions: Vec<usize>,
    hz: f64,
    seconds: f64,
    ws: bool,
    out: Option<PathBuf>,
) -> Result<()> {
    let dir = std::env::temp_dir().join(format!("alldaynav-bridge-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let token = format!("bench-{:032x}", rand::random::<u128>());
    let token_file = dir.join("token");
    std::fs::write(&token_file, &token)?;
    let addr_file = dir.join("addr");
    let log = std::fs::File::create(dir.join("server.log"))?;
    let mut child = std::process::Command::new(std::env::current_exe()?)
        .arg("--lake")
        .arg(dir.join("lake"))
        .args(["serve", "--bind", "127.0.0.1:0", "--run", "load"])
        .arg("--token-file")
        .arg(&token_file)
        .arg("--addr-file")
        .arg(&addr_file)
        .stdout(std::process::Stdio::null())
        .stderr(log)
        .spawn()
        .context("starting the bridge server")?;
    let result = bench_against(&child, &addr_file, &token, &sessions, hz, seconds, ws).await;
    // SIGTERM, so the server stops as it would for an operator; elsewhere, kill it.
    #[cfg(unix)]
    let _ = std::process::Command::new("kill").arg(child.id().to_string()).status();
    #[cfg(not(unix))]
    let _ = child.kill();
    let _ = child.wait();
    let reports =
        result.with_context(|| format!("server log: {}", dir.join("server.log").display()))?;
    println!(
        "| sessions | transport | target Hz | achieved Hz/session | frames | errors | p50 ms | p90 ms | p99 ms | max ms | server CPU (% of a core) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for (r, cpu) in &reports {
        println!(
            "| {} | {} | {:.1} | {:.2} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.0} |",
            r.sessions,
            r.transport,
            r.hz,
            r.achieved_hz,
            r.frames_answered,
            r.errors,
            r.latency_p50_ms,
            r.latency_p90_ms,
            r.latency_p99_ms,
            r.latency_max_ms,
            cpu
        );
    }
    if let Some(out) = out {
        let rows: Vec<_> = reports
            .iter()
            .map(|(r, cpu)| serde_json::json!({ "report": r, "server_cpu_percent": cpu }))
            .collect();
        std::fs::write(&out, serde_json::to_string_pretty(&rows)?)?;
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

async fn bench_against(
    child: &std::process::Child,
    addr_file: &Path,
    token: &str,
    sessions: &[usize],
    hz: f64,
    seconds: f64,
    ws: bool,
) -> Result<Vec<(LoadReport, f64)>> {
    let started = Instant::now();
    let addr = loop {
        if let Ok(a) = std::fs::read_to_string(addr_file)
            && !a.is_empty()
        {
            break a;
        }
        if started.elapsed() > Duration::from_secs(120) {
            bail!("the bridge server did not come up in 120 s");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let client = BridgeClient::new(format!("http://{addr}"), token)?;
    client.health().await?;
    let frames = sim_frames(40)?;
    let mut out = Vec::new();
    for &n in sessions {
        let cfg = LoadConfig {
            sessions: n,
            hz,
            seconds,
            websocket: ws,
            frames: frames.clone(),
            instruction: "go to the sofa".into(),
        };
        let cpu0 = process_cpu_seconds(child.id())?;
        let t0 = Instant::now();
        let report = run_load(&client, &cfg).await?;
        let cpu = (process_cpu_seconds(child.id())? - cpu0) / t0.elapsed().as_secs_f64() * 100.0;
        tracing::info!(
            sessions = n,
            p50 = report.latency_p50_ms,
            p99 = report.latency_p99_ms,
            "bridge load phase"
        );
        out.push((report, cpu));
    }
    Ok(out)
}

/// S1 frames from random poses, as JPEG.
fn sim_frames(n: usize) -> Result<Vec<Vec<u8>>> {
    use rand::SeedableRng;
    let file = alldaynav_sim::scenes::load("S1")?;
    let sim = alldaynav_sim::Simulator::new(file, alldaynav_sim::SimConfig::default())?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    (0..n)
        .map(|_| {
            let (f, _) = sim.render_at(sim.random_pose(&mut rng), false);
            f.to_jpeg().map_err(|e| anyhow::anyhow!("{e}"))
        })
        .collect()
}

/// User + system CPU seconds of a process (Linux `/proc`).
fn process_cpu_seconds(pid: u32) -> Result<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).with_context(|| {
        format!("reading /proc/{pid}/stat (the load test measures CPU on Linux)")
    })?;
    // Fields after the command name (which may hold spaces) start after the last ')'.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or_default();
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // utime and stime are fields 14 and 15 of stat; `f` starts at field 3 (the state).
    let clk = 100.0; // USER_HZ on Linux
    Ok((ticks(11) + ticks(12)) / clk)
}
