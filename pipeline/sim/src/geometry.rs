//! Occupancy grid, ray casting through it, geodesic distances and shortest paths.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, VecDeque};

use crate::SimError;
use crate::scene::{Scene, Side, WALL_THICKNESS};
use crate::vocab::Shape;

/// Grid cell size, metres.
pub const CELL: f32 = 0.05;

/// `v.floor()`, inlined: without SSE4.1 (the default x86-64 target) `floor` is a libm call,
/// and the renderer takes several a pixel. The same float for every finite `v` (a cast
/// truncates towards zero, then one step down for negative non-integers); beyond `i32`'s
/// range, and for NaN, it is `floor` itself.
#[inline(always)]
pub(crate) fn floor_fast(v: f32) -> f32 {
    if v.abs() < 2_147_483_648.0 {
        let t = v as i32 as f32;
        if t > v { t - 1.0 } else { t }
    } else {
        v.floor()
    }
}

/// `v.rem_euclid(1.0)` as `v - floor(v)`, without the software `fmod` behind `%`: the same
/// float for every finite `v` (the fractional part is exact, and for negative `v` both round
/// the same real number, `v - floor(v)`), up to the sign of a zero.
#[inline(always)]
pub(crate) fn fract_euclid(v: f32) -> f32 {
    v - floor_fast(v)
}
/// Agent radius, metres (a small indoor robot).
pub const AGENT_RADIUS: f32 = 0.18;

/// What a cell holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cell {
    Free,
    Wall,
    Window,
    /// Footprint of object `i` (rugs are not obstacles and are not marked).
    Object(u16),
    /// Outside every room.
    Void,
}

/// The rasterised scene.
#[derive(Debug, Clone)]
pub struct Grid {
    pub w: usize,
    pub h: usize,
    pub origin: [f32; 2],
    pub cells: Vec<Cell>,
    /// Room index of each cell (`u8::MAX` outside rooms).
    pub room: Vec<u8>,
    /// Cells the agent's centre may occupy (free after inflating obstacles by its radius).
    pub passable: Vec<bool>,
}

/// A ray's first wall hit.
#[derive(Debug, Clone, Copy)]
pub struct WallHit {
    pub dist: f32,
    /// The hit face is perpendicular to x (a vertical wall line in the map).
    pub x_side: bool,
    /// Coordinate along the wall, metres.
    pub along: f32,
    pub window: bool,
    /// Room of the last free cell before the wall (whose wall texture is seen).
    pub room: u8,
}

impl Grid {
    /// Rasterises walls, doors, windows and objects of `scene`.
    pub fn build(scene: &Scene) -> Self {
        let [bx0, by0, bx1, by1] = scene.bounds;
        let origin = [bx0 - 0.2, by0 - 0.2];
        let w = ((bx1 - bx0 + 0.4) / CELL).ceil() as usize;
        let h = ((by1 - by0 + 0.4) / CELL).ceil() as usize;
        let mut cells = vec![Cell::Void; w * h];
        let mut room = vec![u8::MAX; w * h];
        let centre = |i: usize, j: usize| {
            (origin[0] + (i as f32 + 0.5) * CELL, origin[1] + (j as f32 + 0.5) * CELL)
        };
        let half_t = WALL_THICKNESS / 2.0;
        for j in 0..h {
            for i in 0..w {
                let (x, y) = centre(i, j);
                let idx = j * w + i;
                if let Some(r) = scene.room_at(x, y) {
                    room[idx] = r as u8;
                    let rect = scene.rooms[r].rect;
                    let near_wall = x - rect[0] < half_t
                        || rect[2] - x < half_t
                        || y - rect[1] < half_t
                        || rect[3] - y < half_t;
                    cells[idx] = if near_wall { Cell::Wall } else { Cell::Free };
                } else {
                    // Just outside the plan: the outer half of the boundary wall.
                    let inside = |x: f32, y: f32| scene.room_at(x, y).is_some();
                    let near = [(half_t, 0.0), (-half_t, 0.0), (0.0, half_t), (0.0, -half_t)]
                        .iter()
                        .any(|(dx, dy)| inside(x + dx, y + dy));
                    if near {
                        cells[idx] = Cell::Wall;
                    }
                }
            }
        }
        // Doors: carve the opening through the wall band.
        for d in &scene.doors {
            let (hx, hy) = if d.vertical {
                (half_t + CELL, d.width / 2.0)
            } else {
                (d.width / 2.0, half_t + CELL)
            };
            for j in 0..h {
                for i in 0..w {
                    let (x, y) = centre(i, j);
                    if (x - d.at[0]).abs() <= hx && (y - d.at[1]).abs() <= hy {
                        let idx = j * w + i;
                        cells[idx] = Cell::Free;
                        if room[idx] == u8::MAX {
                            room[idx] = d.rooms[0] as u8;
                        }
                    }
                }
            }
        }
        // Windows: outer wall cells along the span.
        for win in &scene.windows {
            let rect = scene.rooms[win.room].rect;
            for j in 0..h {
                for i in 0..w {
                    let idx = j * w + i;
                    if cells[idx] != Cell::Wall {
                        continue;
                    }
                    let (x, y) = centre(i, j);
                    let on = match win.side {
                        Side::North => {
                            (y - rect[3]).abs() <= half_t + 1e-3 && x >= win.from && x <= win.to
                        }
                        Side::South => {
                            (y - rect[1]).abs() <= half_t + 1e-3 && x >= win.from && x <= win.to
                        }
                        Side::East => {
                            (x - rect[2]).abs() <= half_t + 1e-3 && y >= win.from && y <= win.to
                        }
                        Side::West => {
                            (x - rect[0]).abs() <= half_t + 1e-3 && y >= win.from && y <= win.to
                        }
                    };
                    if on {
                        cells[idx] = Cell::Window;
                    }
                }
            }
        }
        for (k, o) in scene.objects.iter().enumerate() {
            if o.category.shape == Shape::Flat {
                continue;
            }
            for j in 0..h {
                for i in 0..w {
                    let (x, y) = centre(i, j);
                    let idx = j * w + i;
                    if (x - o.x).abs() < o.half[0]
                        && (y - o.y).abs() < o.half[1]
                        && cells[idx] == Cell::Free
                    {
                        cells[idx] = Cell::Object(k as u16);
                    }
                }
            }
        }
        let mut grid = Self { w, h, origin, cells, room, passable: Vec::new() };
        grid.passable = grid.inflate(AGENT_RADIUS);
        grid
    }

    fn inflate(&self, radius: f32) -> Vec<bool> {
        let r = (radius / CELL).ceil() as isize;
        let mut offsets = Vec::new();
        for dj in -r..=r {
            for di in -r..=r {
                if ((di * di + dj * dj) as f32).sqrt() * CELL <= radius + 1e-4 {
                    offsets.push((di, dj));
                }
            }
        }
        let mut out = vec![false; self.w * self.h];
        for j in 0..self.h {
            for i in 0..self.w {
                if self.cells[j * self.w + i] != Cell::Free {
                    continue;
                }
                out[j * self.w + i] = offsets.iter().all(|(di, dj)| {
                    let (ii, jj) = (i as isize + di, j as isize + dj);
                    ii >= 0
                        && jj >= 0
                        && (ii as usize) < self.w
                        && (jj as usize) < self.h
                        && self.cells[jj as usize * self.w + ii as usize] == Cell::Free
                });
            }
        }
        out
    }

    /// Cell containing (x, y), if inside the grid.
    pub fn cell_of(&self, x: f32, y: f32) -> Option<usize> {
        let i = floor_fast((x - self.origin[0]) / CELL);
        let j = floor_fast((y - self.origin[1]) / CELL);
        if i < 0.0 || j < 0.0 || i as usize >= self.w || j as usize >= self.h {
            return None;
        }
        Some(j as usize * self.w + i as usize)
    }

    pub fn centre_of(&self, idx: usize) -> [f32; 2] {
        let (i, j) = (idx % self.w, idx / self.w);
        [self.origin[0] + (i as f32 + 0.5) * CELL, self.origin[1] + (j as f32 + 0.5) * CELL]
    }

    /// Whether the agent's centre may be at (x, y).
    pub fn is_passable(&self, x: f32, y: f32) -> bool {
        self.cell_of(x, y).is_some_and(|c| self.passable[c])
    }

    /// Casts a ray through wall and window cells (objects are drawn analytically).
    pub fn cast(&self, x: f32, y: f32, angle: f32, max_dist: f32) -> WallHit {
        let (dx, dy) = (angle.cos(), angle.sin());
        let gx = (x - self.origin[0]) / CELL;
        let gy = (y - self.origin[1]) / CELL;
        let (mut i, mut j) = (floor_fast(gx) as isize, floor_fast(gy) as isize);
        let step_i: isize = if dx >= 0.0 { 1 } else { -1 };
        let step_j: isize = if dy >= 0.0 { 1 } else { -1 };
        let t_dx = if dx.abs() < 1e-9 { f32::INFINITY } else { (1.0 / dx).abs() };
        let t_dy = if dy.abs() < 1e-9 { f32::INFINITY } else { (1.0 / dy).abs() };
        let mut t_max_x =
            if dx >= 0.0 { (i as f32 + 1.0 - gx) * t_dx } else { (gx - i as f32) * t_dx };
        let mut t_max_y =
            if dy >= 0.0 { (j as f32 + 1.0 - gy) * t_dy } else { (gy - j as f32) * t_dy };
        let mut last_room = self.cell_of(x, y).map_or(0, |c| self.room[c]);
        let max_t = max_dist / CELL;
        loop {
            let (t, x_side) = if t_max_x < t_max_y {
                i += step_i;
                let t = t_max_x;
                t_max_x += t_dx;
                (t, true)
            } else {
                j += step_j;
                let t = t_max_y;
                t_max_y += t_dy;
                (t, false)
            };
            if t > max_t || i < 0 || j < 0 || i as usize >= self.w || j as usize >= self.h {
                return WallHit {
                    dist: max_dist,
                    x_side,
                    along: 0.0,
                    window: false,
                    room: last_room,
                };
            }
            let idx = j as usize * self.w + i as usize;
            match self.cells[idx] {
                Cell::Wall | Cell::Window | Cell::Void => {
                    let dist = t * CELL;
                    let along = if x_side { y + dy * dist } else { x + dx * dist };
                    return WallHit {
                        dist,
                        x_side,
                        along,
                        window: self.cells[idx] == Cell::Window,
                        room: last_room,
                    };
                }
                _ => {
                    if self.room[idx] != u8::MAX {
                        last_room = self.room[idx];
                    }
                }
            }
        }
    }

    /// Whether the straight segment between two points crosses no wall.
    pub fn line_of_sight(&self, a: [f32; 2], b: [f32; 2]) -> bool {
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let d = (dx * dx + dy * dy).sqrt();
        let hit = self.cast(a[0], a[1], dy.atan2(dx), d + 1e-3);
        hit.dist >= d - 1e-3
    }

    /// Geodesic distance (metres) from every passable cell to `goal`, over 8-connected moves
    /// that do not cut corners; `f32::INFINITY` where unreachable.
    pub fn distance_field(&self, goal: [f32; 2]) -> Vec<f32> {
        let mut dist = vec![f32::INFINITY; self.w * self.h];
        let Some(g) = self.cell_of(goal[0], goal[1]).filter(|c| self.passable[*c]) else {
            return dist;
        };
        #[derive(PartialEq)]
        struct Item(f32, usize);
        impl Eq for Item {}
        impl PartialOrd for Item {
            fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
                Some(self.cmp(other))
            }
        }
        impl Ord for Item {
            fn cmp(&self, other: &Self) -> Ordering {
                other.0.total_cmp(&self.0).then(other.1.cmp(&self.1))
            }
        }
        let mut heap = BinaryHeap::new();
        dist[g] = 0.0;
        heap.push(Item(0.0, g));
        while let Some(Item(d, c)) = heap.pop() {
            if d > dist[c] {
                continue;
            }
            for (n, cost) in self.neighbours(c) {
                let nd = d + cost;
                if nd < dist[n] {
                    dist[n] = nd;
                    heap.push(Item(nd, n));
                }
            }
        }
        dist
    }

    /// Passable 8-neighbours of a cell with their step cost; diagonals only when both
    /// orthogonal cells are passable (no corner cutting).
    pub fn neighbours(&self, c: usize) -> impl Iterator<Item = (usize, f32)> + '_ {
        let (i, j) = ((c % self.w) as isize, (c / self.w) as isize);
        const D: [(isize, isize); 8] =
            [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)];
        D.iter().filter_map(move |(di, dj)| {
            let (ni, nj) = (i + di, j + dj);
            if ni < 0 || nj < 0 || ni as usize >= self.w || nj as usize >= self.h {
                return None;
            }
            let n = nj as usize * self.w + ni as usize;
            if !self.passable[n] {
                return None;
            }
            if *di != 0 && *dj != 0 {
                let a = j as usize * self.w + ni as usize;
                let b = nj as usize * self.w + i as usize;
                if !self.passable[a] || !self.passable[b] {
                    return None;
                }
                Some((n, CELL * std::f32::consts::SQRT_2))
            } else {
                Some((n, CELL))
            }
        })
    }

    /// The shortest path from `start` down a distance field, as cell centres (start first).
    pub fn descend(&self, field: &[f32], start: [f32; 2]) -> Option<Vec<[f32; 2]>> {
        let mut c = self.cell_of(start[0], start[1])?;
        if !field[c].is_finite() {
            return None;
        }
        let mut path = vec![self.centre_of(c)];
        while field[c] > 0.0 {
            let next =
                self.neighbours(c).min_by(|a, b| (field[a.0] + 0.0).total_cmp(&field[b.0]))?;
            if field[next.0] >= field[c] {
                return None;
            }
            c = next.0;
            path.push(self.centre_of(c));
        }
        Some(path)
    }

    /// Connected components of passable cells (4-connected), as a label per cell.
    pub fn components(&self) -> Vec<u32> {
        let mut label = vec![u32::MAX; self.w * self.h];
        let mut next = 0;
        for s in 0..label.len() {
            if !self.passable[s] || label[s] != u32::MAX {
                continue;
            }
            let mut q = VecDeque::from([s]);
            label[s] = next;
            while let Some(c) = q.pop_front() {
                for (n, _) in self.neighbours(c) {
                    if label[n] == u32::MAX {
                        label[n] = next;
                        q.push_back(n);
                    }
                }
            }
            next += 1;
        }
        label
    }
}

/// A goal viewpoint: where to stand to see an object, facing it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Viewpoint {
    pub x: f32,
    pub y: f32,
    pub yaw: f32,
}

/// Finds a viewpoint 0.9-1.6 m in front of object `k` (its facing side first, then the
/// others), passable, in the main component, with a clear line of sight.
pub fn viewpoint(scene: &Scene, grid: &Grid, main: &[bool], k: usize) -> Option<Viewpoint> {
    let o = &scene.objects[k];
    let sides = [o.facing, Side::North, Side::South, Side::East, Side::West];
    for side in sides {
        let a = side.yaw();
        let reach = match side {
            Side::North | Side::South => o.half[1],
            Side::East | Side::West => o.half[0],
        };
        for dist in [0.9f32, 1.1, 1.3, 1.6] {
            let x = o.x + a.cos() * (reach + dist);
            let y = o.y + a.sin() * (reach + dist);
            let Some(c) = grid.cell_of(x, y) else { continue };
            if !grid.passable[c] || !main[c] {
                continue;
            }
            if !grid.line_of_sight([x, y], [o.x, o.y]) {
                continue;
            }
            let yaw = (o.y - y).atan2(o.x - x);
            return Some(Viewpoint { x, y, yaw });
        }
    }
    None
}

/// Mask of the largest connected component of passable cells (lowest label on ties).
pub fn main_component(grid: &Grid) -> Vec<bool> {
    let labels = grid.components();
    let mut sizes = std::collections::BTreeMap::<u32, usize>::new();
    for l in labels.iter().filter(|l| **l != u32::MAX) {
        *sizes.entry(*l).or_default() += 1;
    }
    let main_label =
        sizes.iter().max_by_key(|(l, n)| (**n, std::cmp::Reverse(**l))).map(|(l, _)| *l);
    labels.iter().map(|l| Some(*l) == main_label).collect()
}

/// Checks what a grid shows about a scene: every room reachable from the others, every object
/// with a reachable viewpoint, every start passable. Returns the main-component mask.
pub fn check_reachability(scene: &Scene, grid: &Grid) -> Result<Vec<bool>, SimError> {
    let main = main_component(grid);
    if !main.iter().any(|m| *m) {
        return Err(SimError::InvalidScene {
            item: "rooms".into(),
            reason: "no space an agent fits in".into(),
        });
    }
    for (r, room) in scene.rooms.iter().enumerate() {
        let reachable = (0..main.len()).any(|c| main[c] && grid.room[c] == r as u8);
        if !reachable {
            return Err(SimError::InvalidScene {
                item: format!("rooms[{r}] `{}`", room.name),
                reason: "cannot be reached from the rest of the plan (add a door wide enough for the agent)".into(),
            });
        }
    }
    for (k, o) in scene.objects.iter().enumerate() {
        if viewpoint(scene, grid, &main, k).is_none() {
            return Err(SimError::InvalidScene {
                item: format!("objects[{k}] `{}`", o.id),
                reason: "unreachable goal: no free, reachable viewpoint with a line of sight"
                    .into(),
            });
        }
    }
    for (i, s) in scene.starts.iter().enumerate() {
        let ok = grid.cell_of(s[0], s[1]).is_some_and(|c| main[c]);
        if !ok {
            return Err(SimError::InvalidScene {
                item: format!("starts[{i}]"),
                reason: "not a free, reachable position for the agent".into(),
            });
        }
    }
    Ok(main)
}
