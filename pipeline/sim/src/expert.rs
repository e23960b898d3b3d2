//! The expert: turns the shortest path to the goal into the 8-waypoint action format.

use crate::env::{Action, MAX_STEP_M, MAX_TURN_RAD, WAYPOINTS};
use crate::geometry::Grid;
use crate::sim::wrap;

/// Expert settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertConfig {
    /// Arc length between waypoints, metres (at most [`MAX_STEP_M`]).
    pub spacing_m: f32,
    /// Within this distance of the goal the expert only turns to the goal heading, then stops.
    pub arrive_m: f32,
    /// Heading tolerance for stopping, degrees.
    pub stop_yaw_deg: f32,
    /// `None`: holonomic, the expert moves towards the path in any direction of the body frame
    /// while it turns. `Some(deg)`: it moves only towards a waypoint within `deg` of its
    /// heading and otherwise turns in place towards it first, so it travels where its camera
    /// looks (what a front-camera policy can learn to imitate).
    pub face_within_deg: Option<f32>,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self { spacing_m: 0.22, arrive_m: 0.2, stop_yaw_deg: 10.0, face_within_deg: None }
    }
}

/// The expert's action at `pose` given the goal's distance field and goal pose; `None` when
/// the goal cannot be reached from `pose`.
pub fn expert_action(
    grid: &Grid,
    field: &[f32],
    pose: [f32; 3],
    goal: [f32; 3],
    cfg: &ExpertConfig,
) -> Option<Action> {
    let c = grid.cell_of(pose[0], pose[1])?;
    let remaining = field[c];
    if !remaining.is_finite() {
        return None;
    }
    if remaining <= cfg.arrive_m {
        let err = wrap(goal[2] - pose[2]);
        if err.abs().to_degrees() <= cfg.stop_yaw_deg {
            return Some(Action::stop());
        }
        let mut a = Action { waypoints: [[0.0; 3]; WAYPOINTS], stop: false };
        let mut yaw_left = err;
        for w in a.waypoints.iter_mut() {
            let turn = yaw_left.clamp(-MAX_TURN_RAD, MAX_TURN_RAD);
            w[2] = turn / MAX_TURN_RAD;
            yaw_left -= turn;
        }
        return Some(a);
    }
    let mut path = grid.descend(field, [pose[0], pose[1]])?;
    path[0] = [pose[0], pose[1]];
    path.push([goal[0], goal[1]]);
    // Pick waypoints along the path: each the furthest path point within `spacing_m` of arc
    // that the agent can reach in a straight line from the previous one.
    let mut points = Vec::with_capacity(WAYPOINTS + 1);
    let mut from = path[0];
    let mut i = 0;
    while points.len() < WAYPOINTS + 1 && i + 1 < path.len() {
        let mut acc = 0.0;
        let mut best = None;
        let mut j = i + 1;
        while j < path.len() {
            let prev = path[j - 1];
            acc += ((path[j][0] - prev[0]).powi(2) + (path[j][1] - prev[1]).powi(2)).sqrt();
            if acc > cfg.spacing_m || !segment_free(grid, from, path[j]) {
                break;
            }
            best = Some(j);
            j += 1;
        }
        let Some(b) = best else { break };
        points.push(path[b]);
        from = path[b];
        i = b;
    }
    let mut a = Action { waypoints: [[0.0; 3]; WAYPOINTS], stop: false };
    let (mut x, mut y, mut yaw) = (pose[0], pose[1], pose[2]);
    // Index of the next path point to travel to (a turn in place does not advance it).
    let mut p = 0;
    for k in 0..WAYPOINTS {
        let target = points.get(p).copied().unwrap_or([x, y]);
        let (dxw, dyw) = (target[0] - x, target[1] - y);
        let (c, s) = (yaw.cos(), yaw.sin());
        let (mut fx, mut fy) = (c * dxw + s * dyw, -s * dxw + c * dyw);
        let len = (fx * fx + fy * fy).sqrt();
        if let Some(deg) = cfg.face_within_deg {
            let bearing = fy.atan2(fx);
            if len > 1e-4 && bearing.abs() > deg.to_radians() {
                let turn = bearing.clamp(-MAX_TURN_RAD, MAX_TURN_RAD);
                a.waypoints[k] = [0.0, 0.0, turn / MAX_TURN_RAD];
                yaw = wrap(yaw + turn);
                continue;
            }
        }
        p += 1;
        if len > MAX_STEP_M {
            fx *= MAX_STEP_M / len;
            fy *= MAX_STEP_M / len;
        }
        // Face the direction of travel (towards the next point), or the goal heading at the end.
        let heading = match points.get(p) {
            Some(n) => (n[1] - target[1]).atan2(n[0] - target[0]),
            None if len > 1e-4 => dyw.atan2(dxw),
            None => goal[2],
        };
        let turn = wrap(heading - yaw).clamp(-MAX_TURN_RAD, MAX_TURN_RAD);
        a.waypoints[k] = [fx / MAX_STEP_M, fy / MAX_STEP_M, turn / MAX_TURN_RAD];
        x += c * fx - s * fy;
        y += s * fx + c * fy;
        yaw = wrap(yaw + turn);
    }
    Some(a)
}

/// Whether the agent can move straight from `a` to `b` (checked every 2 cm).
pub fn segment_free(grid: &Grid, a: [f32; 2], b: [f32; 2]) -> bool {
    let d = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
    let n = (d / 0.02).ceil().max(1.0) as usize;
    (1..=n).all(|k| {
        let t = k as f32 / n as f32;
        grid.is_passable(a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t)
    })
}

/// Length of a grid path after string pulling: from each point, jump to the furthest later
/// point reachable in a straight line.
pub fn pulled_length(grid: &Grid, path: &[[f32; 2]]) -> f32 {
    let mut len = 0.0;
    let mut i = 0;
    while i + 1 < path.len() {
        let mut j = i + 1;
        while j + 1 < path.len() && segment_free(grid, path[i], path[j + 1]) {
            j += 1;
        }
        len += ((path[j][0] - path[i][0]).powi(2) + (path[j][1] - path[i][1]).powi(2)).sqrt();
        i = j;
    }
    len
}
