//! The searching expert: labels for goals the agent has not seen yet.
//!
//! The shortest-path expert ([`crate::expert`]) heads for the goal from the first step, even
//! when the goal is behind a wall: a label no camera-driven policy can predict from what it
//! has seen. The searching expert behaves as a robot that does not know where the goal is
//! until it has seen it:
//! 1. **scan**: it turns in place ([`SearchConfig::scan_steps`]) to look around;
//! 2. **explore**: it walks to the nearest *frontier*, an explored free cell next to an
//!    unexplored one, on a coarse grid of what its camera has covered in this episode
//!    (frontier exploration, Yamauchi 1997), re-scanning once in every room it enters;
//! 3. **approach**: once the goal object has been in view (a share of the frame, within a
//!    range), it follows the shortest path to the goal viewpoint and stops there.
//!
//! It reads ground truth (the map, the goal, which objects are in view), so it gives
//! pretraining labels only; policies never see it.

use crate::env::{Action, WAYPOINTS};
use crate::expert::{ExpertConfig, expert_action, segment_free};
use crate::geometry::Grid;
use crate::render::RenderMeta;
use crate::sim::{Simulator, wrap};

/// Settings of the searching expert.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchConfig {
    /// Steps of the scan in place at the start and on entering a room (8 x 30 degrees: with a
    /// 120 degree camera, the whole circle).
    pub scan_steps: u32,
    /// Rescan on entering a room not yet scanned.
    pub scan_new_rooms: bool,
    /// Free cells along a camera ray up to this range count as explored.
    pub seen_range_m: f32,
    /// Camera rays cast per step to mark explored cells.
    pub rays: usize,
    /// The goal counts as found once it covers this share of a frame...
    pub goal_min_pixel_share: f32,
    /// ...within this distance (metres).
    pub goal_max_distance_m: f32,
    /// Side of the exploration grid's cells, metres.
    pub explore_cell_m: f32,
    /// A frontier target counts as reached within this distance.
    pub target_reached_m: f32,
    /// Extra cost of a frontier per radian it lies off the heading (metres per radian): with
    /// it the expert prefers what is in front, so its choices follow the view.
    pub turn_cost_m_per_rad: f32,
    /// How the expert walks to its targets (face-first: it moves where the camera looks).
    pub walker: ExpertConfig,
}

impl Default for SearchConfig {
    fn default() -> Self {
        Self {
            scan_steps: 8,
            scan_new_rooms: true,
            seen_range_m: 3.0,
            rays: 24,
            goal_min_pixel_share: 0.01,
            goal_max_distance_m: 6.0,
            explore_cell_m: 0.25,
            target_reached_m: 0.35,
            turn_cost_m_per_rad: 0.6,
            walker: ExpertConfig {
                face_within_deg: Some(30.0),
                lookahead_m: Some(1.0),
                ..ExpertConfig::default()
            },
        }
    }
}

/// What the searching expert is doing (for labels and breakdowns).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum SearchPhase {
    Scan,
    Explore,
    Approach,
}

impl SearchPhase {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Scan => "scan",
            Self::Explore => "explore",
            Self::Approach => "approach",
        }
    }
}

/// The coarse exploration grid of a scene (built once per scene state).
#[derive(Debug, Clone)]
pub struct ExploreGrid {
    pub w: usize,
    pub h: usize,
    pub cell_m: f32,
    pub origin: [f32; 2],
    /// The coarse cell's centre is passable and in the main component.
    pub free: Vec<bool>,
    /// Free 4-neighbours reachable in a straight line (`[east, west, north, south]`).
    pub edges: Vec<[bool; 4]>,
}

impl ExploreGrid {
    pub fn new(grid: &Grid, main: &[bool], cell_m: f32) -> Self {
        let wm = grid.w as f32 * crate::geometry::CELL;
        let hm = grid.h as f32 * crate::geometry::CELL;
        let (w, h) = ((wm / cell_m).ceil() as usize, (hm / cell_m).ceil() as usize);
        let origin = grid.origin;
        let centre = |c: usize| {
            [
                origin[0] + ((c % w) as f32 + 0.5) * cell_m,
                origin[1] + ((c / w) as f32 + 0.5) * cell_m,
            ]
        };
        let free: Vec<bool> = (0..w * h)
            .map(|c| {
                let p = centre(c);
                grid.cell_of(p[0], p[1]).is_some_and(|f| grid.passable[f] && main[f])
            })
            .collect();
        let edges = (0..w * h)
            .map(|c| {
                let mut e = [false; 4];
                if !free[c] {
                    return e;
                }
                let (i, j) = (c % w, c / w);
                let n = [
                    (i + 1 < w).then(|| c + 1),
                    (i > 0).then(|| c - 1),
                    (j + 1 < h).then(|| c + w),
                    (j > 0).then(|| c - w),
                ];
                for (k, n) in n.iter().enumerate() {
                    if let Some(n) = *n {
                        e[k] = free[n] && segment_free(grid, centre(c), centre(n));
                    }
                }
                e
            })
            .collect();
        Self { w, h, cell_m, origin, free, edges }
    }

    pub fn cell_of(&self, x: f32, y: f32) -> Option<usize> {
        let i = ((x - self.origin[0]) / self.cell_m).floor();
        let j = ((y - self.origin[1]) / self.cell_m).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.w && (j as usize) < self.h)
            .then(|| j as usize * self.w + i as usize)
    }

    pub fn centre_of(&self, c: usize) -> [f32; 2] {
        [
            self.origin[0] + ((c % self.w) as f32 + 0.5) * self.cell_m,
            self.origin[1] + ((c / self.w) as f32 + 0.5) * self.cell_m,
        ]
    }

    fn neighbours(&self, c: usize) -> impl Iterator<Item = usize> + '_ {
        let w = self.w;
        let e = self.edges[c];
        [c.wrapping_add(1), c.wrapping_sub(1), c + w, c.wrapping_sub(w)]
            .into_iter()
            .enumerate()
            .filter_map(move |(k, n)| e[k].then_some(n))
    }
}

/// A target the expert walks to, with its distance field.
#[derive(Debug, Clone)]
struct Target {
    cell: usize,
    point: [f32; 2],
    field: Vec<f32>,
}

/// One episode of the searching expert. Call [`SearchExpert::observe`] with every frame's
/// metadata (the reset's and each step's), then [`SearchExpert::action`].
#[derive(Debug, Clone)]
pub struct SearchExpert {
    cfg: SearchConfig,
    explore: ExploreGrid,
    goal_object: String,
    seen: Vec<bool>,
    rooms_scanned: Vec<bool>,
    goal_found: bool,
    scan_left: u32,
    target: Option<Target>,
    phase: SearchPhase,
}

impl SearchExpert {
    /// A new episode towards the viewpoint of the object with id `goal_object`.
    pub fn new(sim: &Simulator, goal_object: &str, cfg: SearchConfig) -> Self {
        let explore = ExploreGrid::new(sim.grid(), sim.reachable(), cfg.explore_cell_m);
        let n = explore.w * explore.h;
        Self {
            cfg,
            seen: vec![false; n],
            rooms_scanned: vec![false; sim.scene().rooms.len()],
            explore,
            goal_object: goal_object.to_string(),
            goal_found: false,
            scan_left: 0,
            target: None,
            phase: SearchPhase::Scan,
        }
    }

    pub fn goal_found(&self) -> bool {
        self.goal_found
    }

    pub fn phase(&self) -> SearchPhase {
        self.phase
    }

    /// Share of the scene's free exploration cells seen so far.
    pub fn explored_share(&self) -> f32 {
        let free = self.explore.free.iter().filter(|f| **f).count().max(1);
        let seen = self.seen.iter().zip(&self.explore.free).filter(|(s, f)| **s && **f).count();
        seen as f32 / free as f32
    }

    /// Takes in what the camera sees at the agent's pose (`meta` of the frame rendered there).
    pub fn observe(&mut self, sim: &Simulator, pose: [f32; 3], meta: &RenderMeta) {
        let grid = sim.grid();
        let fov = sim.config().camera.fov_deg.to_radians();
        let rays = self.cfg.rays.max(2);
        for r in 0..rays {
            let a = pose[2] + fov * (0.5 - r as f32 / (rays - 1) as f32);
            let hit = grid.cast(pose[0], pose[1], a, self.cfg.seen_range_m);
            let (dx, dy) = (a.cos(), a.sin());
            let mut t = 0.0;
            while t < hit.dist {
                if let Some(c) = self.explore.cell_of(pose[0] + dx * t, pose[1] + dy * t) {
                    self.seen[c] = true;
                }
                t += 0.5 * self.cfg.explore_cell_m;
            }
        }
        if let Some(c) = self.explore.cell_of(pose[0], pose[1]) {
            self.seen[c] = true;
        }
        if !self.goal_found {
            self.goal_found = meta.objects.iter().any(|o| {
                o.id == self.goal_object
                    && o.pixel_share >= self.cfg.goal_min_pixel_share
                    && o.distance <= self.cfg.goal_max_distance_m
            });
        }
    }

    /// The expert's action at the simulator's current pose (the episode's goal set on it).
    pub fn action(&mut self, sim: &Simulator) -> Option<Action> {
        let pose = crate::GroundTruth::true_pose(sim);
        if self.goal_found {
            self.phase = SearchPhase::Approach;
            return sim.expert_action(&self.cfg.walker);
        }
        // A scan at the start and on entering a room not yet scanned.
        let room = sim.scene().room_at(pose[0], pose[1]);
        if let Some(r) = room
            && !self.rooms_scanned[r]
            && (self.cfg.scan_new_rooms || self.rooms_scanned.iter().all(|s| !s))
        {
            self.rooms_scanned[r] = true;
            self.scan_left = self.cfg.scan_steps;
        }
        if self.scan_left > 0 {
            self.scan_left -= 1;
            self.phase = SearchPhase::Scan;
            return Some(Action { waypoints: [[0.0, 0.0, 1.0]; WAYPOINTS], stop: false });
        }
        self.phase = SearchPhase::Explore;
        let reached = self.target.as_ref().is_none_or(|t| {
            let d = ((t.point[0] - pose[0]).powi(2) + (t.point[1] - pose[1]).powi(2)).sqrt();
            d <= self.cfg.target_reached_m || !self.is_frontier(t.cell)
        });
        if reached {
            self.target = self.pick_frontier(sim, pose);
        }
        let Some(t) = &self.target else {
            // Nothing left to explore: head for the goal (it must be in view on the way).
            self.goal_found = true;
            self.phase = SearchPhase::Approach;
            return sim.expert_action(&self.cfg.walker);
        };
        let walker = ExpertConfig { arrive_m: 0.05, ..self.cfg.walker };
        let goal = [t.point[0], t.point[1], pose[2]];
        match expert_action(sim.grid(), &t.field, pose, goal, &walker) {
            Some(a) if !a.stop => Some(a),
            _ => {
                self.target = None;
                Some(Action { waypoints: [[0.0, 0.0, 1.0]; WAYPOINTS], stop: false })
            }
        }
    }

    fn is_frontier(&self, c: usize) -> bool {
        self.explore.free[c] && self.seen[c] && self.explore.neighbours(c).any(|n| !self.seen[n])
    }

    /// The frontier nearest to the agent over the exploration grid, plus a cost for turning.
    fn pick_frontier(&self, sim: &Simulator, pose: [f32; 3]) -> Option<Target> {
        let g = &self.explore;
        let start = g.cell_of(pose[0], pose[1]).filter(|c| g.free[*c]).or_else(|| {
            // The agent's coarse cell centre can be inside an obstacle's margin: the nearest
            // free coarse cell instead.
            (0..g.free.len()).filter(|c| g.free[*c]).min_by(|a, b| {
                let d = |c: usize| {
                    let p = g.centre_of(c);
                    (p[0] - pose[0]).powi(2) + (p[1] - pose[1]).powi(2)
                };
                d(*a).total_cmp(&d(*b))
            })
        })?;
        let mut dist = vec![u32::MAX; g.free.len()];
        let mut queue = std::collections::VecDeque::from([start]);
        dist[start] = 0;
        let mut best: Option<(f32, usize)> = None;
        while let Some(c) = queue.pop_front() {
            if self.is_frontier(c) && c != start {
                let p = g.centre_of(c);
                let bearing = wrap((p[1] - pose[1]).atan2(p[0] - pose[0]) - pose[2]).abs();
                let cost = dist[c] as f32 * g.cell_m + self.cfg.turn_cost_m_per_rad * bearing;
                if best.is_none_or(|(b, _)| cost < b) {
                    best = Some((cost, c));
                }
            }
            for n in g.neighbours(c) {
                if dist[n] == u32::MAX {
                    dist[n] = dist[c] + 1;
                    queue.push_back(n);
                }
            }
        }
        let (_, cell) = best?;
        let point = g.centre_of(cell);
        let field = sim.grid().distance_field(point);
        let here = sim.grid().cell_of(pose[0], pose[1])?;
        field[here].is_finite().then_some(Target { cell, point, field })
    }
}
