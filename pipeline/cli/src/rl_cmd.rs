//! `alldaynav reward` (the reward model over a run's transitions) and `alldaynav train cql`
//! (offline CQL + BC on a snapshot of the lake).
#![allow(clippy::print_stdout)] // commands print their results

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

/// Score a run's transitions with the reward model (similarity of the frame after each step
/// to the goal image; success, progress, step and collision rewards) and write every
/// component back to the transitions table. Scoring again gives the same rows.
///
/// Example: alldaynav reward --run pretrain-train-2000
#[derive(Debug, Args)]
pub struct RewardArgs {
    #[arg(long)]
    pub run: String,
    #[arg(long, default_value = "scene-clip")]
    pub embedder: String,
    /// A JSON file of `RewardConfig` fields (the paper's values by default).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

pub async fn reward(args: RewardArgs, lake: &alldaynav_lake::Lake) -> Result<()> {
    use alldaynav_jobs::reward::{RewardConfig, RewardJob};
    let config: RewardConfig = match &args.config {
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("{}: not a reward config", p.display()))?,
        None => RewardConfig::default(),
    };
    let embedder = alldaynav_models::load_embedder(&args.embedder, &candle_core::Device::Cpu)?;
    let job = RewardJob { config, embedder: embedder.as_ref() };
    let s = job.run(lake, &args.run).await?;
    println!(
        "scored {} transitions in {} episodes of {}: {} successful stops, total reward {:.2}, mean similarity {:.3}; {} without a goal image left as they were",
        s.transitions,
        s.episodes,
        s.run_id,
        s.successes,
        s.total_reward,
        s.mean_similarity,
        s.without_goal
    );
    Ok(())
}

#[derive(Debug, Args)]
pub struct CqlArgs {
    /// The snapshot: a tag or a lake version.
    #[arg(long)]
    pub from: String,
    #[arg(long)]
    pub steps: Option<u64>,
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub run_id: Option<String>,
    /// Only these runs' transitions (comma-separated; default every scored run).
    #[arg(long, value_delimiter = ',')]
    pub runs: Vec<String>,
    /// Start from this policy (a checkpoint id or a safetensors file; default the shipped
    /// data_samples/models/policy-tiny).
    #[arg(long)]
    pub init_from: Option<String>,
    /// A JSON file of `CqlConfig` fields; the flags apply on top of it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where the safetensors go (default LAKE/checkpoints for a folder lake).
    #[arg(long)]
    pub files: Option<PathBuf>,
    /// Stop after this step (with a checkpoint), as if killed; running again resumes.
    #[arg(long)]
    pub stop_after: Option<u64>,
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

pub async fn train_cql(args: CqlArgs, uri: &str) -> Result<()> {
    use alldaynav_jobs::cql::{CqlConfig, CqlJob};
    if crate::bench_train::reexec_with_threads(args.threads)? {
        return Ok(());
    }
    let mut cfg: CqlConfig = match &args.config {
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("{}: not a CqlConfig", p.display()))?,
        None => CqlConfig::default(),
    };
    cfg.from = args.from;
    cfg.steps = args.steps.unwrap_or(cfg.steps);
    cfg.seed = args.seed.unwrap_or(cfg.seed);
    cfg.run_id = args.run_id.unwrap_or(cfg.run_id);
    cfg.init_from = args.init_from.or(cfg.init_from);
    if !args.runs.is_empty() {
        cfg.runs = args.runs;
    }
    let (files, path_prefix) = crate::policy_cmd::checkpoint_files(args.files, uri)?;
    let lake = crate::commands::open(uri).await?;
    let job = CqlJob {
        config: cfg,
        files,
        path_prefix,
        shipped_policy: PathBuf::from(alldaynav_models::policy::SHIPPED_POLICY_DIR),
        device: alldaynav_models::device(&args.device)?,
        stop_after: args.stop_after,
        round: None,
    };
    let s = job.run(&lake).await?;
    let last = s.last.expect("at least one step");
    println!(
        "{}: CQL steps {}..{} on {} transitions in {:.0} s; last: TD {:.4}, conservative {:.4}, policy {:.4}, BC {:.4}, mean Q(data) {:.3}; policy checkpoint {} ({}), critic checkpoint {}; trained from {}",
        s.run_id,
        s.resumed_from_step,
        s.steps,
        s.transitions,
        s.seconds,
        last.td,
        last.conservative,
        last.policy,
        last.bc,
        last.q_data,
        s.policy_checkpoint,
        s.policy_path.display(),
        s.critic_checkpoint,
        s.trained_from.join(", ")
    );
    Ok(())
}
