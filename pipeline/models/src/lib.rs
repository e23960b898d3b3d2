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

pub mod embedder;
mod error;
pub mod hf_clip;
mod hf_folder;
pub mod hf_siglip;
pub mod image_prep;
pub mod minilm;
pub mod qwen3_vl;
pub mod scene_clip;
pub mod tiny;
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
    VlmFrame, VlmInstruction, Vlm,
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
