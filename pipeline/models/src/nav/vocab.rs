//! The action vocabulary of the navigation policy: motion primitives, each an 8-waypoint
//! constant-curvature arc in the simulator's action format, and a categorical head over them.
//!
//! An MSE head averages the modes of its labels: where an expert could turn either way (a
//! junction, a goal not in view), the mean is to go straight on. A head that picks one
//! primitive keeps a mode (NoMaD's discretised autoregressive head 90% against 50% for the
//! MSE head, `../shared/NAVIGATION-ANCHORS.md`). A label is the primitive nearest to the
//! expert's first waypoint, the one a control step executes.

use alldaynav_sim::env::{Action, WAYPOINTS};
use serde::{Deserialize, Serialize};

/// The primitives, from a grid of first waypoints (normalised: 1 = 0.25 m or 30 degrees).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionVocab {
    /// Turns in place (dtheta), no translation.
    pub turns_in_place: Vec<f32>,
    /// Forward speeds of the moving primitives.
    pub speeds: Vec<f32>,
    /// Directions of travel off the heading, degrees (the expert moves up to 30 degrees off).
    pub bearings_deg: Vec<f32>,
    /// Turns while moving (dtheta per step).
    pub turns: Vec<f32>,
    /// Weight of the turn against the translation in the nearest-primitive distance.
    pub turn_weight: f32,
}

impl Default for ActionVocab {
    fn default() -> Self {
        Self {
            turns_in_place: vec![-1.0, -0.5, 0.5, 1.0],
            speeds: vec![0.5, 1.0],
            bearings_deg: vec![-30.0, -15.0, 0.0, 15.0, 30.0],
            turns: vec![-1.0, -0.5, -0.2, 0.0, 0.2, 0.5, 1.0],
            turn_weight: 0.5,
        }
    }
}

impl ActionVocab {
    /// Every primitive's first waypoint (dx, dy, dtheta), turns in place first.
    pub fn primitives(&self) -> Vec<[f32; 3]> {
        let mut out: Vec<[f32; 3]> = self.turns_in_place.iter().map(|t| [0.0, 0.0, *t]).collect();
        for s in &self.speeds {
            for b in &self.bearings_deg {
                let b = b.to_radians();
                for t in &self.turns {
                    out.push([s * b.cos(), s * b.sin(), *t]);
                }
            }
        }
        out
    }

    pub fn len(&self) -> usize {
        self.turns_in_place.len() + self.speeds.len() * self.bearings_deg.len() * self.turns.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The index of the primitive nearest to a first waypoint.
    pub fn nearest(&self, primitives: &[[f32; 3]], w: [f32; 3]) -> usize {
        let d = |p: &[f32; 3]| {
            (p[0] - w[0]).powi(2) + (p[1] - w[1]).powi(2) + self.turn_weight * (p[2] - w[2]).powi(2)
        };
        (0..primitives.len())
            .min_by(|a, b| d(&primitives[*a]).total_cmp(&d(&primitives[*b])))
            .unwrap_or(0)
    }
}

/// A primitive as an action: its waypoint repeated (each waypoint is relative to the previous
/// one, so a repeated waypoint is an arc of constant curvature).
pub fn primitive_action(p: [f32; 3]) -> Action {
    Action { waypoints: [p; WAYPOINTS], stop: false }
}
