//! Where the goal image was taken, found by fitting its range scan into the episode's map.
//!
//! The structural encoder predicts a range per image column for any frame, the goal image
//! included: the goal image becomes a range scan taken from the goal view's pose. The
//! controller's occupancy grid holds what the robot has seen around the goal belief. The
//! pose near the belief where the goal scan's endpoints land on the grid's obstacles is
//! where the goal view is: correlative scan matching (Olson 2009, "Real-time correlative
//! scan matching") with the belief as a Gaussian prior. It is the geometric step that
//! modular image-goal agents take for the last metre, where a regressed pose is least sure
//! (e.g. Wasserman et al. 2022, "Last-Mile Embodied Visual Navigation", which fits the goal
//! view's keypoints with depth). No ground truth: predicted ranges and odometry only.

use serde::{Deserialize, Serialize};

use crate::nav::mapping::{Known, OccupancyMap};

/// Settings of the search.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScanMatchConfig {
    /// Positions searched within this distance of the belief (metres)...
    pub search_m: f32,
    /// ...on a grid of this step.
    pub step_m: f32,
    /// Headings searched within this many degrees of the belief's...
    pub search_deg: f32,
    /// ...in steps of this many.
    pub step_deg: f32,
    /// The belief's position and heading errors, as a Gaussian prior (metres, degrees).
    pub prior_m: f32,
    pub prior_deg: f32,
    /// How far an endpoint may land from an obstacle and still count as a hit (the
    /// likelihood field's standard deviation, metres).
    pub hit_sigma_m: f32,
    /// The likelihood of an endpoint on unknown ground, against 1 on an obstacle: unseen
    /// space neither supports nor refutes a pose.
    pub unknown_likelihood: f32,
    /// The likelihood floor of an endpoint on known free ground, far from any obstacle.
    pub miss_likelihood: f32,
    /// Fewer endpoints within the trusted range than this: no match (a view of open space
    /// says nothing about where it was taken).
    pub min_endpoints: usize,
    /// The match is used when its endpoints' mean likelihood reaches this.
    pub min_mean_likelihood: f32,
}

impl Default for ScanMatchConfig {
    fn default() -> Self {
        Self {
            search_m: 1.5,
            step_m: 0.1,
            search_deg: 60.0,
            step_deg: 5.0,
            prior_m: 1.0,
            prior_deg: 45.0,
            hit_sigma_m: 0.15,
            unknown_likelihood: 0.3,
            miss_likelihood: 0.05,
            min_endpoints: 8,
            min_mean_likelihood: 0.5,
        }
    }
}

/// A match: the goal view's pose in the odometry frame and how well its scan fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanMatch {
    pub pose: [f32; 3],
    /// The endpoints' mean likelihood at `pose` (1: every endpoint on an obstacle).
    pub mean_likelihood: f32,
}

/// The likelihood field over a square window of the map: per cell, the likelihood of a scan
/// endpoint landing there.
struct Field {
    origin: [f32; 2],
    cell_m: f32,
    side: usize,
    likelihood: Vec<f32>,
}

impl Field {
    fn around(map: &OccupancyMap, centre: [f32; 2], radius_m: f32, cfg: &ScanMatchConfig) -> Self {
        let cell_m = map.config().cell_m;
        let side = (2.0 * radius_m / cell_m).ceil() as usize + 1;
        let origin = [centre[0] - radius_m, centre[1] - radius_m];
        // Distance (cells) to the nearest obstacle by two-pass chamfer, capped where the
        // likelihood is at its floor anyway.
        let cap = (3.0 * cfg.hit_sigma_m / cell_m).ceil() + 1.0;
        let mut dist = vec![cap; side * side];
        let mut known = vec![Known::Unknown; side * side];
        for j in 0..side {
            for i in 0..side {
                let x = origin[0] + (i as f32 + 0.5) * cell_m;
                let y = origin[1] + (j as f32 + 0.5) * cell_m;
                if let Some(c) = map.cell_of(x, y) {
                    known[j * side + i] = map.known(c);
                    if known[j * side + i] == Known::Occupied {
                        dist[j * side + i] = 0.0;
                    }
                }
            }
        }
        let diag = std::f32::consts::SQRT_2;
        for j in 0..side {
            for i in 0..side {
                let mut d = dist[j * side + i];
                if i > 0 {
                    d = d.min(dist[j * side + i - 1] + 1.0);
                }
                if j > 0 {
                    d = d.min(dist[(j - 1) * side + i] + 1.0);
                    if i > 0 {
                        d = d.min(dist[(j - 1) * side + i - 1] + diag);
                    }
                    if i + 1 < side {
                        d = d.min(dist[(j - 1) * side + i + 1] + diag);
                    }
                }
                dist[j * side + i] = d;
            }
        }
        for j in (0..side).rev() {
            for i in (0..side).rev() {
                let mut d = dist[j * side + i];
                if i + 1 < side {
                    d = d.min(dist[j * side + i + 1] + 1.0);
                }
                if j + 1 < side {
                    d = d.min(dist[(j + 1) * side + i] + 1.0);
                    if i + 1 < side {
                        d = d.min(dist[(j + 1) * side + i + 1] + diag);
                    }
                    if i > 0 {
                        d = d.min(dist[(j + 1) * side + i - 1] + diag);
                    }
                }
                dist[j * side + i] = d;
            }
        }
        let s2 = 2.0 * (cfg.hit_sigma_m / cell_m).powi(2);
        let likelihood = dist
            .iter()
            .zip(&known)
            .map(|(d, k)| {
                let hit = (-(d * d) / s2).exp();
                match k {
                    Known::Unknown if hit < cfg.unknown_likelihood => cfg.unknown_likelihood,
                    _ => hit.max(cfg.miss_likelihood),
                }
            })
            .collect();
        Self { origin, cell_m, side, likelihood }
    }

    /// The likelihood at a point; outside the window, that of unknown ground.
    fn at(&self, x: f32, y: f32, outside: f32) -> f32 {
        let i = ((x - self.origin[0]) / self.cell_m).floor();
        let j = ((y - self.origin[1]) / self.cell_m).floor();
        if i < 0.0 || j < 0.0 || i >= self.side as f32 || j >= self.side as f32 {
            return outside;
        }
        self.likelihood[j as usize * self.side + i as usize]
    }
}

/// Fits the scan `ranges` (along `angles` off the heading, left positive) into `map` near
/// `prior` (x, y, yaw in the map's frame); readings at or beyond `trusted_range_m` are left
/// out. `None` when the scan has too few endpoints or fits nowhere well enough.
pub fn match_scan(
    map: &OccupancyMap,
    prior: [f32; 3],
    angles: &[f32],
    ranges: &[f32],
    cfg: &ScanMatchConfig,
) -> Option<ScanMatch> {
    let trusted = map.config().trusted_range_m;
    let rays: Vec<(f32, f32)> = angles
        .iter()
        .zip(ranges)
        .filter(|(_, r)| r.is_finite() && **r < trusted)
        .map(|(a, r)| (*a, *r))
        .collect();
    if rays.len() < cfg.min_endpoints.max(1) {
        return None;
    }
    let field = Field::around(map, [prior[0], prior[1]], cfg.search_m + trusted, cfg);
    let n_pos = (cfg.search_m / cfg.step_m).round() as i32;
    let n_yaw = (cfg.search_deg / cfg.step_deg).round() as i32;
    let floor_ln = cfg.miss_likelihood.ln();
    let mut best: Option<(f32, ScanMatch)> = None;
    for k in -n_yaw..=n_yaw {
        let dyaw = (k as f32 * cfg.step_deg).to_radians();
        let yaw = prior[2] + dyaw;
        let prior_yaw = -0.5 * (dyaw / cfg.prior_deg.to_radians()).powi(2);
        // Endpoint offsets from the pose, for this heading.
        let offsets: Vec<[f32; 2]> =
            rays.iter().map(|(a, r)| [r * (yaw + a).cos(), r * (yaw + a).sin()]).collect();
        for dj in -n_pos..=n_pos {
            for di in -n_pos..=n_pos {
                let (ox, oy) = (di as f32 * cfg.step_m, dj as f32 * cfg.step_m);
                let d2 = ox * ox + oy * oy;
                if d2 > cfg.search_m * cfg.search_m {
                    continue;
                }
                let (x, y) = (prior[0] + ox, prior[1] + oy);
                // The camera stands on free ground.
                if map.cell_of(x, y).is_some_and(|c| map.known(c) == Known::Occupied) {
                    continue;
                }
                let mut ln = 0.0;
                let mut sum = 0.0;
                for o in &offsets {
                    let l = field.at(x + o[0], y + o[1], cfg.unknown_likelihood);
                    ln += l.max(cfg.miss_likelihood).ln().max(floor_ln);
                    sum += l;
                }
                let score = ln + prior_yaw - 0.5 * d2 / (cfg.prior_m * cfg.prior_m);
                if best.as_ref().is_none_or(|(b, _)| score > *b) {
                    let m =
                        ScanMatch { pose: [x, y, yaw], mean_likelihood: sum / rays.len() as f32 };
                    best = Some((score, m));
                }
            }
        }
    }
    best.map(|(_, m)| m).filter(|m| m.mean_likelihood >= cfg.min_mean_likelihood)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nav::mapping::MapConfig;

    /// Ranges from `pose` to the walls of an axis-aligned room [0, w] x [0, h] with a box.
    fn ranges_in_room(pose: [f32; 3], angles: &[f32]) -> Vec<f32> {
        let walls = |x: f32, y: f32| -> bool {
            !(0.0..=4.0).contains(&x)
                || !(0.0..=3.0).contains(&y)
                || ((1.0..=1.4).contains(&x) && (2.0..=2.4).contains(&y))
        };
        angles
            .iter()
            .map(|a| {
                let (dx, dy) = ((pose[2] + a).cos(), (pose[2] + a).sin());
                let mut t = 0.0;
                while t < 8.0 && !walls(pose[0] + dx * t, pose[1] + dy * t) {
                    t += 0.01;
                }
                t
            })
            .collect()
    }

    #[test]
    fn a_scan_is_found_where_it_was_taken_from_a_shifted_prior() {
        let angles: Vec<f32> =
            (0..32).map(|i| (60.0 - (i as f32 + 0.5) * 120.0 / 32.0).to_radians()).collect();
        let mut map = OccupancyMap::new(MapConfig::default());
        // The robot looked around from two places.
        for (x, y) in [(2.0, 1.0), (3.0, 1.5)] {
            for k in 0..12 {
                let pose = [x, y, k as f32 * std::f32::consts::TAU / 12.0];
                map.integrate_scan(pose, &angles, &ranges_in_room(pose, &angles));
            }
        }
        let truth = [2.2f32, 1.2, 2.0];
        let goal_scan = ranges_in_room(truth, &angles);
        let prior = [truth[0] + 0.6, truth[1] - 0.5, truth[2] + 0.3];
        let m = match_scan(&map, prior, &angles, &goal_scan, &ScanMatchConfig::default())
            .expect("a match");
        let err = (m.pose[0] - truth[0]).hypot(m.pose[1] - truth[1]);
        assert!(err <= 0.25, "position error {err} m at {:?}", m.pose);
        assert!((m.pose[2] - truth[2]).abs() <= 10f32.to_radians(), "heading {:?}", m.pose);
    }

    #[test]
    fn a_scan_of_open_space_or_an_unseen_map_gives_no_match() {
        let angles: Vec<f32> = (0..32).map(|i| (i as f32 - 16.0).to_radians()).collect();
        let map = OccupancyMap::new(MapConfig::default());
        let far = vec![8.0; 32];
        assert!(match_scan(&map, [0.0; 3], &angles, &far, &ScanMatchConfig::default()).is_none());
        let near = vec![1.0; 32];
        assert!(match_scan(&map, [0.0; 3], &angles, &near, &ScanMatchConfig::default()).is_none());
    }
}
