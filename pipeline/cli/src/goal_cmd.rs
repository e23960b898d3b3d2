//! Self-instruction, goal retrieval, the gallery and the held-out instruction sets.
#![allow(clippy::print_stdout)] // commands print their results

use std::path::PathBuf;

use alldaynav_jobs::gallery::{GalleryBuildConfig, build_gallery, ensure_gallery, load_gallery};
use alldaynav_jobs::goal::{GoalConfig, HybridGoalRetriever, MemorySnapshot};
use alldaynav_jobs::retrieval_eval::{
    RetrievalEvalConfig, RetrievalEvalJob, SelectorCalibrationConfig, SelectorCalibrationJob,
    reliability_markdown, write_retrieval_report,
};
use alldaynav_jobs::self_instruction::{SelfInstructionConfig, SelfInstructionJob};
use alldaynav_lake::Lake;
use anyhow::{Context, Result};
use candle_core::Device;
use clap::Subcommand;
use rand::SeedableRng;

#[derive(Debug, Subcommand)]
pub enum HeldoutCommand {
    /// Write the held-out instruction sets of every evaluation scene, with their ground-truth
    /// goal regions: the standard 100 (`<scene>.jsonl`) and the complex ambiguous ones
    /// (`ambiguous/<scene>.jsonl`).
    ///
    /// Example: alldaynav heldout write --out data_samples/heldout
    Write {
        #[arg(long, default_value = "data_samples/heldout")]
        out: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
pub enum GalleryCommand {
    /// Render the gallery (studio photos of every object category) into a folder.
    ///
    /// Example: alldaynav gallery build --out data_samples/gallery
    Build {
        #[arg(long, default_value = "data_samples/gallery")]
        out: PathBuf,
        #[arg(long, default_value_t = 3)]
        per_category: usize,
    },
    /// Embed a gallery folder and write it to the lake's gallery table (upsert by id).
    ///
    /// Example: alldaynav gallery load
    Load {
        #[arg(long, default_value = "data_samples/gallery")]
        dir: PathBuf,
        #[arg(long, default_value = "scene-clip")]
        embedder: String,
    },
}

/// Arguments of `alldaynav instruct`.
#[derive(Debug, clap::Args)]
pub struct InstructArgs {
    /// Run the round belongs to.
    #[arg(long)]
    pub run: String,
    /// Episode index the round is written before (for the every-10-episodes schedule).
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    #[arg(long, default_value = "builtin")]
    pub vlm: String,
    /// Write a round even if none is due.
    #[arg(long)]
    pub force: bool,
}

/// Arguments of `alldaynav explore`.
#[derive(Debug, clap::Args)]
pub struct ExploreArgs {
    #[arg(long, default_value = "S1")]
    pub scene: String,
    #[arg(long, default_value_t = 20)]
    pub episodes: u32,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, default_value = "explore")]
    pub run: String,
    #[arg(long, default_value = "scene-clip")]
    pub embedder: String,
    #[arg(long, default_value = "builtin")]
    pub vlm: String,
    /// A JSON file of `ExploreConfig` fields (unknown fields refused); the flags above
    /// apply on top of it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Let the policy walk (a policy folder such as data_samples/models/policy-tiny or the
    /// feature policy's data_samples/models/nav-policy, or a policy checkpoint id of the
    /// lake): it gets the goal image, and every step becomes a transition with its rewards.
    /// Default: the simulator's expert walks (frames only).
    #[arg(long)]
    pub policy: Option<String>,
}

/// Arguments of `alldaynav goal`.
#[derive(Debug, clap::Args)]
pub struct GoalArgs {
    /// The instruction, e.g. "I need to wash my hands".
    pub instruction: String,
    /// Where to write the goal image (its format's extension is added).
    #[arg(long, default_value = "out/goal")]
    pub out: PathBuf,
    #[arg(long, default_value = "scene-clip")]
    pub embedder: String,
    #[arg(long, default_value = "builtin")]
    pub vlm: String,
    /// Seed of the sparse-memory draw.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The time of the question in microseconds on the entries' clock (for temporal
    /// instructions); the newest entry's time when not given.
    #[arg(long)]
    pub now_micros: Option<i64>,
}

pub async fn heldout(cmd: HeldoutCommand) -> Result<()> {
    match cmd {
        HeldoutCommand::Write { out } => {
            for (file, n) in alldaynav_jobs::heldout::write_held_out_sets(&out)? {
                println!("{n} instructions -> {}/{file}", out.display());
            }
            Ok(())
        }
    }
}

pub async fn gallery(cmd: GalleryCommand, uri: &str) -> Result<()> {
    match cmd {
        GalleryCommand::Build { out, per_category } => {
            let cfg = GalleryBuildConfig { per_category, ..Default::default() };
            let items = build_gallery(&out, &cfg)?;
            println!("{} gallery images in {}", items.len(), out.display());
            Ok(())
        }
        GalleryCommand::Load { dir, embedder } => {
            let lake = crate::commands::open(uri).await?;
            let e = alldaynav_models::load_embedder(&embedder, &Device::Cpu)?;
            let n = load_gallery(&lake, &dir, e.as_ref()).await?;
            println!("{n} gallery images loaded from {} into {uri}", dir.display());
            Ok(())
        }
    }
}

pub async fn instruct(args: InstructArgs, lake: &Lake) -> Result<()> {
    let vlm = alldaynav_models::load_vlm(&args.vlm, &Device::Cpu)?;
    let mut job =
        SelfInstructionJob::resume(lake, &args.run, SelfInstructionConfig::default()).await?;
    let size = lake.count_rows("memory", None).await?;
    if !args.force && !job.due(args.episode, size) {
        let last = job.last_round().context("no round yet and none due: the memory is empty")?;
        println!(
            "no round due before episode {} (last: round {} before episode {} at {} entries; memory now {size}); --force writes one",
            args.episode, last.round, last.episode, last.memory_size
        );
        return Ok(());
    }
    let rows = job.run_round(lake, vlm.as_ref(), args.episode).await?;
    let round = rows.first().map_or(0, |r| r.round);
    println!("round {round}: {} instructions from {size} memory entries", rows.len());
    for r in rows {
        println!("  {:<14} {}", r.category, r.text);
    }
    Ok(())
}

pub async fn explore(args: ExploreArgs, lake: &Lake) -> Result<()> {
    let mut config: alldaynav_jobs::explore::ExploreConfig = match &args.config {
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("{}: not an ExploreConfig", p.display()))?,
        None => Default::default(),
    };
    config.scene = args.scene;
    config.episodes = args.episodes;
    config.seed = args.seed;
    config.run_id = args.run;
    let embedder = alldaynav_models::load_embedder(&args.embedder, &Device::Cpu)?;
    let vlm = alldaynav_models::load_vlm(&args.vlm, &Device::Cpu)?;
    let policy = match &args.policy {
        Some(spec) => {
            Some(crate::policy_cmd::load_goal_policy(spec, lake.uri(), &Device::Cpu).await?)
        }
        None => None,
    };
    let actor = match &policy {
        // A folder's weights are version 0; a checkpoint's version is its row's.
        Some((p, id)) => alldaynav_jobs::explore::Actor::Policy {
            policy: p.as_ref(),
            version: crate::policy_cmd::checkpoint_version(lake, id).await?,
        },
        None => alldaynav_jobs::explore::Actor::Expert,
    };
    let started = std::time::Instant::now();
    let s = alldaynav_jobs::explore::ExploreJob {
        config,
        embedder: embedder.as_ref(),
        vlm: vlm.as_ref(),
        actor,
        resume: false,
        deadline: None,
    }
    .run(lake)
    .await?;
    println!(
        "{} episodes, {} frames in {:.0} s: {} self-instruction rounds; goals from exploration {}, memory {}, gallery {}; memory holds {} entries",
        s.episodes,
        s.frames,
        started.elapsed().as_secs_f64(),
        s.rounds,
        s.exploration_goals,
        s.memory_goals,
        s.gallery_goals,
        s.memory_entries
    );
    if policy.is_some() {
        println!(
            "policy: {} transitions, {} ground-truth successes, {} successful stops by the reward model",
            s.transitions, s.successes, s.reward_successes
        );
    }
    Ok(())
}

pub async fn goal(args: GoalArgs, lake: &Lake) -> Result<()> {
    let embedder = alldaynav_models::load_embedder(&args.embedder, &Device::Cpu)?;
    let vlm = alldaynav_models::load_vlm(&args.vlm, &Device::Cpu)?;
    ensure_gallery(lake, embedder.as_ref()).await?;
    let memory = MemorySnapshot::read(lake, None).await?;
    let now = args
        .now_micros
        .unwrap_or_else(|| memory.entries.iter().map(|e| e.timestamp.0).max().unwrap_or(0));
    let retriever = HybridGoalRetriever {
        lake,
        vlm: vlm.as_ref(),
        embedder: embedder.as_ref(),
        config: GoalConfig::default(),
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    let g = retriever.choose(&args.instruction, &memory, now, &mut rng).await?;
    let path = args.out.with_extension(if g.image_format == "png" { "png" } else { "jpg" });
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&path, &g.image).with_context(|| format!("writing {}", path.display()))?;
    let conf = g.confidence.map_or_else(|| "-".into(), |c| format!("{c:.3}"));
    println!("goal:       {} ({})", g.goal_id, g.source.as_str());
    println!("caption:    {}", g.caption);
    println!("confidence: {conf}");
    if let Some(r) = g.fallback_reason {
        println!("fallback:   {}", r.as_str());
    }
    if let Some(s) = g.gallery_similarity {
        println!("gallery cosine to the instruction: {s:.3}");
    }
    println!("memory:     {} entries (memory@{})", g.memory_size, g.memory_version);
    println!("image:      {}", path.display());
    Ok(())
}

/// `alldaynav eval retrieval`.
pub async fn eval_retrieval(
    lake: &Lake,
    scene: String,
    run: Option<String>,
    set: alldaynav_jobs::heldout::InstructionSet,
    out: PathBuf,
    embedder: &str,
    vlm: &str,
) -> Result<()> {
    let e = alldaynav_models::load_embedder(embedder, &Device::Cpu)?;
    let v = alldaynav_models::load_vlm(vlm, &Device::Cpu)?;
    ensure_gallery(lake, e.as_ref()).await?;
    let run_id = run.unwrap_or_else(|| format!("explore-{scene}"));
    let held_out =
        Some(alldaynav_jobs::heldout::default_held_out_dir().join(set.file_name(&scene)));
    let config = RetrievalEvalConfig { scene, run_id, held_out, ..Default::default() };
    let r = RetrievalEvalJob { config, vlm: v.as_ref(), embedder: e.as_ref() }.run(lake).await?;
    write_retrieval_report(&r, &out)?;
    println!(
        "{}: {} held-out instructions, memory {} entries; selection accuracy {:.2}, hybrid {:.2}, ECE {:.3}",
        r.scene,
        r.outcomes.len(),
        r.memory_size,
        r.memory_accuracy,
        r.hybrid_accuracy,
        r.ece
    );
    for (cat, (n, m, h, g)) in &r.by_category {
        println!("  {cat:<14} {n:>3}  selection {m:.2}  hybrid {h:.2}  gallery {g:.2}");
    }
    println!("report: {}", out.join("report.md").display());
    Ok(())
}

/// `alldaynav eval selector`.
pub fn eval_selector(out: PathBuf, scenes: u64) -> Result<()> {
    let job = SelectorCalibrationJob {
        config: SelectorCalibrationConfig { scenes, ..Default::default() },
    };
    let r = job.run()?;
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join("calibration.json"), serde_json::to_string_pretty(&r)?)?;
    let md = format!(
        "# Built-in selector calibration\n\n{} instructions on {} generated training scenes ({}); accuracy {:.3}.\n\
         Fitted temperature {:.2}, null score {:.2}; log-loss {:.4}.\n\n{}",
        r.instructions,
        r.scenes_used.len(),
        r.scenes_used.join(", "),
        r.accuracy,
        r.fitted.temperature,
        r.fitted.null_score,
        r.log_loss,
        reliability_markdown(&r.reliability, r.ece)
    );
    let mut md = md;
    md.push_str("\n| category | instructions | accuracy | mean confidence |\n|---|---|---|---|\n");
    for (cat, (n, a, c)) in &r.by_category {
        md.push_str(&format!("| {cat} | {n} | {a:.2} | {c:.2} |\n"));
    }
    std::fs::write(out.join("report.md"), &md)?;
    print!("{md}");
    Ok(())
}
