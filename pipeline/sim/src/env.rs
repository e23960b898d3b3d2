//! The `Environment` API that the simulator, a robot bridge and an external simulator all
//! implement, and the separate ground-truth interface that policies never see.

use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::render::Frame;

/// Waypoints per action (the paper's K = 8).
pub const WAYPOINTS: usize = 8;
/// A normalised dx or dy of 1 is this many metres.
pub const MAX_STEP_M: f32 = 0.25;
/// A normalised dtheta of 1 is this many radians (30 degrees).
pub const MAX_TURN_RAD: f32 = std::f32::consts::PI / 6.0;
/// Simulated time per control step: the paper's 5 Hz.
pub const STEP_MICROS: i64 = 200_000;
/// Episode step cap (the paper's 300).
pub const MAX_STEPS: u32 = 300;

/// The policy's output: 8 egocentric waypoints and a stop decision.
///
/// Waypoint k is (dx, dy, dtheta) from waypoint k-1 (waypoint 0 from the current pose), in the
/// robot frame at waypoint k-1 (x forward, y left), each in [-1, 1]: dx, dy scaled by
/// [`MAX_STEP_M`], dtheta by [`MAX_TURN_RAD`]. One control step executes waypoint 0 (receding
/// horizon); the other seven are the plan. `stop` ends the episode without moving.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Action {
    pub waypoints: [[f32; 3]; WAYPOINTS],
    pub stop: bool,
}

impl Action {
    pub fn stop() -> Self {
        Self { waypoints: [[0.0; 3]; WAYPOINTS], stop: true }
    }

    /// The 24 floats stored in the transitions table.
    pub fn flat(&self) -> [f32; 24] {
        let mut out = [0.0; 24];
        for (k, w) in self.waypoints.iter().enumerate() {
            out[3 * k..3 * k + 3].copy_from_slice(w);
        }
        out
    }

    pub fn from_flat(v: &[f32; 24], stop: bool) -> Self {
        let mut waypoints = [[0.0; 3]; WAYPOINTS];
        for (k, w) in waypoints.iter_mut().enumerate() {
            w.copy_from_slice(&v[3 * k..3 * k + 3]);
        }
        Self { waypoints, stop }
    }
}

/// Where and how an episode starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    /// Start pose (x, y, yaw in radians).
    pub start: [f32; 3],
    /// Goal viewpoint (x, y, yaw) when known (simulator episodes); the policy gets only the
    /// goal image, the pose is for ground-truth evaluation.
    pub goal: Option<[f32; 3]>,
    /// Episode index within the run: dynamic scenes change with it.
    pub episode_index: u32,
    pub max_steps: u32,
}

/// What the agent perceives after a reset or a step.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub frame: Frame,
    pub step: u32,
    /// Time since the run began, microseconds.
    pub t_micros: i64,
    pub collision: bool,
}

/// Wall-clock cost of a step, for profiling.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StepTiming {
    pub motion_micros: u32,
    pub render_micros: u32,
}

/// The result of a step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    pub observation: Observation,
    pub collision: bool,
    /// The agent stopped or the step cap was reached.
    pub done: bool,
    pub stopped: bool,
    /// The environment ended the episode before this step's result was observed (a robot
    /// that ended the episode or went silent): `observation` is the last one seen again, and
    /// the step is no transition. Always `false` in the simulator.
    pub ended_without_outcome: bool,
    pub timing: StepTiming,
}

/// What a policy may use: frames in, actions out.
pub trait Environment {
    /// Starts an episode and returns the first observation.
    fn reset(&mut self, spec: &EpisodeSpec) -> Result<Observation, SimError>;
    /// Executes one action.
    fn step(&mut self, action: &Action) -> Result<StepOutcome, SimError>;
    /// A short name for logs and lake rows (`sim:S1`, `bridge:robot-1`).
    fn source(&self) -> String;
}

/// Ground truth for evaluation, kept apart from [`Environment`] so policies cannot see it.
pub trait GroundTruth {
    /// True pose (x, y, yaw).
    fn true_pose(&self) -> [f32; 3];
    /// Geodesic distance from the agent to the goal viewpoint, metres.
    fn geodesic_to_goal(&self) -> Option<f32>;
    /// Geodesic length of the shortest path from the episode's start to the goal.
    fn shortest_path_length(&self) -> Option<f32>;
    /// Path length walked so far.
    fn path_length(&self) -> f32;
    /// Within the success radius of the goal viewpoint and facing it (a success if it stopped
    /// here).
    fn at_goal(&self) -> bool;
    /// Stopped within the success radius of the goal viewpoint and facing it.
    fn success(&self) -> bool;
    /// Success weighted by path length: S * l / max(l, p).
    fn spl(&self) -> f32 {
        match self.shortest_path_length() {
            Some(l) if self.success() => l / l.max(self.path_length()).max(1e-6),
            _ => 0.0,
        }
    }
}
