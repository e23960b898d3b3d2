//! An episode's occupancy grid in the odometry frame, built from range readings (a laser
//! scan, or the structural encoder's predicted ranges per image column), with frontiers and
//! shortest paths over it. No ground truth: what a robot with a range sensor and odometry
//! knows. Used by the feature policy's controller and by the explicit-map baseline.

/// Settings of the grid.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapConfig {
    /// Cell side, metres.
    pub cell_m: f32,
    /// Side of the square grid, metres (centred on the episode's start).
    pub size_m: f32,
    /// Ranges are trusted up to this (metres): free space along a ray up to it, an obstacle
    /// at the reading when it is shorter.
    pub trusted_range_m: f32,
    /// Obstacles are grown by this radius for planning (the robot's radius and a margin).
    pub inflate_m: f32,
    /// Cells within this distance of an obstacle cost extra to plan through, so paths keep to
    /// the middle of doorways and corridors.
    pub clearance_m: f32,
    /// The extra cost per cell at the obstacle's edge (falling to 0 at `clearance_m`).
    pub clearance_cost: f32,
    /// Log-odds added per reading: free and occupied.
    pub free_log_odds: f32,
    pub occupied_log_odds: f32,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            cell_m: 0.1,
            size_m: 30.0,
            trusted_range_m: 3.5,
            inflate_m: 0.22,
            clearance_m: 0.5,
            clearance_cost: 3.0,
            free_log_odds: -0.4,
            occupied_log_odds: 0.9,
        }
    }
}

/// What a cell is known to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Known {
    Unknown,
    Free,
    Occupied,
}

/// The grid.
#[derive(Debug, Clone)]
pub struct OccupancyMap {
    cfg: MapConfig,
    n: usize,
    origin: [f32; 2],
    log_odds: Vec<f32>,
    /// Cells within `inflate_m` of an occupied cell (recomputed lazily).
    blocked: Vec<bool>,
    /// Extra planning cost of each cell for its closeness to an obstacle.
    cost: Vec<f32>,
    blocked_dirty: bool,
    /// Cells where the robot bumped: obstacles that free rays do not clear.
    bumps: Vec<bool>,
    /// Column and row bounds of every cell ever updated (planning stays within them plus a
    /// margin: the rest of the grid is unknown space the robot has not looked into).
    bounds: [usize; 4],
}

/// Planning may leave the known area's bounds by this many cells.
const PLAN_MARGIN_CELLS: usize = 15;

impl OccupancyMap {
    pub fn new(cfg: MapConfig) -> Self {
        let n = (cfg.size_m / cfg.cell_m).ceil() as usize;
        let half = n as f32 * cfg.cell_m / 2.0;
        Self {
            cfg,
            n,
            origin: [-half, -half],
            log_odds: vec![0.0; n * n],
            blocked: vec![false; n * n],
            cost: vec![0.0; n * n],
            blocked_dirty: false,
            bumps: vec![false; n * n],
            bounds: [usize::MAX, 0, usize::MAX, 0],
        }
    }

    pub fn config(&self) -> &MapConfig {
        &self.cfg
    }

    pub fn side(&self) -> usize {
        self.n
    }

    pub fn cell_of(&self, x: f32, y: f32) -> Option<usize> {
        let i = ((x - self.origin[0]) / self.cfg.cell_m).floor();
        let j = ((y - self.origin[1]) / self.cfg.cell_m).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.n && (j as usize) < self.n)
            .then(|| j as usize * self.n + i as usize)
    }

    pub fn centre_of(&self, c: usize) -> [f32; 2] {
        [
            self.origin[0] + ((c % self.n) as f32 + 0.5) * self.cfg.cell_m,
            self.origin[1] + ((c / self.n) as f32 + 0.5) * self.cfg.cell_m,
        ]
    }

    pub fn known(&self, c: usize) -> Known {
        let l = self.log_odds[c];
        if l > 0.5 {
            Known::Occupied
        } else if l < -0.3 {
            Known::Free
        } else {
            Known::Unknown
        }
    }

    fn touch(&mut self, c: usize) {
        let (i, j) = (c % self.n, c / self.n);
        let b = &mut self.bounds;
        b[0] = b[0].min(i);
        b[1] = b[1].max(i);
        b[2] = b[2].min(j);
        b[3] = b[3].max(j);
    }

    /// The cells' column and row ranges planning may use: the touched bounds plus a margin.
    fn plan_window(&self) -> (usize, usize, usize, usize) {
        let b = self.bounds;
        if b[0] == usize::MAX {
            return (0, self.n - 1, 0, self.n - 1);
        }
        (
            b[0].saturating_sub(PLAN_MARGIN_CELLS),
            (b[1] + PLAN_MARGIN_CELLS).min(self.n - 1),
            b[2].saturating_sub(PLAN_MARGIN_CELLS),
            (b[3] + PLAN_MARGIN_CELLS).min(self.n - 1),
        )
    }

    fn add(&mut self, c: usize, v: f32) {
        if self.bumps[c] && v < 0.0 {
            return;
        }
        self.touch(c);
        let l = &mut self.log_odds[c];
        let was_occupied = *l > 0.5;
        *l = (*l + v).clamp(-4.0, 4.0);
        if (*l > 0.5) != was_occupied {
            self.blocked_dirty = true;
        }
    }

    /// Takes in a scan from `pose` (x, y, yaw): `ranges[i]` along `pose.yaw + angles[i]`. A
    /// reading stands for its whole band of the view: it is swept over the band's width (to
    /// half-way to its neighbours), so that no unknown holes stay between the rays.
    pub fn integrate_scan(&mut self, pose: [f32; 3], angles: &[f32], ranges: &[f32]) {
        let step = self.cfg.cell_m * 0.5;
        let n = angles.len();
        for (i, (a0, r)) in angles.iter().zip(ranges).enumerate() {
            if !r.is_finite() {
                continue;
            }
            // The band's half width: half the gap to the neighbouring readings.
            let gap = if n > 1 {
                let j = if i + 1 < n { i + 1 } else { i - 1 };
                (angles[j] - a0).abs() / 2.0
            } else {
                0.0
            };
            // Enough sub-rays that they are at most a cell apart at the trusted range.
            let subs = ((2.0 * gap * self.cfg.trusted_range_m / self.cfg.cell_m).ceil() as usize)
                .clamp(1, 8);
            for k in 0..subs {
                let off =
                    if subs == 1 { 0.0 } else { -gap + 2.0 * gap * (k as f32 + 0.5) / subs as f32 };
                self.integrate_ray(pose, a0 + off, *r, step);
            }
        }
    }

    /// One ray at `a` off the heading with range `r`: free up to it, an obstacle at it.
    fn integrate_ray(&mut self, pose: [f32; 3], a: f32, r: f32, step: f32) {
        let a = pose[2] + a;
        let (dx, dy) = (a.cos(), a.sin());
        let reach = r.min(self.cfg.trusted_range_m);
        let mut last = None;
        let mut t = 0.0;
        while t < reach - self.cfg.cell_m * 0.5 {
            if let Some(c) = self.cell_of(pose[0] + dx * t, pose[1] + dy * t)
                && last != Some(c)
            {
                self.add(c, self.cfg.free_log_odds);
                last = Some(c);
            }
            t += step;
        }
        if r < self.cfg.trusted_range_m
            && let Some(c) = self.cell_of(pose[0] + dx * r, pose[1] + dy * r)
        {
            self.add(c, self.cfg.occupied_log_odds);
        }
    }

    /// Marks where the robot stands as free (it is there).
    pub fn mark_free(&mut self, x: f32, y: f32, radius_m: f32) {
        let k = (radius_m / self.cfg.cell_m).ceil() as isize;
        let Some(c) = self.cell_of(x, y) else { return };
        let (ci, cj) = ((c % self.n) as isize, (c / self.n) as isize);
        for dj in -k..=k {
            for di in -k..=k {
                let (i, j) = (ci + di, cj + dj);
                if i < 0 || j < 0 || i as usize >= self.n || j as usize >= self.n {
                    continue;
                }
                if ((di * di + dj * dj) as f32).sqrt() * self.cfg.cell_m <= radius_m {
                    let c = j as usize * self.n + i as usize;
                    if self.log_odds[c] > -1.0 {
                        self.log_odds[c] = -1.0;
                        self.blocked_dirty = true;
                    }
                    self.touch(c);
                }
            }
        }
    }

    /// Marks an obstacle at (x, y) (a bump): it stays, whatever later readings say.
    pub fn mark_bump(&mut self, x: f32, y: f32) {
        if let Some(c) = self.cell_of(x, y) {
            self.touch(c);
            self.bumps[c] = true;
            self.log_odds[c] = 4.0;
            self.blocked_dirty = true;
        }
    }

    fn refresh_blocked(&mut self) {
        if !self.blocked_dirty {
            return;
        }
        self.blocked_dirty = false;
        let n = self.n;
        let cell = self.cfg.cell_m;
        let k = (self.cfg.clearance_m.max(self.cfg.inflate_m) / cell).ceil() as isize;
        self.blocked.iter_mut().for_each(|b| *b = false);
        self.cost.iter_mut().for_each(|b| *b = 0.0);
        let (i0, i1, j0, j1) = self.plan_window();
        let offsets: Vec<(isize, isize, f32)> = (-k..=k)
            .flat_map(|dj| {
                (-k..=k).map(move |di| (di, dj, ((di * di + dj * dj) as f32).sqrt() * cell))
            })
            .filter(|(_, _, d)| *d <= k as f32 * cell + 1e-3)
            .collect();
        for c in (j0..=j1).flat_map(|j| (i0..=i1).map(move |i| j * n + i)) {
            if self.log_odds[c] <= 0.5 {
                continue;
            }
            let (ci, cj) = ((c % n) as isize, (c / n) as isize);
            for (di, dj, d) in &offsets {
                let (i, j) = (ci + di, cj + dj);
                if i >= 0 && j >= 0 && (i as usize) < n && (j as usize) < n {
                    let t = j as usize * n + i as usize;
                    if *d <= self.cfg.inflate_m {
                        self.blocked[t] = true;
                    } else if *d < self.cfg.clearance_m {
                        let extra = self.cfg.clearance_cost
                            * (1.0
                                - (d - self.cfg.inflate_m)
                                    / (self.cfg.clearance_m - self.cfg.inflate_m));
                        if extra > self.cost[t] {
                            self.cost[t] = extra;
                        }
                    }
                }
            }
        }
    }

    /// Whether the robot may plan through cell `c` (`unknown_ok`: unknown cells too).
    fn passable(&self, c: usize, unknown_ok: bool) -> bool {
        !self.blocked[c] && (unknown_ok || self.known(c) == Known::Free)
    }

    fn neighbours(&self, c: usize) -> impl Iterator<Item = (usize, f32)> + '_ {
        let n = self.n as isize;
        let (i, j) = ((c % self.n) as isize, (c / self.n) as isize);
        const D: [(isize, isize, f32); 8] = [
            (1, 0, 1.0),
            (-1, 0, 1.0),
            (0, 1, 1.0),
            (0, -1, 1.0),
            (1, 1, std::f32::consts::SQRT_2),
            (1, -1, std::f32::consts::SQRT_2),
            (-1, 1, std::f32::consts::SQRT_2),
            (-1, -1, std::f32::consts::SQRT_2),
        ];
        D.iter().filter_map(move |(di, dj, cost)| {
            let (a, b) = (i + di, j + dj);
            (a >= 0 && b >= 0 && a < n && b < n).then(|| ((b * n + a) as usize, *cost))
        })
    }

    /// Distances (cells) from `from` over passable cells (Dijkstra with 8 neighbours); the
    /// start cell itself is always allowed.
    pub fn distances_from(
        &mut self,
        from: [f32; 2],
        unknown_ok: bool,
    ) -> Option<(usize, Vec<f32>)> {
        self.refresh_blocked();
        let start = self.cell_of(from[0], from[1])?;
        let mut dist = vec![f32::INFINITY; self.n * self.n];
        dist[start] = 0.0;
        let mut heap = std::collections::BinaryHeap::new();
        heap.push(Item(0.0, start));
        let (i0, i1, j0, j1) = self.plan_window();
        while let Some(Item(d, c)) = heap.pop() {
            if d > dist[c] {
                continue;
            }
            for (nb, cost) in self.neighbours(c) {
                let (i, j) = (nb % self.n, nb / self.n);
                if i < i0 || i > i1 || j < j0 || j > j1 || !self.passable(nb, unknown_ok) {
                    continue;
                }
                let nd = d + cost * (1.0 + self.cost[nb]);
                if nd < dist[nb] {
                    dist[nb] = nd;
                    heap.push(Item(nd, nb));
                }
            }
        }
        Some((start, dist))
    }

    /// The path (cell centres, start first) to `to` down a distance field from
    /// [`Self::distances_from`] rooted at the start (walked backwards from `to`).
    pub fn path_to(&self, dist: &[f32], to: usize) -> Option<Vec<[f32; 2]>> {
        if !dist[to].is_finite() {
            return None;
        }
        let mut c = to;
        let mut out = vec![self.centre_of(c)];
        while dist[c] > 0.0 {
            let next = self
                .neighbours(c)
                .filter(|(nb, _)| dist[*nb].is_finite())
                .min_by(|a, b| dist[a.0].total_cmp(&dist[b.0]))?;
            if dist[next.0] >= dist[c] {
                return None;
            }
            c = next.0;
            out.push(self.centre_of(c));
        }
        out.reverse();
        Some(out)
    }

    /// Frontier cells: known free, not blocked, next to an unknown cell, and with at least
    /// `min_unknown` unknown cells among the 24 around it (a border to unknown space, not a
    /// hole between readings).
    pub fn is_frontier(&self, c: usize) -> bool {
        if self.known(c) != Known::Free || self.blocked[c] {
            return false;
        }
        if !self.neighbours(c).take(4).any(|(nb, _)| self.known(nb) == Known::Unknown) {
            return false;
        }
        let n = self.n as isize;
        let (i, j) = ((c % self.n) as isize, (c / self.n) as isize);
        let mut unknown = 0;
        for dj in -2..=2isize {
            for di in -2..=2isize {
                let (a, b) = (i + di, j + dj);
                if a >= 0
                    && b >= 0
                    && a < n
                    && b < n
                    && self.known((b * n + a) as usize) == Known::Unknown
                {
                    unknown += 1;
                }
            }
        }
        unknown >= 6
    }

    /// The nearest reachable cell to `target` (within `radius_m`) that the field reaches.
    pub fn nearest_reached(&self, dist: &[f32], target: [f32; 2], radius_m: f32) -> Option<usize> {
        let k = (radius_m / self.cfg.cell_m).ceil() as isize;
        let c = self.cell_of(target[0], target[1])?;
        let (ci, cj) = ((c % self.n) as isize, (c / self.n) as isize);
        let mut best: Option<(f32, usize)> = None;
        for dj in -k..=k {
            for di in -k..=k {
                let (i, j) = (ci + di, cj + dj);
                if i < 0 || j < 0 || i as usize >= self.n || j as usize >= self.n {
                    continue;
                }
                let c = j as usize * self.n + i as usize;
                if !dist[c].is_finite() {
                    continue;
                }
                let off = ((di * di + dj * dj) as f32).sqrt();
                if off * self.cfg.cell_m > radius_m {
                    continue;
                }
                if best.is_none_or(|(b, _)| off < b) {
                    best = Some((off, c));
                }
            }
        }
        best.map(|(_, c)| c)
    }

    /// Whether the straight segment between two points crosses no blocked cell.
    pub fn segment_clear(&self, a: [f32; 2], b: [f32; 2]) -> bool {
        let d = (b[0] - a[0]).hypot(b[1] - a[1]);
        let steps = (d / (self.cfg.cell_m * 0.5)).ceil().max(1.0) as usize;
        (1..=steps).all(|k| {
            let t = k as f32 / steps as f32;
            self.cell_of(a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t)
                .is_some_and(|c| !self.blocked[c])
        })
    }

    /// Cells reachable from the start cell of `dist` (BFS order is not kept).
    pub fn reachable_cells(dist: &[f32]) -> impl Iterator<Item = usize> + '_ {
        dist.iter().enumerate().filter(|(_, d)| d.is_finite()).map(|(c, _)| c)
    }

    /// Number of known cells (free or occupied): how much the robot has mapped.
    pub fn known_cells(&self) -> usize {
        self.log_odds.iter().filter(|l| **l > 0.5 || **l < -0.3).count()
    }

    /// Is cell `c` blocked for planning (after inflation)?
    pub fn blocked(&mut self, c: usize) -> bool {
        self.refresh_blocked();
        self.blocked[c]
    }
}

#[derive(PartialEq)]
struct Item(f32, usize);
impl Eq for Item {}
impl PartialOrd for Item {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Item {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        other.0.total_cmp(&self.0).then(other.1.cmp(&self.1))
    }
}
