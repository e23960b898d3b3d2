//! Calibration of an image-text embedder against the simulator's ground truth (the paper's
//! thresholds were set for LLaVE; ours must mean the same things, or be replaced with the
//! evidence).
//!
//! On the evaluation scenes: goal views in front of objects, and views from poses around
//! them at known geodesic distance and heading difference. It reports how image-image
//! cosine falls with distance and heading, how well the paper's thresholds separate the
//! ground-truth regions they stand for, and calibrated replacements:
//! - success (paper 0.75): stopped within 1 m geodesic and 45 degrees of the goal view; the
//!   threshold with the best F1 over pairs;
//! - duplicate (paper 0.7): the same place, within 1.5 m and 60 degrees; best F1;
//! - progress (paper 0.5, 0.6, 0.7): the mean cosine at 3, 2 and 1.5 m geodesic when facing
//!   the goal's way (within 45 degrees);
//! - keyframe change (paper 1 - cos > 0.15): half the median change of the smaller of two
//!   moves that should each make a new keyframe candidate, 1 m back or a 30 degree turn
//!   (so most such moves fire, while a standing robot's change, reported too, does not).
//!
//! And text-to-image recall@1/@5 on held-out generated scenes.

use std::path::{Path, PathBuf};

use alldaynav_models::ImageTextEmbedder;
use alldaynav_queries::plot::{LinePlot, Series};
use alldaynav_sim::generate::{eval_scene, training_scene};
use alldaynav_sim::sim::wrap;
use alldaynav_sim::{SimConfig, Simulator};
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::JobError;
use crate::embedder_train::{recall_at, render_views, write_json};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationConfig {
    pub seed: u64,
    pub scenes: Vec<String>,
    pub goals_per_scene: usize,
    /// Poses per goal: half within 2.5 m of it (facing within 90 degrees), half anywhere.
    pub poses_per_goal: usize,
    /// Held-out generated scenes for recall (seeds never used by training).
    pub recall_scene_seeds: Vec<u64>,
    pub recall_views_per_scene: usize,
    pub batch: usize,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Self {
            seed: 23,
            scenes: ["S1", "S2", "S3", "S4", "S5"].map(String::from).to_vec(),
            goals_per_scene: 30,
            poses_per_goal: 16,
            recall_scene_seeds: (9100..9105).collect(),
            recall_views_per_scene: 100,
            batch: 32,
        }
    }
}

/// One goal-view pair.
#[derive(Debug, Clone, Serialize)]
pub struct Pair {
    pub scene: String,
    pub geodesic_m: f32,
    pub heading_deg: f32,
    pub cosine: f32,
}

/// Replacement thresholds, in the paper's terms; memory and reward jobs read these from
/// `calibration.json` in the model folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Thresholds {
    /// Keyframe candidate when `1 - cos(e_t, e_last)` exceeds this (paper 0.15).
    pub change: f32,
    /// Novel when the best match is at most this (paper 0.7).
    pub duplicate: f32,
    /// Success when the stop view's similarity reaches this (paper 0.75).
    pub success: f32,
    /// Progress milestones (paper 0.5, 0.6, 0.7).
    pub progress: [f32; 3],
}

impl Thresholds {
    pub const PAPER: Thresholds =
        Thresholds { change: 0.15, duplicate: 0.7, success: 0.75, progress: [0.5, 0.6, 0.7] };
}

#[derive(Debug, Clone, Serialize)]
pub struct Separation {
    pub threshold: f32,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CalibrationReport {
    pub embedder: String,
    pub pairs: usize,
    /// Mean cosine per (distance bin upper edge, heading bin upper edge).
    pub mean_cosine: Vec<(f32, f32, f64, usize)>,
    pub paper_success: Separation,
    pub calibrated_success: Separation,
    pub paper_duplicate: Separation,
    pub calibrated_duplicate: Separation,
    pub median_change_still: f32,
    pub median_change_1m: f32,
    pub median_change_30deg: f32,
    pub thresholds: Thresholds,
    pub recall_at_1: f64,
    pub recall_at_5: f64,
    pub recall_at_1_eval_scenes: f64,
    pub recall_at_5_eval_scenes: f64,
    pub out: PathBuf,
}

pub struct EmbedderCalibrationJob {
    pub cfg: CalibrationConfig,
    pub out: PathBuf,
}

const DIST_BINS: [f32; 9] = [0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, f32::INFINITY];
const HEAD_BINS: [f32; 4] = [15.0, 45.0, 90.0, 180.0];

fn frame_image(rgb: Vec<u8>, w: u32, h: u32) -> Result<RgbImage, JobError> {
    RgbImage::from_raw(w, h, rgb).ok_or_else(|| JobError::Image("frame size mismatch".into()))
}

fn embed(
    e: &dyn ImageTextEmbedder,
    images: &[RgbImage],
    batch: usize,
) -> Result<Vec<Vec<f32>>, JobError> {
    let mut out = Vec::with_capacity(images.len());
    for chunk in images.chunks(batch.max(1)) {
        let refs: Vec<&RgbImage> = chunk.iter().collect();
        out.extend(e.embed_images(&refs)?);
    }
    Ok(out)
}

fn median(mut v: Vec<f32>) -> f32 {
    if v.is_empty() {
        return f32::NAN;
    }
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

fn separation(pairs: &[Pair], inside: impl Fn(&Pair) -> bool, threshold: f32) -> Separation {
    let (mut tp, mut fp, mut fneg) = (0usize, 0usize, 0usize);
    for p in pairs {
        match (p.cosine >= threshold, inside(p)) {
            (true, true) => tp += 1,
            (true, false) => fp += 1,
            (false, true) => fneg += 1,
            _ => {}
        }
    }
    let precision = tp as f64 / (tp + fp).max(1) as f64;
    let recall = tp as f64 / (tp + fneg).max(1) as f64;
    let f1 = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    Separation { threshold, precision, recall, f1 }
}

fn best_threshold(pairs: &[Pair], inside: impl Fn(&Pair) -> bool + Copy) -> Separation {
    (0..=200)
        .map(|i| separation(pairs, inside, -1.0 + i as f32 * 0.01))
        .max_by(|a, b| a.f1.total_cmp(&b.f1).then(b.threshold.total_cmp(&a.threshold)))
        .unwrap_or_else(|| separation(pairs, inside, 0.75))
}

impl EmbedderCalibrationJob {
    pub fn run(&self, embedder: &dyn ImageTextEmbedder) -> Result<CalibrationReport, JobError> {
        let cfg = &self.cfg;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut pairs: Vec<Pair> = Vec::new();
        let (mut still, mut moved, mut turned) = (Vec::new(), Vec::new(), Vec::new());
        let bar = crate::progress::bar(cfg.scenes.len() as u64, "calibrating on scenes");
        for name in &cfg.scenes {
            let file = eval_scene(name)
                .or_else(|| alldaynav_sim::scenes::load(name).ok())
                .ok_or_else(|| JobError::Config(format!("unknown scene `{name}`")))?;
            let sim = Simulator::new(file, SimConfig::default())?;
            let cam = sim.config().camera;
            let render = |pose: [f32; 3]| {
                frame_image(sim.render_at(pose, false).0.rgb, cam.width, cam.height)
            };
            let mut objects: Vec<usize> = (0..sim.scene().objects.len()).collect();
            objects.shuffle(&mut rng);
            let goals: Vec<[f32; 3]> = objects
                .into_iter()
                .filter_map(|k| sim.viewpoint(k).map(|v| [v.x, v.y, v.yaw]))
                .take(cfg.goals_per_scene)
                .collect();
            for goal in goals {
                let field = sim.grid().distance_field([goal[0], goal[1]]);
                let geodesic = |x: f32, y: f32| {
                    sim.grid().cell_of(x, y).map(|c| field[c]).filter(|d| d.is_finite())
                };
                let mut images = vec![render(goal)?];
                let mut meta: Vec<(f32, f32)> = Vec::new();
                let mut tries = 0;
                while meta.len() < cfg.poses_per_goal && tries < cfg.poses_per_goal * 50 {
                    tries += 1;
                    let pose = if meta.len() < cfg.poses_per_goal / 2 {
                        let r = rng.random_range(0.0f32..2.5);
                        let a = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
                        let yaw = goal[2] + rng.random_range(-90.0f32..90.0).to_radians();
                        [goal[0] + r * a.cos(), goal[1] + r * a.sin(), yaw]
                    } else {
                        sim.random_pose(&mut rng)
                    };
                    if !sim.grid().is_passable(pose[0], pose[1]) {
                        continue;
                    }
                    let Some(d) = geodesic(pose[0], pose[1]) else { continue };
                    let h = wrap(pose[2] - goal[2]).abs().to_degrees();
                    images.push(render(pose)?);
                    meta.push((d, h));
                }
                // Small moves from the goal view: still (noise), 1 m back, 30 degrees turn.
                let back = [goal[0] - goal[2].cos(), goal[1] - goal[2].sin(), goal[2]];
                let jiggle = [goal[0] + 0.02, goal[1] - 0.02, goal[2] + 1f32.to_radians()];
                let turn = [
                    goal[0],
                    goal[1],
                    goal[2] + 30f32.to_radians() * if rng.random() { 1.0 } else { -1.0 },
                ];
                let has_back = sim.grid().is_passable(back[0], back[1]);
                images.push(render(jiggle)?);
                images.push(render(turn)?);
                if has_back {
                    images.push(render(back)?);
                }
                let e = embed(embedder, &images, cfg.batch)?;
                let g = &e[0];
                for (i, (d, h)) in meta.iter().enumerate() {
                    let c = alldaynav_models::cosine(g, &e[i + 1]);
                    pairs.push(Pair {
                        scene: name.clone(),
                        geodesic_m: *d,
                        heading_deg: *h,
                        cosine: c,
                    });
                }
                let k = meta.len() + 1;
                still.push(1.0 - alldaynav_models::cosine(g, &e[k]));
                turned.push(1.0 - alldaynav_models::cosine(g, &e[k + 1]));
                if has_back {
                    moved.push(1.0 - alldaynav_models::cosine(g, &e[k + 2]));
                }
            }
            bar.inc(1);
        }
        bar.finish_and_clear();

        // Mean cosine per bin.
        let mut mean_cosine = Vec::new();
        for (di, d_hi) in DIST_BINS.iter().enumerate() {
            let d_lo = if di == 0 { 0.0 } else { DIST_BINS[di - 1] };
            for (hi_i, h_hi) in HEAD_BINS.iter().enumerate() {
                let h_lo = if hi_i == 0 { 0.0 } else { HEAD_BINS[hi_i - 1] };
                let v: Vec<f32> = pairs
                    .iter()
                    .filter(|p| {
                        p.geodesic_m >= d_lo
                            && p.geodesic_m < *d_hi
                            && p.heading_deg >= h_lo
                            && p.heading_deg < *h_hi
                    })
                    .map(|p| p.cosine)
                    .collect();
                if !v.is_empty() {
                    let m = v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64;
                    mean_cosine.push((*d_hi, *h_hi, m, v.len()));
                }
            }
        }
        let success = |p: &Pair| p.geodesic_m <= 1.0 && p.heading_deg <= 45.0;
        let same_place = |p: &Pair| p.geodesic_m <= 1.5 && p.heading_deg <= 60.0;
        let paper_success = separation(&pairs, success, 0.75);
        let calibrated_success = best_threshold(&pairs, success);
        let paper_duplicate = separation(&pairs, same_place, 0.7);
        let calibrated_duplicate = best_threshold(&pairs, same_place);
        // Mean cosine facing the goal's way, at a distance: a local average over +-0.5 m.
        let at = |d: f32| {
            let v: Vec<f64> = pairs
                .iter()
                .filter(|p| p.heading_deg <= 45.0 && (p.geodesic_m - d).abs() <= 0.5)
                .map(|p| p.cosine as f64)
                .collect();
            (v.iter().sum::<f64>() / v.len().max(1) as f64) as f32
        };
        let mut progress = [at(3.0), at(2.0), at(1.5)];
        // Milestones must rise and stay below success.
        for i in 1..3 {
            progress[i] = progress[i].max(progress[i - 1] + 0.005);
        }
        let median_change_still = median(still);
        let median_change_1m = median(moved);
        let median_change_30deg = median(turned);
        let change = 0.5 * median_change_1m.min(median_change_30deg);
        let thresholds = Thresholds {
            change,
            duplicate: calibrated_duplicate.threshold,
            success: calibrated_success.threshold,
            progress,
        };

        // Recall on held-out generated scenes and on the evaluation scenes.
        let (r1, r5) = self.recall(
            embedder,
            cfg.recall_scene_seeds.iter().map(|s| training_scene(*s)).collect(),
            &mut rng,
        )?;
        let eval_files = cfg.scenes.iter().filter_map(|n| eval_scene(n)).collect();
        let (e1, e5) = self.recall(embedder, eval_files, &mut rng)?;

        let report = CalibrationReport {
            embedder: embedder.name().to_string(),
            pairs: pairs.len(),
            mean_cosine,
            paper_success,
            calibrated_success,
            paper_duplicate,
            calibrated_duplicate,
            median_change_still,
            median_change_1m,
            median_change_30deg,
            thresholds,
            recall_at_1: r1,
            recall_at_5: r5,
            recall_at_1_eval_scenes: e1,
            recall_at_5_eval_scenes: e5,
            out: self.out.clone(),
        };
        self.write(&report, &pairs)?;
        Ok(report)
    }

    fn recall(
        &self,
        embedder: &dyn ImageTextEmbedder,
        files: Vec<alldaynav_sim::SceneFile>,
        rng: &mut ChaCha8Rng,
    ) -> Result<(f64, f64), JobError> {
        let mut images = Vec::new();
        let mut keys = Vec::new();
        let mut groups = Vec::new();
        for file in files {
            let sim = Simulator::new(file, SimConfig::default())?;
            let cam = sim.config().camera;
            let start = keys.len();
            for (v, _) in render_views(&sim, self.cfg.recall_views_per_scene, None, rng) {
                images.push(frame_image(v.rgb, cam.width, cam.height)?);
                keys.push(v.key);
            }
            groups.push(start..keys.len());
        }
        let img = embed(embedder, &images, self.cfg.batch)?;
        let mut txt = Vec::with_capacity(keys.len());
        for chunk in keys.chunks(64) {
            let refs: Vec<&str> = chunk.iter().map(String::as_str).collect();
            txt.extend(embedder.embed_texts(&refs)?);
        }
        Ok(recall_at(&img, &txt, &keys, &groups))
    }

    fn write(&self, r: &CalibrationReport, pairs: &[Pair]) -> Result<(), JobError> {
        let out = &self.out;
        std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
        write_json(
            &out.join("calibration.json"),
            &serde_json::json!({
                "config": self.cfg, "thresholds": r.thresholds, "report": r,
            }),
        )?;
        let mut csv = String::from("scene,geodesic_m,heading_deg,cosine\n");
        for p in pairs {
            csv.push_str(&format!(
                "{},{:.3},{:.1},{:.5}\n",
                p.scene, p.geodesic_m, p.heading_deg, p.cosine
            ));
        }
        write_text(&out.join("pairs.csv"), &csv)?;
        // Cosine against distance, one line per heading bin.
        let mut series = Vec::new();
        for h in HEAD_BINS {
            let pts: Vec<(f64, f64)> = r
                .mean_cosine
                .iter()
                .filter(|m| m.1 == h && m.0.is_finite())
                .map(|m| (m.0 as f64, m.2))
                .collect();
            series.push(Series { name: format!("heading <= {h:.0} deg"), points: pts });
        }
        let plot = LinePlot {
            title: format!("{}: image-image cosine to the goal view", r.embedder),
            x_label: "geodesic distance to goal, m (bin upper edge)".into(),
            y_label: "mean cosine".into(),
            y_range: None,
            series,
        };
        write_text(&out.join("cosine_vs_distance.svg"), &plot.to_svg())?;
        // Cosine against heading difference, near the goal.
        let mut pts = Vec::new();
        for lo in (0..180).step_by(15) {
            let v: Vec<f64> = pairs
                .iter()
                .filter(|p| {
                    p.geodesic_m <= 0.75
                        && p.heading_deg >= lo as f32
                        && p.heading_deg < (lo + 15) as f32
                })
                .map(|p| p.cosine as f64)
                .collect();
            if !v.is_empty() {
                pts.push((lo as f64 + 7.5, v.iter().sum::<f64>() / v.len() as f64));
            }
        }
        let plot = LinePlot {
            title: format!("{}: cosine against heading difference (within 0.75 m)", r.embedder),
            x_label: "heading difference, degrees".into(),
            y_label: "mean cosine".into(),
            y_range: None,
            series: vec![Series { name: "within 0.75 m".into(), points: pts }],
        };
        write_text(&out.join("cosine_vs_heading.svg"), &plot.to_svg())?;
        write_text(&out.join("report.md"), &markdown(r))?;
        Ok(())
    }
}

fn markdown(r: &CalibrationReport) -> String {
    let p = Thresholds::PAPER;
    let t = &r.thresholds;
    let mut s = format!(
        "# Embedder calibration: {}\n\n{} goal-view pairs on the evaluation scenes.\n\n\
         ## Mean image-image cosine by geodesic distance and heading difference\n\n\
         | distance < m | heading < deg | mean cosine | pairs |\n|---|---|---|---|\n",
        r.embedder, r.pairs
    );
    for (d, h, m, n) in &r.mean_cosine {
        s.push_str(&format!("| {d} | {h} | {m:.3} | {n} |\n"));
    }
    let sep = |x: &Separation| {
        format!("{:.2} | {:.3} | {:.3} | {:.3}", x.threshold, x.precision, x.recall, x.f1)
    };
    s.push_str(&format!(
        "\n## Thresholds\n\n| role | ground truth | paper | ours |\n|---|---|---|---|\n\
         | success | within 1 m and 45 deg | {} | {:.3} |\n| duplicate | within 1.5 m and 60 deg | {} | {:.3} |\n\
         | progress | mean cos at 3 / 2 / 1.5 m facing the goal | {:?} | [{:.3}, {:.3}, {:.3}] |\n\
         | change (1 - cos) | half the smaller median of 1 m back / 30 deg turn: {:.3} / {:.3} (standing still: {:.3}) | {} | {:.3} |\n\n\
         | separation | threshold | precision | recall | F1 |\n|---|---|---|---|---|\n\
         | success at the paper's value | {} |\n| success at ours | {} |\n\
         | duplicate at the paper's value | {} |\n| duplicate at ours | {} |\n\n\
         ## Text to image recall\n\nHeld-out generated scenes: R@1 {:.3}, R@5 {:.3}. \
         Evaluation scenes: R@1 {:.3}, R@5 {:.3} (100 views per scene, ranked within the scene).\n",
        p.success, t.success, p.duplicate, t.duplicate, p.progress, t.progress[0], t.progress[1], t.progress[2],
        r.median_change_1m, r.median_change_30deg, r.median_change_still, p.change, t.change,
        sep(&r.paper_success), sep(&r.calibrated_success), sep(&r.paper_duplicate), sep(&r.calibrated_duplicate),
        r.recall_at_1, r.recall_at_5, r.recall_at_1_eval_scenes, r.recall_at_5_eval_scenes,
    ));
    s
}

fn io(p: &Path, e: std::io::Error) -> JobError {
    JobError::Io { path: p.display().to_string(), source: e }
}

fn write_text(p: &Path, s: &str) -> Result<(), JobError> {
    std::fs::write(p, s).map_err(|e| io(p, e))
}
