//! The feature policy's controller: what turns the net's per-frame perception into motion.
//!
//! The net says, for each frame, whether the goal is in view and where its view is (a pose in
//! the robot frame), how far it is, whether the robot is inside the success region, and the
//! range to the nearest obstacle per image column (the structural encoder's depth head). The
//! controller keeps what a frame alone cannot: an occupancy grid of the episode in the
//! odometry frame ([`OccupancyMap`]) and a belief of where the goal view is, fused over the
//! frames that saw it. Then, like the searching expert it replaces (and like modular
//! image-goal agents, e.g. Krantz et al. 2023, "Navigating to Objects Specified by Images"):
//! look around first; walk to the goal belief once there is one; otherwise walk to the
//! nearest frontier of the grid; stop when the stop head says the robot is inside the
//! success region. Paths are shortest paths on the grid, followed by pure pursuit in the
//! 8-waypoint action format.

use alldaynav_sim::env::{Action, MAX_STEP_M, MAX_TURN_RAD, WAYPOINTS};
use alldaynav_sim::sim::wrap;
use serde::{Deserialize, Serialize};

use crate::nav::mapping::{MapConfig, OccupancyMap};
use crate::nav::scan_match::{ScanMatchConfig, match_scan};

/// Every setting of the controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    pub map: MapConfig,
    /// Steps of the look-around in place at the start (8 x 30 degrees: the full circle with a
    /// 120 degree camera), cut short when the goal comes into view.
    pub scan_steps: u32,
    /// A frame counts as seeing the goal at this in-view probability.
    pub visible_threshold: f32,
    /// Stop at this stop-head probability anywhere...
    pub stop_threshold: f32,
    /// ...or at this one when at the goal belief and facing its heading (within
    /// `aligned_deg`): the belief brings the robot into the middle of the success region,
    /// where the head is surer than at its edge.
    pub stop_threshold_at_belief: f32,
    pub aligned_deg: f32,
    /// Each earlier estimate's weight is multiplied by this at every new one.
    pub belief_decay: f32,
    /// Pure pursuit's lookahead along the path, metres.
    pub lookahead_m: f32,
    /// Move only towards a point within this many degrees of the heading; turn first otherwise.
    pub face_within_deg: f32,
    /// Within this distance of the goal belief, turn to its heading instead of moving.
    pub arrive_m: f32,
    /// A frontier target counts as reached within this distance.
    pub frontier_reached_m: f32,
    /// Extra cost of a frontier per radian off the heading (metres per radian).
    pub turn_cost_m_per_rad: f32,
    /// Steps spent at the goal belief without a stop before the belief is dropped.
    pub give_up_steps: u32,
    /// On the N-th give-up, stop at the goal belief instead of dropping it (0: never; 2
    /// measured best on the validation scenes, docs/experiments/2026-12-24-keyframe-goals.md).
    /// An episode that never stops always fails, while the belief is a fused estimate of
    /// where the goal view is: once the search has come back to it, it is the best guess.
    pub stop_after_give_ups: u32,
    /// A frontier not reached in this many steps is given up (and its surroundings with it).
    pub frontier_timeout_steps: u32,
    /// A second success detector, the paper's own (its reward compares embeddings): the
    /// cosine of SceneClip's embeddings of the frame and the goal image. Never stop below
    /// `similarity_veto_below` (`None`: no veto)...
    pub similarity_veto_below: Option<f32>,
    /// ...and also stop at `similarity_stop_at` or above when the stop head's probability is
    /// at least `stop_threshold_similar` (`None`: the stop head alone).
    pub similarity_stop_at: Option<f32>,
    pub stop_threshold_similar: f32,
    /// The best guess: from this step of the episode on (`None`: never), walk back to the pose
    /// where the success detector scored highest so far and stop there. It changes only
    /// episodes that have not stopped by then, and an episode that never stops always fails.
    /// 240 of the 300-step cap, ranked by similarity, measured best on the validation scenes
    /// (docs/experiments/2026-12-24-best-guess-stop.md).
    pub best_guess_after_steps: Option<u32>,
    /// What ranks the poses seen for the best guess.
    pub best_guess_score: BestGuessScore,
    /// Turn to face the goal before a stop (`None`: stop where the rule fired). When the stop
    /// head fires away from the goal belief (`stop_threshold`, or the similarity trigger) and
    /// the belief's heading is more than this many degrees off, turn in place towards it and
    /// stop once within it: the head says the robot is inside the success region, which
    /// turning in place does not leave, while its heading is the half of the region it
    /// judges worst (a stop inside 1 m facing more than 45 degrees away fails).
    pub align_before_stop_deg: Option<f32>,
    /// Path following keeps turning the way it turned last while it turns in place (`false`:
    /// every step picks its side afresh). Each new heading adds a range scan to the map,
    /// which can move the path's first clear point to the other side: without the commitment
    /// the robot can turn left and right in place for the rest of the episode.
    pub commit_turns: bool,
    /// Form a belief from the frame that saw the goal most surely since the last look-around
    /// began, at this in-view probability or above, when the look-around ends without one
    /// (`None`: only frames at `visible_threshold`). 0.3 measured best on the validation
    /// scenes (docs/experiments/2026-12-25-belief-fallback.md): a tenth of the near-start
    /// failures never had a frame at 0.6, while their surest frame's estimate was often
    /// within a metre.
    pub fallback_visible_threshold: Option<f32>,
    /// On the `stop_after_give_ups`-th give-up, walk to the best guess and stop there
    /// (`false`: stop at the goal belief where the give-up happened, which the stop head
    /// has just refused twice).
    pub last_give_up_to_best_guess: bool,
    /// Once per belief, within `scan_match_within_m` of it, fit the goal image's predicted
    /// range scan into the map near it and move the belief to the best fit; later sightings
    /// still move it (`None`: the fused estimates alone). See [`crate::nav::scan_match`].
    /// Off: it halves the belief's heading error but did not raise SR beyond noise.
    pub scan_match: Option<ScanMatchConfig>,
    pub scan_match_within_m: f32,
}

/// What ranks the poses of an episode for [`ControllerConfig::best_guess_after_steps`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BestGuessScore {
    /// The stop head's probability of being inside the success region.
    StopHead,
    /// The cosine of SceneClip's embeddings of the frame and the goal image (the stop head
    /// where the caller gives none).
    Similarity,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            map: MapConfig::default(),
            scan_steps: 8,
            visible_threshold: 0.6,
            stop_threshold: 0.95,
            stop_threshold_at_belief: 0.5,
            aligned_deg: 20.0,
            belief_decay: 0.8,
            lookahead_m: 0.6,
            face_within_deg: 30.0,
            arrive_m: 0.35,
            frontier_reached_m: 0.3,
            turn_cost_m_per_rad: 0.6,
            give_up_steps: 12,
            stop_after_give_ups: 2,
            frontier_timeout_steps: 40,
            similarity_veto_below: None,
            similarity_stop_at: None,
            stop_threshold_similar: 0.5,
            best_guess_after_steps: Some(240),
            best_guess_score: BestGuessScore::Similarity,
            align_before_stop_deg: None,
            commit_turns: false,
            fallback_visible_threshold: Some(0.3),
            last_give_up_to_best_guess: true,
            scan_match: None,
            scan_match_within_m: 1.0,
        }
    }
}

/// What the net perceived in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Perception {
    pub visible_probability: f32,
    /// The goal view's pose in the robot frame (x, y metres, yaw).
    pub goal_pose: [f32; 3],
    pub distance_m: f32,
    pub stop_probability: f32,
    /// Range to the nearest obstacle per depth column, left to right, metres.
    pub ranges: Vec<f32>,
    /// Cosine of the frame's and the goal image's embeddings, where the caller has them.
    pub goal_similarity: Option<f32>,
}

/// What the controller is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Scan,
    Explore,
    Approach,
    Stop,
}

/// Which rule ended the episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The stop head was sure (`stop_threshold`).
    StopHead,
    /// At the goal belief, facing its heading, the stop head agreed (`stop_threshold_at_belief`).
    StopHeadAtBelief,
    /// The embedding similarity trigger (`similarity_stop_at`).
    Similar,
    /// The N-th give-up at the goal belief (`stop_after_give_ups`).
    GaveUp,
    /// At the best guess (`best_guess_after_steps`).
    BestGuess,
    /// The best guess was out of the map's reach.
    BestGuessOutOfReach,
    /// The stop head or the similarity trigger fired, then the robot turned to the goal
    /// belief's heading (`align_before_stop_deg`).
    Aligned,
}

#[derive(Debug, Clone, Copy)]
struct Belief {
    x: f32,
    y: f32,
    c: f32,
    s: f32,
    weight: f32,
}

/// One episode of the controller.
#[derive(Debug, Clone)]
pub struct Controller {
    cfg: ControllerConfig,
    map: OccupancyMap,
    /// Angle of each depth column off the heading (left positive).
    angles: Vec<f32>,
    scan_left: u32,
    belief: Option<Belief>,
    frontier: Option<[f32; 2]>,
    frontier_steps: u32,
    /// Frontier targets given up: none is chosen within 0.6 m of one.
    given_up: Vec<[f32; 2]>,
    at_belief_steps: u32,
    give_ups: u32,
    phase: Phase,
    steps: u32,
    /// The highest-scoring pose so far (score, pose) for the best guess.
    best_seen: Option<(f32, [f32; 3])>,
    /// Walking to the best guess: the belief is that pose and no longer moves.
    guessing: bool,
    /// Turning to the belief's heading before a stop (`align_before_stop_deg`).
    aligning: bool,
    /// The side (+1 left, -1 right) of path following's last turn in place, while the steps
    /// since have all been such turns (0 otherwise).
    pursuit_turn: f32,
    /// Whether this step's action came from path following.
    pursued: bool,
    stop_reason: Option<StopReason>,
    /// The surest sighting since the last look-around began, in the odometry frame, with
    /// its in-view probability (`fallback_visible_threshold`).
    surest_sighting: Option<(f32, Belief)>,
    /// The goal image's predicted ranges per depth column (`scan_match`).
    goal_scan: Option<Vec<f32>>,
    /// The current belief has been fitted by scan matching.
    matched: bool,
}

impl Controller {
    /// A new episode for a camera of `fov_deg` and `width` pixels whose ranges come in
    /// `columns` equal bands of the image.
    pub fn new(cfg: ControllerConfig, fov_deg: f32, width: u32, columns: usize) -> Self {
        let w = width as f32;
        let f = (w / 2.0) / (fov_deg.to_radians() / 2.0).tan();
        let angles = (0..columns)
            .map(|i| {
                let col = (i as f32 + 0.5) * w / columns as f32;
                ((w / 2.0 - col) / f).atan()
            })
            .collect();
        Self {
            map: OccupancyMap::new(cfg.map),
            scan_left: cfg.scan_steps,
            cfg,
            angles,
            belief: None,
            frontier: None,
            frontier_steps: 0,
            given_up: Vec::new(),
            at_belief_steps: 0,
            give_ups: 0,
            phase: Phase::Scan,
            steps: 0,
            best_seen: None,
            guessing: false,
            aligning: false,
            pursuit_turn: 0.0,
            pursued: false,
            stop_reason: None,
            surest_sighting: None,
            goal_scan: None,
            matched: false,
        }
    }

    /// Gives the goal image's predicted ranges (one per depth column), for `scan_match`.
    pub fn with_goal_scan(mut self, ranges: Vec<f32>) -> Self {
        self.goal_scan = Some(ranges);
        self
    }

    /// Which rule stopped the episode, once it has stopped.
    pub fn stop_reason(&self) -> Option<StopReason> {
        self.stop_reason
    }

    fn stop_for(&mut self, reason: StopReason) -> Action {
        tracing::debug!(?reason, step = self.steps, give_ups = self.give_ups, "controller stops");
        self.phase = Phase::Stop;
        self.stop_reason = Some(reason);
        Action::stop()
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    pub fn map(&self) -> &OccupancyMap {
        &self.map
    }

    /// Whether the current goal belief was fitted by scan matching (`scan_match`).
    pub fn belief_fitted(&self) -> bool {
        self.matched
    }

    /// The goal belief's pose in the odometry frame, if any.
    pub fn goal_belief(&self) -> Option<[f32; 3]> {
        self.belief.map(|b| [b.x, b.y, b.s.atan2(b.c)])
    }

    /// One control step at odometry pose `pose`; `bumped` is where the last move collided
    /// (its direction, world frame), if it did.
    pub fn step(&mut self, pose: [f32; 3], bumped: Option<f32>, p: &Perception) -> Action {
        self.pursued = false;
        let a = self.step_inner(pose, bumped, p);
        if !self.pursued {
            self.pursuit_turn = 0.0;
        }
        tracing::trace!(
            step = self.steps,
            ?pose,
            phase = ?self.phase,
            belief = ?self.goal_belief(),
            frontier = ?self.frontier,
            at_belief_steps = self.at_belief_steps,
            first = ?a.waypoints[0],
            "controller step"
        );
        a
    }

    fn step_inner(&mut self, pose: [f32; 3], bumped: Option<f32>, p: &Perception) -> Action {
        self.map.integrate_scan(pose, &self.angles, &p.ranges);
        self.map.mark_free(pose[0], pose[1], 0.1);
        if let Some(dir) = bumped {
            // Something is right there, across the direction of the move.
            for off in [-0.35f32, 0.0, 0.35] {
                let a = dir + off;
                self.map.mark_bump(pose[0] + 0.3 * a.cos(), pose[1] + 0.3 * a.sin());
            }
            self.frontier = None;
        }
        self.steps += 1;
        self.track_best_guess(pose, p);
        self.note_sighting(pose, p);
        if !self.guessing && p.visible_probability >= self.cfg.visible_threshold {
            self.update_belief(pose, p);
        }
        self.fit_belief_by_scan(pose);
        let at_belief = self.belief.is_some_and(|b| {
            (b.x - pose[0]).hypot(b.y - pose[1]) <= self.cfg.arrive_m
                && wrap(b.s.atan2(b.c) - pose[2]).abs() <= self.cfg.aligned_deg.to_radians()
        });
        if self.aligning {
            return match self.alignment_turn(pose) {
                Some(turn) => turn,
                None => self.stop_for(StopReason::Aligned),
            };
        }
        if let Some(reason) = self.stops(at_belief, p) {
            if matches!(reason, StopReason::StopHead | StopReason::Similar)
                && let Some(turn) = self.alignment_turn(pose)
            {
                self.aligning = true;
                return turn;
            }
            return self.stop_for(reason);
        }
        if self.guessing && at_belief {
            return self.stop_for(StopReason::BestGuess);
        }
        if self.belief.is_none() && self.scan_left > 0 {
            self.scan_left -= 1;
            self.phase = Phase::Scan;
            return turn_in_place(1.0);
        }
        self.scan_left = 0;
        if self.belief.is_none() {
            self.adopt_surest_sighting();
        }
        if bumped.is_some() {
            // Back off a little before planning around it.
            return Action { waypoints: [[-0.5, 0.0, 0.0]; WAYPOINTS], stop: false };
        }
        if let Some(a) = self.approach(pose) {
            if a.stop {
                let reason = if self.guessing { StopReason::BestGuess } else { StopReason::GaveUp };
                return self.stop_for(reason);
            }
            self.phase = Phase::Approach;
            return a;
        }
        if self.guessing {
            // The best guess is out of the map's reach: this is as close as it gets.
            return self.stop_for(StopReason::BestGuessOutOfReach);
        }
        self.phase = Phase::Explore;
        self.explore(pose)
    }

    /// The stop rule: the stop head (surer away from the goal belief), with the embedding
    /// similarity as a veto and as a second detector where configured.
    fn stops(&self, at_belief: bool, p: &Perception) -> Option<StopReason> {
        let sim = p.goal_similarity;
        let vetoed = matches!((self.cfg.similarity_veto_below, sim), (Some(v), Some(s)) if s < v);
        let similar = matches!((self.cfg.similarity_stop_at, sim), (Some(t), Some(s)) if s >= t);
        if vetoed {
            None
        } else if p.stop_probability >= self.cfg.stop_threshold {
            Some(StopReason::StopHead)
        } else if at_belief && p.stop_probability >= self.cfg.stop_threshold_at_belief {
            Some(StopReason::StopHeadAtBelief)
        } else if similar && p.stop_probability >= self.cfg.stop_threshold_similar {
            Some(StopReason::Similar)
        } else {
            None
        }
    }

    /// The turn towards the goal belief's heading while it is more than
    /// `align_before_stop_deg` off (`None`: aligned, no belief, or the option is off).
    fn alignment_turn(&self, pose: [f32; 3]) -> Option<Action> {
        let limit = self.cfg.align_before_stop_deg?.to_radians();
        let b = self.belief?;
        let err = wrap(b.s.atan2(b.c) - pose[2]);
        (err.abs() > limit).then(|| turn_in_place((err / MAX_TURN_RAD).clamp(-1.0, 1.0)))
    }

    /// Keeps the highest-scoring pose so far and, once the episode has run past
    /// `best_guess_after_steps`, makes it the belief to walk to and stop at.
    fn track_best_guess(&mut self, pose: [f32; 3], p: &Perception) {
        let score = match (self.cfg.best_guess_score, p.goal_similarity) {
            (BestGuessScore::Similarity, Some(s)) => s,
            _ => p.stop_probability,
        };
        if self.best_seen.is_none_or(|(b, _)| score > b) {
            self.best_seen = Some((score, pose));
        }
        if !self.guessing && self.cfg.best_guess_after_steps.is_some_and(|n| self.steps > n) {
            self.start_guessing();
        }
    }

    /// Makes the best-scoring pose so far the belief to walk to and stop at; false when
    /// there is none.
    fn start_guessing(&mut self) -> bool {
        let Some((_, [x, y, yaw])) = self.best_seen else { return false };
        self.guessing = true;
        self.belief = Some(Belief { x, y, c: yaw.cos(), s: yaw.sin(), weight: 1.0 });
        self.at_belief_steps = 0;
        self.scan_left = 0;
        true
    }

    /// The frame's estimate of the goal view in the odometry frame, with its weight.
    fn sighting(pose: [f32; 3], p: &Perception) -> (f32, f32, f32, f32) {
        let [gx, gy, gyaw] = p.goal_pose;
        let (c, s) = (pose[2].cos(), pose[2].sin());
        let (x, y) = (pose[0] + c * gx - s * gy, pose[1] + s * gx + c * gy);
        // Near views localise better: their estimates weigh more.
        let w = p.visible_probability / (1.0 + 0.5 * p.distance_m.max(0.0));
        (x, y, pose[2] + gyaw, w)
    }

    /// Once per belief, when the robot comes within `scan_match_within_m` of it: the goal
    /// scan's best fit near it becomes the belief.
    fn fit_belief_by_scan(&mut self, pose: [f32; 3]) {
        let (Some(cfg), Some(scan), Some(b)) = (&self.cfg.scan_match, &self.goal_scan, self.belief)
        else {
            return;
        };
        if self.matched
            || self.guessing
            || (b.x - pose[0]).hypot(b.y - pose[1]) > self.cfg.scan_match_within_m
        {
            return;
        }
        self.matched = true;
        let prior = [b.x, b.y, b.s.atan2(b.c)];
        if let Some(m) = match_scan(&self.map, prior, &self.angles, scan, cfg) {
            tracing::debug!(step = self.steps, ?prior, fitted = ?m.pose, m.mean_likelihood, "belief fitted by scan matching");
            let [x, y, yaw] = m.pose;
            self.belief = Some(Belief { x, y, c: yaw.cos(), s: yaw.sin(), weight: b.weight });
        }
    }

    fn note_sighting(&mut self, pose: [f32; 3], p: &Perception) {
        let Some(t) = self.cfg.fallback_visible_threshold else { return };
        let v = p.visible_probability;
        if v >= t && self.surest_sighting.is_none_or(|(best, _)| v > best) {
            let (x, y, yaw, w) = Self::sighting(pose, p);
            self.surest_sighting =
                Some((v, Belief { x, y, c: yaw.cos(), s: yaw.sin(), weight: w }));
        }
    }

    fn adopt_surest_sighting(&mut self) {
        if let Some((v, b)) = self.surest_sighting.take() {
            tracing::debug!(step = self.steps, visible = v, "belief from the surest sighting");
            self.belief = Some(b);
        }
    }

    fn update_belief(&mut self, pose: [f32; 3], p: &Perception) {
        let (x, y, yaw, w) = Self::sighting(pose, p);
        let b = self.belief.get_or_insert(Belief { x, y, c: 0.0, s: 0.0, weight: 0.0 });
        let old = b.weight * self.cfg.belief_decay;
        let total = old + w;
        b.x = (b.x * old + x * w) / total;
        b.y = (b.y * old + y * w) / total;
        b.c = (b.c * old + yaw.cos() * w) / total;
        b.s = (b.s * old + yaw.sin() * w) / total;
        b.weight = total;
    }

    fn approach(&mut self, pose: [f32; 3]) -> Option<Action> {
        let b = self.belief?;
        let d = (b.x - pose[0]).hypot(b.y - pose[1]);
        if d <= self.cfg.arrive_m {
            self.at_belief_steps += 1;
            if self.at_belief_steps > self.cfg.give_up_steps {
                return self.give_up(pose);
            }
            let err = wrap(b.s.atan2(b.c) - pose[2]);
            return Some(turn_in_place((err / MAX_TURN_RAD).clamp(-1.0, 1.0)));
        }
        let (_, dist) = self.map.distances_from([pose[0], pose[1]], true)?;
        let to = self.map.nearest_reached(&dist, [b.x, b.y], 0.6)?;
        let path = self.map.path_to(&dist, to)?;
        let a = self.pursue(pose, &path, Some([b.x, b.y]));
        Some(self.committed(a))
    }

    /// The stop head did not agree at the goal belief: a stop on the N-th give-up (at the
    /// best guess, where configured), else the belief dropped and a new look-around.
    fn give_up(&mut self, pose: [f32; 3]) -> Option<Action> {
        self.at_belief_steps = 0;
        self.give_ups += 1;
        if !self.guessing
            && self.give_ups == self.cfg.stop_after_give_ups
            && self.cfg.last_give_up_to_best_guess
            && self.start_guessing()
        {
            return self.approach(pose);
        }
        if self.guessing || self.give_ups == self.cfg.stop_after_give_ups {
            return Some(Action::stop());
        }
        // The stop head does not agree this is the goal: look for it again.
        self.belief = None;
        self.matched = false;
        self.scan_left = self.cfg.scan_steps;
        self.surest_sighting = None;
        Some(turn_in_place(1.0))
    }

    fn explore(&mut self, pose: [f32; 3]) -> Action {
        let reached = self.frontier.is_none_or(|f| {
            let near = (f[0] - pose[0]).hypot(f[1] - pose[1]) <= self.cfg.frontier_reached_m;
            let still = self.map.cell_of(f[0], f[1]).is_some_and(|c| self.map.is_frontier(c));
            near || !still
        });
        let Some((_, dist)) = self.map.distances_from([pose[0], pose[1]], false) else {
            return turn_in_place(1.0);
        };
        self.frontier_steps += 1;
        if let Some(f) = self.frontier
            && !reached
            && self.frontier_steps > self.cfg.frontier_timeout_steps
        {
            self.given_up.push(f);
            self.frontier = None;
        }
        if reached || self.frontier.is_none() {
            self.frontier = self.pick_frontier(pose, &dist);
            self.frontier_steps = 0;
        }
        let Some(f) = self.frontier else {
            // Nothing known to explore: turn and let the scan open the map.
            return turn_in_place(1.0);
        };
        let path = self.map.cell_of(f[0], f[1]).and_then(|c| self.map.path_to(&dist, c));
        match path {
            Some(path) => {
                let a = self.pursue(pose, &path, None);
                self.committed(a)
            }
            None => {
                self.frontier = None;
                turn_in_place(1.0)
            }
        }
    }

    fn pick_frontier(&self, pose: [f32; 3], dist: &[f32]) -> Option<[f32; 2]> {
        let cell = self.map.config().cell_m;
        OccupancyMap::reachable_cells(dist)
            .filter(|c| self.map.is_frontier(*c))
            .filter(|c| {
                let p = self.map.centre_of(*c);
                self.given_up.iter().all(|g| (g[0] - p[0]).hypot(g[1] - p[1]) > 0.6)
            })
            .map(|c| {
                let p = self.map.centre_of(c);
                let bearing = wrap((p[1] - pose[1]).atan2(p[0] - pose[0]) - pose[2]).abs();
                // Frontiers right under the robot teach nothing new.
                let near = (p[0] - pose[0]).hypot(p[1] - pose[1]) < 0.4;
                let cost = dist[c] * cell
                    + self.cfg.turn_cost_m_per_rad * bearing
                    + if near { 5.0 } else { 0.0 };
                (cost, c)
            })
            .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
            .map(|(_, c)| self.map.centre_of(c))
    }

    /// `a` from path following, with its turn in place kept on the side of the last one
    /// (`commit_turns`).
    fn committed(&mut self, mut a: Action) -> Action {
        self.pursued = true;
        let [fx, fy, turn] = a.waypoints[0];
        let in_place = fx.hypot(fy) < 1e-4 && turn.abs() > 1e-4;
        if !in_place {
            self.pursuit_turn = 0.0;
            return a;
        }
        if self.cfg.commit_turns && self.pursuit_turn * turn < 0.0 {
            a = turn_in_place(self.pursuit_turn * turn.abs());
        }
        self.pursuit_turn = a.waypoints[0][2].signum();
        a
    }

    /// Pure pursuit along `path` from `pose`, simulated for the 8 waypoints; towards `end`
    /// when the path's end is in reach.
    fn pursue(&self, pose: [f32; 3], path: &[[f32; 2]], end: Option<[f32; 2]>) -> Action {
        let mut a = Action { waypoints: [[0.0; 3]; WAYPOINTS], stop: false };
        let (mut x, mut y, mut yaw) = (pose[0], pose[1], pose[2]);
        let face = self.cfg.face_within_deg.to_radians();
        let mut points: Vec<[f32; 2]> = path.to_vec();
        if let Some(e) = end {
            points.push(e);
        }
        for k in 0..WAYPOINTS {
            // The furthest point within the lookahead that is in a clear line.
            let mut target = points.last().copied().unwrap_or([x, y]);
            let mut arc = 0.0;
            let mut prev = [x, y];
            let mut chosen = None;
            for p in &points {
                arc += (p[0] - prev[0]).hypot(p[1] - prev[1]);
                prev = *p;
                if arc > self.cfg.lookahead_m {
                    break;
                }
                if self.map.segment_clear([x, y], *p) {
                    chosen = Some(*p);
                }
            }
            if let Some(c) = chosen {
                target = c;
            } else if let Some(p) = points.iter().find(|p| (p[0] - x).hypot(p[1] - y) > 0.05) {
                target = *p;
            }
            let (dx, dy) = (target[0] - x, target[1] - y);
            let dist = dx.hypot(dy);
            let bearing = wrap(dy.atan2(dx) - yaw);
            if dist < 0.03 {
                break;
            }
            if bearing.abs() > face {
                let turn = bearing.clamp(-MAX_TURN_RAD, MAX_TURN_RAD);
                a.waypoints[k] = [0.0, 0.0, turn / MAX_TURN_RAD];
                yaw = wrap(yaw + turn);
                continue;
            }
            let d = dist.min(MAX_STEP_M);
            let turn = (0.5 * bearing).clamp(-MAX_TURN_RAD, MAX_TURN_RAD);
            a.waypoints[k] = [
                d * bearing.cos() / MAX_STEP_M,
                d * bearing.sin() / MAX_STEP_M,
                turn / MAX_TURN_RAD,
            ];
            x += d * (yaw + bearing).cos();
            y += d * (yaw + bearing).sin();
            yaw = wrap(yaw + turn);
            // Drop the points passed.
            while points.len() > 1 && (points[0][0] - x).hypot(points[0][1] - y) < 0.15 {
                points.remove(0);
            }
        }
        a
    }
}

/// A turn in place, repeated over the 8 waypoints.
pub fn turn_in_place(dtheta: f32) -> Action {
    Action { waypoints: [[0.0, 0.0, dtheta]; WAYPOINTS], stop: false }
}
