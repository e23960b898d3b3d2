//! Qwen3-VL (candle-transformers `qwen3_vl`, the paper's VLM) loaded from a Hugging Face
//! folder, with greedy decoding, as a [`Vlm`].
//!
//! Two things follow from candle's implementation: it keeps its KV cache inside the model
//! with no reset, so each request builds a fresh model from the loaded tensors (cheap: the
//! tensors are shared); and it applies no causal mask to a multi-token forward, so text is
//! fed one token at a time (causal through the cache) and only the image's placeholder span
//! goes in one forward, with its pixels.

use std::collections::HashMap;
use std::path::Path;

use async_trait::async_trait;
use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::qwen3_vl::{Config, Qwen3VLModel};
use image::RgbImage;
use tokenizers::Tokenizer;

use crate::vlm::prompts;
use crate::{HfFolder, MemoryChoice, ModelError, Selection, Vlm, VlmFrame, VlmInstruction};

/// Qwen3-VL's pixel normalisation.
const MEAN: [f32; 3] = [0.5; 3];
const STD: [f32; 3] = [0.5; 3];

pub struct Qwen3VlLocal {
    cfg: Config,
    tensors: HashMap<String, Tensor>,
    tokenizer: Tokenizer,
    device: Device,
    /// Images are resized to at most this many pixels (Qwen's processor default is
    /// 256 x 28 x 28 "min" to 16384 x 28 x 28 "max"; a robot frame needs few).
    pub max_pixels: u32,
    pub max_new_tokens: usize,
    special: Specials,
    name: String,
}

impl std::fmt::Debug for Qwen3VlLocal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Qwen3VlLocal").field("name", &self.name).finish()
    }
}

#[derive(Debug, Clone, Copy)]
struct Specials {
    im_start: u32,
    im_end: u32,
    vision_start: u32,
    vision_end: u32,
    image_pad: u32,
}

/// What greedy decoding produced: the text and each generated token with its probability.
#[derive(Debug, Clone)]
pub struct Generation {
    pub text: String,
    pub tokens: Vec<(u32, f32)>,
}

impl Qwen3VlLocal {
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let folder = HfFolder::open(
            dir,
            "download Qwen/Qwen3-VL-8B-Instruct (config.json, model*.safetensors, \
             tokenizer.json) on a machine with hub access and copy the folder here, or serve it \
             with vLLM and use --vlm openai:URL",
        )?;
        let cfg: Config = folder.config()?;
        let tensors = folder.tensors(device)?;
        // Build once to check every weight is there and has the right shape.
        Qwen3VLModel::new(&cfg, VarBuilder::from_tensors(tensors.clone(), DType::F32, device))
            .map_err(|e| ModelError::Invalid {
                path: dir.display().to_string(),
                reason: format!("weights do not match config.json: {e}"),
            })?;
        let tokenizer = folder.tokenizer()?;
        let id = |t: &str| {
            tokenizer.token_to_id(t).ok_or_else(|| ModelError::Invalid {
                path: dir.display().to_string(),
                reason: format!("tokenizer.json has no `{t}` token"),
            })
        };
        let special = Specials {
            im_start: id("<|im_start|>")?,
            im_end: id("<|im_end|>")?,
            vision_start: cfg.vision_start_token_id,
            vision_end: cfg.vision_end_token_id,
            image_pad: cfg.image_token_id,
        };
        Ok(Self {
            cfg,
            tensors,
            tokenizer,
            device: device.clone(),
            max_pixels: 448 * 448,
            max_new_tokens: 256,
            special,
            name: format!("qwen3-vl:{}", dir.file_name().unwrap_or_default().to_string_lossy()),
        })
    }

    fn fresh_model(&self) -> Result<Qwen3VLModel, ModelError> {
        let vb = VarBuilder::from_tensors(self.tensors.clone(), DType::F32, &self.device);
        Ok(Qwen3VLModel::new(&self.cfg, vb)?)
    }

    fn encode(&self, text: &str) -> Result<Vec<u32>, ModelError> {
        Ok(self
            .tokenizer
            .encode(text, false)
            .map_err(|e| ModelError::Tokenizer(e.to_string()))?
            .get_ids()
            .to_vec())
    }

    /// Pixel patches in Qwen's processor order and the (1, gh, gw) grid.
    fn patches(&self, img: &RgbImage) -> Result<(Tensor, Tensor, usize), ModelError> {
        let v = &self.cfg.vision_config;
        let (p, m, t) = (v.patch_size, v.spatial_merge_size, v.temporal_patch_size);
        let factor = (p * m) as f32;
        let (w0, h0) = (img.width() as f32, img.height() as f32);
        let scale = ((self.max_pixels as f32) / (w0 * h0)).sqrt().min(1.0);
        let w = (((w0 * scale) / factor).floor().max(1.0) * factor) as usize;
        let h = (((h0 * scale) / factor).floor().max(1.0) * factor) as usize;
        let x = crate::image_prep::batch_nchw_normalised_rect(
            &[img],
            w as u32,
            h as u32,
            MEAN,
            STD,
            &self.device,
        )?; // (1, C, H, W)
        let c = 3;
        let (gh, gw) = (h / p, w / p);
        let x = x.repeat((t, 1, 1, 1))?; // (T, C, H, W): a still image is two equal frames
        let x = x
            .reshape(&[1, t, c, gh / m, m, p, gw / m, m, p][..])?
            .permute(vec![0, 3, 6, 4, 7, 2, 1, 5, 8])?
            .contiguous()?
            .reshape((gh * gw, c * t * p * p))?;
        let grid = Tensor::new(&[[1u32, gh as u32, gw as u32]], &self.device)?;
        Ok((x, grid, gh * gw / (m * m)))
    }

    /// Greedy decoding of a chat turn: system, user (image first when given), assistant.
    pub fn generate(
        &self,
        system: &str,
        user: &str,
        image: Option<&RgbImage>,
        max_new_tokens: usize,
    ) -> Result<Generation, ModelError> {
        let s = self.special;
        let model = self.fresh_model()?;
        let mut before = vec![s.im_start];
        before.extend(self.encode(&format!("system\n{system}"))?);
        before.push(s.im_end);
        before.extend(self.encode("\n")?);
        before.push(s.im_start);
        before.extend(self.encode("user\n")?);
        let mut after = Vec::new();
        let image_part = match image {
            Some(img) => {
                before.push(s.vision_start);
                after.push(s.vision_end);
                Some(self.patches(img)?)
            }
            None => None,
        };
        after.extend(self.encode(user)?);
        after.push(s.im_end);
        after.extend(self.encode("\n")?);
        after.push(s.im_start);
        after.extend(self.encode("assistant\n")?);

        let mut offset = 0usize;
        let mut logits = None;
        let step = |model: &Qwen3VLModel, id: u32, offset: usize| -> Result<Tensor, ModelError> {
            let ids = Tensor::new(&[[id]], &self.device)?;
            Ok(model.forward(
                &ids,
                None,
                None,
                None,
                None,
                vec![1],
                vec![vec![]],
                vec![vec![]],
                &[offset],
            )?)
        };
        for id in &before {
            logits = Some(step(&model, *id, offset)?);
            offset += 1;
        }
        if let Some((pixels, grid, n)) = image_part {
            let ids = Tensor::new(vec![s.image_pad; n], &self.device)?.unsqueeze(0)?;
            logits = Some(model.forward(
                &ids,
                Some(pixels),
                None,
                Some(grid),
                None,
                vec![n],
                vec![vec![(0, n)]],
                vec![vec![]],
                &[offset],
            )?);
            offset += n;
        }
        for id in &after {
            logits = Some(step(&model, *id, offset)?);
            offset += 1;
        }
        let mut tokens = Vec::new();
        let mut logits = logits.ok_or_else(|| ModelError::Input("an empty prompt".into()))?;
        for _ in 0..max_new_tokens {
            let probs = candle_nn::ops::softmax_last_dim(&logits.to_dtype(DType::F32)?)?.i(0)?;
            let id = probs.argmax(0)?.to_scalar::<u32>()?;
            let p = probs.i(id as usize)?.to_scalar::<f32>()?;
            if id == s.im_end {
                break;
            }
            tokens.push((id, p));
            logits = step(&model, id, offset)?;
            offset += 1;
        }
        let ids: Vec<u32> = tokens.iter().map(|t| t.0).collect();
        let text =
            self.tokenizer.decode(&ids, true).map_err(|e| ModelError::Tokenizer(e.to_string()))?;
        Ok(Generation { text, tokens })
    }

    /// The probability of the generated tokens covering `span` of the decoded text.
    fn span_probability(&self, g: &Generation, span: std::ops::Range<usize>) -> f32 {
        let mut at = 0usize;
        let mut p = 1.0f32;
        for (id, prob) in &g.tokens {
            let piece = self.tokenizer.decode(&[*id], true).unwrap_or_default();
            let end = at + piece.len();
            if end > span.start && at < span.end {
                p *= prob;
            }
            at = end;
        }
        p
    }
}

fn decode_image(bytes: &[u8]) -> Result<RgbImage, ModelError> {
    Ok(image::load_from_memory(bytes)?.to_rgb8())
}

#[async_trait]
impl Vlm for Qwen3VlLocal {
    fn name(&self) -> &str {
        &self.name
    }

    async fn caption(&self, frame: &VlmFrame) -> Result<String, ModelError> {
        let img = decode_image(&frame.image)?;
        let g = self.generate(prompts::CAPTION_SYSTEM, prompts::CAPTION_USER, Some(&img), 96)?;
        Ok(g.text.trim().to_string())
    }

    async fn generate_instructions(
        &self,
        captions: &[String],
        n: usize,
    ) -> Result<Vec<VlmInstruction>, ModelError> {
        let g = self.generate(
            prompts::INSTRUCTIONS_SYSTEM,
            &prompts::instructions_prompt(captions, n),
            None,
            self.max_new_tokens.max(32 * n),
        )?;
        prompts::parse_instructions(&g.text, n)
    }

    async fn select(
        &self,
        instruction: &str,
        entries: &[MemoryChoice],
        now_micros: i64,
    ) -> Result<Selection, ModelError> {
        prompts::require_entries(entries)?;
        let g = self.generate(
            prompts::SELECT_SYSTEM,
            &prompts::select_prompt(instruction, entries, now_micros),
            None,
            16,
        )?;
        let (index, span) = prompts::parse_select(&g.text, entries.len())?;
        Ok(Selection { index, confidence: self.span_probability(&g, span) })
    }
}
