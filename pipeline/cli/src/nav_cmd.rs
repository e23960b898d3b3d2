//! `alldaynav nav ...`: the feature policy's encoder, data and training (issue 43).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use clap::Subcommand;

use alldaynav_models::nav::{NavEncoder, NavNetConfig, NavPolicy};
use alldaynav_nav::dataset::NavDataset;
use alldaynav_nav::generate::{NavDataConfig, generate, push_episode};
use alldaynav_nav::train::{NavTrainConfig, train};

#[derive(Debug, Subcommand)]
pub enum NavCommand {
    /// Fit the frozen feature encoder's semantic projection (SceneClip's grid, principal
    /// components over frames of generated scenes) and write the encoder folder.
    FitEncoder {
        #[arg(long, default_value = alldaynav_models::nav::features::NAV_ENCODER_DIR)]
        out: PathBuf,
        /// The SceneClip folder, as the encoder folder refers to it (relative to `--out`).
        #[arg(long, default_value = "../scene-clip")]
        scene_clip: String,
        /// A settings file (JSON) for the fit.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Also train the structural CNN (StructNet) and put it in the folder.
        #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
        structural: bool,
        /// A settings file (JSON, `StructuralTrainConfig`) for StructNet's training.
        #[arg(long)]
        structural_config: Option<PathBuf>,
    },
    /// Labelled episodes on generated scenes: the searching expert drives (or `--policy`
    /// does, mixed with it), every state labelled by the searching expert; written as a
    /// dataset file.
    Data {
        #[arg(long)]
        out: PathBuf,
        /// A settings file (JSON, `NavDataConfig`); the flags below override it.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        scenes: Option<u64>,
        #[arg(long)]
        episodes: Option<u32>,
        #[arg(long)]
        first_scene_seed: Option<u64>,
        #[arg(long)]
        seed: Option<u64>,
        /// A feature-policy folder that drives (DAgger's data step).
        #[arg(long)]
        policy: Option<PathBuf>,
        #[arg(long)]
        encoder: Option<PathBuf>,
    },
    /// Perception pairs on generated scenes: a goal view and a current view, labelled with
    /// where the goal is (in view, its cells, its pose, the distance, inside the success
    /// region); written as a dataset file of one-step episodes.
    Pairs {
        #[arg(long)]
        out: PathBuf,
        /// A settings file (JSON, `PairDataConfig`); the flags below override it.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        scenes: Option<u64>,
        #[arg(long)]
        first_scene_seed: Option<u64>,
        #[arg(long)]
        encoder: Option<PathBuf>,
    },
    /// Train the feature policy on dataset files.
    Train {
        /// Episode dataset files (`alldaynav nav data --out FILE`), comma-separated.
        #[arg(long, value_delimiter = ',')]
        data: Vec<PathBuf>,
        /// Perception pair files (`alldaynav nav pairs --out FILE`), comma-separated.
        #[arg(long, value_delimiter = ',')]
        pairs: Vec<PathBuf>,
        /// The checkpoint folder to write (config.json, model.safetensors, training.json).
        #[arg(long)]
        out: PathBuf,
        /// A settings file (JSON: {"train": NavTrainConfig, "net": NavNetConfig}).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        steps: Option<u64>,
        /// Start from this checkpoint folder: its weights, net and drive (the settings'
        /// `net` is not used).
        #[arg(long)]
        init: Option<PathBuf>,
        #[arg(long)]
        encoder: Option<PathBuf>,
        /// Also train on this run's hindsight samples in the lake (`--lake`; written by
        /// `alldaynav relabel --run RUN`, the rule of the settings' `hindsight`), their frames'
        /// features read from the `features` table. Needs `train.hindsight_segments` > 0
        /// (16 when the settings leave it at 0).
        #[arg(long)]
        hindsight_run: Option<String>,
    },
    /// Agreement of a policy with a dataset's labels along its episodes, through the driving
    /// code path (teacher forcing).
    Probe {
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        policy: PathBuf,
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        #[arg(long)]
        encoder: Option<PathBuf>,
    },
}

#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
struct TrainSettings {
    train: NavTrainConfig,
    net: NavNetConfig,
    hindsight: alldaynav_nav::hindsight::HindsightDataConfig,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

fn encoder(dir: &Option<PathBuf>) -> Result<NavEncoder> {
    let dir = dir.clone().unwrap_or_else(NavEncoder::default_dir);
    Ok(NavEncoder::load(&dir, &Device::Cpu)?)
}

#[allow(clippy::print_stdout)]
pub async fn run(cmd: NavCommand, lake_uri: &str) -> Result<()> {
    match cmd {
        NavCommand::FitEncoder { out, scene_clip, config, structural, structural_config } => {
            if crate::bench_train::reexec_with_threads(2)? {
                return Ok(());
            }
            alldaynav_jobs::allocator::keep_freed_memory();
            let cfg = match config {
                Some(p) => read_json(&p)?,
                None => alldaynav_nav::encoder::SemanticFitConfig::default(),
            };
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let clip_dir = out.join(&scene_clip);
            let trained = if structural {
                let scfg: alldaynav_nav::structural::StructuralTrainConfig = match structural_config
                {
                    Some(p) => read_json(&p)?,
                    None => Default::default(),
                };
                let (c, t, report) = alldaynav_nav::structural::train_structural(&scfg)?;
                println!(
                    "StructNet: {} frames, {} steps in {:.0} s; held-out |ln range| error {:.3} (constant {:.3}), median relative error {:.3}",
                    report.frames,
                    report.steps,
                    report.seconds,
                    report.held_out_l1_log,
                    report.baseline_l1_log,
                    report.held_out_median_relative_error
                );
                std::fs::write(
                    out.join("structural-training.json"),
                    serde_json::to_string_pretty(
                        &serde_json::json!({"config": scfg, "report": report}),
                    )? + "\n",
                )?;
                Some((c, t))
            } else {
                None
            };
            let enc =
                alldaynav_nav::encoder::write_encoder(&out, &clip_dir, &scene_clip, &cfg, trained)?;
            println!("encoder in {} ({} numbers a cell)", out.display(), enc.cell_dim());
        }
        NavCommand::Data {
            out,
            config,
            scenes,
            episodes,
            first_scene_seed,
            seed,
            policy,
            encoder: enc_dir,
        } => {
            if crate::bench_train::reexec_with_threads(1)? {
                return Ok(());
            }
            let mut cfg: NavDataConfig = match config {
                Some(p) => read_json(&p)?,
                None => NavDataConfig::default(),
            };
            if let Some(v) = scenes {
                cfg.scenes = v;
            }
            if let Some(v) = episodes {
                cfg.episodes_per_scene = v;
            }
            if let Some(v) = first_scene_seed {
                cfg.first_scene_seed = v;
            }
            if let Some(v) = seed {
                cfg.seed = v;
            }
            let enc = encoder(&enc_dir)?;
            let policy = match &policy {
                Some(dir) => Some(NavPolicy::load(dir, encoder(&enc_dir)?)?),
                None => None,
            };
            let mut data = NavDataset::new(enc.cells(), enc.cell_dim());
            let summary = generate(&cfg, &enc, policy.as_ref(), |e| {
                push_episode(&mut data, &e);
                Ok(())
            })?;
            data.save(&out)?;
            println!(
                "{} episodes, {} steps ({} frames), expert/driver successes {}, {:.0} s; dataset in {}",
                summary.episodes,
                summary.steps,
                data.frame_count(),
                summary.successes,
                summary.seconds,
                out.display()
            );
        }
        NavCommand::Pairs { out, config, scenes, first_scene_seed, encoder: enc_dir } => {
            if crate::bench_train::reexec_with_threads(1)? {
                return Ok(());
            }
            let mut cfg: alldaynav_nav::generate::PairDataConfig = match config {
                Some(p) => read_json(&p)?,
                None => Default::default(),
            };
            if let Some(v) = scenes {
                cfg.scenes = v;
            }
            if let Some(v) = first_scene_seed {
                cfg.first_scene_seed = v;
            }
            let enc = encoder(&enc_dir)?;
            let mut data = NavDataset::new(enc.cells(), enc.cell_dim());
            let summary = alldaynav_nav::generate::generate_pairs(&cfg, &enc, |e| {
                push_episode(&mut data, &e);
                Ok(())
            })?;
            data.save(&out)?;
            println!(
                "{} pairs in {:.0} s; dataset in {}",
                summary.steps,
                summary.seconds,
                out.display()
            );
        }
        NavCommand::Train {
            data,
            pairs,
            out,
            config,
            steps,
            init,
            encoder: enc_dir,
            hindsight_run,
        } => {
            if crate::bench_train::reexec_with_threads(2)? {
                return Ok(());
            }
            alldaynav_jobs::allocator::keep_freed_memory();
            let mut settings: TrainSettings = match &config {
                Some(p) => read_json(p)?,
                None => TrainSettings::default(),
            };
            if let Some(s) = steps {
                settings.train.steps = s;
            }
            let enc = encoder(&enc_dir)?;
            settings.net.cells = enc.cells();
            settings.net.cell_dim = enc.cell_dim();
            let load = |files: &[PathBuf]| -> Result<Option<NavDataset>> {
                if files.is_empty() {
                    return Ok(None);
                }
                let mut set = NavDataset::new(enc.cells(), enc.cell_dim());
                for p in files {
                    set.extend(NavDataset::load(p)?);
                }
                if set.steps() == 0 {
                    bail!("the datasets {files:?} hold no steps");
                }
                Ok(Some(set))
            };
            let set = load(&data)?;
            let pair_set = load(&pairs)?;
            let hindsight_set = match &hindsight_run {
                Some(run) => {
                    settings.hindsight.run_id = Some(run.clone());
                    if settings.train.hindsight_segments == 0 {
                        settings.train.hindsight_segments = 16;
                    }
                    let lake = crate::commands::open(lake_uri).await?;
                    let enc = encoder(&enc_dir)?;
                    Some(
                        alldaynav_nav::hindsight::hindsight_dataset(
                            &lake,
                            &enc,
                            &settings.hindsight,
                        )
                        .await?,
                    )
                }
                None => None,
            };
            let (policy, vars) = match &init {
                // The init's own net and drive (its controller settings) carry over.
                Some(dir) => {
                    let c: alldaynav_models::nav::NavPolicyConfig =
                        read_json(&dir.join("config.json"))?;
                    if c.encoder_hash != enc.hash() {
                        bail!(
                            "--init {} was trained on features of encoder {} ({}), not of {} ({})",
                            dir.display(),
                            c.encoder_name,
                            c.encoder_hash,
                            enc.name(),
                            enc.hash()
                        );
                    }
                    settings.net = c.net.clone();
                    let (mut policy, vars) = NavPolicy::fresh(c.net, enc)?;
                    policy.config.drive = c.drive;
                    let mut loading = vars.clone();
                    loading
                        .load(dir.join("model.safetensors"))
                        .with_context(|| format!("loading --init {}", dir.display()))?;
                    (policy, vars)
                }
                None => NavPolicy::fresh(settings.net.clone(), enc)?,
            };
            for (name, s) in
                [("episodes", &set), ("pairs", &pair_set), ("hindsight", &hindsight_set)]
            {
                if let Some(s) = s {
                    println!(
                        "{name}: {} episodes, {} steps, {} frames",
                        s.episodes.len(),
                        s.steps(),
                        s.frame_count()
                    );
                }
            }
            let train_data = alldaynav_nav::train::TrainData {
                episodes: set.as_ref(),
                pairs: pair_set.as_ref(),
                hindsight: hindsight_set.as_ref(),
            };
            let report = train(train_data, &policy.net, &vars, &settings.train, |row| {
                println!(
                    "step {:>6} lr {:.2e} loss {:.4} ce {:.4} acc {:.3} stop {:.4} ({:.3}) dist {:.4} vis {:.4} xy {:.4} cells {:.4} {:.0} samples/s",
                    row.step,
                    row.lr,
                    row.loss,
                    row.action_ce,
                    row.action_accuracy,
                    row.stop_bce,
                    row.stop_accuracy,
                    row.distance_mse,
                    row.visible_bce,
                    row.goal_pose_mse,
                    row.goal_cell_bce,
                    row.samples_per_s
                );
            })?;
            std::fs::create_dir_all(&out)?;
            vars.save(out.join("model.safetensors"))?;
            std::fs::write(
                out.join("config.json"),
                serde_json::to_string_pretty(&policy.config)? + "\n",
            )?;
            let training = serde_json::json!({
                "command": std::env::args().collect::<Vec<_>>().join(" "),
                "data": data,
                "pairs": pairs,
                "hindsight": hindsight_run.as_ref().map(|_| &settings.hindsight),
                "lake": hindsight_run.as_ref().map(|_| lake_uri),
                "train": settings.train,
                "report": report,
            });
            std::fs::write(
                out.join("training.json"),
                serde_json::to_string_pretty(&training)? + "\n",
            )?;
            println!(
                "{} steps, {} samples in {:.0} s ({:.0} samples/s); checkpoint in {}",
                report.steps,
                report.samples,
                report.seconds,
                report.samples_per_s,
                out.display()
            );
        }
        NavCommand::Probe { data, policy, episodes, encoder: enc_dir } => {
            let set = NavDataset::load(&data)?;
            let p = NavPolicy::load(&policy, encoder(&enc_dir)?)?;
            let (acc, stop, steps) =
                alldaynav_nav::train::teacher_forced_agreement(&set, &p.net, episodes)?;
            println!("{steps} steps: primitive agreement {acc:.3}, stop agreement {stop:.3}");
        }
    }
    Ok(())
}

/// `alldaynav relabel`.
#[allow(clippy::print_stdout)]
pub async fn relabel(
    lake: &alldaynav_lake::Lake,
    run_id: Option<String>,
    config: Option<PathBuf>,
) -> Result<()> {
    let mut cfg: alldaynav_nav::hindsight::RelabelConfig = match &config {
        Some(p) => read_json(p)?,
        None => alldaynav_nav::hindsight::RelabelConfig {
            // The reward rule's own bonus: one rule in one place.
            success_bonus: alldaynav_jobs::reward::RewardConfig::default().success_bonus,
            ..Default::default()
        },
    };
    if run_id.is_some() {
        cfg.run_id = run_id;
    }
    let s = alldaynav_nav::hindsight::relabel(lake, &cfg).await?;
    println!(
        "{} episodes: {} relabelled into {} samples ({} inside their goal's success region), {} had samples of rule {} already",
        s.episodes,
        s.episodes - s.already_relabelled,
        s.samples,
        s.reached,
        s.already_relabelled,
        cfg.rule()
    );
    Ok(())
}

/// `alldaynav features`.
#[allow(clippy::print_stdout)]
pub async fn features(
    lake: &alldaynav_lake::Lake,
    encoder_dir: Option<PathBuf>,
    run_id: Option<String>,
    as_of: &alldaynav_lake::AsOf,
    batch: usize,
) -> Result<()> {
    let enc = encoder(&encoder_dir)?;
    let cfg = alldaynav_nav::features::FeatureJobConfig { run_id, batch };
    let s = alldaynav_nav::features::compute_features(lake, &enc, as_of, &cfg).await?;
    println!(
        "{} frames: {} computed, {} had features of {} ({}) already; {:.1} s",
        s.frames,
        s.computed,
        s.already_computed,
        enc.name(),
        enc.hash(),
        s.seconds
    );
    Ok(())
}
