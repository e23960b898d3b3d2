//! The built-in indoor simulator and the `Environment` API (DESIGN.md section 6).
//!
//! Scenes are JSON files (see [`scene`] for the format) or generated from a seed
//! ([`generate`]); the camera is a deterministic column ray caster ([`render`]); motion
//! executes the policy's waypoints with speed and turn limits and detects collisions
//! ([`sim`]); the occupancy grid gives geodesic distances, shortest paths and goal viewpoints
//! ([`geometry`]); the expert turns shortest paths into actions ([`expert`]).

pub mod env;
pub mod expert;
pub mod generate;
pub mod geometry;
pub mod map;
pub mod render;
pub mod scene;
pub mod scenes;
pub mod search;
pub mod sim;
pub mod vocab;

pub use env::{Action, Environment, EpisodeSpec, GroundTruth, Observation, StepOutcome};
pub use render::{CameraConfig, Frame, RenderMeta};
pub use scene::{Scene, SceneFile};
pub use sim::{SimConfig, Simulator};

/// The one error type of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("scene file is not valid JSON at line {line}, column {column}: {reason}")]
    SceneSyntax { line: usize, column: usize, reason: String },
    #[error("invalid scene: {item}: {reason}")]
    InvalidScene { item: String, reason: String },
    #[error("unknown scene `{name}`: not a built-in scene ({known}) and not a file")]
    UnknownScene { name: String, known: String },
    #[error("cannot read scene file `{path}`: {reason}")]
    SceneIo { path: String, reason: String },
    #[error("pose ({x:.2}, {y:.2}) rejected: {reason}")]
    BadPose { x: f32, y: f32, reason: String },
    #[error("the episode is over (stopped or at its step cap); call reset")]
    EpisodeOver,
    /// An environment outside the process (the robot bridge) failed or went away.
    #[error("environment `{env}`: {reason}")]
    Remote { env: String, reason: String },
    #[error("camera {width}x{height}: {reason}")]
    BadCamera { width: u32, height: u32, reason: String },
}

#[cfg(test)]
mod tests;
