//! `PretrainJob` (`alldaynav pretrain`): supervised pretraining of the VLA policy on the
//! pretraining data snapshot (DESIGN.md section 4, "Pretraining"; data from
//! [`crate::pretrain_data`]), top to bottom:
//!
//! 1. Resolve the snapshot (`from`: a lake tag or version) and list its pretraining episodes.
//! 2. The schedule is a pure function of the step, so a resumed run continues exactly: the
//!    episodes are shuffled per pass (`seed`, pass), cut into groups of `episodes_per_group`,
//!    and each group serves `steps_per_group` steps; step `s`'s samples, augmentations and
//!    so on come from an RNG seeded with (`seed`, `s`).
//! 3. A group is streamed from the lake when its first step comes: its observations and
//!    transitions are read at the snapshot's versions (`episode_id IN (...)`), and the JPEGs
//!    decoded. Only one group is in memory at a time.
//! 4. A batch is `segments` segments of `segment_len` consecutive steps of one episode. The
//!    frames of a segment, with up to `train_history` frames before it, are each augmented
//!    once and encoded once; every sample of the segment takes its current frame's tokens and
//!    its history's pooled tokens from them (padded and masked where an episode is younger
//!    than the window), so the batch costs about one frame encoding per step, not 64. Goals
//!    are augmented independently of current frames. With `hindsight_share`, a share of the
//!    expert segments take as goal a frame the expert saw a few steps later instead of its
//!    real goal (hindsight relabelling); with `goal_match_pairs`, each segment adds stop-only
//!    samples whose goal is the current view or a far one.
//! 5. Loss: MSE between the predicted and the expert's 8 waypoints, plus `stop_weight` times a
//!    binary cross-entropy on the stop logit (positives weighted `stop_pos_weight`, since an
//!    episode stops once; with `stop_region`, positive wherever the sample's pose is that
//!    close to its goal's). AdamW with global-norm clipping, linear warm-up then cosine decay
//!    to `min_lr_ratio`, on every parameter or, with `train_only`, on those with its prefix.
//! 6. Every `checkpoint_every` steps and at the end: the weights and the optimiser state as
//!    safetensors, a `checkpoints` row (`kind = policy`) with the snapshot's table versions in
//!    `trained_from` and the resolved config, loss so far and lake version in `metrics_json`,
//!    and `loss.csv` plus the loss curve (SVG and PNG) next to the files. A run resumes from
//!    its last checkpoint row.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use alldaynav_lake::{AsOf, Lake, Scan, Snapshot, WriteContext};
use alldaynav_models::policy::{MASKED, PolicyConfig, VlaPolicy};
use alldaynav_queries::plot::{LinePlot, Series};
use alldaynav_schemas::{CheckpointRow, EpisodeRow, ObservationRow, RunRow, TransitionRow};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::JobError;
use crate::augment::{AugmentConfig, augment};
use crate::files::{io_error, write_text};
use crate::optim::{AdamWSettings, AdamWState};

/// Every hyperparameter of pretraining, with the defaults that made the shipped checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainConfig {
    /// Root seed: initial weights, episode order, samples, augmentations.
    pub seed: u64,
    /// The lake snapshot to train from: a tag, or a lake version.
    pub from: String,
    /// Checkpoints and rows are under this run id.
    pub run_id: String,
    pub steps: u64,
    /// Segments per batch, and consecutive steps per segment (batch = their product).
    pub segments: usize,
    pub segment_len: usize,
    /// History frames each sample attends to (at most the policy's window).
    pub train_history: usize,
    pub episodes_per_group: usize,
    pub steps_per_group: u64,
    pub lr: f64,
    pub warmup_steps: u64,
    pub min_lr_ratio: f64,
    pub optimiser: AdamWSettings,
    pub stop_weight: f64,
    pub stop_pos_weight: f64,
    pub checkpoint_every: u64,
    pub augment: AugmentConfig,
    pub policy: PolicyConfig,
    /// Share of segments that end within `approach_steps` steps before an expert's stop
    /// (the rest end anywhere): more of the close-in-and-stop behaviour that success needs.
    pub approach_share: f64,
    pub approach_steps: usize,
    /// Share of the other segments drawn from random-walk episodes (`null`: every labelled
    /// step alike). The paper's 80/20 split is by episode; by step a 150-step walk outweighs
    /// a 30-step expert episode, so uniform draws are more than half walks (18,000 of 33,992
    /// steps in the default data), whose labels lead to a goal mostly out of sight. Policy
    /// rollouts (`pretrain-data`'s `rollout_policy`) count with the walks: whatever is not
    /// an expert episode, whose executed motion is not its labels.
    pub walk_share: Option<f64>,
    /// Goal-matching pairs per segment (0: none). Each pair adds two stop-only samples at the
    /// segment's last step, trained by the stop BCE alone (no waypoint label): one whose goal
    /// is a view from at most 2 steps away in the same episode, independently augmented
    /// (labelled stop), and one whose goal is a view at least `match_negative_gap` steps
    /// away (labelled go on). The expert's own stops are about 2% of the samples, too few to
    /// teach "this is the goal"; these pairs are a balanced, label-free signal for it.
    pub goal_match_pairs: usize,
    pub match_negative_gap: usize,
    /// Share of segments from expert episodes whose goal is relabelled in hindsight (0:
    /// none): the goal becomes the frame the expert saw `hindsight_min_steps` to
    /// `hindsight_max_steps` steps after the segment's last step (the last frame if the
    /// episode ends sooner), the waypoint labels stay. A prefix of a shortest path is a
    /// shortest path, so the labels are the expert's for that goal too; and with a goal a few
    /// metres ahead, mostly in view, where to turn is in the two images (GNM and ViNT train
    /// on such goals only). The expert's real goals are often out of sight from a random
    /// start, where the best a policy that sees only images can do is the mean turn.
    pub hindsight_share: f64,
    pub hindsight_min_steps: usize,
    pub hindsight_max_steps: usize,
    /// Start from these weights instead of random ones: a policy checkpoint id of the lake
    /// or a safetensors path (fine-tuning, or a longer schedule after a short one).
    pub init_from: Option<String>,
    /// `None`: a sample's stop label is the expert's stop, which comes only within 0.2 m and
    /// 10 degrees of the goal's viewpoint (`ExpertConfig`), once an episode. `Some(region)`:
    /// it is whether the sample's own pose is within the region of the goal's pose (the
    /// evaluator's success region is 1 m and 45 degrees), whatever the expert does there, so
    /// the stop learns where stopping counts as success. Poses are the frames' recorded ones
    /// (straight-line distance); a sample without poses keeps the expert's label. Tried on
    /// the shipped checkpoint's stop MLP alone (2026-12-21): SR did not move (BENCHMARKS.md,
    /// "Where the stop is lost").
    pub stop_region: Option<StopRegion>,
    /// Only the parameters whose names start with this are updated (`"stop."`: the stop MLP
    /// alone); the others keep their initial weights. `None`: every parameter.
    pub train_only: Option<String>,
}

/// Where a stop is labelled positive ([`PretrainConfig::stop_region`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StopRegion {
    pub radius_m: f32,
    pub yaw_deg: f32,
}

impl StopRegion {
    /// Whether `pose` is within the region around `goal` (both `[x, y, yaw]`).
    pub fn contains(&self, pose: [f32; 3], goal: [f32; 3]) -> bool {
        let yaw = alldaynav_sim::sim::wrap(pose[2] - goal[2]).abs().to_degrees();
        (pose[0] - goal[0]).hypot(pose[1] - goal[1]) <= self.radius_m && yaw <= self.yaw_deg
    }
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self {
            seed: 7,
            from: "pretrain".into(),
            run_id: "pretrain-policy".into(),
            steps: 1200,
            segments: 8,
            segment_len: 8,
            train_history: 64,
            episodes_per_group: 32,
            steps_per_group: 40,
            lr: 1e-3,
            warmup_steps: 100,
            min_lr_ratio: 0.05,
            optimiser: AdamWSettings::default(),
            stop_weight: 1.0,
            stop_pos_weight: 4.0,
            checkpoint_every: 200,
            // Each of the eight applied with probability 0.25 (0.5 leaves one frame in 256
            // untouched, and training is slower to find the goal in what is left).
            augment: AugmentConfig { probability: 0.25, ..Default::default() },
            policy: PolicyConfig::default(),
            init_from: None,
            approach_share: 0.25,
            approach_steps: 30,
            walk_share: None,
            goal_match_pairs: 0,
            match_negative_gap: 12,
            hindsight_share: 0.0,
            hindsight_min_steps: 4,
            hindsight_max_steps: 24,
            stop_region: None,
            train_only: None,
        }
    }
}

/// One logged step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossPoint {
    pub step: u64,
    pub loss: f32,
    pub waypoint_mse: f32,
    pub stop_bce: f32,
    pub lr: f64,
    pub grad_norm: f32,
}

/// What the job did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PretrainSummary {
    pub run_id: String,
    pub resumed_from_step: u64,
    pub steps: u64,
    pub samples: u64,
    pub seconds: f64,
    pub samples_per_second: f64,
    pub final_loss: f32,
    pub checkpoint: String,
    pub checkpoint_path: PathBuf,
    pub trained_from: Vec<String>,
}

/// The job. Files go to `files` (usually `<lake>/checkpoints`); rows name them by
/// `path_prefix` + file name.
pub struct PretrainJob {
    pub config: PretrainConfig,
    pub files: PathBuf,
    pub path_prefix: String,
    pub device: Device,
    /// Stop (with a checkpoint) after this step, as if interrupted; the next run resumes.
    pub stop_after: Option<u64>,
}

/// One episode of the group in memory.
struct EpisodeData {
    /// Frames by step.
    frames: Vec<RgbImage>,
    goals: BTreeMap<String, RgbImage>,
    /// An expert episode (`goal_source = expert`): its executed motion is its labels.
    expert: bool,
    /// The label of the step from frame `t`: goal id, 24 waypoint floats, stop.
    labels: Vec<Option<(String, Vec<f32>, bool)>>,
    /// Recorded poses `[x, y, yaw]` of the frames (by step) and of the goals (by id).
    poses: Vec<Option<[f32; 3]>>,
    goal_poses: BTreeMap<String, [f32; 3]>,
}

/// The learning rate at `step` (0-based): linear warm-up, then cosine to `min_lr_ratio`.
pub fn lr_at(cfg: &PretrainConfig, step: u64) -> f64 {
    alldaynav_models::optim::warmup_cosine_lr(
        cfg.lr,
        cfg.min_lr_ratio,
        cfg.warmup_steps,
        cfg.steps,
        step,
    )
}

/// The stop label of the sample at frame `p` of `ep` whose goal is `goal_id`, or frame
/// `hindsight` of the episode (see [`PretrainConfig::stop_region`]).
fn stop_label(
    region: Option<StopRegion>,
    ep: &EpisodeData,
    p: usize,
    goal_id: &str,
    hindsight: Option<usize>,
    expert_stop: bool,
) -> bool {
    let goal = match hindsight {
        Some(g) => ep.poses.get(g).copied().flatten(),
        None => ep.goal_poses.get(goal_id).copied(),
    };
    match (region, ep.poses.get(p).copied().flatten(), goal) {
        (Some(region), Some(pose), Some(goal)) => region.contains(pose, goal),
        _ => expert_stop,
    }
}

/// `log(1 + exp(x))`, stable for large |x|.
fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// The two goal views of a goal-matching pair for a sample at frame `t` of an episode of
/// `frames` frames: one at most 2 steps away (the same place), and one at least `gap` steps
/// away if the episode has one (`None` otherwise).
fn match_views(
    frames: usize,
    t: usize,
    gap: usize,
    rng: &mut ChaCha8Rng,
) -> (usize, Option<usize>) {
    let near = (t + rng.random_range(0..5usize)).saturating_sub(2).min(frames - 1);
    let far: Vec<usize> = (0..frames).filter(|f| f.abs_diff(t) >= gap.max(3)).collect();
    let pick = rng.random_range(0..far.len().max(1));
    (near, far.get(pick).copied())
}

/// The hindsight goal of a segment ending at frame `t` of an episode of `frames` frames: a
/// frame `min..=max` steps later, the last frame if the episode ends sooner.
fn hindsight_frame(frames: usize, t: usize, min: usize, max: usize, rng: &mut ChaCha8Rng) -> usize {
    let k = rng.random_range(min..=max.max(min));
    (t + k).min(frames - 1)
}

/// The frame whose view replaces the real goal of a segment ending at frame `t`, if the
/// segment is relabelled in hindsight: with probability `hindsight_share`, and only in
/// expert episodes (a random walk's labels are not the motion it executed). Draws nothing
/// when hindsight is off, so a run without it draws what it did before.
fn segment_hindsight_goal(
    cfg: &PretrainConfig,
    expert: bool,
    frames: usize,
    t: usize,
    rng: &mut ChaCha8Rng,
) -> Option<usize> {
    if cfg.hindsight_share <= 0.0 || rng.random::<f64>() >= cfg.hindsight_share {
        return None;
    }
    let g = hindsight_frame(frames, t, cfg.hindsight_min_steps, cfg.hindsight_max_steps, rng);
    expert.then_some(g)
}

fn step_rng(seed: u64, step: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

fn decode(row: &ObservationRow) -> Result<RgbImage, JobError> {
    image::load_from_memory(&row.image)
        .map(|i| i.to_rgb8())
        .map_err(|e| JobError::Image(format!("observation {}: {e}", row.obs_id)))
}

impl PretrainJob {
    fn check(&self) -> Result<(), JobError> {
        let c = &self.config;
        if c.segments == 0 || c.segment_len == 0 || c.episodes_per_group == 0 {
            return Err(JobError::Config(
                "pretrain: segments, segment_len and episodes_per_group must be at least 1".into(),
            ));
        }
        if c.train_history > c.policy.history_window {
            return Err(JobError::Config(format!(
                "pretrain: train_history {} is more than the policy's window {}",
                c.train_history, c.policy.history_window
            )));
        }
        if !(0.0..=1.0).contains(&c.hindsight_share)
            || c.hindsight_min_steps == 0
            || c.hindsight_max_steps < c.hindsight_min_steps
        {
            return Err(JobError::Config(format!(
                "pretrain: hindsight_share {} must be in [0, 1] and 1 <= hindsight_min_steps {} <= hindsight_max_steps {}",
                c.hindsight_share, c.hindsight_min_steps, c.hindsight_max_steps
            )));
        }
        if c.walk_share.is_some_and(|w| !(0.0..=1.0).contains(&w)) {
            return Err(JobError::Config(format!(
                "pretrain: walk_share {:?} must be in [0, 1] (or null for uniform draws)",
                c.walk_share
            )));
        }
        if let Some(r) = c.stop_region
            && !(r.radius_m > 0.0 && r.yaw_deg > 0.0 && r.yaw_deg <= 180.0)
        {
            return Err(JobError::Config(format!(
                "pretrain: stop_region {r:?} needs radius_m > 0 and yaw_deg in (0, 180] (the \
                 evaluator's success region is 1 m and 45 degrees)"
            )));
        }
        if c.steps_per_group == 0 || c.checkpoint_every == 0 || c.steps == 0 {
            return Err(JobError::Config(
                "pretrain: steps, steps_per_group and checkpoint_every must be at least 1".into(),
            ));
        }
        Ok(())
    }

    /// The pretraining episodes of the snapshot, sorted by id, and which of them are expert
    /// episodes (`goal_source = expert`).
    async fn episodes(
        lake: &Lake,
        snap: &Snapshot,
    ) -> Result<(Vec<String>, BTreeSet<String>), JobError> {
        let runs: Vec<RunRow> = lake
            .read(Some(snap.versions["runs"]), &Scan::default().filter("kind = 'pretrain'"))
            .await?;
        if runs.is_empty() {
            return Err(JobError::Config(
                "the snapshot has no pretraining runs (kind = pretrain): run `alldaynav pretrain-data` first".into(),
            ));
        }
        let ids: Vec<String> = runs.into_iter().map(|r| r.run_id).collect();
        let eps: Vec<EpisodeRow> = lake
            .read(
                Some(snap.versions["episodes"]),
                &Scan::default()
                    .filter(format!("run_id IN ({})", alldaynav_lake::sql_strings(&ids))),
            )
            .await?;
        let experts = eps
            .iter()
            .filter(|e| e.goal_source == "expert")
            .map(|e| e.episode_id.clone())
            .collect();
        let mut out: Vec<String> = eps.into_iter().map(|e| e.episode_id).collect();
        out.sort();
        Ok((out, experts))
    }

    /// Streams one group of episodes from the snapshot.
    async fn load_group(
        lake: &Lake,
        snap: &Snapshot,
        ids: &[String],
        experts: &BTreeSet<String>,
    ) -> Result<Vec<EpisodeData>, JobError> {
        let filter = format!("episode_id IN ({})", alldaynav_lake::sql_strings(ids));
        let obs: Vec<ObservationRow> = lake
            .read(Some(snap.versions["observations"]), &Scan::default().filter(filter.clone()))
            .await?;
        let trs: Vec<TransitionRow> =
            lake.read(Some(snap.versions["transitions"]), &Scan::default().filter(filter)).await?;
        let mut by_ep: BTreeMap<String, EpisodeData> = ids
            .iter()
            .map(|i| {
                let e = EpisodeData {
                    frames: vec![],
                    goals: BTreeMap::new(),
                    expert: experts.contains(i),
                    labels: vec![],
                    poses: vec![],
                    goal_poses: BTreeMap::new(),
                };
                (i.clone(), e)
            })
            .collect();
        type Frame = (i64, RgbImage, Option<[f32; 3]>);
        let mut frames: BTreeMap<String, Vec<Frame>> = BTreeMap::new();
        for o in &obs {
            let ep = o.episode_id.clone().unwrap_or_default();
            let Some(e) = by_ep.get_mut(&ep) else { continue };
            let pose = match (o.pose_x, o.pose_y, o.pose_yaw) {
                (Some(x), Some(y), Some(yaw)) => Some([x, y, yaw]),
                _ => None,
            };
            if o.step < 0 {
                e.goals.insert(o.obs_id.clone(), decode(o)?);
                if let Some(p) = pose {
                    e.goal_poses.insert(o.obs_id.clone(), p);
                }
            } else {
                frames.entry(ep).or_default().push((o.step, decode(o)?, pose));
            }
        }
        for (ep, mut f) in frames {
            f.sort_by_key(|(s, ..)| *s);
            let e = by_ep.get_mut(&ep).expect("listed");
            e.labels = vec![None; f.len()];
            e.poses = f.iter().map(|(.., p)| *p).collect();
            e.frames = f.into_iter().map(|(_, i, _)| i).collect();
        }
        for t in trs {
            let Some(e) = by_ep.get_mut(&t.episode_id) else { continue };
            let s = t.step as usize;
            if s < e.labels.len() && e.goals.contains_key(&t.goal_id) {
                e.labels[s] = Some((t.goal_id, t.action.0.to_vec(), t.stop));
            }
        }
        Ok(by_ep.into_values().filter(|e| e.labels.iter().any(|l| l.is_some())).collect())
    }

    /// Which episodes group `g` holds (the order reshuffled each pass).
    fn group_ids(&self, episodes: &[String], g: u64) -> Vec<String> {
        episode_group(episodes, self.config.episodes_per_group, self.config.seed, 20, g)
    }

    /// Loads the latest checkpoint of this run, if any: (row, loss history).
    async fn resume_point(
        &self,
        lake: &Lake,
    ) -> Result<Option<(CheckpointRow, Vec<LossPoint>)>, JobError> {
        crate::checkpoints::resume_point(lake, &self.config.run_id, &self.config, "run", |_| {})
            .await
    }

    pub async fn run(&self, lake: &Lake) -> Result<PretrainSummary, JobError> {
        self.check()?;
        crate::allocator::keep_freed_memory();
        let cfg = &self.config;
        let dev = &self.device;
        let snap = lake.resolve(&AsOf::parse(&cfg.from)).await?;
        let trained_from: Vec<String> = ["runs", "episodes", "observations", "transitions"]
            .iter()
            .map(|t| format!("{t}@{}", snap.versions[*t]))
            .collect();
        let (episodes, experts) = Self::episodes(lake, &snap).await?;
        std::fs::create_dir_all(&self.files).map_err(|e| io_error(&self.files, e))?;

        let varmap = VarMap::new();
        let policy =
            VlaPolicy::new(&cfg.policy, VarBuilder::from_varmap(&varmap, DType::F32, dev))?;
        alldaynav_models::tiny::randomise(&varmap, cfg.seed, &[])?;
        if let Some(init) = &cfg.init_from {
            let path = self.init_path(lake, init).await?;
            let fresh = init_weights(&varmap, &path)?;
            info!(from = %path.display(), kept_seeded = ?fresh, "initial weights");
        }
        let mut opt = AdamWState::new(&varmap, cfg.optimiser.clone())?;
        if let Some(prefix) = &cfg.train_only {
            opt.retain(|name| name.starts_with(prefix.as_str()));
            if opt.variables() == 0 {
                return Err(JobError::Config(format!(
                    "train_only {prefix:?}: no parameter of the policy starts with it (the \
                     stop MLP's are `stop.*`, with `\"stop_head\": \"separate\"` or \
                     `\"detached\"`)"
                )));
            }
            info!(prefix = %prefix, variables = opt.variables(), "training only these");
        }
        let (mut start, mut losses, mut version) = (0u64, Vec::new(), 0i64);
        if let Some((row, l)) = self.resume_point(lake).await? {
            let model = self.resolve_path(&row.path);
            let mut vm = varmap.clone();
            vm.load(&model)?;
            opt.load(&optimiser_path(&model))?;
            (start, losses, version) = (row.train_step as u64, l, row.version);
            info!(run = %cfg.run_id, step = start, "resuming pretraining");
        }
        if start >= cfg.steps {
            info!(run = %cfg.run_id, "already trained to the last step");
        }
        let run_row = RunRow {
            run_id: cfg.run_id.clone(),
            kind: "train".into(),
            started_at: alldaynav_lake::now_micros(),
            seed: cfg.seed as i64,
            config_json: serde_json::to_string(cfg)?,
            code_version: env!("CARGO_PKG_VERSION").into(),
            scene: None,
            source: format!("lake:{}", cfg.from),
        };
        // One runs row per run, also when a run stopped before its first checkpoint.
        let known: Vec<RunRow> = lake
            .read(
                None,
                &Scan::default()
                    .filter(format!("run_id = {}", alldaynav_lake::sql_string(&cfg.run_id))),
            )
            .await?;
        if known.is_empty() {
            lake.append(
                &[run_row],
                &WriteContext::new("pretrain", &cfg.run_id).reading(&snap, &[]),
            )
            .await?;
        }

        let bar = crate::progress::bar(cfg.steps, "pretraining (steps)");
        bar.set_position(start);
        let t0 = Instant::now();
        let mut group: Option<(u64, Vec<EpisodeData>)> = None;
        let mut samples = 0u64;
        let mut last = None;
        let end = self.stop_after.map_or(cfg.steps, |s| s.clamp(start, cfg.steps));
        for step in start..end {
            let g = step / cfg.steps_per_group;
            if group.as_ref().map(|(k, _)| *k) != Some(g) {
                let ids = self.group_ids(&episodes, g);
                group = Some((g, Self::load_group(lake, &snap, &ids, &experts).await?));
            }
            let data = &group.as_ref().expect("loaded").1;
            if data.is_empty() {
                return Err(JobError::Config(
                    "a group of pretraining episodes has no labelled steps".into(),
                ));
            }
            let mut rng = step_rng(cfg.seed, step);
            let batch = self.batch(&policy, data, &mut rng)?;
            let lr = lr_at(cfg, step);
            let stats = opt.update(&batch.step.grads, lr)?;
            samples += batch.samples as u64;
            let point = LossPoint {
                step: step + 1,
                loss: batch.step.loss,
                waypoint_mse: batch.step.mse,
                stop_bce: batch.step.bce,
                lr,
                grad_norm: stats.grad_norm as f32,
            };
            losses.push(point);
            bar.set_message(format!(
                "loss {:.4} mse {:.4} stop {:.4}",
                point.loss, point.waypoint_mse, point.stop_bce
            ));
            bar.inc(1);
            if (step + 1) % cfg.checkpoint_every == 0 || step + 1 == end {
                version += 1;
                last = Some(
                    self.checkpoint(
                        lake,
                        &snap,
                        &varmap,
                        &opt,
                        &losses,
                        step + 1,
                        version,
                        &trained_from,
                    )
                    .await?,
                );
            }
        }
        bar.finish_and_clear();
        let seconds = t0.elapsed().as_secs_f64();
        let (checkpoint, checkpoint_path) = match last {
            Some(c) => c,
            None => {
                let row = self.resume_point(lake).await?.map(|(r, _)| r);
                let row = row.ok_or_else(|| JobError::Config("no checkpoint written".into()))?;
                let p = self.resolve_path(&row.path);
                (row.checkpoint_id, p)
            }
        };
        Ok(PretrainSummary {
            run_id: cfg.run_id.clone(),
            resumed_from_step: start,
            steps: end,
            samples,
            seconds,
            samples_per_second: samples as f64 / seconds.max(1e-9),
            final_loss: losses.last().map(|l| l.loss).unwrap_or(f32::NAN),
            checkpoint,
            checkpoint_path,
            trained_from,
        })
    }

    /// The weights file of `init`: a policy checkpoint id of the lake, else a path.
    async fn init_path(&self, lake: &Lake, init: &str) -> Result<PathBuf, JobError> {
        let path = match crate::checkpoints::policy_checkpoint(lake, init).await? {
            Some(r) => self.resolve_path(&r.path),
            None => PathBuf::from(init),
        };
        if !path.is_file() {
            return Err(JobError::Config(format!(
                "init_from `{init}`: neither a policy checkpoint id of the lake nor a weights file"
            )));
        }
        Ok(path)
    }

    fn resolve_path(&self, p: &str) -> PathBuf {
        crate::checkpoints::checkpoint_file(&self.files, &self.path_prefix, p)
    }

    #[allow(clippy::too_many_arguments)]
    async fn checkpoint(
        &self,
        lake: &Lake,
        snap: &Snapshot,
        varmap: &VarMap,
        opt: &AdamWState,
        losses: &[LossPoint],
        step: u64,
        version: i64,
        trained_from: &[String],
    ) -> Result<(String, PathBuf), JobError> {
        let cfg = &self.config;
        let id = format!("{}-s{step:06}", cfg.run_id);
        let file = format!("{id}.safetensors");
        let path = self.files.join(&file);
        varmap.save(&path)?;
        opt.save(&optimiser_path(&path))?;
        let recent = &losses[losses.len().saturating_sub(50)..];
        let mean = recent.iter().map(|l| l.loss).sum::<f32>() / recent.len().max(1) as f32;
        let metrics = serde_json::json!({
            "loss_last_50": mean,
            "lake_version": snap.lake_version,
            "from": cfg.from,
            "config": cfg,
            "losses": losses,
        });
        let row = CheckpointRow {
            checkpoint_id: id.clone(),
            run_id: cfg.run_id.clone(),
            kind: "policy".into(),
            version,
            path: format!("{}{file}", self.path_prefix),
            trained_from: trained_from.to_vec(),
            train_step: step as i64,
            metrics_json: serde_json::to_string(&metrics)?,
            created_at: alldaynav_lake::now_micros(),
        };
        write_loss_files(&self.files, &cfg.run_id, losses)?;
        lake.append(
            &[row],
            &WriteContext::new("pretrain", &cfg.run_id)
                .reading(snap, &["runs", "episodes", "observations", "transitions"])
                .with_params(cfg),
        )
        .await?;
        info!(checkpoint = %id, loss = mean, "policy checkpoint");
        Ok((id, path))
    }

    /// One training batch and its loss.
    fn batch(
        &self,
        policy: &VlaPolicy,
        data: &[EpisodeData],
        rng: &mut ChaCha8Rng,
    ) -> Result<Batch, JobError> {
        let cfg = &self.config;
        let dev = &self.device;
        let pc = &cfg.policy;
        // Labelled steps of the group, to draw segment ends uniformly over samples.
        let labelled: Vec<(usize, usize)> = data
            .iter()
            .enumerate()
            .flat_map(|(e, d)| {
                d.labels.iter().enumerate().filter(|(_, l)| l.is_some()).map(move |(t, _)| (e, t))
            })
            .collect();
        type Steps = Vec<(usize, usize)>;
        let (walks, experts): (Steps, Steps) = labelled.iter().partition(|(e, _)| !data[*e].expert);
        // The last steps before an expert's stop: the goal is in view and the policy learns
        // to close in and stop (what success is made of).
        let approach: Vec<(usize, usize)> = data
            .iter()
            .enumerate()
            .flat_map(|(e, d)| {
                let stop = d.labels.iter().rposition(|l| l.as_ref().is_some_and(|l| l.2));
                let from = stop.map_or(usize::MAX, |s| s.saturating_sub(cfg.approach_steps));
                let to = stop.map_or(0, |s| s + 1);
                (from..to).filter(move |t| d.labels[*t].is_some()).map(move |t| (e, t))
            })
            .collect();
        // Frames a sample sees as its current frame are augmented and trained through; the
        // frames before a segment only ever appear as history, so they are encoded without
        // gradient (and, like every history frame at run time, not augmented).
        let mut cur_imgs: Vec<RgbImage> = Vec::new();
        let mut hist_imgs: Vec<RgbImage> = Vec::new();
        let mut goal_imgs: Vec<RgbImage> = Vec::new();
        let mut samples: Vec<SampleRef> = Vec::new();
        let pools = SegmentPools {
            labelled: &labelled,
            approach: &approach,
            walks: &walks,
            experts: &experts,
        };
        for _ in 0..cfg.segments {
            let (e, t_end) = segment_end(cfg, &pools, rng);
            let ep = &data[e];
            let p0 = (t_end + 1).saturating_sub(cfg.segment_len);
            let f0 = p0.saturating_sub(cfg.train_history);
            let (hbase, cbase) = (hist_imgs.len(), cur_imgs.len());
            hist_imgs.extend(ep.frames[f0..p0].iter().cloned());
            for f in p0..=t_end {
                cur_imgs.push(augment(&ep.frames[f], &cfg.augment, rng).0);
            }
            let frame = |f: usize| {
                if f < p0 {
                    FrameRef::HistoryOnly(hbase + f - f0)
                } else {
                    FrameRef::Current(cbase + f - p0)
                }
            };
            let mut goals: BTreeMap<&str, usize> = BTreeMap::new();
            let hindsight_frame =
                segment_hindsight_goal(cfg, ep.expert, ep.frames.len(), t_end, rng);
            let hindsight = hindsight_frame.map(|g| {
                goal_imgs.push(augment(&ep.frames[g], &cfg.augment, rng).0);
                goal_imgs.len() - 1
            });
            let segment_start = samples.len();
            for p in p0..=t_end {
                let Some((goal_id, action, stop)) = &ep.labels[p] else { continue };
                let gi = match hindsight.or_else(|| goals.get(goal_id.as_str()).copied()) {
                    Some(i) => i,
                    None => {
                        goal_imgs.push(augment(&ep.goals[goal_id], &cfg.augment, rng).0);
                        goals.insert(goal_id, goal_imgs.len() - 1);
                        goal_imgs.len() - 1
                    }
                };
                let h0 = p.saturating_sub(cfg.train_history).max(f0);
                let hist = (h0..p).map(|j| (frame(j), p - j)).collect();
                let stop = stop_label(cfg.stop_region, ep, p, goal_id, hindsight_frame, *stop);
                samples.push(SampleRef {
                    current: cbase + p - p0,
                    history: hist,
                    goal: gi,
                    action: Some(action.clone()),
                    stop,
                });
            }
            // The pairs share the segment's last labelled sample's current frame and history.
            let Some(last) = samples[segment_start..].last().cloned() else { continue };
            for _ in 0..cfg.goal_match_pairs {
                let (near, far) = match_views(ep.frames.len(), t_end, cfg.match_negative_gap, rng);
                for (f, stop) in [(Some(near), true), (far, false)] {
                    // Without a far view (a short episode) the negative is another
                    // episode's frame.
                    let img = match f {
                        Some(f) => &ep.frames[f],
                        None => {
                            let o = &data
                                [(e + 1 + rng.random_range(0..data.len().max(2) - 1)) % data.len()];
                            &o.frames[rng.random_range(0..o.frames.len())]
                        }
                    };
                    goal_imgs.push(augment(img, &cfg.augment, rng).0);
                    samples.push(SampleRef {
                        goal: goal_imgs.len() - 1,
                        action: None,
                        stop,
                        ..last.clone()
                    });
                }
            }
        }
        let to_tensor = |imgs: &[RgbImage]| -> Result<Tensor, JobError> {
            let ts = imgs
                .iter()
                .map(|i| alldaynav_models::policy::image_tensor(i, pc, dev))
                .collect::<candle_core::Result<Vec<_>>>()?;
            Ok(Tensor::cat(&ts, 0)?)
        };
        let history_only = if hist_imgs.is_empty() { None } else { Some(to_tensor(&hist_imgs)?) };
        let step = batch_grads(
            policy,
            cfg,
            &to_tensor(&cur_imgs)?,
            history_only.as_ref(),
            &to_tensor(&goal_imgs)?,
            &samples,
            Some(SHARD_SAMPLES),
        )?;
        Ok(Batch { samples: samples.len(), step })
    }
}

/// Where a batch's segments may end: (episode, step) pairs of the group.
struct SegmentPools<'a> {
    labelled: &'a [(usize, usize)],
    approach: &'a [(usize, usize)],
    walks: &'a [(usize, usize)],
    experts: &'a [(usize, usize)],
}

/// The step a segment ends at: with `approach_share` one in the last steps before an expert's
/// stop, else with `walk_share` one of a random walk or of an expert episode, else any
/// labelled step. `labelled` must not be empty.
fn segment_end(
    cfg: &PretrainConfig,
    pools: &SegmentPools<'_>,
    rng: &mut ChaCha8Rng,
) -> (usize, usize) {
    // Draw both numbers whatever the outcome, so the stream does not depend on it.
    let (coin, k) = (rng.random::<f64>(), rng.random::<u64>() as usize);
    // A third number only with a walk share, so the stream without one is as before.
    let walk = cfg.walk_share.map(|w| rng.random::<f64>() < w);
    let pick = |pool: &[(usize, usize)]| pool[k % pool.len()];
    if coin < cfg.approach_share && !pools.approach.is_empty() {
        return pick(pools.approach);
    }
    match walk {
        Some(true) if !pools.walks.is_empty() => pick(pools.walks),
        Some(_) if !pools.experts.is_empty() => pick(pools.experts),
        _ => pick(pools.labelled),
    }
}

struct Batch {
    step: StepGrads,
    samples: usize,
}

/// Where a sample's frame is in a batch: among the frames some sample sees as its current
/// frame (encoded with gradient), or among those only ever seen as history (without).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameRef {
    Current(usize),
    HistoryOnly(usize),
}

/// One labelled sample of a batch: its current frame, its history frames (oldest first, with
/// their age in steps), its goal image and the expert's label.
#[derive(Debug, Clone)]
pub struct SampleRef {
    pub current: usize,
    pub history: Vec<(FrameRef, usize)>,
    pub goal: usize,
    /// The 8 waypoints' (dx, dy, dtheta), normalised; none for a stop-only sample.
    pub action: Option<Vec<f32>>,
    pub stop: bool,
}

/// A batch's loss and its parts.
pub struct BatchLoss {
    /// Waypoint MSE + `stop_weight` * stop BCE, to back-propagate.
    pub loss: Tensor,
    pub mse: f32,
    pub bce: f32,
}

/// What a loss is divided by: the whole batch's labelled samples (the waypoint MSE's mean)
/// and samples (the BCE's), also where a shard of the batch computes its part.
#[derive(Debug, Clone, Copy)]
struct LossNorm {
    labelled: usize,
    samples: usize,
}

impl LossNorm {
    fn of(samples: &[SampleRef]) -> Self {
        Self {
            labelled: samples.iter().filter(|s| s.action.is_some()).count(),
            samples: samples.len(),
        }
    }
}

/// The pretraining loss of one batch (what `alldaynav pretrain` steps on, and what `alldaynav
/// bench train-step --net policy` times): frames [N, 3, H, W] in [0, 1] seen as some sample's
/// current frame (`current`, encoded with gradient), frames only ever seen as history
/// (`history_only`, encoded without gradient) and goal images (`goals`, with gradient); every
/// frame is encoded once however many samples see it. Waypoint MSE plus a BCE on the stop with
/// positives weighted by `stop_pos_weight`.
pub fn batch_loss(
    policy: &VlaPolicy,
    cfg: &PretrainConfig,
    current: &Tensor,
    history_only: Option<&Tensor>,
    goals: &Tensor,
    samples: &[SampleRef],
) -> Result<BatchLoss, JobError> {
    loss_part(policy, cfg, current, history_only, goals, samples, LossNorm::of(samples))
}

/// [`batch_loss`] of `samples`, part of a batch whose whole is `norm`: the sums of its
/// squared errors and BCE terms over the whole batch's counts, so the parts of a split batch
/// add up to the whole batch's loss.
fn loss_part(
    policy: &VlaPolicy,
    cfg: &PretrainConfig,
    current: &Tensor,
    history_only: Option<&Tensor>,
    goals: &Tensor,
    samples: &[SampleRef],
    norm: LossNorm,
) -> Result<BatchLoss, JobError> {
    let pc = policy.config();
    let dev = current.device();
    let nc = current.dim(0)?;
    let current_frames = current;
    let cur_enc = policy.encode_frames(current)?;
    let mut pooled = policy.pool_history(&cur_enc)?;
    if let Some(h) = history_only {
        let h = policy.encode_frames(h)?.detach();
        pooled = Tensor::cat(&[pooled, policy.pool_history(&h)?], 0)?;
    }
    let index = |f: &FrameRef| match f {
        FrameRef::Current(i) => *i,
        FrameRef::HistoryOnly(i) => nc + *i,
    };
    let genc = policy.encode_frames(goals)?;
    let d = pc.d_model;
    let idx = |v: Vec<u32>| Tensor::from_vec(v.clone(), v.len(), dev);
    let b = samples.len();
    let current =
        cur_enc.index_select(&idx(samples.iter().map(|s| s.current as u32).collect())?, 0)?;
    let goal = genc.index_select(&idx(samples.iter().map(|s| s.goal as u32).collect())?, 0)?;
    let hmax = samples.iter().map(|s| s.history.len()).max().unwrap_or(0);
    let history = if hmax == 0 {
        None
    } else {
        let mut hidx = Vec::with_capacity(b * hmax * 4);
        let mut hbias = Vec::with_capacity(b * hmax * 4);
        for s in samples {
            for _ in 0..hmax - s.history.len() {
                hidx.extend([0u32; 4]);
                hbias.extend([MASKED; 4]);
            }
            for (f, age) in &s.history {
                let f = index(f);
                hidx.extend((0..4).map(|q| (f * 4 + q) as u32));
                hbias.extend([policy.decay(*age); 4]);
            }
        }
        let flat = pooled.reshape((pooled.dim(0)? * 4, d))?;
        let h = flat.index_select(&idx(hidx)?, 0)?.reshape((b, hmax * 4, d))?;
        Some((h, Tensor::from_vec(hbias, (b, hmax * 4), dev)?))
    };
    // Early fusion reads each sample's goal and current frames themselves.
    let fused = if pc.early_fusion {
        let pick = |v: Vec<u32>, t: &Tensor| t.index_select(&idx(v)?, 0);
        let g = pick(samples.iter().map(|s| s.goal as u32).collect(), goals)?;
        let c = pick(samples.iter().map(|s| s.current as u32).collect(), current_frames)?;
        policy.fuse(&g, &c)?
    } else {
        None
    };
    let out = policy.forward_batch(
        &goal,
        &current,
        history.as_ref().map(|(h, m)| (h, m)),
        fused.as_ref(),
    )?;
    // The waypoint MSE over the samples with a waypoint label.
    let labelled: Vec<u32> =
        (0..b as u32).filter(|i| samples[*i as usize].action.is_some()).collect();
    let waypoints = if labelled.len() == b {
        out.waypoints.clone()
    } else {
        out.waypoints.index_select(&idx(labelled.clone())?, 0)?
    };
    let target: Vec<f32> =
        samples.iter().filter_map(|s| s.action.as_ref()).flatten().copied().collect();
    let target = Tensor::from_vec(target, (labelled.len(), pc.waypoints, 3), dev)?;
    // `mean_all` is this sum over the element count: the whole batch's loss is unchanged.
    let mse = if labelled.is_empty() {
        Tensor::zeros((), DType::F32, dev)?
    } else {
        ((&waypoints - &target)?.sqr()?.sum_all()? / (norm.labelled * pc.waypoints * 3) as f64)?
    };
    tracing::debug!(
        pred_var = waypoints.flatten_to(0)?.var(0)?.mean_all()?.to_scalar::<f32>()?,
        target_var = target.flatten_to(0)?.var(0)?.mean_all()?.to_scalar::<f32>()?,
        current_var = current.flatten_to(0)?.var(0)?.mean_all()?.to_scalar::<f32>()?,
        // What the head reads: how much of the readout state differs between samples.
        state_var = out.state.var(0)?.mean_all()?.to_scalar::<f32>()?,
        // The first waypoint's turn and forward step, predicted against labelled: whether
        // what it explains is steering.
        turn_corr = first_waypoint_corr(&waypoints, &target, 2)?,
        forward_corr = first_waypoint_corr(&waypoints, &target, 0)?,
        "batch spread across samples"
    );
    let y: Vec<f32> = samples.iter().map(|s| if s.stop { 1.0 } else { 0.0 }).collect();
    let y = Tensor::from_vec(y, b, dev)?;
    let z = &out.stop_logit;
    // -[w y log s(z) + (1 - y) log(1 - s(z))] = w y softplus(-z) + (1 - y) softplus(z)
    let bce = (((&y * cfg.stop_pos_weight)? * softplus(&z.neg()?)?)?
        .add(&((1.0 - &y)? * softplus(z)?)?)?
        .sum_all()?
        / norm.samples as f64)?;
    let loss = (&mse + (&bce * cfg.stop_weight)?)?;
    Ok(BatchLoss { mse: mse.to_scalar::<f32>()?, bce: bce.to_scalar::<f32>()?, loss })
}

/// Samples a shard of a split batch holds (about: shards are whole groups of samples). Measured
/// on the shipped recipe (64 samples, `alldaynav bench train-step --net policy`, BENCHMARKS.md),
/// shards of 8 step faster than the whole batch also on one thread (the step's temporaries stay
/// in the caches) and keep two threads busy.
pub const SHARD_SAMPLES: usize = 8;

/// One training step's gradients (the shards' summed, in the shards' order) and its loss.
pub struct StepGrads {
    pub grads: GradStore,
    /// Waypoint MSE + `stop_weight` * stop BCE.
    pub loss: f32,
    pub mse: f32,
    pub bce: f32,
}

/// [`batch_loss`] and its backward, the batch split into shards of about `shard_samples`
/// samples (`None`: the whole batch at once, its products on
/// [`alldaynav_models::blas::threads`]). A shard is whole groups of samples that share no frame
/// ([`shard_groups`]); it encodes its own frames and runs its forward and backward on one of
/// rayon's threads, its products on that thread alone, so candle's element-wise ops and
/// backward, single-threaded, run side by side instead of one after the other. Each shard's
/// loss is its part of the whole batch's ([`loss_part`]) and the shards' gradients are summed
/// in the shards' order, so the step is the whole batch's up to float rounding, and the same
/// on any number of threads.
pub fn batch_grads(
    policy: &VlaPolicy,
    cfg: &PretrainConfig,
    current: &Tensor,
    history_only: Option<&Tensor>,
    goals: &Tensor,
    samples: &[SampleRef],
    shard_samples: Option<usize>,
) -> Result<StepGrads, JobError> {
    use rayon::prelude::*;
    let norm = LossNorm::of(samples);
    let groups = match shard_samples {
        Some(k) => shard_groups(samples, samples.len().div_ceil(k.max(1))),
        None => Vec::new(),
    };
    if groups.len() < 2 {
        let l = loss_part(policy, cfg, current, history_only, goals, samples, norm)?;
        let loss = l.loss.to_scalar::<f32>()?;
        return Ok(StepGrads { grads: l.loss.backward()?, loss, mse: l.mse, bce: l.bce });
    }
    let parts = groups
        .par_iter()
        .map(|members| {
            alldaynav_models::blas::with_product_threads(1, || {
                let shard = Shard::of(current, history_only, goals, samples, members)?;
                let l = loss_part(
                    policy,
                    cfg,
                    &shard.current,
                    shard.history_only.as_ref(),
                    &shard.goals,
                    &shard.samples,
                    norm,
                )?;
                // The store holds the variables' gradients only (candle drops the others').
                Ok((l.loss.to_scalar::<f32>()?, l.mse, l.bce, l.loss.backward()?))
            })
        })
        .collect::<Result<Vec<_>, JobError>>()?;
    let mut parts = parts.into_iter();
    let (loss, mse, bce, grads) = parts.next().expect("two shards or more");
    let mut step = StepGrads { grads, loss, mse, bce };
    for (loss, mse, bce, grads) in parts {
        step.loss += loss;
        step.mse += mse;
        step.bce += bce;
        step.grads.extend(grads)?;
    }
    Ok(step)
}

/// Splits a batch's samples into at most `n` shards that share no frame: samples that see a
/// frame in common (a segment's samples, its stop-only samples) are one group, and whole
/// groups, in the batch's order, fill the shards to about `len / n` samples each. Each shard
/// lists its samples in the batch's order; fewer than `n` shards where there are fewer groups.
pub(crate) fn shard_groups(samples: &[SampleRef], n: usize) -> Vec<Vec<usize>> {
    // Frames by kind (0 current, 1 history-only, 2 goal) and index.
    let links: Vec<Vec<(u8, usize)>> = samples
        .iter()
        .map(|s| {
            let history = s.history.iter().map(|(f, _)| match f {
                FrameRef::Current(c) => (0, *c),
                FrameRef::HistoryOnly(h) => (1, *h),
            });
            [(0, s.current), (2, s.goal)].into_iter().chain(history).collect()
        })
        .collect();
    shards_sharing_nothing(&links, n)
}

/// Splits items into at most `n` shards so that items sharing a key (`links[i]`: item i's
/// keys) are in one shard: linked items form a group, and whole groups, in the items'
/// order, fill the shards to about `len / n` items each. Each shard lists its items in
/// order; fewer than `n` shards where there are fewer groups.
pub(crate) fn shards_sharing_nothing(links: &[Vec<(u8, usize)>], n: usize) -> Vec<Vec<usize>> {
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let len = links.len();
    let mut parent: Vec<usize> = (0..len).collect();
    // Each key's first item.
    let mut seen: BTreeMap<(u8, usize), usize> = BTreeMap::new();
    for (i, keys) in links.iter().enumerate() {
        for &key in keys {
            let first = *seen.entry(key).or_insert(i);
            let (a, b) = (root(&mut parent, i), root(&mut parent, first));
            // The smaller index as the root: a group is named by its first item.
            parent[a.max(b)] = a.min(b);
        }
    }
    let mut groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for i in 0..len {
        let r = root(&mut parent, i);
        groups.entry(r).or_default().push(i);
    }
    let mut shards: Vec<Vec<usize>> = Vec::new();
    let mut filled = 0;
    for members in groups.into_values() {
        // A new shard once the ones so far hold their share of the items.
        let share = (shards.len() * len).div_ceil(n.max(1));
        if shards.is_empty() || (filled >= share && shards.len() < n) {
            shards.push(Vec::new());
        }
        filled += members.len();
        shards.last_mut().expect("pushed").extend(members);
    }
    for s in &mut shards {
        s.sort_unstable();
    }
    shards
}

/// A shard's frames (those its samples see, in the batch's order) and its samples, re-indexed
/// into them.
struct Shard {
    current: Tensor,
    history_only: Option<Tensor>,
    goals: Tensor,
    samples: Vec<SampleRef>,
}

impl Shard {
    fn of(
        current: &Tensor,
        history_only: Option<&Tensor>,
        goals: &Tensor,
        samples: &[SampleRef],
        members: &[usize],
    ) -> Result<Self, JobError> {
        let (mut cur, mut hist, mut goal) = (BTreeSet::new(), BTreeSet::new(), BTreeSet::new());
        for s in members.iter().map(|&i| &samples[i]) {
            cur.insert(s.current);
            goal.insert(s.goal);
            for (f, _) in &s.history {
                match f {
                    FrameRef::Current(c) => cur.insert(*c),
                    FrameRef::HistoryOnly(h) => hist.insert(*h),
                };
            }
        }
        // Old index -> new, and the frames themselves.
        let pick = |t: &Tensor,
                    set: &BTreeSet<usize>|
         -> Result<(BTreeMap<usize, usize>, Tensor), JobError> {
            let ids: Vec<u32> = set.iter().map(|&i| i as u32).collect();
            let map = set.iter().enumerate().map(|(new, &old)| (old, new)).collect();
            Ok((map, t.index_select(&Tensor::from_vec(ids, set.len(), t.device())?, 0)?))
        };
        let (cur_map, current) = pick(current, &cur)?;
        let (goal_map, goals) = pick(goals, &goal)?;
        let (hist_map, history_only) = match history_only {
            Some(h) if !hist.is_empty() => {
                let (m, t) = pick(h, &hist)?;
                (m, Some(t))
            }
            _ => (BTreeMap::new(), None),
        };
        let samples = members
            .iter()
            .map(|&i| {
                let s = &samples[i];
                SampleRef {
                    current: cur_map[&s.current],
                    history: s
                        .history
                        .iter()
                        .map(|(f, age)| {
                            let f = match f {
                                FrameRef::Current(c) => FrameRef::Current(cur_map[c]),
                                FrameRef::HistoryOnly(h) => FrameRef::HistoryOnly(hist_map[h]),
                            };
                            (f, *age)
                        })
                        .collect(),
                    goal: goal_map[&s.goal],
                    action: s.action.clone(),
                    stop: s.stop,
                }
            })
            .collect();
        Ok(Self { current, history_only, goals, samples })
    }
}

/// Which episodes group `g` of `per` holds: each pass over `episodes` (sorted) in its own
/// shuffled order (seed `seed ^ ((pass + 1) << shift)`: each job its own `shift`), so the
/// schedule is a pure function of the step.
pub(crate) fn episode_group(
    episodes: &[String],
    per: usize,
    seed: u64,
    shift: u32,
    g: u64,
) -> Vec<String> {
    let per = per.min(episodes.len()).max(1);
    let groups = episodes.len().div_ceil(per) as u64;
    let (pass, k) = (g / groups, (g % groups) as usize);
    let mut order = episodes.to_vec();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed ^ ((pass + 1) << shift)));
    order.into_iter().skip(k * per).take(per).collect()
}

/// Correlation across the batch of component `k` (0 dx, 1 dy, 2 dtheta) of the first
/// waypoint, predicted [B, K, 3] against labelled.
fn first_waypoint_corr(pred: &Tensor, target: &Tensor, k: usize) -> candle_core::Result<f32> {
    let first = |t: &Tensor| t.narrow(1, 0, 1)?.narrow(2, k, 1)?.flatten_all()?.to_vec1::<f32>();
    Ok(crate::pearson(&first(pred)?, &first(target)?))
}

/// The optimiser state next to a checkpoint: `<name>.optim.safetensors`.
pub fn optimiser_path(model: &Path) -> PathBuf {
    model.with_extension("optim.safetensors")
}

/// `<run>-loss.csv` and the loss curve as `<run>-loss.svg` and `.png`.
fn write_loss_files(dir: &Path, run: &str, losses: &[LossPoint]) -> Result<(), JobError> {
    let mut csv = String::from("step,loss,waypoint_mse,stop_bce,lr,grad_norm\n");
    for l in losses {
        csv.push_str(&format!(
            "{},{},{},{},{},{}\n",
            l.step, l.loss, l.waypoint_mse, l.stop_bce, l.lr, l.grad_norm
        ));
    }
    let series = |name: &str, f: fn(&LossPoint) -> f32| -> Series {
        let points = losses.iter().map(|l| (l.step as f64, f(l) as f64)).collect();
        Series { name: name.into(), points }
    };
    write_curves(
        dir,
        run,
        &format!("{run}: pretraining loss (25-step mean)"),
        &csv,
        vec![
            series("total", |l| l.loss),
            series("waypoint MSE", |l| l.waypoint_mse),
            series("stop BCE", |l| l.stop_bce),
        ],
    )
}

/// `<run>-loss.csv` (`csv` as given) and `series` as `<run>-loss.svg` and `.png`, each
/// smoothed by a 25-step running mean so the curve stays readable.
pub(crate) fn write_curves(
    dir: &Path,
    run: &str,
    title: &str,
    csv: &str,
    series: Vec<Series>,
) -> Result<(), JobError> {
    write_text(&dir.join(format!("{run}-loss.csv")), csv)?;
    let w = 25usize;
    let smooth = |pts: &[(f64, f64)]| -> Vec<(f64, f64)> {
        (0..pts.len())
            .map(|i| {
                let s = &pts[i.saturating_sub(w - 1)..=i];
                (pts[i].0, s.iter().map(|p| p.1).sum::<f64>() / s.len() as f64)
            })
            .collect()
    };
    let plot = LinePlot {
        title: title.into(),
        x_label: "step".into(),
        y_label: "loss".into(),
        y_range: None,
        series: series
            .into_iter()
            .map(|s| Series { points: smooth(&s.points), name: s.name })
            .collect(),
    };
    let svg = plot.to_svg();
    write_text(&dir.join(format!("{run}-loss.svg")), &svg)?;
    let png = alldaynav_queries::plot::svg_to_png(&svg)
        .map_err(|e| JobError::Image(format!("loss curve: {e}")))?;
    let p = dir.join(format!("{run}-loss.png"));
    std::fs::write(&p, png).map_err(|e| io_error(&p, e))?;
    Ok(())
}

/// Loads `init_from`'s weights into `varmap`. A parameter the file lacks keeps its seeded
/// initialisation (a checkpoint from before a module was added, such as the goal-correlation
/// readout, starts the rest of the net); its names are returned, sorted. A shape mismatch, or
/// a file that holds none of the policy's parameters, is an error naming the file.
pub(crate) fn init_weights(varmap: &VarMap, path: &Path) -> Result<Vec<String>, JobError> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)?;
    let vars = varmap.data().lock().map_err(|_| JobError::Config("poisoned varmap".into()))?;
    let mut missing = Vec::new();
    for (name, var) in vars.iter() {
        match tensors.get(name) {
            Some(t) => var.set(&t.to_device(var.device())?).map_err(|e| {
                JobError::Config(format!(
                    "init_from `{}`: `{name}` has shape {:?}, the policy {:?} ({e}); is it a \
                     checkpoint of this policy config?",
                    path.display(),
                    t.dims(),
                    var.dims()
                ))
            })?,
            None => missing.push(name.clone()),
        }
    }
    if missing.len() == vars.len() {
        return Err(JobError::Config(format!(
            "init_from `{}` holds none of the policy's parameters; point it at a policy checkpoint",
            path.display()
        )));
    }
    missing.sort();
    Ok(missing)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn goal_match_views_are_near_and_far() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for t in [0, 5, 39] {
            for _ in 0..50 {
                let (near, far) = match_views(40, t, 12, &mut rng);
                assert!(near.abs_diff(t) <= 2 && near < 40, "{t} {near}");
                assert!(far.unwrap().abs_diff(t) >= 12, "{t} {far:?}");
            }
        }
        // An episode too short for a far view has none (the job takes another episode's).
        assert_eq!(match_views(6, 3, 12, &mut rng).1, None);
    }

    #[test]
    fn hindsight_goals_are_later_frames() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..200 {
            let g = hindsight_frame(100, 10, 4, 24, &mut rng);
            assert!((14..=34).contains(&g), "{g}");
            // Near the end: the last frame, never one at or before the segment's end.
            let g = hindsight_frame(20, 17, 4, 24, &mut rng);
            assert_eq!(g, 19);
        }
        assert_eq!(hindsight_frame(50, 3, 1, 1, &mut rng), 4);

        let off = PretrainConfig::default();
        let on = PretrainConfig { hindsight_share: 1.0, ..Default::default() };
        let mut a = ChaCha8Rng::seed_from_u64(3);
        assert_eq!(segment_hindsight_goal(&off, true, 100, 10, &mut a), None);
        assert_eq!(a.random::<u64>(), ChaCha8Rng::seed_from_u64(3).random::<u64>(), "no draw");
        assert_eq!(segment_hindsight_goal(&on, false, 100, 10, &mut rng), None, "random walk");
        let g = segment_hindsight_goal(&on, true, 100, 10, &mut rng).unwrap();
        assert!((14..=34).contains(&g), "{g}");
        let half = PretrainConfig { hindsight_share: 0.5, ..Default::default() };
        let n = (0..1000)
            .filter(|_| segment_hindsight_goal(&half, true, 100, 10, &mut rng).is_some())
            .count();
        assert!((430..570).contains(&n), "{n} of 1000 segments relabelled");
    }

    /// `walk_share` splits the segments between random walks and expert episodes (the
    /// approach share first); without it every labelled step is as likely, drawn from the
    /// same random stream as before the setting existed.
    #[test]
    fn walk_share_splits_segments_between_walks_and_experts() {
        let walks: Vec<(usize, usize)> = (0..30).map(|t| (0, t)).collect();
        let experts: Vec<(usize, usize)> = (0..10).map(|t| (1, t)).collect();
        let labelled: Vec<(usize, usize)> = walks.iter().chain(&experts).copied().collect();
        let approach: Vec<(usize, usize)> = vec![(1, 9)];
        let pools = SegmentPools {
            labelled: &labelled,
            approach: &approach,
            walks: &walks,
            experts: &experts,
        };
        let share = |cfg: &PretrainConfig| {
            let mut rng = ChaCha8Rng::seed_from_u64(4);
            (0..2000).filter(|_| segment_end(cfg, &pools, &mut rng).0 == 0).count() as f64 / 2000.0
        };
        let base = PretrainConfig { approach_share: 0.0, ..Default::default() };
        assert!((share(&base) - 0.75).abs() < 0.04, "uniform: 30 of 40 steps are walks");
        let fifth = PretrainConfig { walk_share: Some(0.2), ..base.clone() };
        assert!((share(&fifth) - 0.2).abs() < 0.03, "{}", share(&fifth));
        assert_eq!(share(&PretrainConfig { walk_share: Some(0.0), ..base.clone() }), 0.0);
        assert_eq!(share(&PretrainConfig { walk_share: Some(1.0), ..base.clone() }), 1.0);
        // The approach share comes first.
        let all_approach =
            PretrainConfig { approach_share: 1.0, walk_share: Some(1.0), ..Default::default() };
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        assert_eq!(segment_end(&all_approach, &pools, &mut rng), (1, 9));
        // Without a walk share, two numbers a segment, as before.
        let (mut a, mut b) = (ChaCha8Rng::seed_from_u64(6), ChaCha8Rng::seed_from_u64(6));
        segment_end(&base, &pools, &mut a);
        b.random::<f64>();
        b.random::<u64>();
        assert_eq!(a.random::<u64>(), b.random::<u64>());
    }

    /// With a stop region, a sample's stop label is whether its pose is in the region of its
    /// goal's pose (the real goal's, or the hindsight frame's); without one, or without poses,
    /// the expert's.
    #[test]
    fn stop_region_labels_by_pose() {
        let ep = EpisodeData {
            frames: vec![],
            goals: BTreeMap::new(),
            expert: true,
            labels: vec![],
            poses: vec![Some([0.0, 0.0, 0.0]), Some([2.3, 0.0, 0.5]), None, Some([3.0, 0.0, 1.0])],
            goal_poses: [("g".to_string(), [3.0, 0.0, 0.0])].into_iter().collect(),
        };
        let region = Some(StopRegion { radius_m: 1.0, yaw_deg: 45.0 });
        // 0.7 m and 29 degrees from the goal: in; 3 m away: out, whatever the expert says.
        assert!(stop_label(region, &ep, 1, "g", None, false));
        assert!(!stop_label(region, &ep, 0, "g", None, true));
        // At the goal's place but 57 degrees off: out.
        assert!(!stop_label(region, &ep, 3, "g", None, true));
        // The hindsight frame 3 is the goal: frame 1 is 0.7 m and 29 degrees from it.
        assert!(stop_label(region, &ep, 1, "g", Some(3), false));
        // No pose for the frame, or no region: the expert's label.
        assert!(stop_label(region, &ep, 2, "g", None, true));
        assert!(!stop_label(None, &ep, 1, "g", None, false));
        assert!(stop_label(None, &ep, 0, "g", None, true));
        // An unknown goal has no pose either.
        assert!(!stop_label(region, &ep, 1, "other", None, false));
    }

    /// `train_only` updates the parameters with the prefix and leaves every other as it was;
    /// a prefix no parameter has leaves the optimiser empty (which the job refuses by name).
    #[test]
    fn train_only_updates_its_prefix_alone() {
        use alldaynav_models::policy::StopHead;
        let pc = PolicyConfig { stop_head: StopHead::Detached, ..small_policy() };
        let vars = VarMap::new();
        let p =
            VlaPolicy::new(&pc, VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu)).unwrap();
        alldaynav_models::tiny::randomise(&vars, 3, &[]).unwrap();
        let before = params_of(&vars);
        let mut opt = AdamWState::new(&vars, AdamWSettings::default()).unwrap();
        opt.retain(|n| n.starts_with("stop."));
        assert!(opt.variables() > 0 && opt.variables() < before.len());
        let cfg = PretrainConfig { policy: pc.clone(), ..Default::default() };
        let frames = Tensor::rand(0f32, 1.0, (3, 3, 24, 32), &Device::Cpu).unwrap();
        let samples: Vec<SampleRef> = (0..2)
            .map(|k| SampleRef {
                current: k + 1,
                history: vec![],
                goal: k,
                action: Some(vec![0.3; 3 * pc.waypoints]),
                stop: k == 0,
            })
            .collect();
        let loss = batch_loss(&p, &cfg, &frames, None, &frames, &samples).unwrap();
        opt.update(&loss.loss.backward().unwrap(), 1e-2).unwrap();
        let after = params_of(&vars);
        for (name, v) in &before {
            assert_eq!(v != &after[name], name.starts_with("stop."), "{name}");
        }
        let mut none = AdamWState::new(&vars, AdamWSettings::default()).unwrap();
        none.retain(|n| n.starts_with("nothing."));
        assert_eq!(none.variables(), 0);
    }

    /// A policy small enough for unit tests of training steps.
    fn small_policy() -> PolicyConfig {
        PolicyConfig {
            image_width: 32,
            image_height: 24,
            grid: 4,
            semantic_dim: 8,
            structural_dim: 4,
            d_model: 16,
            layers: 1,
            heads: 2,
            head_hidden: 16,
            history_window: 8,
            ..Default::default()
        }
    }

    /// `init_from` a checkpoint without the goal-correlation layer: the rest loads, the layer
    /// keeps its seeded values and is named; a wrong shape or a foreign file is an error.
    #[test]
    fn init_weights_loads_what_the_file_has() {
        let dev = Device::Cpu;
        let small = small_policy();
        let dir = tempfile::tempdir().unwrap();
        let save = |cfg: &PolicyConfig, name: &str| {
            let (vm, _) = alldaynav_models::policy::random_policy(cfg, 3, &dev).unwrap();
            let path = dir.path().join(name);
            vm.save(&path).unwrap();
            (vm, path)
        };
        let (old_vm, old) = save(&PolicyConfig { goal_correlation: false, ..small.clone() }, "old");
        let (vm, _) = alldaynav_models::policy::random_policy(&small, 9, &dev).unwrap();
        let seeded =
            vm.data().lock().unwrap()["correlation.fc1.weight"].as_tensor().copy().unwrap();
        let kept = init_weights(&vm, &old).unwrap();
        assert_eq!(
            kept,
            [
                "correlation.fc1.bias",
                "correlation.fc1.weight",
                "correlation.fc2.bias",
                "correlation.fc2.weight"
            ]
        );
        let now = |n: &str| vm.data().lock().unwrap()[n].as_tensor().clone();
        let file_head = old_vm.data().lock().unwrap()["head.layers.0.weight"].as_tensor().clone();
        let equal = |a: &Tensor, b: &Tensor| {
            (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() == 0.0
        };
        assert!(equal(&now("head.layers.0.weight"), &file_head), "loaded from the file");
        assert!(equal(&now("correlation.fc1.weight"), &seeded), "kept its seeded values");
        let (_, wide) = save(&PolicyConfig { d_model: 32, heads: 2, ..small.clone() }, "wide");
        let e = init_weights(&vm, &wide).unwrap_err().to_string();
        assert!(e.contains("shape") && e.contains("wide"), "{e}");
        let foreign = dir.path().join("foreign");
        candle_core::safetensors::save(
            &std::collections::HashMap::from([(
                "x".to_string(),
                Tensor::zeros(2, DType::F32, &dev).unwrap(),
            )]),
            &foreign,
        )
        .unwrap();
        let e = init_weights(&vm, &foreign).unwrap_err().to_string();
        assert!(e.contains("none of the policy's parameters"), "{e}");
    }

    /// Issue 12's check for the policy: ten pretraining steps (`batch_loss`, AdamW) through
    /// the fused CPU ops give the losses and parameters the plain candle ops give from the
    /// same seed, for a net with every part the fused ops touch (the encoders, the goal
    /// correlation, early fusion, history, a detached stop MLP). The bounds are the critic
    /// fast path's (BLAS and candle's `gemm` sum in different orders, and AdamW moves a weight
    /// whose gradient is near zero by about the learning rate whichever its sign).
    #[test]
    fn fused_ops_train_as_plain_candle_does() {
        use alldaynav_models::policy::{StopHead, random_policy};
        use alldaynav_models::trainable::with_plain_ops;
        let dev = Device::Cpu;
        // Square frames: candle's own `conv2d` backward takes the output padding of both
        // dimensions from the height, so on 32 x 24 frames (a 4 x 3 map two layers down) the
        // plain path fails with a shape error; the patch-matrix path does not.
        let pc = PolicyConfig {
            image_height: 32,
            early_fusion: true,
            stop_head: StopHead::Detached,
            ..small_policy()
        };
        let cfg = PretrainConfig { policy: pc.clone(), ..Default::default() };
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let px: Vec<f32> = (0..6 * 3 * 32 * 32).map(|_| rng.random()).collect();
        let frames = Tensor::from_vec(px, (6, 3, 32, 32), &dev).unwrap();
        let samples: Vec<SampleRef> = (2..6)
            .map(|i| SampleRef {
                current: i,
                history: (0..i).map(|f| (FrameRef::Current(f), i - f)).collect(),
                goal: (i + 1) % 6,
                action: Some((0..3 * pc.waypoints).map(|_| rng.random_range(-1.0..1.0)).collect()),
                stop: i % 2 == 0,
            })
            .collect();
        let train = || {
            let (vars, p) = random_policy(&pc, 4, &dev).unwrap();
            let mut opt = AdamWState::new(&vars, cfg.optimiser.clone()).unwrap();
            let mut losses = Vec::new();
            for _ in 0..10 {
                let l = batch_loss(&p, &cfg, &frames, None, &frames, &samples).unwrap();
                losses.push(l.loss.to_scalar::<f32>().unwrap());
                opt.update(&l.loss.backward().unwrap(), 1e-3).unwrap();
            }
            (losses, params_of(&vars))
        };
        let (fused_losses, fused) = train();
        let (plain_losses, plain) = with_plain_ops(train);
        for (i, (a, b)) in fused_losses.iter().zip(&plain_losses).enumerate() {
            assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "step {i}: loss {a} against {b}");
        }
        assert_eq!(fused.keys().collect::<Vec<_>>(), plain.keys().collect::<Vec<_>>());
        let worst = fused
            .iter()
            .flat_map(|(k, a)| a.iter().zip(&plain[k]).map(|(x, y)| (x - y).abs()))
            .fold(0f32, f32::max);
        assert!(worst <= 5e-4, "parameters apart by {worst} after 10 steps");
    }

    /// Stop-only samples add to the stop BCE and leave the waypoint MSE to the labelled ones.
    #[test]
    fn stop_only_samples_train_the_stop_alone() {
        let dev = Device::Cpu;
        let pc = small_policy();
        let cfg = PretrainConfig { policy: pc.clone(), ..Default::default() };
        let vars = VarMap::new();
        let p = VlaPolicy::new(&pc, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
        let frames = Tensor::rand(0f32, 1.0, (3, 3, 24, 32), &dev).unwrap();
        let action = |k: f32| Some(vec![k; 3 * pc.waypoints]);
        let sample = |cur, goal, action, stop| SampleRef {
            current: cur,
            history: vec![(FrameRef::Current(0), 1)],
            goal,
            action,
            stop,
        };
        let labelled = vec![sample(1, 0, action(0.2), false), sample(2, 1, action(-0.3), true)];
        let mut all = labelled.clone();
        all.extend([sample(1, 2, None, true), sample(2, 0, None, false)]);
        let a = batch_loss(&p, &cfg, &frames, None, &frames, &labelled).unwrap();
        let b = batch_loss(&p, &cfg, &frames, None, &frames, &all).unwrap();
        assert!((a.mse - b.mse).abs() < 1e-6, "{} {}", a.mse, b.mse);
        assert!((a.bce - b.bce).abs() > 1e-6, "the stop-only samples count in the BCE");
        // Their gradient reaches the encoders through the goal image.
        let grads = b.loss.backward().unwrap();
        let g = vars.data().lock().unwrap()["semantic.fc1.weight"].as_tensor().clone();
        assert!(grads.get(&g).is_some());
    }

    /// Every parameter's values by name.
    fn params_of(vars: &VarMap) -> BTreeMap<String, Vec<f32>> {
        let data = vars.data().lock().unwrap();
        data.iter().map(|(k, v)| (k.clone(), v.flatten_all().unwrap().to_vec1().unwrap())).collect()
    }

    /// Segments of `len` samples over `hist` history-only frames each, with a stop-only
    /// sample at each segment's end (pretraining's batch layout), on random frames.
    fn segment_batch(
        pc: &PolicyConfig,
        segments: usize,
        len: usize,
        hist: usize,
    ) -> (Tensor, Tensor, Tensor, Vec<SampleRef>) {
        let dev = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut frames = |n: usize| {
            let px: Vec<f32> = (0..n * 3 * 24 * 32).map(|_| rng.random()).collect();
            Tensor::from_vec(px, (n, 3, 24, 32), &dev).unwrap()
        };
        let (current, history_only, goals) =
            (frames(segments * len), frames(segments * hist), frames(2 * segments));
        let mut samples = Vec::new();
        for s in 0..segments {
            let frame = |f: usize| {
                if f < hist {
                    FrameRef::HistoryOnly(s * hist + f)
                } else {
                    FrameRef::Current(s * len + f - hist)
                }
            };
            for j in 0..len {
                samples.push(SampleRef {
                    current: s * len + j,
                    history: (j..hist + j).map(|f| (frame(f), hist + j - f)).collect(),
                    goal: 2 * s,
                    action: Some(
                        (0..3 * pc.waypoints).map(|_| rng.random_range(-1.0..1.0)).collect(),
                    ),
                    stop: j + 1 == len && s % 2 == 0,
                });
            }
            let last = samples.last().unwrap().clone();
            samples.push(SampleRef { goal: 2 * s + 1, action: None, stop: true, ..last });
        }
        (current, history_only, goals, samples)
    }

    /// The shards of a split batch are whole segments (no frame in two shards), in the
    /// batch's order, and as even as whole segments allow.
    #[test]
    fn shards_are_whole_segments() {
        let (.., samples) = segment_batch(&small_policy(), 5, 3, 2);
        let shards = shard_groups(&samples, 2);
        // 5 segments of 4 samples: 3 and 2 segments.
        assert_eq!(shards, vec![(0..12).collect::<Vec<_>>(), (12..20).collect()]);
        assert_eq!(shard_groups(&samples, 1), vec![(0..20).collect::<Vec<_>>()]);
        assert_eq!(shard_groups(&samples, 8).len(), 5, "one shard per segment at most");
        // A sample that sees another segment's frame joins the two segments.
        let mut joined = samples.clone();
        joined[0].history.push((FrameRef::Current(14), 9));
        let first: Vec<usize> = (0..8).chain(16..20).collect();
        assert_eq!(shard_groups(&joined, 2), vec![first, (8..16).collect()]);
    }

    /// Issue 12's check of the policy's batch split: the shards' gradients sum to the whole
    /// batch's (within float rounding of the sums' order), the loss parts to its loss, and
    /// ten steps through the split land where ten whole-batch steps do.
    #[test]
    fn batch_split_sums_the_whole_batchs_gradients() {
        use alldaynav_models::policy::random_policy;
        let dev = Device::Cpu;
        let pc = small_policy();
        let cfg = PretrainConfig { policy: pc.clone(), ..Default::default() };
        let (current, history_only, goals, samples) = segment_batch(&pc, 4, 3, 2);
        let (vars, p) = random_policy(&pc, 4, &dev).unwrap();
        let grads = |split| {
            batch_grads(&p, &cfg, &current, Some(&history_only), &goals, &samples, split).unwrap()
        };
        let whole = grads(None);
        let named: Vec<(String, candle_core::Var)> =
            vars.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        // 4 segments of 4 samples: shards of 1 segment, of 2, and the whole batch as one.
        for per in [1, 8, 16] {
            let split = grads(Some(per));
            for (a, b, what) in [
                (split.loss, whole.loss, "loss"),
                (split.mse, whole.mse, "mse"),
                (split.bce, whole.bce, "bce"),
            ] {
                assert!(
                    (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                    "shards of {per}: {what} {a} against {b}"
                );
            }
            let mut reached = 0;
            for (name, var) in &named {
                let Some(w) = whole.grads.get(var.as_tensor()) else { continue };
                reached += 1;
                let w = w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let g = split.grads.get(var.as_tensor()).expect("every shard reaches it");
                let g = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let scale = w.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-12);
                let worst = w.iter().zip(&g).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(
                    worst <= 1e-5 * scale,
                    "shards of {per}: {name} apart by {worst} (largest {scale})"
                );
            }
            assert!(reached > 20, "the gradients reach the net's parameters ({reached})");
        }
        // The same shards on one thread and on three: the same gradients, to the bit.
        let on = |threads| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let g = pool.install(|| grads(Some(4)));
            named
                .iter()
                .map(|(_, v)| {
                    g.grads
                        .get(v.as_tensor())
                        .map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                })
                .collect::<Vec<_>>()
        };
        assert!(on(1) == on(3), "the split step depends on the thread count");
        let train = |split| {
            let (vars, p) = random_policy(&pc, 4, &dev).unwrap();
            let mut opt = AdamWState::new(&vars, cfg.optimiser.clone()).unwrap();
            for _ in 0..10 {
                let g =
                    batch_grads(&p, &cfg, &current, Some(&history_only), &goals, &samples, split)
                        .unwrap();
                opt.update(&g.grads, 1e-3).unwrap();
            }
            params_of(&vars)
        };
        // The split step on rayon's threads, whichever their number: the same shards, summed
        // in the same order.
        let (whole, split) = (train(None), train(Some(4)));
        let worst = whole
            .iter()
            .flat_map(|(k, a)| a.iter().zip(&split[k]).map(|(x, y)| (x - y).abs()))
            .fold(0f32, f32::max);
        assert!(worst <= 5e-4, "parameters apart by {worst} after 10 steps");
    }
}
