//! `ExploreJob`: self-instructed exploration in the built-in simulator, with the memory
//! updated online. Per episode: a self-instruction round when one is due, one instruction of
//! the latest round, its goal by the hybrid retriever (memory first, gallery fallback), the
//! walk, then the episode's keyframes offered to the memory. Episode rows record the
//! instruction, goal source, goal id, confidence and fallback reason.
//!
//! Until the learned policy exists (the policy and lifelong-loop issues) the simulator's
//! expert walks to the goal: to the memory entry's pose for a memory goal, and for a gallery
//! goal to the nearest (geodesic) object of the category the gallery image shows; an
//! episode with no round yet (empty memory) walks to a random object (`goal_source =
//! exploration`). The expert stands in for the policy only; grounding is the real thing.

use alldaynav_lake::{BufferedWriter, CommitPolicy, Lake, WriteContext};
use alldaynav_models::ImageTextEmbedder;
use alldaynav_models::vlm::Vlm;
use alldaynav_schemas::{EpisodeRow, ObservationRow, RunRow};
use alldaynav_sim::env::{Environment, EpisodeSpec, MAX_STEPS};
use alldaynav_sim::expert::ExpertConfig;
use alldaynav_sim::{SimConfig, Simulator};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::JobError;
use crate::gallery::{default_gallery_dir, ensure_gallery, read_gallery};
use crate::goal::{GoalConfig, GoalSource, HybridGoalRetriever, MemorySnapshot};
use crate::memory::{Candidate, KeyframeSelector, MemoryConfig, MemoryUpdateJob, keyframe_row};
use crate::self_instruction::{SelfInstructionConfig, SelfInstructionJob};
use crate::sim_episodes::{EpisodeGoal, EpisodeStart, episode_row, expert_walk, sim_run_row};

/// Every setting of an exploration run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExploreConfig {
    pub scene: String,
    pub episodes: u32,
    pub seed: u64,
    pub run_id: String,
    pub max_steps: u32,
    pub sim: SimConfig,
    pub memory: MemoryConfig,
    pub instructions: SelfInstructionConfig,
    pub goal: GoalConfig,
}

impl Default for ExploreConfig {
    fn default() -> Self {
        Self {
            scene: "S1".into(),
            episodes: 20,
            seed: 1,
            run_id: "explore".into(),
            max_steps: MAX_STEPS,
            sim: SimConfig::default(),
            memory: MemoryConfig::default(),
            instructions: SelfInstructionConfig::default(),
            goal: GoalConfig::default(),
        }
    }
}

/// What the run did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ExploreSummary {
    pub episodes: u32,
    pub frames: u64,
    pub rounds: i64,
    pub exploration_goals: u32,
    pub memory_goals: u32,
    pub gallery_goals: u32,
    pub memory_entries: u64,
}

/// The job.
pub struct ExploreJob<'a> {
    pub config: ExploreConfig,
    pub embedder: &'a dyn ImageTextEmbedder,
    pub vlm: &'a dyn Vlm,
}

impl ExploreJob<'_> {
    pub async fn run(&self, lake: &Lake) -> Result<ExploreSummary, JobError> {
        let cfg = &self.config;
        let file = alldaynav_sim::scenes::load(&cfg.scene)?;
        let mut sim = Simulator::new(file, cfg.sim)?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let writer = format!("{}/explorer", cfg.run_id);
        let esc = cfg.run_id.replace('\'', "''");
        if !lake
            .read::<RunRow>(
                None,
                &alldaynav_lake::Scan::default().filter(format!("run_id = '{esc}'")),
            )
            .await?
            .is_empty()
        {
            return Err(JobError::Config(format!(
                "run `{}` is already in the lake; give another --run",
                cfg.run_id
            )));
        }
        lake.append(
            &[sim_run_row(&cfg.run_id, "explore", cfg.seed, serde_json::to_string(cfg)?, &sim)],
            &WriteContext::new("explore", &writer).with_params(cfg),
        )
        .await?;
        ensure_gallery(lake, self.embedder).await?;
        let gallery_category: std::collections::BTreeMap<String, String> =
            read_gallery(&default_gallery_dir())?
                .into_iter()
                .map(|g| (g.gallery_id, g.category))
                .collect();
        let policy = CommitPolicy { max_rows: usize::MAX, ..Default::default() };
        let mut obs_writer =
            BufferedWriter::<ObservationRow>::new(WriteContext::new("explore", &writer), policy);
        let mut ep_writer =
            BufferedWriter::<EpisodeRow>::new(WriteContext::new("explore", &writer), policy);
        let mut memory = MemoryUpdateJob::new(
            lake,
            self.embedder,
            self.vlm,
            cfg.memory.clone(),
            format!("{}/memory", cfg.run_id),
        );
        let mut instructions =
            SelfInstructionJob::resume(lake, &cfg.run_id, cfg.instructions).await?;
        let retriever =
            HybridGoalRetriever { lake, vlm: self.vlm, embedder: self.embedder, config: cfg.goal };
        let expert = ExpertConfig::default();
        let mut summary = ExploreSummary::default();
        let mut gap = 0i64;
        let bar = crate::progress::bar(cfg.episodes as u64, "explore (episodes)");
        for ep in 0..cfg.episodes {
            sim.set_episode(ep)?;
            let episode_id = format!("{}-ep{ep:04}", cfg.run_id);
            let snapshot = MemorySnapshot::read(lake, None).await?;
            if instructions.due(ep as u64, snapshot.entries.len() as u64) {
                instructions.run_round(lake, self.vlm, ep as u64).await?;
                summary.rounds += 1;
            }
            let start = sim.random_pose(&mut rng);
            let now = gap + sim.elapsed_micros();
            // The instruction and its goal; before any round, a random object.
            let instruction = instructions.sample(&mut rng).cloned();
            let (goal_pose, row_goal) = match &instruction {
                None => {
                    summary.exploration_goals += 1;
                    let k = rng.random_range(0..sim.scene().objects.len());
                    let vp = sim.viewpoint(k).ok_or_else(|| no_viewpoint(&sim, k))?;
                    let id = sim.scene().objects[k].id.clone();
                    ([vp.x, vp.y, vp.yaw], ("exploration".to_string(), id, None, None))
                }
                Some(ins) => {
                    let g = retriever.choose(&ins.text, &snapshot, now, &mut rng).await?;
                    let pose = match g.source {
                        GoalSource::Memory => {
                            summary.memory_goals += 1;
                            g.pose.ok_or_else(|| {
                                JobError::Config(format!(
                                    "memory entry `{}` has no pose",
                                    g.goal_id
                                ))
                            })?
                        }
                        GoalSource::Gallery => {
                            summary.gallery_goals += 1;
                            let cat = gallery_category.get(&g.goal_id).cloned().unwrap_or_default();
                            nearest_of_category(&sim, &cat, start)
                                .unwrap_or_else(|| random_viewpoint(&sim, &mut rng))
                        }
                    };
                    (
                        pose,
                        (
                            g.source.as_str().to_string(),
                            g.goal_id,
                            g.confidence,
                            g.fallback_reason.map(|r| r.as_str().to_string()),
                        ),
                    )
                }
            };
            let mut obs = sim.reset(&EpisodeSpec {
                start,
                goal: Some(goal_pose),
                episode_index: ep,
                max_steps: cfg.max_steps,
            })?;
            let started = gap + obs.t_micros;
            let frames =
                expert_walk(&mut sim, &expert, &cfg.run_id, &episode_id, &mut obs, gap)?.frames;
            summary.frames += frames.len() as u64;
            let (goal_source, goal_id, confidence, fallback_reason) = row_goal;
            let episode = episode_row(
                &sim,
                EpisodeStart {
                    run_id: &cfg.run_id,
                    episode_id: &episode_id,
                    index: ep,
                    start,
                    started_at: started,
                },
                EpisodeGoal {
                    instruction_id: instruction.as_ref().map(|i| i.instruction_id.clone()),
                    instruction: instruction.as_ref().map(|i| i.text.clone()).unwrap_or_default(),
                    goal_source,
                    goal_id,
                    confidence,
                    fallback_reason,
                },
                obs.step,
                cfg.max_steps,
                0,
            );
            let success = episode.success;
            // Frames and the episode first, so every memory decision refers to committed
            // observations.
            for f in &frames {
                obs_writer.push(lake, f.clone()).await?;
            }
            obs_writer.flush(lake).await?;
            ep_writer.push(lake, episode).await?;
            ep_writer.flush(lake).await?;
            self.offer_keyframes(&mut memory, &sim, frames).await?;
            memory.flush().await?;
            gap += 1_000_000;
            bar.inc(1);
            info!(episode = ep, success, "explore episode");
        }
        bar.finish_and_clear();
        summary.episodes = cfg.episodes;
        summary.memory_entries = lake.count_rows("memory", None).await?;
        Ok(summary)
    }

    /// The episode's keyframe candidates to the memory, as the memory build does.
    async fn offer_keyframes(
        &self,
        memory: &mut MemoryUpdateJob<'_>,
        sim: &Simulator,
        frames: Vec<ObservationRow>,
    ) -> Result<(), JobError> {
        let mut selector = KeyframeSelector::new(&self.config.memory);
        for o in frames {
            if o.step % self.config.memory.capture_every.max(1) != 0 {
                continue;
            }
            let img = image::load_from_memory(&o.image)
                .map_err(|e| JobError::Image(format!("{}: {e}", o.obs_id)))?
                .to_rgb8();
            let e = self.embedder.embed_images(&[&img])?.pop().unwrap_or_default();
            let Some(change) = selector.offer(o.step, &e) else { continue };
            memory.keyframe(keyframe_row(&o, change, &e));
            let meta = match (o.pose_x, o.pose_y, o.pose_yaw) {
                (Some(x), Some(y), Some(yaw)) => sim.render_at([x, y, yaw], true).1,
                _ => None,
            };
            memory.offer(Candidate { obs: o, embedding: e, meta }).await?;
        }
        Ok(())
    }
}

fn no_viewpoint(sim: &Simulator, k: usize) -> JobError {
    JobError::Sim(alldaynav_sim::SimError::InvalidScene {
        item: sim.scene().objects[k].id.clone(),
        reason: "no viewpoint".into(),
    })
}

fn random_viewpoint(sim: &Simulator, rng: &mut ChaCha8Rng) -> [f32; 3] {
    crate::sim_episodes::random_object_view(sim, rng).1
}

/// The viewpoint of the object of `category` nearest to `from` by geodesic distance.
fn nearest_of_category(sim: &Simulator, category: &str, from: [f32; 3]) -> Option<[f32; 3]> {
    let field = sim.grid().distance_field([from[0], from[1]]);
    sim.scene()
        .objects
        .iter()
        .enumerate()
        .filter(|(_, o)| o.category.name == category)
        .filter_map(|(k, _)| sim.viewpoint(k))
        .filter_map(|vp| {
            let c = sim.grid().cell_of(vp.x, vp.y)?;
            Some((field[c], [vp.x, vp.y, vp.yaw]))
        })
        .filter(|(d, _)| d.is_finite())
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, p)| p)
}
