//! Command definitions and their handlers.
#![allow(clippy::print_stdout)] // commands print their results; logs go to stderr via tracing

use std::io::Write;
use std::path::{Path, PathBuf};

use alldaynav_jobs::{SampleLakeConfig, SampleLakeJob};
use alldaynav_lake::{AsOf, DEFAULT_LAKE_URI, Lake, LakeOptions};
use alldaynav_queries::{LakeSql, OutputFormat, format_batches, named_queries, write_batches};
use alldaynav_schemas::{SchemaOptions, TABLE_NAMES, render_schema, schema_version_of};
use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};

/// `--version`: the crate's version and the matrix-product kernel the build linked (the BLIS
/// sub-configuration that runs is chosen at run time; `bench` commands print it).
fn version_line() -> &'static str {
    static LINE: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    LINE.get_or_init(|| {
        format!(
            "{} (matrix products: {})",
            env!("CARGO_PKG_VERSION"),
            alldaynav_models::blas::BUILD_CHOICE
        )
    })
}

/// AllDayNav-rs: lifelong navigation over a persistent experience lake.
#[derive(Debug, Parser)]
#[command(name = "alldaynav", version = version_line(), about, long_about = None)]
pub struct Cli {
    /// The lake: a folder or an s3:// URI (S3 options from AWS_ENDPOINT_URL,
    /// AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION, AWS_ALLOW_HTTP).
    #[arg(long, global = true, env = "ALLDAYNAV_LAKE", default_value = DEFAULT_LAKE_URI)]
    pub lake: String,
    /// More logging (-v info, -vv debug); ALLDAYNAV_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Create, inspect, version, tag and export the lake.
    #[command(subcommand)]
    Lake(LakeCommand),
    /// The feature policy: its frozen encoder, its labelled data from generated scenes, its
    /// training.
    #[command(subcommand)]
    Nav(crate::nav_cmd::NavCommand),
    /// Compute every frame's frozen features (the feature policy's encoder) into the lake's
    /// `features` table, once per frame and encoder; frames that have them are left alone.
    ///
    /// Example: alldaynav features --lake data/lake --run run-0001
    Features {
        /// The encoder folder (default: data_samples/models/nav-encoder).
        #[arg(long)]
        encoder: Option<PathBuf>,
        /// Only this run's frames.
        #[arg(long)]
        run: Option<String>,
        /// A tag or lake version of the frames to read; latest when absent.
        #[arg(long)]
        as_of: Option<String>,
        /// Frames encoded per batch.
        #[arg(long, default_value_t = 64)]
        batch: usize,
    },
    /// Hindsight relabelling (GCSL): every walk's frames become goals that its earlier steps
    /// reached, as samples in the lake's `hindsight` table (goal frame, horizon, the goal's
    /// dead-reckoned pose, stop target, relabelled reward), for the feature policy's online
    /// training (`alldaynav nav train --hindsight-run RUN`). Episodes relabelled before under
    /// the same rule are left alone.
    ///
    /// Example: alldaynav relabel --lake data/lake --run lifelong-S1
    Relabel {
        /// Only this run's episodes.
        #[arg(long)]
        run: Option<String>,
        /// A settings file (JSON, `RelabelConfig`: max_horizon, goal_stride, the success
        /// region, success_bonus).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// The built-in simulator: render frames, draw maps, validate and generate scenes.
    #[command(subcommand)]
    Sim(crate::sim_cmd::SimCommand),
    /// Benchmarks that print figures (see BENCHMARKS.md).
    #[command(subcommand)]
    Bench(BenchCommand),
    /// The robot bridge: an HTTP and WebSocket server where robots stream frames and get
    /// waypoints back, every episode written to the lake (docs/bridge/).
    ///
    /// Example: ALLDAYNAV_BRIDGE_TOKEN=$(openssl rand -hex 32) alldaynav serve --lake data/lake
    Serve(crate::bridge_cmd::ServeArgs),
    /// Robot-side clients of a bridge server: drive the simulator, or replay a recording.
    #[command(subcommand)]
    Bridge(crate::bridge_cmd::BridgeCommand),
    /// The self-evolving memory: build it from a recorded run.
    #[command(subcommand)]
    Memory(crate::models_cmd::MemoryCommand),
    /// Train the built-in models.
    #[command(subcommand)]
    Train(crate::models_cmd::TrainCommand),
    Ingest(crate::ingest_cmd::IngestArgs),
    /// Export a run for robot tools (MCAP, LeRobot).
    #[command(subcommand)]
    Export(crate::ingest_cmd::ExportCommand),
    /// Evaluate and calibrate models against the simulator's ground truth.
    #[command(subcommand)]
    Eval(crate::models_cmd::EvalCommand),
    /// The held-out evaluation instructions (data_samples/heldout).
    #[command(subcommand)]
    Heldout(crate::goal_cmd::HeldoutCommand),
    /// The goal gallery (the paper's internet images): build the images, load them.
    #[command(subcommand)]
    Gallery(crate::goal_cmd::GalleryCommand),
    /// Write a self-instruction round from the memory's captions (50 instructions over
    /// the five categories), if one is due.
    ///
    /// Example: alldaynav instruct --run explore-S1 --force
    Instruct(crate::goal_cmd::InstructArgs),
    /// Self-instructed exploration in the simulator with the memory updated online: rounds
    /// of instructions, hybrid goals, one episode row per goal; the expert walks, or with
    /// --policy the policy does, writing a transition with its rewards per step.
    ///
    /// Example: alldaynav explore --scene S1 --episodes 30 --run explore-S1
    Explore(crate::goal_cmd::ExploreArgs),
    /// Write the policy's pretraining data from generated scenes (never the evaluation
    /// scenes): 80% expert episodes to goal views, 20% random walks with goal switching,
    /// every step labelled with the expert's waypoints; tags the lake with the prefix.
    ///
    /// Example: alldaynav pretrain-data --scenes 4 --episodes 20 --prefix pretrain-small
    PretrainData {
        #[arg(long)]
        scenes: Option<u64>,
        /// Episodes per scene.
        #[arg(long)]
        episodes: Option<u32>,
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long)]
        prefix: Option<String>,
        /// A JSON file of `PretrainDataConfig` fields; the flags apply on top of it.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Pretrain the VLA policy on a pretraining data snapshot: waypoint MSE and stop BCE,
    /// AdamW with a cosine schedule, batches streamed from the lake, checkpoints in the
    /// checkpoints table (resumes from the run's last one), a loss curve PNG.
    ///
    /// Example: alldaynav pretrain --from pretrain --steps 3000
    Pretrain(crate::policy_cmd::PretrainArgs),
    Reward(crate::rl_cmd::RewardArgs),
    /// The pretraining image augmentations: with --show, writes a PNG grid (per frame: the
    /// original, each augmentation alone, random combinations) of renders of a generated
    /// training scene.
    ///
    /// Example: alldaynav augment --show --out out/augment.png
    Augment {
        #[arg(long)]
        show: bool,
        #[arg(long, default_value = "out/augment.png")]
        out: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Frames (rows of the grid).
        #[arg(long, default_value_t = 3)]
        frames: usize,
    },
    /// Ground an instruction to a goal image: memory first, the gallery when memory is
    /// sparse or the VLM unsure. Prints the goal and writes its image.
    ///
    /// Example: alldaynav goal "I need to wash my hands" --out out/goal
    Goal(crate::goal_cmd::GoalArgs),
    /// Run SQL over the lake.
    ///
    /// Every table is registered, plus cosine_distance(a, b) and cosine_similarity(a, b)
    /// over embedding columns. The session is read-only.
    ///
    /// Example: alldaynav sql "SELECT goal_source, COUNT(*) FROM episodes GROUP BY 1"
    Sql {
        /// The SQL statement.
        query: String,
        #[command(flatten)]
        out: OutputArgs,
    },
    /// Run a named query from queries/sql/.
    ///
    /// Example: alldaynav query run_summary --format csv
    Query {
        /// Query name (see --list).
        name: Option<String>,
        /// List the named queries and exit.
        #[arg(long)]
        list: bool,
        /// A query parameter, NAME=VALUE (repeatable), e.g. --param word=sofa.
        #[arg(long = "param", value_parser = parse_param)]
        params: Vec<(String, String)>,
        #[command(flatten)]
        out: OutputArgs,
    },
    /// Write the deterministic sample lake (synthetic runs, memory, episodes, checkpoints).
    ///
    /// Example: alldaynav --lake /tmp/sample sample-lake --seed 7
    SampleLake {
        /// Root seed.
        #[arg(long, default_value_t = 7)]
        seed: u64,
        /// Replace an existing lake at the same place (local folders only).
        #[arg(long)]
        force: bool,
    },
    /// Export the lake and write a report: per-run figures (report.md) and SVG plots of the
    /// online success EMA and memory growth, computed with Polars from the Parquet export.
    ///
    /// Example: alldaynav report --out out/report --as-of before-change
    Report {
        /// Output folder (the Parquet export goes to OUT/parquet).
        #[arg(long, default_value = "out/report")]
        out: PathBuf,
        /// A tag or lake version; latest when absent.
        #[arg(long)]
        as_of: Option<String>,
    },
    /// The lifelong loop (the main job): the explorer and the optimiser as two processes
    /// sharing the lake, held-out evaluations of the current checkpoint as it runs, and a
    /// report folder (tables and plots). A run already in the lake resumes.
    ///
    /// Example: alldaynav run --scene S1 --episodes 200
    Run(crate::run_cmd::RunArgs),
    /// The two processes of `run`, one at a time.
    #[command(subcommand)]
    Loop(crate::run_cmd::LoopCommand),
    /// The paper's evaluation on our scenes: every method, ablation and baseline as a
    /// lifelong run per scene (a lake each), scored on the held-out instructions as it runs;
    /// one report of tables and learning curves generated from the runs.
    ///
    /// Example: alldaynav bench-paper --episodes 30 --results docs/results.md
    BenchPaper(crate::paper_cmd::BenchPaperArgs),
    /// Build the sample lake, run the named queries over it and export it to Parquet.
    ///
    /// Example: alldaynav demo --out out/demo
    Demo {
        /// Where the Parquet export and query results go.
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        /// Root seed.
        #[arg(long, default_value_t = 7)]
        seed: u64,
    },
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Our train step (plain candle and the fast path) against the same step in JAX/XLA.
    ///
    /// Example: alldaynav bench train-step --net critic --batch 256 --threads 1
    TrainStep {
        /// `critic` (the CQL critic MLP), `policy` (the tiny policy's pretraining step) or
        /// `cql` (the CQL job's critic half of a step, graph against fast path; no JAX peer).
        #[arg(long, default_value = "critic")]
        net: String,
        /// Samples per step (critic: 256; policy: pretraining's 8 segments x 8 steps; cql: 32).
        #[arg(long)]
        batch: Option<usize>,
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Steps per timed round (critic: 200; policy: 4; cql: 50).
        #[arg(long)]
        steps: Option<usize>,
        #[arg(long, default_value_t = 5)]
        rounds: usize,
        /// For `--net policy`: the pretraining config whose step to time (a `pretrain
        /// --config` file, or a checkpoint's `training.json`, e.g. the shipped
        /// data_samples/models/policy-tiny/training.json) instead of the default's.
        #[arg(long)]
        pretrain_config: Option<PathBuf>,
    },
    /// The feature policy's control step in the simulator with a full history window: both
    /// frozen encoders on the new frame, the net, the controller (ms/step and Hz).
    ///
    /// Example: alldaynav bench nav-step --threads 1
    NavStep {
        #[arg(long, default_value_t = 1)]
        threads: usize,
        #[arg(long, default_value_t = 300)]
        steps: usize,
        /// A feature-policy folder (default: data_samples/models/nav-policy).
        #[arg(long)]
        policy: Option<PathBuf>,
    },
    /// The feature policy's train step (NavNet on one fixed batch with the trainer's layout)
    /// against the same step in JAX/XLA, in alternating rounds.
    ///
    /// Example: alldaynav bench nav-train-step --threads 2
    NavTrainStep {
        #[arg(long, default_value_t = 2)]
        threads: usize,
        #[arg(long, default_value_t = 20)]
        steps: usize,
        #[arg(long, default_value_t = 5)]
        rounds: usize,
    },
    /// The tiny policy's control step with a full history window: one new frame encoded,
    /// the backbone over goal, current and 64 pooled history frames (ms/step and Hz).
    ///
    /// Example: alldaynav bench policy-step --threads 1
    PolicyStep {
        #[arg(long, default_value_t = 1)]
        threads: usize,
        #[arg(long, default_value_t = 200)]
        steps: usize,
        /// With the goal-correlation readout (the tiny default) or without (the shipped
        /// checkpoint's layout).
        #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
        goal_correlation: bool,
        /// Time this policy folder (its config and weights, e.g. the shipped
        /// data_samples/models/policy-tiny) instead of random weights of the tiny default.
        #[arg(long)]
        policy: Option<PathBuf>,
    },
    /// Image-text embedder throughput (images/s through the image tower; texts/s).
    ///
    /// Example: alldaynav bench embedder --batch 32 --threads 1
    Embedder {
        #[arg(long, default_value = "scene-clip")]
        embedder: String,
        #[arg(long, default_value_t = 32)]
        batch: usize,
        #[arg(long, default_value_t = 1)]
        threads: usize,
        #[arg(long, default_value_t = 20)]
        rounds: usize,
    },
    /// The memory update's nearest-entry lookup (p50/p99 ms), exact and through the IVF
    /// index, at growing memory sizes on synthetic vectors; scratch lakes under --dir.
    ///
    /// Example: alldaynav bench memory-lookup --sizes 1000,10000 --queries 100
    MemoryLookup {
        #[arg(long, value_delimiter = ',', default_values_t = [1_000usize, 10_000, 100_000, 1_000_000])]
        sizes: Vec<usize>,
        #[arg(long, default_value_t = 100)]
        queries: usize,
        /// Where the scratch lakes go (removed after each size).
        #[arg(long, default_value = "target/bench-memory-lookup")]
        dir: std::path::PathBuf,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<std::path::PathBuf>,
        /// Write the vectors and queries as raw f32 files here, for the numpy peer
        /// (scripts/bench/memory_lookup_numpy.py DIR).
        #[arg(long)]
        export_vectors: Option<std::path::PathBuf>,
    },
    /// Renderer frames per second on one core.
    ///
    /// Example: alldaynav bench render --scene S1 --frames 5000
    Render {
        #[arg(long, default_value = "S1")]
        scene: String,
        #[arg(long, default_value_t = 5000)]
        frames: u32,
        #[arg(long, default_value_t = 128)]
        width: u32,
        #[arg(long, default_value_t = 96)]
        height: u32,
    },
    /// The bridge on loopback: N robot sessions streaming frames at a fixed rate; latency per
    /// frame (p50, p99) and the server's CPU use. Runs its own server with a scratch lake.
    ///
    /// Example: alldaynav bench bridge --sessions 1,4,8 --hz 5 --seconds 20
    Bridge {
        #[arg(long, value_delimiter = ',', default_value = "1,4,8")]
        sessions: Vec<usize>,
        #[arg(long, default_value_t = 5.0)]
        hz: f64,
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// Over the WebSocket instead of HTTP requests.
        #[arg(long)]
        ws: bool,
        /// Also write the figures as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
pub enum LakeCommand {
    /// Create a lake (or add missing tables to one).
    ///
    /// Example: alldaynav --lake ./lake lake init --embedding-dim 256
    Init {
        /// Width of every embedding column; fixed for the lake's lifetime.
        #[arg(long, default_value_t = alldaynav_schemas::DEFAULT_EMBEDDING_DIM)]
        embedding_dim: i32,
    },
    /// Tables with row counts, versions and schema versions; --schema prints columns.
    ///
    /// Example: alldaynav lake info --schema
    Info {
        /// Also print every table's columns.
        #[arg(long)]
        schema: bool,
    },
    /// Lake versions (one per commit, from lineage) and tags; --table lists one table's
    /// Lance versions.
    ///
    /// Example: alldaynav lake versions --limit 20
    Versions {
        /// A table's own versions instead of the lake's.
        #[arg(long)]
        table: Option<String>,
        /// Show only the newest N.
        #[arg(long)]
        limit: Option<usize>,
    },
    /// Tag the current version of every table (a snapshot to re-train from).
    ///
    /// Example: alldaynav lake tag before-change
    Tag {
        /// Tag name (not a number: numbers are lake versions).
        name: String,
    },
    /// Export every table to Parquet, a folder per table (DuckDB, pyarrow, Polars read it).
    ///
    /// Example: alldaynav lake export --out out/parquet --as-of before-change
    Export {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// A tag or lake version; latest when absent.
        #[arg(long)]
        as_of: Option<String>,
    },
    /// Compact the small fragments left by many appends (old versions stay readable).
    ///
    /// Example: alldaynav lake compact
    Compact,
    /// Check every table's manifests and data files against lineage: good, unreadable (with
    /// the last readable version) or rolled back (lineage recorded a newer version than any
    /// left). Exits non-zero when a table is damaged.
    ///
    /// Example: alldaynav lake check --json
    Check {
        /// Print the outcome as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Restore every damaged table to its last good version, recorded in lineage (job
    /// `lake-repair`). Newer manifests are moved under `<table>.lance/_damaged/`, never
    /// deleted; the rows only they held are lost, and `--as-of` a lake version that needs
    /// them is refused from then on.
    ///
    /// Example: alldaynav lake repair
    Repair,
}

#[derive(Debug, Args)]
pub struct OutputArgs {
    /// Read the lake as of a tag or a lake version (see `lake versions`).
    #[arg(long)]
    pub as_of: Option<String>,
    /// table, csv, json (one object per line) or parquet (needs --out).
    #[arg(long, default_value = "table")]
    pub format: String,
    /// Write to this file instead of standard output.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

fn parse_param(s: &str) -> std::result::Result<(String, String), String> {
    s.split_once('=')
        .map(|(k, v)| (k.trim().to_string(), v.to_string()))
        .ok_or_else(|| format!("`{s}` is not NAME=VALUE"))
}

pub(crate) async fn open(uri: &str) -> Result<Lake> {
    Ok(Lake::open(uri, LakeOptions::from_env()).await?)
}

/// [`open`] for commands that only read (no crash recovery, writes refused).
pub(crate) async fn open_read_only(uri: &str) -> Result<Lake> {
    Ok(Lake::open(uri, LakeOptions::read_only_from_env()).await?)
}

fn as_of(s: &Option<String>) -> AsOf {
    s.as_deref().map(AsOf::parse).unwrap_or(AsOf::Latest)
}

pub async fn run(cli: Cli) -> Result<()> {
    let uri = cli.lake.clone();
    match cli.command {
        Command::Lake(cmd) => lake_command(&uri, cmd).await,
        Command::Nav(cmd) => crate::nav_cmd::run(cmd, &uri).await,
        Command::Relabel { run, config } => {
            crate::nav_cmd::relabel(&open(&uri).await?, run, config).await
        }
        Command::Features { encoder, run, as_of: at, batch } => {
            crate::nav_cmd::features(&open(&uri).await?, encoder, run, &as_of(&at), batch).await
        }
        Command::Sim(cmd) => crate::sim_cmd::run(cmd, &uri).await,
        Command::Memory(cmd) => crate::models_cmd::memory(cmd, &open(&uri).await?).await,
        Command::Ingest(args) => crate::ingest_cmd::ingest(args, &uri).await,
        Command::Export(cmd) => crate::ingest_cmd::export(cmd, &uri).await,
        Command::Bench(BenchCommand::TrainStep {
            net,
            batch,
            threads,
            steps,
            rounds,
            pretrain_config,
        }) => {
            crate::bench_train::run(&net, batch, threads, steps, rounds, pretrain_config.as_deref())
        }
        Command::Bench(BenchCommand::NavStep { threads, steps, policy }) => {
            crate::models_cmd::bench_nav_step(threads, steps, policy.as_deref())
        }
        Command::Bench(BenchCommand::NavTrainStep { threads, steps, rounds }) => {
            crate::bench_train::run_nav(threads, steps, rounds)
        }
        Command::Bench(BenchCommand::PolicyStep { threads, steps, goal_correlation, policy }) => {
            crate::models_cmd::bench_policy(threads, steps, goal_correlation, policy.as_deref())
        }
        Command::Bench(BenchCommand::Embedder { embedder, batch, threads, rounds }) => {
            crate::models_cmd::bench(&embedder, batch, threads, rounds)
        }
        Command::Train(crate::models_cmd::TrainCommand::Cql(args)) => {
            crate::rl_cmd::train_cql(args, &uri).await
        }
        Command::Train(cmd) => crate::models_cmd::train(cmd),
        Command::Eval(cmd) => crate::models_cmd::eval(cmd, &uri).await,
        Command::PretrainData { scenes, episodes, seed, prefix, config } => {
            let mut cfg: alldaynav_jobs::pretrain_data::PretrainDataConfig = match &config {
                Some(p) => serde_json::from_str(
                    &std::fs::read_to_string(p)
                        .with_context(|| format!("reading {}", p.display()))?,
                )
                .with_context(|| format!("{}: not a PretrainDataConfig", p.display()))?,
                None => Default::default(),
            };
            cfg.scenes = scenes.unwrap_or(cfg.scenes);
            cfg.episodes_per_scene = episodes.unwrap_or(cfg.episodes_per_scene);
            cfg.seed = seed.unwrap_or(cfg.seed);
            cfg.prefix = prefix.unwrap_or(cfg.prefix);
            let lake = Lake::create(&uri, LakeOptions::from_env()).await?;
            let t = std::time::Instant::now();
            let s =
                alldaynav_jobs::pretrain_data::PretrainDataJob { config: cfg }.run(&lake).await?;
            println!(
                "{} runs: {} expert episodes, {} random walks ({} goal switches), {} policy rollouts, {} frames, {} labelled transitions in {:.0} s; lake tagged `{}`",
                s.runs,
                s.expert_episodes,
                s.random_walks,
                s.goal_switches,
                s.policy_rollouts,
                s.frames,
                s.transitions,
                t.elapsed().as_secs_f64(),
                s.tag
            );
            Ok(())
        }
        Command::Pretrain(args) => crate::policy_cmd::pretrain(args, &uri).await,
        Command::Run(args) => crate::run_cmd::run(args, &uri).await,
        Command::Loop(cmd) => crate::run_cmd::loop_command(cmd, &uri).await,
        Command::BenchPaper(args) => crate::paper_cmd::bench_paper(args).await,
        Command::Reward(args) => crate::rl_cmd::reward(args, &open(&uri).await?).await,
        Command::Augment { show, out, seed, frames } => augment_show(show, &out, seed, frames),
        Command::Heldout(cmd) => crate::goal_cmd::heldout(cmd).await,
        Command::Gallery(cmd) => crate::goal_cmd::gallery(cmd, &uri).await,
        Command::Instruct(args) => crate::goal_cmd::instruct(args, &open(&uri).await?).await,
        Command::Explore(args) => {
            // Like `sim episodes`: creates the lake (or opens it) so a fresh folder works.
            let lake = Lake::create(&uri, LakeOptions::from_env()).await?;
            crate::goal_cmd::explore(args, &lake).await
        }
        Command::Goal(args) => crate::goal_cmd::goal(args, &open(&uri).await?).await,
        Command::Bench(BenchCommand::MemoryLookup {
            sizes,
            queries,
            dir,
            json,
            export_vectors,
        }) => {
            let cfg = alldaynav_jobs::memory_bench::LookupBenchConfig {
                sizes,
                queries,
                export_dir: export_vectors,
                ..Default::default()
            };
            std::fs::create_dir_all(&dir)?;
            let figures = alldaynav_jobs::memory_bench::run(&cfg, &dir).await?;
            println!(
                "{:>9}  {:<8} {:>9} {:>9} {:>9} {:>10} {:>9}",
                "entries", "mode", "p50 ms", "p99 ms", "mean ms", "agreement", "build s"
            );
            for f in &figures {
                println!(
                    "{:>9}  {:<8} {:>9.2} {:>9.2} {:>9.2} {:>10.2} {:>9}",
                    f.entries,
                    f.mode,
                    f.p50_ms,
                    f.p99_ms,
                    f.mean_ms,
                    f.agreement,
                    f.build_s.map(|b| format!("{b:.1}")).unwrap_or_else(|| "-".into())
                );
            }
            if let Some(p) = json {
                std::fs::write(
                    &p,
                    serde_json::to_string_pretty(&serde_json::json!({
                        "config": cfg,
                        "figures": figures,
                    }))?,
                )?;
            }
            Ok(())
        }
        Command::Bench(BenchCommand::Bridge { sessions, hz, seconds, ws, out }) => {
            crate::bridge_cmd::bench(sessions, hz, seconds, ws, out).await
        }
        Command::Serve(args) => crate::bridge_cmd::serve(args, &uri).await,
        Command::Bridge(cmd) => crate::bridge_cmd::bridge(cmd, &uri).await,
        Command::Bench(BenchCommand::Render { scene, frames, width, height }) => {
            crate::sim_cmd::bench_render(&scene, frames, width, height)
        }
        Command::Sql { query, out } => {
            let lake = open_read_only(&uri).await?;
            let sql = LakeSql::new(&lake, &as_of(&out.as_of)).await?;
            let result = sql.sql(&query).await?;
            emit(&result, &out)
        }
        Command::Query { name, list, params, out } => {
            if list || name.is_none() {
                for q in named_queries() {
                    println!("{:<30} {}", q.name, q.description);
                }
                return Ok(());
            }
            let name = name.unwrap_or_default();
            let lake = open_read_only(&uri).await?;
            let sql = LakeSql::new(&lake, &as_of(&out.as_of)).await?;
            let result = sql.named_with(&name, &params).await?;
            emit(&result, &out)
        }
        Command::SampleLake { seed, force } => {
            let summary = build_sample(&uri, seed, force).await?;
            for (t, n) in &summary.rows {
                println!("{t:<16} {n:>6} rows");
            }
            Ok(())
        }
        Command::Demo { out, seed } => demo(&uri, &out, seed).await,
        Command::Report { out, as_of: at } => {
            let lake = open(&uri).await?;
            let snap = lake.resolve(&as_of(&at)).await?;
            let report = report(&lake, &snap, &out).await?;
            println!("{}", std::fs::read_to_string(&report.markdown)?.trim_end());
            Ok(())
        }
    }
}

fn emit(result: &alldaynav_queries::QueryResult, out: &OutputArgs) -> Result<()> {
    let format: OutputFormat = out.format.parse()?;
    match &out.out {
        Some(path) => {
            let mut f = std::fs::File::create(path)
                .with_context(|| format!("cannot create output file `{}`", path.display()))?;
            write_batches(result, format, &mut f)?;
            f.flush()?;
            tracing::info!(rows = result.num_rows(), path = %path.display(), "wrote query result");
            Ok(())
        }
        None => {
            let text = format_batches(result, format)?;
            println!("{}", text.trim_end());
            Ok(())
        }
    }
}

async fn lake_command(uri: &str, cmd: LakeCommand) -> Result<()> {
    match cmd {
        LakeCommand::Init { embedding_dim } => {
            if embedding_dim <= 0 {
                bail!("--embedding-dim must be positive, got {embedding_dim}");
            }
            let opts =
                LakeOptions { schema: SchemaOptions { embedding_dim }, ..LakeOptions::from_env() };
            let lake = Lake::create(uri, opts).await?;
            println!(
                "lake ready at {} ({} tables, embedding dim {})",
                lake.uri(),
                TABLE_NAMES.len(),
                lake.schema_options().embedding_dim
            );
            Ok(())
        }
        LakeCommand::Info { schema } => {
            let lake = open(uri).await?;
            let snap = lake.snapshot().await?;
            println!("lake      {}", lake.uri());
            println!("version   {} (lineage commits)", snap.lake_version);
            println!("embedding {} floats", lake.schema_options().embedding_dim);
            println!();
            println!("{:<16} {:>8} {:>8} {:>7}", "table", "rows", "version", "schema");
            for table in TABLE_NAMES {
                let rows = lake.count_rows(table, None).await?;
                let ds = lake.dataset(table, None).await?;
                let arrow_schema = arrow::datatypes::Schema::from(ds.schema());
                let sv = schema_version_of(&arrow_schema)
                    .map(|(_, v)| format!("v{v}"))
                    .unwrap_or_else(|| "?".into());
                println!("{:<16} {:>8} {:>8} {:>7}", table, rows, snap.versions[*table], sv);
            }
            let tags = lake.tags().await?;
            if !tags.is_empty() {
                println!();
                for t in tags {
                    println!("tag {} (lake version {})", t.name, t.versions["lineage"]);
                }
            }
            if schema {
                for table in TABLE_NAMES {
                    println!("\n== {table}");
                    print!("{}", render_schema(lake.stored_schema(table)?.as_ref()));
                }
            }
            Ok(())
        }
        LakeCommand::Versions { table, limit } => {
            let lake = open(uri).await?;
            match table {
                Some(t) => {
                    if !TABLE_NAMES.contains(&t.as_str()) {
                        bail!(alldaynav_lake::LakeError::UnknownTable(t));
                    }
                    let versions = lake.versions(&t).await?;
                    let skip = limit.map_or(0, |n| versions.len().saturating_sub(n));
                    println!("{:>8}  committed_at", "version");
                    for v in versions.iter().skip(skip) {
                        println!("{:>8}  {}", v.version, format_micros(v.timestamp_micros));
                    }
                }
                None => {
                    // Lineage row i (from 0) was committed as lake version i + 2.
                    let lineage = lake.read_lineage(None).await?;
                    let skip = limit.map_or(0, |n| lineage.len().saturating_sub(n));
                    println!(
                        "{:>8}  {:<26} {:<18} {:<16} {:>6}  reads",
                        "lake", "committed_at", "job", "table@version", "rows"
                    );
                    for (i, l) in lineage.iter().enumerate().skip(skip) {
                        let lake_version = i + 2;
                        println!(
                            "{:>8}  {:<26} {:<18} {:<16} {:>6}  {}",
                            lake_version,
                            format_micros(l.committed_at.0),
                            l.job,
                            format!("{}@{}", l.table_name, l.table_version),
                            l.rows,
                            l.reads.join(",")
                        );
                    }
                    for t in lake.tags().await? {
                        println!("tag {} -> lake version {}", t.name, t.versions["lineage"]);
                    }
                }
            }
            Ok(())
        }
        LakeCommand::Tag { name } => {
            if name.parse::<u64>().is_ok() {
                bail!(
                    "tag `{name}` is a number, which `--as-of` reads as a lake version; use a name"
                );
            }
            let lake = open(uri).await?;
            let tag = lake.tag(&name).await?;
            println!("tagged lake version {} as `{}`", tag.versions["lineage"], tag.name);
            Ok(())
        }
        LakeCommand::Export { out, as_of: at } => {
            let lake = open(uri).await?;
            let snap = lake.resolve(&as_of(&at)).await?;
            let exported = lake.export_parquet(&out, &snap).await?;
            for e in exported {
                println!("{:<16} {:>8} rows  {}", e.table, e.rows, e.path.display());
            }
            Ok(())
        }
        LakeCommand::Check { json } => {
            let check = alldaynav_lake::check_lake(uri, &LakeOptions::from_env()).await?;
            if json {
                println!("{}", serde_json::to_string_pretty(&check)?);
            } else {
                print!("{}", render_check(&check));
            }
            let damaged: Vec<&str> =
                check.tables.iter().filter(|t| !t.is_good()).map(|t| t.table.as_str()).collect();
            if !damaged.is_empty() {
                bail!(
                    "{} damaged ({}); `alldaynav --lake {uri} lake repair` restores each to its last good version",
                    if damaged.len() == 1 {
                        "1 table is".to_string()
                    } else {
                        format!("{} tables are", damaged.len())
                    },
                    damaged.join(", ")
                );
            }
            Ok(())
        }
        LakeCommand::Repair => {
            let repairs = alldaynav_lake::repair_lake(uri, &LakeOptions::from_env()).await?;
            if repairs.is_empty() {
                println!("every table of {uri} is good; nothing to repair");
            }
            for r in &repairs {
                println!(
                    "{}: restored version {} as version {} (lost versions {:?}, {} rows; {} manifests moved aside)",
                    r.table,
                    r.restored_from,
                    r.new_version,
                    r.lost_versions,
                    r.rows_lost,
                    r.moved_aside.len()
                );
            }
            Ok(())
        }
        LakeCommand::Compact => {
            let lake = open(uri).await?;
            let commits = lake.compact().await?;
            for c in &commits {
                println!("compacted {} -> version {}", c.table, c.table_version);
            }
            println!("compacted {} tables of {}", commits.len(), lake.uri());
            Ok(())
        }
    }
}

/// `lake check`'s table: one line per table.
fn render_check(check: &alldaynav_lake::LakeCheck) -> String {
    use alldaynav_lake::TableState;
    let mut out =
        format!("lake {}\n\n{:<16} {:>7} {:>9}  state\n", check.uri, "table", "newest", "recorded");
    for t in &check.tables {
        let newest = t.newest.map_or("-".to_string(), |v| v.to_string());
        let state = match &t.state {
            TableState::Good => "good".to_string(),
            TableState::RolledBack => {
                format!(
                    "rolled back: lineage recorded version {}, newest left is {newest}",
                    t.recorded
                )
            }
            TableState::Unreadable { reason, last_readable } => format!(
                "unreadable: {reason}; last readable version {}",
                last_readable.map_or("none".to_string(), |v| v.to_string())
            ),
        };
        out.push_str(&format!("{:<16} {:>7} {:>9}  {state}\n", t.table, newest, t.recorded));
    }
    out
}

fn format_micros(us: i64) -> String {
    chrono::DateTime::from_timestamp_micros(us)
        .map(|d| d.format("%Y-%m-%dT%H:%M:%S%.3fZ").to_string())
        .unwrap_or_else(|| us.to_string())
}

async fn build_sample(
    uri: &str,
    seed: u64,
    force: bool,
) -> Result<alldaynav_jobs::SampleLakeSummary> {
    let local = !uri.contains("://");
    if local && Path::new(uri).exists() {
        let non_empty = std::fs::read_dir(uri)
            .with_context(|| format!("cannot read `{uri}`"))?
            .next()
            .is_some();
        if non_empty {
            if !force {
                bail!("`{uri}` already exists; pass --force to replace it or pick another --lake");
            }
            std::fs::remove_dir_all(uri).with_context(|| format!("cannot remove `{uri}`"))?;
        }
    }
    let lake = Lake::create(uri, LakeOptions::from_env()).await?;
    let ckpt_dir =
        if local { Path::new(uri).join("checkpoints") } else { PathBuf::from("checkpoints") };
    let job = SampleLakeJob::new(SampleLakeConfig { seed, ..Default::default() });
    Ok(job.run(&lake, &ckpt_dir).await?)
}

async fn demo(uri: &str, out: &Path, seed: u64) -> Result<()> {
    println!("== building the sample lake at {uri} (seed {seed})");
    let summary = build_sample(uri, seed, true).await?;
    for (t, n) in &summary.rows {
        println!("   {t:<16} {n:>6} rows");
    }
    let lake = open(uri).await?;
    lake.tag("demo-built").await?;
    let sql = LakeSql::new(&lake, &AsOf::Latest).await?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create `{}`", out.display()))?;
    for name in
        ["tables", "run_summary", "success_by_goal_source", "memory_evolution", "reward_breakdown"]
    {
        let result = sql.named(name).await?;
        println!("\n== query {name}");
        println!("{}", format_batches(&result, OutputFormat::Table)?.trim_end());
        let mut f = std::fs::File::create(out.join(format!("{name}.csv")))?;
        write_batches(&result, OutputFormat::Csv, &mut f)?;
    }
    let snap = lake.resolve(&AsOf::Tag("demo-built".into())).await?;
    let report = report(&lake, &snap, out).await?;
    println!("\n== report (Polars over the Parquet export)");
    println!("{}", std::fs::read_to_string(&report.markdown)?.trim_end());
    let parquet = out.join("parquet");
    println!(
        "\nParquet export of every table in {} (DuckDB: SELECT * FROM '{}/episodes/*.parquet')",
        parquet.display(),
        parquet.display()
    );
    for p in &report.plots {
        println!("plot: {}", p.display());
    }
    println!("query results as CSV in {}", out.display());
    Ok(())
}

/// Exports `snap` to OUT/parquet and writes the Polars report and plots into OUT.
async fn report(
    lake: &Lake,
    snap: &alldaynav_lake::Snapshot,
    out: &Path,
) -> Result<alldaynav_queries::Report> {
    let parquet = out.join("parquet");
    lake.export_parquet(&parquet, snap).await?;
    Ok(alldaynav_queries::write_report(&parquet, out)?)
}

/// `alldaynav augment --show`.
fn augment_show(show: bool, out: &Path, seed: u64, frames: usize) -> Result<()> {
    use rand::SeedableRng;
    anyhow::ensure!(show, "nothing to do: `alldaynav augment --show` writes the grid");
    let sim = alldaynav_sim::Simulator::new(
        alldaynav_sim::generate::training_scene(seed),
        alldaynav_sim::SimConfig::default(),
    )?;
    let images: Vec<image::RgbImage> = (0..sim.scene().objects.len())
        .filter_map(|k| sim.viewpoint(k))
        .take(frames)
        .map(|vp| sim.render_at([vp.x, vp.y, vp.yaw], false).0.to_image())
        .collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let cfg = alldaynav_jobs::augment::AugmentConfig::default();
    let grid = alldaynav_jobs::augment::augment_grid(&images, &cfg, 3, &mut rng);
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    grid.save(out).with_context(|| format!("writing {}", out.display()))?;
    println!(
        "{} frames x (original, {} augmentations alone, 3 combinations) -> {}",
        images.len(),
        alldaynav_jobs::augment::AugmentKind::ALL.len(),
        out.display()
    );
    Ok(())
}
