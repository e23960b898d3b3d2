//! The feature policy as one thing to load and drive: the frozen [`NavEncoder`] and the
//! trainable [`NavNet`] from a checkpoint folder (`config.json`, `model.safetensors`).

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::nav::controller::{Controller, ControllerConfig, Perception};
use crate::nav::features::{FrameFeatures, NavEncoder};
use crate::nav::net::{NavNet, NavNetConfig};
use crate::nav::session::{NavDecision, NavSession};
use crate::{HfFolder, ModelError};

/// The shipped feature policy.
pub const NAV_POLICY_DIR: &str = "data_samples/models/nav-policy";

/// How the policy turns the net's outputs into motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Drive {
    /// The net's categorical head picks a motion primitive (end to end).
    Head,
    /// The controller: the net's perception (goal pose, stop, predicted ranges) into an
    /// episode map and goal belief, frontier exploration and path following.
    Controller(ControllerConfig),
}

impl Default for Drive {
    fn default() -> Self {
        Self::Controller(ControllerConfig::default())
    }
}

/// `config.json` of a feature-policy checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NavPolicyConfig {
    pub net: NavNetConfig,
    #[serde(default)]
    pub drive: Drive,
    /// The encoder whose features the net was trained on ([`NavEncoder::name`], `hash`).
    pub encoder_name: String,
    pub encoder_hash: String,
}

/// Encoder and net.
#[derive(Debug)]
pub struct NavPolicy {
    pub config: NavPolicyConfig,
    pub net: NavNet,
    pub encoder: NavEncoder,
    pub dir: PathBuf,
}

impl NavPolicy {
    pub fn default_dir() -> PathBuf {
        if let Some(d) = std::env::var_os("ALLDAYNAV_NAV_POLICY") {
            return d.into();
        }
        crate::repo_root().join(NAV_POLICY_DIR)
    }

    /// Loads a checkpoint folder with the encoder it was trained on (`encoder`), refusing an
    /// encoder whose hash differs.
    pub fn load(dir: &Path, encoder: NavEncoder) -> Result<Self, ModelError> {
        let folder = HfFolder::open(
            dir,
            "train one with `alldaynav nav train --out DIR` or scripts/recipes/nav.sh (the repository ships one in \
             data_samples/models/nav-policy)",
        )?;
        let config: NavPolicyConfig = folder.config()?;
        if config.encoder_hash != encoder.hash() {
            return Err(ModelError::Invalid {
                path: dir.display().to_string(),
                reason: format!(
                    "it was trained on features of encoder {} ({}), not of {} ({}) at {}",
                    config.encoder_name,
                    config.encoder_hash,
                    encoder.name(),
                    encoder.hash(),
                    encoder.dir().display()
                ),
            });
        }
        let vb = folder.weights(DType::F32, encoder.device())?;
        let net = NavNet::new(&config.net, vb).map_err(|e| ModelError::Invalid {
            path: dir.display().to_string(),
            reason: format!("weights do not match config.json: {e}"),
        })?;
        Ok(Self { config, net, encoder, dir: dir.to_path_buf() })
    }

    /// Loads `dir` with the default encoder folder.
    pub fn load_default_encoder(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let encoder = NavEncoder::load(&NavEncoder::default_dir(), device)?;
        Self::load(dir, encoder)
    }

    /// A freshly initialised net (seeded by the var map's draws) for `encoder`.
    pub fn fresh(cfg: NavNetConfig, encoder: NavEncoder) -> Result<(Self, VarMap), ModelError> {
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, encoder.device());
        let net = NavNet::new(&cfg, vb)?;
        let config = NavPolicyConfig {
            net: cfg,
            drive: Drive::default(),
            encoder_name: encoder.name().to_string(),
            encoder_hash: encoder.hash().to_string(),
        };
        Ok((Self { config, net, encoder, dir: PathBuf::new() }, vars))
    }

    /// An episode towards `goal`.
    pub fn session(&self, goal: &RgbImage) -> Result<NavPolicySession<'_>, ModelError> {
        let FrameFeatures { cells: goal_cells, embedding: goal_embedding } =
            self.encoder.encode(&[goal])?.remove(0);
        let controller = match &self.config.drive {
            Drive::Head => None,
            Drive::Controller(c) => {
                if self.encoder.range_columns() == 0 {
                    return Err(ModelError::Invalid {
                        path: self.dir.display().to_string(),
                        reason: "its controller needs predicted ranges, and the encoder has no structural CNN".into(),
                    });
                }
                let controller =
                    Controller::new(c.clone(), 120.0, 128, self.encoder.range_columns());
                Some(match &c.scan_match {
                    Some(_) => controller.with_goal_scan(
                        self.encoder.predicted_ranges(&goal_cells)?.unwrap_or_default(),
                    ),
                    None => controller,
                })
            }
        };
        Ok(NavPolicySession {
            policy: self,
            session: NavSession::new(&self.net, &goal_cells)?,
            goal_embedding,
            controller,
            stop_threshold: None,
        })
    }
}

/// One episode of the policy on raw frames.
#[derive(Debug)]
pub struct NavPolicySession<'a> {
    policy: &'a NavPolicy,
    session: NavSession<'a>,
    /// SceneClip's unit embedding of the goal image (the controller's similarity detector).
    goal_embedding: Vec<f32>,
    controller: Option<Controller>,
    stop_threshold: Option<f32>,
}

impl NavPolicySession<'_> {
    pub fn with_stop_threshold(mut self, t: f32) -> Self {
        self.session = self.session.with_stop_threshold(t);
        self.stop_threshold = Some(t);
        self
    }

    /// The controller, when the policy drives through one.
    pub fn controller(&self) -> Option<&Controller> {
        self.controller.as_ref()
    }

    /// Encodes the frame and decides; call [`Self::advance`] after the environment's step.
    pub fn decide(&mut self, frame: &RgbImage) -> Result<NavDecision, ModelError> {
        let f = self.policy.encoder.encode(&[frame])?.remove(0);
        self.decide_features(&f.cells, Some(&f.embedding))
    }

    /// Decides on features computed elsewhere (the explorer encodes once for memory and
    /// policy): the frame's cells and, where the caller has it, its SceneClip embedding (the
    /// controller's similarity detector; without one it decides on the stop head alone).
    pub fn decide_features(
        &mut self,
        cells: &[f32],
        embedding: Option<&[f32]>,
    ) -> Result<NavDecision, ModelError> {
        let mut d = self.session.decide(cells)?;
        if let Some(c) = self.controller.as_mut() {
            let ranges = self.policy.encoder.predicted_ranges(cells)?.unwrap_or_default();
            let pose = self.session.pose();
            let bumped = self.session.last_move().and_then(|(w, collided)| {
                (collided && w[0].hypot(w[1]) > 1e-3).then(|| pose[2] + w[1].atan2(w[0]))
            });
            let mut p = Perception {
                visible_probability: d.visible_probability,
                goal_pose: d.goal_pose,
                distance_m: d.distance_m,
                stop_probability: d.stop_probability,
                ranges,
                goal_similarity: embedding
                    .map(|e| crate::embedder::cosine(e, &self.goal_embedding)),
            };
            if let Some(t) = self.stop_threshold {
                // The controller stops at its own threshold: move this one onto its scale.
                let c_t = match &self.policy.config.drive {
                    Drive::Controller(cfg) => cfg.stop_threshold,
                    Drive::Head => 0.5,
                };
                p.stop_probability = if d.stop_probability >= t {
                    c_t.max(d.stop_probability)
                } else {
                    d.stop_probability.min(c_t * 0.999)
                };
            }
            d.action = c.step(pose, bumped, &p);
        }
        Ok(d)
    }

    pub fn advance(&mut self, executed: &alldaynav_sim::env::Action, collided: bool) {
        self.session.advance(executed, collided);
    }
}
