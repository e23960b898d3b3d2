//! Frozen frame features of the navigation policy: the paper's two encoder roles, CPU-sized.
//!
//! - **Semantic** (the paper's SigLIP): SceneClip's image tower, kept as its 8 x 6 grid of
//!   128 channels before pooling, projected onto its first `semantic_dim` principal
//!   components (whitened: unit variance each), fitted once on generated scenes.
//! - **Structural** (the paper's DINOv2): [`crate::nav::structural::StructNet`], a small CNN
//!   trained once on generated scenes to see geometry (depth to the nearest obstacle per
//!   image column, and the relative pose of two views).
//!
//! Per frame: `grid_w x grid_h` cells of `semantic_dim + structural_dim` numbers, and
//! SceneClip's unit embedding (what the reward, keyframes and dedup compare). Computed once
//! per frame and kept in the lake's `features` table, quantised to one signed byte per number
//! ([`quantise`]); the trainable policy reads them from there.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::nav::structural::{StructNet, StructNetConfig};
use crate::scene_clip::ImageTower;
use crate::{HfFolder, ModelError, SceneClipConfig};

/// The shipped encoder folder.
pub const NAV_ENCODER_DIR: &str = "data_samples/models/nav-encoder";

/// Whitened features are clamped to this many standard deviations before quantising.
pub const QUANT_RANGE: f32 = 4.0;

/// The encoder's settings, `config.json` of its folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NavEncoderConfig {
    /// The SceneClip folder whose image tower is the semantic encoder, relative to this
    /// folder or absolute.
    pub scene_clip: String,
    /// Hash of that folder's weights when the projection was fitted: another SceneClip gives
    /// other channels, so loading refuses it.
    pub scene_clip_hash: String,
    /// Principal components kept of the tower's channels.
    pub semantic_dim: usize,
    /// The structural CNN (`None`: semantic features only).
    pub structural: Option<StructNetConfig>,
}

impl NavEncoderConfig {
    pub fn cell_dim(&self) -> usize {
        self.semantic_dim + self.structural.as_ref().map_or(0, |s| s.out_dim)
    }
}

/// One frame's features.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFeatures {
    /// `cells x cell_dim`, row-major by cell (row 0 at the top of the image, columns left
    /// to right), semantic numbers first in each cell.
    pub cells: Vec<f32>,
    /// SceneClip's unit image embedding.
    pub embedding: Vec<f32>,
}

/// The frozen encoder.
#[derive(Debug)]
pub struct NavEncoder {
    cfg: NavEncoderConfig,
    clip_cfg: SceneClipConfig,
    tower: ImageTower,
    /// (128, semantic_dim): whitened principal directions as columns.
    components: Tensor,
    /// (128,): the channels' mean.
    mean: Tensor,
    structural: Option<StructNet>,
    device: Device,
    name: String,
    hash: String,
    dir: PathBuf,
}

/// A short content hash of a file (hex of the first 8 bytes of its SHA-256).
pub fn file_hash(path: &Path) -> Result<String, ModelError> {
    use sha2::Digest;
    let bytes = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
    let digest = sha2::Sha256::digest(&bytes);
    Ok(digest[..8].iter().map(|b| format!("{b:02x}")).collect())
}

impl NavEncoder {
    pub fn default_dir() -> PathBuf {
        if let Some(d) = std::env::var_os("ALLDAYNAV_NAV_ENCODER") {
            return d.into();
        }
        crate::repo_root().join(NAV_ENCODER_DIR)
    }

    /// Loads an encoder folder (`config.json`, `model.safetensors`) and the SceneClip folder
    /// it names.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let folder = HfFolder::open(
            dir,
            "make it with `scripts/recipes/nav-encoder.sh` (the repository ships one in \
             data_samples/models/nav-encoder)",
        )?;
        let cfg: NavEncoderConfig = folder.config()?;
        let clip_dir = {
            let p = Path::new(&cfg.scene_clip);
            if p.is_absolute() { p.to_path_buf() } else { dir.join(p) }
        };
        let clip_hash = file_hash(&clip_dir.join("model.safetensors"))?;
        if clip_hash != cfg.scene_clip_hash {
            return Err(ModelError::Invalid {
                path: dir.display().to_string(),
                reason: format!(
                    "its semantic projection was fitted on SceneClip weights {} but {} holds {}; \
                     fit it again with `alldaynav features fit`",
                    cfg.scene_clip_hash,
                    clip_dir.display(),
                    clip_hash
                ),
            });
        }
        let clip_folder = HfFolder::open(&clip_dir, "the encoder's SceneClip folder")?;
        let clip_cfg: SceneClipConfig = clip_folder.config()?;
        let clip_vb = clip_folder.weights(DType::F32, device)?;
        let tower = ImageTower::new(&clip_cfg, clip_vb.pp("image"))?;
        let vb = folder.weights(DType::F32, device)?;
        let c = clip_cfg.channels[2];
        let components = vb.get((c, cfg.semantic_dim), "semantic.components")?;
        let mean = vb.get(c, "semantic.mean")?;
        let structural = match &cfg.structural {
            Some(s) => Some(StructNet::new(s, vb.pp("structural"))?),
            None => None,
        };
        let hash = file_hash(&dir.join("model.safetensors"))?;
        let mut encoder = Self::from_parts(
            cfg,
            clip_cfg,
            tower,
            components,
            mean,
            structural,
            format!("{hash}+{clip_hash}"),
        );
        encoder.dir = dir.to_path_buf();
        Ok(encoder)
    }

    /// Assembles an encoder from parts (the fitting job, tests).
    pub fn from_parts(
        cfg: NavEncoderConfig,
        clip_cfg: SceneClipConfig,
        tower: ImageTower,
        components: Tensor,
        mean: Tensor,
        structural: Option<StructNet>,
        hash: String,
    ) -> Self {
        let device = components.device().clone();
        Self {
            name: format!(
                "nav-encoder-{}x{}",
                cfg.semantic_dim,
                cfg.structural.as_ref().map_or(0, |s| s.out_dim)
            ),
            cfg,
            clip_cfg,
            tower,
            components,
            mean,
            structural,
            device,
            hash,
            dir: PathBuf::new(),
        }
    }

    pub fn config(&self) -> &NavEncoderConfig {
        &self.cfg
    }

    /// `nav-encoder-<semantic>x<structural>`: what the `features` table records.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Hash of the encoder's weights and its SceneClip's, for lineage and the check that a
    /// frame's stored features came from this encoder.
    pub fn hash(&self) -> &str {
        &self.hash
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn grid_w(&self) -> usize {
        self.clip_cfg.image_width as usize / 16
    }

    pub fn grid_h(&self) -> usize {
        self.clip_cfg.image_height as usize / 16
    }

    pub fn cells(&self) -> usize {
        self.grid_w() * self.grid_h()
    }

    pub fn cell_dim(&self) -> usize {
        self.cfg.cell_dim()
    }

    /// SceneClip's raw grid (B, H, W, 128) and unit embeddings (B, 256) of a batch of frames.
    pub fn clip_grid(&self, images: &[&RgbImage]) -> Result<(Tensor, Tensor), ModelError> {
        let x = crate::image_prep::batch_nhwc(
            images,
            self.clip_cfg.image_width,
            self.clip_cfg.image_height,
            &self.device,
        )?;
        let grid = self.tower.feature_map(&x)?;
        let emb = crate::scene_clip::normalise_rows(&self.tower.embed_grid(&grid)?)?;
        Ok((grid, emb))
    }

    /// The features of a batch of frames.
    pub fn encode(&self, images: &[&RgbImage]) -> Result<Vec<FrameFeatures>, ModelError> {
        let (grid, emb) = self.clip_grid(images)?;
        let (b, h, w, c) = grid.dims4()?;
        let flat = grid.reshape((b * h * w, c))?;
        let sem = flat.broadcast_sub(&self.mean)?.matmul(&self.components)?;
        let cells = match &self.structural {
            Some(s) => {
                let x = crate::image_prep::batch_nhwc(
                    images,
                    self.clip_cfg.image_width,
                    self.clip_cfg.image_height,
                    &self.device,
                )?;
                let st = s.features(&x)?; // (B, H, W, out_dim)
                let st = st.reshape((b * h * w, ()))?;
                Tensor::cat(&[&sem, &st], 1)?
            }
            None => sem,
        };
        let d = cells.dim(1)?;
        let cells = cells.reshape((b, h * w * d))?.to_vec2::<f32>()?;
        let emb = emb.to_vec2::<f32>()?;
        Ok(cells
            .into_iter()
            .zip(emb)
            .map(|(cells, embedding)| FrameFeatures { cells, embedding })
            .collect())
    }
}

impl NavEncoder {
    /// The structural encoder's predicted range per depth column (metres, left to right) from
    /// a frame's cells ([`FrameFeatures::cells`]); `None` without a structural encoder.
    pub fn predicted_ranges(&self, cells: &[f32]) -> Result<Option<Vec<f32>>, ModelError> {
        let Some(s) = &self.structural else { return Ok(None) };
        let (gw, gh, d) = (self.grid_w(), self.grid_h(), self.cell_dim());
        let sem = self.cfg.semantic_dim;
        let st: Vec<f32> = cells.chunks_exact(d).flat_map(|c| c[sem..].iter().copied()).collect();
        let x = Tensor::from_vec(st, (1, gh, gw, d - sem), &self.device)?;
        let ln = s.depth(&x)?.flatten_all()?.to_vec1::<f32>()?;
        Ok(Some(ln.into_iter().map(f32::exp).collect()))
    }

    /// Columns of [`Self::predicted_ranges`].
    pub fn range_columns(&self) -> usize {
        self.structural.as_ref().map_or(0, |s| s.config().depth_columns)
    }
}

/// Fits the semantic projection: the principal directions of SceneClip's grid channels over
/// `grids` (rows of 128 channels, one per cell), whitened so each kept component has unit
/// variance. Returns (components (c, dim) as a row-major buffer, mean (c)).
pub fn fit_semantic_projection(rows: &[f32], channels: usize, dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = rows.len() / channels;
    let mut mean = vec![0f64; channels];
    for r in rows.chunks_exact(channels) {
        for (m, v) in mean.iter_mut().zip(r) {
            *m += *v as f64;
        }
    }
    mean.iter_mut().for_each(|m| *m /= n.max(1) as f64);
    let mut cov = vec![0f64; channels * channels];
    for r in rows.chunks_exact(channels) {
        let centred: Vec<f64> = r.iter().zip(&mean).map(|(v, m)| *v as f64 - m).collect();
        for i in 0..channels {
            let ci = centred[i];
            if ci == 0.0 {
                continue;
            }
            let row = &mut cov[i * channels..(i + 1) * channels];
            for (c, cj) in row.iter_mut().zip(&centred) {
                *c += ci * cj;
            }
        }
    }
    cov.iter_mut().for_each(|c| *c /= (n.max(2) - 1) as f64);
    let (values, vectors) = symmetric_eigen(&cov, channels);
    // Largest first.
    let mut order: Vec<usize> = (0..channels).collect();
    order.sort_by(|a, b| values[*b].total_cmp(&values[*a]).then(a.cmp(b)));
    let mut components = vec![0f32; channels * dim];
    for (k, &e) in order.iter().take(dim).enumerate() {
        let scale = 1.0 / values[e].max(1e-8).sqrt();
        // A deterministic sign: the largest entry positive.
        let col: Vec<f64> = (0..channels).map(|i| vectors[i * channels + e]).collect();
        let big = col.iter().copied().max_by(|a, b| a.abs().total_cmp(&b.abs())).unwrap_or(1.0);
        let sign = if big < 0.0 { -1.0 } else { 1.0 };
        for i in 0..channels {
            components[i * dim + k] = (col[i] * scale * sign) as f32;
        }
    }
    (components, mean.into_iter().map(|m| m as f32).collect())
}

/// Eigenvalues and eigenvectors (as columns of a row-major n x n matrix) of a symmetric
/// matrix, by cyclic Jacobi rotations (n is 128 here: a few sweeps of 8,000 rotations).
pub fn symmetric_eigen(a: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut a = a.to_vec();
    let mut v = vec![0f64; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    for _sweep in 0..50 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |j| *j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * n + j].powi(2))
            .sum();
        if off < 1e-18 {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq.abs() < 1e-30 {
                    continue;
                }
                let theta = (a[q * n + q] - a[p * n + p]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let akp = a[k * n + p];
                    let akq = a[k * n + q];
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let apk = a[p * n + k];
                    let aqk = a[q * n + k];
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
                for k in 0..n {
                    let vkp = v[k * n + p];
                    let vkq = v[k * n + q];
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ((0..n).map(|i| a[i * n + i]).collect(), v)
}

/// Features to one signed byte each: clamped to +-[`QUANT_RANGE`], 127 steps a side.
pub fn quantise(v: &[f32]) -> Vec<u8> {
    v.iter()
        .map(|x| {
            let q = (x.clamp(-QUANT_RANGE, QUANT_RANGE) / QUANT_RANGE * 127.0).round() as i8;
            q as u8
        })
        .collect()
}

/// The inverse of [`quantise`] (up to its rounding).
pub fn dequantise(q: &[u8]) -> Vec<f32> {
    q.iter().map(|b| (*b as i8) as f32 * (QUANT_RANGE / 127.0)).collect()
}

/// Dequantises into `out` (the trainer's hot path).
pub fn dequantise_into(q: &[u8], out: &mut [f32]) {
    for (o, b) in out.iter_mut().zip(q) {
        *o = (*b as i8) as f32 * (QUANT_RANGE / 127.0);
    }
}
