//! CLIP (candle-transformers `clip`) from a Hugging Face folder, as an [`ImageTextEmbedder`].

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_transformers::models::clip::text_model::{Activation, ClipTextConfig};
use candle_transformers::models::clip::vision_model::ClipVisionConfig;
use candle_transformers::models::clip::{ClipConfig, ClipModel};
use image::RgbImage;
use serde::Deserialize;
use tokenizers::Tokenizer;

use crate::embedder::unit_rows;
use crate::{HfFolder, ImageTextEmbedder, ModelError};

const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
const CLIP_STD: [f32; 3] = [0.268_629_55, 0.261_302_6, 0.275_777_1];

/// The fields of a Hugging Face CLIP `config.json` that candle's model needs.
#[derive(Debug, Deserialize)]
struct HfClipConfig {
    text_config: HfTower,
    vision_config: HfTower,
    #[serde(default = "default_projection")]
    projection_dim: usize,
    #[serde(default = "default_logit_scale")]
    logit_scale_init_value: f32,
}

#[derive(Debug, Deserialize)]
struct HfTower {
    hidden_size: usize,
    intermediate_size: usize,
    num_attention_heads: usize,
    num_hidden_layers: usize,
    #[serde(default)]
    vocab_size: Option<usize>,
    #[serde(default)]
    max_position_embeddings: Option<usize>,
    #[serde(default)]
    image_size: Option<usize>,
    #[serde(default)]
    patch_size: Option<usize>,
    #[serde(default)]
    num_channels: Option<usize>,
    #[serde(default)]
    hidden_act: Option<String>,
}

fn default_projection() -> usize {
    512
}
fn default_logit_scale() -> f32 {
    2.6592
}

impl HfClipConfig {
    fn to_candle(&self, path: &Path) -> Result<ClipConfig, ModelError> {
        for tower in [&self.text_config, &self.vision_config] {
            if let Some(act) = &tower.hidden_act
                && act != "quick_gelu"
            {
                return Err(ModelError::Invalid {
                    path: path.display().to_string(),
                    reason: format!("hidden_act `{act}`: candle's CLIP implements quick_gelu only"),
                });
            }
        }
        let t = &self.text_config;
        let v = &self.vision_config;
        let image_size = v.image_size.unwrap_or(224);
        Ok(ClipConfig {
            text_config: ClipTextConfig {
                vocab_size: t.vocab_size.unwrap_or(49408),
                embed_dim: t.hidden_size,
                activation: Activation::QuickGelu,
                intermediate_size: t.intermediate_size,
                max_position_embeddings: t.max_position_embeddings.unwrap_or(77),
                pad_with: None,
                num_hidden_layers: t.num_hidden_layers,
                num_attention_heads: t.num_attention_heads,
                projection_dim: self.projection_dim,
            },
            vision_config: ClipVisionConfig {
                embed_dim: v.hidden_size,
                activation: Activation::QuickGelu,
                intermediate_size: v.intermediate_size,
                num_hidden_layers: v.num_hidden_layers,
                num_attention_heads: v.num_attention_heads,
                projection_dim: self.projection_dim,
                num_channels: v.num_channels.unwrap_or(3),
                image_size,
                patch_size: v.patch_size.unwrap_or(32),
            },
            logit_scale_init_value: self.logit_scale_init_value,
            image_size,
        })
    }
}

/// candle's CLIP config from a Hugging Face `config.json` value.
pub(crate) fn candle_config(
    value: &serde_json::Value,
    path: &Path,
) -> Result<ClipConfig, ModelError> {
    let hf: HfClipConfig =
        serde_json::from_value(value.clone()).map_err(|e| ModelError::Invalid {
            path: path.display().to_string(),
            reason: format!("config.json is not a CLIP config: {e}"),
        })?;
    hf.to_candle(path)
}

/// A CLIP checkpoint (openai/clip-vit-*, or any folder of that architecture).
pub struct HfClipEmbedder {
    model: ClipModel,
    tokenizer: Tokenizer,
    image_size: u32,
    max_tokens: usize,
    pad_id: u32,
    dim: usize,
    device: Device,
    name: String,
}

impl std::fmt::Debug for HfClipEmbedder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HfClipEmbedder").field("name", &self.name).finish()
    }
}

impl HfClipEmbedder {
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let folder = HfFolder::open(
            dir,
            "download a CLIP checkpoint (config.json, model.safetensors, tokenizer.json) on a \
             machine with hub access and copy the folder here",
        )?;
        let hf: HfClipConfig = folder.config()?;
        let cfg = hf.to_candle(dir)?;
        let model = ClipModel::new(folder.weights(DType::F32, device)?, &cfg).map_err(|e| {
            ModelError::Invalid {
                path: dir.display().to_string(),
                reason: format!("weights do not match config.json: {e}"),
            }
        })?;
        let tokenizer = folder.tokenizer()?;
        // CLIP pools at the end-of-text token (the largest id), so pad with it.
        let pad_id =
            tokenizer.token_to_id("<|endoftext|>").unwrap_or(cfg.text_config.vocab_size as u32 - 1);
        Ok(Self {
            model,
            tokenizer,
            image_size: cfg.image_size as u32,
            max_tokens: cfg.text_config.max_position_embeddings,
            pad_id,
            dim: hf.projection_dim,
            device: device.clone(),
            name: format!("clip:{}", dir.file_name().unwrap_or_default().to_string_lossy()),
        })
    }
}

/// Token ids of `texts`, truncated to `max` and padded with `pad` to the longest (or to
/// `max` when `fixed`).
pub(crate) fn tokenize_padded(
    tokenizer: &Tokenizer,
    texts: &[&str],
    max: usize,
    pad: u32,
    fixed: bool,
    device: &Device,
) -> Result<Tensor, ModelError> {
    if texts.is_empty() {
        return Err(ModelError::Input("an empty text batch".into()));
    }
    let mut rows = Vec::with_capacity(texts.len());
    for t in texts {
        let enc = tokenizer.encode(*t, true).map_err(|e| ModelError::Tokenizer(e.to_string()))?;
        let mut ids = enc.get_ids().to_vec();
        ids.truncate(max);
        rows.push(ids);
    }
    let len = if fixed { max } else { rows.iter().map(Vec::len).max().unwrap_or(1).max(1) };
    let mut flat = Vec::with_capacity(rows.len() * len);
    for mut r in rows {
        r.resize(len, pad);
        flat.extend(r);
    }
    Ok(Tensor::from_vec(flat, (texts.len(), len), device)?)
}

impl ImageTextEmbedder for HfClipEmbedder {
    fn name(&self) -> &str {
        &self.name
    }
    fn dim(&self) -> usize {
        self.dim
    }
    fn embed_images(&self, images: &[&RgbImage]) -> Result<Vec<Vec<f32>>, ModelError> {
        let x = crate::image_prep::batch_nchw_normalised(
            images,
            self.image_size,
            CLIP_MEAN,
            CLIP_STD,
            &self.device,
        )?;
        unit_rows(&self.model.get_image_features(&x)?)
    }
    fn embed_texts(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, ModelError> {
        let ids = tokenize_padded(
            &self.tokenizer,
            texts,
            self.max_tokens,
            self.pad_id,
            false,
            &self.device,
        )?;
        unit_rows(&self.model.get_text_features(&ids)?)
    }
}
