//! Every setting of `alldaynav serve`, with defaults.

use alldaynav_jobs::goal::GoalConfig;
use alldaynav_jobs::memory::MemoryConfig;
use alldaynav_jobs::reward::RewardConfig;
use alldaynav_jobs::self_instruction::SelfInstructionConfig;
use alldaynav_sim::SimConfig;
use serde::{Deserialize, Serialize};

/// The server's config (`--config FILE`, JSON; unknown fields are refused).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServeConfig {
    /// The lake run every session's episodes go to (`<run>-ep0000`, ...). A run that exists
    /// is continued: episode numbers go on after its last.
    pub run_id: String,
    /// Root seed of the sessions' RNGs (goal draws, self-instruction sampling).
    pub seed: u64,
    /// An episode ends by itself at this step (the paper's 300).
    pub max_steps: u32,
    /// Largest JPEG accepted, bytes (a frame body is about 4/3 of it in base64).
    pub max_frame_bytes: usize,
    /// Largest decoded frame, pixels (width x height).
    pub max_frame_pixels: u64,
    /// Sessions open at once; one more is answered 503.
    pub max_sessions: usize,
    /// Requests queued per session; one more is answered 429 (a robot waits for each answer,
    /// so more than a few means a client that does not).
    pub queue_per_session: usize,
    /// An episode whose robot sends no frame for this long ends (`timeout`).
    pub frame_timeout_s: f64,
    /// A session with no request for this long is closed.
    pub session_idle_s: f64,
    /// A handler waits at most this long for its session's answer (504 after).
    pub reply_timeout_s: f64,
    /// Take up the newest policy checkpoint of `<run_id>-optimiser` before each episode (the
    /// lifelong optimiser, `alldaynav loop optimiser`, training on this run).
    pub follow_optimiser: bool,
    /// The robot is the built-in simulator of this scene (our replay client): the built-in
    /// VLM captions keyframes from its render metadata. For a real robot leave it unset and
    /// serve with an image VLM (`--vlm openai:URL`).
    pub scene: Option<String>,
    pub sim: SimConfig,
    /// Run self-instruction rounds over the memory (instructions with `text: null`).
    pub self_instruction: bool,
    pub memory: MemoryConfig,
    pub instructions: SelfInstructionConfig,
    pub goal: GoalConfig,
    pub reward: RewardConfig,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            run_id: "bridge".into(),
            seed: 1,
            max_steps: alldaynav_sim::env::MAX_STEPS,
            max_frame_bytes: 2 << 20,
            max_frame_pixels: 4096 * 4096,
            max_sessions: 64,
            queue_per_session: 4,
            frame_timeout_s: 10.0,
            session_idle_s: 300.0,
            reply_timeout_s: 30.0,
            follow_optimiser: false,
            scene: None,
            sim: SimConfig::default(),
            self_instruction: true,
            memory: MemoryConfig::default(),
            instructions: SelfInstructionConfig::default(),
            goal: GoalConfig::default(),
            reward: RewardConfig::default(),
        }
    }
}

impl ServeConfig {
    pub fn check(&self) -> Result<(), crate::BridgeError> {
        let positive = [self.frame_timeout_s, self.session_idle_s, self.reply_timeout_s];
        if positive.iter().any(|v| !v.is_finite() || *v <= 0.0) {
            return Err(crate::BridgeError::Config(
                "frame_timeout_s, session_idle_s and reply_timeout_s must be positive".into(),
            ));
        }
        if self.max_steps == 0
            || self.max_frame_bytes == 0
            || self.max_sessions == 0
            || self.queue_per_session == 0
        {
            return Err(crate::BridgeError::Config(
                "max_steps, max_frame_bytes, max_sessions and queue_per_session must be at least 1"
                    .into(),
            ));
        }
        if !crate::protocol::valid_robot_id(&self.run_id) {
            return Err(crate::BridgeError::Config(format!(
                "run_id `{}`: use letters, digits, `-` and `_`",
                self.run_id
            )));
        }
        Ok(())
    }
}
