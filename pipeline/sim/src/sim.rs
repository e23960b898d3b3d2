//! The built-in simulator: a scene, its grid, the camera and the agent's motion.

use std::time::Instant;

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::env::{
    Action, Environment, EpisodeSpec, GroundTruth, MAX_STEP_M, MAX_TURN_RAD, Observation,
    STEP_MICROS, StepOutcome, StepTiming,
};
use crate::geometry::{Grid, Viewpoint, check_reachability, viewpoint};
use crate::render::{CameraConfig, Frame, RenderMeta, render};
use crate::scene::{Scene, SceneFile};

/// The largest camera side the renderer accepts (a frame is width x height x 3 bytes, and
/// its per-column buffers scale with the width).
pub const MAX_CAMERA_SIDE: u32 = 4096;

/// Simulator settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    pub camera: CameraConfig,
    /// Ground-truth success: stopped within this geodesic distance of the goal viewpoint...
    pub success_radius_m: f32,
    /// ...and facing within this many degrees of the goal viewpoint's heading.
    pub success_yaw_deg: f32,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self { camera: CameraConfig::default(), success_radius_m: 1.0, success_yaw_deg: 45.0 }
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap(a: f32) -> f32 {
    let mut a = a % std::f32::consts::TAU;
    if a > std::f32::consts::PI {
        a -= std::f32::consts::TAU;
    } else if a <= -std::f32::consts::PI {
        a += std::f32::consts::TAU;
    }
    a
}

/// The simulator. Deterministic: no randomness at all after construction except what the
/// caller passes in (start poses come from the caller's seeded RNG).
#[derive(Debug, Clone)]
pub struct Simulator {
    file: SceneFile,
    scene: Scene,
    grid: Grid,
    main: Vec<bool>,
    cfg: SimConfig,
    pose: [f32; 3],
    step: u32,
    max_steps: u32,
    t_micros: i64,
    path: f32,
    stopped: bool,
    goal: Option<[f32; 3]>,
    goal_field: Option<Vec<f32>>,
    start_geodesic: Option<f32>,
    /// Keep each observed frame's render metadata ([`Self::last_render_meta`]).
    keep_meta: bool,
    last_meta: Option<RenderMeta>,
}

impl Simulator {
    /// Validates `file`, rasterises it and checks that every room and object is reachable.
    pub fn new(file: SceneFile, cfg: SimConfig) -> Result<Self, SimError> {
        let (width, height) = (cfg.camera.width, cfg.camera.height);
        if width == 0 || height == 0 || width > MAX_CAMERA_SIDE || height > MAX_CAMERA_SIDE {
            return Err(SimError::BadCamera {
                width,
                height,
                reason: format!("each side must be 1-{MAX_CAMERA_SIDE} pixels"),
            });
        }
        let scene = file.validate()?;
        let grid = Grid::build(&scene);
        let main = check_reachability(&scene, &grid)?;
        // Every state of a dynamic scene must be valid too.
        for ev in &file.events {
            let later = file.validate_at_episode(ev.after_episode)?;
            check_reachability(&later, &Grid::build(&later))?;
        }
        let start = scene.starts.first().copied().unwrap_or_else(|| {
            let c = (0..main.len()).find(|c| main[*c]).unwrap_or(0);
            let p = grid.centre_of(c);
            [p[0], p[1], 0.0]
        });
        Ok(Self {
            file,
            scene,
            grid,
            main,
            cfg,
            pose: start,
            step: 0,
            max_steps: crate::env::MAX_STEPS,
            t_micros: 0,
            path: 0.0,
            stopped: false,
            goal: None,
            goal_field: None,
            start_geodesic: None,
            keep_meta: false,
            last_meta: None,
        })
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Simulated time since the simulator was made (it runs on across episodes).
    pub fn elapsed_micros(&self) -> i64 {
        self.t_micros
    }

    /// Mask of the cells in the plan's main connected component.
    pub fn reachable(&self) -> &[bool] {
        &self.main
    }

    /// `pose` when its cell is in the plan's main connected component, else the centre of the
    /// nearest cell that is (ties to the lowest cell index), with `pose`'s yaw: a goal the
    /// agent can walk to. A memory keyframe's pose can lie outside it once a dynamic scene's
    /// change has closed the spot, and `reset` refuses such a goal.
    pub fn nearest_reachable(&self, pose: [f32; 3]) -> [f32; 3] {
        if self.grid.cell_of(pose[0], pose[1]).is_some_and(|c| self.main[c]) {
            return pose;
        }
        let d2 = |c: usize| {
            let p = self.grid.centre_of(c);
            (p[0] - pose[0]).powi(2) + (p[1] - pose[1]).powi(2)
        };
        let nearest = (0..self.main.len())
            .filter(|&c| self.main[c])
            .min_by(|&a, &b| d2(a).total_cmp(&d2(b)).then(a.cmp(&b)));
        match nearest {
            Some(c) => {
                let p = self.grid.centre_of(c);
                [p[0], p[1], pose[2]]
            }
            None => pose,
        }
    }

    /// Renders from any pose (goal images are renders at viewpoints).
    pub fn render_at(&self, pose: [f32; 3], meta: bool) -> (Frame, Option<RenderMeta>) {
        render(&self.scene, &self.grid, &self.cfg.camera, pose, meta)
    }

    /// Goal viewpoint of object `k`.
    pub fn viewpoint(&self, k: usize) -> Option<Viewpoint> {
        viewpoint(&self.scene, &self.grid, &self.main, k)
    }

    /// The object viewpoint nearest to `from` by geodesic distance among those `keep`
    /// accepts (given the object's index and the viewpoint's pose); ties go to the lower
    /// index. `None` when none is kept and reachable.
    pub fn nearest_viewpoint(
        &self,
        from: [f32; 3],
        keep: impl Fn(usize, [f32; 3]) -> bool,
    ) -> Option<[f32; 3]> {
        let field = self.grid.distance_field([from[0], from[1]]);
        (0..self.scene.objects.len())
            .filter_map(|k| self.viewpoint(k).map(|vp| (k, [vp.x, vp.y, vp.yaw])))
            .filter_map(|(k, p)| Some((field[self.grid.cell_of(p[0], p[1])?], k, p)))
            .filter(|&(d, k, p)| d.is_finite() && keep(k, p))
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, _, p)| p)
    }

    /// A view *of* object `k` rather than its canonical viewpoint: a reachable pose
    /// `distance_m` (min, max) from it with a line of sight, facing it within 0.5 rad, from
    /// which it covers at least `min_share` of the frame. What a memory keyframe of the
    /// object looks like (a frame an explorer happened to take with it in view). `None`
    /// after 100 draws without one.
    pub fn view_of_object(
        &self,
        k: usize,
        distance_m: [f32; 2],
        min_share: f32,
        rng: &mut impl Rng,
    ) -> Option<[f32; 3]> {
        let o = self.scene.objects.get(k)?;
        let (lo, hi) = (distance_m[0], distance_m[1].max(distance_m[0] + 1e-3));
        for _ in 0..100 {
            let d = rng.random_range(lo..hi);
            let a = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
            let (x, y) = (o.x + a.cos() * d, o.y + a.sin() * d);
            let yaw = (o.y - y).atan2(o.x - x) + rng.random_range(-0.5..0.5);
            let reachable = self.grid.cell_of(x, y).is_some_and(|c| self.main[c]);
            if !reachable || !self.grid.line_of_sight([x, y], [o.x, o.y]) {
                continue;
            }
            let (_, meta) = self.render_at([x, y, yaw], true);
            let share = meta
                .and_then(|m| m.objects.iter().find(|v| v.id == o.id).map(|v| v.pixel_share))
                .unwrap_or(0.0);
            if share >= min_share {
                return Some([x, y, yaw]);
            }
        }
        None
    }

    /// A uniformly drawn reachable pose.
    pub fn random_pose(&self, rng: &mut impl Rng) -> [f32; 3] {
        let cells: Vec<usize> = (0..self.main.len()).filter(|c| self.main[*c]).collect();
        let c = cells[rng.random_range(0..cells.len())];
        let p = self.grid.centre_of(c);
        [p[0], p[1], rng.random_range(-std::f32::consts::PI..std::f32::consts::PI)]
    }

    /// Moves the scene to the state of episode `index` (dynamic scenes); returns whether it
    /// changed.
    pub fn set_episode(&mut self, index: u32) -> Result<bool, SimError> {
        let applied = self.file.events.iter().filter(|e| e.after_episode <= index).count();
        if applied == self.scene.events_applied {
            return Ok(false);
        }
        self.scene = self.file.validate_at_episode(index)?;
        self.grid = Grid::build(&self.scene);
        self.main = check_reachability(&self.scene, &self.grid)?;
        Ok(true)
    }

    /// Distance field to the current goal (cached per episode).
    pub fn goal_field(&self) -> Option<&[f32]> {
        self.goal_field.as_deref()
    }

    pub fn goal(&self) -> Option<[f32; 3]> {
        self.goal
    }

    /// The expert's action from the current pose towards the episode's goal (`None` without a
    /// goal or when it cannot be reached). Uses the cached distance field, no copy.
    pub fn expert_action(&self, cfg: &crate::expert::ExpertConfig) -> Option<crate::env::Action> {
        let (goal, field) = (self.goal?, self.goal_field.as_deref()?);
        crate::expert::expert_action(&self.grid, field, self.pose, goal, cfg)
    }

    /// With `keep`, every observation's frame is rendered with its metadata, kept for
    /// [`Self::last_render_meta`] (the searching expert's labels read what was in view).
    pub fn set_keep_render_meta(&mut self, keep: bool) {
        self.keep_meta = keep;
        self.last_meta = None;
    }

    /// The metadata of the last observed frame (ground truth: for labels and evaluation, never
    /// for a policy), when [`Self::set_keep_render_meta`] is on.
    pub fn last_render_meta(&self) -> Option<&RenderMeta> {
        self.last_meta.as_ref()
    }

    fn observe(&mut self, collision: bool) -> (Observation, u32) {
        let t0 = Instant::now();
        let (frame, meta) = self.render_at(self.pose, self.keep_meta);
        self.last_meta = meta;
        let render_micros = t0.elapsed().as_micros() as u32;
        (Observation { frame, step: self.step, t_micros: self.t_micros, collision }, render_micros)
    }

    fn geodesic(&self, p: [f32; 2]) -> Option<f32> {
        let field = self.goal_field.as_ref()?;
        let c = self.grid.cell_of(p[0], p[1])?;
        field[c].is_finite().then_some(field[c])
    }
}

impl Environment for Simulator {
    fn reset(&mut self, spec: &EpisodeSpec) -> Result<Observation, SimError> {
        self.set_episode(spec.episode_index)?;
        let [x, y, _] = spec.start;
        if !self.grid.is_passable(x, y) {
            return Err(SimError::BadPose {
                x,
                y,
                reason: "not a free position for the agent".into(),
            });
        }
        self.pose = [x, y, wrap(spec.start[2])];
        self.step = 0;
        self.max_steps = spec.max_steps;
        self.path = 0.0;
        self.stopped = false;
        self.goal = spec.goal;
        self.goal_field = spec.goal.map(|g| self.grid.distance_field([g[0], g[1]]));
        // l for SPL: the grid shortest path, string-pulled (the 8-connected grid length
        // overestimates a straight-line path by up to 8%).
        self.start_geodesic = self.goal_field.as_ref().and_then(|f| {
            let path = self.grid.descend(f, [x, y])?;
            Some(crate::expert::pulled_length(&self.grid, &path))
        });
        if spec.goal.is_some() && self.start_geodesic.is_none() {
            return Err(SimError::BadPose {
                x,
                y,
                reason: "the goal cannot be reached from here".into(),
            });
        }
        Ok(self.observe(false).0)
    }

    fn step(&mut self, action: &Action) -> Result<StepOutcome, SimError> {
        if self.stopped || self.step >= self.max_steps {
            return Err(SimError::EpisodeOver);
        }
        let t0 = Instant::now();
        self.step += 1;
        self.t_micros += STEP_MICROS;
        let mut collision = false;
        if action.stop {
            self.stopped = true;
        } else {
            let w =
                action.waypoints[0].map(|v| if v.is_finite() { v.clamp(-1.0, 1.0) } else { 0.0 });
            let (fx, fy) = (w[0] * MAX_STEP_M, w[1] * MAX_STEP_M);
            let raw = (fx * fx + fy * fy).sqrt();
            // Speed limit: at most MAX_STEP_M per step, in the waypoint's direction.
            let len = raw.min(MAX_STEP_M);
            if len > 1e-6 {
                let yaw = self.pose[2];
                let dir = (
                    (fx * yaw.cos() - fy * yaw.sin()) / raw,
                    (fx * yaw.sin() + fy * yaw.cos()) / raw,
                );
                // Sub-steps of 2 cm: stop at the last free one on contact.
                let n = (len / 0.02).ceil() as usize;
                for _ in 0..n {
                    let (nx, ny) = (
                        self.pose[0] + dir.0 * len / n as f32,
                        self.pose[1] + dir.1 * len / n as f32,
                    );
                    if !self.grid.is_passable(nx, ny) {
                        collision = true;
                        break;
                    }
                    self.path += len / n as f32;
                    self.pose[0] = nx;
                    self.pose[1] = ny;
                }
            }
            self.pose[2] = wrap(self.pose[2] + w[2] * MAX_TURN_RAD);
        }
        let motion_micros = t0.elapsed().as_micros() as u32;
        let (observation, render_micros) = self.observe(collision);
        let done = self.stopped || self.step >= self.max_steps;
        Ok(StepOutcome {
            observation,
            collision,
            done,
            stopped: self.stopped,
            ended_without_outcome: false,
            timing: StepTiming { motion_micros, render_micros },
        })
    }

    fn source(&self) -> String {
        format!("sim:{}", self.scene.name)
    }
}

impl GroundTruth for Simulator {
    fn true_pose(&self) -> [f32; 3] {
        self.pose
    }

    fn geodesic_to_goal(&self) -> Option<f32> {
        self.geodesic([self.pose[0], self.pose[1]])
    }

    fn shortest_path_length(&self) -> Option<f32> {
        self.start_geodesic
    }

    fn path_length(&self) -> f32 {
        self.path
    }

    fn at_goal(&self) -> bool {
        let (Some(goal), Some(d)) = (self.goal, self.geodesic_to_goal()) else {
            return false;
        };
        d <= self.cfg.success_radius_m
            && wrap(self.pose[2] - goal[2]).abs().to_degrees() <= self.cfg.success_yaw_deg
    }

    fn success(&self) -> bool {
        self.stopped && self.at_goal()
    }
}
