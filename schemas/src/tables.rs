//! The lake's tables (DESIGN.md section 3). Ids are strings built from the run id and a
//! sequence number, so that the same seed gives the same ids.

use crate::lake_table;
use crate::{Embedding, TimestampMicros, Waypoints};

lake_table! {
    /// One lifelong run, ingest or sample generation.
    RunRow, table = "runs", version = 1, {
        /// Unique id of the run.
        run_id: String,
        /// lifelong | ingest | sample | eval | replay
        kind: String,
        /// Wall-clock start of the run.
        started_at: TimestampMicros,
        /// Root seed; every RNG of the run is derived from it.
        seed: i64,
        /// Resolved configuration as JSON.
        config_json: String,
        /// Version of the code that ran (crate version and git revision when known).
        code_version: String,
        /// Scene name or path for simulator runs.
        scene: Option<String>,
        /// Where frames came from: sim | mcap:<file> | bridge:<session>
        source: String,
    }
}

lake_table! {
    /// One RGB frame seen by the agent.
    ObservationRow, table = "observations", version = 1, {
        /// Unique id of the frame.
        obs_id: String,
        run_id: String,
        /// Episode the frame belongs to (null for ingested logs without episodes).
        episode_id: Option<String>,
        /// Step within the episode (or frame index in a log).
        step: i64,
        /// Capture time (simulated or recorded).
        t: TimestampMicros,
        /// Pose x in metres, null when unknown.
        pose_x: Option<f32>,
        /// Pose y in metres, null when unknown.
        pose_y: Option<f32>,
        /// Heading in radians, null when unknown.
        pose_yaw: Option<f32>,
        /// sim | odometry | pose_stamped | interpolated | none
        pose_source: String,
        /// Encoded image bytes, kept as recorded.
        image: Vec<u8>,
        /// jpeg | png
        image_format: String,
        width: i32,
        height: i32,
        /// Image embedding from the lake's embedder, null until computed.
        embedding: Option<Embedding>,
        /// Collision flag reported with the frame.
        collision: bool,
    }
}

lake_table! {
    /// One environment step (s, a, r, s').
    TransitionRow, table = "transitions", version = 1, {
        transition_id: String,
        run_id: String,
        episode_id: String,
        step: i64,
        /// Observation before the action.
        obs_id: String,
        /// Observation after the action.
        next_obs_id: String,
        /// Goal image id (memory entry or gallery item).
        goal_id: String,
        /// 8 waypoints (dx, dy, dtheta), normalised to [-1, 1].
        action: Waypoints,
        /// Whether the policy chose to stop.
        stop: bool,
        /// Total reward: the sum of the four parts below.
        reward: f32,
        /// +10 when stopping with sim >= 0.75.
        reward_success: f32,
        /// +2 the first time sim passes 0.5, 0.6 and 0.7.
        reward_progress: f32,
        /// -0.01 per step.
        reward_step: f32,
        /// -0.1 per collision.
        reward_collision: f32,
        /// cos(e_t, e_goal) after the step.
        similarity: f32,
        done: bool,
        success: bool,
        collision: bool,
        /// Checkpoint version of the policy that acted.
        policy_version: i64,
    }
}

lake_table! {
    /// A candidate keyframe: a sampled frame whose embedding changed enough.
    KeyframeRow, table = "keyframes", version = 1, {
        keyframe_id: String,
        run_id: String,
        obs_id: String,
        step: i64,
        t: TimestampMicros,
        /// 1 - cos(e_t, e_last keyframe).
        change_score: f32,
        embedding: Embedding,
    }
}

lake_table! {
    /// A memory entry (the vector table searched for dedup and retrieval).
    MemoryRow, table = "memory", version = 1, {
        entry_id: String,
        image: Vec<u8>,
        image_format: String,
        /// VLM caption d_j, kept when the image is replaced.
        caption: String,
        /// When the entry's image was seen.
        timestamp: TimestampMicros,
        /// Image embedding e_j (unit length).
        embedding: Embedding,
        /// Caption text embedding E_txt(d_j) (unit length).
        caption_embedding: Embedding,
        pose_x: Option<f32>,
        pose_y: Option<f32>,
        pose_yaw: Option<f32>,
        /// Observation the current image came from.
        source_obs_id: String,
        /// Times the image was replaced.
        revision: i64,
    }
}

lake_table! {
    /// One memory decision, with the numbers that decided it.
    MemoryEventRow, table = "memory_events", version = 2, {
        event_id: String,
        run_id: String,
        t: TimestampMicros,
        /// insert | replace | skip_duplicate | skip_worse | reject
        kind: String,
        /// Entry inserted, replaced or matched.
        entry_id: Option<String>,
        /// Candidate keyframe's observation.
        obs_id: String,
        /// Max cosine of the candidate to memory (null when memory was empty).
        similarity: Option<f32>,
        /// e_new . E_txt(d_j)
        align_new: Option<f32>,
        /// e_j . E_txt(d_j)
        align_old: Option<f32>,
        /// Memory table version the decision read.
        memory_version: i64,
        /// Why a candidate was rejected (kind = reject): an image that does not decode, a
        /// zero or non-finite embedding, a VLM error. Null otherwise.
        reason: Option<String>,
    }
}

/// What a memory decision did: the values of `memory_events.kind` (stored as text, so SQL
/// over the lake reads them as written).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum MemoryEventKind {
    /// A new entry.
    Insert,
    /// An entry's image replaced by a better-aligned view of the same place.
    Replace,
    /// The same place, and no better a view.
    SkipDuplicate,
    /// A near match whose view aligns worse with the entry's caption.
    SkipWorse,
    /// A candidate that could not be decided (`reason` says why).
    Reject,
}

impl MemoryEventKind {
    pub const ALL: [Self; 5] =
        [Self::Insert, Self::Replace, Self::SkipDuplicate, Self::SkipWorse, Self::Reject];

    pub fn as_str(self) -> &'static str {
        match self {
            Self::Insert => "insert",
            Self::Replace => "replace",
            Self::SkipDuplicate => "skip_duplicate",
            Self::SkipWorse => "skip_worse",
            Self::Reject => "reject",
        }
    }
}

impl std::fmt::Display for MemoryEventKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for MemoryEventKind {
    type Err = crate::SchemaError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL.into_iter().find(|k| k.as_str() == s).ok_or_else(|| {
            crate::SchemaError::UnknownValue {
                table: <MemoryEventRow as crate::LakeRow>::TABLE.into(),
                column: "kind".into(),
                found: s.into(),
                known: Self::ALL.map(Self::as_str).join(", "),
            }
        })
    }
}

impl MemoryEventRow {
    /// The decision's kind; an error naming the value for one this build does not know.
    pub fn event_kind(&self) -> Result<MemoryEventKind, crate::SchemaError> {
        self.kind.parse()
    }
}

lake_table! {
    /// A self-generated (or held-out) navigation instruction.
    InstructionRow, table = "instructions", version = 1, {
        instruction_id: String,
        run_id: String,
        /// Self-instruction round (0 for held-out sets).
        round: i64,
        text: String,
        /// object | functional | spatial | compositional | temporal
        category: String,
        /// Memory table version the round read.
        memory_version: i64,
        /// Held out for evaluation, never trained on.
        held_out: bool,
        created_at: TimestampMicros,
    }
}

lake_table! {
    /// One navigation episode and its outcome.
    EpisodeRow, table = "episodes", version = 1, {
        episode_id: String,
        run_id: String,
        /// Episode index within the run.
        index: i64,
        scene: Option<String>,
        instruction_id: Option<String>,
        instruction: String,
        /// memory | gallery
        goal_source: String,
        goal_id: String,
        /// VLM selection confidence in [0, 1].
        confidence: Option<f32>,
        /// Why the gallery was used: low_confidence | sparse_memory | empty_memory
        fallback_reason: Option<String>,
        start_x: f32,
        start_y: f32,
        start_yaw: f32,
        /// success | timeout | stopped_short
        outcome: String,
        success: bool,
        /// Success weighted by path length, when ground truth is known.
        spl: Option<f32>,
        /// Steps taken.
        length: i64,
        policy_version: i64,
        started_at: TimestampMicros,
    }
}

lake_table! {
    /// A saved policy or critic.
    CheckpointRow, table = "checkpoints", version = 1, {
        checkpoint_id: String,
        run_id: String,
        /// policy | critic
        kind: String,
        version: i64,
        /// safetensors file, relative to the lake root or absolute.
        path: String,
        /// Lake snapshot trained from, as table@version entries.
        trained_from: Vec<String>,
        /// Optimiser steps so far.
        train_step: i64,
        metrics_json: String,
        created_at: TimestampMicros,
    }
}

lake_table! {
    /// One held-out evaluation episode.
    EvaluationRow, table = "evaluations", version = 1, {
        evaluation_id: String,
        checkpoint_id: String,
        /// Method or ablation evaluated.
        method: String,
        scene: String,
        instruction_id: String,
        /// Success by the reward model (stopped with sim >= 0.75).
        success_reward: bool,
        /// Success by ground truth (stopped in the goal region).
        success_gt: bool,
        spl: f32,
        length: i64,
        created_at: TimestampMicros,
    }
}

lake_table! {
    /// An "internet" goal image, the fallback when memory is sparse or unsure.
    GalleryRow, table = "gallery", version = 1, {
        gallery_id: String,
        image: Vec<u8>,
        image_format: String,
        caption: String,
        embedding: Embedding,
        /// Where the image came from.
        source: String,
    }
}

lake_table! {
    /// One commit through the lake API: who wrote what, from which table versions.
    LineageRow, table = "lineage", version = 1, {
        /// Id stamped on every row of the commit (column `_write_id`).
        write_id: String,
        /// Job that wrote, e.g. memory_update.
        job: String,
        /// Writer instance (run id and process role).
        writer: String,
        table_name: String,
        /// Table version the commit produced.
        table_version: i64,
        rows: i64,
        /// Table versions the job read, as table@version.
        reads: Vec<String>,
        /// Job parameters as JSON.
        params_json: String,
        committed_at: TimestampMicros,
    }
}

lake_table! {
    /// A frame's frozen features for the feature policy (DESIGN.md section 5; issue 43):
    /// computed once per frame by the encoder named here (`alldaynav features`) and kept, so
    /// that training and evaluation read them instead of decoding and encoding the image
    /// again. A frame may have rows of several encoders; a reader asks for one by hash.
    FeatureRow, table = "features", version = 1, {
        /// The frame (`observations.obs_id`).
        obs_id: String,
        run_id: String,
        /// The encoder's name, e.g. nav-encoder-32x32 (32 semantic and 32 structural numbers a cell).
        encoder: String,
        /// Hash of the encoder's weights and its SceneClip's: features are only read with
        /// the encoder that made them.
        encoder_hash: String,
        /// Feature cells (8 x 6 over the frame) and numbers per cell.
        cells: i32,
        cell_dim: i32,
        /// `cells x cell_dim` signed bytes (two's complement), row-major by cell:
        /// round(clamp(v, -4, 4) / 4 x 127).
        features: Vec<u8>,
    }
}

lake_table! {
    /// A hindsight-relabelled sample (GCSL / HER; issue 44): the steps an episode walked from
    /// step `step` reached the frame of step `goal_step`, so that frame is a goal those steps
    /// achieved. Written by `alldaynav relabel` from `transitions`; what the feature policy's
    /// online BC and CQL batches select. Poses are dead-reckoned from the executed moves and
    /// collision flags (what the robot itself knows), never read from a simulator.
    HindsightRow, table = "hindsight", version = 1, {
        /// `<episode_id>/g<goal_step>/<step>`.
        sample_id: String,
        /// The walk's run and episode.
        run_id: String,
        episode_id: String,
        /// The relabelled state's step (`transitions.step`).
        step: i64,
        /// The relabelled state's frame (`transitions.obs_id`).
        obs_id: String,
        /// The transition taken from that state (its action is the sample's action label).
        transition_id: String,
        /// The step at which the walk reached the goal.
        goal_step: i64,
        /// The goal: the frame of `goal_step` (`observations.obs_id`).
        goal_obs_id: String,
        /// `goal_step - step`.
        horizon: i64,
        /// The goal view's position in the robot frame at `step`: metres ahead...
        goal_x: f32,
        /// ...and metres to the left.
        goal_y: f32,
        /// The goal view's heading relative to the robot's, radians (counter-clockwise).
        goal_yaw: f32,
        /// Straight-line metres from the state to the goal view.
        distance_m: f32,
        /// The state lies inside the goal's success region (1 m, 45 degrees): the stop target.
        reached: bool,
        /// The reward rule's parts of the transition (step and collision) plus its success
        /// bonus on the goal's own step, where the walk "stops" in hindsight.
        reward: f32,
        /// The relabelling rule and its settings, e.g. `future:horizon=48,stride=4`.
        rule: String,
    }
}
