//! The trainer of the feature policy's trainable part ([`NavNet`]) on cached frame features:
//! cross-entropy over the motion primitives (label: the searching expert's first waypoint),
//! the stop head's BCE against the success region, the goal-distance head's MSE on
//! `ln(1 + geodesic)`, and two auxiliary terms (goal in view; the goal view's position, where
//! the expert had seen the goal). AdamW with warm-up and a cosine schedule.
//!
//! A batch is `segments` runs of `segment_len` consecutive steps, each from an episode drawn
//! in proportion to its length: the samples of a run share their goal's projection and most
//! of their history window. Three sources can fill a batch: the searching expert's episodes
//! and perception pairs (every head labelled) and hindsight-relabelled walks
//! ([`crate::hindsight`], the heads a walk cannot label masked).

use alldaynav_models::nav::net::NavNet;
use alldaynav_models::nav::session::{HistoryRef, InputsBuilder, context, relative_pose};
use alldaynav_models::optim::{AdamWSettings, AdamWState};
use candle_core::{D, DType, Device, Tensor};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::NavError;
use crate::dataset::NavDataset;

/// Every setting of a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NavTrainConfig {
    pub seed: u64,
    pub steps: u64,
    /// Runs of consecutive steps per batch from the episode data, and their length.
    pub segments: usize,
    pub segment_len: usize,
    /// One-step samples per batch from the perception pairs.
    pub pair_samples: usize,
    /// Runs per batch from the hindsight-relabelled walks ([`crate::hindsight`]), and their
    /// length. Their labels are the walk's own: its moves (the action, GCSL's label), the
    /// goal view's dead-reckoned pose, and the success region by that pose (the stop); the
    /// labels they lack (goal in view, geodesic distance, goal cells) are masked.
    pub hindsight_segments: usize,
    pub hindsight_segment_len: usize,
    /// Train the action head on the walk's own moves too (GCSL); otherwise only the stop
    /// and the goal view's pose learn from hindsight.
    pub hindsight_action: bool,
    pub lr: f64,
    pub warmup_steps: u64,
    /// The cosine schedule ends at `lr * min_lr_ratio`.
    pub min_lr_ratio: f64,
    pub optimiser: AdamWSettings,
    pub stop_weight: f32,
    /// Weight of the positive class in the stop BCE.
    pub stop_pos_weight: f32,
    /// The stop head's positives are states well inside the success region (within this
    /// geodesic distance and heading error); states inside the region but nearer its edge
    /// are left out of its loss, so that it fires inside the region, not at its border.
    /// Negatives are states outside the region (1 m, 45 degrees).
    pub stop_positive_m: f32,
    pub stop_positive_deg: f32,
    pub distance_weight: f32,
    pub visible_weight: f32,
    pub goal_pose_weight: f32,
    /// Weight of the per-cell "the goal object is here" BCE (dense supervision of the early
    /// fusion's match).
    pub goal_cell_weight: f32,
    /// Loss figures are averaged and logged every this many steps.
    pub log_every: u64,
}

impl Default for NavTrainConfig {
    fn default() -> Self {
        Self {
            seed: 7,
            steps: 2000,
            segments: 32,
            segment_len: 8,
            pair_samples: 128,
            hindsight_segments: 0,
            hindsight_segment_len: 8,
            hindsight_action: true,
            lr: 1e-3,
            warmup_steps: 100,
            min_lr_ratio: 0.05,
            optimiser: AdamWSettings {
                weight_decay: 0.01,
                grad_clip: 1.0,
                ..AdamWSettings::default()
            },
            stop_weight: 1.0,
            stop_pos_weight: 2.0,
            stop_positive_m: 0.75,
            stop_positive_deg: 35.0,
            distance_weight: 0.25,
            visible_weight: 0.25,
            goal_pose_weight: 0.25,
            goal_cell_weight: 1.0,
            log_every: 100,
        }
    }
}

/// Averages over `log_every` steps.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LossRow {
    pub step: u64,
    pub lr: f64,
    pub loss: f32,
    pub action_ce: f32,
    pub action_accuracy: f32,
    pub stop_bce: f32,
    pub stop_accuracy: f32,
    pub distance_mse: f32,
    pub visible_bce: f32,
    pub goal_pose_mse: f32,
    pub goal_cell_bce: f32,
    pub samples_per_s: f32,
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct NavTrainReport {
    pub steps: u64,
    pub samples: u64,
    pub seconds: f64,
    pub samples_per_s: f64,
    pub curve: Vec<LossRow>,
}

/// The labels of a batch, as tensors.
struct Targets {
    action: Tensor,
    action_mask: Tensor,
    stop: Tensor,
    stop_mask: Tensor,
    distance: Tensor,
    distance_mask: Tensor,
    visible: Tensor,
    visible_mask: Tensor,
    goal_pose: Tensor,
    goal_pose_mask: Tensor,
    goal_cells: Tensor,
    goal_cells_mask: Tensor,
}

/// What a source's samples are labelled with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Supervision {
    /// The searching expert's labels on generated scenes: every head.
    Expert,
    /// A walk's own frames as goals (hindsight): its moves, the stop and the goal's pose.
    Hindsight { action: bool },
}

/// One source of a batch: a dataset, and how many runs of how many steps to draw from it.
struct Source<'a> {
    data: &'a NavDataset,
    /// Cumulative step counts, for drawing episodes in proportion to their length.
    cumulative: Vec<u64>,
    segments: usize,
    len: usize,
    supervision: Supervision,
}

impl<'a> Source<'a> {
    fn new(
        data: &'a NavDataset,
        net: &NavNet,
        segments: usize,
        len: usize,
        supervision: Supervision,
    ) -> Result<Self, NavError> {
        let mut cumulative = Vec::with_capacity(data.episodes.len());
        let mut total = 0u64;
        for e in &data.episodes {
            total += e.steps.len() as u64;
            cumulative.push(total);
        }
        if total == 0 {
            return Err(NavError::Config("a training set has no steps".into()));
        }
        let cfg = net.config();
        if (cfg.cells, cfg.cell_dim) != (data.cells, data.cell_dim) {
            return Err(NavError::Config(format!(
                "the net takes {} cells of {} numbers, the data has {} of {}",
                cfg.cells, cfg.cell_dim, data.cells, data.cell_dim
            )));
        }
        Ok(Self { data, cumulative, segments, len, supervision })
    }

    fn draw_episode(&self, rng: &mut ChaCha8Rng) -> usize {
        let total = *self.cumulative.last().expect("non-empty");
        let r = rng.random_range(0..total);
        self.cumulative.partition_point(|c| *c <= r)
    }
}

/// The labels of a batch under construction.
#[derive(Default)]
struct Labels {
    action: Vec<u32>,
    action_mask: Vec<f32>,
    stop: Vec<f32>,
    stop_mask: Vec<f32>,
    distance: Vec<f32>,
    distance_mask: Vec<f32>,
    visible: Vec<f32>,
    visible_mask: Vec<f32>,
    goal_pose: Vec<f32>,
    goal_pose_mask: Vec<f32>,
    goal_cells: Vec<f32>,
    goal_cells_mask: Vec<f32>,
}

/// The data of a training run: any of expert episodes, perception pairs and hindsight walks.
#[derive(Debug, Clone, Copy, Default)]
pub struct TrainData<'a> {
    pub episodes: Option<&'a NavDataset>,
    pub pairs: Option<&'a NavDataset>,
    pub hindsight: Option<&'a NavDataset>,
}

/// Builds batches from the episode data and the perception pairs.
pub struct Batcher<'a> {
    sources: Vec<Source<'a>>,
    primitives: Vec<[f32; 3]>,
    vocab: alldaynav_models::nav::ActionVocab,
    window: usize,
    stop_positive_m: f32,
    /// Radians.
    stop_positive_deg: f32,
}

impl<'a> Batcher<'a> {
    /// `episodes`: runs of `cfg.segment_len` steps, `cfg.segments` of them a batch; `pairs`:
    /// `cfg.pair_samples` one-step samples a batch; `hindsight`: runs of
    /// `cfg.hindsight_segment_len` steps, `cfg.hindsight_segments` of them.
    pub fn new(data: TrainData<'a>, net: &NavNet, cfg: &NavTrainConfig) -> Result<Self, NavError> {
        let mut sources = Vec::new();
        if let Some(d) = data.episodes.filter(|_| cfg.segments > 0) {
            sources.push(Source::new(d, net, cfg.segments, cfg.segment_len, Supervision::Expert)?);
        }
        if let Some(d) = data.pairs.filter(|_| cfg.pair_samples > 0) {
            sources.push(Source::new(d, net, cfg.pair_samples, 1, Supervision::Expert)?);
        }
        if let Some(d) = data.hindsight.filter(|_| cfg.hindsight_segments > 0) {
            let kind = Supervision::Hindsight { action: cfg.hindsight_action };
            sources.push(Source::new(
                d,
                net,
                cfg.hindsight_segments,
                cfg.hindsight_segment_len,
                kind,
            )?);
        }
        if sources.is_empty() {
            return Err(NavError::Config(
                "nothing to train on: no episode data, pairs or hindsight walks (or zero \
                 samples of each)"
                    .into(),
            ));
        }
        let c = net.config();
        Ok(Self {
            sources,
            primitives: c.vocab.primitives(),
            vocab: c.vocab.clone(),
            window: c.history_window,
            stop_positive_m: cfg.stop_positive_m,
            stop_positive_deg: cfg.stop_positive_deg.to_radians(),
        })
    }

    fn batch(
        &self,
        net: &NavNet,
        rng: &mut ChaCha8Rng,
        device: &Device,
    ) -> Result<(alldaynav_models::nav::NavInputs, Targets), NavError> {
        let mut b = InputsBuilder::new(net.config());
        let mut l = Labels::default();
        for src in &self.sources {
            self.add_source(src, &mut b, &mut l, rng);
        }
        let bs = l.action.len();
        let targets = Targets {
            action: Tensor::from_vec(l.action, bs, device)?,
            action_mask: Tensor::from_vec(l.action_mask, bs, device)?,
            stop: Tensor::from_vec(l.stop, bs, device)?,
            stop_mask: Tensor::from_vec(l.stop_mask, bs, device)?,
            distance: Tensor::from_vec(l.distance, bs, device)?,
            distance_mask: Tensor::from_vec(l.distance_mask, bs, device)?,
            visible: Tensor::from_vec(l.visible, bs, device)?,
            visible_mask: Tensor::from_vec(l.visible_mask, bs, device)?,
            goal_pose: Tensor::from_vec(l.goal_pose, (bs, 4), device)?,
            goal_pose_mask: Tensor::from_vec(l.goal_pose_mask, bs, device)?,
            goal_cells: Tensor::from_vec(l.goal_cells, (bs, crate::dataset::GOAL_CELLS), device)?,
            goal_cells_mask: Tensor::from_vec(l.goal_cells_mask, bs, device)?,
        };
        Ok((b.build(device)?, targets))
    }

    fn add_source(
        &self,
        src: &Source<'_>,
        b: &mut InputsBuilder,
        l: &mut Labels,
        rng: &mut ChaCha8Rng,
    ) {
        let d = src.data;
        let mut cells = vec![0f32; d.cells * d.cell_dim];
        for _ in 0..src.segments {
            let e = &d.episodes[src.draw_episode(rng)];
            let steps = e.steps.len();
            let start = rng.random_range(0..=steps.saturating_sub(src.len));
            let end = (start + src.len).min(steps);
            d.frame_into(e.goal_frame, &mut cells);
            let goal = b.add_goal(&cells);
            // The run's history frames once: the window before its first step to its last.
            let h0 = start.saturating_sub(self.window);
            let rows: Vec<u32> = (h0..end)
                .map(|t| b.add_history_frame(d.pooled(e.first_frame + t as u32)))
                .collect();
            for t in start..end {
                let history: Vec<HistoryRef> = (t.saturating_sub(self.window)..t)
                    .map(|u| HistoryRef {
                        frame: rows[u - h0],
                        relative: relative_pose(e.poses[t], e.poses[u]),
                        age: t - u,
                    })
                    .collect();
                d.frame_into(e.first_frame + t as u32, &mut cells);
                b.add_sample(goal, &cells, &history, context(&e.moves[..t]));
                let s = &e.steps[t];
                let (expert, own_moves) = match src.supervision {
                    Supervision::Expert => (1.0f32, true),
                    Supervision::Hindsight { action } => (0.0, action),
                };
                l.action.push(if s.label_stop {
                    0
                } else {
                    self.vocab.nearest(&self.primitives, s.label) as u32
                });
                l.action_mask.push(if s.label_stop || !own_moves { 0.0f32 } else { 1.0 });
                let deep = s.geodesic_m <= self.stop_positive_m
                    && s.goal_pose[2].abs() <= self.stop_positive_deg;
                l.stop.push(f32::from(s.at_goal && deep));
                l.stop_mask.push(f32::from(!s.at_goal || deep));
                l.distance.push((1.0 + s.geodesic_m.min(30.0)).ln());
                l.distance_mask.push(expert);
                l.visible.push(f32::from(s.visible));
                l.visible_mask.push(expert);
                l.goal_pose.extend([
                    s.goal_pose[0] / 4.0,
                    s.goal_pose[1] / 4.0,
                    s.goal_pose[2].cos(),
                    s.goal_pose[2].sin(),
                ]);
                l.goal_pose_mask.push(f32::from(s.found));
                l.goal_cells.extend(s.goal_cells.iter().map(|v| *v as f32 / 255.0));
                l.goal_cells_mask.push(expert);
            }
        }
    }
}

/// `softplus(x) - y x`: binary cross-entropy on logits, per element, positives weighted.
fn bce(logit: &Tensor, y: &Tensor, pos_weight: f32) -> candle_core::Result<Tensor> {
    // softplus(x) = max(x, 0) + ln(1 + exp(-|x|)); BCE = (1 - y) x + (1 + (w - 1) y) softplus(-x).
    let sp_neg = (logit.neg()?.relu()? + (logit.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    let w = ((y * (pos_weight as f64 - 1.0))? + 1.0)?;
    let neg_part = ((1.0 - y)? * logit)?;
    neg_part + (w * sp_neg)?
}

/// The learning rate at `step`: linear warm-up, then cosine to `lr * min_lr_ratio`.
pub fn learning_rate(cfg: &NavTrainConfig, step: u64) -> f64 {
    alldaynav_models::optim::warmup_cosine_lr(
        cfg.lr,
        cfg.min_lr_ratio,
        cfg.warmup_steps,
        cfg.steps,
        step,
    )
}

/// The loss terms of a batch (and the net's outputs).
struct Losses {
    out: alldaynav_models::nav::NavOutputs,
    loss: Tensor,
    ce: Tensor,
    stop: Tensor,
    dist: Tensor,
    vis: Tensor,
    xy: Tensor,
    cells: Tensor,
    n_act: f32,
}

fn losses(
    net: &NavNet,
    inputs: &alldaynav_models::nav::NavInputs,
    t: &Targets,
    cfg: &NavTrainConfig,
) -> Result<Losses, NavError> {
    let out = net.forward(inputs)?;
    // Action cross-entropy over samples with a motion label.
    let logp = candle_nn::ops::log_softmax(&out.action_logits, D::Minus1)?;
    let picked = logp.gather(&t.action.unsqueeze(1)?, 1)?.squeeze(1)?;
    let n_act = t.action_mask.sum_all()?.to_scalar::<f32>()?.max(1.0);
    let ce = ((picked * &t.action_mask)?.sum_all()?.neg()? / n_act as f64)?;
    let n_stop = t.stop_mask.sum_all()?.to_scalar::<f32>()?.max(1.0);
    let stop = ((bce(&out.stop_logit, &t.stop, cfg.stop_pos_weight)? * &t.stop_mask)?
        .sum_all()?
        / n_stop as f64)?;
    // The heads a source has no labels for are masked per sample.
    let masked_mean = |per_sample: Tensor, mask: &Tensor| -> candle_core::Result<Tensor> {
        let n = mask.sum_all()?.to_scalar::<f32>()?.max(1.0);
        (per_sample * mask)?.sum_all()? / n as f64
    };
    let dist = masked_mean((&out.distance - &t.distance)?.sqr()?, &t.distance_mask)?;
    let vis = masked_mean(bce(&out.visible_logit, &t.visible, 1.0)?, &t.visible_mask)?;
    let n_xy = t.goal_pose_mask.sum_all()?.to_scalar::<f32>()?.max(1.0);
    let xy = ((&out.goal_pose - &t.goal_pose)?.sqr()?.sum(1)? * &t.goal_pose_mask)?.sum_all()?;
    let xy = (xy / n_xy as f64)?;
    let cells =
        masked_mean(bce(&out.goal_cell_logits, &t.goal_cells, 1.0)?.mean(1)?, &t.goal_cells_mask)?;
    let loss = (&ce
        + (&cells * cfg.goal_cell_weight as f64)?
        + (&stop * cfg.stop_weight as f64)?
        + (&dist * cfg.distance_weight as f64)?
        + (&vis * cfg.visible_weight as f64)?
        + (&xy * cfg.goal_pose_weight as f64)?)?;
    Ok(Losses { out, loss, ce, stop, dist, vis, xy, cells, n_act })
}

/// The train step on one fixed batch, for benchmarks: a seeded synthetic dataset with the
/// trainer's batch layout (runs of consecutive steps sharing a goal and a history window,
/// plus one-step pairs), built once.
pub struct StepBench {
    net: NavNet,
    opt: AdamWState,
    inputs: alldaynav_models::nav::NavInputs,
    targets: Targets,
    cfg: NavTrainConfig,
    pub samples: usize,
}

impl StepBench {
    pub fn new(
        net_cfg: &alldaynav_models::nav::NavNetConfig,
        cfg: &NavTrainConfig,
        seed: u64,
    ) -> Result<Self, NavError> {
        let device = Device::Cpu;
        let vars = VarMap::new();
        let net =
            NavNet::new(net_cfg, candle_nn::VarBuilder::from_varmap(&vars, DType::F32, &device))?;
        let episodes =
            crate::dataset::NavDataset::synthetic(net_cfg.cells, net_cfg.cell_dim, 64, 120, seed);
        let pairs = crate::dataset::NavDataset::synthetic(
            net_cfg.cells,
            net_cfg.cell_dim,
            512,
            1,
            seed + 1,
        );
        let data = TrainData { episodes: Some(&episodes), pairs: Some(&pairs), hindsight: None };
        let batcher = Batcher::new(data, &net, cfg)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (inputs, targets) = batcher.batch(&net, &mut rng, &device)?;
        let samples = targets.action.dim(0)?;
        let opt = AdamWState::new(&vars, cfg.optimiser.clone())?;
        Ok(Self { net, opt, inputs, targets, cfg: cfg.clone(), samples })
    }

    /// Runs `steps` train steps; returns milliseconds per step.
    pub fn run(&mut self, steps: usize) -> Result<f64, NavError> {
        let t0 = std::time::Instant::now();
        for _ in 0..steps {
            let l = losses(&self.net, &self.inputs, &self.targets, &self.cfg)?;
            let grads = l.loss.backward()?;
            self.opt.update(&grads, self.cfg.lr)?;
        }
        Ok(t0.elapsed().as_secs_f64() * 1e3 / steps.max(1) as f64)
    }
}

/// Trains `net` (its variables in `vars`) on episode data, perception pairs and hindsight
/// walks for `cfg.steps` steps.
pub fn train(
    data: TrainData<'_>,
    net: &NavNet,
    vars: &VarMap,
    cfg: &NavTrainConfig,
    mut on_log: impl FnMut(&LossRow),
) -> Result<NavTrainReport, NavError> {
    let device = net.device().clone();
    let batcher = Batcher::new(data, net, cfg)?;
    let mut opt = AdamWState::new(vars, cfg.optimiser.clone())?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let t0 = std::time::Instant::now();
    let mut report = NavTrainReport::default();
    let mut acc = LossRow::default();
    let mut acc_n = 0u32;
    let mut window_t0 = std::time::Instant::now();
    let mut window_samples = 0u64;
    let bar = alldaynav_lake::progress::bar(cfg.steps, "nav train (steps)");
    for step in 0..cfg.steps {
        let (inputs, t) = batcher.batch(net, &mut rng, &device)?;
        let bs = t.action.dim(0)?;
        let Losses { out, loss, ce, stop, dist, vis, xy, cells, n_act } =
            losses(net, &inputs, &t, cfg)?;
        let grads = loss.backward()?;
        let lr = learning_rate(cfg, step);
        opt.update(&grads, lr)?;
        // Figures.
        let pred = out.action_logits.argmax(D::Minus1)?.to_dtype(DType::F32)?;
        let hit = pred.eq(&t.action.to_dtype(DType::F32)?)?.to_dtype(DType::F32)?;
        let acc_act = (hit * &t.action_mask)?.sum_all()?.to_scalar::<f32>()? / n_act;
        let stop_pred = out.stop_logit.ge(0.0)?.to_dtype(DType::F32)?;
        let acc_stop =
            stop_pred.eq(&t.stop)?.to_dtype(DType::F32)?.mean_all()?.to_scalar::<f32>()?;
        acc.loss += loss.to_scalar::<f32>()?;
        acc.action_ce += ce.to_scalar::<f32>()?;
        acc.action_accuracy += acc_act;
        acc.stop_bce += stop.to_scalar::<f32>()?;
        acc.stop_accuracy += acc_stop;
        acc.distance_mse += dist.to_scalar::<f32>()?;
        acc.visible_bce += vis.to_scalar::<f32>()?;
        acc.goal_pose_mse += xy.to_scalar::<f32>()?;
        acc.goal_cell_bce += cells.to_scalar::<f32>()?;
        acc_n += 1;
        report.samples += bs as u64;
        window_samples += bs as u64;
        bar.inc(1);
        if (step + 1) % cfg.log_every.max(1) == 0 || step + 1 == cfg.steps {
            let n = acc_n.max(1) as f32;
            let row = LossRow {
                step: step + 1,
                lr,
                loss: acc.loss / n,
                action_ce: acc.action_ce / n,
                action_accuracy: acc.action_accuracy / n,
                stop_bce: acc.stop_bce / n,
                stop_accuracy: acc.stop_accuracy / n,
                distance_mse: acc.distance_mse / n,
                visible_bce: acc.visible_bce / n,
                goal_pose_mse: acc.goal_pose_mse / n,
                goal_cell_bce: acc.goal_cell_bce / n,
                samples_per_s: window_samples as f32 / window_t0.elapsed().as_secs_f32().max(1e-6),
            };
            tracing::info!(
                step = row.step,
                loss = row.loss,
                action_ce = row.action_ce,
                action_accuracy = row.action_accuracy,
                stop_accuracy = row.stop_accuracy,
                samples_per_s = row.samples_per_s,
                "nav train"
            );
            on_log(&row);
            report.curve.push(row);
            acc = LossRow::default();
            acc_n = 0;
            window_t0 = std::time::Instant::now();
            window_samples = 0;
        }
        report.steps = step + 1;
    }
    bar.finish_and_clear();
    report.seconds = t0.elapsed().as_secs_f64();
    report.samples_per_s = report.samples as f64 / report.seconds.max(1e-9);
    Ok(report)
}

/// Agreement of a policy with the labels along recorded episodes, driven as the episodes
/// went (teacher forcing: each step's history is what the driver did): the share of motion
/// labels whose primitive the policy picks, and of stop labels it matches. The same numbers
/// the trainer reports, through the driving code path ([`NavSession`]), so the two can be
/// compared.
pub fn teacher_forced_agreement(
    data: &NavDataset,
    net: &NavNet,
    episodes: usize,
) -> Result<(f32, f32, u64), NavError> {
    use alldaynav_models::nav::NavSession;
    let primitives = net.config().vocab.primitives();
    let n = data.cells * data.cell_dim;
    let mut cells = vec![0f32; n];
    let (mut hit, mut total, mut stop_hit, mut steps) = (0u64, 0u64, 0u64, 0u64);
    let (mut vis_tp, mut vis_fp, mut vis_fn) = (0u64, 0u64, 0u64);
    // Motion agreement by phase: approach (the goal was seen) and search.
    let (mut app_hit, mut app_n, mut srch_hit, mut srch_n) = (0u64, 0u64, 0u64, 0u64);
    // Goal position error (metres) where the goal is in view, by true distance band.
    let mut xy_err = [(0f32, 0u64); 4];
    let mut dist_err = [(0f32, 0u64); 4];
    for e in data.episodes.iter().take(episodes) {
        data.frame_into(e.goal_frame, &mut cells);
        let mut s = NavSession::new(net, &cells)?;
        for (t, st) in e.steps.iter().enumerate() {
            data.frame_into(e.first_frame + t as u32, &mut cells);
            let d = s.decide(&cells)?;
            if !st.label_stop {
                total += 1;
                let ok =
                    u64::from(d.primitive == net.config().vocab.nearest(&primitives, st.label));
                hit += ok;
                if st.found {
                    app_hit += ok;
                    app_n += 1;
                } else {
                    srch_hit += ok;
                    srch_n += 1;
                }
            }
            stop_hit += u64::from((d.stop_probability >= 0.5) == st.at_goal);
            if st.visible {
                let band = match st.geodesic_m {
                    g if g < 1.5 => 0,
                    g if g < 3.0 => 1,
                    g if g < 5.0 => 2,
                    _ => 3,
                };
                let e = (d.goal_pose[0] - st.goal_pose[0]).hypot(d.goal_pose[1] - st.goal_pose[1]);
                xy_err[band].0 += e;
                xy_err[band].1 += 1;
                dist_err[band].0 += (d.distance_m - st.geodesic_m).abs();
                dist_err[band].1 += 1;
            }
            match (d.visible_probability >= 0.5, st.visible) {
                (true, true) => vis_tp += 1,
                (true, false) => vis_fp += 1,
                (false, true) => vis_fn += 1,
                _ => {}
            }
            steps += 1;
            let executed = alldaynav_sim::env::Action {
                waypoints: [st.executed; alldaynav_sim::env::WAYPOINTS],
                stop: false,
            };
            s.advance(&executed, st.collided);
        }
    }
    tracing::info!(
        visible_precision = vis_tp as f32 / (vis_tp + vis_fp).max(1) as f32,
        visible_recall = vis_tp as f32 / (vis_tp + vis_fn).max(1) as f32,
        visible_share = (vis_tp + vis_fn) as f32 / steps.max(1) as f32,
        "teacher-forced goal-in-view head"
    );
    tracing::info!(
        approach_agreement = app_hit as f32 / app_n.max(1) as f32,
        approach_steps = app_n,
        search_agreement = srch_hit as f32 / srch_n.max(1) as f32,
        search_steps = srch_n,
        "teacher-forced motion agreement by phase"
    );
    let mean = |v: &[(f32, u64); 4]| v.map(|(s, n)| s / n.max(1) as f32);
    tracing::info!(
        goal_xy_error_m = ?mean(&xy_err),
        distance_error_m = ?mean(&dist_err),
        steps = ?xy_err.map(|x| x.1),
        "teacher-forced goal position where in view, by geodesic band <1.5, 1.5-3, 3-5, >=5 m"
    );
    Ok((hit as f32 / total.max(1) as f32, stop_hit as f32 / steps.max(1) as f32, steps))
}
