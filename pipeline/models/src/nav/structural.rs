//! StructNet: the structural encoder of the navigation policy (the role DINOv2 plays in the
//! paper), a small CNN trained once on generated scenes with a geometric objective: the range
//! to the nearest obstacle along each of [`StructNetConfig::depth_columns`] image columns, as
//! a robot's laser scan would give it. What is free ahead, where a wall or a doorway is: what
//! a policy needs to walk without bumping and to pick an opening to explore.
//!
//! Layout (NHWC, as SceneClip's tower): a 4x4 patch stem, two 2x2 patch merges each followed by
//! a residual 3x3 convolution, and a 1x1 output projection to `out_dim` channels per cell,
//! bounded by `2 tanh`. Training adds a depth head per grid column (not part of the features).

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::scene_clip::{Conv3x3, PatchMerge};
use crate::trainable::{Linear, linear};

/// StructNet's architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StructNetConfig {
    /// Channels after the stem and after each patch merge.
    pub channels: [usize; 3],
    /// Feature channels per cell (the policy's structural numbers).
    pub out_dim: usize,
    /// Image columns the depth head predicts (a multiple of the grid's 8 columns).
    pub depth_columns: usize,
    /// Ranges are clipped to this (metres) and regressed as `ln(range)`.
    pub max_range_m: f32,
}

impl Default for StructNetConfig {
    fn default() -> Self {
        Self { channels: [16, 32, 48], out_dim: 32, depth_columns: 32, max_range_m: 8.0 }
    }
}

/// The encoder with its training head.
#[derive(Debug, Clone)]
pub struct StructNet {
    cfg: StructNetConfig,
    stem: PatchMerge,
    merge1: PatchMerge,
    conv1: Conv3x3,
    merge2: PatchMerge,
    conv2: Conv3x3,
    out: Linear,
    /// Per grid column: its cells' features to `depth_columns / grid_w` log ranges.
    depth: Linear,
}

impl StructNet {
    pub fn new(cfg: &StructNetConfig, vb: VarBuilder<'_>) -> candle_core::Result<Self> {
        let [c0, c1, c2] = cfg.channels;
        Ok(Self {
            cfg: cfg.clone(),
            stem: PatchMerge::new(4, 3, c0, vb.pp("stem"))?,
            merge1: PatchMerge::new(2, c0, c1, vb.pp("merge1"))?,
            conv1: Conv3x3::new(c1, c1, vb.pp("conv1"))?,
            merge2: PatchMerge::new(2, c1, c2, vb.pp("merge2"))?,
            conv2: Conv3x3::new(c2, c2, vb.pp("conv2"))?,
            out: linear(c2, cfg.out_dim, vb.pp("out"))?,
            // 6 rows of a column in, depth_columns / 8 ranges out (the grid is 8 x 6 at 128 x 96).
            depth: linear(6 * cfg.out_dim, cfg.depth_columns / 8, vb.pp("depth"))?,
        })
    }

    pub fn config(&self) -> &StructNetConfig {
        &self.cfg
    }

    /// Per-cell features (B, H/16, W/16, out_dim) of frames (B, H, W, 3) in [0, 1].
    pub fn features(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = (x - 0.5)?;
        let x = self.stem.forward(&x)?.relu()?;
        let x = self.merge1.forward(&x)?.relu()?;
        let x = (&x + self.conv1.forward(&x)?.relu()?)?;
        let x = self.merge2.forward(&x)?.relu()?;
        let x = (&x + self.conv2.forward(&x)?.relu()?)?;
        self.out.forward(&x)?.tanh()? * 2.0
    }

    /// The training head: `ln(range)` per depth column (B, depth_columns), left to right,
    /// from [`Self::features`]'s output.
    pub fn depth(&self, features: &Tensor) -> candle_core::Result<Tensor> {
        let (b, h, w, d) = features.dims4()?;
        // (B, W, H * d): each grid column's cells top to bottom.
        let cols = features.permute((0, 2, 1, 3))?.contiguous()?.reshape((b, w, h * d))?;
        self.depth.forward(&cols)?.reshape((b, ()))
    }
}
