//! Making the frozen feature encoder (`data_samples/models/nav-encoder`): the semantic
//! projection fitted on SceneClip's grid over frames of generated scenes, and the structural
//! CNN trained on the same kind of frames ([`crate::structural`]). Both run once; their
//! output is a model folder whose hash every stored feature row records.

use std::collections::HashMap;
use std::path::Path;

use alldaynav_models::nav::features::{NavEncoderConfig, fit_semantic_projection};
use alldaynav_models::nav::structural::StructNetConfig;
use alldaynav_models::{HfFolder, SceneClipConfig};
use alldaynav_sim::{SimConfig, Simulator};
use candle_core::{DType, Device, Tensor};
use image::RgbImage;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::NavError;

/// Settings of the semantic projection's fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SemanticFitConfig {
    pub first_scene_seed: u64,
    pub scenes: u64,
    pub frames_per_scene: u32,
    pub seed: u64,
    pub semantic_dim: usize,
}

impl Default for SemanticFitConfig {
    fn default() -> Self {
        Self { first_scene_seed: 9000, scenes: 40, frames_per_scene: 60, seed: 5, semantic_dim: 32 }
    }
}

/// Frames at uniformly drawn poses of generated scenes (never the evaluation scenes).
pub fn random_frames(
    first_scene_seed: u64,
    scenes: u64,
    per_scene: u32,
    seed: u64,
) -> Result<Vec<RgbImage>, NavError> {
    let mut out = Vec::new();
    for s in 0..scenes {
        let sim = Simulator::new(
            alldaynav_sim::generate::training_scene(first_scene_seed + s),
            SimConfig::default(),
        )?;
        let mut rng =
            ChaCha8Rng::seed_from_u64(seed ^ (first_scene_seed + s).wrapping_mul(0x9E37_79B9));
        for _ in 0..per_scene {
            let pose = sim.random_pose(&mut rng);
            out.push(sim.render_at(pose, false).0.to_image());
        }
    }
    Ok(out)
}

/// Fits the semantic projection on SceneClip `clip_dir` and writes an encoder folder at `out`
/// (with `structural` weights and config when given) whose config names `clip_ref` (the
/// SceneClip folder as the encoder folder should refer to it).
pub fn write_encoder(
    out: &Path,
    clip_dir: &Path,
    clip_ref: &str,
    cfg: &SemanticFitConfig,
    structural: Option<(StructNetConfig, HashMap<String, Tensor>)>,
) -> Result<NavEncoderConfig, NavError> {
    let device = Device::Cpu;
    let folder = HfFolder::open(clip_dir, "the SceneClip folder (data_samples/models/scene-clip)")?;
    let clip_cfg: SceneClipConfig = folder.config()?;
    let tower = alldaynav_models::scene_clip::ImageTower::new(
        &clip_cfg,
        folder.weights(DType::F32, &device)?.pp("image"),
    )?;
    let frames = random_frames(cfg.first_scene_seed, cfg.scenes, cfg.frames_per_scene, cfg.seed)?;
    let channels = clip_cfg.channels[2];
    let mut rows = Vec::new();
    for chunk in frames.chunks(32) {
        let refs: Vec<&RgbImage> = chunk.iter().collect();
        let x = alldaynav_models::image_prep::batch_nhwc(
            &refs,
            clip_cfg.image_width,
            clip_cfg.image_height,
            &device,
        )?;
        let grid = tower.feature_map(&x)?;
        rows.extend(grid.flatten_all()?.to_vec1::<f32>()?);
    }
    let (components, mean) = fit_semantic_projection(&rows, channels, cfg.semantic_dim);
    std::fs::create_dir_all(out).map_err(|e| NavError::io(out, e))?;
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    tensors.insert(
        "semantic.components".into(),
        Tensor::from_vec(components, (channels, cfg.semantic_dim), &device)?,
    );
    tensors.insert("semantic.mean".into(), Tensor::from_vec(mean, channels, &device)?);
    let structural_cfg = match structural {
        Some((c, t)) => {
            for (k, v) in t {
                tensors.insert(format!("structural.{k}"), v);
            }
            Some(c)
        }
        None => None,
    };
    let enc_cfg = NavEncoderConfig {
        scene_clip: clip_ref.to_string(),
        scene_clip_hash: alldaynav_models::nav::features::file_hash(
            &clip_dir.join("model.safetensors"),
        )?,
        semantic_dim: cfg.semantic_dim,
        structural: structural_cfg,
    };
    candle_core::safetensors::save(&tensors, out.join("model.safetensors"))?;
    let json = serde_json::to_string_pretty(&enc_cfg)?;
    std::fs::write(out.join("config.json"), json + "\n")
        .map_err(|e| NavError::io(&out.join("config.json"), e))?;
    Ok(enc_cfg)
}
