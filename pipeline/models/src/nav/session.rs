//! Running NavNet: the inputs of a batch (one builder for training and driving, so both see
//! the same numbers), dead-reckoned odometry, and [`NavSession`], one episode's state.

use std::collections::VecDeque;

use alldaynav_sim::env::{Action, MAX_STEP_M, MAX_TURN_RAD};
use candle_core::{Device, Tensor};

use crate::nav::net::{
    CONTEXT_FEATURES, MASKED, NavInputs, NavNet, NavNetConfig, POSE_FEATURES, gap, pose_features,
};
use crate::nav::vocab::primitive_action;

/// The pose after executing a first waypoint `w` (normalised) from `pose`, as the simulator
/// moves: the translation in the body frame, capped at one step's length, then the turn. On
/// a collision the robot stopped somewhere along the move: it is taken not to have moved.
/// Dead reckoning from the commands alone: what a robot without wheel odometry knows.
pub fn dead_reckon(pose: [f32; 3], w: [f32; 3], collided: bool) -> [f32; 3] {
    let w = w.map(|v| if v.is_finite() { v.clamp(-1.0, 1.0) } else { 0.0 });
    let [mut x, mut y, yaw] = pose;
    if !collided {
        let (fx, fy) = (w[0] * MAX_STEP_M, w[1] * MAX_STEP_M);
        let raw = (fx * fx + fy * fy).sqrt();
        let s = if raw > MAX_STEP_M { MAX_STEP_M / raw } else { 1.0 };
        x += (fx * yaw.cos() - fy * yaw.sin()) * s;
        y += (fx * yaw.sin() + fy * yaw.cos()) * s;
    }
    [x, y, alldaynav_sim::sim::wrap(yaw + w[2] * MAX_TURN_RAD)]
}

/// `of` in the robot frame at `at`.
pub fn relative_pose(at: [f32; 3], of: [f32; 3]) -> [f32; 3] {
    let (dx, dy) = (of[0] - at[0], of[1] - at[1]);
    let (c, s) = (at[2].cos(), at[2].sin());
    [c * dx + s * dy, -s * dx + c * dy, alldaynav_sim::sim::wrap(of[2] - at[2])]
}

/// A step's move counts as a translation when it did not collide and went this far
/// (normalised).
const TRANSLATION_MIN: f32 = 0.05;

/// The context numbers at a step, from the moves executed before it (oldest first: first
/// waypoint, collided): the last move and its collision, the step, whether there is any
/// history, and how much the robot has turned in place since it last translated and for how
/// many steps (what tells a finished look-around from one under way). Odometry only.
pub fn context(moves: &[([f32; 3], bool)]) -> [f32; CONTEXT_FEATURES] {
    let (prev, collided) = moves.last().copied().unwrap_or(([0.0; 3], false));
    let mut turned = 0f32;
    let mut since = 0usize;
    for (w, c) in moves.iter().rev() {
        if !c && w[0].hypot(w[1]) > TRANSLATION_MIN {
            break;
        }
        turned += w[2] * MAX_TURN_RAD;
        since += 1;
    }
    [
        prev[0],
        prev[1],
        prev[2],
        f32::from(collided),
        moves.len() as f32 / alldaynav_sim::env::MAX_STEPS as f32,
        f32::from(!moves.is_empty()),
        (turned / std::f32::consts::TAU).clamp(-1.5, 1.5),
        (since as f32 / 10.0).min(3.0),
    ]
}

/// One history entry as a sample sees it.
#[derive(Debug, Clone, Copy)]
pub struct HistoryRef {
    /// Row of the builder's history frames.
    pub frame: u32,
    /// The frame's pose in the current robot frame.
    pub relative: [f32; 3],
    /// Steps since the frame.
    pub age: usize,
}

/// Accumulates a batch's samples, then makes the tensors.
#[derive(Debug)]
pub struct InputsBuilder {
    cells: usize,
    cell_dim: usize,
    window: usize,
    lambda: f32,
    goals: Vec<f32>,
    goal_index: Vec<u32>,
    current: Vec<f32>,
    history_frames: Vec<f32>,
    history_index: Vec<u32>,
    history_pose: Vec<f32>,
    history_bias: Vec<f32>,
    context: Vec<f32>,
}

impl InputsBuilder {
    pub fn new(cfg: &NavNetConfig) -> Self {
        Self {
            cells: cfg.cells,
            cell_dim: cfg.cell_dim,
            window: cfg.history_window,
            lambda: cfg.decay_lambda,
            goals: Vec::new(),
            goal_index: Vec::new(),
            current: Vec::new(),
            // Row 0: the padding frame.
            history_frames: vec![0.0; cfg.cell_dim],
            history_index: Vec::new(),
            history_pose: Vec::new(),
            history_bias: Vec::new(),
            context: Vec::new(),
        }
    }

    pub fn samples(&self) -> usize {
        self.goal_index.len()
    }

    /// Adds a goal frame's cells; returns its index.
    pub fn add_goal(&mut self, cells: &[f32]) -> u32 {
        debug_assert_eq!(cells.len(), self.cells * self.cell_dim);
        self.goals.extend_from_slice(cells);
        (self.goals.len() / (self.cells * self.cell_dim) - 1) as u32
    }

    /// Adds a history frame's pooled features; returns its row.
    pub fn add_history_frame(&mut self, pooled: &[f32]) -> u32 {
        debug_assert_eq!(pooled.len(), self.cell_dim);
        self.history_frames.extend_from_slice(pooled);
        (self.history_frames.len() / self.cell_dim - 1) as u32
    }

    /// Adds a sample: its goal, current cells, history (at most the window; the most recent
    /// are kept) and context.
    pub fn add_sample(
        &mut self,
        goal: u32,
        current: &[f32],
        history: &[HistoryRef],
        context: [f32; CONTEXT_FEATURES],
    ) {
        debug_assert_eq!(current.len(), self.cells * self.cell_dim);
        self.goal_index.push(goal);
        self.current.extend_from_slice(current);
        let kept = &history[history.len().saturating_sub(self.window)..];
        for _ in kept.len()..self.window {
            self.history_index.push(0);
            self.history_pose.extend([0.0; POSE_FEATURES]);
            self.history_bias.push(MASKED);
        }
        for h in kept {
            self.history_index.push(h.frame);
            self.history_pose.extend(pose_features(h.relative, h.age, self.window));
            self.history_bias.push((-self.lambda * h.age as f32).exp());
        }
        self.context.extend(context);
    }

    pub fn build(self, device: &Device) -> candle_core::Result<NavInputs> {
        let b = self.goal_index.len();
        let g = self.goals.len() / (self.cells * self.cell_dim).max(1);
        let u = self.history_frames.len() / self.cell_dim;
        Ok(NavInputs {
            goals: Tensor::from_vec(self.goals, (g, self.cells, self.cell_dim), device)?,
            goal_index: Tensor::from_vec(self.goal_index, b, device)?,
            current: Tensor::from_vec(self.current, (b, self.cells, self.cell_dim), device)?,
            history_frames: Tensor::from_vec(self.history_frames, (u, self.cell_dim), device)?,
            history_index: Tensor::from_vec(self.history_index, b * self.window, device)?,
            history_pose: Tensor::from_vec(
                self.history_pose,
                (b, self.window, POSE_FEATURES),
                device,
            )?,
            history_bias: Tensor::from_vec(self.history_bias, (b, self.window), device)?,
            context: Tensor::from_vec(self.context, (b, CONTEXT_FEATURES), device)?,
        })
    }
}

/// What the policy decided at a step.
#[derive(Debug, Clone, PartialEq)]
pub struct NavDecision {
    /// The chosen primitive's 8 waypoints, or a stop.
    pub action: Action,
    /// Index of the chosen primitive.
    pub primitive: usize,
    /// Probability of being inside the success region.
    pub stop_probability: f32,
    /// Predicted geodesic distance to the goal view, metres.
    pub distance_m: f32,
    /// Probability that the goal is in view.
    pub visible_probability: f32,
    /// Predicted pose of the goal view in the robot frame (x, y metres, yaw radians).
    pub goal_pose: [f32; 3],
    /// Probability per feature cell that the goal object is there.
    pub goal_cells: Vec<f32>,
}

#[derive(Debug, Clone)]
struct Past {
    pooled: Vec<f32>,
    pose: [f32; 3],
    step: u32,
}

/// One episode of the policy: the goal projected once, the history window, odometry.
#[derive(Debug)]
pub struct NavSession<'a> {
    net: &'a NavNet,
    goal: Tensor,
    history: VecDeque<Past>,
    pose: [f32; 3],
    step: u32,
    moves: Vec<([f32; 3], bool)>,
    primitives: Vec<[f32; 3]>,
    stop_threshold: f32,
    last: Option<(Vec<f32>, u32)>,
}

impl<'a> NavSession<'a> {
    /// A new episode towards the goal frame with these cells.
    pub fn new(net: &'a NavNet, goal_cells: &[f32]) -> candle_core::Result<Self> {
        let cfg = net.config();
        let goal =
            Tensor::from_vec(goal_cells.to_vec(), (1, cfg.cells, cfg.cell_dim), net.device())?;
        Ok(Self {
            goal: net.project_cells(&goal)?,
            net,
            history: VecDeque::new(),
            pose: [0.0; 3],
            step: 0,
            moves: Vec::new(),
            primitives: cfg.vocab.primitives(),
            stop_threshold: cfg.stop_threshold,
            last: None,
        })
    }

    pub fn with_stop_threshold(mut self, t: f32) -> Self {
        self.stop_threshold = t;
        self
    }

    pub fn history_len(&self) -> usize {
        self.history.len()
    }

    /// The dead-reckoned pose in the episode's start frame.
    pub fn pose(&self) -> [f32; 3] {
        self.pose
    }

    /// The last executed move (first waypoint) and whether it collided.
    pub fn last_move(&self) -> Option<([f32; 3], bool)> {
        self.moves.last().copied()
    }

    /// Decides at the current frame (its cells). Call [`Self::advance`] after the step.
    pub fn decide(&mut self, cells: &[f32]) -> candle_core::Result<NavDecision> {
        let cfg = self.net.config();
        let mut b = InputsBuilder::new(cfg);
        let refs: Vec<HistoryRef> = self
            .history
            .iter()
            .map(|p| HistoryRef {
                frame: b.add_history_frame(&p.pooled),
                relative: relative_pose(self.pose, p.pose),
                age: (self.step - p.step) as usize,
            })
            .collect();
        // The goal is projected already (`forward_projected` reads only its index).
        let ctx = context(&self.moves);
        b.add_sample(0, cells, &refs, ctx);
        let inputs = b.build(self.net.device())?;
        let out = self.net.forward_projected(&self.goal, &inputs)?;
        let logits = out.action_logits.squeeze(0)?.to_vec1::<f32>()?;
        let primitive =
            (0..logits.len()).max_by(|a, b| logits[*a].total_cmp(&logits[*b])).unwrap_or(0);
        let sigmoid = |x: f32| 1.0 / (1.0 + (-x).exp());
        let stop_probability = sigmoid(out.stop_logit.to_vec1::<f32>()?[0]);
        let distance_m = out.distance.to_vec1::<f32>()?[0].exp() - 1.0;
        let visible_probability = sigmoid(out.visible_logit.to_vec1::<f32>()?[0]);
        let gp = out.goal_pose.squeeze(0)?.to_vec1::<f32>()?;
        let goal_cells =
            out.goal_cell_logits.squeeze(0)?.to_vec1::<f32>()?.into_iter().map(sigmoid).collect();
        let stop = stop_probability >= self.stop_threshold;
        self.last = Some((gap(cells, cfg.cell_dim), self.step));
        Ok(NavDecision {
            action: if stop {
                Action::stop()
            } else {
                primitive_action(self.primitives[primitive])
            },
            primitive,
            stop_probability,
            distance_m: distance_m.max(0.0),
            visible_probability,
            goal_pose: [gp[0] * 4.0, gp[1] * 4.0, gp[3].atan2(gp[2])],
            goal_cells,
        })
    }

    /// After the environment executed `executed` (its first waypoint counts) and reported
    /// whether it collided: the decided frame joins the history and odometry moves on.
    pub fn advance(&mut self, executed: &Action, collided: bool) {
        if let Some((pooled, step)) = self.last.take() {
            self.history.push_back(Past { pooled, pose: self.pose, step });
            while self.history.len() > self.net.config().history_window {
                self.history.pop_front();
            }
        }
        let w = if executed.stop { [0.0; 3] } else { executed.waypoints[0] };
        self.pose = dead_reckon(self.pose, w, collided);
        self.moves.push((w, collided));
        self.step += 1;
    }
}
