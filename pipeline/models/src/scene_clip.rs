//! SceneClip: the built-in image-text embedder, trained by the project on simulator renders
//! paired with their ground-truth captions (`alldaynav train embedder`).
//!
//! Image tower: a small convolutional network in NHWC, written as patch merges and 3x3
//! convolutions over explicit im2col products (plain candle ops, so backward is plain
//! matmuls too); the last feature map is pooled to a 4 x 3 grid, not to one vector, so the
//! embedding keeps where things are in the view (what reward similarity needs). Text tower:
//! all-MiniLM-L6-v2, frozen, then a learned linear projection into the shared space.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Module, Shape, Tensor};
use candle_nn::{Linear, VarBuilder, linear};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::embedder::unit_rows;
use crate::{HfFolder, ImageTextEmbedder, MINILM_DIM, MiniLm, ModelError};

/// Architecture of SceneClip. Saved as `config.json` next to the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneClipConfig {
    /// Input size; frames of another size are resized (the simulator renders 128 x 96).
    pub image_width: u32,
    pub image_height: u32,
    /// Channels after the 4x4 stem, and after each of the two 2x2 patch merges (each merge is
    /// followed by a residual 3x3 convolution at its width).
    pub channels: [usize; 3],
    /// Width of the hidden layer of the image head.
    pub head_hidden: usize,
    /// Shared embedding width (the lake's embedding columns, 256 by default).
    pub embed_dim: usize,
    /// Width of the frozen text encoder's output.
    pub text_dim: usize,
    /// Initial log of the contrastive logit scale (CLIP's ln(1 / 0.07)).
    pub logit_scale_init: f32,
}

impl Default for SceneClipConfig {
    fn default() -> Self {
        Self {
            image_width: 128,
            image_height: 96,
            channels: [32, 64, 128],
            head_hidden: 512,
            embed_dim: 256,
            text_dim: MINILM_DIM,
            logit_scale_init: (1.0f32 / 0.07).ln(),
        }
    }
}

/// im2col for a 3x3, stride 1, zero-padded window in NHWC: (B, H, W, C) to (B, H, W, 9C),
/// taps in row-major order. One pass each way; candle's own conv2d backward convolves with
/// the whole feature map as a kernel, and narrow/cat im2col allocates nine times over.
#[derive(Debug, Clone, Copy)]
struct Im2Col3x3;

/// The adjoint of [`Im2Col3x3`]: sums each tap's gradient back onto its source pixel.
#[derive(Debug, Clone, Copy)]
struct Col2Im3x3;

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{op}: f32 only");
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{op}: the input must be contiguous"),
    }
}

/// Visits every (destination pixel, tap, source pixel) of a 3x3 window with zero padding.
fn for_each_tap(b: usize, h: usize, w: usize, mut f: impl FnMut(usize, usize, usize)) {
    for bi in 0..b {
        for y in 0..h {
            for x in 0..w {
                let dst = (bi * h + y) * w + x;
                for dy in 0..3 {
                    let sy = y + dy;
                    if sy == 0 || sy > h {
                        continue;
                    }
                    for dx in 0..3 {
                        let sx = x + dx;
                        if sx == 0 || sx > w {
                            continue;
                        }
                        f(dst, dy * 3 + dx, (bi * h + sy - 1) * w + sx - 1);
                    }
                }
            }
        }
    }
}

impl CustomOp1 for Im2Col3x3 {
    fn name(&self) -> &'static str {
        "im2col3x3-nhwc"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, h, w, c) = l.shape().dims4()?;
        let x = contiguous_f32(s, l, self.name())?;
        let mut out = vec![0f32; b * h * w * 9 * c];
        for_each_tap(b, h, w, |dst, tap, src| {
            let o = (dst * 9 + tap) * c;
            out[o..o + c].copy_from_slice(&x[src * c..src * c + c]);
        });
        Ok((CpuStorage::F32(out), Shape::from((b, h, w, 9 * c))))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&Col2Im3x3)?))
    }
}

impl CustomOp1 for Col2Im3x3 {
    fn name(&self) -> &'static str {
        "col2im3x3-nhwc"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, h, w, c9) = l.shape().dims4()?;
        let c = c9 / 9;
        let g = contiguous_f32(s, l, self.name())?;
        let mut out = vec![0f32; b * h * w * c];
        for_each_tap(b, h, w, |dst, tap, src| {
            let i = (dst * 9 + tap) * c;
            for (o, v) in out[src * c..src * c + c].iter_mut().zip(&g[i..i + c]) {
                *o += v;
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((b, h, w, c))))
    }
}

/// A 3x3, stride 1, zero-padded convolution in NHWC as im2col + one matmul.
/// A 3x3, stride 1, zero-padded convolution in NHWC, as an im2col product.
#[derive(Debug, Clone)]
pub struct Conv3x3 {
    proj: Linear,
}

impl Conv3x3 {
    pub fn new(c_in: usize, c_out: usize, vb: VarBuilder<'_>) -> candle_core::Result<Self> {
        Ok(Self { proj: linear(9 * c_in, c_out, vb)? })
    }
}

impl Module for Conv3x3 {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let cols = x.contiguous()?.apply_op1(Im2Col3x3)?.reshape((b * h * w, 9 * c))?;
        self.proj.forward(&cols)?.reshape((b, h, w, ()))
    }
}

/// Space-to-depth by `k` then a linear map: a k x k, stride k convolution.
/// A k x k, stride k patch merge in NHWC (a strided convolution), as one product.
#[derive(Debug, Clone)]
pub struct PatchMerge {
    k: usize,
    proj: Linear,
}

impl PatchMerge {
    pub fn new(
        k: usize,
        c_in: usize,
        c_out: usize,
        vb: VarBuilder<'_>,
    ) -> candle_core::Result<Self> {
        Ok(Self { k, proj: linear(k * k * c_in, c_out, vb)? })
    }
}

impl Module for PatchMerge {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let k = self.k;
        let x = x
            .reshape((b, h / k, k, w / k, k, c))?
            .permute((0, 1, 3, 2, 4, 5))?
            .contiguous()?
            .reshape((b * (h / k) * (w / k), k * k * c))?;
        self.proj.forward(&x)?.reshape((b, h / k, w / k, ()))
    }
}

/// The image tower: (B, H, W, 3) in [0, 1] to (B, embed_dim), not normalised.
#[derive(Debug, Clone)]
pub struct ImageTower {
    stem: PatchMerge,
    conv1: Conv3x3,
    merge1: PatchMerge,
    conv2: Conv3x3,
    merge2: PatchMerge,
    fc1: Linear,
    fc2: Linear,
}

impl ImageTower {
    pub fn new(cfg: &SceneClipConfig, vb: VarBuilder<'_>) -> candle_core::Result<Self> {
        let [c0, c1, c2] = cfg.channels;
        let (gw, gh) = Self::pooled_grid(cfg);
        Ok(Self {
            stem: PatchMerge::new(4, 3, c0, vb.pp("stem"))?,
            merge1: PatchMerge::new(2, c0, c1, vb.pp("merge1"))?,
            conv1: Conv3x3::new(c1, c1, vb.pp("conv1"))?,
            merge2: PatchMerge::new(2, c1, c2, vb.pp("merge2"))?,
            conv2: Conv3x3::new(c2, c2, vb.pp("conv2"))?,
            fc1: linear(gw * gh * c2, cfg.head_hidden, vb.pp("fc1"))?,
            fc2: linear(cfg.head_hidden, cfg.embed_dim, vb.pp("fc2"))?,
        })
    }

    /// The pooled grid the head sees: input / 32 in each direction.
    fn pooled_grid(cfg: &SceneClipConfig) -> (usize, usize) {
        (cfg.image_width as usize / 32, cfg.image_height as usize / 32)
    }
}

impl ImageTower {
    /// The last feature map before pooling, (B, H/16, W/16, C) in NHWC: 8 x 6 cells of 128
    /// channels at 128 x 96. The navigation policy's semantic features are made of it.
    pub fn feature_map(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        // Centre the input so the first layer starts unbiased.
        let x = (x - 0.5)?;
        let x = self.stem.forward(&x)?.relu()?;
        let x = self.merge1.forward(&x)?.relu()?;
        let x = (&x + self.conv1.forward(&x)?.relu()?)?;
        let x = self.merge2.forward(&x)?.relu()?;
        &x + self.conv2.forward(&x)?.relu()?
    }

    /// The embedding (before normalisation) from [`Self::grid`]'s output.
    pub fn embed_grid(&self, grid: &Tensor) -> candle_core::Result<Tensor> {
        // 2x2 average pool in NHWC.
        let (b, h, w, c) = grid.dims4()?;
        let x = grid.reshape((b, h / 2, 2, w / 2, 2, c))?.mean(4)?.mean(2)?;
        let x = x.reshape((b, ()))?;
        self.fc2.forward(&self.fc1.forward(&x)?.relu()?)
    }
}

impl Module for ImageTower {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.embed_grid(&self.feature_map(x)?)
    }
}

/// The trainable part of the built-in embedder.
#[derive(Debug, Clone)]
pub struct SceneClip {
    pub image: ImageTower,
    text_projection: Linear,
    logit_scale: Tensor,
    cfg: SceneClipConfig,
}

impl SceneClip {
    /// Parameter paths: `image.*`, `text_projection.*`, `logit_scale`.
    pub fn new(cfg: &SceneClipConfig, vb: VarBuilder<'_>) -> candle_core::Result<Self> {
        if !cfg.image_width.is_multiple_of(32) || !cfg.image_height.is_multiple_of(32) {
            candle_core::bail!(
                "SceneClip input {}x{} must be a multiple of 32 in each direction",
                cfg.image_width,
                cfg.image_height
            );
        }
        Ok(Self {
            image: ImageTower::new(cfg, vb.pp("image"))?,
            text_projection: linear(cfg.text_dim, cfg.embed_dim, vb.pp("text_projection"))?,
            logit_scale: vb.get_with_hints(
                (),
                "logit_scale",
                candle_nn::Init::Const(cfg.logit_scale_init as f64),
            )?,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &SceneClipConfig {
        &self.cfg
    }

    /// Image features (B, D), not normalised.
    pub fn image_features(&self, nhwc: &Tensor) -> candle_core::Result<Tensor> {
        self.image.forward(nhwc)
    }

    /// Text features (B, D) from frozen text-encoder outputs, not normalised.
    pub fn text_features(&self, text_enc: &Tensor) -> candle_core::Result<Tensor> {
        self.text_projection.forward(text_enc)
    }

    /// exp(logit_scale), capped at 100 as CLIP does.
    pub fn logit_scale(&self) -> candle_core::Result<Tensor> {
        self.logit_scale.exp()?.clamp(0.0, 100.0)
    }
}

/// Unit rows of a (B, D) tensor, differentiably.
pub fn normalise_rows(x: &Tensor) -> candle_core::Result<Tensor> {
    let n = x.sqr()?.sum_keepdim(1)?.sqrt()?.clamp(1e-6, f64::MAX)?;
    x.broadcast_div(&n)
}

/// The built-in embedder: SceneClip plus MiniLM, with a cache of text encodings (captions
/// and instructions repeat a lot).
pub struct SceneClipEmbedder {
    clip: SceneClip,
    minilm: MiniLm,
    device: Device,
    dir: PathBuf,
    text_cache: Mutex<BTreeMap<String, Vec<f32>>>,
    name: String,
}

impl std::fmt::Debug for SceneClipEmbedder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SceneClipEmbedder").field("dir", &self.dir).finish()
    }
}

/// Text encodings kept before the cache starts over (a lifelong run's captions and
/// instructions number in the thousands).
const TEXT_CACHE_LIMIT: usize = 100_000;

/// Where the project's trained SceneClip weights are committed.
pub const SCENE_CLIP_DIR: &str = "data_samples/models/scene-clip";

impl SceneClipEmbedder {
    /// `$ALLDAYNAV_SCENE_CLIP`, else `data_samples/models/scene-clip` under the repository
    /// ([`crate::repo_root`]).
    pub fn default_dir() -> PathBuf {
        if let Some(d) = std::env::var_os("ALLDAYNAV_SCENE_CLIP") {
            return d.into();
        }
        crate::repo_root().join(SCENE_CLIP_DIR)
    }

    /// Loads SceneClip from `dir` (config.json + model.safetensors) and MiniLM from its
    /// default folder.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let minilm = MiniLm::load_default(device)?;
        Self::load_with(dir, minilm, device)
    }

    pub fn load_with(dir: &Path, minilm: MiniLm, device: &Device) -> Result<Self, ModelError> {
        let folder = HfFolder::open(
            dir,
            "train it with `alldaynav train embedder --out DIR` (the repository ships one in \
             data_samples/models/scene-clip)",
        )?;
        let cfg: SceneClipConfig = folder.config()?;
        if cfg.text_dim != minilm.hidden_size() {
            return Err(ModelError::Invalid {
                path: dir.display().to_string(),
                reason: format!(
                    "text_dim {} does not match the text encoder's width {} ({})",
                    cfg.text_dim,
                    minilm.hidden_size(),
                    minilm.dir().display()
                ),
            });
        }
        let vb = folder.weights(DType::F32, device)?;
        let clip = SceneClip::new(&cfg, vb).map_err(|e| ModelError::Invalid {
            path: dir.display().to_string(),
            reason: format!("weights do not match config.json: {e}"),
        })?;
        Ok(Self::from_parts(clip, minilm, device, dir))
    }

    /// Wraps a model in memory (training evaluates through this).
    pub fn from_parts(clip: SceneClip, minilm: MiniLm, device: &Device, dir: &Path) -> Self {
        let name = format!("scene-clip-{}", clip.cfg.embed_dim);
        Self {
            clip,
            minilm,
            device: device.clone(),
            dir: dir.to_path_buf(),
            text_cache: Mutex::new(BTreeMap::new()),
            name,
        }
    }

    pub fn minilm(&self) -> &MiniLm {
        &self.minilm
    }

    pub fn model(&self) -> &SceneClip {
        &self.clip
    }
}

impl ImageTextEmbedder for SceneClipEmbedder {
    fn name(&self) -> &str {
        &self.name
    }

    fn dim(&self) -> usize {
        self.clip.cfg.embed_dim
    }

    fn embed_images(&self, images: &[&RgbImage]) -> Result<Vec<Vec<f32>>, ModelError> {
        let cfg = &self.clip.cfg;
        let x =
            crate::image_prep::batch_nhwc(images, cfg.image_width, cfg.image_height, &self.device)?;
        unit_rows(&self.clip.image_features(&x)?)
    }

    fn embed_texts(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, ModelError> {
        let mut out: Vec<Option<Vec<f32>>> = {
            let cache = self.text_cache.lock().unwrap_or_else(|p| p.into_inner());
            texts.iter().map(|t| cache.get(*t).cloned()).collect()
        };
        let mut todo: Vec<&str> =
            texts.iter().zip(&out).filter(|(_, o)| o.is_none()).map(|(t, _)| *t).collect();
        todo.sort_unstable();
        todo.dedup();
        if !todo.is_empty() {
            let enc = self.minilm.encode(&todo)?;
            let rows = unit_rows(&self.clip.text_features(&enc)?)?;
            let mut cache = self.text_cache.lock().unwrap_or_else(|p| p.into_inner());
            if cache.len() + todo.len() > TEXT_CACHE_LIMIT {
                cache.clear();
            }
            for (t, r) in todo.iter().zip(rows) {
                cache.insert(t.to_string(), r);
            }
            for (o, t) in out.iter_mut().zip(texts) {
                if o.is_none() {
                    *o = cache.get(*t).cloned();
                }
            }
        }
        Ok(out.into_iter().map(|o| o.unwrap_or_default()).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The custom im2col equals the narrow/cat construction, forward and backward.
    #[test]
    fn im2col_matches_narrow_and_cat() {
        let dev = Device::Cpu;
        let x = Tensor::arange(0f32, 2.0 * 3.0 * 4.0 * 5.0, &dev)
            .unwrap()
            .reshape((2, 3, 4, 5))
            .unwrap();
        let x = candle_core::Var::from_tensor(&((x * 0.01).unwrap().sin().unwrap())).unwrap();
        let ours = x.as_tensor().apply_op1(Im2Col3x3).unwrap();
        let p = x.pad_with_zeros(1, 1, 1).unwrap().pad_with_zeros(2, 1, 1).unwrap();
        let mut taps = Vec::new();
        for dy in 0..3 {
            for dx in 0..3 {
                taps.push(p.narrow(1, dy, 3).unwrap().narrow(2, dx, 4).unwrap());
            }
        }
        let reference = Tensor::cat(&taps, 3).unwrap();
        let d = (&ours - &reference)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0);
        let weights = Tensor::arange(0f32, ours.elem_count() as f32, &dev)
            .unwrap()
            .reshape(ours.shape())
            .unwrap()
            .cos()
            .unwrap();
        let g1 = (ours * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (reference * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        let a = g1.get(&x).unwrap();
        let b = g2.get(&x).unwrap();
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-5, "{d}");
    }
}
