//! The paper configuration of the VLA policy (DESIGN.md section 4, "Policy"): SigLIP as the
//! semantic encoder and DINOv2 as the structural encoder (both from candle-transformers), and
//! a Qwen2 decoder stack as the backbone, loaded from Hugging Face folders. Everything around
//! them (projector, token layout with 64 goal and current tokens, 4 pooled tokens per history
//! frame, the decay bias, readout, the 4-layer residual head, the caches) is the same code as
//! the tiny policy's ([`VlaPolicy::assemble`]).
//!
//! - Each encoder's patch tokens are average-pooled to the 8 x 8 grid (an exact pooling
//!   matrix, so 14 x 14 or 16 x 16 patch grids both work), then concatenated per token.
//! - The backbone is Qwen2's decoder layer as Hugging Face names it
//!   (`model.layers.N.self_attn.q_proj`, `mlp.gate_proj`, `input_layernorm`, ..., and
//!   `model.norm`): RMSNorm, rotary positions, grouped-query attention with biased q/k/v, a
//!   SiLU-gated MLP, causal attention as the language model was trained with, plus the
//!   history decay bias. The token embedding and LM head are not used (the inputs are
//!   visual tokens), so they are not loaded.
//!
//! Parameter names: `siglip.vision_model.*`, `dinov2.*` and `backbone.model.*` are the
//! checkpoints' own names under a prefix; the policy's own parts are named as in the tiny
//! policy. A 7B backbone needs a GPU (the `cuda` feature); the tests build tiny random-weight
//! versions of the same three architectures and run them through this code.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use candle_core::{D, DType, Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, VarMap, linear, linear_no_bias};

use crate::trainable::{RmsNorm, rms_norm, softmax_last_dim};
use candle_transformers::models::{dinov2, siglip};
use serde::{Deserialize, Serialize};

use crate::policy::{Backbone, FrameFeatures, PolicyConfig, VlaPolicy};
use crate::{HfFolder, ModelError};

/// SigLIP's vision tower sizes (the fields of a Hugging Face `vision_config`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiglipSize {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub patch_size: usize,
    #[serde(default = "default_ln_eps")]
    pub layer_norm_eps: f64,
}

fn default_ln_eps() -> f64 {
    1e-6
}

/// DINOv2's sizes (candle's DINOv2 checkpoints carry no config file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dinov2Size {
    pub depth: usize,
    pub embed_dim: usize,
    pub num_heads: usize,
}

/// Qwen2's decoder sizes (the fields of its Hugging Face `config.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Qwen2Size {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
    pub max_position_embeddings: usize,
}

/// The paper configuration: the three models' sizes and the policy's own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PaperPolicyConfig {
    /// Square input frames, divisible by both encoders' patch sizes.
    pub image_size: usize,
    pub grid: usize,
    pub siglip: SiglipSize,
    pub dinov2: Dinov2Size,
    pub backbone: Qwen2Size,
    pub history_window: usize,
    pub decay_lambda: f32,
    pub head_hidden: usize,
    pub head_layers: usize,
    pub waypoints: usize,
}

impl Default for PaperPolicyConfig {
    /// SigLIP SO400M/14, DINOv2 ViT-L/14 and Qwen2-7B at 224 x 224.
    fn default() -> Self {
        Self {
            image_size: 224,
            grid: 8,
            siglip: SiglipSize {
                hidden_size: 1152,
                intermediate_size: 4304,
                num_hidden_layers: 27,
                num_attention_heads: 16,
                patch_size: 14,
                layer_norm_eps: 1e-6,
            },
            dinov2: Dinov2Size { depth: 24, embed_dim: 1024, num_heads: 16 },
            backbone: Qwen2Size {
                hidden_size: 3584,
                intermediate_size: 18944,
                num_hidden_layers: 28,
                num_attention_heads: 28,
                num_key_value_heads: 4,
                rms_norm_eps: 1e-6,
                rope_theta: 1_000_000.0,
                max_position_embeddings: 32768,
            },
            history_window: 64,
            decay_lambda: 0.05,
            head_hidden: 1024,
            head_layers: 4,
            waypoints: 8,
        }
    }
}

impl PaperPolicyConfig {
    /// The token layout and head as a [`PolicyConfig`] (its tiny-encoder fields unused).
    pub fn layout(&self) -> PolicyConfig {
        PolicyConfig {
            image_width: self.image_size,
            image_height: self.image_size,
            grid: self.grid,
            d_model: self.backbone.hidden_size,
            layers: self.backbone.num_hidden_layers,
            heads: self.backbone.num_attention_heads,
            history_window: self.history_window,
            decay_lambda: self.decay_lambda,
            head_hidden: self.head_hidden,
            head_layers: self.head_layers,
            waypoints: self.waypoints,
            ..PolicyConfig::default()
        }
    }

    fn siglip_config(&self) -> siglip::VisionConfig {
        siglip::VisionConfig {
            hidden_size: self.siglip.hidden_size,
            intermediate_size: self.siglip.intermediate_size,
            num_hidden_layers: self.siglip.num_hidden_layers,
            num_attention_heads: self.siglip.num_attention_heads,
            num_channels: 3,
            image_size: self.image_size,
            patch_size: self.siglip.patch_size,
            hidden_act: candle_nn::Activation::GeluPytorchTanh,
            layer_norm_eps: self.siglip.layer_norm_eps,
        }
    }
}

/// The [g^2, n^2] matrix that average-pools an n x n token grid to g x g: cell (a, b) takes
/// the mean of rows and columns `floor(a n / g) .. ceil((a + 1) n / g)`.
pub fn pooling_matrix(n: usize, g: usize, device: &Device) -> Result<Tensor> {
    let span = |a: usize| (a * n / g, ((a + 1) * n).div_ceil(g));
    let mut m = vec![0f32; g * g * n * n];
    for a in 0..g {
        for b in 0..g {
            let ((r0, r1), (c0, c1)) = (span(a), span(b));
            let w = 1.0 / ((r1 - r0) * (c1 - c0)) as f32;
            for r in r0..r1 {
                for c in c0..c1 {
                    m[(a * g + b) * n * n + r * n + c] = w;
                }
            }
        }
    }
    Tensor::from_vec(m, (g * g, n * n), device)
}

/// SigLIP and DINOv2 patch tokens, each pooled to the grid, concatenated.
#[derive(Debug)]
struct SiglipDinoFeatures {
    siglip: siglip::VisionModel,
    dinov2: dinov2::DinoVisionTransformer,
    dino_last: usize,
    pool_siglip: Tensor,
    pool_dino: Tensor,
    dim: usize,
}

impl FrameFeatures for SiglipDinoFeatures {
    fn features(&self, x: &Tensor) -> Result<Tensor> {
        // SigLIP normalises to [-1, 1]; DINOv2 with ImageNet's mean and deviation.
        let xs = ((x * 2.0)? - 1.0)?;
        let dev = x.device();
        let mean = Tensor::new(&[0.485f32, 0.456, 0.406], dev)?.reshape((1, 3, 1, 1))?;
        let std = Tensor::new(&[0.229f32, 0.224, 0.225], dev)?.reshape((1, 3, 1, 1))?;
        let xd = x.broadcast_sub(&mean)?.broadcast_div(&std)?;
        let s = self.siglip.forward(&xs)?;
        // candle's DINOv2 prepends its class token to a batch of one only, so one frame at
        // a time.
        let d = (0..xd.dim(0)?)
            .map(|i| {
                let one = xd.narrow(0, i, 1)?;
                self.dinov2
                    .get_intermediate_layers(&one, &[self.dino_last], false, false, true)?
                    .get(0)
            })
            .collect::<Result<Vec<_>>>()?;
        let d = Tensor::cat(&d, 0)?;
        let s = self.pool_siglip.broadcast_matmul(&s.contiguous()?)?;
        let d = self.pool_dino.broadcast_matmul(&d.contiguous()?)?;
        Tensor::cat(&[s, d], D::Minus1)
    }
    fn dim(&self) -> usize {
        self.dim
    }
}

/// Rotary position tables [max_pos, head_dim / 2].
#[derive(Debug, Clone)]
struct Rotary {
    cos: Tensor,
    sin: Tensor,
}

impl Rotary {
    fn new(head_dim: usize, max_pos: usize, theta: f64, device: &Device) -> Result<Self> {
        let inv: Vec<f32> = (0..head_dim)
            .step_by(2)
            .map(|i| 1.0 / theta.powf(i as f64 / head_dim as f64) as f32)
            .collect();
        let n = inv.len();
        let inv = Tensor::from_vec(inv, (1, n), device)?;
        let t = Tensor::arange(0u32, max_pos as u32, device)?.to_dtype(DType::F32)?;
        let freqs = t.reshape((max_pos, 1))?.matmul(&inv)?;
        Ok(Self { cos: freqs.cos()?, sin: freqs.sin()? })
    }
}

/// One Qwen2 decoder layer with an additive attention bias.
#[derive(Debug, Clone)]
struct Qwen2Layer {
    input_layernorm: RmsNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    post_attention_layernorm: RmsNorm,
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl Qwen2Layer {
    fn new(c: &Qwen2Size, vb: VarBuilder<'_>) -> Result<Self> {
        let (h, hd) = (c.hidden_size, c.hidden_size / c.num_attention_heads);
        let a = vb.pp("self_attn");
        let m = vb.pp("mlp");
        Ok(Self {
            input_layernorm: rms_norm(h, c.rms_norm_eps, vb.pp("input_layernorm"))?,
            q_proj: linear(h, c.num_attention_heads * hd, a.pp("q_proj"))?,
            k_proj: linear(h, c.num_key_value_heads * hd, a.pp("k_proj"))?,
            v_proj: linear(h, c.num_key_value_heads * hd, a.pp("v_proj"))?,
            o_proj: linear_no_bias(c.num_attention_heads * hd, h, a.pp("o_proj"))?,
            post_attention_layernorm: rms_norm(
                h,
                c.rms_norm_eps,
                vb.pp("post_attention_layernorm"),
            )?,
            gate_proj: linear_no_bias(h, c.intermediate_size, m.pp("gate_proj"))?,
            up_proj: linear_no_bias(h, c.intermediate_size, m.pp("up_proj"))?,
            down_proj: linear_no_bias(c.intermediate_size, h, m.pp("down_proj"))?,
            heads: c.num_attention_heads,
            kv_heads: c.num_key_value_heads,
            head_dim: hd,
        })
    }

    fn forward(&self, x: &Tensor, mask: &Tensor, rot: &Rotary, last_only: bool) -> Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        let hd = self.head_dim;
        let h = self.input_layernorm.forward(x)?;
        let split = |t: Tensor, heads: usize| -> Result<Tensor> {
            t.reshape((b, n, heads, hd))?.transpose(1, 2)?.contiguous()
        };
        let q = split(self.q_proj.forward(&h)?, self.heads)?;
        let k = split(self.k_proj.forward(&h)?, self.kv_heads)?;
        let v = split(self.v_proj.forward(&h)?, self.kv_heads)?;
        let (cos, sin) = (rot.cos.narrow(0, 0, n)?, rot.sin.narrow(0, 0, n)?);
        let mut q = candle_nn::rotary_emb::rope(&q, &cos, &sin)?;
        let k = candle_nn::rotary_emb::rope(&k, &cos, &sin)?;
        let rep = self.heads / self.kv_heads;
        let k = candle_transformers::utils::repeat_kv(k, rep)?.contiguous()?;
        let v = candle_transformers::utils::repeat_kv(v, rep)?.contiguous()?;
        let (mut x, mut mask) = (x.clone(), mask.clone());
        if last_only {
            q = q.narrow(2, n - 1, 1)?;
            x = x.narrow(1, n - 1, 1)?;
            mask = mask.narrow(2, n - 1, 1)?;
        }
        let nq = q.dim(2)?;
        let logits = (q.contiguous()?.matmul(&k.t()?)? / (hd as f64).sqrt())?;
        let attn = softmax_last_dim(&logits.broadcast_add(&mask)?)?;
        let y = attn.matmul(&v)?.transpose(1, 2)?.reshape((b, nq, self.heads * hd))?;
        let x = (x + self.o_proj.forward(&y)?)?;
        let h = self.post_attention_layernorm.forward(&x)?;
        let mlp = self.down_proj.forward(
            &(candle_nn::ops::silu(&self.gate_proj.forward(&h)?)? * self.up_proj.forward(&h)?)?,
        )?;
        x + mlp
    }
}

/// Qwen2's decoder stack and final norm (`model.layers.*`, `model.norm`).
#[derive(Debug, Clone)]
struct Qwen2Backbone {
    layers: Vec<Qwen2Layer>,
    norm: RmsNorm,
    rotary: Rotary,
}

impl Backbone for Qwen2Backbone {
    fn readout(&self, mut x: Tensor, bias: &Tensor, last_only: bool) -> Result<Tensor> {
        let n = x.dim(1)?;
        let dev = x.device().clone();
        // Causal mask plus the per-key bias: [rows, 1, N, N].
        let causal: Vec<f32> = (0..n)
            .flat_map(|i| (0..n).map(move |j| if j > i { f32::NEG_INFINITY } else { 0.0 }))
            .collect();
        let causal = Tensor::from_vec(causal, (1, 1, n, n), &dev)?;
        let rows = if bias.rank() == 1 { 1 } else { bias.dim(0)? };
        let mask = causal.broadcast_add(&bias.reshape((rows, 1, 1, n))?)?;
        let last = self.layers.len().saturating_sub(1);
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x, &mask, &self.rotary, last_only && i == last)?;
        }
        let n = x.dim(1)?;
        self.norm.forward(&x.narrow(1, n - 1, 1)?.squeeze(1)?)
    }
}

impl VlaPolicy {
    /// The paper configuration over `vb`: SigLIP under `siglip.vision_model`, DINOv2 under
    /// `dinov2`, the Qwen2 layers under `backbone.model`.
    pub fn paper(cfg: &PaperPolicyConfig, vb: VarBuilder<'_>) -> Result<Self> {
        let layout = cfg.layout();
        let dev = vb.device().clone();
        if !cfg.image_size.is_multiple_of(cfg.siglip.patch_size)
            || !cfg.image_size.is_multiple_of(14)
        {
            candle_core::bail!(
                "paper policy: image size {} must divide by SigLIP's patch {} and DINOv2's 14",
                cfg.image_size,
                cfg.siglip.patch_size
            );
        }
        let siglip =
            siglip::VisionModel::new(&cfg.siglip_config(), false, vb.pp("siglip.vision_model"))?;
        let d = &cfg.dinov2;
        let dinov2 =
            dinov2::DinoVisionTransformer::new(vb.pp("dinov2"), d.depth, d.embed_dim, d.num_heads)?;
        let features = SiglipDinoFeatures {
            siglip,
            dinov2,
            dino_last: d.depth - 1,
            pool_siglip: pooling_matrix(cfg.image_size / cfg.siglip.patch_size, cfg.grid, &dev)?,
            pool_dino: pooling_matrix(cfg.image_size / 14, cfg.grid, &dev)?,
            dim: cfg.siglip.hidden_size + d.embed_dim,
        };
        let q = &cfg.backbone;
        let bb = vb.pp("backbone.model");
        let backbone = Qwen2Backbone {
            layers: (0..q.num_hidden_layers)
                .map(|i| Qwen2Layer::new(q, bb.pp(format!("layers.{i}"))))
                .collect::<Result<_>>()?,
            norm: rms_norm(q.hidden_size, q.rms_norm_eps, bb.pp("norm"))?,
            rotary: Rotary::new(
                q.hidden_size / q.num_attention_heads,
                q.max_position_embeddings,
                q.rope_theta,
                &dev,
            )?,
        };
        VlaPolicy::assemble(&layout, Arc::new(features), Arc::new(backbone), vb)
    }
}

/// A paper-configuration policy from three Hugging Face folders: a SigLIP checkpoint (its
/// `vision_model.*` tensors; sizes from `config.json`'s `vision_config`), a DINOv2 checkpoint
/// in candle's layout (sizes from `cfg.dinov2`), and a Qwen2 checkpoint (`model.layers.*`,
/// `model.norm.*`; sizes from its `config.json`). The policy's own parts come from `head`
/// (a safetensors file of a trained policy) when given, else start random. Returns the
/// resolved config and the `VarMap` holding every weight (all trainable).
pub fn load_paper_policy(
    cfg: &PaperPolicyConfig,
    siglip_dir: &Path,
    dinov2_dir: &Path,
    qwen2_dir: &Path,
    head: Option<&Path>,
    device: &Device,
) -> std::result::Result<(PaperPolicyConfig, VarMap, VlaPolicy), ModelError> {
    let fix = "download the checkpoint into the folder (config.json and *.safetensors)";
    let (sf, df, qf) = (
        HfFolder::open(siglip_dir, fix)?,
        HfFolder::open(dinov2_dir, fix)?,
        HfFolder::open(qwen2_dir, fix)?,
    );
    let mut cfg = cfg.clone();
    let sc: serde_json::Value = sf.config()?;
    cfg.siglip =
        serde_json::from_value(sc.get("vision_config").cloned().unwrap_or(sc)).map_err(|e| {
            ModelError::Invalid {
                path: siglip_dir.display().to_string(),
                reason: format!("config.json has no usable vision_config: {e}"),
            }
        })?;
    cfg.backbone = qf.config()?;
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    for (k, t) in sf.tensors(device)? {
        if k.starts_with("vision_model.") {
            tensors.insert(format!("siglip.{k}"), t);
        }
    }
    for (k, t) in df.tensors(device)? {
        tensors.insert(format!("dinov2.{k}"), t);
    }
    for (k, t) in qf.tensors(device)? {
        if k.starts_with("model.layers.") || k.starts_with("model.norm.") {
            tensors.insert(format!("backbone.{k}"), t);
        }
    }
    if let Some(h) = head {
        for (k, t) in candle_core::safetensors::load(h, device)? {
            tensors.entry(k).or_insert(t);
        }
    }
    let varmap = VarMap::new();
    {
        let mut data =
            varmap.data().lock().map_err(|_| ModelError::Input("var map poisoned".into()))?;
        for (k, t) in tensors {
            data.insert(k, candle_core::Var::from_tensor(&t.to_dtype(DType::F32)?)?);
        }
    }
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    let policy = VlaPolicy::paper(&cfg, vb).map_err(|e| ModelError::Invalid {
        path: format!(
            "{} + {} + {}",
            siglip_dir.display(),
            dinov2_dir.display(),
            qwen2_dir.display()
        ),
        reason: format!("weights do not match the paper policy: {e}"),
    })?;
    Ok((cfg, varmap, policy))
}

/// Tiny sizes of the paper architecture for tests: the same code, a few thousand weights
/// per model.
pub fn tiny_paper_config() -> PaperPolicyConfig {
    PaperPolicyConfig {
        // 224 / 16 = 14 SigLIP patches and 224 / 14 = 16 DINOv2 patches a side, both pooled
        // to the 8 x 8 grid.
        image_size: 224,
        siglip: SiglipSize {
            hidden_size: 32,
            intermediate_size: 64,
            num_hidden_layers: 1,
            num_attention_heads: 2,
            patch_size: 16,
            layer_norm_eps: 1e-6,
        },
        dinov2: Dinov2Size { depth: 1, embed_dim: 24, num_heads: 2 },
        backbone: Qwen2Size {
            hidden_size: 32,
            intermediate_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            num_key_value_heads: 2,
            rms_norm_eps: 1e-6,
            rope_theta: 10000.0,
            max_position_embeddings: 512,
        },
        head_hidden: 32,
        ..PaperPolicyConfig::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{PolicySession, image_tensor};

    fn frame(k: u32, size: u32) -> image::RgbImage {
        image::RgbImage::from_fn(size, size, |x, y| {
            image::Rgb([
                ((x + k * 17) % 256) as u8,
                ((y * 2 + k) % 256) as u8,
                ((x ^ y) % 256) as u8,
            ])
        })
    }

    fn random_paper(seed: u64) -> (VarMap, VlaPolicy) {
        let vm = VarMap::new();
        let p = VlaPolicy::paper(
            &tiny_paper_config(),
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        )
        .unwrap();
        crate::tiny::randomise(&vm, seed, &[]).unwrap();
        (vm, p)
    }

    #[test]
    fn pooling_matrix_averages_every_token_once() {
        for n in [8, 14, 16] {
            let m = pooling_matrix(n, 8, &Device::Cpu).unwrap();
            let rows: Vec<f32> = m.sum(1).unwrap().to_vec1().unwrap();
            assert!(rows.iter().all(|r| (r - 1.0).abs() < 1e-5), "{n}: {rows:?}");
            let cols: Vec<f32> =
                m.gt(0.0).unwrap().to_dtype(DType::F32).unwrap().sum(0).unwrap().to_vec1().unwrap();
            assert!(cols.iter().all(|c| *c >= 1.0), "{n}: every token is pooled");
        }
    }

    #[test]
    fn tiny_paper_architecture_runs_through_the_policy_code() {
        let (vm, p) = random_paper(3);
        let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        for want in [
            "siglip.vision_model.embeddings.patch_embedding.weight",
            "dinov2.patch_embed.proj.weight",
            "backbone.model.layers.1.self_attn.q_proj.bias",
            "backbone.model.layers.0.mlp.gate_proj.weight",
            "backbone.model.norm.weight",
            "projector.fc1.weight",
            "head.layers.3.bias",
        ] {
            assert!(names.iter().any(|n| n == want), "{want} missing");
        }
        let cfg = p.config().clone();
        assert_eq!((cfg.image_width, cfg.d_model), (224, 32));
        let t = |k| image_tensor(&frame(k, 224), &cfg, &Device::Cpu).unwrap();
        assert_eq!(p.encode_frames(&t(0)).unwrap().dims(), &[1, 64, 32]);
        let mut s = PolicySession::new(&p, &t(9)).unwrap();
        for k in 0..3 {
            s.step(&t(k)).unwrap();
        }
        let cached = s.step(&t(3)).unwrap();
        assert_eq!(cached.waypoints.len(), 8);
        let hist =
            Tensor::cat(&(0..3).map(t).collect::<Vec<_>>(), 0).unwrap().unsqueeze(0).unwrap();
        let full = p.forward_images(&t(9), &t(3), Some(&hist)).unwrap();
        let w: Vec<Vec<f32>> = full.waypoints.squeeze(0).unwrap().to_vec2().unwrap();
        for (a, b) in cached.waypoints.iter().zip(&w) {
            for i in 0..3 {
                assert!((a[i] - b[i]).abs() < 1e-4, "cached {a:?} vs full {b:?}");
            }
        }
    }

    /// Three Hugging Face style folders with the checkpoints' own names load into the same
    /// policy (outputs equal), with the policy's own parts from a head file.
    #[test]
    fn loads_from_hugging_face_folders() {
        let dir = tempfile::tempdir().unwrap();
        let (vm, p) = random_paper(4);
        let cfg = tiny_paper_config();
        let data = vm.data().lock().unwrap();
        let part = |prefix: &str, keep: &dyn Fn(&str) -> bool| -> HashMap<String, Tensor> {
            data.iter()
                .filter_map(|(k, v)| {
                    let rest = k.strip_prefix(prefix)?;
                    keep(rest).then(|| (rest.to_string(), v.as_tensor().clone()))
                })
                .collect()
        };
        let write = |name: &str, tensors: HashMap<String, Tensor>, config: serde_json::Value| {
            let d = dir.path().join(name);
            std::fs::create_dir_all(&d).unwrap();
            candle_core::safetensors::save(&tensors, d.join("model.safetensors")).unwrap();
            std::fs::write(d.join("config.json"), config.to_string()).unwrap();
            d
        };
        let s = write(
            "siglip",
            part("siglip.", &|_| true),
            serde_json::json!({"vision_config": cfg.siglip}),
        );
        let d = write("dinov2", part("dinov2.", &|_| true), serde_json::json!({}));
        let mut q = serde_json::to_value(&cfg.backbone).unwrap();
        q["model_type"] = "qwen2".into();
        let qwen = write("qwen2", part("backbone.", &|_| true), q);
        let own = ["siglip.", "dinov2.", "backbone."];
        let head: HashMap<String, Tensor> = data
            .iter()
            .filter(|(k, _)| !own.iter().any(|p| k.starts_with(p)))
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        let head_file = dir.path().join("head.safetensors");
        candle_core::safetensors::save(&head, &head_file).unwrap();
        drop(data);
        let (resolved, _, loaded) = load_paper_policy(
            &PaperPolicyConfig {
                siglip: SiglipSize { hidden_size: 1, ..cfg.siglip.clone() },
                ..cfg.clone()
            },
            &s,
            &d,
            &qwen,
            Some(&head_file),
            &Device::Cpu,
        )
        .unwrap();
        assert_eq!(resolved.siglip, cfg.siglip, "sizes come from the folder's config.json");
        let t = |k| image_tensor(&frame(k, 224), &cfg.layout(), &Device::Cpu).unwrap();
        let a = p.forward_images(&t(1), &t(2), None).unwrap();
        let b = loaded.forward_images(&t(1), &t(2), None).unwrap();
        assert_eq!(crate::policy::tests::max_diff(&a.waypoints, &b.waypoints), 0.0);
        let missing = dir.path().join("nowhere");
        let Err(err) = load_paper_policy(&cfg, &missing, &d, &qwen, None, &Device::Cpu) else {
            panic!("a missing folder loads");
        };
        assert!(err.to_string().contains("nowhere"), "{err}");
    }
}
