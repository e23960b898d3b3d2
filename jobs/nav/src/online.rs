//! The feature policy's online learner (issue 44): one round of GCSL-style hindsight behaviour
//! cloning on the lake, what the lifelong optimiser runs as its explorer walks.
//!
//! A round ([`train_round`]) relabels the explorer's complete episodes ([`crate::hindsight`]),
//! computes the frozen features of their frames into the lake ([`crate::features`]), reads
//! every hindsight sample so far back as training episodes, and continues the current
//! checkpoint on them beside a replay of searching-expert data from generated scenes (never
//! S1-S5), which keeps the heads hindsight cannot label (goal in view, geodesic distance,
//! goal cells) from drifting. Everything it reads is in the lake or derived from seeds, so the
//! same lake and round give the same checkpoint.

use std::path::{Path, PathBuf};

use alldaynav_lake::{AsOf, Lake};
use alldaynav_models::nav::{NavEncoder, NavPolicy, NavPolicyConfig};
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::NavError;
use crate::dataset::NavDataset;
use crate::features::{FeatureJobConfig, compute_features};
use crate::generate::{NavDataConfig, PairDataConfig, generate, generate_pairs, push_episode};
use crate::hindsight::{HindsightDataConfig, RelabelConfig, hindsight_dataset, relabel};
use crate::train::{NavTrainConfig, NavTrainReport, TrainData, train};

/// Every setting of the online learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NavOnlineConfig {
    /// The relabelling rule (its `run_id` is the explorer's, set by the round).
    pub relabel: RelabelConfig,
    /// The goal view's pose is a label within this many metres of the state.
    pub goal_pose_within_m: f32,
    /// The trainer: batches of expert replay, perception pairs and hindsight runs; `steps`
    /// is set per round (the updates it pays times `steps_per_update`).
    pub train: NavTrainConfig,
    /// Each round's learning rate: a linear warm-up over this share of its steps (its AdamW
    /// starts afresh), then cosine to `train.lr * train.min_lr_ratio` (`train.warmup_steps`
    /// is replaced). A constant rate left the loop's checkpoint worse than the pretrained
    /// one on the same memory (0.55 against 0.61), one annealed fine-tune on the same lake
    /// did not (0.62): docs/experiments/2026-12-25-hindsight-rounds.md.
    pub round_warmup_share: f64,
    pub replay: ReplayConfig,
    /// A round pays at most this many owed updates (the VLA optimiser's
    /// `max_updates_per_round` is sized for its slower step); the rest are dropped.
    pub max_updates_per_round: u64,
}

impl Default for NavOnlineConfig {
    fn default() -> Self {
        Self {
            relabel: RelabelConfig::default(),
            goal_pose_within_m: 3.0,
            train: NavTrainConfig {
                segments: 16,
                segment_len: 8,
                pair_samples: 128,
                hindsight_segments: 16,
                hindsight_segment_len: 8,
                // Each round continues the last checkpoint at a small rate, warmed up and
                // annealed within the round (`round_warmup_share`).
                lr: 2e-4,
                min_lr_ratio: 0.05,
                log_every: 1_000_000,
                ..NavTrainConfig::default()
            },
            round_warmup_share: 0.1,
            replay: ReplayConfig::default(),
            max_updates_per_round: 1000,
        }
    }
}

/// The replay: searching-expert episodes and perception pairs on generated scenes, made once
/// per run and kept beside its checkpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    pub expert: NavDataConfig,
    pub pairs: Vec<PairDataConfig>,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            expert: NavDataConfig {
                first_scene_seed: 5000,
                scenes: 40,
                episodes_per_scene: 20,
                ..NavDataConfig::default()
            },
            pairs: vec![
                PairDataConfig { first_scene_seed: 20_000, scenes: 30, ..Default::default() },
                // Views at the success region's border from both sides (the stop's data).
                PairDataConfig {
                    first_scene_seed: 21_000,
                    scenes: 30,
                    facing_share: 0.3,
                    near_share: 0.55,
                    near_radius_m: 2.5,
                    near_max_turn_deg: 100.0,
                    ..Default::default()
                },
            ],
        }
    }
}

/// The replay in memory.
pub struct Replay {
    pub episodes: NavDataset,
    pub pairs: NavDataset,
}

impl Replay {
    /// The replay of `cfg` from `dir` (`expert.bin`, `pairs.bin` and the settings they were
    /// made with), generated there first when missing or made with other settings.
    pub fn load_or_generate(
        dir: &Path,
        encoder: &NavEncoder,
        cfg: &ReplayConfig,
    ) -> Result<Self, NavError> {
        let settings = dir.join("replay.json");
        let wanted = serde_json::to_string_pretty(&serde_json::json!({
            "replay": cfg,
            "encoder_hash": encoder.hash(),
        }))?;
        let (expert, pairs) = (dir.join("expert.bin"), dir.join("pairs.bin"));
        if std::fs::read_to_string(&settings).ok().as_deref() == Some(wanted.as_str()) {
            return Ok(Self {
                episodes: NavDataset::load(&expert)?,
                pairs: NavDataset::load(&pairs)?,
            });
        }
        info!(dir = %dir.display(), "online learner: generating the replay");
        std::fs::create_dir_all(dir).map_err(|e| NavError::io(dir, e))?;
        let mut episodes = NavDataset::new(encoder.cells(), encoder.cell_dim());
        generate(&cfg.expert, encoder, None, |e| {
            push_episode(&mut episodes, &e);
            Ok(())
        })?;
        let mut pair_set = NavDataset::new(encoder.cells(), encoder.cell_dim());
        for p in &cfg.pairs {
            generate_pairs(p, encoder, |e| {
                push_episode(&mut pair_set, &e);
                Ok(())
            })?;
        }
        episodes.save(&expert)?;
        pair_set.save(&pairs)?;
        // Written last: a replay without it is made again.
        std::fs::write(&settings, wanted).map_err(|e| NavError::io(&settings, e))?;
        Ok(Self { episodes, pairs: pair_set })
    }
}

/// One round's work.
pub struct Round<'a> {
    pub lake: &'a Lake,
    pub config: &'a NavOnlineConfig,
    pub replay: &'a Replay,
    /// The explorer's run, and its newest complete episode (the round's data boundary).
    pub run_id: &'a str,
    pub through_episode: &'a str,
    /// The checkpoint folder to continue, and the one to write.
    pub init: &'a Path,
    pub out: PathBuf,
    /// Gradient steps, and the seed of this round's batches.
    pub steps: u64,
    pub seed: u64,
}

/// What a round did.
#[derive(Debug, Clone, Serialize)]
pub struct RoundOutcome {
    pub relabelled_samples: u64,
    pub features_computed: u64,
    pub hindsight_episodes: u64,
    pub hindsight_steps: u64,
    pub report: NavTrainReport,
}

/// Relabels, computes features, trains `round.steps` steps from `round.init` and writes the
/// checkpoint folder `round.out` (config.json with the init's drive, model.safetensors,
/// training.json).
pub async fn train_round(round: Round<'_>) -> Result<RoundOutcome, NavError> {
    let cfg = round.config;
    let relabel_cfg = RelabelConfig {
        run_id: Some(round.run_id.to_string()),
        through_episode: Some(round.through_episode.to_string()),
        ..cfg.relabel.clone()
    };
    let relabelled = relabel(round.lake, &relabel_cfg).await?;
    let encoder = NavEncoder::load(&NavEncoder::default_dir(), &candle_core::Device::Cpu)?;
    let features = compute_features(
        round.lake,
        &encoder,
        &AsOf::Latest,
        &FeatureJobConfig { run_id: Some(round.run_id.to_string()), ..Default::default() },
    )
    .await?;
    let data_cfg = HindsightDataConfig {
        run_id: Some(round.run_id.to_string()),
        rule: relabel_cfg.rule(),
        goal_pose_within_m: cfg.goal_pose_within_m,
        through_episode: Some(round.through_episode.to_string()),
    };
    let hindsight = hindsight_dataset(round.lake, &encoder, &data_cfg).await?;
    let init_cfg: NavPolicyConfig = read_config(round.init)?;
    if init_cfg.encoder_hash != encoder.hash() {
        return Err(NavError::Config(format!(
            "{} was trained on features of encoder {} ({}), not of {} ({})",
            round.init.display(),
            init_cfg.encoder_name,
            init_cfg.encoder_hash,
            encoder.name(),
            encoder.hash()
        )));
    }
    let (mut policy, vars) = NavPolicy::fresh(init_cfg.net.clone(), encoder)?;
    policy.config.drive = init_cfg.drive.clone();
    let weights = round.init.join("model.safetensors");
    let mut loading = vars.clone();
    loading.load(&weights)?;
    let warmup = (cfg.round_warmup_share * round.steps as f64).ceil() as u64;
    let train_cfg = NavTrainConfig {
        steps: round.steps,
        seed: round.seed,
        warmup_steps: warmup.max(1),
        ..cfg.train.clone()
    };
    let data = TrainData {
        episodes: Some(&round.replay.episodes),
        pairs: Some(&round.replay.pairs),
        hindsight: Some(&hindsight),
    };
    let report = train(data, &policy.net, &vars, &train_cfg, |_| {})?;
    std::fs::create_dir_all(&round.out).map_err(|e| NavError::io(&round.out, e))?;
    vars.save(round.out.join("model.safetensors"))?;
    let outcome = RoundOutcome {
        relabelled_samples: relabelled.samples,
        features_computed: features.computed,
        hindsight_episodes: hindsight.episodes.len() as u64,
        hindsight_steps: hindsight.steps() as u64,
        report,
    };
    let write = |name: &str, v: &serde_json::Value| -> Result<(), NavError> {
        let path = round.out.join(name);
        std::fs::write(&path, serde_json::to_string_pretty(v)? + "\n")
            .map_err(|e| NavError::io(&path, e))
    };
    write("config.json", &serde_json::to_value(&policy.config)?)?;
    write(
        "training.json",
        &serde_json::json!({
            "init": round.init.display().to_string(),
            "run_id": round.run_id,
            "through_episode": round.through_episode,
            "online": cfg,
            "train": train_cfg,
            "outcome": outcome,
        }),
    )?;
    info!(
        steps = round.steps,
        hindsight_steps = outcome.hindsight_steps,
        samples_per_s = outcome.report.samples_per_s,
        out = %round.out.display(),
        "online learner: round trained"
    );
    Ok(outcome)
}

fn read_config(dir: &Path) -> Result<NavPolicyConfig, NavError> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).map_err(|e| NavError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| {
        NavError::Config(format!("{}: not a feature-policy config.json ({e})", path.display()))
    })
}
