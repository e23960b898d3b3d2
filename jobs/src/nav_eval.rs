//! `HeldOutNavJob`: a policy on a scene's held-out instructions, the whole way the paper
//! evaluates (the lifelong loop's periodic evaluation):
//! instruction -> hybrid goal (the run's memory as it is now, gallery fallback) -> goal image
//! -> the policy from a fixed start -> scored.
//!
//! - **Starts** are fixed: instruction `i`'s start comes from (seed, scene, i) alone, so every
//!   checkpoint is scored from the same places.
//! - **SR by the reward model** (the paper's definition): stopped with the embedder's cosine
//!   of the last frame to the goal image at least `success_similarity` (0.75).
//! - **SR by ground truth**: stopped with the view in the instruction's goal region
//!   ([`GroundTruthScorer::hit`]: the target object in view, or inside the target room).
//! - **SPL**: ground-truth success times shortest / max(walked, shortest), the shortest path
//!   being the geodesic from the start to the retrieved goal's viewpoint (the held-out
//!   target itself may be a region with no single viewpoint).
//! - **Retrieval**: whether the chosen goal itself is right by ground truth (memory entry's
//!   pose, or the gallery image's category), for retrieval-aware SR.

use std::collections::BTreeMap;

use alldaynav_lake::{Lake, WriteContext};
use alldaynav_models::ImageTextEmbedder;
use alldaynav_models::vlm::Vlm;
use alldaynav_schemas::EvaluationRow;
use alldaynav_sim::env::{Environment, EpisodeSpec, GroundTruth};
use alldaynav_sim::{SimConfig, Simulator};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::JobError;
use crate::explore::{PolicyWalk, nearest_of_category};
use crate::gallery::{default_gallery_dir, read_gallery};
use crate::goal::{GoalConfig, GoalSource, HybridGoalRetriever, MemorySnapshot};
use crate::heldout::{GroundTruthScorer, InstructionSet};
use crate::object_map::{ObjectMap, ObjectMapConfig};
use crate::policy_eval::fnv;
use crate::reward::RewardConfig;

/// Every setting of a held-out evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HeldOutNavConfig {
    pub scene: String,
    /// The run whose memory grounds the instructions (and whose trajectory anchors the
    /// temporal ones).
    pub memory_run: String,
    /// Instructions evaluated: N of the set, taken in turn from each category
    /// ([`crate::heldout::across_categories`]); the whole set at its size.
    pub instructions: u32,
    /// The standard 100 or the complex ambiguous set.
    pub instruction_set: InstructionSet,
    pub seed: u64,
    /// The paper's 300-step cap.
    pub max_steps: u32,
    pub goal: GoalConfig,
    pub reward: RewardConfig,
    /// `false` for the "no cross-episode memory" ablation: an evaluation episode starts with
    /// an empty memory like any other, so every goal comes from the gallery.
    pub cross_episode_memory: bool,
    /// The explicit-map baseline: goals from the object map of `memory_run`'s frames
    /// instead of the memory.
    pub object_map: Option<ObjectMapConfig>,
    /// Not in the paper: the policy's walks behind a [`crate::sim_episodes::BumpRecovery`]
    /// reflex, as [`crate::explore::ExploreConfig::bump_recovery`] (the lifelong run passes
    /// its explorer's setting).
    pub bump_recovery: bool,
    /// Where each episode's goal image comes from: the run's own retrieval (the paper's
    /// figure), or a ground-truth view of the instruction's goal region (the policy alone,
    /// separating what the memory contributes from what the policy does).
    pub goal_images: GoalImages,
}

/// The goal images of a held-out evaluation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GoalImages {
    /// Instruction -> hybrid goal (memory, gallery fallback) -> its image.
    #[default]
    Retrieved,
    /// The render of the goal region's view nearest to the start
    /// ([`GroundTruthScorer::nearest_goal_view`]): evaluation-only ground truth, no
    /// retrieval. Instructions whose region has no view are left out (`episodes` counts
    /// the rest).
    GroundTruth,
}

impl GoalImages {
    /// The `method` of the evaluation rows: `base` for retrieved goals, `base-gt-goals` for
    /// ground-truth ones, so the two kinds of rows stand apart.
    pub fn method(self, base: &str) -> String {
        match self {
            Self::Retrieved => base.to_string(),
            Self::GroundTruth => format!("{base}-gt-goals"),
        }
    }
}

impl Default for HeldOutNavConfig {
    fn default() -> Self {
        Self {
            scene: "S1".into(),
            memory_run: "lifelong".into(),
            instructions: 100,
            instruction_set: InstructionSet::Standard,
            seed: 7,
            max_steps: 300,
            goal: GoalConfig::default(),
            reward: RewardConfig::default(),
            cross_episode_memory: true,
            object_map: None,
            bump_recovery: false,
            goal_images: GoalImages::Retrieved,
        }
    }
}

/// One held-out episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NavOutcome {
    pub instruction_id: String,
    pub category: String,
    pub goal_source: String,
    pub goal_id: String,
    pub retrieval_correct: bool,
    pub stopped: bool,
    pub success_reward: bool,
    pub success_gt: bool,
    pub spl: f32,
    pub length: u32,
    /// Where the episode failed, by evaluation-only ground truth: the largest pixel share of
    /// a target object in the goal image's view (object targets; 0 when none is in view).
    pub goal_target_share: Option<f32>,
    /// Geodesic metres from the start to the goal image's pose.
    pub start_to_goal_m: Option<f32>,
    /// Geodesic metres from where the episode ended to the goal image's pose.
    pub end_to_goal_m: Option<f32>,
    /// Frames of the walk whose view was in the instruction's goal region (0: never reached).
    pub frames_in_region: u32,
}

/// The scores of one checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NavScore {
    pub checkpoint: String,
    pub episodes: usize,
    pub sr_reward: f32,
    pub sr_gt: f32,
    /// Ground-truth success that also needed the retrieved goal to be right.
    pub sr_retrieval_aware: f32,
    pub retrieval_accuracy: f32,
    pub spl: f32,
    pub mean_length: f32,
    pub seconds: f64,
    /// The episode whose scene state was scored (the run's latest; in the dynamic scene,
    /// whether its change had happened).
    #[serde(default)]
    pub scene_episode: u32,
}

impl NavScore {
    fn of(checkpoint: &str, o: &[NavOutcome], seconds: f64, scene_episode: u32) -> Self {
        let n = o.len().max(1) as f32;
        let share = |f: &dyn Fn(&NavOutcome) -> bool| o.iter().filter(|x| f(x)).count() as f32 / n;
        Self {
            checkpoint: checkpoint.to_string(),
            episodes: o.len(),
            sr_reward: share(&|x| x.success_reward),
            sr_gt: share(&|x| x.success_gt),
            sr_retrieval_aware: share(&|x| x.success_gt && x.retrieval_correct),
            retrieval_accuracy: share(&|x| x.retrieval_correct),
            spl: o.iter().map(|x| x.spl).sum::<f32>() / n,
            mean_length: o.iter().map(|x| x.length as f32).sum::<f32>() / n,
            seconds,
            scene_episode,
        }
    }
}

/// The job.
pub struct HeldOutNavJob<'a> {
    pub config: HeldOutNavConfig,
    pub policy: &'a dyn crate::walker::GoalPolicy,
    /// The checkpoint id recorded with the rows.
    pub checkpoint: String,
    /// The `method` column of the rows (e.g. `lifelong`).
    pub method: String,
    pub embedder: &'a dyn ImageTextEmbedder,
    pub vlm: &'a dyn Vlm,
    /// Write one `evaluations` row per episode.
    pub write: bool,
}

impl HeldOutNavJob<'_> {
    pub async fn run(&self, lake: &Lake) -> Result<(NavScore, Vec<NavOutcome>), JobError> {
        let cfg = &self.config;
        let t0 = std::time::Instant::now();
        let file = alldaynav_sim::scenes::load(&cfg.scene)?;
        let set = cfg.instruction_set.build(&file)?;
        // A run with no frames yet (the start of a lifelong run) has no trajectory: temporal
        // instructions then have no right answer.
        let (trajectory, last_episode) =
            match crate::retrieval_eval::run_trajectory(lake, &cfg.memory_run).await {
                Ok(t) => t,
                Err(JobError::Config(_)) => (crate::heldout::Trajectory(Vec::new()), 0),
                Err(e) => return Err(e),
            };
        let now = trajectory.end().unwrap_or(0);
        let scorer = GroundTruthScorer::new(file.clone(), last_episode, trajectory, now)?;
        let mut sim = Simulator::new(file, SimConfig::default())?;
        sim.set_episode(last_episode)?;
        let mut memory = MemorySnapshot::read(lake, None).await?;
        if !cfg.cross_episode_memory {
            memory.entries.clear();
        }
        let retriever =
            HybridGoalRetriever { lake, vlm: self.vlm, embedder: self.embedder, config: cfg.goal };
        let categories: BTreeMap<String, String> = read_gallery(&default_gallery_dir())?
            .into_iter()
            .map(|g| (g.gallery_id, g.category))
            .collect();
        let mut object_map = match cfg.object_map {
            Some(c) => Some(ObjectMap::from_run(lake, &cfg.memory_run, &sim, c).await?),
            None => None,
        };
        let mut out = Vec::new();
        for (i, ins) in crate::heldout::across_categories(&set, cfg.instructions as usize) {
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ fnv(&cfg.scene));
            rng.set_stream(i as u64 + 1);
            let start = sim.random_pose(&mut rng);
            let (goal_pose, goal_img, goal_source, goal_id, retrieval_correct) = match cfg
                .goal_images
            {
                GoalImages::GroundTruth => {
                    let Some(p) = scorer.nearest_goal_view(&ins.target, start) else {
                        continue;
                    };
                    let goal_img = sim.render_at(p, false).0.to_image();
                    (p, goal_img, "ground_truth", format!("gt-{}", ins.instruction_id), true)
                }
                GoalImages::Retrieved => {
                    let g = match &mut object_map {
                        Some(m) => {
                            // The same RNG draw as the hybrid retriever's, so starts stay
                            // aligned.
                            let _: f32 = rand::Rng::random(&mut rng);
                            m.choose(lake, self.embedder, &ins.text).await?
                        }
                        None => retriever.choose(&ins.text, &memory, now, &mut rng).await?,
                    };
                    let (goal_pose, retrieval_correct) = match (g.source, g.pose) {
                        (GoalSource::Memory | GoalSource::Map, Some(p)) => {
                            (Some(p), scorer.hit(&ins.target, p))
                        }
                        _ => {
                            let cat = categories.get(&g.goal_id).map(String::as_str).unwrap_or("");
                            (
                                nearest_of_category(&sim, cat, start),
                                scorer.category_hit(&ins.target, cat),
                            )
                        }
                    };
                    let goal_pose = match goal_pose {
                        Some(p) => p,
                        None => crate::sim_episodes::random_object_view(&sim, &mut rng).1,
                    };
                    // The retrieval is still scored at the pose chosen.
                    let goal_pose = crate::explore::reachable_goal(
                        &sim,
                        goal_pose,
                        &format!("held-out {}", ins.instruction_id),
                        &g.goal_id,
                    );
                    let goal_img = crate::reward::decode(&g.image, &g.goal_id)?;
                    (goal_pose, goal_img, g.source.as_str(), g.goal_id, retrieval_correct)
                }
            };
            let mut obs = sim.reset(&EpisodeSpec {
                start,
                goal: Some(goal_pose),
                episode_index: last_episode,
                max_steps: cfg.max_steps,
            })?;
            let episode_id = format!("heldout-{}", ins.instruction_id);
            let walk = PolicyWalk {
                policy: self.policy,
                version: 0,
                embedder: self.embedder,
                reward: &cfg.reward,
                run_id: "heldout",
                episode_id: &episode_id,
                goal_id: &goal_id,
                bump_recovery: cfg.bump_recovery.then(|| rand::Rng::random(&mut rng)),
            };
            let (frames, transitions) = walk.run(&mut sim, &goal_img, &mut obs, 0)?;
            let last = transitions.last();
            let stopped = last.is_some_and(|t| t.stop);
            let success_gt = stopped && scorer.hit(&ins.target, sim.true_pose());
            let spl = match sim.shortest_path_length() {
                Some(l) if success_gt => l / l.max(sim.path_length()).max(1e-6),
                _ => 0.0,
            };
            let frames_in_region = frames
                .iter()
                .filter_map(|f| Some([f.pose_x?, f.pose_y?, f.pose_yaw?]))
                .filter(|&p| scorer.hit(&ins.target, p))
                .count() as u32;
            out.push(NavOutcome {
                instruction_id: ins.instruction_id.clone(),
                category: ins.category.clone(),
                goal_source: goal_source.into(),
                goal_id,
                retrieval_correct,
                stopped,
                success_reward: last.is_some_and(|t| t.success),
                success_gt,
                spl,
                length: obs.step,
                goal_target_share: scorer.target_share(&ins.target, goal_pose),
                start_to_goal_m: sim.shortest_path_length(),
                end_to_goal_m: sim.geodesic_to_goal(),
                frames_in_region,
            });
        }
        let score = NavScore::of(&self.checkpoint, &out, t0.elapsed().as_secs_f64(), last_episode);
        info!(checkpoint = %self.checkpoint, sr_gt = score.sr_gt, sr_reward = score.sr_reward, "held-out evaluation");
        if self.write && !out.is_empty() {
            let at = alldaynav_lake::now_micros();
            let rows: Vec<EvaluationRow> = out
                .iter()
                .map(|o| EvaluationRow {
                    evaluation_id: format!(
                        "{}-{}-{}-m{}",
                        self.method, self.checkpoint, o.instruction_id, memory.version
                    ),
                    checkpoint_id: self.checkpoint.clone(),
                    method: self.method.clone(),
                    scene: cfg.scene.clone(),
                    instruction_id: o.instruction_id.clone(),
                    success_reward: o.success_reward,
                    success_gt: o.success_gt,
                    spl: o.spl,
                    length: o.length as i64,
                    created_at: at,
                })
                .collect();
            // The same checkpoint against the same memory version is the same evaluation
            // point: a resumed run that scores it again keeps the rows it wrote first.
            let filter = format!(
                "checkpoint_id = {} AND method = {}",
                alldaynav_lake::sql_string(&self.checkpoint),
                alldaynav_lake::sql_string(&self.method)
            );
            let existing: std::collections::BTreeSet<String> = lake
                .read::<EvaluationRow>(None, &alldaynav_lake::Scan::default().filter(filter))
                .await?
                .into_iter()
                .map(|r| r.evaluation_id)
                .collect();
            let rows: Vec<EvaluationRow> =
                rows.into_iter().filter(|r| !existing.contains(&r.evaluation_id)).collect();
            if rows.is_empty() {
                info!(checkpoint = %self.checkpoint, "this evaluation point is in the lake already");
            } else {
                lake.append(&rows, &WriteContext::new("heldout_nav_eval", "eval").with_params(cfg))
                    .await?;
            }
        }
        Ok((score, out))
    }
}
