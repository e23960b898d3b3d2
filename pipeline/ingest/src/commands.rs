//! Velocity commands (`geometry_msgs/msg/Twist`) as the policy's actions, and back.
//!
//! The policy's action (the simulator's `Action`, the `transitions.action` column) is 8
//! waypoints of (dx, dy, dtheta), each relative to the one before in its own frame, one per
//! control period (the paper's 5 Hz, 0.2 s), with dx and dy normalised by [`MAX_STEP_M`] and
//! dtheta by [`MAX_TURN_RAD`] into [-1, 1]. A robot log holds the commands that were sent,
//! not a plan, so the action of the frame at time `t` is what the robot was commanded over
//! the next 8 periods: waypoint k is the command in force at `t + k * period` (the latest one
//! at or before then, zero-order hold; none, or one older than the timeout, is standing
//! still, as a base controller's command watchdog would have it) times the period. That is
//! first order in the turn rate: exact for a straight or a pure turn, and for the short
//! periods here within a few millimetres otherwise. Components beyond the normalised range
//! are clamped to it (and counted).

use crate::ros::Twist;

/// A normalised dx or dy of 1 is this many metres (equal to the simulator's `MAX_STEP_M`; an
/// integration test checks they agree).
pub const MAX_STEP_M: f64 = 0.25;
/// A normalised dtheta of 1 is this many radians (the simulator's `MAX_TURN_RAD`).
pub const MAX_TURN_RAD: f64 = std::f64::consts::PI / 6.0;
/// Waypoints per action.
pub const WAYPOINTS: usize = 8;

/// How commands become actions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandTiming {
    /// One waypoint per this many nanoseconds (the control period).
    pub period_ns: i64,
    /// A command older than this is no longer in force.
    pub timeout_ns: i64,
}

/// The command in force at `t_ns`: the latest at or before it, unless older than the
/// timeout. `commands` sorted by time.
fn in_force(commands: &[(i64, Twist)], t_ns: i64, timeout_ns: i64) -> Option<&Twist> {
    let k = commands.partition_point(|(ts, _)| *ts <= t_ns);
    let (ts, c) = commands.get(k.checked_sub(1)?)?;
    (t_ns - ts <= timeout_ns).then_some(c)
}

/// The 24 action floats of the frame at `t_ns`, and how many components were clamped.
pub fn action_at(
    commands: &[(i64, Twist)],
    t_ns: i64,
    timing: CommandTiming,
) -> ([f32; 24], usize) {
    let dt = timing.period_ns as f64 * 1e-9;
    let mut out = [0.0f32; 24];
    let mut clamped = 0;
    for k in 0..WAYPOINTS {
        let t = t_ns + k as i64 * timing.period_ns;
        let Some(c) = in_force(commands, t, timing.timeout_ns) else { continue };
        let raw = [c.vx * dt / MAX_STEP_M, c.vy * dt / MAX_STEP_M, c.wz * dt / MAX_TURN_RAD];
        for (j, v) in raw.into_iter().enumerate() {
            let v = if v.is_finite() { v } else { 0.0 };
            clamped += usize::from(v.abs() > 1.0);
            out[3 * k + j] = v.clamp(-1.0, 1.0) as f32;
        }
    }
    (out, clamped)
}

/// The velocity command that carries out waypoint (dx, dy, dtheta) (normalised) over one
/// period of `period_s`: what a recorder of our own runs writes on `/cmd_vel`.
pub fn twist_for(waypoint: [f32; 3], period_s: f64) -> Twist {
    Twist {
        vx: waypoint[0] as f64 * MAX_STEP_M / period_s,
        vy: waypoint[1] as f64 * MAX_STEP_M / period_s,
        wz: waypoint[2] as f64 * MAX_TURN_RAD / period_s,
    }
}

/// Whether every waypoint after the first has its command by the end of the recording so
/// far: `last_command_ns` is the newest command seen.
pub fn horizon_covered(t_ns: i64, last_command_ns: Option<i64>, timing: CommandTiming) -> bool {
    last_command_ns.is_some_and(|l| l >= t_ns + (WAYPOINTS as i64 - 1) * timing.period_ns)
}

#[cfg(test)]
mod tests {
    use super::*;

    const TIMING: CommandTiming = CommandTiming { period_ns: 200_000_000, timeout_ns: 500_000_000 };

    #[test]
    fn commands_hold_until_replaced_or_stale() {
        let go = Twist { vx: 0.5, vy: 0.0, wz: 0.0 };
        let turn = Twist { vx: 0.0, vy: 0.0, wz: -1.0 };
        let cmds = vec![(0, go), (400_000_000, turn)];
        let (a, clamped) = action_at(&cmds, 0, TIMING);
        assert_eq!(clamped, 0);
        // 0.5 m/s for 0.2 s is 0.1 m, 0.4 of MAX_STEP_M; waypoints 0 and 1 hold it.
        for k in 0..2 {
            assert!((a[3 * k] - 0.4).abs() < 1e-6, "{a:?}");
        }
        // From 0.4 s the turn: -1 rad/s for 0.2 s over pi/6.
        let want = (-0.2 / MAX_TURN_RAD) as f32;
        assert!((a[3 * 2 + 2] - want).abs() < 1e-6 && a[3 * 2] == 0.0, "{a:?}");
        // 0.5 s after the turn it is stale: waypoints 5.. stand still (0.4 + 0.5 < 1.0).
        assert!((a[3 * 4 + 2] - want).abs() < 1e-6);
        assert!(a[3 * 5..].iter().all(|v| *v == 0.0), "{a:?}");
        // Before the first command: nothing in force.
        assert!(action_at(&cmds, -2_000_000_000, TIMING).0.iter().all(|v| *v == 0.0));
    }

    #[test]
    fn out_of_range_commands_are_clamped_and_counted() {
        let fast = Twist { vx: 10.0, vy: -10.0, wz: f64::NAN };
        let (a, clamped) = action_at(&[(0, fast)], 0, TIMING);
        assert_eq!(clamped, 2 * 3);
        assert_eq!((a[0], a[1], a[2]), (1.0, -1.0, 0.0));
    }

    #[test]
    fn twist_for_inverts_action_at() {
        let w = [0.3f32, -0.2, 0.7];
        let t = twist_for(w, 0.2);
        let (a, _) = action_at(&[(0, t)], 0, TIMING);
        for j in 0..3 {
            assert!((a[j] - w[j]).abs() < 1e-6);
        }
        assert!(horizon_covered(0, Some(1_400_000_000), TIMING));
        assert!(!horizon_covered(0, Some(1_399_999_999), TIMING));
        assert!(!horizon_covered(0, None, TIMING));
    }
}
