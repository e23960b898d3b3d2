//! Hybrid goal retrieval (DESIGN.md section 4, "Retrieval" and "Hybrid goal"): the VLM picks
//! the memory entry an instruction asks for, with a confidence; the gallery is searched
//! instead when memory is empty, when it is sparse (with probability `max(0, 1 - |M| / 20)`)
//! or when the confidence is below 0.6 (not for an instruction about the robot's own past,
//! which no gallery image can show: `GoalConfig::keep_memory_for_own_past`). Gallery search
//! is by text through the embedder: the instruction's text embedding against the gallery
//! images' embeddings.

use alldaynav_lake::{Lake, Scan};
use alldaynav_models::ImageTextEmbedder;
use alldaynav_models::vlm::{MemoryChoice, Vlm};
use alldaynav_schemas::{GalleryRow, MemoryRow};
use arrow_array::{Array, Float32Array, StringArray};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::JobError;

/// Hybrid goal settings (the paper's constants).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GoalConfig {
    /// Below this selection confidence the gallery is used.
    pub min_confidence: f32,
    /// Memory size at which the sparse-memory fallback stops: `max(0, 1 - |M| / this)`.
    pub sparse_memory_size: f32,
    /// `Some(k)`: the VLM chooses among the `k` entries whose caption embeddings are nearest
    /// to the instruction's text embedding, not among the whole memory (the ReMEmbR-style
    /// baseline's retrieval). `None`: the whole memory (ours).
    pub caption_top_k: Option<usize>,
    /// Not in the paper: an instruction about the robot's own past ("where you were 5
    /// minutes ago": [`alldaynav_models::vlm::refers_to_own_past`]) keeps the memory's
    /// choice below `min_confidence`, since no gallery image can show that place (the
    /// paper's rule, `false`, sends it to the gallery, where it always fails).
    pub keep_memory_for_own_past: bool,
}

impl Default for GoalConfig {
    fn default() -> Self {
        Self {
            min_confidence: 0.6,
            sparse_memory_size: 20.0,
            caption_top_k: None,
            keep_memory_for_own_past: true,
        }
    }
}

/// Why the gallery was used (the `episodes.fallback_reason` values).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FallbackReason {
    EmptyMemory,
    SparseMemory,
    LowConfidence,
}

impl FallbackReason {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::EmptyMemory => "empty_memory",
            Self::SparseMemory => "sparse_memory",
            Self::LowConfidence => "low_confidence",
        }
    }
}

/// The memory as the selector sees it: one table version, captions and poses.
#[derive(Debug, Clone, Default)]
pub struct MemorySnapshot {
    pub version: u64,
    pub entries: Vec<MemoryRow>,
}

impl MemorySnapshot {
    /// Reads the memory table at `version` (latest when `None`).
    pub async fn read(lake: &Lake, version: Option<u64>) -> Result<Self, JobError> {
        let ds = lake.dataset("memory", version).await?;
        let version = ds.version().version;
        let mut entries = lake.read::<MemoryRow>(Some(version), &Scan::default()).await?;
        // Scan order is fragment order, which compaction changes: sort so that the selector
        // sees the same list for the same content.
        entries.sort_by(|a, b| a.entry_id.cmp(&b.entry_id));
        Ok(Self { version, entries })
    }

    pub fn choices(&self) -> Vec<MemoryChoice> {
        self.entries
            .iter()
            .map(|e| MemoryChoice { caption: e.caption.clone(), timestamp_micros: e.timestamp.0 })
            .collect()
    }
}

/// Where the goal came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GoalSource {
    Memory,
    Gallery,
    /// The explicit-map baseline's object map ([`crate::object_map`]).
    Map,
}

impl GoalSource {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Memory => "memory",
            Self::Gallery => "gallery",
            Self::Map => "map",
        }
    }
}

/// The chosen goal, with everything an episode row records about it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GoalChoice {
    pub source: GoalSource,
    /// Memory entry id or gallery id.
    pub goal_id: String,
    pub caption: String,
    /// The VLM's selection confidence (also when it was too low and the gallery was used).
    pub confidence: Option<f32>,
    pub fallback_reason: Option<FallbackReason>,
    /// The memory entry the VLM chose, when it chose one.
    pub memory_choice: Option<String>,
    /// Pose of the memory entry's image, when known.
    pub pose: Option<[f32; 3]>,
    /// Cosine of the instruction's text embedding to the gallery image, for gallery goals.
    pub gallery_similarity: Option<f32>,
    pub memory_size: usize,
    pub memory_version: u64,
    #[serde(skip)]
    pub image: Vec<u8>,
    pub image_format: String,
}

/// The hybrid goal retriever.
pub struct HybridGoalRetriever<'a> {
    pub lake: &'a Lake,
    pub vlm: &'a dyn Vlm,
    pub embedder: &'a dyn ImageTextEmbedder,
    pub config: GoalConfig,
}

impl HybridGoalRetriever<'_> {
    /// Chooses the goal for `instruction` at time `now_micros` from `memory`. Draws exactly
    /// one random number from `rng` whatever happens, so a run's RNG stream does not depend
    /// on the outcome.
    pub async fn choose(
        &self,
        instruction: &str,
        memory: &MemorySnapshot,
        now_micros: i64,
        rng: &mut impl Rng,
    ) -> Result<GoalChoice, JobError> {
        let n = memory.entries.len();
        let u: f32 = rng.random();
        let sparse = (1.0 - n as f32 / self.config.sparse_memory_size).max(0.0);
        if n == 0 {
            return self
                .gallery_goal(instruction, memory, None, None, FallbackReason::EmptyMemory)
                .await;
        }
        if u < sparse {
            return self
                .gallery_goal(instruction, memory, None, None, FallbackReason::SparseMemory)
                .await;
        }
        let candidates = match self.config.caption_top_k {
            Some(k) => self.caption_top_k(instruction, memory, k)?,
            None => (0..n).collect(),
        };
        let choices: Vec<MemoryChoice> = candidates
            .iter()
            .map(|&i| {
                let e = &memory.entries[i];
                MemoryChoice { caption: e.caption.clone(), timestamp_micros: e.timestamp.0 }
            })
            .collect();
        let sel = self.vlm.select(instruction, &choices, now_micros).await?;
        let entry = candidates.get(sel.index).map(|&i| &memory.entries[i]).ok_or_else(|| {
            JobError::Config(format!(
                "the VLM chose entry {} of {} offered",
                sel.index,
                candidates.len()
            ))
        })?;
        let own_past = self.config.keep_memory_for_own_past
            && alldaynav_models::vlm::refers_to_own_past(instruction);
        if sel.confidence < self.config.min_confidence && !own_past {
            return self
                .gallery_goal(
                    instruction,
                    memory,
                    Some(sel.confidence),
                    Some(entry.entry_id.clone()),
                    FallbackReason::LowConfidence,
                )
                .await;
        }
        let pose = match (entry.pose_x, entry.pose_y, entry.pose_yaw) {
            (Some(x), Some(y), Some(yaw)) => Some([x, y, yaw]),
            _ => None,
        };
        Ok(GoalChoice {
            source: GoalSource::Memory,
            goal_id: entry.entry_id.clone(),
            caption: entry.caption.clone(),
            confidence: Some(sel.confidence),
            fallback_reason: None,
            memory_choice: Some(entry.entry_id.clone()),
            pose,
            gallery_similarity: None,
            memory_size: n,
            memory_version: memory.version,
            image: entry.image.clone(),
            image_format: entry.image_format.clone(),
        })
    }

    /// Indices of the `k` entries whose caption embedding is nearest the instruction's text
    /// embedding, nearest first (ties by entry id, so the order is the content's).
    fn caption_top_k(
        &self,
        instruction: &str,
        memory: &MemorySnapshot,
        k: usize,
    ) -> Result<Vec<usize>, JobError> {
        let q = self.embedder.embed_texts(&[instruction])?.remove(0);
        let mut scored: Vec<(f32, usize)> = memory
            .entries
            .iter()
            .enumerate()
            .map(|(i, e)| (e.caption_embedding.0.iter().zip(&q).map(|(a, b)| a * b).sum(), i))
            .collect();
        scored.sort_by(|a, b| {
            b.0.total_cmp(&a.0)
                .then_with(|| memory.entries[a.1].entry_id.cmp(&memory.entries[b.1].entry_id))
        });
        Ok(scored.into_iter().take(k.max(1)).map(|(_, i)| i).collect())
    }

    async fn gallery_goal(
        &self,
        instruction: &str,
        memory: &MemorySnapshot,
        confidence: Option<f32>,
        memory_choice: Option<String>,
        reason: FallbackReason,
    ) -> Result<GoalChoice, JobError> {
        let (row, similarity) = search_gallery(self.lake, self.embedder, instruction).await?;
        Ok(GoalChoice {
            source: GoalSource::Gallery,
            goal_id: row.gallery_id,
            caption: row.caption,
            confidence,
            fallback_reason: Some(reason),
            memory_choice,
            pose: None,
            gallery_similarity: Some(similarity),
            memory_size: memory.entries.len(),
            memory_version: memory.version,
            image: row.image,
            image_format: row.image_format,
        })
    }
}

/// The gallery image nearest to the instruction's text embedding, and its cosine.
pub async fn search_gallery(
    lake: &Lake,
    embedder: &dyn ImageTextEmbedder,
    text: &str,
) -> Result<(GalleryRow, f32), JobError> {
    let q = embedder.embed_texts(&[text])?.remove(0);
    let batches = lake
        .nearest_columns("gallery", "embedding", &q, 1, None, false, None, Some(&["gallery_id"]))
        .await?;
    let hit = batches.iter().find(|b| b.num_rows() > 0).ok_or_else(|| {
        JobError::Config(
            "the gallery table is empty: run `alldaynav gallery load` (it loads \
             data_samples/gallery)"
                .into(),
        )
    })?;
    let id = hit
        .column_by_name("gallery_id")
        .and_then(|c| c.as_any().downcast_ref::<StringArray>())
        .map(|c| c.value(0).to_string())
        .ok_or_else(|| JobError::Config("gallery search returned no gallery_id".into()))?;
    let distance = hit
        .column_by_name("_distance")
        .and_then(|c| c.as_any().downcast_ref::<Float32Array>())
        .filter(|c| !c.is_empty())
        .map(|c| c.value(0))
        .unwrap_or(1.0);
    let escaped = alldaynav_lake::sql_string(&id);
    let row = lake
        .read::<GalleryRow>(None, &Scan::default().filter(format!("gallery_id = {escaped}")))
        .await?
        .into_iter()
        .next()
        .ok_or_else(|| {
            JobError::Config(format!("gallery item `{id}` vanished during the search"))
        })?;
    Ok((row, 1.0 - distance))
}
