//! Training the structural encoder ([`StructNet`]) once, on frames of generated scenes (never
//! S1-S5, large or dynamic): L1 on `ln(range)` to the first obstacle per image column, the
//! simulator's [`alldaynav_sim::render::range_scan`] as the label (a pretraining label from
//! ground truth). Poses are drawn uniformly, half of them turned towards the nearest wall so
//! that close ranges are common.

use std::collections::HashMap;

use alldaynav_models::nav::structural::{StructNet, StructNetConfig};
use alldaynav_models::optim::{AdamWSettings, AdamWState};
use alldaynav_sim::{SimConfig, Simulator};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::NavError;

/// Settings of the structural encoder's training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StructuralTrainConfig {
    pub net: StructNetConfig,
    pub first_scene_seed: u64,
    pub scenes: u64,
    pub frames_per_scene: u32,
    pub seed: u64,
    pub steps: u64,
    pub batch: usize,
    pub lr: f64,
    pub optimiser: AdamWSettings,
    /// Frames of these scene seeds are held out to report the error on.
    pub held_out_scenes: u64,
}

impl Default for StructuralTrainConfig {
    fn default() -> Self {
        Self {
            net: StructNetConfig::default(),
            first_scene_seed: 7000,
            scenes: 60,
            frames_per_scene: 400,
            seed: 13,
            steps: 3000,
            batch: 64,
            lr: 2e-3,
            optimiser: AdamWSettings::default(),
            held_out_scenes: 4,
        }
    }
}

/// What the training did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StructuralReport {
    pub frames: usize,
    pub steps: u64,
    pub seconds: f64,
    /// Mean absolute error of `ln(range)` on held-out scenes, and as a share of the range.
    pub held_out_l1_log: f32,
    pub held_out_median_relative_error: f32,
    /// The same for a constant prediction (the training set's mean), to compare.
    pub baseline_l1_log: f32,
    pub curve: Vec<(u64, f32)>,
}

fn frames_with_ranges(
    cfg: &StructuralTrainConfig,
    first: u64,
    scenes: u64,
) -> Result<(Vec<RgbImage>, Vec<f32>), NavError> {
    let mut images = Vec::new();
    let mut ranges = Vec::new();
    for s in 0..scenes {
        let seed = first + s;
        let sim =
            Simulator::new(alldaynav_sim::generate::training_scene(seed), SimConfig::default())?;
        let mut rng =
            ChaCha8Rng::seed_from_u64(cfg.seed ^ seed.wrapping_mul(0x2545_F491_4F6C_DD1D));
        let cam = sim.config().camera;
        for i in 0..cfg.frames_per_scene {
            let mut pose = sim.random_pose(&mut rng);
            if i % 2 == 1 {
                // Face the nearest wall: the direction of the shortest of 16 ranges.
                let best = (0..16)
                    .map(|k| {
                        let a = k as f32 * std::f32::consts::TAU / 16.0;
                        (sim.grid().cast(pose[0], pose[1], a, 8.0).dist, a)
                    })
                    .min_by(|a, b| a.0.total_cmp(&b.0))
                    .map_or(0.0, |(_, a)| a);
                pose[2] = best + rng.random_range(-0.6..0.6);
            }
            images.push(sim.render_at(pose, false).0.to_image());
            let r = alldaynav_sim::render::range_scan(
                sim.scene(),
                sim.grid(),
                &cam,
                pose,
                cfg.net.depth_columns,
            );
            ranges.extend(r.iter().map(|d| d.clamp(0.05, cfg.net.max_range_m).ln()));
        }
    }
    Ok((images, ranges))
}

/// Trains StructNet; returns its config, its weights (names under the encoder's
/// `structural.` prefix, without it) and the report.
pub fn train_structural(
    cfg: &StructuralTrainConfig,
) -> Result<(StructNetConfig, HashMap<String, Tensor>, StructuralReport), NavError> {
    let device = Device::Cpu;
    let t0 = std::time::Instant::now();
    let (images, ranges) = frames_with_ranges(cfg, cfg.first_scene_seed, cfg.scenes)?;
    let (test_images, test_ranges) =
        frames_with_ranges(cfg, cfg.first_scene_seed + cfg.scenes, cfg.held_out_scenes)?;
    let cols = cfg.net.depth_columns;
    let vars = VarMap::new();
    let net = StructNet::new(&cfg.net, VarBuilder::from_varmap(&vars, DType::F32, &device))?;
    let mut opt = AdamWState::new(&vars, cfg.optimiser.clone())?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut report = StructuralReport { frames: images.len(), ..Default::default() };
    let bar = alldaynav_lake::progress::bar(cfg.steps, "structural encoder (steps)");
    let mut window = 0f32;
    for step in 0..cfg.steps {
        let idx: Vec<usize> = (0..cfg.batch).map(|_| rng.random_range(0..images.len())).collect();
        let refs: Vec<&RgbImage> = idx.iter().map(|i| &images[*i]).collect();
        let x = alldaynav_models::image_prep::batch_nhwc(&refs, 128, 96, &device)?;
        let y: Vec<f32> =
            idx.iter().flat_map(|i| ranges[i * cols..(i + 1) * cols].iter().copied()).collect();
        let y = Tensor::from_vec(y, (cfg.batch, cols), &device)?;
        let pred = net.depth(&net.features(&x)?)?;
        let loss = (pred - y)?.abs()?.mean_all()?;
        let grads = loss.backward()?;
        // Cosine from lr to lr / 20.
        let p = step as f64 / cfg.steps.max(1) as f64;
        let lr = cfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()));
        opt.update(&grads, lr)?;
        window += loss.to_scalar::<f32>()?;
        bar.inc(1);
        if (step + 1) % 100 == 0 {
            report.curve.push((step + 1, window / 100.0));
            tracing::info!(step = step + 1, l1_log = window / 100.0, "structural encoder");
            window = 0.0;
        }
    }
    bar.finish_and_clear();
    // Held-out error.
    let mean = ranges.iter().sum::<f32>() / ranges.len().max(1) as f32;
    let mut abs = 0f32;
    let mut base = 0f32;
    let mut rel = Vec::new();
    for (chunk, truth) in test_images.chunks(64).zip(test_ranges.chunks(64 * cols)) {
        let refs: Vec<&RgbImage> = chunk.iter().collect();
        let x = alldaynav_models::image_prep::batch_nhwc(&refs, 128, 96, &device)?;
        let pred = net.depth(&net.features(&x)?)?.flatten_all()?.to_vec1::<f32>()?;
        for (p, t) in pred.iter().zip(truth) {
            abs += (p - t).abs();
            base += (mean - t).abs();
            rel.push(((p.exp() - t.exp()) / t.exp()).abs());
        }
    }
    let n = test_ranges.len().max(1) as f32;
    report.held_out_l1_log = abs / n;
    report.baseline_l1_log = base / n;
    rel.sort_by(f32::total_cmp);
    report.held_out_median_relative_error = rel.get(rel.len() / 2).copied().unwrap_or(0.0);
    report.steps = cfg.steps;
    report.seconds = t0.elapsed().as_secs_f64();
    let data = vars.data().lock().map_err(|_| NavError::Config("var map poisoned".into()))?;
    let tensors = data.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    Ok((cfg.net.clone(), tensors, report))
}
