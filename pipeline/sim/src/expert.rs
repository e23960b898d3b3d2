//! The expert: turns the shortest path to the goal into the 8-waypoint action format.

use crate::env::{Action, MAX_STEP_M, MAX_TURN_RAD, WAYPOINTS};
use crate::geometry::Grid;
use crate::sim::wrap;
use std::f32::consts::FRAC_PI_2;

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
    /// `Some(l)`: the pursuit expert. Each step it moves straight towards the furthest point
    /// of the shortest path within `l` metres of arc that it can see in a straight line, but
    /// only when that point is within `face_within_deg` (30 if unset) of its heading, else it
    /// turns in place first; moving, it turns half the bearing left. Its turns follow the
    /// path's bends, where the per-cell path's headings zigzag at every cell (labels a policy
    /// cannot predict from images: BENCHMARKS.md, "Smoother labels, what the batches hold, and
    /// a plain CNN on the same task"). `None`: the per-cell path followers.
    pub lookahead_m: Option<f32>,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            spacing_m: 0.22,
            arrive_m: 0.2,
            stop_yaw_deg: 10.0,
            face_within_deg: None,
            lookahead_m: None,
        }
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
    if let Some(lookahead) = cfg.lookahead_m {
        return pursuit_action(grid, field, pose, goal, cfg, lookahead);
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

/// Share of the bearing to its point in sight that the pursuit expert turns while moving.
const PURSUIT_GAIN: f32 = 0.5;

/// The pursuit expert's action ([`ExpertConfig::lookahead_m`]): each waypoint simulated from
/// the previous one, towards the furthest point it can see on the shortest path within
/// `lookahead` metres of arc (the goal itself when that is in reach), never more than `face`
/// off its heading.
fn pursuit_action(
    grid: &Grid,
    field: &[f32],
    pose: [f32; 3],
    goal: [f32; 3],
    cfg: &ExpertConfig,
    lookahead: f32,
) -> Option<Action> {
    let face = cfg.face_within_deg.unwrap_or(30.0).to_radians();
    let mut a = Action { waypoints: [[0.0; 3]; WAYPOINTS], stop: false };
    let (mut x, mut y, mut yaw) = (pose[0], pose[1], pose[2]);
    for k in 0..WAYPOINTS {
        let c = grid.cell_of(x, y)?;
        if field[c] <= cfg.arrive_m {
            // Arrived within the plan: turn towards the goal's heading.
            let turn = wrap(goal[2] - yaw).clamp(-MAX_TURN_RAD, MAX_TURN_RAD);
            a.waypoints[k] = [0.0, 0.0, turn / MAX_TURN_RAD];
            yaw = wrap(yaw + turn);
            continue;
        }
        let (target, next_cell) =
            lookahead_point(grid, field, [x, y], [goal[0], goal[1]], lookahead)?;
        let bearing_to =
            |t: [f32; 2], x: f32, y: f32, yaw: f32| wrap((t[1] - y).atan2(t[0] - x) - yaw);
        let dist_to = |t: [f32; 2]| ((t[0] - x).powi(2) + (t[1] - y).powi(2)).sqrt();
        let bearing = bearing_to(target, x, y, yaw);
        // Towards the goal itself, square up until a straight move would pass it within half
        // the arrival radius (else it can circle the goal at its turn limit).
        let at_goal = target == [goal[0], goal[1]];
        let misses =
            at_goal && dist_to(target) * bearing.abs().min(FRAC_PI_2).sin() > 0.5 * cfg.arrive_m;
        // A move straight at the point in sight, or (a corner grazed between the 2 cm checks)
        // at the next cell of the path; either only within `face` of the heading.
        let step = (!misses)
            .then(|| {
                [target, next_cell].into_iter().find_map(|t| {
                    let (b, d) = (bearing_to(t, x, y, yaw), dist_to(t).min(MAX_STEP_M));
                    let to = [x + (yaw + b).cos() * d, y + (yaw + b).sin() * d];
                    (b.abs() <= face && d > 1e-4 && segment_free(grid, [x, y], to))
                        .then_some((b, d, to))
                })
            })
            .flatten();
        let Some((b, d, to)) = step else {
            let turn = bearing.clamp(-MAX_TURN_RAD, MAX_TURN_RAD);
            a.waypoints[k] = [0.0, 0.0, turn / MAX_TURN_RAD];
            yaw = wrap(yaw + turn);
            continue;
        };
        let reached = dist_to(target) <= MAX_STEP_M;
        (x, y) = (to[0], to[1]);
        // Half the bearing: an even, decaying turn instead of squaring up in one step and
        // overshooting when the point in sight moves on.
        let gain = if at_goal { 1.0 } else { PURSUIT_GAIN };
        let turn = if reached { 0.0 } else { gain * bearing_to(target, x, y, yaw) }
            .clamp(-MAX_TURN_RAD, MAX_TURN_RAD);
        a.waypoints[k] = [d * b.cos() / MAX_STEP_M, d * b.sin() / MAX_STEP_M, turn / MAX_TURN_RAD];
        yaw = wrap(yaw + turn);
    }
    Some(a)
}

/// The furthest point of the shortest path from `from` within `lookahead` metres of arc that
/// is in a straight line of sight (the goal when the path ends sooner and the goal is in
/// sight), and the path's next cell.
fn lookahead_point(
    grid: &Grid,
    field: &[f32],
    from: [f32; 2],
    goal: [f32; 2],
    lookahead: f32,
) -> Option<([f32; 2], [f32; 2])> {
    let mut path = grid.descend(field, from)?;
    path[0] = from;
    path.push(goal);
    let next_cell = path.get(1).copied().unwrap_or(goal);
    let mut best = next_cell;
    let mut arc = 0.0;
    for j in 1..path.len() {
        arc +=
            ((path[j][0] - path[j - 1][0]).powi(2) + (path[j][1] - path[j - 1][1]).powi(2)).sqrt();
        if arc > lookahead {
            break;
        }
        if segment_free(grid, from, path[j]) {
            best = path[j];
        }
    }
    Some((best, next_cell))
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
