//! The image-goal VLA navigation policy (DESIGN.md section 4, "Policy"; the paper's section
//! on the VLA backbone), `tiny` configuration: sized for 2 CPU cores.
//!
//! Token layout, as the paper's: `[goal (64) ; current (64) ; history (4 per frame, up to 64
//! frames) ; readout (1)]`. Each frame goes through two visual encoders, a semantic one (a
//! patch MLP on the pixels) and a structural one (a patch MLP on the image's horizontal and
//! vertical gradients: edges and layout, what the paper takes DINOv2 for), whose features are
//! concatenated per patch and projected by a 2-layer MLP with GELU and LayerNorm into the
//! model width. A history frame is its 8x8 token grid average-pooled to 2x2 (GAP per
//! quadrant, 4 tokens). Every attention logit to a key from a frame `t - t'` steps old gets
//! `exp(-lambda (t - t'))` added (1 for the goal, current and readout tokens). A transformer
//! backbone runs over the sequence; the readout token's output goes through a 4-layer residual
//! MLP head to 8 waypoints of (dx, dy, dtheta), squashed to [-1, 1] by tanh, and one stop
//! logit. With `goal_correlation` (the default since 2026-12-16) the readout token starts
//! from a correlation layer over the goal and current tokens ([`GoalCorrelation`]): where the
//! goal's content sits in the current view, which the transformer alone did not learn. With
//! `head_reads_current` (off unless named) the head also reads the current frame's tokens
//! pooled to its four quadrants, a path around the backbone's single readout token, through
//! which the waypoints were slow to fit (BENCHMARKS.md, "Near-goal starts"). With
//! `early_fusion` (off unless named) a small CNN also reads the current and goal frames
//! stacked channel-wise ([`FusionEncoder`]), into the readout token and the head.
//!
//! Stopping: the policy stops when its stop logit is positive (probability > 0.5); the
//! waypoints are then not executed. Pretraining teaches it with a binary cross-entropy on the
//! expert's stop at the goal. The logit is the action head's last output, or, with
//! `stop_head` `separate` or `detached`, that of a stop MLP of its own ([`StopHead`]).
//!
//! Caching ([`PolicySession`]): the goal's tokens are encoded once per episode, and each
//! frame's 4 pooled tokens once when it is seen, so a control step encodes one new frame and
//! runs the backbone; it never re-encodes the 64 frames of history.
//!
//! Parameter names follow the module tree (`semantic.fc1.weight`, `blocks.0.attn.qkv.weight`,
//! `head.layers.2.weight`, ...), as a checkpoint would store them.

use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::trainable::{
    LayerNorm, Linear, batched_matmul, gelu, layer_norm, linear, softmax_with_key_bias,
};
use serde::{Deserialize, Serialize};

/// Every size of the policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    pub image_width: usize,
    pub image_height: usize,
    /// Patches per side: grid x grid tokens per frame (the paper's 64 = 8 x 8).
    pub grid: usize,
    pub semantic_dim: usize,
    pub structural_dim: usize,
    pub d_model: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp_ratio: usize,
    /// History window in frames (the paper's 64).
    pub history_window: usize,
    /// Decay rate of the history attention bias, per step.
    pub decay_lambda: f32,
    pub head_hidden: usize,
    /// Layers of the residual action head (the paper's 4).
    pub head_layers: usize,
    pub waypoints: usize,
    /// The goal-correlation readout ([`GoalCorrelation`]): the readout token starts from how
    /// the current frame's tokens match the goal's, shift by shift. On in the `tiny` default;
    /// a config that does not name it reads as `false`, so the checkpoints (lake rows and
    /// `config.json` files) written before it existed load as the nets they are.
    #[serde(default = "absent_is_off")]
    pub goal_correlation: bool,
    /// The action head also reads the current frame's tokens, pooled to the four quadrants
    /// (`head.skip`, added before the head's first activation), a path around the backbone.
    /// Off unless named (an experiment of 2026-12-18, BENCHMARKS.md).
    #[serde(default = "absent_is_off")]
    pub head_reads_current: bool,
    /// Early fusion ([`FusionEncoder`], GNM's and ViNT's goal encoder): the current and goal
    /// frames stacked channel-wise through a small strided CNN, its pooled output added to
    /// the readout token's start and read by the action head directly. Off unless named (an
    /// experiment of 2026-12-18, BENCHMARKS.md); a policy with it needs the frames themselves
    /// at every step.
    #[serde(default = "absent_is_off")]
    pub early_fusion: bool,
    /// Where the stop logit comes from ([`StopHead`]). `shared` (the action head's last
    /// output) unless named, so earlier checkpoints load as the nets they are.
    #[serde(default)]
    pub stop_head: StopHead,
    /// A control step stops when the stop probability is above this (0.5: a positive stop
    /// logit, what every checkpoint before it did and what a config that does not name it
    /// reads as). `eval policy --stop-thresholds` measures a checkpoint at others on the same
    /// episodes (the shipped one gained within noise down to 0.05: BENCHMARKS.md, "Where the
    /// stop is lost"). Only the decision moves; the stop logit, its loss and CQL's stop
    /// dimension (`tanh` of the logit) do not.
    #[serde(default = "half")]
    pub stop_threshold: f32,
}

/// Where the stop logit comes from, and what its loss may train.
///
/// With the logit on the action head, the stop BCE's gradients on the shared layers are
/// several times the waypoint MSE's (global norm 0.7-1.8 against 0.14-0.20 without the stop
/// loss; BENCHMARKS.md, 2026-12-18), so AdamW's per-parameter scaling, set by the larger of
/// the two, slows the waypoints' learning there; the turn most.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopHead {
    /// The action head's last output (the shipped checkpoint).
    #[default]
    Shared,
    /// Its own 3-layer MLP (`stop.layers.*`) on what the action head reads (the readout
    /// state and the fused vector); its loss also trains everything below.
    Separate,
    /// The same MLP on a detached copy of those inputs: the stop loss trains the stop MLP
    /// alone, and the waypoints train everything else as if there were no stop loss.
    Detached,
}

impl Default for PolicyConfig {
    /// The `tiny` configuration.
    fn default() -> Self {
        Self {
            image_width: 128,
            image_height: 96,
            grid: 8,
            semantic_dim: 96,
            structural_dim: 32,
            d_model: 64,
            layers: 2,
            heads: 4,
            mlp_ratio: 2,
            history_window: 64,
            decay_lambda: 0.05,
            head_hidden: 128,
            head_layers: 4,
            waypoints: 8,
            goal_correlation: true,
            head_reads_current: false,
            early_fusion: false,
            stop_head: StopHead::Shared,
            stop_threshold: 0.5,
        }
    }
}

fn absent_is_off() -> bool {
    false
}

fn half() -> f32 {
    0.5
}

impl PolicyConfig {
    pub fn tokens_per_frame(&self) -> usize {
        self.grid * self.grid
    }
    pub fn patch_h(&self) -> usize {
        self.image_height / self.grid
    }
    pub fn patch_w(&self) -> usize {
        self.image_width / self.grid
    }
}

/// Fixed 2D sine-cosine position codes for a grid x grid token layout, [grid^2 * d] row-major
/// (MAE's): the first half of the width codes the column, the second the row, each as sines
/// and cosines at `d / 4` frequencies. Every entry is in [-1, 1], the scale of the
/// layer-normed tokens they are added to, so where a patch is weighs as much as what it shows.
pub fn sincos_position(grid: usize, d: usize) -> Vec<f32> {
    let quarter = (d / 4).max(1);
    let mut out = vec![0f32; grid * grid * d];
    for r in 0..grid {
        for c in 0..grid {
            let row = &mut out[(r * grid + c) * d..(r * grid + c + 1) * d];
            for (axis, pos) in [(0, c), (1, r)] {
                for k in 0..quarter {
                    let freq = 1.0 / 100f32.powf(k as f32 / quarter as f32);
                    let a = pos as f32 * freq;
                    let at = axis * 2 * quarter + 2 * k;
                    if at + 1 < d {
                        row[at] = a.sin();
                        row[at + 1] = a.cos();
                    }
                }
            }
        }
    }
    out
}

/// Splits [B, C, H, W] into grid x grid patches: [B, grid^2, C * ph * pw].
fn patchify(x: &Tensor, grid: usize, ph: usize, pw: usize) -> Result<Tensor> {
    let (b, c, _, _) = x.dims4()?;
    x.reshape((b, c, grid, ph, grid, pw))?.permute((0, 2, 4, 1, 3, 5))?.reshape((
        b,
        grid * grid,
        c * ph * pw,
    ))
}

/// A patch encoder: patchify, then Linear-GELU-Linear per patch.
#[derive(Debug, Clone)]
struct PatchEncoder {
    fc1: Linear,
    fc2: Linear,
}

impl PatchEncoder {
    fn new(input: usize, out: usize, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self { fc1: linear(input, out, vb.pp("fc1"))?, fc2: linear(out, out, vb.pp("fc2"))? })
    }
    fn forward(&self, patches: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&gelu(&self.fc1.forward(patches)?)?)
    }
}

/// One pre-norm transformer block with an additive per-key attention bias.
#[derive(Debug, Clone)]
struct Block {
    ln1: LayerNorm,
    qkv: Linear,
    out: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
}

impl Block {
    fn new(cfg: &PolicyConfig, vb: VarBuilder<'_>) -> Result<Self> {
        let d = cfg.d_model;
        Ok(Self {
            ln1: layer_norm(d, 1e-5, vb.pp("ln1"))?,
            qkv: linear(d, 3 * d, vb.pp("attn.qkv"))?,
            out: linear(d, d, vb.pp("attn.out"))?,
            ln2: layer_norm(d, 1e-5, vb.pp("ln2"))?,
            fc1: linear(d, cfg.mlp_ratio * d, vb.pp("mlp.fc1"))?,
            fc2: linear(cfg.mlp_ratio * d, d, vb.pp("mlp.fc2"))?,
            heads: cfg.heads,
        })
    }

    /// `x` [B, N, d]; `bias` [N] (or [B, N]) added to every query's logit for each key. With
    /// `last_only`, only the last token's output is computed ([B, 1, d]): all the final block
    /// needs, since the head reads the readout token alone (exactly the same numbers).
    fn forward(&self, x: &Tensor, bias: &Tensor, last_only: bool) -> Result<Tensor> {
        let (b, n, d) = x.dims3()?;
        let hd = d / self.heads;
        let h = self.ln1.forward(x)?;
        let qkv =
            self.qkv.forward(&h)?.reshape((b, n, 3, self.heads, hd))?.permute((2, 0, 3, 1, 4))?;
        let (mut q, k, v) = (qkv.get(0)?, qkv.get(1)?.contiguous()?, qkv.get(2)?.contiguous()?);
        let mut x = x.clone();
        if last_only {
            q = q.narrow(2, n - 1, 1)?;
            x = x.narrow(1, n - 1, 1)?;
        }
        let nq = q.dim(2)?;
        // Scaled before the product: q is 1/N the size of the logits.
        let logits = batched_matmul(&(q.contiguous()? / (hd as f64).sqrt())?, &k.t()?)?;
        // One bias row for the batch ([N]) or one per sample ([B, N]).
        let attn = softmax_with_key_bias(&logits, bias)?;
        let y = batched_matmul(&attn, &v)?.permute((0, 2, 1, 3))?.reshape((b, nq, d))?;
        let x = (x + self.out.forward(&y)?)?;
        let h = self.fc2.forward(&gelu(&self.fc1.forward(&self.ln2.forward(&x)?)?)?)?;
        x + h
    }
}

/// The goal-correlation readout, a correlation layer as in optical-flow networks (FlowNet's
/// cost volume): the cosine similarity of every current token to every goal token, each frame's
/// tokens centred on their mean first (what all patches share says nothing about where),
/// summarised as (a) the mean similarity at each 2D shift of the token grid, (2g-1)^2 values,
/// and (b) each current token's soft maximum over the goal's tokens, g^2 values. A 2-layer MLP
/// maps them to the readout token's start. Why: a transformer over patch tokens with learned
/// positions has to discover this correspondence itself, and in the tiny configuration it
/// does not (`probe_steering_is_learnable`: the turn output collapses to a constant); the
/// shift profile says outright where the goal's content sits in the current view.
#[derive(Debug, Clone)]
struct GoalCorrelation {
    fc1: Linear,
    fc2: Linear,
    /// [g^4, (2g-1)^2]: averages the similarity matrix's entries per 2D shift.
    shifts: Tensor,
}

/// Temperature of the soft maximum over goal tokens (similarities are in [-1, 1]).
const MATCH_TEMPERATURE: f64 = 0.1;

impl GoalCorrelation {
    fn width(grid: usize) -> usize {
        (2 * grid - 1).pow(2) + grid * grid
    }

    fn new(cfg: &PolicyConfig, vb: VarBuilder<'_>) -> Result<Self> {
        let g = cfg.grid;
        let (n, span) = (g * g, 2 * g - 1);
        let mut w = vec![0f32; n * n * span * span];
        for i in 0..n {
            for j in 0..n {
                let (dr, dc) = (j / g + g - 1 - i / g, j % g + g - 1 - i % g);
                // Pairs at a shift (dr, dc) of the grid: (g - |dr|)(g - |dc|).
                let pairs = (g - dr.abs_diff(g - 1)) * (g - dc.abs_diff(g - 1));
                w[(i * n + j) * span * span + dr * span + dc] = 1.0 / pairs as f32;
            }
        }
        let d = cfg.d_model;
        Ok(Self {
            fc1: linear(Self::width(g), d, vb.pp("fc1"))?,
            fc2: linear(d, d, vb.pp("fc2"))?,
            shifts: Tensor::from_vec(w, (n * n, span * span), vb.device())?,
        })
    }

    /// `goal`, `current` [B, g^2, d] (projected tokens, no position) to [B, (2g-1)^2 + g^2]:
    /// the shift profile, row-major over (goal row - current row, goal column - current
    /// column) from -(g-1) to g-1 each, then each current token's best match.
    fn features(&self, goal: &Tensor, current: &Tensor) -> Result<Tensor> {
        let unit = |t: &Tensor| -> Result<Tensor> {
            let c = t.broadcast_sub(&t.mean_keepdim(1)?)?;
            c.broadcast_div(&(c.sqr()?.sum_keepdim(2)? + 1e-6)?.sqrt()?)
        };
        let (b, n, _) = current.dims3()?;
        let sim = batched_matmul(&unit(current)?, &unit(goal)?.t()?.contiguous()?)?;
        let profile = sim.reshape((b, n * n))?.matmul(&self.shifts)?;
        let best = ((sim / MATCH_TEMPERATURE)?.exp()?.sum(2)?.log()? * MATCH_TEMPERATURE)?;
        Tensor::cat(&[profile, best], 1)
    }

    /// `goal`, `current` [B, g^2, d] to the readout's start [B, d].
    fn forward(&self, goal: &Tensor, current: &Tensor) -> Result<Tensor> {
        let z = self.features(goal, current)?;
        self.fc2.forward(&gelu(&self.fc1.forward(&z)?)?)
    }
}

/// Early fusion of the goal with the current frame, as GNM's encoder and ViNT's goal token
/// do: both frames stacked channel-wise (6 channels, centred) at half resolution, four 3x3
/// convolutions of stride 2 with GELU, the mean over what is left of the grid, and a linear
/// layer to the model width, added to the readout token's start and fed to the action head's
/// first layer (`head.fused`). Where the patch tokens meet the goal only through attention (or
/// the correlation layer's fixed shifts), the convolutions compare the two frames pixel by
/// pixel with spatial context from the first layer on. Kernels are stored flattened, [out,
/// in * 9], so their fan-in is the last dimension like every linear layer's.
#[derive(Debug, Clone)]
struct FusionEncoder {
    convs: Vec<(Tensor, Tensor)>,
    out: Linear,
}

/// Channels of the fusion encoder's four convolutions.
pub const FUSION_CHANNELS: [usize; 4] = [32, 64, 128, 128];

impl FusionEncoder {
    fn new(cfg: &PolicyConfig, vb: VarBuilder<'_>) -> Result<Self> {
        let init = candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 };
        let mut cin = 6;
        let mut convs = Vec::new();
        for (i, &c) in FUSION_CHANNELS.iter().enumerate() {
            let vb = vb.pp(format!("conv.{i}"));
            let w = vb.get_with_hints((c, cin * 9), "weight", init)?;
            let b = vb.get_with_hints(c, "bias", candle_nn::Init::Const(0.0))?;
            convs.push((w, b));
            cin = c;
        }
        Ok(Self { convs, out: linear(cin, cfg.d_model, vb.pp("out"))? })
    }

    /// `goal`, `current` frames [B, 3, H, W] in [0, 1] to [B, d].
    fn forward(&self, goal: &Tensor, current: &Tensor) -> Result<Tensor> {
        // Channels last from here: each layer is then one patch matrix times its kernels.
        let mut x = stacked_half_resolution(current, goal)?;
        for (w, b) in &self.convs {
            x = gelu(&crate::trainable::conv2d_channels_last(&x, w, b, 3, 2, 1)?)?;
        }
        self.out.forward(&x.mean(2)?.mean(1)?)
    }
}

/// The fusion encoder's input: current and goal frames [B, 3, H, W] stacked channel-wise
/// (current first), averaged over 2x2 blocks and centred, channels last: [B, H/2, W/2, 6]. On
/// the CPU in f32 for frames without gradient (every caller's) one pass; otherwise the same
/// from tensor ops.
fn stacked_half_resolution(current: &Tensor, goal: &Tensor) -> Result<Tensor> {
    let fused = crate::trainable::cpu_f32(&[current, goal])
        && !current.track_op()
        && !goal.track_op()
        && current.dims() == goal.dims();
    if fused {
        return current.contiguous()?.apply_op2_no_bwd(&goal.contiguous()?, &StackHalf);
    }
    (Tensor::cat(&[current, goal], 1)?.avg_pool2d(2)? - 0.5)?.permute((0, 2, 3, 1))
}

/// [`stacked_half_resolution`] in one pass; no backward (the frames take no gradient).
struct StackHalf;

impl candle_core::CustomOp2 for StackHalf {
    fn name(&self) -> &'static str {
        "stack-half-resolution"
    }

    fn cpu_fwd(
        &self,
        a: &candle_core::CpuStorage,
        a_layout: &candle_core::Layout,
        b: &candle_core::CpuStorage,
        b_layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let op = "stack-half-resolution";
        let a = crate::trainable::rows(crate::trainable::f32_storage(a, op)?, a_layout, op)?.0;
        let b = crate::trainable::rows(crate::trainable::f32_storage(b, op)?, b_layout, op)?.0;
        let (n, c, h, w) = a_layout.shape().dims4()?;
        let (oh, ow) = (h / 2, w / 2);
        let mut dst = vec![0f32; n * oh * ow * 2 * c];
        dst.par_chunks_mut(ow * 2 * c).enumerate().for_each(|(row, out)| {
            let (img, oy) = (row / oh, row % oh);
            for (half, src) in [a, b].into_iter().enumerate() {
                for ch in 0..c {
                    let plane = &src[(img * c + ch) * h * w..(img * c + ch + 1) * h * w];
                    let (r0, r1) = (&plane[2 * oy * w..], &plane[(2 * oy + 1) * w..]);
                    for ox in 0..ow {
                        let s = r0[2 * ox] + r0[2 * ox + 1] + r1[2 * ox] + r1[2 * ox + 1];
                        out[ox * 2 * c + half * c + ch] = s / 4.0 - 0.5;
                    }
                }
            }
        });
        Ok((candle_core::CpuStorage::F32(dst), candle_core::Shape::from((n, oh, ow, 2 * c))))
    }
}

/// The 4-layer residual MLP action head.
#[derive(Debug, Clone)]
struct ActionHead {
    input: Linear,
    /// The pooled current frame [B, 4 d] into the first layer (`head_reads_current`).
    skip: Option<Linear>,
    /// The early-fusion vector [B, d] into the first layer (`early_fusion`): the CNN's
    /// output reaches the head directly, as in GNM, not only through the readout token,
    /// whose state varies across samples by a few percent of its size (BENCHMARKS.md).
    fused: Option<Linear>,
    layers: Vec<Linear>,
    output: Linear,
}

impl ActionHead {
    fn new(cfg: &PolicyConfig, vb: VarBuilder<'_>) -> Result<Self> {
        let hdim = cfg.head_hidden;
        let input = linear(cfg.d_model, hdim, vb.pp("layers.0"))?;
        let skip = cfg
            .head_reads_current
            .then(|| linear(4 * cfg.d_model, hdim, vb.pp("skip")))
            .transpose()?;
        let fused =
            cfg.early_fusion.then(|| linear(cfg.d_model, hdim, vb.pp("fused"))).transpose()?;
        let layers = (1..cfg.head_layers.max(2) - 1)
            .map(|i| linear(hdim, hdim, vb.pp(format!("layers.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        let stop_output = usize::from(cfg.stop_head == StopHead::Shared);
        let output = linear(
            hdim,
            cfg.waypoints * 3 + stop_output,
            vb.pp(format!("layers.{}", cfg.head_layers.max(2) - 1)),
        )?;
        Ok(Self { input, skip, fused, layers, output })
    }
    /// `x` [B, d] the readout state; `current` [B, 4 d] the pooled current frame, given
    /// when the head has its skip layer; `fused` [B, d] the early-fusion vector, given when
    /// the head has its fused layer.
    fn forward(
        &self,
        x: &Tensor,
        current: Option<&Tensor>,
        fused: Option<&Tensor>,
    ) -> Result<Tensor> {
        let mut pre = self.input.forward(x)?;
        if let (Some(skip), Some(c)) = (&self.skip, current) {
            pre = (pre + skip.forward(c)?)?;
        }
        if let (Some(layer), Some(f)) = (&self.fused, fused) {
            pre = (pre + layer.forward(f)?)?;
        }
        let mut h = gelu(&pre)?;
        for l in &self.layers {
            h = (&h + gelu(&l.forward(&h)?)?)?;
        }
        self.output.forward(&h)
    }
}

/// The stop MLP of [`StopHead::Separate`] and [`StopHead::Detached`]: the readout state (and
/// the fused vector, with early fusion) concatenated, two GELU layers of the head's width, one
/// logit.
#[derive(Debug, Clone)]
struct StopMlp {
    layers: [Linear; 3],
    detached: bool,
}

impl StopMlp {
    fn new(cfg: &PolicyConfig, vb: VarBuilder<'_>) -> Result<Option<Self>> {
        if cfg.stop_head == StopHead::Shared {
            return Ok(None);
        }
        let input = cfg.d_model * if cfg.early_fusion { 2 } else { 1 };
        let h = cfg.head_hidden;
        let layers = [
            linear(input, h, vb.pp("layers.0"))?,
            linear(h, h, vb.pp("layers.1"))?,
            linear(h, 1, vb.pp("layers.2"))?,
        ];
        Ok(Some(Self { layers, detached: cfg.stop_head == StopHead::Detached }))
    }

    /// `x` [B, d] the readout state, `fused` [B, d] the early-fusion vector; the logit [B].
    fn forward(&self, x: &Tensor, fused: Option<&Tensor>) -> Result<Tensor> {
        let mut input = match fused {
            Some(f) => Tensor::cat(&[x, f], 1)?,
            None => x.clone(),
        };
        if self.detached {
            input = input.detach();
        }
        let h = gelu(&self.layers[0].forward(&input)?)?;
        let h = gelu(&self.layers[1].forward(&h)?)?;
        self.layers[2].forward(&h)?.squeeze(1)
    }
}

/// The policy's output for a batch.
#[derive(Debug, Clone)]
pub struct PolicyOutput {
    /// [B, K, 3] in [-1, 1].
    pub waypoints: Tensor,
    /// [B]; stop when positive.
    pub stop_logit: Tensor,
    /// [B, d]: the readout token's final state, what the action head reads (the CQL
    /// critic's state features).
    pub state: Tensor,
}

/// The visual encoders of a policy: frames [B, 3, H, W] in [0, 1] to per-token features
/// [B, grid^2, dim] (semantic and structural features concatenated), before the projector.
pub trait FrameFeatures: Send + Sync + std::fmt::Debug {
    fn features(&self, x: &Tensor) -> Result<Tensor>;
    /// Width of the concatenated features.
    fn dim(&self) -> usize;
}

/// The backbone: the token sequence [B, N, d] with a per-key attention bias ([N] or
/// [B, N]) to the readout token's final state [B, d]. With `last_only` the final layer may
/// compute the readout token alone (the same numbers, less work).
pub trait Backbone: Send + Sync + std::fmt::Debug {
    fn readout(&self, x: Tensor, bias: &Tensor, last_only: bool) -> Result<Tensor>;
}

/// The tiny semantic and structural encoders.
#[derive(Debug, Clone)]
struct TinyFeatures {
    semantic: PatchEncoder,
    structural: PatchEncoder,
    grid: usize,
    patch_h: usize,
    patch_w: usize,
    dim: usize,
}

impl TinyFeatures {
    /// The encoders' inputs: the centred pixels and their horizontal and vertical forward
    /// differences (zero at the far edge), each patchified. Centred and scaled, about zero
    /// mean and unit spread for rendered frames: on raw [0, 1] pixels the first layer's
    /// output is mostly the frames' common mean colour, the features barely differ between
    /// frames and training settles on the mean action.
    fn inputs(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let (ph, pw, g) = (self.patch_h, self.patch_w, self.grid);
        if !x.track_op() && crate::trainable::cpu_f32(&[x]) {
            return patch_inputs(x, g, ph, pw);
        }
        let x = &((x - 0.5)? * 4.0)?;
        let (_, _, h, w) = x.dims4()?;
        let gx = (x.narrow(3, 1, w - 1)? - x.narrow(3, 0, w - 1)?)?.pad_with_zeros(3, 0, 1)?;
        let gy = (x.narrow(2, 1, h - 1)? - x.narrow(2, 0, h - 1)?)?.pad_with_zeros(2, 0, 1)?;
        let grads = Tensor::cat(&[gx, gy], 1)?;
        Ok((patchify(x, g, ph, pw)?, patchify(&grads, g, ph, pw)?))
    }
}

/// [`TinyFeatures::inputs`] for frames that take no gradient, in one pass over the pixels per
/// output instead of about ten tensor passes (a pretraining step encodes 584 frames).
fn patch_inputs(x: &Tensor, g: usize, ph: usize, pw: usize) -> Result<(Tensor, Tensor)> {
    let x = x.contiguous()?;
    let op = |gradients| PatchInputs { grid: g, ph, pw, gradients };
    Ok((x.apply_op1_no_bwd(&op(false))?, x.apply_op1_no_bwd(&op(true))?))
}

/// Frames [B, C, H, W] to patches [B, grid^2, C ph pw] of centred pixels, or [B, grid^2,
/// 2 C ph pw] of their horizontal then vertical forward differences, in `patchify`'s order.
struct PatchInputs {
    grid: usize,
    ph: usize,
    pw: usize,
    gradients: bool,
}

impl candle_core::CustomOp1 for PatchInputs {
    fn name(&self) -> &'static str {
        "patch-inputs"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let op = candle_core::CustomOp1::name(self);
        let (px, _) =
            crate::trainable::rows(crate::trainable::f32_storage(storage, op)?, layout, op)?;
        let (b, c, h, w) = layout.shape().dims4()?;
        let (g, ph, pw) = (self.grid, self.ph, self.pw);
        let patch = c * ph * pw;
        let width = if self.gradients { 2 * patch } else { patch };
        let frame_out = g * g * width;
        let centred = |v: f32| (v - 0.5) * 4.0;
        let mut out = vec![0f32; b * frame_out];
        out.par_chunks_mut(frame_out).zip(px.par_chunks(c * h * w)).for_each(|(out, frame)| {
            // Whole rows at a time (vectorised), then copied into the patches in runs of pw.
            let (mut cur, mut next) = (vec![0f32; w], vec![0f32; w]);
            let (mut dx, mut dy) = (vec![0f32; w], vec![0f32; w]);
            let put = |out: &mut [f32], y: usize, offset: usize, row: &[f32]| {
                for gx in 0..g {
                    let at = ((y / ph) * g + gx) * width + offset + (y % ph) * pw;
                    out[at..at + pw].copy_from_slice(&row[gx * pw..(gx + 1) * pw]);
                }
            };
            for ci in 0..c {
                let plane = &frame[ci * h * w..(ci + 1) * h * w];
                for (o, v) in cur.iter_mut().zip(&plane[..w]) {
                    *o = centred(*v);
                }
                for y in 0..h {
                    if !self.gradients {
                        put(out, y, ci * ph * pw, &cur);
                    } else {
                        for xx in 0..w - 1 {
                            dx[xx] = cur[xx + 1] - cur[xx];
                        }
                        dx[w - 1] = 0.0;
                        put(out, y, ci * ph * pw, &dx);
                    }
                    if y + 1 < h {
                        for (o, v) in next.iter_mut().zip(&plane[(y + 1) * w..(y + 2) * w]) {
                            *o = centred(*v);
                        }
                    }
                    if self.gradients {
                        for xx in 0..w {
                            dy[xx] = if y + 1 < h { next[xx] - cur[xx] } else { 0.0 };
                        }
                        put(out, y, (c + ci) * ph * pw, &dy);
                    }
                    std::mem::swap(&mut cur, &mut next);
                }
            }
        });
        Ok((candle_core::CpuStorage::F32(out), candle_core::Shape::from((b, g * g, width))))
    }
}

impl FrameFeatures for TinyFeatures {
    fn features(&self, x: &Tensor) -> Result<Tensor> {
        let (pixels, grads) = self.inputs(x)?;
        let sem = self.semantic.forward(&pixels)?;
        let st = self.structural.forward(&grads)?;
        Tensor::cat(&[sem, st], D::Minus1)
    }
    fn dim(&self) -> usize {
        self.dim
    }
}

/// The tiny pre-norm transformer.
#[derive(Debug, Clone)]
struct TinyBackbone {
    blocks: Vec<Block>,
    final_ln: LayerNorm,
}

impl Backbone for TinyBackbone {
    fn readout(&self, mut x: Tensor, bias: &Tensor, last_only: bool) -> Result<Tensor> {
        let last = self.blocks.len().saturating_sub(1);
        for (i, blk) in self.blocks.iter().enumerate() {
            x = blk.forward(&x, bias, last_only && i == last)?;
        }
        let n = x.dim(1)?;
        self.final_ln.forward(&x.narrow(1, n - 1, 1)?.squeeze(1)?)
    }
}

/// The VLA policy: encoders, projector, token layout, backbone and action head. The tiny
/// and the paper configurations differ only in the encoders and the backbone.
#[derive(Debug, Clone)]
pub struct VlaPolicy {
    cfg: PolicyConfig,
    features: std::sync::Arc<dyn FrameFeatures>,
    proj_fc1: Linear,
    proj_fc2: Linear,
    proj_ln: LayerNorm,
    /// [grid^2, d]: where a patch is in the frame.
    position: Tensor,
    /// [4, d]: goal, current, history, readout.
    token_type: Tensor,
    /// [4, d]: which quadrant a pooled history token is.
    quadrant: Tensor,
    readout: Tensor,
    backbone: std::sync::Arc<dyn Backbone>,
    head: ActionHead,
    stop: Option<StopMlp>,
    correlation: Option<GoalCorrelation>,
    fusion: Option<FusionEncoder>,
}

/// The attention bias of a padding key: `exp` of it underflows to exactly 0.
pub const MASKED: f32 = -1.0e9;

const GOAL: usize = 0;
const CURRENT: usize = 1;
const HISTORY: usize = 2;
const READOUT: usize = 3;

impl VlaPolicy {
    pub fn new(cfg: &PolicyConfig, vb: VarBuilder<'_>) -> Result<Self> {
        if !cfg.image_height.is_multiple_of(cfg.grid)
            || !cfg.image_width.is_multiple_of(cfg.grid)
            || !cfg.grid.is_multiple_of(2)
            || !cfg.d_model.is_multiple_of(cfg.heads)
        {
            candle_core::bail!(
                "policy config: image {}x{} must divide into a {} grid (even, for the 2x2 history pooling) and d_model {} into {} heads",
                cfg.image_width,
                cfg.image_height,
                cfg.grid,
                cfg.d_model,
                cfg.heads
            );
        }
        check_stop_threshold(cfg.stop_threshold)?;
        let patch = 3 * cfg.patch_h() * cfg.patch_w();
        let features = TinyFeatures {
            semantic: PatchEncoder::new(patch, cfg.semantic_dim, vb.pp("semantic"))?,
            // Horizontal and vertical gradients of the 3 channels.
            structural: PatchEncoder::new(2 * patch, cfg.structural_dim, vb.pp("structural"))?,
            grid: cfg.grid,
            patch_h: cfg.patch_h(),
            patch_w: cfg.patch_w(),
            dim: cfg.semantic_dim + cfg.structural_dim,
        };
        let backbone = TinyBackbone {
            blocks: (0..cfg.layers)
                .map(|i| Block::new(cfg, vb.pp(format!("blocks.{i}"))))
                .collect::<Result<_>>()?,
            final_ln: layer_norm(cfg.d_model, 1e-5, vb.pp("final_ln"))?,
        };
        Self::assemble(cfg, std::sync::Arc::new(features), std::sync::Arc::new(backbone), vb)
    }

    /// The parts every configuration shares around its encoders and backbone: projector,
    /// position, token-type, quadrant and readout embeddings, and the action head. `cfg`
    /// gives the token layout, `d_model`, the history window and the head.
    pub fn assemble(
        cfg: &PolicyConfig,
        features: std::sync::Arc<dyn FrameFeatures>,
        backbone: std::sync::Arc<dyn Backbone>,
        vb: VarBuilder<'_>,
    ) -> Result<Self> {
        let d = cfg.d_model;
        let init = candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 };
        Ok(Self {
            proj_fc1: linear(features.dim(), d, vb.pp("projector.fc1"))?,
            proj_fc2: linear(d, d, vb.pp("projector.fc2"))?,
            proj_ln: layer_norm(d, 1e-5, vb.pp("projector.ln"))?,
            position: vb.get_with_hints((cfg.tokens_per_frame(), d), "position", init)?,
            token_type: vb.get_with_hints((4, d), "token_type", init)?,
            quadrant: vb.get_with_hints((4, d), "quadrant", init)?,
            readout: vb.get_with_hints((1, d), "readout", init)?,
            head: ActionHead::new(cfg, vb.pp("head"))?,
            stop: StopMlp::new(cfg, vb.pp("stop"))?,
            correlation: cfg
                .goal_correlation
                .then(|| GoalCorrelation::new(cfg, vb.pp("correlation")))
                .transpose()?,
            fusion: cfg
                .early_fusion
                .then(|| FusionEncoder::new(cfg, vb.pp("fusion")))
                .transpose()?,
            features,
            backbone,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// The device the weights live on (frames must be put there).
    pub fn device(&self) -> &Device {
        self.position.device()
    }

    /// Frames [B, 3, H, W] in [0, 1] to their tokens [B, 64, d] (dual encoders and the
    /// projector; no position or type yet).
    pub fn encode_frames(&self, x: &Tensor) -> Result<Tensor> {
        let z = self.features.features(x)?;
        self.proj_ln.forward(&self.proj_fc2.forward(&gelu(&self.proj_fc1.forward(&z)?)?)?)
    }

    /// GAP of a frame's token grid over its four quadrants: [B, 64, d] -> [B, 4, d].
    pub fn pool_history(&self, tokens: &Tensor) -> Result<Tensor> {
        let (b, _, d) = tokens.dims3()?;
        let g = self.cfg.grid;
        let half = g / 2;
        let t = tokens.reshape((b, 2, half, 2, half, d))?;
        t.mean(4)?.mean(2)?.reshape((b, 4, d))
    }

    fn typed(&self, tokens: &Tensor, kind: usize, with_position: bool) -> Result<Tensor> {
        let mut t = tokens.broadcast_add(&self.token_type.get(kind)?)?;
        if with_position {
            t = t.broadcast_add(&self.position)?;
        }
        Ok(t)
    }

    /// The history attention bias of a frame `age` steps old: `exp(-lambda age)`.
    pub fn decay(&self, age: usize) -> f32 {
        (-self.cfg.decay_lambda * age as f32).exp()
    }

    /// The attention bias per key for `history_ages` (steps old, one per history frame).
    pub fn key_bias(&self, history_ages: &[usize], device: &Device) -> Result<Tensor> {
        let n_frame = self.cfg.tokens_per_frame();
        let mut bias = vec![1.0f32; 2 * n_frame];
        for age in history_ages {
            bias.extend([self.decay(*age); 4]);
        }
        bias.push(1.0);
        Tensor::from_vec(bias, 2 * n_frame + 4 * history_ages.len() + 1, device)
    }

    /// The early-fusion vector [B, d] of goal and current frames [B, 3, H, W] in [0, 1], for
    /// a policy with `early_fusion` (none otherwise): what [`Self::forward_tokens`] and
    /// [`Self::forward_batch`] then take as `fused`.
    pub fn fuse(&self, goal: &Tensor, current: &Tensor) -> Result<Option<Tensor>> {
        self.fusion.as_ref().map(|f| f.forward(goal, current)).transpose()
    }

    /// The backbone and head over encoded tokens. `goal`, `current` [B, 64, d]; `history`
    /// [B, 4 * n, d] pooled tokens with `history_ages` (n of them, steps old); `fused` from
    /// [`Self::fuse`], required when the policy has `early_fusion`.
    pub fn forward_tokens(
        &self,
        goal: &Tensor,
        current: &Tensor,
        history: Option<&Tensor>,
        history_ages: &[usize],
        fused: Option<&Tensor>,
    ) -> Result<PolicyOutput> {
        let history = history.filter(|_| !history_ages.is_empty());
        let bias = self.key_bias(history_ages, goal.device())?;
        self.forward_sequence(goal, current, history, &bias, fused)
    }

    /// The training path: a batch whose samples have different history lengths. `history` is
    /// [B, 4 * n, d], padded at the front; `history_bias` [B, 4 * n] holds `exp(-lambda age)`
    /// for a real key and [`MASKED`] for padding, which the softmax then gives exactly zero
    /// weight, so a padded sample computes what [`Self::forward_tokens`] does without the pad.
    pub fn forward_batch(
        &self,
        goal: &Tensor,
        current: &Tensor,
        history: Option<(&Tensor, &Tensor)>,
        fused: Option<&Tensor>,
    ) -> Result<PolicyOutput> {
        let b = goal.dim(0)?;
        let frame_keys =
            Tensor::ones((b, 2 * self.cfg.tokens_per_frame()), DType::F32, goal.device())?;
        let readout_key = Tensor::ones((b, 1), DType::F32, goal.device())?;
        let (tokens, bias) = match history {
            Some((h, hb)) => (Some(h), Tensor::cat(&[&frame_keys, hb, &readout_key], 1)?),
            None => (None, Tensor::cat(&[&frame_keys, &readout_key], 1)?),
        };
        self.forward_sequence(goal, current, tokens, &bias, fused)
    }

    fn forward_sequence(
        &self,
        goal: &Tensor,
        current: &Tensor,
        history: Option<&Tensor>,
        bias: &Tensor,
        fused: Option<&Tensor>,
    ) -> Result<PolicyOutput> {
        let b = goal.dim(0)?;
        let mut parts = vec![self.typed(goal, GOAL, true)?, self.typed(current, CURRENT, true)?];
        if let Some(h) = history {
            let quad = self.quadrant.repeat((h.dim(1)? / 4, 1))?;
            parts.push(self.typed(h, HISTORY, false)?.broadcast_add(&quad)?);
        }
        let readout = self.readout.broadcast_add(&self.token_type.get(READOUT)?)?;
        let mut readout = readout.unsqueeze(0)?.repeat((b, 1, 1))?;
        if let Some(corr) = &self.correlation {
            readout = (readout + corr.forward(goal, current)?.unsqueeze(1)?)?;
        }
        match (&self.fusion, fused) {
            (Some(_), Some(f)) => readout = readout.broadcast_add(&f.unsqueeze(1)?)?,
            (Some(_), None) => candle_core::bail!(
                "this policy has early_fusion and needs its goal and current frames: pass \
                 `fused` from `VlaPolicy::fuse` (a caller with encoded tokens only cannot run it)"
            ),
            (None, _) => {}
        }
        parts.push(readout);
        let x = Tensor::cat(&parts, 1)?;
        let r = self.readout_output(x, bias, true)?;
        let pooled = self
            .head
            .skip
            .is_some()
            .then(|| self.pool_history(current)?.reshape((b, 4 * self.cfg.d_model)))
            .transpose()?;
        let out = self.head.forward(&r, pooled.as_ref(), fused)?;
        let k = self.cfg.waypoints;
        let stop_logit = match &self.stop {
            Some(stop) => stop.forward(&r, fused)?,
            None => out.narrow(1, 3 * k, 1)?.squeeze(1)?,
        };
        Ok(PolicyOutput {
            waypoints: out.narrow(1, 0, 3 * k)?.tanh()?.reshape((b, k, 3))?,
            stop_logit,
            state: r,
        })
    }

    /// The backbone over the sequence `x`, returning the readout token's final state. With
    /// `last_only` the final block computes that token alone (the fast path); without it,
    /// every token, as a plain transformer would.
    fn readout_output(&self, x: Tensor, bias: &Tensor, last_only: bool) -> Result<Tensor> {
        self.backbone.readout(x, bias, last_only)
    }

    /// The whole forward from images: goal [B,3,H,W], current [B,3,H,W], history frames
    /// [B, n, 3, H, W] (oldest first, the last one step before the current frame).
    pub fn forward_images(
        &self,
        goal: &Tensor,
        current: &Tensor,
        history: Option<&Tensor>,
    ) -> Result<PolicyOutput> {
        let g = self.encode_frames(goal)?;
        let c = self.encode_frames(current)?;
        let fused = self.fuse(goal, current)?;
        let Some(h) = history else {
            return self.forward_tokens(&g, &c, None, &[], fused.as_ref());
        };
        let (b, n, ch, hh, ww) = h.dims5()?;
        let pooled =
            self.pool_history(&self.encode_frames(&h.reshape((b * n, ch, hh, ww))?)?)?;
        let pooled = pooled.reshape((b, n * 4, self.cfg.d_model))?;
        let ages: Vec<usize> = (1..=n).rev().collect();
        self.forward_tokens(&g, &c, Some(&pooled), &ages, fused.as_ref())
    }
}

/// A policy with seeded random weights (tests, benchmarks, and the start of pretraining),
/// with the `VarMap` that holds them.
pub fn random_policy(
    cfg: &PolicyConfig,
    seed: u64,
    device: &Device,
) -> std::result::Result<(candle_nn::VarMap, VlaPolicy), crate::ModelError> {
    let vm = candle_nn::VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, device);
    let p = VlaPolicy::new(cfg, vb)?;
    crate::tiny::randomise(&vm, seed, &[])?;
    Ok((vm, p))
}

/// The policy of `cfg` over plain copies of `vm`'s weights, as a checkpoint loaded from disk
/// runs: its steps record no backward graph (a variable's would, and the patch inputs would
/// take their differentiable path).
pub fn frozen_policy(
    cfg: &PolicyConfig,
    vm: &candle_nn::VarMap,
    device: &Device,
) -> std::result::Result<VlaPolicy, crate::ModelError> {
    let data = vm.data().lock().map_err(|_| crate::ModelError::Invalid {
        path: "varmap".into(),
        reason: "poisoned lock".into(),
    })?;
    let weights: std::collections::HashMap<String, Tensor> =
        data.iter().map(|(k, v)| (k.clone(), v.as_tensor().detach())).collect();
    Ok(VlaPolicy::new(cfg, VarBuilder::from_tensors(weights, DType::F32, device))?)
}

/// The shipped pretrained tiny policy (`alldaynav pretrain --ship`).
pub const SHIPPED_POLICY_DIR: &str = "data_samples/models/policy-tiny";

/// Loads a policy folder: `config.json` (a [`PolicyConfig`]) and `model.safetensors`.
pub fn load_policy_dir(
    dir: &std::path::Path,
    device: &Device,
) -> std::result::Result<VlaPolicy, crate::ModelError> {
    let folder = crate::HfFolder::open(
        dir,
        "pretrain one with `alldaynav pretrain --ship DIR` (the repository ships one in \
         data_samples/models/policy-tiny)",
    )?;
    let cfg: PolicyConfig = folder.config()?;
    load_policy_weights(&cfg, &dir.join("model.safetensors"), device)
}

/// Builds a policy of `cfg` from a safetensors file of its weights.
pub fn load_policy_weights(
    cfg: &PolicyConfig,
    weights: &std::path::Path,
    device: &Device,
) -> std::result::Result<VlaPolicy, crate::ModelError> {
    if !weights.is_file() {
        return Err(crate::ModelError::Missing {
            path: weights.display().to_string(),
            what: "the policy weights".into(),
            fix: "check the checkpoint path (checkpoints table) or pretrain with `alldaynav pretrain`".into(),
        });
    }
    // Read, not memory-mapped (the workspace denies unsafe code).
    let tensors = candle_core::safetensors::load(weights, device)?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    VlaPolicy::new(cfg, vb).map_err(|e| crate::ModelError::Invalid {
        path: weights.display().to_string(),
        reason: format!("weights do not match the policy config: {e}"),
    })
}

/// An RGB image as a [1, 3, H, W] tensor in [0, 1], resized to the policy's input size.
pub fn image_tensor(img: &image::RgbImage, cfg: &PolicyConfig, device: &Device) -> Result<Tensor> {
    let img =
        if img.width() as usize != cfg.image_width || img.height() as usize != cfg.image_height {
            image::imageops::resize(
                img,
                cfg.image_width as u32,
                cfg.image_height as u32,
                image::imageops::FilterType::Triangle,
            )
        } else {
            img.clone()
        };
    let data: Vec<f32> = img.as_raw().iter().map(|v| *v as f32 / 255.0).collect();
    Tensor::from_vec(data, (1, cfg.image_height, cfg.image_width, 3), device)?
        .permute((0, 3, 1, 2))?
        .contiguous()
}

/// A stop threshold is a probability strictly between 0 and 1 (at 0 or 1 the policy would
/// stop at every step or never).
pub fn check_stop_threshold(t: f32) -> Result<()> {
    if !(t > 0.0 && t < 1.0) {
        candle_core::bail!(
            "policy config: stop_threshold {t} is a stop probability: give a value between 0 \
             and 1 (0.5 stops on a positive stop logit)"
        );
    }
    Ok(())
}

/// One episode of control with caches: the goal encoded once, each seen frame pooled once.
pub struct PolicySession<'a> {
    policy: &'a VlaPolicy,
    /// The step stops when the stop logit is above this: `ln(t / (1 - t))` of the stop
    /// threshold `t`, exactly 0 at 0.5.
    stop_logit_above: f32,
    goal: Tensor,
    /// The goal image itself, for an `early_fusion` policy.
    goal_frame: Option<Tensor>,
    /// Pooled tokens [1, 4, d] of past frames, oldest first, at most the window.
    history: std::collections::VecDeque<Tensor>,
}

/// One control step's decision.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyDecision {
    pub waypoints: Vec<[f32; 3]>,
    pub stop: bool,
    pub stop_probability: f32,
}

impl<'a> PolicySession<'a> {
    pub fn new(policy: &'a VlaPolicy, goal: &Tensor) -> Result<Self> {
        Ok(Self {
            policy,
            stop_logit_above: logit_of(policy.cfg.stop_threshold),
            goal: policy.encode_frames(goal)?,
            goal_frame: policy.fusion.is_some().then(|| goal.clone()),
            history: Default::default(),
        })
    }

    /// Stops above stop probability `threshold` instead of the config's `stop_threshold`.
    pub fn with_stop_threshold(mut self, threshold: f32) -> Result<Self> {
        check_stop_threshold(threshold)?;
        self.stop_logit_above = logit_of(threshold);
        Ok(self)
    }

    /// History frames the next step attends to.
    pub fn history_len(&self) -> usize {
        self.history.len()
    }

    /// Decides for the current frame [1, 3, H, W], then files it into the history.
    pub fn step(&mut self, frame: &Tensor) -> Result<PolicyDecision> {
        let p = self.policy;
        let current = p.encode_frames(frame)?;
        let n = self.history.len();
        let hist = if n == 0 {
            None
        } else {
            Some(Tensor::cat(&self.history.iter().collect::<Vec<_>>(), 1)?)
        };
        let ages: Vec<usize> = (1..=n).rev().collect();
        let fused = match &self.goal_frame {
            Some(g) => p.fuse(g, frame)?,
            None => None,
        };
        let out = p.forward_tokens(&self.goal, &current, hist.as_ref(), &ages, fused.as_ref())?;
        self.history.push_back(p.pool_history(&current)?);
        while self.history.len() > p.cfg.history_window {
            self.history.pop_front();
        }
        let w: Vec<Vec<f32>> = out.waypoints.squeeze(0)?.to_dtype(DType::F32)?.to_vec2()?;
        let logit = out.stop_logit.squeeze(0)?.to_dtype(DType::F32)?.to_scalar::<f32>()?;
        Ok(PolicyDecision {
            waypoints: w.into_iter().map(|r| [r[0], r[1], r[2]]).collect(),
            stop: logit > self.stop_logit_above,
            stop_probability: 1.0 / (1.0 + (-logit).exp()),
        })
    }
}

/// The logit of probability `p`; 0.5 gives exactly 0.
fn logit_of(p: f32) -> f32 {
    (p / (1.0 - p)).ln()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_nn::VarMap;

    fn policy(seed: u64) -> (VarMap, VlaPolicy) {
        random_policy(&PolicyConfig::default(), seed, &Device::Cpu).unwrap()
    }

    fn frame(k: u32) -> Tensor {
        let img = image::RgbImage::from_fn(128, 96, |x, y| {
            image::Rgb([
                ((x * 2 + k * 13) % 256) as u8,
                ((y * 3 + k * 7) % 256) as u8,
                ((x + y + k) % 256) as u8,
            ])
        });
        image_tensor(&img, &PolicyConfig::default(), &Device::Cpu).unwrap()
    }

    /// Largest absolute difference of two tensors (also the paper policy's tests).
    pub(crate) fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// Goal, current and history frames (two frames old) of a batch of two samples.
    fn two_samples() -> (Tensor, Tensor, Tensor) {
        let goal = Tensor::cat(&[frame(0), frame(1)], 0).unwrap();
        let cur = Tensor::cat(&[frame(2), frame(3)], 0).unwrap();
        let one = Tensor::cat(&[frame(4), frame(5)], 0).unwrap();
        (goal, cur, Tensor::stack(&[one.clone(), one], 0).unwrap())
    }

    /// Every parameter of the policy learns: a loss on the waypoints and the stop reaches each
    /// one with a non-zero gradient. (With candle-nn's fused LayerNorm and softmax, which
    /// record no backward op, only the action head's did; `trainable`.)
    #[test]
    fn every_parameter_gets_a_gradient() {
        let (vm, p) = policy(3);
        let (goal, cur, hist) = two_samples();
        let out = p.forward_images(&goal, &cur, Some(&hist)).unwrap();
        let target = Tensor::full(0.3f32, (2, 8, 3), &Device::Cpu).unwrap();
        let loss = ((&out.waypoints - &target).unwrap().sqr().unwrap().sum_all().unwrap()
            + out.stop_logit.sum_all().unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        let data = vm.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        assert!(names.len() > 30, "{} parameters", names.len());
        for name in names {
            let g = grads.get(data[name].as_tensor());
            let norm = g.map(|g| g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap());
            assert!(norm.is_some_and(|n| n > 0.0 && n.is_finite()), "{name}: gradient {norm:?}");
        }
    }

    /// The shift profile peaks at the shift that maps the current tokens onto the goal's, and
    /// a token's best match is highest where its content is in the goal.
    #[test]
    fn goal_correlation_finds_the_shift() {
        let (vm, p) = policy(5);
        let _ = vm;
        let corr = p.correlation.as_ref().expect("on in the default config");
        let g = p.config().grid;
        let d = p.config().d_model;
        let goal = Tensor::randn(0f32, 1.0, (1, g * g, d), &Device::Cpu).unwrap();
        let fill = Tensor::randn(0f32, 1.0, (1, g * g, d), &Device::Cpu).unwrap();
        // The current view shows the goal's content 2 columns to the left and 1 row up:
        // current (r, c) = goal (r + 1, c + 2) where that exists, fresh tokens elsewhere.
        let mut rows = Vec::new();
        for i in 0..g * g {
            let (r, c) = (i / g, i % g);
            let src = if r + 1 < g && c + 2 < g {
                goal.get(0).unwrap().get((r + 1) * g + c + 2)
            } else {
                fill.get(0).unwrap().get(i)
            };
            rows.push(src.unwrap());
        }
        let current = Tensor::stack(&rows, 0).unwrap().unsqueeze(0).unwrap();
        let z: Vec<f32> =
            corr.features(&goal, &current).unwrap().squeeze(0).unwrap().to_vec1().unwrap();
        let span = 2 * g - 1;
        assert_eq!(z.len(), span * span + g * g);
        let (peak, _) =
            z[..span * span].iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
        assert_eq!((peak / span, peak % span), (g, g + 1), "shift (+1 row, +2 columns)");
        assert!(
            z[g * span + g + 1] > 0.5,
            "mean similarity at the true shift {}",
            z[g * span + g + 1]
        );
        // Best match: ~1 (the temperature's soft maximum) for copied tokens, lower for fresh.
        let best = &z[span * span..];
        let (copied, fresh): (Vec<_>, Vec<_>) =
            (0..g * g).partition(|i| i / g + 1 < g && i % g + 2 < g);
        let lo = copied.iter().map(|&i| best[i]).fold(f32::INFINITY, f32::min);
        let hi = fresh.iter().map(|&i| best[i]).fold(f32::NEG_INFINITY, f32::max);
        assert!(lo > hi, "copied tokens' best match {lo} above fresh tokens' {hi}");
    }

    /// `head_reads_current` is off unless a config names it; on, the head's skip layer reads
    /// the pooled current frame: it gets a gradient, and the waypoints change with the
    /// current frame through it (the readout state held fixed by zeroing the head's input
    /// from it).
    #[test]
    fn head_reads_current_only_when_named() {
        assert!(!PolicyConfig::default().head_reads_current);
        let mut v = serde_json::to_value(PolicyConfig::default()).unwrap();
        v.as_object_mut().unwrap().remove("head_reads_current");
        let cfg: PolicyConfig = serde_json::from_value(v).unwrap();
        assert!(!cfg.head_reads_current);
        let cfg = PolicyConfig { head_reads_current: true, ..PolicyConfig::default() };
        let (vm, p) = random_policy(&cfg, 4, &Device::Cpu).unwrap();
        let skip = vm.data().lock().unwrap()["head.skip.weight"].clone();
        assert_eq!(skip.dims(), &[cfg.head_hidden, 4 * cfg.d_model]);
        let (goal, cur, hist) = two_samples();
        let out = p.forward_images(&goal, &cur, Some(&hist)).unwrap();
        let grads = (out.waypoints.sum_all().unwrap() + out.stop_logit.sum_all().unwrap())
            .unwrap()
            .backward()
            .unwrap();
        let g = grads.get(skip.as_tensor()).unwrap();
        assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        // Through the skip alone: the same readout state, a different current frame.
        let r = Tensor::zeros((1, cfg.d_model), DType::F32, &Device::Cpu).unwrap();
        let pooled = |i: usize| {
            let enc = p.encode_frames(&cur.get(i).unwrap().unsqueeze(0).unwrap()).unwrap();
            p.pool_history(&enc).unwrap().reshape((1, 4 * cfg.d_model)).unwrap()
        };
        let (a, b) = (
            p.head.forward(&r, Some(&pooled(0)), None).unwrap(),
            p.head.forward(&r, Some(&pooled(1)), None).unwrap(),
        );
        let diff = (a - b).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff > 1e-4, "head output moved by {diff}");
    }

    /// The fusion input in one pass equals the tensor ops it replaces (stack, 2x2 average,
    /// centre, channels last).
    #[test]
    fn fusion_input_in_one_pass_equals_the_tensor_ops() {
        let dev = Device::Cpu;
        let (c, g) = (
            Tensor::rand(0f32, 1.0, (2, 3, 6, 10), &dev).unwrap(),
            Tensor::rand(0f32, 1.0, (2, 3, 6, 10), &dev).unwrap(),
        );
        let fast = stacked_half_resolution(&c, &g).unwrap();
        let ops = (Tensor::cat(&[&c, &g], 1).unwrap().avg_pool2d(2).unwrap() - 0.5)
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap();
        assert_eq!(fast.dims(), &[2, 3, 5, 6]);
        let d: f32 = (fast - ops).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        assert!(d < 1e-6, "{d}");
    }

    /// `early_fusion` is off unless named (a config without the field reads as off). On: the
    /// fusion CNN's kernels get a gradient, the output moves with the goal frame through it
    /// alone (same goal tokens), a cached session computes what the full forward does, and a
    /// forward without the fused vector is refused by name.
    #[test]
    fn early_fusion_only_when_named() {
        assert!(!PolicyConfig::default().early_fusion);
        let mut v = serde_json::to_value(PolicyConfig::default()).unwrap();
        v.as_object_mut().unwrap().remove("early_fusion");
        assert!(!serde_json::from_value::<PolicyConfig>(v).unwrap().early_fusion);
        let cfg = PolicyConfig { early_fusion: true, ..PolicyConfig::default() };
        let (vm, p) = random_policy(&cfg, 8, &Device::Cpu).unwrap();
        let kernel = vm.data().lock().unwrap()["fusion.conv.0.weight"].clone();
        assert_eq!(kernel.dims(), &[FUSION_CHANNELS[0], 6 * 9]);
        let (goal, cur, hist) = two_samples();
        let out = p.forward_images(&goal, &cur, Some(&hist)).unwrap();
        let grads = out.waypoints.sum_all().unwrap().backward().unwrap();
        let g = grads.get(kernel.as_tensor()).unwrap();
        assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        // The goal tokens held, the fused vector from another goal frame.
        let (gt, ct) = (p.encode_frames(&goal).unwrap(), p.encode_frames(&cur).unwrap());
        let swapped = Tensor::cat(&[goal.get(1).unwrap(), goal.get(0).unwrap()], 0)
            .unwrap()
            .reshape(goal.dims())
            .unwrap();
        let a = p.fuse(&goal, &cur).unwrap().unwrap();
        let b = p.fuse(&swapped, &cur).unwrap().unwrap();
        let (oa, ob) = (
            p.forward_tokens(&gt, &ct, None, &[], Some(&a)).unwrap(),
            p.forward_tokens(&gt, &ct, None, &[], Some(&b)).unwrap(),
        );
        assert!(max_diff(&oa.waypoints, &ob.waypoints) > 1e-5);
        let err = p.forward_tokens(&gt, &ct, None, &[], None).unwrap_err().to_string();
        assert!(err.contains("early_fusion"), "{err}");
        // The strided convolutions' gradients match finite differences (float64 copies).
        let f64_policy = {
            let data = vm.data().lock().unwrap();
            let w: std::collections::HashMap<String, Tensor> = data
                .iter()
                .map(|(k, v)| (k.clone(), v.as_tensor().to_dtype(DType::F64).unwrap()))
                .collect();
            w
        };
        let fusion_at = |w: &std::collections::HashMap<String, Tensor>| {
            FusionEncoder::new(
                &cfg,
                VarBuilder::from_tensors(w.clone(), DType::F64, &Device::Cpu).pp("fusion"),
            )
            .unwrap()
        };
        let (g64, c64) = (goal.to_dtype(DType::F64).unwrap(), cur.to_dtype(DType::F64).unwrap());
        let probe = Tensor::randn(0f64, 1.0, (2, cfg.d_model), &Device::Cpu).unwrap();
        let objective = |w: &std::collections::HashMap<String, Tensor>| {
            let f = fusion_at(w).forward(&g64, &c64).unwrap();
            (f * &probe).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        for name in ["fusion.conv.0.weight", "fusion.conv.2.weight", "fusion.conv.3.weight"] {
            let var = candle_core::Var::from_tensor(&f64_policy[name]).unwrap();
            let mut w = f64_policy.clone();
            w.insert(name.into(), var.as_tensor().clone());
            let f = fusion_at(&w).forward(&g64, &c64).unwrap();
            let grads = (f * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let analytic: Vec<f64> =
                grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let base: Vec<f64> = f64_policy[name].flatten_all().unwrap().to_vec1().unwrap();
            for i in [0, 7, base.len() / 2, base.len() - 1] {
                let at = |d: f64| {
                    let mut v = base.clone();
                    v[i] += d;
                    let mut w = f64_policy.clone();
                    w.insert(
                        name.into(),
                        Tensor::from_vec(v, f64_policy[name].dims(), &Device::Cpu).unwrap(),
                    );
                    objective(&w)
                };
                let numeric = (at(1e-5) - at(-1e-5)) / 2e-5;
                let tol = 1e-4 * (1.0 + numeric.abs());
                assert!(
                    (numeric - analytic[i]).abs() < tol,
                    "{name}[{i}]: {numeric} vs {}",
                    analytic[i]
                );
            }
        }
        // Sessions fuse each step's frame with the goal image.
        session_matches_full_forward(&p, 3);
    }

    /// The frozen copy computes what the trainable policy does, without tracking gradients.
    #[test]
    fn frozen_policy_matches_its_variables() {
        let (vm, p) = policy(6);
        let frozen = frozen_policy(p.config(), &vm, &Device::Cpu).unwrap();
        let (goal, cur, hist) = two_samples();
        let a = p.forward_images(&goal, &cur, Some(&hist)).unwrap();
        let b = frozen.forward_images(&goal, &cur, Some(&hist)).unwrap();
        assert!(a.waypoints.track_op() && !b.waypoints.track_op());
        assert!(max_diff(&a.waypoints, &b.waypoints) < 1e-5);
        assert!(max_diff(&a.stop_logit, &b.stop_logit) < 1e-5);
    }

    /// A config that does not name `goal_correlation` (one written before it) reads as off,
    /// so the checkpoints of that time load; the default has it on.
    #[test]
    fn goal_correlation_absent_reads_as_off() {
        let mut v = serde_json::to_value(PolicyConfig::default()).unwrap();
        assert_eq!(v["goal_correlation"], serde_json::json!(true));
        v.as_object_mut().unwrap().remove("goal_correlation");
        let old: PolicyConfig = serde_json::from_value(v).unwrap();
        assert!(!old.goal_correlation);
        let (_, p) = random_policy(&old, 1, &Device::Cpu).unwrap();
        assert!(p.correlation.is_none());
    }

    /// The backward of the whole policy is the derivative of its forward: for each kind of
    /// parameter, the gradient's dot product with a random direction equals the central
    /// finite difference of the loss along it (the fused and BLAS ops are each checked
    /// against candle in `trainable`; this checks how they are wired together).
    #[test]
    fn gradients_match_finite_differences() {
        let (vm, p) = policy(4);
        let (goal, cur, hist) = two_samples();
        let target: Vec<f32> = (0..48).map(|i| ((i * 37 + 13) % 97) as f32 / 97.0 - 0.5).collect();
        let target = Tensor::from_vec(target, (2, 8, 3), &Device::Cpu).unwrap();
        let loss = || {
            let out = p.forward_images(&goal, &cur, Some(&hist)).unwrap();
            ((&out.waypoints - &target).unwrap().sqr().unwrap().sum_all().unwrap()
                + out.stop_logit.sum_all().unwrap())
            .unwrap()
        };
        let grads = loss().backward().unwrap();
        let data = vm.data().lock().unwrap().clone();
        for name in [
            "position",
            "token_type",
            "readout",
            "semantic.fc1.weight",
            "structural.fc2.weight",
            "projector.fc1.weight",
            "projector.ln.weight",
            "blocks.0.attn.qkv.weight",
            // The query rows alone: near-uniform attention at initialisation makes their
            // share of the whole matrix's derivative small, so a broken path through the
            // attention logits would hide in it.
            "blocks.0.attn.qkv.weight:q",
            "blocks.1.attn.qkv.weight:q",
            "blocks.0.attn.out.weight",
            "blocks.1.attn.qkv.weight",
            "blocks.1.mlp.fc1.weight",
            "final_ln.bias",
            "head.layers.0.weight",
            "correlation.fc1.weight",
            "correlation.fc2.bias",
        ] {
            let (key, queries_only) =
                name.split_once(':').map_or((name, false), |(k, _)| (k, true));
            let var = &data[key];
            let w0 = var.as_tensor().copy().unwrap();
            // A fixed direction, like the target: with candle's unseeded `rand`/`randn_like`
            // the test drew new ones each run, and now and then a derivative small enough for
            // the f32 loss's rounding to move the difference quotient by 7% (seen once in CI).
            // Fixed, every derivative here is within 1% of its difference quotient.
            let n = w0.elem_count();
            let values: Vec<f32> =
                (0..n).map(|i| ((i * 7919 + 13) % 211) as f32 / 105.0 - 1.0).collect();
            let mut dir = Tensor::from_vec(values, w0.shape(), &Device::Cpu).unwrap();
            if queries_only {
                let d = p.config().d_model;
                let q = dir.narrow(0, 0, d).unwrap();
                dir = Tensor::cat(
                    &[q, Tensor::zeros((2 * d, d), DType::F32, &Device::Cpu).unwrap()],
                    0,
                )
                .unwrap();
            }
            let analytic = (grads.get(var.as_tensor()).unwrap() * &dir)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            let eps = 1e-3;
            let at = |s: f64| {
                var.set(&(&w0 + (&dir * s).unwrap()).unwrap()).unwrap();
                loss().to_scalar::<f32>().unwrap() as f64
            };
            let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
            var.set(&w0).unwrap();
            let err = (numeric - analytic as f64).abs() / numeric.abs().max(1e-2);
            assert!(err < 0.05, "{name}: analytic {analytic}, numeric {numeric}");
        }
    }

    /// The one-pass encoder inputs equal the tensor-op ones.
    #[test]
    fn fused_encoder_inputs_equal_the_tensor_ops() {
        let x = Tensor::cat(&[frame(7), frame(8)], 0).unwrap();
        let f = TinyFeatures {
            semantic: PatchEncoder::new(
                576,
                4,
                VarBuilder::zeros(DType::F32, &Device::Cpu).pp("s"),
            )
            .unwrap(),
            structural: PatchEncoder::new(
                1152,
                4,
                VarBuilder::zeros(DType::F32, &Device::Cpu).pp("t"),
            )
            .unwrap(),
            grid: 8,
            patch_h: 12,
            patch_w: 16,
            dim: 8,
        };
        let (a, b) = f.inputs(&x).unwrap();
        // A tensor that tracks an op takes the tensor-op path.
        let v = candle_core::Var::from_tensor(&x).unwrap();
        let (c, d) = f.inputs(&(v.as_tensor() * 1.0).unwrap()).unwrap();
        assert_eq!(a.dims(), &[2, 64, 576]);
        assert_eq!(b.dims(), &[2, 64, 1152]);
        assert!(max_diff(&a, &c) < 1e-6 && max_diff(&b, &d) < 1e-6);
    }

    #[test]
    fn shapes_ranges_and_token_layout() {
        let (_, p) = policy(1);
        let goal = Tensor::cat(&[frame(0), frame(1)], 0).unwrap();
        let cur = Tensor::cat(&[frame(2), frame(3)], 0).unwrap();
        let one = Tensor::cat(&[frame(4), frame(5), frame(6)], 0).unwrap();
        let hist = Tensor::stack(&[one.clone(), one], 0).unwrap();
        assert_eq!(p.encode_frames(&goal).unwrap().dims(), &[2, 64, 64]);
        assert_eq!(p.pool_history(&p.encode_frames(&goal).unwrap()).unwrap().dims(), &[2, 4, 64]);
        let out = p.forward_images(&goal, &cur, Some(&hist)).unwrap();
        assert_eq!(out.waypoints.dims(), &[2, 8, 3]);
        assert_eq!(out.stop_logit.dims(), &[2]);
        let w: Vec<f32> = out.waypoints.flatten_all().unwrap().to_vec1().unwrap();
        assert!(w.iter().all(|v| v.abs() <= 1.0 && v.is_finite()));
        // 64 goal + 64 current + 4 per history frame + 1 readout, with the decay bias.
        let bias: Vec<f32> = p.key_bias(&[3, 2, 1], &Device::Cpu).unwrap().to_vec1().unwrap();
        assert_eq!(bias.len(), 64 + 64 + 12 + 1);
        assert_eq!(bias[0], 1.0);
        assert!(
            bias[128] < bias[132] && bias[132] < bias[136] && bias[136] < 1.0,
            "older frames weigh less"
        );
        assert!((bias[136] - (-0.05f32).exp()).abs() < 1e-6);
    }

    /// Steps a session with goal `frame(9)` over frames 0..n, then decides for frame n, and
    /// checks that decision against the full forward over the same frames. Returns the
    /// session, the full output and the history it had.
    fn session_matches_full_forward(
        p: &VlaPolicy,
        n: u32,
    ) -> (PolicySession<'_>, PolicyOutput, Tensor) {
        let goal = frame(9);
        let mut s = PolicySession::new(p, &goal).unwrap();
        for k in 0..n {
            s.step(&frame(k)).unwrap();
        }
        let cached = s.step(&frame(n)).unwrap();
        let hist =
            Tensor::cat(&(0..n).map(frame).collect::<Vec<_>>(), 0).unwrap().unsqueeze(0).unwrap();
        let full = p.forward_images(&goal, &frame(n), Some(&hist)).unwrap();
        let w: Vec<Vec<f32>> = full.waypoints.squeeze(0).unwrap().to_vec2().unwrap();
        for (a, b) in cached.waypoints.iter().zip(&w) {
            for i in 0..3 {
                assert!((a[i] - b[i]).abs() < 1e-5, "cached {a:?} vs full {b:?}");
            }
        }
        (s, full, hist)
    }

    #[test]
    fn cached_steps_equal_a_full_forward() {
        let (_, p) = policy(2);
        let (mut s, full, hist) = session_matches_full_forward(&p, 5);
        let goal = frame(9);
        // The window holds at most 64 frames.
        for k in 0..70 {
            s.step(&frame(k)).unwrap();
        }
        assert_eq!(s.history_len(), 64);
        // Same seed, same policy.
        let (_, q) = policy(2);
        let again = q.forward_images(&goal, &frame(5), Some(&hist)).unwrap();
        assert_eq!(max_diff(&full.waypoints, &again.waypoints), 0.0);
    }

    #[test]
    fn the_readout_only_final_block_is_exact() {
        let (_, p) = policy(4);
        let x = Tensor::randn(0f32, 1.0, (2, 2 * 64 + 8 + 1, 64), &Device::Cpu).unwrap();
        let bias = p.key_bias(&[2, 1], &Device::Cpu).unwrap();
        let fast = p.readout_output(x.clone(), &bias, true).unwrap();
        let full = p.readout_output(x, &bias, false).unwrap();
        assert!(max_diff(&fast, &full) < 1e-5);
    }

    #[test]
    fn padded_batches_equal_unpadded_samples() {
        let (_, p) = policy(5);
        let d = 64;
        let frames: Vec<Tensor> = (0..4).map(|k| p.encode_frames(&frame(k)).unwrap()).collect();
        let pooled: Vec<Tensor> = frames.iter().map(|f| p.pool_history(f).unwrap()).collect();
        // Sample 0 has two history frames, sample 1 none: padded to two.
        let hist0 = Tensor::cat(&[&pooled[0], &pooled[1]], 1).unwrap();
        let one = p.forward_tokens(&frames[3], &frames[2], Some(&hist0), &[2, 1], None).unwrap();
        let none = p.forward_tokens(&frames[3], &frames[1], None, &[], None).unwrap();
        let hist =
            Tensor::cat(&[hist0, Tensor::zeros((1, 8, d), DType::F32, &Device::Cpu).unwrap()], 0)
                .unwrap();
        let mut bias = vec![p.decay(2); 4];
        bias.extend([p.decay(1); 4]);
        bias.extend([MASKED; 8]);
        let bias = Tensor::from_vec(bias, (2, 8), &Device::Cpu).unwrap();
        let goal = Tensor::cat(&[&frames[3], &frames[3]], 0).unwrap();
        let cur = Tensor::cat(&[&frames[2], &frames[1]], 0).unwrap();
        let batch = p.forward_batch(&goal, &cur, Some((&hist, &bias)), None).unwrap();
        let both = Tensor::cat(&[one.waypoints, none.waypoints], 0).unwrap();
        assert!(max_diff(&batch.waypoints, &both) < 1e-5);
        let stops = Tensor::cat(&[one.stop_logit, none.stop_logit], 0).unwrap();
        assert!(max_diff(&batch.stop_logit, &stops) < 1e-5);
    }

    #[test]
    fn stops_exactly_when_the_stop_logit_is_positive() {
        let (vm, p) = policy(3);
        let last = "head.layers.3.bias";
        for (push, want) in [(50.0f32, true), (-50.0, false)] {
            {
                let data = vm.data().lock().unwrap();
                let var = &data[last];
                let mut b: Vec<f32> = var.as_tensor().to_vec1().unwrap();
                *b.last_mut().unwrap() = push;
                var.set(&Tensor::new(b, &Device::Cpu).unwrap()).unwrap();
            }
            let mut s = PolicySession::new(&p, &frame(1)).unwrap();
            let d = s.step(&frame(2)).unwrap();
            assert_eq!(d.stop, want);
            assert_eq!(d.stop, d.stop_probability > 0.5);
        }
    }

    /// `stop_threshold` moves only the decision: a session stops when the stop probability is
    /// above it, a config without it reads as 0.5, and 0, 1 or NaN are refused.
    #[test]
    fn stops_above_the_stop_threshold() {
        let (_vm, p) = policy(3);
        let plain = PolicySession::new(&p, &frame(1)).unwrap().step(&frame(2)).unwrap();
        let prob = plain.stop_probability;
        assert!(prob > 0.01 && prob < 0.99, "a random policy's stop probability {prob}");
        for (threshold, want) in [(prob * 0.9, true), (prob + (1.0 - prob) * 0.1, false)] {
            let mut s =
                PolicySession::new(&p, &frame(1)).unwrap().with_stop_threshold(threshold).unwrap();
            let d = s.step(&frame(2)).unwrap();
            assert_eq!(d.stop, want, "threshold {threshold}, probability {prob}");
            assert_eq!((d.waypoints.clone(), d.stop_probability), (plain.waypoints.clone(), prob));
        }
        for bad in [0.0, 1.0, f32::NAN, -0.1] {
            assert!(PolicySession::new(&p, &frame(1)).unwrap().with_stop_threshold(bad).is_err());
            let cfg = PolicyConfig { stop_threshold: bad, ..PolicyConfig::default() };
            assert!(random_policy(&cfg, 1, &Device::Cpu).is_err(), "stop_threshold {bad}");
        }
        let v = serde_json::json!({ "stop_head": "detached" });
        assert_eq!(serde_json::from_value::<PolicyConfig>(v).unwrap().stop_threshold, 0.5);
    }

    /// A stop MLP of its own: `detached`, the stop logit's gradient reaches the stop MLP and
    /// nothing else, and the waypoints' none of it; `separate`, it also reaches the trunk but
    /// not the action head's layers. Absent from a config, the logit stays on the head.
    #[test]
    fn stop_head_trains_what_it_says() {
        let mut v = serde_json::to_value(PolicyConfig::default()).unwrap();
        v.as_object_mut().unwrap().remove("stop_head");
        assert_eq!(serde_json::from_value::<PolicyConfig>(v).unwrap().stop_head, StopHead::Shared);
        let cfg: PolicyConfig =
            serde_json::from_str(r#"{"stop_head": "detached", "early_fusion": true}"#).unwrap();
        assert_eq!(cfg.stop_head, StopHead::Detached);
        let (goal, cur, hist) = two_samples();
        for (kind, trunk_learns) in [(StopHead::Detached, false), (StopHead::Separate, true)] {
            let cfg = PolicyConfig { stop_head: kind, ..cfg.clone() };
            let (vm, p) = random_policy(&cfg, 4, &Device::Cpu).unwrap();
            let norm_of = |grads: &candle_core::backprop::GradStore, name: &str| {
                let data = vm.data().lock().unwrap();
                grads.get(data[name].as_tensor()).map_or(0.0, |g| {
                    g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()
                })
            };
            let out = p.forward_images(&goal, &cur, Some(&hist)).unwrap();
            let last = format!("head.layers.{}.weight", cfg.head_layers - 1);
            let shape = vm.data().lock().unwrap()[&last].dims().to_vec();
            assert_eq!(shape, [3 * cfg.waypoints, cfg.head_hidden], "{kind:?}");
            let stop = out.stop_logit.sum_all().unwrap().backward().unwrap();
            assert!(norm_of(&stop, "stop.layers.0.weight") > 0.0, "{kind:?}");
            assert_eq!(norm_of(&stop, &last), 0.0, "{kind:?}");
            assert_eq!(norm_of(&stop, "head.layers.0.weight"), 0.0, "{kind:?}");
            for trunk in ["fusion.conv.0.weight", "blocks.0.mlp.fc1.weight", "readout"] {
                assert_eq!(norm_of(&stop, trunk) > 0.0, trunk_learns, "{kind:?} {trunk}");
            }
            let wp = out.waypoints.sum_all().unwrap().backward().unwrap();
            assert_eq!(norm_of(&wp, "stop.layers.0.weight"), 0.0, "{kind:?}");
            // The decision follows the stop MLP's logit.
            {
                let data = vm.data().lock().unwrap();
                let bias = &data["stop.layers.2.bias"];
                bias.set(&Tensor::new(&[50.0f32], &Device::Cpu).unwrap()).unwrap();
            }
            let mut s = PolicySession::new(&p, &frame(1)).unwrap();
            assert!(s.step(&frame(2)).unwrap().stop, "{kind:?}");
        }
    }
}

#[cfg(test)]
mod profile {
    use super::*;

    /// Where the shipped recipe's train step goes (64 samples, no history, early fusion, a
    /// detached stop head): the encoders, the fusion CNN and the backbone with the heads, each
    /// forward and backward. A profiling aid, not a test: `RAYON_NUM_THREADS=1
    /// OMP_WAIT_POLICY=PASSIVE cargo test --profile tuned -p alldaynav-models
    /// profile_train_step -- --ignored --nocapture` (the products run in the BLAS the build
    /// script found, as in the training jobs).
    #[test]
    #[ignore = "a profiling aid that prints timings; run it with --ignored --nocapture"]
    #[allow(clippy::print_stderr)] // a profiling aid prints its figures
    fn profile_train_step() {
        let cfg = PolicyConfig {
            goal_correlation: false,
            early_fusion: true,
            stop_head: StopHead::Detached,
            ..PolicyConfig::default()
        };
        let dev = Device::Cpu;
        let (vm, p) = random_policy(&cfg, 3, &dev).unwrap();
        // Random frames: the timing does not depend on their values.
        let frames = || Tensor::rand(0f32, 1.0, (64, 3, 96, 128), &dev).unwrap();
        let (cur, goal) = (frames(), frames());
        let time = |name: &str, f: &dyn Fn() -> Tensor| {
            let mut best = (f64::MAX, f64::MAX);
            for _ in 0..4 {
                let t0 = std::time::Instant::now();
                let loss = f();
                let t1 = std::time::Instant::now();
                let g = loss.backward().unwrap();
                let t2 = std::time::Instant::now();
                std::hint::black_box(g.get(&vm.all_vars()[0]).is_some());
                drop(g);
                best.0 = best.0.min((t1 - t0).as_secs_f64() * 1e3);
                best.1 = best.1.min((t2 - t1).as_secs_f64() * 1e3);
            }
            eprintln!("{name:<28} forward {:>7.1} ms  backward {:>7.1} ms", best.0, best.1);
        };
        time("encode current + goal", &|| {
            let a = p.encode_frames(&cur).unwrap();
            let b = p.encode_frames(&goal).unwrap();
            (a.sqr().unwrap().sum_all().unwrap() + b.sqr().unwrap().sum_all().unwrap()).unwrap()
        });
        time("fusion CNN", &|| {
            p.fuse(&goal, &cur).unwrap().unwrap().sqr().unwrap().sum_all().unwrap()
        });
        let (ge, ce) =
            (p.encode_frames(&goal).unwrap().detach(), p.encode_frames(&cur).unwrap().detach());
        let fused = p.fuse(&goal, &cur).unwrap().unwrap().detach();
        time("backbone + heads", &|| {
            let out = p.forward_batch(&ge, &ce, None, Some(&fused)).unwrap();
            (out.waypoints.sqr().unwrap().sum_all().unwrap()
                + out.stop_logit.sqr().unwrap().sum_all().unwrap())
            .unwrap()
        });
        time("everything", &|| {
            let (g, c) = (p.encode_frames(&goal).unwrap(), p.encode_frames(&cur).unwrap());
            let f = p.fuse(&goal, &cur).unwrap();
            let out = p.forward_batch(&g, &c, None, f.as_ref()).unwrap();
            (out.waypoints.sqr().unwrap().sum_all().unwrap()
                + out.stop_logit.sqr().unwrap().sum_all().unwrap())
            .unwrap()
        });
    }
}
