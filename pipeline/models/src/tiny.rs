//! Tiny random-weight checkpoints of the real architectures, written as Hugging Face folders
//! (config.json, model.safetensors, tokenizer.json), so tests load them through exactly the
//! code that loads real weights. Deterministic for a seed.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokenizers::models::wordlevel::WordLevel;
use tokenizers::pre_tokenizers::whitespace::Whitespace;
use tokenizers::processors::template::TemplateProcessing;
use tokenizers::{Tokenizer, normalizers::Lowercase};

use crate::ModelError;

/// The words every tiny tokenizer knows (enough for the tests' captions and instructions).
pub const TINY_WORDS: &[&str] = &[
    "a",
    "the",
    "red",
    "blue",
    "green",
    "white",
    "black",
    "grey",
    "yellow",
    "brown",
    "sofa",
    "chair",
    "table",
    "bed",
    "lamp",
    "plant",
    "sink",
    "fridge",
    "tv",
    "desk",
    "kitchen",
    "bedroom",
    "bathroom",
    "office",
    "hallway",
    "living",
    "room",
    "go",
    "to",
    "in",
    "on",
    "left",
    "right",
    "ahead",
    "near",
    "of",
    "and",
    "with",
    "is",
    "0",
    "1",
    "2",
    "3",
    "4",
    "5",
    "6",
    "7",
    "8",
    "9",
    "{",
    "}",
    "\"",
    ":",
    ",",
    "index",
    "caption",
    "instructions",
    "text",
    "category",
    ".",
];

fn io(path: &Path, e: impl std::fmt::Display) -> ModelError {
    ModelError::Invalid { path: path.display().to_string(), reason: e.to_string() }
}

/// A word-level tokenizer: `first` specials (ids 0..), `[UNK]`, [`TINY_WORDS`], then `last`
/// specials; `template` wraps every sequence, e.g. `("[CLS]", "[SEP]")` (either may be "").
pub fn word_tokenizer(
    first: &[&str],
    last: &[&str],
    template: Option<(&str, &str)>,
) -> Result<Tokenizer, ModelError> {
    let err = |e: tokenizers::Error| ModelError::Tokenizer(e.to_string());
    let mut vocab: HashMap<String, u32> = HashMap::new();
    for w in first.iter().chain(["[UNK]"].iter()).chain(TINY_WORDS.iter()).chain(last.iter()) {
        let next = vocab.len() as u32;
        vocab.entry(w.to_string()).or_insert(next);
    }
    let model = WordLevel::builder()
        .vocab(vocab.clone().into_iter().collect())
        .unk_token("[UNK]".into())
        .build()
        .map_err(err)?;
    let mut tok = Tokenizer::new(model);
    tok.with_normalizer(Some(Lowercase)).map_err(err)?;
    tok.with_pre_tokenizer(Some(Whitespace {}));
    if let Some((start, end)) = template {
        let specials: Vec<(String, u32)> = [start, end]
            .iter()
            .filter(|s| !s.is_empty())
            .map(|s| (s.to_string(), vocab[*s]))
            .collect();
        let post = TemplateProcessing::builder()
            .try_single(format!("{start} $A {end}").trim())
            .map_err(|e| ModelError::Tokenizer(e.to_string()))?
            .special_tokens(specials)
            .build()
            .map_err(|e| ModelError::Tokenizer(e.to_string()))?;
        tok.with_post_processor(Some(post));
    }
    Ok(tok)
}

/// Vocabulary size of a tokenizer made by [`word_tokenizer`].
pub fn vocab_size(tok: &Tokenizer) -> usize {
    tok.get_vocab_size(true)
}

/// Overwrites every variable of `vm` but those named in `keep` with seeded values: norm
/// gains near 1, biases near 0, matrices uniform in +-1/sqrt(fan_in) (PyTorch's default for
/// linear layers). Variables are visited in name order, so a seed gives one set of weights
/// (candle's own initialisers draw from an unseeded generator).
pub fn randomise(vm: &VarMap, seed: u64, keep: &[&str]) -> Result<(), ModelError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let data = vm.data().lock().unwrap_or_else(|p| p.into_inner());
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names.into_iter().filter(|n| !keep.contains(&n.as_str())) {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let fan_in = dims.last().copied().unwrap_or(1).max(1) as f32;
        let values: Vec<f32> = if dims.len() <= 1 && !name.ends_with("bias") {
            (0..n).map(|_| 1.0 + rng.random_range(-0.1..0.1)).collect()
        } else if name.ends_with("bias") {
            (0..n).map(|_| rng.random_range(-0.02..0.02)).collect()
        } else {
            let a = 1.0 / fan_in.sqrt();
            (0..n).map(|_| rng.random_range(-a..a)).collect()
        };
        let t = Tensor::from_vec(values, dims.as_slice(), var.device())?.to_dtype(var.dtype())?;
        var.set(&t)?;
    }
    Ok(())
}

/// Builds a model through `build` on a fresh VarMap (which creates every parameter under
/// its checkpoint name), randomises it and writes the folder.
pub fn write_checkpoint<M>(
    dir: &Path,
    config: &serde_json::Value,
    tokenizer: &Tokenizer,
    seed: u64,
    build: impl FnOnce(VarBuilder<'_>) -> candle_core::Result<M>,
) -> Result<(), ModelError> {
    std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    build(vb).map_err(|e| io(dir, format!("building the tiny model: {e}")))?;
    randomise(&vm, seed, &[])?;
    vm.save(dir.join("model.safetensors"))?;
    let cfg = serde_json::to_string_pretty(config).map_err(|e| io(dir, e))?;
    std::fs::write(dir.join("config.json"), cfg).map_err(|e| ModelError::io(dir, e))?;
    tokenizer.save(dir.join("tokenizer.json"), true).map_err(|e| io(dir, e))?;
    Ok(())
}

/// A 2-layer BERT sentence encoder (the all-MiniLM-L6-v2 architecture, 32 wide).
pub fn write_tiny_bert(dir: &Path, seed: u64) -> Result<(), ModelError> {
    let tok = word_tokenizer(&["[PAD]", "[CLS]", "[SEP]"], &[], Some(("[CLS]", "[SEP]")))?;
    let config = serde_json::json!({
        "architectures": ["BertModel"], "model_type": "bert",
        "vocab_size": vocab_size(&tok), "hidden_size": 32, "num_hidden_layers": 2,
        "num_attention_heads": 4, "intermediate_size": 64, "hidden_act": "gelu",
        "hidden_dropout_prob": 0.0, "attention_probs_dropout_prob": 0.0,
        "max_position_embeddings": 64, "type_vocab_size": 2, "initializer_range": 0.02,
        "layer_norm_eps": 1e-12, "pad_token_id": 0, "position_embedding_type": "absolute",
    });
    let cfg: candle_transformers::models::bert::Config =
        serde_json::from_value(config.clone()).map_err(|e| io(dir, e))?;
    write_checkpoint(dir, &config, &tok, seed, |vb| {
        candle_transformers::models::bert::BertModel::load(vb, &cfg)
    })
}

/// A 2-layer CLIP (ViT, patch 8 on 32 x 32 images; 32 wide; quick_gelu as OpenAI's).
pub fn write_tiny_clip(dir: &Path, seed: u64) -> Result<(), ModelError> {
    // CLIP pools at the largest token id, which must be end-of-text: it goes last.
    let tok = word_tokenizer(
        &["<|startoftext|>"],
        &["<|endoftext|>"],
        Some(("<|startoftext|>", "<|endoftext|>")),
    )?;
    let n = vocab_size(&tok) as u32;
    let tower = |vocab: Option<usize>| {
        let mut t = serde_json::json!({
            "hidden_size": 32, "intermediate_size": 64, "num_attention_heads": 4,
            "num_hidden_layers": 2, "hidden_act": "quick_gelu",
        });
        if let Some(v) = vocab {
            t["vocab_size"] = v.into();
            t["max_position_embeddings"] = 16.into();
        } else {
            t["image_size"] = 32.into();
            t["patch_size"] = 8.into();
            t["num_channels"] = 3.into();
        }
        t
    };
    let config = serde_json::json!({
        "architectures": ["CLIPModel"], "model_type": "clip",
        "text_config": tower(Some(n as usize)), "vision_config": tower(None),
        "projection_dim": 24, "logit_scale_init_value": 2.6592,
    });
    let folder_cfg = crate::hf_clip::candle_config(&config, dir)?;
    write_checkpoint(dir, &config, &tok, seed, |vb| {
        candle_transformers::models::clip::ClipModel::new(vb, &folder_cfg)
    })
}

/// A 2-layer SigLIP (patch 8 on 32 x 32 images, 32 wide, text padded to 16).
pub fn write_tiny_siglip(dir: &Path, seed: u64) -> Result<(), ModelError> {
    let tok = word_tokenizer(&["<pad>", "</s>"], &[], Some(("", "</s>")))?;
    let config = serde_json::json!({
        "architectures": ["SiglipModel"], "model_type": "siglip",
        "text_config": {
            "vocab_size": vocab_size(&tok), "hidden_size": 32, "intermediate_size": 64,
            "num_hidden_layers": 2, "num_attention_heads": 4, "max_position_embeddings": 16,
            "pad_token_id": 0, "eos_token_id": 1, "bos_token_id": 1,
        },
        "vision_config": {
            "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2,
            "num_attention_heads": 4, "image_size": 32, "patch_size": 8, "num_channels": 3,
        },
    });
    let cfg: candle_transformers::models::siglip::Config =
        serde_json::from_value(config.clone()).map_err(|e| io(dir, e))?;
    write_checkpoint(dir, &config, &tok, seed, |vb| {
        candle_transformers::models::siglip::Model::new(&cfg, vb)
    })
}

/// A Qwen3-VL with a 1-block vision tower (patch 4, merge 2) and a 2-layer text model, 32
/// wide, with the chat special tokens in its tokenizer.
pub fn write_tiny_qwen3_vl(dir: &Path, seed: u64) -> Result<(), ModelError> {
    let specials = [
        "<|endoftext|>",
        "<|im_start|>",
        "<|im_end|>",
        "<|vision_start|>",
        "<|vision_end|>",
        "<|image_pad|>",
        "<|video_pad|>",
    ];
    let tok = word_tokenizer(&specials, &[], None)?;
    let id = |t: &str| tok.token_to_id(t).unwrap_or(0);
    let config = serde_json::json!({
        "architectures": ["Qwen3VLForConditionalGeneration"], "model_type": "qwen3_vl",
        "image_token_id": id("<|image_pad|>"), "video_token_id": id("<|video_pad|>"),
        "vision_start_token_id": id("<|vision_start|>"),
        "vision_end_token_id": id("<|vision_end|>"),
        "text_config": {
            "head_dim": 8, "vocab_size": vocab_size(&tok), "hidden_size": 32,
            "intermediate_size": 64, "num_hidden_layers": 2, "num_attention_heads": 4,
            "num_key_value_heads": 2, "hidden_act": "silu", "max_position_embeddings": 512,
            "rms_norm_eps": 1e-6, "tie_word_embeddings": false, "rope_theta": 10000.0,
            "sliding_window": null,
        },
        "vision_config": {
            "depth": 1, "hidden_size": 16, "out_hidden_size": 32, "hidden_act": "gelu_pytorch_tanh",
            "intermediate_size": 32, "num_heads": 2, "in_chans": 3, "patch_size": 4,
            "spatial_merge_size": 2, "temporal_patch_size": 2, "num_position_embeddings": 16,
            "deepstack_visual_indexes": [],
        },
    });
    let cfg: candle_transformers::models::qwen3_vl::Config =
        serde_json::from_value(config.clone()).map_err(|e| io(dir, e))?;
    write_checkpoint(dir, &config, &tok, seed, |vb| {
        candle_transformers::models::qwen3_vl::Qwen3VLModel::new(&cfg, vb)
    })
}
