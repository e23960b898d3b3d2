//! SigLIP (candle-transformers `siglip`) from a Hugging Face folder, as an
//! [`ImageTextEmbedder`].

use std::path::Path;

use candle_core::{DType, Device};
use candle_transformers::models::siglip::{Config, Model};
use image::RgbImage;
use tokenizers::Tokenizer;

use crate::embedder::unit_rows;
use crate::hf_clip::tokenize_padded;
use crate::{HfFolder, ImageTextEmbedder, ModelError};

/// A SigLIP checkpoint (google/siglip-*, or any folder of that architecture).
pub struct HfSiglipEmbedder {
    model: Model,
    tokenizer: Tokenizer,
    cfg: Config,
    device: Device,
    name: String,
}

impl std::fmt::Debug for HfSiglipEmbedder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HfSiglipEmbedder").field("name", &self.name).finish()
    }
}

impl HfSiglipEmbedder {
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let folder = HfFolder::open(
            dir,
            "download a SigLIP checkpoint (config.json, model.safetensors, tokenizer.json) on a \
             machine with hub access and copy the folder here",
        )?;
        let cfg: Config = folder.config()?;
        let model = Model::new(&cfg, folder.weights(DType::F32, device)?).map_err(|e| {
            ModelError::Invalid {
                path: dir.display().to_string(),
                reason: format!("weights do not match config.json: {e}"),
            }
        })?;
        let tokenizer = folder.tokenizer()?;
        Ok(Self {
            model,
            tokenizer,
            cfg,
            device: device.clone(),
            name: format!("siglip:{}", dir.file_name().unwrap_or_default().to_string_lossy()),
        })
    }
}

impl ImageTextEmbedder for HfSiglipEmbedder {
    fn name(&self) -> &str {
        &self.name
    }
    fn dim(&self) -> usize {
        self.cfg.text_config.hidden_size
    }
    fn embed_images(&self, images: &[&RgbImage]) -> Result<Vec<Vec<f32>>, ModelError> {
        let x = crate::image_prep::batch_nchw_normalised(
            images,
            self.cfg.vision_config.image_size as u32,
            [0.5; 3],
            [0.5; 3],
            &self.device,
        )?;
        unit_rows(&self.model.get_image_features(&x)?)
    }
    fn embed_texts(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, ModelError> {
        // SigLIP was trained on text padded to the full length, and pools the last position.
        let t = &self.cfg.text_config;
        let ids = tokenize_padded(
            &self.tokenizer,
            texts,
            t.max_position_embeddings,
            t.pad_token_id,
            true,
            &self.device,
        )?;
        unit_rows(&self.model.get_text_features(&ids)?)
    }
}
