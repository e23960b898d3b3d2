//! `alldaynav run` (the main job: the lifelong loop as two processes, held-out evaluations
//! while it runs, and a report) and `alldaynav loop explorer|optimiser` (the two processes
//! `run` starts; start them yourself to restart one, or to put them on other machines that
//! see the same lake).
#![allow(clippy::print_stdout)] // commands print their results

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use alldaynav_jobs::heldout::InstructionSet;
use alldaynav_jobs::lifelong::{
    EvalPoint, LifelongConfig, OptimiserJob, online_ema, run_episodes, write_lifelong_report,
};
use alldaynav_jobs::nav_eval::{GoalImages, HeldOutNavConfig, HeldOutNavJob};
use alldaynav_jobs::walker::{GoalPolicy, WalkingPolicy};
use alldaynav_lake::{Lake, LakeOptions};
use alldaynav_models::nav::NavPolicy;
use alldaynav_models::policy::{SHIPPED_POLICY_DIR, VlaPolicy, load_policy_dir};
use anyhow::{Context, Result, bail};
use candle_core::Device;
use clap::{Args, Subcommand};

/// `alldaynav run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    #[arg(long, default_value = "S1")]
    pub scene: String,
    /// Stop after this many explorer episodes in all (a resumed run counts its earlier ones).
    #[arg(long)]
    pub episodes: Option<u32>,
    /// ... or after this many minutes of this invocation (whichever comes first).
    #[arg(long)]
    pub minutes: Option<f64>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// The explorer's run id (default lifelong-SCENE); a run already in the lake resumes.
    #[arg(long)]
    pub run_id: Option<String>,
    /// Deterministic mode: the explorer waits for each update the optimiser owes.
    #[arg(long)]
    pub lockstep: bool,
    /// The policy's walks (explorer and held-out) behind a bump reflex: after a collision it
    /// turns in place for 2-5 steps (not in the paper; `explore.bump_recovery`).
    #[arg(long)]
    pub bump_recovery: bool,
    /// What walks (explorer and held-out) and what the optimiser trains: `vla`, the paper's
    /// VLA policy (policy-tiny) by CQL + BC; `nav`, the feature policy
    /// (data_samples/models/nav-policy) by hindsight BC. Default: the config's (`vla`).
    #[arg(long, value_parser = parse_walking_policy)]
    pub policy: Option<WalkingPolicy>,
    /// With `--policy nav`: walk with the feature policy in this folder instead of the
    /// shipped one (e.g. a hindsight round's checkpoint, `alldaynav nav train
    /// --hindsight-run`).
    #[arg(long)]
    pub nav_policy: Option<PathBuf>,
    /// Run the explorer alone: memory, self-instruction and rewards, but no optimiser.
    #[arg(long)]
    pub no_learn: bool,
    /// Each evaluation point also walks the held-out instructions to ground-truth goal
    /// images (the policy alone, beside the run's retrieved goals).
    #[arg(long)]
    pub eval_policy_alone: bool,
    /// Held-out evaluation every this many minutes (besides the start and the end).
    #[arg(long)]
    pub eval_every: Option<f64>,
    /// Held-out instructions per evaluation (the paper's 100).
    #[arg(long)]
    pub eval_instructions: Option<u32>,
    /// The held-out set: `standard` (the 100) or `ambiguous` (the complex ambiguous ones).
    #[arg(long, value_parser = parse_instruction_set)]
    pub eval_set: Option<InstructionSet>,
    /// A JSON file of `LifelongConfig` fields; the flags apply on top of it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The report folder (default out/run/RUN_ID).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long, default_value = "scene-clip")]
    pub embedder: String,
    #[arg(long, default_value = "builtin")]
    pub vlm: String,
}

/// `alldaynav loop`.
#[derive(Debug, Subcommand)]
pub enum LoopCommand {
    /// The explorer process: self-instruction, hybrid goals, the policy's episodes with
    /// online rewards, the memory; takes up each new checkpoint of the optimiser. Resumes
    /// the run when the lake has it.
    Explorer(LoopArgs),
    /// The optimiser process: one CQL + BC update per 100 new environment steps of the
    /// explorer, trained on the lake's transitions, published as checkpoints. Resumes from
    /// its last checkpoint.
    Optimiser(LoopArgs),
}

#[derive(Debug, Args)]
pub struct LoopArgs {
    /// The run's config (`alldaynav run` writes the resolved one to OUT/config.json).
    #[arg(long)]
    pub config: PathBuf,
    /// Explorer: begin no episode after this many minutes (default the config's).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Optimiser: stop once this file exists and no update is owed.
    #[arg(long)]
    pub stop_file: Option<PathBuf>,
    /// Optimiser: stop after this many rounds.
    #[arg(long)]
    pub max_rounds: Option<u64>,
    /// Explorer: at each of the config's `eval_at_episodes`, wait for the supervisor's
    /// `evaluated-epNNNN` file in this folder (`alldaynav run` passes its report folder).
    #[arg(long)]
    pub evaluations_dir: Option<PathBuf>,
    #[arg(long, default_value = "scene-clip")]
    pub embedder: String,
    #[arg(long, default_value = "builtin")]
    pub vlm: String,
    /// Compute threads (candle reads RAYON_NUM_THREADS once, so the command re-runs itself).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
}

fn read_config(path: &Path) -> Result<LifelongConfig> {
    serde_json::from_str(
        &std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("{}: not a LifelongConfig", path.display()))
}

/// The shipped pretrained policy (the loop's start).
fn shipped_policy() -> Result<VlaPolicy> {
    let dir = alldaynav_models::repo_root().join(SHIPPED_POLICY_DIR);
    load_policy_dir(&dir, &Device::Cpu)
        .with_context(|| format!("the shipped policy at {}", dir.display()))
}

/// The feature policy in `dir` (the shipped one when `None`) with the default encoder.
fn nav_policy(dir: Option<&Path>) -> Result<NavPolicy> {
    let dir = dir.map_or_else(NavPolicy::default_dir, Path::to_path_buf);
    NavPolicy::load_default_encoder(&dir, &Device::Cpu)
        .with_context(|| format!("the feature policy at {}", dir.display()))
}

/// The policy a run starts from, by the config's `policy` (and `nav_policy`).
fn starting_policy(config: &LifelongConfig) -> Result<Box<dyn GoalPolicy>> {
    Ok(match config.policy {
        WalkingPolicy::Vla => Box::new(shipped_policy()?),
        WalkingPolicy::Nav => Box::new(nav_policy(config.nav_policy.as_deref())?),
    })
}

pub fn parse_walking_policy(name: &str) -> Result<WalkingPolicy, String> {
    WalkingPolicy::from_name(name)
        .ok_or_else(|| format!("unknown policy `{name}`; the policies are vla and nav"))
}

/// The lake folder of a local lake (checkpoint files live under it).
fn lake_dir(uri: &str) -> Result<PathBuf> {
    if uri.contains("://") {
        bail!(
            "the lifelong loop keeps checkpoint files beside the lake: use a local lake folder (--lake DIR), not {uri}"
        );
    }
    Ok(PathBuf::from(uri))
}

/// The environment variable through which `run` tells its children its process id.
const SUPERVISOR_PID_ENV: &str = "ALLDAYNAV_SUPERVISOR_PID";

/// A child of `run` ends when `run` does: a watcher thread exits the process once its parent
/// is no longer the supervisor that started it (killed with SIGKILL, the child is re-parented).
/// An orphaned optimiser would otherwise publish the same checkpoint ids as the one a resumed
/// run starts. Ending here is what a SIGKILL of the child would do: the lake's commits are
/// atomic and the next run resumes from them. Started by hand (no supervisor), nothing watches.
#[cfg(unix)]
fn end_with_supervisor() -> Result<()> {
    let Some(value) = std::env::var_os(SUPERVISOR_PID_ENV) else { return Ok(()) };
    let supervisor: u32 = value
        .to_str()
        .and_then(|v| v.parse().ok())
        .with_context(|| format!("{SUPERVISOR_PID_ENV}={value:?} is not a process id"))?;
    let gone = move || std::os::unix::process::parent_id() != supervisor;
    if gone() {
        bail!(
            "the `run` process {supervisor} that started this one has ended; start `run` again to resume"
        );
    }
    std::thread::Builder::new().name("supervisor-watch".into()).spawn(move || {
        loop {
            // A thread of its own, not a tokio worker: blocking here is the point.
            #[allow(clippy::disallowed_methods)]
            std::thread::sleep(Duration::from_millis(200));
            if gone() {
                tracing::error!(supervisor, "the `run` process ended: ending this one with it");
                std::process::exit(3);
            }
        }
    })?;
    Ok(())
}

#[cfg(not(unix))]
fn end_with_supervisor() -> Result<()> {
    Ok(())
}

pub async fn loop_command(cmd: LoopCommand, uri: &str) -> Result<()> {
    end_with_supervisor()?;
    let args = match &cmd {
        LoopCommand::Explorer(a) | LoopCommand::Optimiser(a) => a,
    };
    if crate::bench_train::reexec_with_threads(args.threads)? {
        return Ok(());
    }
    let config = read_config(&args.config)?.resolved();
    config.check()?;
    let dir = lake_dir(uri)?;
    let lake = Lake::create(uri, LakeOptions::from_env()).await?;
    match cmd {
        LoopCommand::Explorer(args) => {
            let embedder = alldaynav_models::load_embedder(&args.embedder, &Device::Cpu)?;
            let vlm = alldaynav_models::load_vlm(&args.vlm, &Device::Cpu)?;
            let optimiser_run = config.optimiser_run();
            let minutes = args.minutes.or(config.minutes);
            let initial = starting_policy(&config)?;
            let actor =
                alldaynav_jobs::explore::Actor::Learning(alldaynav_jobs::explore::Following {
                    initial: initial.as_ref(),
                    takes_checkpoints: config.policy.trained_online(),
                    device: &Device::Cpu,
                    optimiser_run: &optimiser_run,
                    lake_dir: &dir,
                    lockstep_update_every: (config.lockstep && config.learn)
                        .then_some(config.update_every),
                    poll: config.poll(),
                    holds: args.evaluations_dir.as_deref().map(|dir| {
                        alldaynav_jobs::explore::EvaluationHolds {
                            points: &config.eval_at_episodes,
                            dir,
                        }
                    }),
                });
            let job = alldaynav_jobs::explore::ExploreJob {
                config: config.explore.clone(),
                embedder: embedder.as_ref(),
                vlm: vlm.as_ref(),
                actor,
                resume: true,
                deadline: minutes.map(|m| Instant::now() + Duration::from_secs_f64(m * 60.0)),
            };
            let s = job.run(&lake).await?;
            println!(
                "explorer {}: {} episodes, {} transitions, {} ground-truth successes, {} successful stops by the reward model; memory {} entries",
                config.run_id,
                s.episodes,
                s.transitions,
                s.successes,
                s.reward_successes,
                s.memory_entries
            );
        }
        LoopCommand::Optimiser(args) => {
            let job = OptimiserJob {
                config: config.clone(),
                files: dir.join("checkpoints"),
                path_prefix: "checkpoints/".into(),
                shipped_policy: alldaynav_models::repo_root().join(SHIPPED_POLICY_DIR),
                device: Device::Cpu,
                stop_file: args.stop_file,
                max_rounds: args.max_rounds,
            };
            let s = job.run(&lake).await?;
            println!(
                "optimiser {}: {} rounds, {} updates paid ({} dropped), {} gradient steps; last checkpoint {}",
                config.optimiser_run(),
                s.rounds,
                s.updates_paid,
                s.updates_dropped,
                s.gradient_steps,
                s.last_checkpoint.as_deref().unwrap_or("none")
            );
        }
    }
    Ok(())
}

/// A child process of `run`, its log file, and what it is.
struct Worker {
    name: &'static str,
    child: Child,
    log: PathBuf,
}

fn spawn(name: &'static str, uri: &str, extra: &[String], out: &Path) -> Result<Worker> {
    let log = out.join(format!("{name}.log"));
    let file =
        std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.arg("--lake").arg(uri).arg("loop").arg(name).args(extra);
    cmd.env("RAYON_NUM_THREADS", "1")
        .env(SUPERVISOR_PID_ENV, std::process::id().to_string())
        .env(
            "ALLDAYNAV_LOG",
            std::env::var("ALLDAYNAV_LOG").unwrap_or_else(|_| crate::DEFAULT_LOG.into()),
        )
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file);
    let child = cmd.spawn().with_context(|| format!("starting the {name} process"))?;
    Ok(Worker { name, child, log })
}

fn tail(path: &Path) -> String {
    let s = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(5)..].join("\n")
}

/// The evaluator of `run`: the current checkpoint on the held-out instructions.
struct Evaluator {
    config: LifelongConfig,
    embedder: Box<dyn alldaynav_models::ImageTextEmbedder>,
    vlm: Box<dyn alldaynav_models::vlm::Vlm>,
    shipped: Box<dyn GoalPolicy>,
    dir: PathBuf,
    t0: Instant,
}

impl Evaluator {
    async fn evaluate(&self, lake: &Lake) -> Result<EvalPoint> {
        let row = if self.config.policy.trained_online() {
            alldaynav_jobs::checkpoints::latest_policy_checkpoint(
                lake,
                &self.config.optimiser_run(),
            )
            .await?
        } else {
            None
        };
        let loaded;
        let (policy, checkpoint, version): (&dyn GoalPolicy, String, i64) = match &row {
            Some(r) => {
                loaded = alldaynav_jobs::checkpoints::load_checkpoint_goal_policy(
                    r,
                    &self.dir,
                    &Device::Cpu,
                )?;
                (loaded.as_ref(), r.checkpoint_id.clone(), r.version)
            }
            None => (self.shipped.as_ref(), "pretrained".to_string(), 0),
        };
        let minutes = self.t0.elapsed().as_secs_f64() / 60.0;
        let episodes = run_episodes(lake, &self.config.run_id).await?.len() as u64;
        let config = HeldOutNavConfig {
            scene: self.config.scene.clone(),
            memory_run: self.config.run_id.clone(),
            instructions: self.config.eval_instructions,
            instruction_set: self.config.eval_set,
            seed: self.config.seed,
            max_steps: self.config.explore.max_steps,
            goal: self.config.explore.goal,
            reward: self.config.explore.reward.clone(),
            cross_episode_memory: !self.config.explore.memory.clear_each_episode,
            object_map: self.config.explore.object_map,
            bump_recovery: self.config.explore.bump_recovery,
            goal_images: GoalImages::Retrieved,
        };
        let job = HeldOutNavJob {
            config: config.clone(),
            policy,
            checkpoint: checkpoint.clone(),
            method: self.config.method.clone(),
            embedder: self.embedder.as_ref(),
            vlm: self.vlm.as_ref(),
            write: true,
        };
        let (score, _) = job.run(lake).await?;
        let policy_alone = if self.config.eval_policy_alone {
            let job = HeldOutNavJob {
                config: HeldOutNavConfig { goal_images: GoalImages::GroundTruth, ..config },
                policy,
                checkpoint,
                method: GoalImages::GroundTruth.method(&self.config.method),
                embedder: self.embedder.as_ref(),
                vlm: self.vlm.as_ref(),
                write: true,
            };
            Some(job.run(lake).await?.0)
        } else {
            None
        };
        Ok(EvalPoint { minutes, episodes, policy_version: version, score, policy_alone })
    }
}

pub async fn run(args: RunArgs, uri: &str) -> Result<()> {
    let mut config = match &args.config {
        Some(p) => read_config(p)?,
        None => LifelongConfig::default(),
    };
    config.scene = args.scene.clone();
    config.run_id = args.run_id.clone().unwrap_or_else(|| format!("lifelong-{}", args.scene));
    config.seed = args.seed.unwrap_or(config.seed);
    config.episodes =
        args.episodes.unwrap_or(if args.minutes.is_some() { u32::MAX } else { config.episodes });
    config.minutes = args.minutes.or(config.minutes);
    config.lockstep |= args.lockstep;
    config.explore.bump_recovery |= args.bump_recovery;
    config.policy = args.policy.unwrap_or(config.policy);
    config.learn &= !args.no_learn;
    if args.nav_policy.is_some() {
        config.nav_policy = args.nav_policy.clone();
    }
    config.eval_policy_alone |= args.eval_policy_alone;
    config.eval_every_minutes = args.eval_every.unwrap_or(config.eval_every_minutes);
    config.eval_instructions = args.eval_instructions.unwrap_or(config.eval_instructions);
    config.eval_set = args.eval_set.unwrap_or(config.eval_set);
    let config = config.resolved();
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from("out/run").join(&config.run_id));
    let r = run_lifelong(&config, uri, &args.embedder, &args.vlm, &out).await?;
    let (first, last) = (&r.evals[0].score, &r.evals[r.evals.len() - 1].score);
    println!(
        "{}: {:.1} min; held-out SR (ground truth) {:.2} -> {:.2}, SR (reward) {:.2} -> {:.2}, SPL {:.3} -> {:.3}, length {:.0} -> {:.0}; lake tagged {}; report {}",
        config.run_id,
        r.wall_seconds / 60.0,
        first.sr_gt,
        last.sr_gt,
        first.sr_reward,
        last.sr_reward,
        first.spl,
        last.spl,
        first.mean_length,
        last.mean_length,
        r.tag,
        out.join("report.md").display()
    );
    Ok(())
}

/// What a lifelong run did: its held-out evaluations (the first before anything ran, the
/// last at the end), its wall time and the lake tag its data ends at.
pub struct LifelongOutcome {
    pub evals: Vec<EvalPoint>,
    pub wall_seconds: f64,
    pub tag: String,
}

/// A lifelong run with a resolved `config` on the lake at `uri`: the explorer and (when the
/// config learns) the optimiser as child processes, held-out evaluations as it runs, and the
/// report in `out`.
pub async fn run_lifelong(
    config: &LifelongConfig,
    uri: &str,
    embedder: &str,
    vlm: &str,
    out: &Path,
) -> Result<LifelongOutcome> {
    let config = config.clone();
    config.check()?;
    let dir = lake_dir(uri)?;
    let out = out.to_path_buf();
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let config_path = out.join("config.json");
    std::fs::write(&config_path, serde_json::to_string_pretty(&config)?)?;
    let stop_file = out.join("optimiser.stop");
    let _ = std::fs::remove_file(&stop_file);
    // An evaluation point is released by this supervisor only: a resumed run scores again
    // the points it has passed (once, at its first look) and releases them then.
    for &p in &config.eval_at_episodes {
        let _ = std::fs::remove_file(alldaynav_jobs::explore::evaluated_file(&out, p));
    }
    let lake = Lake::create(uri, LakeOptions::from_env()).await?;
    let t0 = Instant::now();
    let evaluator = Evaluator {
        config: config.clone(),
        embedder: alldaynav_models::load_embedder(embedder, &Device::Cpu)?,
        vlm: alldaynav_models::load_vlm(vlm, &Device::Cpu)?,
        shipped: starting_policy(&config)?,
        dir: dir.clone(),
        t0,
    };
    alldaynav_jobs::gallery::ensure_gallery(&lake, evaluator.embedder.as_ref()).await?;
    let cfg_arg = config_path.to_string_lossy().to_string();
    let optimiser_args =
        ["--config".into(), cfg_arg.clone(), "--stop-file".into(), stop_file.display().to_string()];
    // The feature policy's optimiser starts before the start's evaluation: it makes its
    // replay meanwhile (minutes), so that its first round is ready when the explorer starts.
    let optimiser_first = config.learn && config.policy == WalkingPolicy::Nav;
    let mut workers = Vec::new();
    if optimiser_first {
        workers.push(spawn("optimiser", uri, &optimiser_args, &out)?);
    }
    let mut evals = Vec::new();
    // The start: the current checkpoint (pretrained on a new run) before anything runs.
    let e = evaluator.evaluate(&lake).await?;
    print_eval(&e);
    evals.push(e);

    let mut explorer_args = vec!["--config".to_string(), cfg_arg.clone()];
    if let Some(m) = config.minutes {
        explorer_args.extend(["--minutes".into(), format!("{m}")]);
    }
    explorer_args.extend(["--embedder".into(), embedder.into(), "--vlm".into(), vlm.into()]);
    if !config.eval_at_episodes.is_empty() {
        explorer_args.extend(["--evaluations-dir".into(), out.display().to_string()]);
    }
    workers.insert(0, spawn("explorer", uri, &explorer_args, &out)?);
    if config.learn && !optimiser_first {
        workers.push(spawn("optimiser", uri, &optimiser_args, &out)?);
    }
    let logs: Vec<String> = workers.iter().map(|w| w.log.display().to_string()).collect();
    println!(
        "{}: {} started (logs {}); report in {}",
        config.run_id,
        if config.learn { "explorer and optimiser" } else { "explorer (no online learning)" },
        logs.join(" and "),
        out.display()
    );
    let target = if config.episodes == u32::MAX { 0 } else { config.episodes as u64 };
    let bar = alldaynav_jobs::progress::bar(target, "lifelong (episodes)");
    let mut next_eval = config.eval_every_minutes;
    let mut at_episodes = config.eval_at_episodes.clone();
    at_episodes.sort_unstable();
    let mut explorer_done = false;
    let outcome: Result<()> = loop {
        tokio::time::sleep(Duration::from_secs(2)).await;
        let eps = run_episodes(&lake, &config.run_id).await?;
        if let Some(m) = online_ema(&eps, config.ema_rate).last() {
            bar.set_position(eps.len() as u64);
            bar.set_message(format!(
                "EMA SR {:.2} SPL {:.2} len {:.0}; policy v{}",
                m.1,
                m.2,
                m.3,
                eps.last().map_or(0, |e| e.policy_version)
            ));
        }
        let mut failed = None;
        for w in workers.iter_mut() {
            if let Some(status) = w.child.try_wait()? {
                if !status.success() {
                    failed = Some(format!(
                        "the {} process failed ({status}); its log {} ends:\n{}",
                        w.name,
                        w.log.display(),
                        tail(&w.log)
                    ));
                } else if w.name == "explorer" && !explorer_done {
                    explorer_done = true;
                    // The optimiser pays what is still owed, then stops.
                    std::fs::write(&stop_file, b"explorer finished\n")?;
                }
            }
        }
        if let Some(msg) = failed {
            std::fs::write(&stop_file, b"stopping\n")?;
            for w in workers.iter_mut() {
                let _ = w.child.kill();
                let _ = w.child.wait();
            }
            break Err(anyhow::anyhow!(
                "{msg}\nwhat was committed stays in the lake; run the same command again to resume"
            ));
        }
        if workers.iter_mut().all(|w| matches!(w.child.try_wait(), Ok(Some(_)))) {
            break Ok(());
        }
        let completed = eps.len() as u64;
        let episode_point =
            alldaynav_jobs::lifelong::episode_point_due(&mut at_episodes, completed);
        if (episode_point
            || config.eval_every_minutes > 0.0 && t0.elapsed().as_secs_f64() / 60.0 >= next_eval)
            && !explorer_done
        {
            let e = evaluator.evaluate(&lake).await?;
            // A hidden bar (no terminal) prints nothing, so say it plainly then.
            if bar.is_hidden() {
                print_eval(&e);
            } else {
                bar.println(eval_line(&e));
            }
            evals.push(e);
            if !episode_point {
                next_eval += config.eval_every_minutes;
            }
        }
        if episode_point {
            // The explorer holds at these points until they are scored.
            for &p in config.eval_at_episodes.iter().filter(|&&p| p <= completed) {
                std::fs::write(alldaynav_jobs::explore::evaluated_file(&out, p), b"scored\n")?;
            }
        }
    };
    bar.finish_and_clear();
    outcome?;
    // The snapshot the run's data ends at, to re-train from (`train cql --from TAG`).
    let n = run_episodes(&lake, &config.run_id).await?.len();
    let tag = alldaynav_lake::tag_name(&format!("{}-ep{n:04}", config.run_id));
    if !lake.tags().await?.iter().any(|t| t.name == tag) {
        lake.tag(&tag).await?;
    }
    let e = evaluator.evaluate(&lake).await?;
    print_eval(&e);
    evals.push(e);
    let wall = t0.elapsed().as_secs_f64();
    write_lifelong_report(&lake, &config, &evals, wall, Some(&tag), &out).await?;
    Ok(LifelongOutcome { evals, wall_seconds: wall, tag })
}

fn eval_line(e: &EvalPoint) -> String {
    let alone = e.policy_alone.as_ref().map_or(String::new(), |a| {
        format!(
            "; to ground-truth goal images (policy alone, {} instructions): SR gt {:.2}, SPL {:.3}",
            a.episodes, a.sr_gt, a.spl
        )
    });
    format!(
        "held-out at {:.1} min ({} episodes, policy v{}, {} instructions): SR gt {:.2}, SR reward {:.2}, SPL {:.3}, length {:.1} ({:.0} s){alone}",
        e.minutes,
        e.episodes,
        e.policy_version,
        e.score.episodes,
        e.score.sr_gt,
        e.score.sr_reward,
        e.score.spl,
        e.score.mean_length,
        e.score.seconds
    )
}

fn print_eval(e: &EvalPoint) {
    println!("{}", eval_line(e));
}

/// A held-out set by name, for clap.
pub fn parse_instruction_set(name: &str) -> Result<InstructionSet, String> {
    InstructionSet::from_name(name).ok_or_else(|| {
        let known: Vec<&str> = InstructionSet::ALL.iter().map(|s| s.name()).collect();
        format!("unknown held-out set `{name}`; the sets are {}", known.join(", "))
    })
}

/// `alldaynav eval heldout`.
#[derive(Debug, Args)]
pub struct EvalHeldOutArgs {
    #[arg(long, default_value = "S1")]
    pub scene: String,
    /// The run whose memory grounds the instructions.
    #[arg(long)]
    pub run: String,
    /// A policy folder (the VLA policy's, or the feature policy's such as
    /// data_samples/models/nav-policy) or a policy checkpoint id of the lake.
    #[arg(long, default_value = SHIPPED_POLICY_DIR)]
    pub checkpoint: String,
    /// Walk to ground-truth goal images of each instruction's goal region (the policy
    /// alone) instead of the run's retrieved goals.
    #[arg(long)]
    pub ground_truth_goals: bool,
    /// Held-out instructions (the first N of the set).
    #[arg(long, default_value_t = 100)]
    pub instructions: u32,
    /// The held-out set: `standard` (the 100) or `ambiguous` (the complex ambiguous ones).
    #[arg(long, default_value = "standard", value_parser = parse_instruction_set)]
    pub set: InstructionSet,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, default_value = "scene-clip")]
    pub embedder: String,
    #[arg(long, default_value = "builtin")]
    pub vlm: String,
    /// Also write `outcomes.csv` and `score.json` here.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub async fn eval_heldout(args: EvalHeldOutArgs, uri: &str) -> Result<()> {
    let (policy, checkpoint) =
        crate::policy_cmd::load_goal_policy(&args.checkpoint, uri, &Device::Cpu).await?;
    let goal_images =
        if args.ground_truth_goals { GoalImages::GroundTruth } else { GoalImages::Retrieved };
    let lake = crate::commands::open(uri).await?;
    let embedder = alldaynav_models::load_embedder(&args.embedder, &Device::Cpu)?;
    let vlm = alldaynav_models::load_vlm(&args.vlm, &Device::Cpu)?;
    let job = HeldOutNavJob {
        config: HeldOutNavConfig {
            scene: args.scene.clone(),
            memory_run: args.run.clone(),
            instructions: args.instructions,
            instruction_set: args.set,
            seed: args.seed,
            goal_images,
            ..Default::default()
        },
        policy: policy.as_ref(),
        checkpoint,
        method: goal_images.method("heldout"),
        embedder: embedder.as_ref(),
        vlm: vlm.as_ref(),
        write: true,
    };
    let (s, outcomes) = job.run(&lake).await?;
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut csv = String::from(
            "instruction_id,category,goal_source,goal_id,retrieval_correct,stopped,success_reward,success_gt,spl,length,goal_target_share,start_to_goal_m,end_to_goal_m,frames_in_region\n",
        );
        let opt = |x: Option<f32>| x.map(|v| format!("{v:.3}")).unwrap_or_default();
        for o in &outcomes {
            csv.push_str(&format!(
                "{},{},{},{},{},{},{},{},{:.4},{},{},{},{},{}\n",
                o.instruction_id,
                o.category,
                o.goal_source,
                o.goal_id,
                o.retrieval_correct,
                o.stopped,
                o.success_reward,
                o.success_gt,
                o.spl,
                o.length,
                opt(o.goal_target_share),
                opt(o.start_to_goal_m),
                opt(o.end_to_goal_m),
                o.frames_in_region
            ));
        }
        std::fs::write(dir.join("outcomes.csv"), csv)?;
        std::fs::write(dir.join("score.json"), serde_json::to_string_pretty(&s)?)?;
    }
    println!(
        "{} on {} ({} instructions, memory of {}): SR (reward) {:.2}, SR (ground truth) {:.2}, retrieval-aware SR {:.2}, retrieval accuracy {:.2}, SPL {:.3}, length {:.1} in {:.0} s",
        s.checkpoint,
        args.scene,
        s.episodes,
        args.run,
        s.sr_reward,
        s.sr_gt,
        s.sr_retrieval_aware,
        s.retrieval_accuracy,
        s.spl,
        s.mean_length,
        s.seconds
    );
    Ok(())
}
