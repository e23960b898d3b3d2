//! `alldaynav train embedder`: trains SceneClip, the built-in image-text embedder, on
//! simulator renders of generated scenes (never the evaluation scenes S1-S5, large or
//! dynamic: `training_scene` excludes their fingerprints) paired with their ground-truth
//! captions.
//!
//! The loss, top to bottom:
//! - CLIP's symmetric contrastive loss between every view and every caption in the batch,
//!   with soft targets: two views whose canonical captions are equal are both positives (the
//!   text cannot tell them apart, so neither is a negative);
//! - an image-image InfoNCE between each view and a second view from a pose jittered by a
//!   few centimetres and degrees, which teaches the image tower that nearby views are close
//!   (what reward similarity and keyframe change need) and far ones are not.
//!
//! The text tower (all-MiniLM-L6-v2) is frozen, so each caption is encoded once up front.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use alldaynav_models::scene_clip::normalise_rows;
use alldaynav_models::vlm::caption_from_meta;
use alldaynav_models::{MiniLm, SceneClip, SceneClipConfig};
use alldaynav_sim::generate::training_scene;
use alldaynav_sim::{SimConfig, Simulator};
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::JobError;

/// Every hyperparameter of the embedder training, with the defaults that made the shipped
/// weights. Saved, resolved, in `training.json` next to them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainEmbedderConfig {
    /// Root seed: scenes' poses, caption phrasings, initial weights, batch order.
    pub seed: u64,
    /// Generated training scenes `train:first_scene_seed ..`.
    pub scenes: u64,
    pub first_scene_seed: u64,
    /// Anchor views per scene (each also gets a jittered second view).
    pub views_per_scene: usize,
    /// Held-out generated scenes for the recall check after each epoch.
    pub holdout_scenes: u64,
    pub holdout_first_seed: u64,
    pub holdout_views_per_scene: usize,
    /// The second view: position within +-jitter_m, heading within +-jitter_deg.
    pub jitter_m: f32,
    pub jitter_deg: f32,
    pub epochs: usize,
    /// Anchors per step (2x as many images).
    pub batch: usize,
    pub lr: f64,
    pub min_lr_ratio: f64,
    pub warmup_steps: usize,
    pub weight_decay: f64,
    /// Weight of the image-image term.
    pub image_image_weight: f64,
    pub model: SceneClipConfig,
}

impl Default for TrainEmbedderConfig {
    fn default() -> Self {
        Self {
            seed: 11,
            scenes: 24,
            first_scene_seed: 1000,
            views_per_scene: 256,
            holdout_scenes: 2,
            holdout_first_seed: 9000,
            holdout_views_per_scene: 100,
            jitter_m: 0.15,
            jitter_deg: 8.0,
            epochs: 8,
            batch: 64,
            lr: 2e-3,
            min_lr_ratio: 0.05,
            warmup_steps: 50,
            weight_decay: 0.05,
            image_image_weight: 1.0,
            model: SceneClipConfig::default(),
        }
    }
}

/// One rendered view with its caption.
pub struct View {
    pub rgb: Vec<u8>,
    pub pose: [f32; 3],
    /// A caption in one of the built-in VLM's phrasings (drawn at random).
    pub caption: String,
    /// The canonical caption (phrasing 0): equal keys are the same content.
    pub key: String,
}

/// Renders `n` random views of `scene` (seeded), each optionally with a jittered partner.
pub fn render_views(
    sim: &Simulator,
    n: usize,
    jitter: Option<(f32, f32)>,
    rng: &mut ChaCha8Rng,
) -> Vec<(View, Option<View>)> {
    let view = |pose: [f32; 3], rng: &mut ChaCha8Rng| {
        let (frame, meta) = sim.render_at(pose, true);
        let meta = meta.unwrap_or_else(|| unreachable!("render_at(.., true) returns metadata"));
        View {
            rgb: frame.rgb,
            pose,
            caption: caption_from_meta(&meta, rng.random()),
            key: caption_from_meta(&meta, 0),
        }
    };
    (0..n)
        .map(|_| {
            let pose = sim.random_pose(rng);
            let a = view(pose, rng);
            let b = jitter.map(|(m, deg)| {
                let mut p = [
                    pose[0] + rng.random_range(-m..=m),
                    pose[1] + rng.random_range(-m..=m),
                    pose[2] + rng.random_range(-deg..=deg).to_radians(),
                ];
                if !sim.grid().is_passable(p[0], p[1]) {
                    p[0] = pose[0];
                    p[1] = pose[1];
                }
                view(p, rng)
            });
            (a, b)
        })
        .collect()
}

/// Figures of one training run (also in `training.json`).
#[derive(Debug, Clone, Serialize)]
pub struct TrainEmbedderSummary {
    pub images: usize,
    pub unique_captions: usize,
    pub steps: usize,
    pub seconds_rendering: f64,
    pub seconds_encoding_text: f64,
    pub seconds_training: f64,
    /// Mean loss per epoch.
    pub epoch_loss: Vec<f64>,
    /// Held-out text-to-image recall@1 / @5 after each epoch.
    pub holdout_recall_at_1: Vec<f64>,
    pub holdout_recall_at_5: Vec<f64>,
    pub out: PathBuf,
}

/// The training job.
pub struct TrainEmbedderJob {
    pub cfg: TrainEmbedderConfig,
    pub out: PathBuf,
}

fn images_tensor(views: &[&View], cfg: &SceneClipConfig, dev: &Device) -> Result<Tensor, JobError> {
    let (w, h) = (cfg.image_width as usize, cfg.image_height as usize);
    let mut data = Vec::with_capacity(views.len() * w * h * 3);
    for v in views {
        if v.rgb.len() != w * h * 3 {
            return Err(JobError::Config(format!(
                "renders are {} bytes, SceneClip expects {w}x{h} RGB; set the camera to {w}x{h}",
                v.rgb.len()
            )));
        }
        data.extend(v.rgb.iter().map(|b| *b as f32 / 255.0));
    }
    Ok(Tensor::from_vec(data, (views.len(), h, w, 3), dev)?)
}

/// Mean over rows of the cross-entropy between softmax(logits) and row-stochastic targets.
fn soft_cross_entropy(logits: &Tensor, targets: &Tensor) -> candle_core::Result<Tensor> {
    let ls = candle_nn::ops::log_softmax(logits, 1)?;
    (ls * targets)?.sum(1)?.neg()?.mean(0)
}

/// Row-normalised "same key" matrix.
fn same_key_targets(keys: &[u32], dev: &Device) -> candle_core::Result<Tensor> {
    let n = keys.len();
    let mut t = vec![0f32; n * n];
    for i in 0..n {
        let count = keys.iter().filter(|k| **k == keys[i]).count() as f32;
        for j in 0..n {
            if keys[i] == keys[j] {
                t[i * n + j] = 1.0 / count;
            }
        }
    }
    Tensor::from_vec(t, (n, n), dev)
}

/// Text-to-image recall@1 and @5 within each group of views: the query is a view's
/// canonical caption; a hit is any image of the same content among the top k.
pub fn recall_at(
    image_emb: &[Vec<f32>],
    text_emb: &[Vec<f32>],
    keys: &[String],
    groups: &[std::ops::Range<usize>],
) -> (f64, f64) {
    let (mut r1, mut r5, mut n) = (0usize, 0usize, 0usize);
    for g in groups {
        for q in g.clone() {
            let mut scored: Vec<(f32, usize)> = g
                .clone()
                .map(|i| (alldaynav_models::cosine(&text_emb[q], &image_emb[i]), i))
                .collect();
            scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            let hit = |k: usize| scored.iter().take(k).any(|(_, i)| keys[*i] == keys[q]);
            r1 += hit(1) as usize;
            r5 += hit(5) as usize;
            n += 1;
        }
    }
    (r1 as f64 / n.max(1) as f64, r5 as f64 / n.max(1) as f64)
}

impl TrainEmbedderJob {
    pub fn run(&self, minilm: &MiniLm) -> Result<TrainEmbedderSummary, JobError> {
        crate::allocator::keep_freed_memory();
        let cfg = &self.cfg;
        let dev = Device::Cpu;
        if cfg.model.text_dim != minilm.hidden_size() {
            return Err(JobError::Config(format!(
                "model.text_dim {} does not match the text encoder ({} wide)",
                cfg.model.text_dim,
                minilm.hidden_size()
            )));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);

        // 1. Render the training and held-out views.
        let t0 = Instant::now();
        let bar = crate::progress::bar(cfg.scenes + cfg.holdout_scenes, "rendering scenes");
        let mut pairs: Vec<(View, View)> = Vec::new();
        for s in 0..cfg.scenes {
            let sim =
                Simulator::new(training_scene(cfg.first_scene_seed + s), SimConfig::default())?;
            for (a, b) in render_views(
                &sim,
                cfg.views_per_scene,
                Some((cfg.jitter_m, cfg.jitter_deg)),
                &mut rng,
            ) {
                pairs.push((a, b.unwrap_or_else(|| unreachable!("jitter was given"))));
            }
            bar.inc(1);
        }
        let mut holdout: Vec<View> = Vec::new();
        let mut groups = Vec::new();
        for s in 0..cfg.holdout_scenes {
            let sim =
                Simulator::new(training_scene(cfg.holdout_first_seed + s), SimConfig::default())?;
            let start = holdout.len();
            holdout.extend(
                render_views(&sim, cfg.holdout_views_per_scene, None, &mut rng)
                    .into_iter()
                    .map(|(a, _)| a),
            );
            groups.push(start..holdout.len());
            bar.inc(1);
        }
        bar.finish_and_clear();
        let seconds_rendering = t0.elapsed().as_secs_f64();

        // 2. Encode every distinct caption once with the frozen text tower.
        let t1 = Instant::now();
        let mut captions: Vec<&str> = pairs
            .iter()
            .flat_map(|(a, b)| [a.caption.as_str(), b.caption.as_str()])
            .chain(holdout.iter().map(|v| v.key.as_str()))
            .collect();
        captions.sort_unstable();
        captions.dedup();
        let caption_index: BTreeMap<&str, usize> =
            captions.iter().enumerate().map(|(i, c)| (*c, i)).collect();
        let mut text_rows: Vec<Tensor> = Vec::new();
        let bar = crate::progress::bar(captions.len() as u64, "encoding captions (MiniLM)");
        // Similar lengths together: less padding.
        let mut by_len: Vec<usize> = (0..captions.len()).collect();
        by_len.sort_by_key(|i| (captions[*i].len(), *i));
        let mut encoded: Vec<Option<Tensor>> = vec![None; captions.len()];
        for chunk in by_len.chunks(64) {
            let texts: Vec<&str> = chunk.iter().map(|i| captions[*i]).collect();
            let enc = minilm.encode(&texts)?;
            for (k, i) in chunk.iter().enumerate() {
                encoded[*i] = Some(enc.get(k)?);
            }
            bar.inc(chunk.len() as u64);
        }
        bar.finish_and_clear();
        for e in encoded {
            text_rows.push(e.ok_or_else(|| JobError::Config("a caption was not encoded".into()))?);
        }
        let text_table = Tensor::stack(&text_rows, 0)?; // (captions, 384)
        let seconds_encoding_text = t1.elapsed().as_secs_f64();
        let mut key_ids: BTreeMap<&str, u32> = BTreeMap::new();
        for (a, b) in &pairs {
            for v in [a, b] {
                let next = key_ids.len() as u32;
                key_ids.entry(v.key.as_str()).or_insert(next);
            }
        }
        tracing::info!(
            images = pairs.len() * 2,
            captions = captions.len(),
            contents = key_ids.len(),
            seconds_rendering,
            seconds_encoding_text,
            "embedder training data ready"
        );

        // 3. Train.
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let model = SceneClip::new(&cfg.model, vb)?;
        // Seeded weights; the logit scale keeps its configured start.
        alldaynav_models::tiny::randomise(&varmap, cfg.seed, &["logit_scale"])?;
        let mut opt = AdamW::new(
            varmap.all_vars(),
            ParamsAdamW { lr: cfg.lr, weight_decay: cfg.weight_decay, ..Default::default() },
        )?;
        let steps_per_epoch = pairs.len() / cfg.batch.max(1);
        let total = steps_per_epoch * cfg.epochs;
        let t2 = Instant::now();
        let bar = crate::progress::bar(total as u64, "training SceneClip");
        let mut order: Vec<usize> = (0..pairs.len()).collect();
        let mut epoch_loss = Vec::new();
        let (mut recall1, mut recall5) = (Vec::new(), Vec::new());
        let eye = Tensor::eye(cfg.batch, DType::F32, &dev)?;
        let mut step = 0usize;
        for epoch in 0..cfg.epochs {
            order.shuffle(&mut rng);
            let mut sum = 0.0;
            for b in 0..steps_per_epoch {
                let idx = &order[b * cfg.batch..(b + 1) * cfg.batch];
                let views: Vec<&View> = idx
                    .iter()
                    .map(|i| &pairs[*i].0)
                    .chain(idx.iter().map(|i| &pairs[*i].1))
                    .collect();
                let x = images_tensor(&views, &cfg.model, &dev)?;
                let rows: Vec<u32> =
                    views.iter().map(|v| caption_index[v.caption.as_str()] as u32).collect();
                let txt = text_table.index_select(&Tensor::new(rows.as_slice(), &dev)?, 0)?;
                let keys: Vec<u32> = views.iter().map(|v| key_ids[v.key.as_str()]).collect();
                let targets = same_key_targets(&keys, &dev)?;

                let img = normalise_rows(&model.image_features(&x)?)?;
                let txt = normalise_rows(&model.text_features(&txt)?)?;
                let scale = model.logit_scale()?;
                let logits = img.matmul(&txt.t()?)?.broadcast_mul(&scale)?;
                let clip = ((soft_cross_entropy(&logits, &targets)?
                    + soft_cross_entropy(&logits.t()?, &targets.t()?)?)?
                    * 0.5)?;
                let a = img.narrow(0, 0, cfg.batch)?;
                let p = img.narrow(0, cfg.batch, cfg.batch)?;
                let lii = a.matmul(&p.t()?)?.broadcast_mul(&scale)?;
                let ii = ((soft_cross_entropy(&lii, &eye)?
                    + soft_cross_entropy(&lii.t()?, &eye)?)?
                    * 0.5)?;
                let loss = (clip + (ii * cfg.image_image_weight)?)?;

                let lr = lr_at(cfg, step, total);
                opt.set_learning_rate(lr);
                opt.backward_step(&loss)?;
                let l = loss.to_scalar::<f32>()? as f64;
                sum += l;
                step += 1;
                bar.inc(1);
                bar.set_message(format!("epoch {} loss {l:.3}", epoch + 1));
            }
            epoch_loss.push(sum / steps_per_epoch.max(1) as f64);
            let (r1, r5) =
                holdout_recall(&model, &holdout, &groups, &caption_index, &text_table, &dev)?;
            recall1.push(r1);
            recall5.push(r5);
            tracing::info!(
                epoch = epoch + 1,
                loss = epoch_loss[epoch],
                recall_at_1 = r1,
                recall_at_5 = r5,
                "epoch done"
            );
        }
        bar.finish_and_clear();
        let seconds_training = t2.elapsed().as_secs_f64();

        // 4. Write the model folder.
        std::fs::create_dir_all(&self.out).map_err(|e| io(&self.out, e))?;
        varmap.save(self.out.join("model.safetensors"))?;
        write_json(&self.out.join("config.json"), &cfg.model)?;
        let summary = TrainEmbedderSummary {
            images: pairs.len() * 2,
            unique_captions: captions.len(),
            steps: total,
            seconds_rendering,
            seconds_encoding_text,
            seconds_training,
            epoch_loss,
            holdout_recall_at_1: recall1,
            holdout_recall_at_5: recall5,
            out: self.out.clone(),
        };
        write_json(
            &self.out.join("training.json"),
            &serde_json::json!({
                "config": cfg,
                "text_encoder": minilm.dir().display().to_string(),
                "summary": summary,
            }),
        )?;
        Ok(summary)
    }
}

fn lr_at(cfg: &TrainEmbedderConfig, step: usize, total: usize) -> f64 {
    if step < cfg.warmup_steps {
        return cfg.lr * (step + 1) as f64 / cfg.warmup_steps as f64;
    }
    let t =
        (step - cfg.warmup_steps) as f64 / (total.saturating_sub(cfg.warmup_steps)).max(1) as f64;
    let min = cfg.lr * cfg.min_lr_ratio;
    min + 0.5 * (cfg.lr - min) * (1.0 + (std::f64::consts::PI * t).cos())
}

fn holdout_recall(
    model: &SceneClip,
    views: &[View],
    groups: &[std::ops::Range<usize>],
    caption_index: &BTreeMap<&str, usize>,
    text_table: &Tensor,
    dev: &Device,
) -> Result<(f64, f64), JobError> {
    if views.is_empty() {
        return Ok((0.0, 0.0));
    }
    let mut img = Vec::new();
    for chunk in views.chunks(64) {
        let refs: Vec<&View> = chunk.iter().collect();
        let x = images_tensor(&refs, model.config(), dev)?;
        img.extend(normalise_rows(&model.image_features(&x)?)?.to_vec2::<f32>()?);
    }
    let rows: Vec<u32> = views.iter().map(|v| caption_index[v.key.as_str()] as u32).collect();
    let txt = text_table.index_select(&Tensor::new(rows.as_slice(), dev)?, 0)?;
    let txt = normalise_rows(&model.text_features(&txt)?)?.to_vec2::<f32>()?;
    let keys: Vec<String> = views.iter().map(|v| v.key.clone()).collect();
    Ok(recall_at(&img, &txt, &keys, groups))
}

fn io(p: &Path, e: std::io::Error) -> JobError {
    JobError::Io { path: p.display().to_string(), source: e }
}

pub(crate) fn write_json(p: &Path, v: &impl Serialize) -> Result<(), JobError> {
    let text = serde_json::to_string_pretty(v)?;
    std::fs::write(p, text + "\n").map_err(|e| io(p, e))
}
