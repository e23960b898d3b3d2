//! `alldaynav pretrain` and `alldaynav eval policy`: the VLA policy's pretraining and its
//! evaluation with ground-truth goal images.
#![allow(clippy::print_stdout)] // commands print their results

use std::path::PathBuf;

use alldaynav_jobs::pretrain::{PretrainConfig, PretrainJob};
use alldaynav_lake::{Lake, LakeOptions};
use anyhow::{Context, Result, bail};
use candle_core::Device;
use clap::Args;

/// `alldaynav pretrain`.
#[derive(Debug, Args)]
pub struct PretrainArgs {
    /// The snapshot to train from: a lake tag (as `pretrain-data` writes) or a lake version.
    #[arg(long)]
    pub from: Option<String>,
    #[arg(long)]
    pub steps: Option<u64>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Checkpoints are rows of this run; a run with checkpoints resumes from its last one.
    #[arg(long)]
    pub run_id: Option<String>,
    /// Start from these weights (a policy checkpoint id or a safetensors file).
    #[arg(long)]
    pub init_from: Option<String>,
    /// A JSON file of `PretrainConfig` fields; the flags apply on top of it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where the safetensors, loss CSV and curves go (default: LAKE/checkpoints for a
    /// folder lake; required for an s3:// lake).
    #[arg(long)]
    pub files: Option<PathBuf>,
    /// Also copy the final weights, config.json and training.json into this folder (the
    /// shipped checkpoint: data_samples/models/policy-tiny).
    #[arg(long)]
    pub ship: Option<PathBuf>,
    /// Stop after this step (with a checkpoint), as if interrupted; running again resumes.
    #[arg(long)]
    pub stop_after: Option<u64>,
    /// Compute threads (candle reads RAYON_NUM_THREADS once, so the command re-runs itself).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

/// Where a training command's checkpoint files go, and the prefix their rows' `path` gets:
/// `--files DIR` as given, else `LAKE/checkpoints` (lake-relative) for a folder lake.
pub fn checkpoint_files(files: Option<PathBuf>, uri: &str) -> Result<(PathBuf, String)> {
    Ok(match files {
        Some(f) => (f, String::new()),
        None if !uri.contains("://") => {
            (PathBuf::from(uri).join("checkpoints"), "checkpoints/".into())
        }
        None => bail!("--files DIR is needed for a lake at {uri} (checkpoint files are local)"),
    })
}

pub async fn pretrain(args: PretrainArgs, uri: &str) -> Result<()> {
    if crate::bench_train::reexec_with_threads(args.threads)? {
        return Ok(());
    }
    let mut cfg: PretrainConfig = match &args.config {
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("{}: not a PretrainConfig", p.display()))?,
        None => Default::default(),
    };
    cfg.from = args.from.unwrap_or(cfg.from);
    cfg.steps = args.steps.unwrap_or(cfg.steps);
    cfg.seed = args.seed.unwrap_or(cfg.seed);
    cfg.run_id = args.run_id.unwrap_or(cfg.run_id);
    cfg.init_from = args.init_from.or(cfg.init_from);
    let (files, path_prefix) = checkpoint_files(args.files, uri)?;
    let lake = crate::commands::open(uri).await?;
    let job = PretrainJob {
        config: cfg.clone(),
        files: files.clone(),
        path_prefix,
        device: alldaynav_models::device(&args.device)?,
        stop_after: args.stop_after,
    };
    let s = job.run(&lake).await?;
    println!(
        "{}: steps {}..{} ({} samples) in {:.0} s, {:.1} samples/s; final loss {:.4}; checkpoint {} at {}; trained from {}",
        s.run_id,
        s.resumed_from_step,
        s.steps,
        s.samples,
        s.seconds,
        s.samples_per_second,
        s.final_loss,
        s.checkpoint,
        s.checkpoint_path.display(),
        s.trained_from.join(", ")
    );
    println!("loss curve: {}", files.join(format!("{}-loss.png", s.run_id)).display());
    if let Some(dir) = args.ship {
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::copy(&s.checkpoint_path, dir.join("model.safetensors"))
            .with_context(|| format!("copying {}", s.checkpoint_path.display()))?;
        std::fs::write(dir.join("config.json"), serde_json::to_string_pretty(&cfg.policy)?)?;
        let training = serde_json::json!({
            "command": std::env::args().collect::<Vec<_>>().join(" "),
            "config": cfg,
            "summary": s,
        });
        std::fs::write(dir.join("training.json"), serde_json::to_string_pretty(&training)?)?;
        for ext in ["png", "svg", "csv"] {
            let from = files.join(format!("{}-loss.{ext}", s.run_id));
            std::fs::copy(&from, dir.join(format!("loss.{ext}")))
                .with_context(|| format!("copying {}", from.display()))?;
        }
        println!("shipped to {}", dir.display());
    }
    Ok(())
}

/// `alldaynav eval policy`.
#[derive(Debug, Args)]
pub struct EvalPolicyArgs {
    /// A policy folder (config.json, model.safetensors) or a checkpoint id of the lake's
    /// checkpoints table.
    #[arg(long, default_value = alldaynav_models::policy::SHIPPED_POLICY_DIR)]
    pub checkpoint: String,
    /// Comma-separated scenes.
    #[arg(long, default_value = "S1,S2,S3,S4,S5")]
    pub scenes: String,
    #[arg(long, default_value_t = 100)]
    pub episodes: u32,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Starts at least this far from the goal (geodesic, metres).
    #[arg(long, default_value_t = 1.5)]
    pub min_start_distance: f32,
    /// And at most this far (default: anywhere, the paper's protocol); e.g. 3 asks only for
    /// the last approach.
    #[arg(long)]
    pub max_start_distance: Option<f32>,
    /// Goal images are views of the goal object from this range of metres (e.g. `0.8-4`),
    /// like the memory keyframes a lifelong run retrieves, instead of its canonical
    /// viewpoint; the object covers at least 2% of the goal frame.
    #[arg(long, value_parser = parse_metre_range)]
    pub object_view_goals: Option<[f32; 2]>,
    /// Also run the blind random and heading-only baselines on the same episodes.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub baselines: bool,
    /// Also run the policy behind a bump reflex (method `policy+bump`: after a collision it
    /// turns in place for 2-5 steps, then the policy drives again).
    #[arg(long)]
    pub bump_recovery: bool,
    /// Comma-separated stop thresholds: each adds the method `policy@T` (and `policy+bump@T`
    /// with `--bump-recovery`), the same policy stopping when its stop probability is above
    /// T instead of its config's `stop_threshold`, on the same episodes. Calibrate on
    /// generated scenes (`--scenes train:9001,...`), not on S1-S5.
    #[arg(long, value_delimiter = ',')]
    pub stop_thresholds: Vec<f32>,
    /// Comma-separated similarities: each adds the methods `policy+simS` (and the bump and
    /// threshold variants), the same policy that also stops once the embedder's cosine
    /// between its current frame and the goal image reaches S (not in the paper: the reward
    /// model as a stop detector; S >= 0.75 makes every such stop a reward-model success).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub sim_stops: Vec<f32>,
    /// The blind baselines stop with this probability a step (0: never, so that their
    /// "passed the goal" compares with a policy's that does not stop either).
    #[arg(long, default_value_t = 0.02)]
    pub blind_stop_rate: f32,
    /// Reward-model success needs the embedder (scene-clip by default).
    #[arg(long, default_value = "scene-clip")]
    pub embedder: String,
    #[arg(long, default_value = "out/policy-eval")]
    pub out: PathBuf,
    /// Worker threads (each runs whole episodes) and compute threads per worker.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Do not write rows to the lake.
    #[arg(long)]
    pub no_lake: bool,
    /// A feature-policy folder (`alldaynav nav train --out DIR`): adds the methods `nav` (and
    /// `nav+bump`, `nav@T` with the options above). Give `--checkpoint none` to leave the VLA
    /// policy out.
    #[arg(long)]
    pub nav: Option<PathBuf>,
    /// The feature encoder of `--nav` (default: data_samples/models/nav-encoder).
    #[arg(long)]
    pub nav_encoder: Option<PathBuf>,
    /// Write every episode's top-down map with its trajectory into this folder.
    #[arg(long)]
    pub maps: Option<PathBuf>,
}

/// The `version` of policy checkpoint `id` in the lake; 0 for weights from a folder.
pub async fn checkpoint_version(lake: &alldaynav_lake::Lake, id: &str) -> Result<i64> {
    let row = alldaynav_jobs::checkpoints::policy_checkpoint(lake, id).await?;
    Ok(row.map_or(0, |r| r.version))
}

/// Loads a policy from a folder or a checkpoints-table id.
pub async fn load_policy(
    spec: &str,
    uri: &str,
    device: &Device,
) -> Result<(alldaynav_models::policy::VlaPolicy, String)> {
    let dir = std::path::Path::new(spec);
    if dir.is_dir() {
        let p = alldaynav_models::policy::load_policy_dir(dir, device)?;
        return Ok((p, spec.trim_end_matches('/').to_string()));
    }
    let lake = crate::commands::open(uri).await?;
    let Some(row) = alldaynav_jobs::checkpoints::policy_checkpoint(&lake, spec).await? else {
        bail!(
            "--checkpoint {spec}: neither a policy folder nor a policy checkpoint id in the lake at {uri} (see `alldaynav sql \"SELECT checkpoint_id FROM checkpoints\"`)"
        );
    };
    let cfg = alldaynav_jobs::checkpoints::checkpoint_policy_config(&row.metrics_json)
        .with_context(|| format!("checkpoint {spec}"))?;
    let path = if std::path::Path::new(&row.path).is_absolute() || uri.contains("://") {
        PathBuf::from(&row.path)
    } else {
        PathBuf::from(uri).join(&row.path)
    };
    let p = alldaynav_models::policy::load_policy_weights(&cfg, &path, device)?;
    Ok((p, row.checkpoint_id))
}

/// `LO-HI` metres, for clap.
fn parse_metre_range(s: &str) -> Result<[f32; 2], String> {
    let bad = || format!("`{s}`: expected a range of metres such as 0.8-4");
    let (lo, hi) = s.split_once('-').ok_or_else(bad)?;
    let (lo, hi): (f32, f32) =
        (lo.trim().parse().map_err(|_| bad())?, hi.trim().parse().map_err(|_| bad())?);
    if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo < hi) {
        return Err(bad());
    }
    Ok([lo, hi])
}

/// Whether `dir` holds a feature-policy checkpoint (its `config.json` names the encoder it
/// was trained on) rather than a VLA policy.
fn is_nav_policy_dir(dir: &std::path::Path) -> bool {
    std::fs::read_to_string(dir.join("config.json"))
        .ok()
        .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
        .is_some_and(|v| v.get("encoder_hash").is_some())
}

/// Loads a walking policy: a feature-policy folder (with the default encoder folder), or
/// what [`load_policy`] loads (a VLA folder or a checkpoints-table id).
pub async fn load_goal_policy(
    spec: &str,
    uri: &str,
    device: &Device,
) -> Result<(Box<dyn alldaynav_jobs::walker::GoalPolicy>, String)> {
    let dir = std::path::Path::new(spec);
    if dir.is_dir() && is_nav_policy_dir(dir) {
        let p = alldaynav_models::nav::NavPolicy::load_default_encoder(dir, device)
            .with_context(|| format!("the feature policy at {spec}"))?;
        return Ok((Box::new(p), spec.trim_end_matches('/').to_string()));
    }
    if !dir.is_dir() {
        // A feature-policy checkpoint of the lake (the online learner's folders).
        let lake = crate::commands::open(uri).await?;
        if let Some(row) = alldaynav_jobs::checkpoints::policy_checkpoint(&lake, spec).await?
            && alldaynav_jobs::checkpoints::is_nav_checkpoint(&row)
        {
            let lake_dir = std::path::Path::new(uri);
            let p =
                alldaynav_jobs::checkpoints::load_checkpoint_goal_policy(&row, lake_dir, device)
                    .with_context(|| format!("checkpoint {spec}"))?;
            return Ok((p, row.checkpoint_id));
        }
    }
    let (p, id) = load_policy(spec, uri, device).await?;
    Ok((Box::new(p), id))
}

pub async fn eval_policy(args: EvalPolicyArgs, uri: &str) -> Result<()> {
    use alldaynav_jobs::policy_eval::{
        Method, PolicyEvalConfig, PolicyEvalJob, write_policy_eval_report,
    };
    if crate::bench_train::reexec_with_threads(args.threads)? {
        return Ok(());
    }
    if let Some(s) = args.sim_stops.iter().find(|s| !(**s > -1.0 && **s <= 1.0)) {
        bail!("--sim-stops {s}: a similarity is a cosine in (-1, 1]");
    }
    for t in &args.stop_thresholds {
        alldaynav_models::policy::check_stop_threshold(*t)
            .map_err(|e| anyhow::anyhow!("--stop-thresholds {t}: {e}"))?;
    }
    let vla = if args.checkpoint == "none" {
        None
    } else {
        Some(load_policy(&args.checkpoint, uri, &alldaynav_models::device(&args.device)?).await?)
    };
    let nav = match &args.nav {
        Some(dir) => {
            let enc_dir = args
                .nav_encoder
                .clone()
                .unwrap_or_else(alldaynav_models::nav::NavEncoder::default_dir);
            let encoder = alldaynav_models::nav::NavEncoder::load(&enc_dir, &Device::Cpu)?;
            let p = alldaynav_models::nav::NavPolicy::load(dir, encoder)?;
            Some((p, dir.display().to_string().trim_end_matches('/').to_string()))
        }
        None => None,
    };
    let embedder = alldaynav_models::load_embedder(&args.embedder, &Device::Cpu)?;
    let mut methods = Vec::new();
    if let Some((p, ckpt)) = &nav {
        for stop_threshold in
            std::iter::once(None).chain(args.stop_thresholds.iter().map(|t| Some(*t)))
        {
            for bump_recovery in std::iter::once(false).chain(args.bump_recovery.then_some(true)) {
                methods.push(Method::Nav {
                    policy: p,
                    checkpoint: ckpt,
                    bump_recovery,
                    stop_threshold,
                });
            }
        }
    }
    for stop_threshold in std::iter::once(None)
        .chain(args.stop_thresholds.iter().map(|t| Some(*t)))
        .filter(|_| vla.is_some())
    {
        let (policy, checkpoint) = vla.as_ref().expect("filtered");
        for bump_recovery in std::iter::once(false).chain(args.bump_recovery.then_some(true)) {
            for sim_stop in std::iter::once(None).chain(args.sim_stops.iter().map(|s| Some(*s))) {
                methods.push(Method::Policy {
                    policy,
                    checkpoint,
                    bump_recovery,
                    sim_stop,
                    stop_threshold,
                });
            }
        }
    }
    if args.baselines {
        methods.extend([Method::Random, Method::HeadingOnly]);
    }
    if !(0.0..=1.0).contains(&args.blind_stop_rate) {
        bail!("--blind-stop-rate {} is a probability per step: give 0 to 1", args.blind_stop_rate);
    }
    let config = PolicyEvalConfig {
        scenes: args
            .scenes
            .split(',')
            .map(|s| s.trim().to_string())
            .filter(|s| !s.is_empty())
            .collect(),
        episodes: args.episodes,
        seed: args.seed,
        min_start_distance_m: args.min_start_distance,
        max_start_distance_m: args.max_start_distance,
        blind_stop_rate: args.blind_stop_rate,
        workers: args.workers,
        trajectory_maps: args.maps.clone(),
        goal_views: match args.object_view_goals {
            Some(distance_m) => {
                alldaynav_jobs::policy_eval::GoalViews::ObjectView { distance_m, min_share: 0.02 }
            }
            None => alldaynav_jobs::policy_eval::GoalViews::Viewpoint,
        },
        ..Default::default()
    };
    let job = PolicyEvalJob { config, methods, embedder: Some(embedder.as_ref()) };
    let lake =
        if args.no_lake { None } else { Some(Lake::create(uri, LakeOptions::from_env()).await?) };
    let r = job.run(lake.as_ref()).await?;
    write_policy_eval_report(&args.out, &r)?;
    println!(
        "{:<6} {:<13} {:>7} {:>9} {:>6} {:>7}",
        "scene", "method", "SR(gt)", "SR(rwd)", "SPL", "length"
    );
    for s in &r.scores {
        println!(
            "{:<6} {:<13} {:>7.2} {:>9.2} {:>6.3} {:>7.1}",
            s.scene, s.method, s.sr_gt, s.sr_reward, s.spl, s.mean_length
        );
    }
    println!(
        "{:<13} {:<18} {:>8} {:>7} {:>6} {:>7} {:>6} {:>8} {:>8} {:>10}",
        "method",
        "start",
        "episodes",
        "SR(gt)",
        "stops",
        "passed",
        "bumps",
        "start m",
        "final m",
        "closest m"
    );
    for b in &r.breakdown {
        println!(
            "{:<13} {:<18} {:>8} {:>7.2} {:>6.2} {:>7.2} {:>6.2} {:>8.2} {:>8.2} {:>10.2}",
            b.method,
            b.group,
            b.episodes,
            b.sr_gt,
            b.stop_rate,
            b.passed_goal_rate,
            b.collision_rate,
            b.mean_start_distance_m,
            b.mean_final_distance_m,
            b.mean_closest_distance_m
        );
    }
    println!("{:.0} s; report in {}", r.seconds, args.out.display());
    Ok(())
}
