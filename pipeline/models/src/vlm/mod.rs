//! The VLM role: caption a frame, write navigation instructions from captions, and select the
//! memory entry an instruction refers to, with a confidence.

mod builtin;
mod lexicon;
mod openai;
pub(crate) mod prompts;

use async_trait::async_trait;
use serde::{Deserialize, Serialize};

pub use builtin::{
    BuiltinVlm, ScoreFeatures, SelectorCalibration, caption_from_meta, refers_to_own_past,
};
pub use openai::{OpenAiVlm, OpenAiVlmConfig};

use crate::ModelError;

/// A frame to caption: the image (JPEG or PNG bytes, as stored in the lake) and, for
/// simulator frames, the renderer's ground truth of what it shows.
#[derive(Debug, Clone)]
pub struct VlmFrame {
    pub image: Vec<u8>,
    pub meta: Option<alldaynav_sim::render::RenderMeta>,
}

/// The paper's five instruction categories.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InstructionCategory {
    /// "go to the red sofa"
    Object,
    /// "I need to wash my hands"
    Functional,
    /// "the room with the large window"
    Spatial,
    /// "a quiet place to read"
    Compositional,
    /// "the place seen at the start"
    Temporal,
}

impl InstructionCategory {
    pub const ALL: [Self; 5] =
        [Self::Object, Self::Functional, Self::Spatial, Self::Compositional, Self::Temporal];

    /// The name stored in the lake's `instructions.category` column.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Object => "object",
            Self::Functional => "functional",
            Self::Spatial => "spatial",
            Self::Compositional => "compositional",
            Self::Temporal => "temporal",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        let s = s.trim().to_ascii_lowercase();
        Self::ALL.into_iter().find(|c| {
            s == c.as_str()
                || (*c == Self::Object && (s == "object-centric" || s == "object_centric"))
        })
    }
}

/// One generated instruction.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct VlmInstruction {
    pub category: InstructionCategory,
    pub text: String,
}

/// A memory entry as the selector sees it: its caption and when it was seen.
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryChoice {
    pub caption: String,
    pub timestamp_micros: i64,
}

/// The selector's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Selection {
    /// Index into the entries given.
    pub index: usize,
    /// In [0, 1]: the probability the model gave its choice.
    pub confidence: f32,
}

/// The VLM role. Async because the real models sit behind HTTP servers.
#[async_trait]
pub trait Vlm: Send + Sync {
    /// A short name recorded in the lake (`memory.captioner`, `instructions.writer`).
    fn name(&self) -> &str;
    async fn caption(&self, frame: &VlmFrame) -> Result<String, ModelError>;
    async fn generate_instructions(
        &self,
        captions: &[String],
        n: usize,
    ) -> Result<Vec<VlmInstruction>, ModelError>;
    async fn select(
        &self,
        instruction: &str,
        entries: &[MemoryChoice],
        now_micros: i64,
    ) -> Result<Selection, ModelError>;
}
