//! The two model roles of AllDayNav (DESIGN.md sections 4-5).
//!
//! - [`ImageTextEmbedder`]: images and texts to unit vectors in one space (the paper's LLaVE):
//!   keyframe change, dedup, image-text alignment, reward similarity and gallery search.
//!   Implementations: the built-in [`SceneClipEmbedder`] (a small CNN image tower trained by
//!   the project plus the real all-MiniLM-L6-v2 text tower, frozen), and the real
//!   architectures [`HfClipEmbedder`] and [`HfSiglipEmbedder`] loaded from Hugging Face
//!   folders.
//! - [`Vlm`]: caption a frame, write instructions from captions, select a memory entry for
//!   an instruction with a confidence (the paper's Qwen3-VL). Implementations: the built-in
//!   [`BuiltinVlm`] for the simulator, the [`OpenAiVlm`] client for vLLM, Ollama or
//!   llama.cpp servers, and [`Qwen3VlLocal`] (candle-transformers' `qwen3_vl`).
//!
//! [`tiny`] writes random-weight checkpoints of every real architecture, so tests load them
//! through the same code as the real weights.

pub mod blas;
pub mod embedder;
mod error;
pub mod hf_clip;
mod hf_folder;
pub mod hf_siglip;
pub mod image_prep;
pub mod minilm;
pub mod nav;
pub mod optim;
pub mod policy;
pub mod policy_paper;
pub mod qwen3_vl;
pub mod scene_clip;
pub mod tiny;
pub mod trainable;
pub mod vlm;

pub use embedder::{ImageTextEmbedder, cosine, l2_normalise};
pub use error::ModelError;
pub use hf_clip::HfClipEmbedder;
pub use hf_folder::HfFolder;
pub use hf_siglip::HfSiglipEmbedder;
pub use minilm::{MINILM_DIM, MiniLm};
pub use qwen3_vl::Qwen3VlLocal;
pub use scene_clip::{SceneClip, SceneClipConfig, SceneClipEmbedder};
pub use vlm::{
    BuiltinVlm, InstructionCategory, MemoryChoice, OpenAiVlm, OpenAiVlmConfig, Selection,
    SelectorCalibration, Vlm, VlmFrame, VlmInstruction,
};

/// Where downloaded or trained models live: `$ALLDAYNAV_MODELS`, else
/// `$HOME/.cache/alldaynav/models` (scripts/setup.sh fills it).
pub fn models_dir() -> std::path::PathBuf {
    if let Some(dir) = std::env::var_os("ALLDAYNAV_MODELS") {
        return dir.into();
    }
    let home = std::env::var_os("HOME").unwrap_or_else(|| ".".into());
    std::path::Path::new(&home).join(".cache/alldaynav/models")
}

#[cfg(test)]
mod tests;

/// The repository root, for files the binary reads from the checkout (the shipped models,
/// scripts): `$ALLDAYNAV_REPO`; else the nearest folder at or above the current directory
/// that holds `data_samples/models`; else the checkout this was compiled in. Not only the
/// last: a shared target cache can serve a binary built in another checkout.
pub fn repo_root() -> std::path::PathBuf {
    if let Some(dir) = std::env::var_os("ALLDAYNAV_REPO") {
        return dir.into();
    }
    if let Ok(cwd) = std::env::current_dir() {
        for dir in cwd.ancestors() {
            if dir.join("data_samples/models").is_dir() && dir.join("Cargo.toml").is_file() {
                return dir.to_path_buf();
            }
        }
    }
    let compiled = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    compiled.canonicalize().unwrap_or(compiled)
}

/// The SceneClip folder a spec names (`scene-clip` is the shipped one, `scene-clip:DIR` any
/// other); `None` for other embedders.
pub fn scene_clip_dir(spec: &str) -> Option<std::path::PathBuf> {
    match spec.split_once(':').unwrap_or((spec, "")) {
        ("scene-clip", "") => Some(SceneClipEmbedder::default_dir()),
        ("scene-clip", dir) => Some(dir.into()),
        _ => None,
    }
}

/// An embedder from a spec: `scene-clip` (the shipped weights), `scene-clip:DIR`,
/// `clip:DIR` or `siglip:DIR`.
pub fn load_embedder(
    spec: &str,
    device: &candle_core::Device,
) -> Result<Box<dyn ImageTextEmbedder>, ModelError> {
    let (kind, path) = spec.split_once(':').unwrap_or((spec, ""));
    let dir = std::path::Path::new(path);
    if let Some(dir) = scene_clip_dir(spec) {
        return Ok(Box::new(SceneClipEmbedder::load(&dir, device)?));
    }
    Ok(match kind {
        "clip" if !path.is_empty() => Box::new(HfClipEmbedder::load(dir, device)?),
        "siglip" if !path.is_empty() => Box::new(HfSiglipEmbedder::load(dir, device)?),
        _ => {
            return Err(ModelError::Input(format!(
                "embedder `{spec}`: use scene-clip, scene-clip:DIR, clip:DIR or siglip:DIR"
            )));
        }
    })
}

/// A compute device from `cpu`, `cuda` or `cuda:N`. CUDA needs the `cuda` cargo feature
/// (`cargo build --features cuda`) and a GPU; without the feature the error says so.
pub fn device(spec: &str) -> Result<candle_core::Device, ModelError> {
    let ordinal = match spec {
        "cpu" => return Ok(candle_core::Device::Cpu),
        "cuda" => 0,
        s => match s.strip_prefix("cuda:").and_then(|n| n.parse::<usize>().ok()) {
            Some(n) => n,
            None => {
                return Err(ModelError::Input(format!("device `{spec}`: use cpu, cuda or cuda:N")));
            }
        },
    };
    candle_core::Device::new_cuda(ordinal).map_err(|e| {
        ModelError::Input(format!(
            "device `{spec}`: {e} (CUDA needs a GPU and a build with `--features cuda`)"
        ))
    })
}

/// A VLM from a spec: `builtin`, `openai:URL` (model from `ALLDAYNAV_VLM_MODEL`, key from
/// `OPENAI_API_KEY`) or `qwen3-vl:DIR`.
pub fn load_vlm(spec: &str, device: &candle_core::Device) -> Result<Box<dyn Vlm>, ModelError> {
    if spec == "builtin" {
        return Ok(Box::new(BuiltinVlm::new()));
    }
    if let Some(url) = spec.strip_prefix("openai:") {
        let mut cfg = OpenAiVlmConfig { base_url: url.to_string(), ..Default::default() };
        if let Ok(m) = std::env::var("ALLDAYNAV_VLM_MODEL") {
            cfg.model = m;
        }
        cfg.api_key = std::env::var("OPENAI_API_KEY").ok();
        return Ok(Box::new(OpenAiVlm::new(cfg)?));
    }
    if let Some(dir) = spec.strip_prefix("qwen3-vl:") {
        return Ok(Box::new(Qwen3VlLocal::load(std::path::Path::new(dir), device)?));
    }
    Err(ModelError::Input(format!(
        "VLM `{spec}`: use builtin, openai:http://HOST:PORT/v1 or qwen3-vl:DIR"
    )))
}
