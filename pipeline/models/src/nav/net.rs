//! NavNet: the trainable part of the navigation policy, over frozen frame features
//! ([`crate::nav::features`]). The paper's token layout at CPU size:
//!
//! - **goal and current frame** as grids of cell tokens (8 x 6), each cell's features through
//!   the paper's projector (LayerNorm, a 2-layer MLP with GELU) plus a learned position;
//! - **early fusion on the spatial maps**: every current cell attends over the goal's cells
//!   (a correlation volume, softmax over the goal's cells), and the cell, what it attended to
//!   and their product are fused per cell; the correlation's log-sum-exp per cell says where
//!   in the view the goal's content is. Late fusion of two pooled vectors lost clearly in the
//!   anchors (NoMaD 52% against 68-98%); this keeps the match spatial;
//! - the fused cells are read out by a few learned attention queries;
//! - **history**: up to `history_window` earlier frames, each GAP-pooled to one token with
//!   its pose relative to the current one (dead-reckoned odometry) and its age, attended by
//!   queries from the goal and the current frame with the paper's bias `exp(-lambda age)`
//!   added to the logits;
//! - a **residual MLP trunk** (the paper's 4-layer residual head), then the heads: a
//!   categorical head over the motion primitives of [`crate::nav::vocab`] (the 8 waypoints
//!   are the chosen primitive's arc), the **stop head** (inside the success region: within
//!   1 m and 45 degrees of the goal view), a goal-distance head (`ln(1 + geodesic m)`) and two
//!   auxiliary heads that shape the trunk: the goal is in view, and the goal view's position
//!   in the robot frame.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::nav::vocab::ActionVocab;
use crate::trainable::{
    LayerNorm, Linear, add_trailing, batched_matmul, gelu, layer_norm, linear,
    log_sum_exp_last_dim, softmax_last_dim,
};

/// NavNet's architecture; `config.json` of a checkpoint folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NavNetConfig {
    /// Cells per frame (8 x 6) and numbers per cell (the encoder's `cell_dim`).
    pub cells: usize,
    pub cell_dim: usize,
    /// Token width.
    pub d_model: usize,
    /// Attention readout queries over the fused cells.
    pub pool_queries: usize,
    /// History frames (the paper's 64) and the decay of their attention bias.
    pub history_window: usize,
    pub decay_lambda: f32,
    /// History attention queries (from the goal and the current frame).
    pub history_queries: usize,
    /// Width and residual blocks of the trunk.
    pub trunk_hidden: usize,
    pub trunk_blocks: usize,
    /// The motion primitives.
    pub vocab: ActionVocab,
    /// Stop when the stop head's probability is at least this.
    pub stop_threshold: f32,
}

impl Default for NavNetConfig {
    fn default() -> Self {
        Self {
            cells: 48,
            cell_dim: 64,
            d_model: 32,
            pool_queries: 4,
            history_window: 64,
            decay_lambda: 0.05,
            history_queries: 2,
            trunk_hidden: 256,
            trunk_blocks: 3,
            vocab: ActionVocab::default(),
            stop_threshold: 0.5,
        }
    }
}

/// Numbers per history pose feature: dx, dy (metres / 4), cos and sin of the relative yaw,
/// age / window.
pub const POSE_FEATURES: usize = 5;
/// Numbers of the context vector ([`crate::nav::session::context`]): the previous move
/// (dx, dy, dtheta) and its collision, the step / 300, whether there is any history, the turn
/// in place since the last translation (turns / 1) and the steps since it (/ 10).
pub const CONTEXT_FEATURES: usize = 8;

/// A batch of inputs. Goals and history frames are given once and indexed, so samples of one
/// episode share their goal's and their overlapping history's computation.
#[derive(Debug)]
pub struct NavInputs {
    /// (G, cells, cell_dim): the batch's distinct goal frames.
    pub goals: Tensor,
    /// (B,) u32 into `goals`.
    pub goal_index: Tensor,
    /// (B, cells, cell_dim).
    pub current: Tensor,
    /// (U, cell_dim): GAP-pooled history frames; row 0 is padding (zeros).
    pub history_frames: Tensor,
    /// (B * history_window,) u32 into `history_frames` (0 where padded).
    pub history_index: Tensor,
    /// (B, history_window, POSE_FEATURES).
    pub history_pose: Tensor,
    /// (B, history_window): `exp(-lambda age)` for a real frame, [`MASKED`] for padding.
    pub history_bias: Tensor,
    /// (B, CONTEXT_FEATURES).
    pub context: Tensor,
}

/// Logit bias of padded history keys: exactly zero weight after the softmax.
pub const MASKED: f32 = -1.0e9;

/// What the net outputs for a batch.
#[derive(Debug)]
pub struct NavOutputs {
    /// (B, vocab).
    pub action_logits: Tensor,
    /// (B,): inside the success region.
    pub stop_logit: Tensor,
    /// (B,): `ln(1 + geodesic metres)` to the goal view.
    pub distance: Tensor,
    /// (B,): the goal object is in view.
    pub visible_logit: Tensor,
    /// (B, 4): the goal view's pose in the robot frame: x / 4, y / 4 (metres), cos and sin
    /// of its heading.
    pub goal_pose: Tensor,
    /// (B, cells): the goal object covers this current cell (where in the view it is).
    pub goal_cell_logits: Tensor,
}

#[derive(Debug, Clone)]
struct CellProjector {
    norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    position: Tensor,
}

impl CellProjector {
    fn new(cfg: &NavNetConfig, vb: VarBuilder<'_>) -> candle_core::Result<Self> {
        Ok(Self {
            norm: layer_norm(cfg.cell_dim, 1e-5, vb.pp("norm"))?,
            fc1: linear(cfg.cell_dim, cfg.d_model, vb.pp("fc1"))?,
            fc2: linear(cfg.d_model, cfg.d_model, vb.pp("fc2"))?,
            position: vb.get_with_hints(
                (cfg.cells, cfg.d_model),
                "position",
                candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 },
            )?,
        })
    }

    /// (N, cells, cell_dim) -> (N, cells, d).
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = gelu(&self.fc1.forward(&self.norm.forward(x)?)?)?;
        add_trailing(&self.fc2.forward(&h)?, &self.position)
    }
}

#[derive(Debug, Clone)]
struct ResidualBlock {
    norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl ResidualBlock {
    fn new(d: usize, vb: VarBuilder<'_>) -> candle_core::Result<Self> {
        Ok(Self {
            norm: layer_norm(d, 1e-5, vb.pp("norm"))?,
            fc1: linear(d, d, vb.pp("fc1"))?,
            fc2: linear(d, d, vb.pp("fc2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let h = gelu(&self.fc1.forward(&self.norm.forward(x)?)?)?;
        x + self.fc2.forward(&h)?
    }
}

/// The net.
#[derive(Debug, Clone)]
pub struct NavNet {
    cfg: NavNetConfig,
    cell: CellProjector,
    query: Linear,
    key: Linear,
    fuse: Linear,
    pool: Linear,
    history_frame: Linear,
    history_pose: Linear,
    history_query: Linear,
    trunk_in: Linear,
    blocks: Vec<ResidualBlock>,
    trunk_norm: LayerNorm,
    action: Linear,
    stop: Linear,
    distance: Linear,
    visible: Linear,
    goal_pose: Linear,
    goal_cell: Linear,
    /// (cells, 2): each cell's column and row centre in [-1, 1].
    cell_xy: Tensor,
    device: Device,
}

impl NavNet {
    pub fn new(cfg: &NavNetConfig, vb: VarBuilder<'_>) -> candle_core::Result<Self> {
        let d = cfg.d_model;
        let trunk_in = cfg.pool_queries * d
            + 2 * d
            + cfg.history_queries * d
            + cfg.cells
            + GEOMETRY_FEATURES
            + d
            + CONTEXT_FEATURES;
        Ok(Self {
            cell: CellProjector::new(cfg, vb.pp("cell"))?,
            query: linear(d, d, vb.pp("fusion.query"))?,
            key: linear(d, d, vb.pp("fusion.key"))?,
            fuse: linear(3 * d, d, vb.pp("fusion.fuse"))?,
            pool: linear(d, cfg.pool_queries, vb.pp("pool"))?,
            history_frame: linear(cfg.cell_dim, d, vb.pp("history.frame"))?,
            history_pose: linear(POSE_FEATURES, d, vb.pp("history.pose"))?,
            history_query: linear(2 * d, cfg.history_queries * d, vb.pp("history.query"))?,
            trunk_in: linear(trunk_in, cfg.trunk_hidden, vb.pp("trunk.input"))?,
            blocks: (0..cfg.trunk_blocks)
                .map(|i| ResidualBlock::new(cfg.trunk_hidden, vb.pp(format!("trunk.blocks.{i}"))))
                .collect::<candle_core::Result<_>>()?,
            trunk_norm: layer_norm(cfg.trunk_hidden, 1e-5, vb.pp("trunk.norm"))?,
            action: linear(cfg.trunk_hidden, cfg.vocab.len(), vb.pp("heads.action"))?,
            stop: linear(cfg.trunk_hidden, 1, vb.pp("heads.stop"))?,
            distance: linear(cfg.trunk_hidden, 1, vb.pp("heads.distance"))?,
            visible: linear(cfg.trunk_hidden, 1, vb.pp("heads.visible"))?,
            goal_pose: linear(cfg.trunk_hidden, 4, vb.pp("heads.goal_pose"))?,
            goal_cell: linear(d, 1, vb.pp("heads.goal_cell"))?,
            cell_xy: cell_coordinates(cfg.cells, vb.device())?,
            device: vb.device().clone(),
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &NavNetConfig {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Projects goal frames once (an episode's goal is the same at every step).
    pub fn project_cells(&self, frames: &Tensor) -> candle_core::Result<Tensor> {
        self.cell.forward(frames)
    }

    /// The whole net on a batch.
    pub fn forward(&self, x: &NavInputs) -> candle_core::Result<NavOutputs> {
        let goals = self.project_cells(&x.goals)?;
        self.forward_projected(&goals, x)
    }

    /// As [`Self::forward`], with `goals` already projected by [`Self::project_cells`].
    pub fn forward_projected(
        &self,
        goals: &Tensor,
        x: &NavInputs,
    ) -> candle_core::Result<NavOutputs> {
        let cfg = &self.cfg;
        let d = cfg.d_model;
        let b = x.current.dim(0)?;
        let cur = self.cell.forward(&x.current)?; // (B, N, d)
        let goal = goals.index_select(&x.goal_index, 0)?; // (B, N, d)
        // Early fusion: each current cell attends over the goal's cells.
        // The 1/sqrt(d) scale on the queries, the smaller tensor; the products read the keys
        // transposed in place.
        let q = (self.query.forward(&cur)? * (1.0 / (d as f64).sqrt()))?;
        let k = self.key.forward(&goal)?;
        let corr = batched_matmul(&q, &k.transpose(1, 2)?)?; // (B, N, N)
        let attn = softmax_last_dim(&corr)?;
        let matched = batched_matmul(&attn, &goal)?; // (B, N, d)
        let fused =
            gelu(&self.fuse.forward(&Tensor::cat(&[&cur, &matched, &(&cur * &matched)?], 2)?)?)?;
        // Where the goal's content is in view: log-sum-exp of each cell's correlations.
        let lse = log_sum_exp_last_dim(&corr)?; // (B, N)
        // Readout of the fused cells by learned queries.
        let scores = self.pool.forward(&fused)?.transpose(1, 2)?.contiguous()?; // (B, P, N)
        let pooled = batched_matmul(&softmax_last_dim(&scores)?, &fused)?.reshape((b, ()))?;
        let goal_mean = mean_over_cells(goals)?.index_select(&x.goal_index, 0)?;
        let cur_mean = mean_over_cells(&cur)?;
        // Where the goal is: the goal-cell head's probabilities as weights over the cells give
        // its mass, its mean column and row (bearing and elevation) and the current cells'
        // features there (what StructNet says about its range).
        let cell_logits = self.goal_cell.forward(&fused)?.squeeze(2)?; // (B, N)
        let p = candle_nn::ops::sigmoid(&cell_logits)?;
        let mass = p.sum_keepdim(1)?; // (B, 1)
        let w = p.broadcast_div(&(&mass + 1e-3)?)?; // (B, N)
        let where_xy = w.matmul(&self.cell_xy)?; // (B, 2)
        let there = batched_matmul(&w.unsqueeze(1)?, &cur)?.squeeze(1)?; // (B, d)
        let geometry = Tensor::cat(&[&(&mass / cfg.cells as f64)?, &where_xy], 1)?;
        // History: one token per earlier frame with its pose and age.
        let h = cfg.history_window;
        let frames = self.history_frame.forward(&x.history_frames)?; // (U, d)
        let tokens = frames.index_select(&x.history_index, 0)?.reshape((b, h, d))?;
        let tokens = gelu(&(tokens + self.history_pose.forward(&x.history_pose)?)?)?;
        let hq = self
            .history_query
            .forward(&Tensor::cat(&[&goal_mean, &cur_mean], 1)?)?
            .reshape((b, cfg.history_queries, d))?;
        let logits = (batched_matmul(&hq, &tokens.transpose(1, 2)?)? * (1.0 / (d as f64).sqrt()))?;
        let logits = logits.broadcast_add(&x.history_bias.unsqueeze(1)?)?;
        let hist = batched_matmul(&softmax_last_dim(&logits)?, &tokens)?.reshape((b, ()))?;
        let z = Tensor::cat(
            &[&pooled, &goal_mean, &cur_mean, &hist, &lse, &geometry, &there, &x.context],
            1,
        )?;
        let mut z = gelu(&self.trunk_in.forward(&z)?)?;
        for block in &self.blocks {
            z = block.forward(&z)?;
        }
        let z = self.trunk_norm.forward(&z)?;
        Ok(NavOutputs {
            action_logits: self.action.forward(&z)?,
            stop_logit: self.stop.forward(&z)?.squeeze(1)?,
            distance: self.distance.forward(&z)?.squeeze(1)?,
            visible_logit: self.visible.forward(&z)?.squeeze(1)?,
            goal_pose: self.goal_pose.forward(&z)?,
            goal_cell_logits: cell_logits,
        })
    }
}

/// The mean of (B, N, d) over its N cells, as a product with a row of 1/N: candle's `mean`
/// over a middle dimension is a strided reduction, several times slower here.
fn mean_over_cells(x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, n, _) = x.dims3()?;
    let row = Tensor::full(1.0 / n as f32, (b, 1, n), x.device())?;
    batched_matmul(&row, x)?.squeeze(1)
}

/// Numbers of the goal's geometry in the trunk's input: its mass over the cells and its
/// mean column and row.
pub const GEOMETRY_FEATURES: usize = 3;

/// Each cell's (column, row) centre in [-1, 1] for a grid of 8 columns (48 cells: 8 x 6).
fn cell_coordinates(cells: usize, device: &Device) -> candle_core::Result<Tensor> {
    let w = 8usize;
    let h = cells.div_ceil(w);
    let mut v = Vec::with_capacity(cells * 2);
    for c in 0..cells {
        let (i, j) = (c % w, c / w);
        v.push((i as f32 + 0.5) / w as f32 * 2.0 - 1.0);
        v.push((j as f32 + 0.5) / h as f32 * 2.0 - 1.0);
    }
    Tensor::from_vec(v, (cells, 2), device)
}

/// The history pose features of a frame at `rel` = (dx, dy, dyaw) in the current robot frame,
/// `age` steps old.
pub fn pose_features(rel: [f32; 3], age: usize, window: usize) -> [f32; POSE_FEATURES] {
    [rel[0] / 4.0, rel[1] / 4.0, rel[2].cos(), rel[2].sin(), age as f32 / window.max(1) as f32]
}

/// An all-zero input batch of `b` samples with `g` goals (shapes for tests and benches).
pub fn zero_inputs(
    cfg: &NavNetConfig,
    b: usize,
    g: usize,
    device: &Device,
) -> candle_core::Result<NavInputs> {
    let h = cfg.history_window;
    Ok(NavInputs {
        goals: Tensor::zeros((g, cfg.cells, cfg.cell_dim), DType::F32, device)?,
        goal_index: Tensor::from_vec(
            (0..b as u32).map(|i| i % g as u32).collect::<Vec<_>>(),
            b,
            device,
        )?,
        current: Tensor::zeros((b, cfg.cells, cfg.cell_dim), DType::F32, device)?,
        history_frames: Tensor::zeros((1, cfg.cell_dim), DType::F32, device)?,
        history_index: Tensor::zeros(b * h, DType::U32, device)?,
        history_pose: Tensor::zeros((b, h, POSE_FEATURES), DType::F32, device)?,
        history_bias: Tensor::full(MASKED, (b, h), device)?,
        context: Tensor::zeros((b, CONTEXT_FEATURES), DType::F32, device)?,
    })
}

/// The GAP of a frame's cells: one history token's input.
pub fn gap(cells: &[f32], cell_dim: usize) -> Vec<f32> {
    let n = cells.len() / cell_dim.max(1);
    let mut out = vec![0f32; cell_dim];
    for c in cells.chunks_exact(cell_dim) {
        for (o, v) in out.iter_mut().zip(c) {
            *o += v;
        }
    }
    out.iter_mut().for_each(|o| *o /= n.max(1) as f32);
    out
}
