//! `alldaynav train embedder`, `alldaynav eval embedder`, `alldaynav bench embedder`.
#![allow(clippy::print_stdout)] // commands print their results

use std::path::PathBuf;
use std::time::Instant;

use alldaynav_jobs::embedder_calibration::{CalibrationConfig, EmbedderCalibrationJob};
use alldaynav_jobs::{TrainEmbedderConfig, TrainEmbedderJob};
use alldaynav_models::{MiniLm, load_embedder};
use anyhow::{Context, Result};
use candle_core::Device;
use clap::Subcommand;

#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// Train SceneClip, the built-in image-text embedder, on renders of generated scenes.
    ///
    /// Writes OUT/config.json, OUT/model.safetensors and OUT/training.json (the resolved
    /// config and the figures). Needs all-MiniLM-L6-v2 (scripts/setup.sh fetches it).
    ///
    /// Example: alldaynav train embedder --out data_samples/models/scene-clip
    Embedder {
        #[arg(long, default_value = "out/scene-clip")]
        out: PathBuf,
        /// A JSON file overriding any of the defaults (see training.json of the shipped model).
        #[arg(long)]
        config: Option<PathBuf>,
        /// A small run for a quick look (4 scenes, 2 epochs).
        #[arg(long)]
        quick: bool,
    },
    /// Conservative Q-learning with behaviour cloning, offline, on exactly the transitions of
    /// a lake snapshot (score them first with `alldaynav reward`); policy and critic
    /// checkpoints go to the checkpoints table with the snapshot as lineage. The same seed
    /// and snapshot give the same checkpoints.
    ///
    /// Example: alldaynav train cql --from scored --steps 200
    Cql(crate::rl_cmd::CqlArgs),
}

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Calibrate an embedder against ground truth: cosine against geodesic distance and
    /// heading on S1-S5, the paper's thresholds and replacements, text-to-image recall.
    ///
    /// Example: alldaynav eval embedder --out out/embedder-calibration --save-to-model
    Embedder {
        /// scene-clip, scene-clip:DIR, clip:DIR or siglip:DIR.
        #[arg(long, default_value = "scene-clip")]
        embedder: String,
        #[arg(long, default_value = "out/embedder-calibration")]
        out: PathBuf,
        /// Also write calibration.json into the model folder (scene-clip only), where the
        /// memory and reward jobs read their thresholds from.
        #[arg(long)]
        save_to_model: bool,
        /// Goals per scene (each with 16 poses), at most one per object with a viewpoint.
        #[arg(long, default_value_t = 30)]
        goals: usize,
    },
    /// Goal retrieval on a scene's held-out instructions against the memory a run built
    /// there: accuracy by category (ground-truth regions), fallback rate against memory
    /// size, the selector's reliability table.
    ///
    /// Example: alldaynav eval retrieval --scene S1 --run explore-S1
    Retrieval {
        #[arg(long, default_value = "S1")]
        scene: String,
        /// The run that built the memory (default explore-SCENE).
        #[arg(long)]
        run: Option<String>,
        /// Report folder (default out/retrieval-SCENE).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The held-out set: `standard` (the 100) or `ambiguous` (the complex ambiguous ones).
        #[arg(long, default_value = "standard", value_parser = crate::run_cmd::parse_instruction_set)]
        set: alldaynav_jobs::heldout::InstructionSet,
        #[arg(long, default_value = "scene-clip")]
        embedder: String,
        #[arg(long, default_value = "builtin")]
        vlm: String,
    },
    /// A policy on a scene's held-out instructions the whole way: the hybrid goal from a
    /// run's memory (gallery fallback), the goal image, the policy from fixed starts; SR by
    /// the reward model and by ground truth, retrieval-aware SR, SPL and length; rows to the
    /// evaluations table (method `heldout`).
    ///
    /// Example: alldaynav eval heldout --scene S1 --run lifelong-S1 --checkpoint lifelong-S1-optimiser-s000060
    Heldout(crate::run_cmd::EvalHeldOutArgs),
    /// A navigation policy with ground-truth goal images on the evaluation scenes: SR (by
    /// ground truth and by the reward model), SPL and episode length over fixed starts,
    /// with the blind random and heading-only baselines; rows to the evaluations table.
    ///
    /// Example: alldaynav eval policy --episodes 100 --out out/policy-eval
    Policy(crate::policy_cmd::EvalPolicyArgs),
    /// Fit the built-in selector's confidence calibration on generated training scenes and
    /// print its reliability table.
    ///
    /// Example: alldaynav eval selector --out out/selector-calibration
    Selector {
        #[arg(long, default_value = "out/selector-calibration")]
        out: PathBuf,
        #[arg(long, default_value_t = 8)]
        scenes: u64,
    },
}

#[derive(Debug, Subcommand)]
pub enum MemoryCommand {
    /// Run the keyframe and memory-update jobs over a recorded run (a simulator run or an
    /// ingested log): every decision lands in memory_events, every entry in memory.
    ///
    /// Example: alldaynav memory build --run sim-expert
    Build {
        #[arg(long)]
        run: String,
        /// scene-clip, scene-clip:DIR, clip:DIR or siglip:DIR.
        #[arg(long, default_value = "scene-clip")]
        embedder: String,
        /// builtin, openai:URL or qwen3-vl:DIR.
        #[arg(long, default_value = "builtin")]
        vlm: String,
        /// Use the embedder's calibrated thresholds (its calibration.json) instead of the
        /// paper's.
        #[arg(long)]
        calibrated: bool,
        /// The "no cross-episode memory" ablation: each episode's candidates only match that
        /// episode's own entries.
        #[arg(long)]
        no_cross_episode_memory: bool,
        /// A JSON file of `MemoryConfig` fields (unknown fields refused); `--calibrated` and
        /// `--no-cross-episode-memory` apply on top of it.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Rebuild a run's memory from its observation log alone, in a scratch lake, with the
    /// parameters its commits recorded, and check it equals the recorded memory.
    ///
    /// Example: alldaynav memory replay --run sim-expert --until 40
    Replay {
        #[arg(long)]
        run: String,
        /// A lake version: replay the decisions recorded up to it.
        #[arg(long)]
        until: Option<u64>,
        #[arg(long, default_value = "scene-clip")]
        embedder: String,
        #[arg(long, default_value = "builtin")]
        vlm: String,
        /// Where the scratch lake goes (a new folder; a temporary one by default).
        #[arg(long)]
        scratch: Option<PathBuf>,
    },
    /// A contact sheet of the current entries: OUT.png (numbered images) and OUT.svg (the
    /// same images with their captions).
    ///
    /// Example: alldaynav memory show --out out/memory
    Show {
        /// Output path without extension.
        #[arg(long, default_value = "out/memory")]
        out: PathBuf,
        #[arg(long, default_value_t = 6)]
        columns: u32,
        /// Read the lake as of a tag or a lake version.
        #[arg(long)]
        as_of: Option<String>,
    },
    /// How one memory entry evolved: every decision that inserted, replaced or matched it.
    ///
    /// Example: alldaynav memory history mem-sim-expert-ep0000-s005
    History { entry: String },
}

pub async fn memory(cmd: MemoryCommand, lake: &alldaynav_lake::Lake) -> Result<()> {
    match cmd {
        MemoryCommand::Replay { run, until, embedder, vlm, scratch } => {
            let e = load_embedder(&embedder, &Device::Cpu)?;
            let v = alldaynav_models::load_vlm(&vlm, &Device::Cpu)?;
            let tmp;
            let tmp_scratch = scratch.is_none();
            let scratch = match scratch {
                Some(p) => p,
                None => {
                    tmp = std::env::temp_dir()
                        .join(format!("alldaynav-replay-{}", std::process::id()));
                    tmp.clone()
                }
            };
            anyhow::ensure!(
                !scratch.exists(),
                "scratch lake {} already exists; give another --scratch",
                scratch.display()
            );
            let scratch_uri = scratch.to_str().context("scratch path is not UTF-8")?;
            let r = alldaynav_jobs::MemoryReplayJob {
                source: lake,
                embedder: e.as_ref(),
                vlm: v.as_ref(),
            }
            .run(&run, until, scratch_uri)
            .await?;
            println!(
                "replayed run {} up to lake version {}: {} of {} entries, {} of {} decisions",
                r.run_id,
                r.lake_version,
                r.replayed_entries,
                r.recorded_entries,
                r.replayed_events,
                r.recorded_events
            );
            if r.differences.is_empty() {
                if tmp_scratch {
                    let _ = std::fs::remove_dir_all(&scratch);
                    println!("identical to the recorded memory");
                } else {
                    println!(
                        "identical to the recorded memory (scratch lake: {})",
                        scratch.display()
                    );
                }
                Ok(())
            } else {
                for d in r.differences.iter().take(20) {
                    println!("  {d}");
                }
                anyhow::bail!(
                    "the replay differs from the record in {} places (scratch lake: {})",
                    r.differences.len(),
                    scratch.display()
                )
            }
        }
        MemoryCommand::Show { out, columns, as_of } => {
            let as_of = as_of
                .as_deref()
                .map(alldaynav_lake::AsOf::parse)
                .unwrap_or(alldaynav_lake::AsOf::Latest);
            let snap = lake.resolve(&as_of).await?;
            let mut entries: Vec<alldaynav_schemas::MemoryRow> =
                lake.read(Some(snap.versions["memory"]), &alldaynav_lake::Scan::default()).await?;
            entries.sort_by(|a, b| {
                a.timestamp.0.cmp(&b.timestamp.0).then(a.entry_id.cmp(&b.entry_id))
            });
            let (png, svg) = alldaynav_jobs::memory_sheet::contact_sheet(&entries, columns)?;
            if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            let (p, s) = (out.with_extension("png"), out.with_extension("svg"));
            std::fs::write(&p, png).with_context(|| format!("writing {}", p.display()))?;
            std::fs::write(&s, svg).with_context(|| format!("writing {}", s.display()))?;
            println!("{} entries: {} and {}", entries.len(), p.display(), s.display());
            Ok(())
        }
        MemoryCommand::History { entry } => {
            let (row, events) = alldaynav_jobs::memory::entry_history(lake, &entry).await?;
            let row = row.with_context(|| format!("no memory entry `{entry}` (list them with `alldaynav query memory_captions_containing`)"))?;
            println!("{} (revision {}): {}", row.entry_id, row.revision, row.caption);
            for e in events {
                let f = |x: Option<f32>| x.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into());
                println!(
                    "  {:>10.1} s  {:<14} from {:<28} similarity {}  align new {} old {}",
                    e.t.0 as f64 / 1e6,
                    e.kind,
                    e.obs_id,
                    f(e.similarity),
                    f(e.align_new),
                    f(e.align_old)
                );
            }
            Ok(())
        }
        MemoryCommand::Build {
            run,
            embedder,
            vlm,
            calibrated,
            no_cross_episode_memory,
            config,
        } => {
            let e = load_embedder(&embedder, &Device::Cpu)?;
            let v = alldaynav_models::load_vlm(&vlm, &Device::Cpu)?;
            let mut cfg: alldaynav_jobs::MemoryConfig = match &config {
                Some(p) => serde_json::from_str(
                    &std::fs::read_to_string(p)
                        .with_context(|| format!("reading {}", p.display()))?,
                )
                .with_context(|| format!("{} is not a memory config", p.display()))?,
                None => alldaynav_jobs::MemoryConfig::default(),
            };
            if calibrated {
                let dir = alldaynav_models::scene_clip_dir(&embedder)
                    .context("--calibrated needs a scene-clip embedder")?;
                let c = alldaynav_jobs::MemoryConfig::calibrated(&dir.join("calibration.json"))?;
                cfg.change_threshold = c.change_threshold;
                cfg.duplicate_threshold = c.duplicate_threshold;
            }
            cfg.clear_each_episode |= no_cross_episode_memory;
            let started = Instant::now();
            let s = alldaynav_jobs::MemoryBuildJob {
                lake,
                embedder: e.as_ref(),
                vlm: v.as_ref(),
                cfg,
                max_decisions: None,
            }
            .run(&run)
            .await?;
            println!(
                "run {run}: {} observations, {} keyframes; {} inserted, {} replaced, {} skipped as duplicate, {} as worse, {} rejected; memory holds {} entries",
                s.observations,
                s.keyframes,
                s.inserts,
                s.replaces,
                s.skip_duplicate,
                s.skip_worse,
                s.rejects,
                s.memory_entries
            );
            let secs = started.elapsed().as_secs_f64();
            println!(
                "{} decisions in {secs:.1} s ({:.1} keyframes/s)",
                s.decisions(),
                s.decisions() as f64 / secs.max(1e-9)
            );
            Ok(())
        }
    }
}

pub fn train(cmd: TrainCommand) -> Result<()> {
    match cmd {
        // Needs the lake and the runtime: `commands::run` sends it to `rl_cmd::train_cql`.
        TrainCommand::Cql(_) => anyhow::bail!("`train cql` runs through rl_cmd::train_cql"),
        TrainCommand::Embedder { out, config, quick } => {
            let mut cfg: TrainEmbedderConfig = match &config {
                Some(p) => serde_json::from_str(
                    &std::fs::read_to_string(p)
                        .with_context(|| format!("reading {}", p.display()))?,
                )
                .with_context(|| format!("{} is not an embedder training config", p.display()))?,
                None => TrainEmbedderConfig::default(),
            };
            if quick {
                cfg.scenes = 4;
                cfg.epochs = 2;
            }
            let minilm = MiniLm::load_default(&Device::Cpu)?;
            let t = Instant::now();
            let s = TrainEmbedderJob { cfg, out: out.clone() }.run(&minilm)?;
            println!(
                "trained SceneClip on {} images ({} captions) in {:.0} s (render {:.0} s, text {:.0} s, train {:.0} s)",
                s.images,
                s.unique_captions,
                t.elapsed().as_secs_f64(),
                s.seconds_rendering,
                s.seconds_encoding_text,
                s.seconds_training
            );
            for (i, l) in s.epoch_loss.iter().enumerate() {
                println!(
                    "epoch {:>2}: loss {l:.4}  held-out recall@1 {:.3}  @5 {:.3}",
                    i + 1,
                    s.holdout_recall_at_1[i],
                    s.holdout_recall_at_5[i]
                );
            }
            println!("wrote {}", out.display());
            Ok(())
        }
    }
}

pub async fn eval(cmd: EvalCommand, uri: &str) -> Result<()> {
    match cmd {
        EvalCommand::Retrieval { scene, run, out, set, embedder, vlm } => {
            let out = out.unwrap_or_else(|| PathBuf::from(format!("out/retrieval-{scene}")));
            let lake = crate::commands::open(uri).await?;
            crate::goal_cmd::eval_retrieval(&lake, scene, run, set, out, &embedder, &vlm).await
        }
        EvalCommand::Policy(args) => crate::policy_cmd::eval_policy(args, uri).await,
        EvalCommand::Heldout(args) => crate::run_cmd::eval_heldout(args, uri).await,
        EvalCommand::Selector { out, scenes } => crate::goal_cmd::eval_selector(out, scenes),
        EvalCommand::Embedder { embedder, out, save_to_model, goals } => {
            let e = load_embedder(&embedder, &Device::Cpu)?;
            let cfg = CalibrationConfig { goals_per_scene: goals, ..Default::default() };
            let r = EmbedderCalibrationJob { cfg, out: out.clone() }.run(e.as_ref())?;
            let t = &r.thresholds;
            println!("{}: {} pairs", r.embedder, r.pairs);
            println!(
                "success   paper 0.75 -> P {:.3} R {:.3}; ours {:.3} -> P {:.3} R {:.3}",
                r.paper_success.precision,
                r.paper_success.recall,
                t.success,
                r.calibrated_success.precision,
                r.calibrated_success.recall
            );
            println!(
                "duplicate paper 0.70 -> P {:.3} R {:.3}; ours {:.3} -> P {:.3} R {:.3}",
                r.paper_duplicate.precision,
                r.paper_duplicate.recall,
                t.duplicate,
                r.calibrated_duplicate.precision,
                r.calibrated_duplicate.recall
            );
            println!("progress  paper [0.5, 0.6, 0.7]; ours {:.3?}", t.progress);
            println!(
                "change    paper 0.15; ours {:.3} (1 m: {:.3}, 30 deg: {:.3}, still: {:.3})",
                t.change, r.median_change_1m, r.median_change_30deg, r.median_change_still
            );
            println!(
                "text->image recall held-out R@1 {:.3} R@5 {:.3}; S1-S5 R@1 {:.3} R@5 {:.3}",
                r.recall_at_1, r.recall_at_5, r.recall_at_1_eval_scenes, r.recall_at_5_eval_scenes
            );
            if save_to_model {
                let dir = alldaynav_models::scene_clip_dir(&embedder)
                    .context("--save-to-model works for scene-clip only")?;
                std::fs::copy(out.join("calibration.json"), dir.join("calibration.json"))
                    .with_context(|| format!("writing calibration.json into {}", dir.display()))?;
                println!("wrote {}", dir.join("calibration.json").display());
            }
            println!("report: {}", out.join("report.md").display());
            Ok(())
        }
    }
}

/// `alldaynav bench policy-step`: the tiny policy's control step with a full history window
/// (random weights of the tiny default, or a policy folder as it loads).
pub fn bench_policy(
    threads: usize,
    steps: usize,
    goal_correlation: bool,
    folder: Option<&std::path::Path>,
) -> Result<()> {
    use alldaynav_models::policy::{
        PolicyConfig, PolicySession, frozen_policy, image_tensor, load_policy_dir, random_policy,
    };
    if crate::bench_train::reexec_with_threads(threads)? {
        return Ok(());
    }
    let (policy, params, what) = match folder {
        Some(dir) => {
            let policy = load_policy_dir(dir, &Device::Cpu)?;
            let weights =
                candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)?;
            let params: usize = weights.values().map(|t| t.elem_count()).sum();
            (policy, params, format!("policy {}", dir.display()))
        }
        None => {
            let cfg = PolicyConfig { goal_correlation, ..PolicyConfig::default() };
            let (vm, _) = random_policy(&cfg, 1, &Device::Cpu)?;
            let params: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
            // As a loaded checkpoint runs: plain weights, no step recording a backward graph.
            let policy = frozen_policy(&cfg, &vm, &Device::Cpu)?;
            (policy, params, format!("tiny policy, goal correlation {goal_correlation}"))
        }
    };
    let cfg = policy.config().clone();
    let sim = alldaynav_sim::Simulator::new(
        alldaynav_sim::scenes::load("S1")?,
        alldaynav_sim::SimConfig::default(),
    )?;
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(5);
    let frames: Vec<candle_core::Tensor> = (0..32)
        .map(|_| {
            let img = sim.render_at(sim.random_pose(&mut rng), false).0.to_image();
            image_tensor(&img, &cfg, &Device::Cpu)
        })
        .collect::<candle_core::Result<_>>()?;
    let mut session = PolicySession::new(&policy, &frames[0])?;
    // Fill the history window first: the figure is for a full one.
    for k in 0..cfg.history_window {
        session.step(&frames[k % frames.len()])?;
    }
    let mut times = Vec::with_capacity(steps);
    for k in 0..steps {
        let t = Instant::now();
        session.step(&frames[k % frames.len()])?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let (p50, p99) = (times[times.len() / 2], times[(times.len() * 99 / 100).min(times.len() - 1)]);
    println!(
        "{what} ({params} parameters), {threads} thread(s), history {} frames ({} tokens): \
         p50 {p50:.2} ms/step ({:.0} Hz), p99 {p99:.2} ms",
        session.history_len(),
        2 * cfg.tokens_per_frame() + 4 * session.history_len() + 1,
        1e3 / p50
    );
    Ok(())
}

/// `alldaynav bench embedder`: images per second through the embedder's image tower, and
/// texts per second.
pub fn bench(embedder: &str, batch: usize, threads: usize, rounds: usize) -> Result<()> {
    if crate::bench_train::reexec_with_threads(threads)? {
        return Ok(());
    }
    let e = load_embedder(embedder, &Device::Cpu)?;
    let sim = alldaynav_sim::Simulator::new(
        alldaynav_sim::scenes::load("S1")?,
        alldaynav_sim::SimConfig::default(),
    )?;
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(5);
    let cam = sim.config().camera;
    let images: Vec<image::RgbImage> = (0..batch)
        .map(|_| {
            let pose = sim.random_pose(&mut rng);
            image::RgbImage::from_raw(cam.width, cam.height, sim.render_at(pose, false).0.rgb)
                .context("frame size")
        })
        .collect::<Result<_>>()?;
    let refs: Vec<&image::RgbImage> = images.iter().collect();
    e.embed_images(&refs)?; // warm-up
    let mut per_round = Vec::new();
    for _ in 0..rounds {
        let t = Instant::now();
        e.embed_images(&refs)?;
        per_round.push(t.elapsed().as_secs_f64());
    }
    per_round.sort_by(f64::total_cmp);
    let med = per_round[per_round.len() / 2];
    // Distinct texts each round, so the text cache does not flatter the figure.
    let t = Instant::now();
    let texts: Vec<String> = (0..batch)
        .map(|i| format!("a red sofa on the left number {i} in the living room"))
        .collect();
    let trefs: Vec<&str> = texts.iter().map(String::as_str).collect();
    e.embed_texts(&trefs)?;
    let text_s = t.elapsed().as_secs_f64();
    println!(
        "{}: images {:.0}/s ({:.1} ms per batch of {batch}, {threads} thread(s), median of {rounds}); texts {:.0}/s",
        e.name(),
        batch as f64 / med,
        med * 1e3,
        batch as f64 / text_s
    );
    Ok(())
}

/// `bench nav-step`: the feature policy's control step in a simulator episode: the frame
/// encoded by both frozen encoders, the net over goal, current and a full history window,
/// the controller (map, goal belief, planning). Steps are timed once the history is full.
#[allow(clippy::print_stdout)]
pub fn bench_nav_step(
    threads: usize,
    steps: usize,
    policy: Option<&std::path::Path>,
) -> Result<()> {
    use alldaynav_sim::{Environment, EpisodeSpec};
    if crate::bench_train::reexec_with_threads(threads)? {
        return Ok(());
    }
    let dir = policy
        .map(|p| p.to_path_buf())
        .unwrap_or_else(alldaynav_models::nav::NavPolicy::default_dir);
    let policy = alldaynav_models::nav::NavPolicy::load_default_encoder(&dir, &Device::Cpu)?;
    let mut sim = alldaynav_sim::Simulator::new(
        alldaynav_sim::scenes::load("S1")?,
        alldaynav_sim::SimConfig::default(),
    )?;
    let window = policy.config.net.history_window;
    let mut times = Vec::with_capacity(steps);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(5);
    while times.len() < steps {
        // Episodes that do not stop (threshold above 1), so every step is a full one.
        let start = sim.random_pose(&mut rng);
        let goal = sim.random_pose(&mut rng);
        let goal_img = sim.render_at(goal, false).0.to_image();
        let spec = EpisodeSpec { start, goal: None, episode_index: 0, max_steps: 300 };
        let mut obs = sim.reset(&spec)?;
        let mut s = policy.session(&goal_img)?.with_stop_threshold(1.1);
        for k in 0..300 {
            let frame = obs.frame.to_image();
            let t = Instant::now();
            let d = s.decide(&frame)?;
            let dt = t.elapsed().as_secs_f64() * 1e3;
            if k >= window && times.len() < steps {
                times.push(dt);
            }
            let out = sim.step(&d.action)?;
            s.advance(&d.action, out.collision);
            obs = out.observation;
            if out.done {
                break;
            }
        }
    }
    times.sort_by(f64::total_cmp);
    let (p50, p99) = (times[times.len() / 2], times[(times.len() * 99 / 100).min(times.len() - 1)]);
    println!(
        "feature policy {} ({} history frames, controller {}), {threads} thread(s): p50 {p50:.2} ms/step ({:.0} Hz), p99 {p99:.2} ms, over {} steps",
        dir.display(),
        window,
        matches!(policy.config.drive, alldaynav_models::nav::policy::Drive::Controller(_)),
        1e3 / p50,
        times.len()
    );
    Ok(())
}
