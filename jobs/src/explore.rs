//! `ExploreJob`: self-instructed exploration in the built-in simulator, with the memory
//! updated online. Per episode: a self-instruction round when one is due, one instruction of
//! the latest round, its goal by the hybrid retriever (memory first, gallery fallback), the
//! walk, then the episode's keyframes offered to the memory. Episode rows record the
//! instruction, goal source, goal id, confidence and fallback reason.
//!
//! Who walks ([`Actor`]):
//! - **the policy** (the paper's explorer): it gets the goal *image* (the memory entry's or
//!   gallery item's image; for an episode with no round yet, the view of a random object,
//!   stored as an observation `<episode>-goal`, step -1) and acts until it stops or the step
//!   cap; every step is a `transitions` row whose rewards the reward model computes as the
//!   episode goes (`reward::EpisodeReward`: the embedder's cosine of each new frame to the goal
//!   image, the same numbers `alldaynav reward` gives), with `policy_version` the acting
//!   checkpoint's;
//! - **the simulator's expert** (`Actor::Expert`, to build a memory fast): to the memory
//!   entry's pose for a memory goal, for a gallery goal to the nearest (geodesic) object of
//!   the category the gallery image shows, and to a random object (`goal_source =
//!   exploration`) with no round yet; it writes frames, not transitions;
//! - **the lifelong explorer** (`Actor::Learning`, [`crate::lifelong`]): the policy, taking
//!   up the optimiser process's newest checkpoint before each episode (in lock-step mode
//!   waiting for it). With `resume` a run in the lake continues where it stopped.
//!
//! Per episode the frames, transitions and memory decisions are committed first and the
//! `episodes` row last, so a complete episode is one with a row.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use alldaynav_lake::{BufferedWriter, CommitPolicy, Lake, Scan, WriteContext};
use alldaynav_models::ImageTextEmbedder;
use alldaynav_models::policy::VlaPolicy;
use alldaynav_models::vlm::Vlm;
use alldaynav_schemas::{EpisodeRow, ObservationRow, RunRow, TransitionRow};
use alldaynav_sim::env::{Environment, EpisodeSpec, GroundTruth, MAX_STEPS};
use alldaynav_sim::expert::ExpertConfig;
use alldaynav_sim::{SimConfig, Simulator};
use arrow_array::cast::AsArray;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tracing::{info, warn};

use crate::JobError;
use crate::gallery::{default_gallery_dir, ensure_gallery, read_gallery};
use crate::goal::{GoalConfig, GoalSource, HybridGoalRetriever, MemorySnapshot};
use crate::memory::{Candidate, KeyframeSelector, MemoryConfig, MemoryUpdateJob, keyframe_row};
use crate::object_map::{ObjectMap, ObjectMapConfig};
use crate::reward::{EpisodeReward, RewardConfig};
use crate::self_instruction::{SelfInstructionConfig, SelfInstructionJob};
use crate::sim_episodes::{
    EpisodeGoal, EpisodeStart, episode_row, expert_walk, frame_row, sim_run_row,
};
use crate::walker::{GoalPolicy, GoalSession, WithBumpRecovery};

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
    /// The reward model of the policy's steps.
    pub reward: RewardConfig,
    /// `false` is the paper's "no self-instruction" ablation: no rounds are written and every
    /// episode's goal is a random object's view (random goal sampling).
    pub self_instruction: bool,
    /// The explicit-map baseline: instructions are grounded in an object map of the run's
    /// frames ([`crate::object_map`]) instead of the memory (which is still built, for the
    /// self-instruction rounds).
    pub object_map: Option<ObjectMapConfig>,
    /// Not in the paper: the policy's walks behind a [`crate::sim_episodes::BumpRecovery`]
    /// reflex (after a collision, 2-5 steps of turning in place). On issue 7's protocol it
    /// doubled the shipped policy's SR (0.04 to 0.08; BENCHMARKS.md, "A bump reflex").
    pub bump_recovery: bool,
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
            reward: RewardConfig::default(),
            self_instruction: true,
            object_map: None,
            bump_recovery: false,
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
    /// The policy's steps written as transitions, and its stops the reward model calls a
    /// success.
    pub transitions: u64,
    pub reward_successes: u32,
    /// Ground-truth successes (stopped at the goal pose).
    pub successes: u32,
}

/// Who walks an episode.
#[derive(Clone, Copy)]
pub enum Actor<'a> {
    /// The simulator's shortest-path expert (frames only).
    Expert,
    /// A fixed policy (the VLA policy or the feature policy), `version` its checkpoint
    /// version (recorded in `policy_version`).
    Policy { policy: &'a dyn GoalPolicy, version: i64 },
    /// The lifelong explorer: the policy the optimiser process publishes, taken up between
    /// episodes.
    Learning(Following<'a>),
}

/// Where the lifelong explorer gets its policy.
#[derive(Clone, Copy)]
pub struct Following<'a> {
    /// The policy before the optimiser's first checkpoint (version 0).
    pub initial: &'a dyn GoalPolicy,
    /// Take up the optimiser's checkpoints (of the VLA policy or the feature policy);
    /// `false` walks `initial` all run.
    pub takes_checkpoints: bool,
    /// Where the checkpoints it takes up are loaded.
    pub device: &'a candle_core::Device,
    /// The optimiser's training run: its newest `kind = policy` checkpoint is the one to act
    /// with.
    pub optimiser_run: &'a str,
    /// The folder lake's root (checkpoint paths are relative to it).
    pub lake_dir: &'a Path,
    /// Lock-step (deterministic) mode: before each episode wait for a checkpoint that owes
    /// no update for the explorer's transitions so far (one per this many). `None` is the
    /// paper's asynchronous mode: act with whatever checkpoint is newest.
    pub lockstep_update_every: Option<u64>,
    pub poll: Duration,
    /// The loop's evaluation points by episode count (`LifelongConfig::eval_at_episodes`):
    /// once that many episodes are complete, the explorer waits for the run to be scored
    /// there, so the point scores the memory and scene of that episode, not of whichever the
    /// explorer reached while the evaluation ran.
    pub holds: Option<EvaluationHolds<'a>>,
}

/// Where the lifelong explorer waits for its supervisor's evaluations.
#[derive(Debug, Clone, Copy)]
pub struct EvaluationHolds<'a> {
    /// Episode counts, any order.
    pub points: &'a [u64],
    /// The run's report folder, where the supervisor writes [`evaluated_file`]s.
    pub dir: &'a Path,
}

/// The file that says the run was scored with `point` episodes complete (the supervisor
/// writes it after the evaluation, the explorer waits for it).
pub fn evaluated_file(dir: &Path, point: u64) -> PathBuf {
    dir.join(format!("evaluated-ep{point:04}"))
}

/// Waits while a point of `holds` is reached (as many episodes complete in the lake) and its
/// [`evaluated_file`] is not there yet.
pub async fn wait_for_evaluations(
    lake: &Lake,
    run_id: &str,
    holds: EvaluationHolds<'_>,
    poll: Duration,
) -> Result<(), JobError> {
    let pending: Vec<u64> =
        holds.points.iter().copied().filter(|&p| !evaluated_file(holds.dir, p).exists()).collect();
    if pending.is_empty() {
        return Ok(());
    }
    let completed = crate::lifelong::run_episodes(lake, run_id).await?.len() as u64;
    for p in pending.into_iter().filter(|&p| p <= completed) {
        info!(point = p, completed, "explore: waiting for the evaluation at this episode count");
        while !evaluated_file(holds.dir, p).exists() {
            tokio::time::sleep(poll).await;
        }
    }
    Ok(())
}

/// The goal a walk is scored against: `pose`, or the nearest cell the simulator can reach when
/// `pose` is off its main component (only a scene's change moves one there: a memory or map
/// view taken where an object now stands), so runs that never meet one are unchanged.
pub(crate) fn reachable_goal(sim: &Simulator, pose: [f32; 3], walk: &str, goal: &str) -> [f32; 3] {
    let reachable = sim.nearest_reachable(pose);
    if reachable != pose {
        warn!(
            walk,
            goal,
            from = ?pose,
            to = ?reachable,
            "the goal's pose is not reachable; the walk is scored at the nearest reachable cell"
        );
    }
    reachable
}

/// The job.
pub struct ExploreJob<'a> {
    pub config: ExploreConfig,
    pub embedder: &'a dyn ImageTextEmbedder,
    pub vlm: &'a dyn Vlm,
    pub actor: Actor<'a>,
    /// Continue the run when the lake has it (with the same config, the episode target
    /// aside): from the episode after the last one begun, the memory, the self-instruction
    /// rounds and the clock as the lake has them. An episode cut off by a crash keeps what it
    /// committed and gets no `episodes` row (its index is skipped).
    pub resume: bool,
    /// Begin no episode after this moment.
    pub deadline: Option<Instant>,
}

/// Where a run continues: the next episode index, the run's clock and its transitions.
struct ResumePoint {
    first_episode: u32,
    clock: i64,
    transitions: u64,
}

/// Each episode's randomness comes from (seed, episode), so a resumed run draws what an
/// uninterrupted one would.
fn episode_rng(seed: u64, ep: u32) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(ep as u64 + 1);
    rng
}

impl ExploreJob<'_> {
    pub async fn run(&self, lake: &Lake) -> Result<ExploreSummary, JobError> {
        let cfg = &self.config;
        let file = alldaynav_sim::scenes::load(&cfg.scene)?;
        let mut sim = Simulator::new(file, cfg.sim)?;
        let writer = format!("{}/explorer", cfg.run_id);
        // Held to the end: a second explorer of this run would number the same episodes.
        let _lease = lake
            .lease_run_within(
                &cfg.run_id,
                alldaynav_lake::WriterRole::Explorer,
                alldaynav_lake::LEASE_PATIENCE,
            )
            .await?;
        refuse_memory_of_another_scene(lake, &sim.scene().name).await?;
        let at = self.resume_point(lake).await?;
        let ResumePoint { first_episode, clock, transitions: mut transitions_total } = match at {
            Some(r) => {
                info!(run = %cfg.run_id, episode = r.first_episode, "resuming exploration");
                r
            }
            None => {
                lake.append(
                    &[sim_run_row(
                        &cfg.run_id,
                        "explore",
                        cfg.seed,
                        serde_json::to_string(cfg)?,
                        &sim,
                    )],
                    &WriteContext::new("explore", &writer).with_params(cfg),
                )
                .await?;
                ResumePoint { first_episode: 0, clock: 0, transitions: 0 }
            }
        };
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
        let mut tr_writer =
            BufferedWriter::<TransitionRow>::new(WriteContext::new("explore", &writer), policy);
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
        // The explicit-map baseline's map, rebuilt from the run's frames so far (a resumed
        // run continues with the same map).
        let mut object_map = match cfg.object_map {
            Some(c) => Some(ObjectMap::from_run(lake, &cfg.run_id, &sim, c).await?),
            None => None,
        };
        let expert = ExpertConfig::default();
        let mut summary = ExploreSummary::default();
        let mut gap = clock;
        let mut following: Option<(Box<dyn GoalPolicy>, i64)> = None;
        let todo = cfg.episodes.saturating_sub(first_episode);
        let bar = crate::progress::bar(todo as u64, "explore (episodes)");
        for ep in first_episode..cfg.episodes {
            if self.deadline.is_some_and(|d| Instant::now() >= d) {
                info!(episode = ep, "explore: deadline reached");
                break;
            }
            if let Actor::Learning(f) = self.actor {
                // The optimiser finds its data boundary by episode id, which sorts by index
                // up to 9,999 (`-ep%04d`).
                if ep >= 10_000 {
                    info!(
                        "explore: a lifelong run holds at most 10,000 episodes; start a new run id"
                    );
                    break;
                }
                if let Some(h) = f.holds {
                    wait_for_evaluations(lake, &cfg.run_id, h, f.poll).await?;
                }
                follow_checkpoint_with(lake, &f, transitions_total, &mut following, |row| {
                    crate::checkpoints::load_checkpoint_goal_policy(row, f.lake_dir, f.device)
                })
                .await?;
            }
            let (acting, version) = match (self.actor, &following) {
                (Actor::Expert, _) => (None, 0),
                (Actor::Policy { policy, version }, _) => (Some(policy), version),
                (Actor::Learning(_), Some((p, v))) => (Some(p.as_ref()), *v),
                (Actor::Learning(f), None) => (Some(f.initial), 0),
            };
            let mut rng = episode_rng(cfg.seed, ep);
            sim.set_episode(ep)?;
            let episode_id = format!("{}-ep{ep:04}", cfg.run_id);
            let snapshot = MemorySnapshot::read(lake, None).await?;
            if cfg.self_instruction && instructions.due(ep as u64, snapshot.entries.len() as u64) {
                instructions.run_round(lake, self.vlm, ep as u64).await?;
                summary.rounds += 1;
            }
            let start = sim.random_pose(&mut rng);
            let now = gap + sim.elapsed_micros();
            // The instruction and its goal; before any round, a random object.
            let instruction =
                if cfg.self_instruction { instructions.sample(&mut rng).cloned() } else { None };
            let (goal_pose, row_goal) = match &instruction {
                None => {
                    summary.exploration_goals += 1;
                    let k = rng.random_range(0..sim.scene().objects.len());
                    let vp = sim.viewpoint(k).ok_or_else(|| no_viewpoint(&sim, k))?;
                    let id = sim.scene().objects[k].id.clone();
                    ([vp.x, vp.y, vp.yaw], ("exploration".to_string(), id, None, None))
                }
                Some(ins) => {
                    // Without cross-episode memory the episode's memory is empty when its
                    // goal is chosen, so grounding falls back to the gallery.
                    let grounding = if cfg.memory.clear_each_episode {
                        &MemorySnapshot { version: snapshot.version, entries: Vec::new() }
                    } else {
                        &snapshot
                    };
                    let g = match &mut object_map {
                        Some(m) => {
                            // The draw the hybrid retriever makes, so the RNG stream is the same.
                            let _: f32 = rng.random();
                            m.choose(lake, self.embedder, &ins.text).await?
                        }
                        None => retriever.choose(&ins.text, grounding, now, &mut rng).await?,
                    };
                    let pose = match g.source {
                        GoalSource::Memory | GoalSource::Map => {
                            summary.memory_goals += 1;
                            g.pose.ok_or_else(|| {
                                JobError::Config(format!(
                                    "{} goal `{}` has no pose",
                                    g.source.as_str(),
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
            let goal_pose = reachable_goal(&sim, goal_pose, &format!("episode {ep}"), &row_goal.1);
            let mut obs = sim.reset(&EpisodeSpec {
                start,
                goal: Some(goal_pose),
                episode_index: ep,
                max_steps: cfg.max_steps,
            })?;
            let started = gap + obs.t_micros;
            let (goal_source, goal_id, confidence, fallback_reason) = row_goal;
            let (frames, transitions) = match acting {
                None => (
                    expert_walk(&mut sim, &expert, &cfg.run_id, &episode_id, &mut obs, gap)?.frames,
                    Vec::new(),
                ),
                Some(policy) => {
                    let (goal_img, goal_ref, goal_row) = self
                        .goal_image(lake, &sim, &goal_source, &goal_id, goal_pose, &episode_id)
                        .await?;
                    let walk = PolicyWalk {
                        policy,
                        version,
                        embedder: self.embedder,
                        reward: &cfg.reward,
                        run_id: &cfg.run_id,
                        episode_id: &episode_id,
                        goal_id: &goal_ref,
                        // Drawn only when on, so that runs without it draw what they did.
                        bump_recovery: cfg.bump_recovery.then(|| rng.random()),
                    };
                    let (mut f, t) = walk.run(&mut sim, &goal_img, &mut obs, gap)?;
                    summary.transitions += t.len() as u64;
                    summary.reward_successes += t.iter().filter(|t| t.success).count() as u32;
                    if let Some(g) = goal_row {
                        f.insert(0, g);
                    }
                    (f, t)
                }
            };
            summary.frames += frames.iter().filter(|f| f.step >= 0).count() as u64;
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
                version,
            );
            let success = episode.success;
            summary.successes += u32::from(success);
            transitions_total += transitions.len() as u64;
            // Frames, transitions and the memory's decisions first (each decision refers to
            // committed observations), the episode row last: it marks the episode complete,
            // which is what the optimiser and a resumed explorer go by.
            for f in &frames {
                obs_writer.push(lake, f.clone()).await?;
            }
            obs_writer.flush(lake).await?;
            for t in transitions {
                tr_writer.push(lake, t).await?;
            }
            tr_writer.flush(lake).await?;
            if let Some(m) = &mut object_map {
                m.observe_frames(&sim, &frames);
            }
            offer_keyframes(&mut memory, &cfg.memory, self.embedder, Some(&sim), frames).await?;
            memory.flush().await?;
            ep_writer.push(lake, episode).await?;
            ep_writer.flush(lake).await?;
            gap += 1_000_000;
            summary.episodes += 1;
            bar.inc(1);
            info!(episode = ep, success, policy_version = version, "explore episode");
        }
        bar.finish_and_clear();
        summary.memory_entries = lake.count_rows("memory", None).await?;
        Ok(summary)
    }

    /// Where an existing run continues, or `None` for a new run; a run that exists is
    /// refused unless `resume` is set and it was made with the same config.
    async fn resume_point(&self, lake: &Lake) -> Result<Option<ResumePoint>, JobError> {
        let cfg = &self.config;
        let esc = alldaynav_lake::sql_string(&cfg.run_id);
        let runs: Vec<RunRow> =
            lake.read(None, &Scan::default().filter(format!("run_id = {esc}"))).await?;
        let Some(run) = runs.into_iter().next() else { return Ok(None) };
        if !self.resume {
            return Err(JobError::Config(format!(
                "run `{}` is already in the lake; give another --run",
                cfg.run_id
            )));
        }
        let mut made_with: ExploreConfig = serde_json::from_str(&run.config_json)?;
        made_with.episodes = cfg.episodes;
        if &made_with != cfg {
            return Err(JobError::Config(format!(
                "run `{}` was made with another config; resume it with the same config or start a new run",
                cfg.run_id
            )));
        }
        let (next, clock) = episodes_begun(lake, &cfg.run_id).await?;
        let filter = format!("run_id = {esc}");
        let transitions = lake.count_rows_where("transitions", None, &filter).await?;
        // Frames are stamped `gap + simulated time`; a fresh simulator's time starts at 0.
        Ok(Some(ResumePoint { first_episode: next, clock: clock + 1_000_000, transitions }))
    }
}

impl ExploreJob<'_> {
    /// The goal image the policy gets, the id its transitions name, and (for an exploration
    /// goal, which has no image in the lake) the rendered view as an observation row.
    async fn goal_image(
        &self,
        lake: &Lake,
        sim: &Simulator,
        source: &str,
        goal_id: &str,
        pose: [f32; 3],
        episode_id: &str,
    ) -> Result<(image::RgbImage, String, Option<ObservationRow>), JobError> {
        if source == "exploration" {
            let (frame, _) = sim.render_at(pose, false);
            let obs = alldaynav_sim::env::Observation {
                frame,
                step: 0,
                t_micros: sim.elapsed_micros(),
                collision: false,
            };
            let mut row = frame_row(&self.config.run_id, episode_id, &obs, pose, 0)?;
            row.obs_id = format!("{episode_id}-goal");
            row.step = -1;
            // The stored (JPEG) image, so a later scoring of the run sees the same goal.
            let img = decode_row(&row)?;
            return Ok((img, row.obs_id.clone(), Some(row)));
        }
        let snap = lake.snapshot().await?;
        let wanted = std::collections::BTreeSet::from([goal_id.to_string()]);
        let mut images = crate::reward::images_by_id(lake, &snap, &[], &wanted).await?;
        let img = images.remove(goal_id).expect("images_by_id returns what is wanted");
        Ok((img, goal_id.to_string(), None))
    }
}

/// Where a run's episodes stand in the lake: the index after every episode begun (one cut
/// off by a crash has frames but no `episodes` row) and the time of the run's last frame.
pub async fn episodes_begun(lake: &Lake, run_id: &str) -> Result<(u32, i64), JobError> {
    let filter = format!("run_id = {}", alldaynav_lake::sql_string(run_id));
    let batches = lake
        .scan(
            "observations",
            None,
            &Scan::default().filter(filter.clone()).columns(&["episode_id", "t"]),
        )
        .await?;
    let mut next = 0u32;
    let mut clock = 0i64;
    for b in &batches {
        let ids = b.column(0).as_string::<i32>();
        let ts = b.column(1).as_primitive::<arrow_array::types::TimestampMicrosecondType>();
        for i in 0..b.num_rows() {
            if let Some(k) = crate::sim_episodes::episode_index(ids.value(i)) {
                next = next.max(k + 1);
            }
            clock = clock.max(ts.value(i));
        }
    }
    let episodes: Vec<EpisodeRow> = lake.read(None, &Scan::default().filter(filter)).await?;
    next = next.max(episodes.iter().map(|e| e.index as u32 + 1).max().unwrap_or(0));
    Ok((next, clock))
}

/// An episode's keyframe candidates to the memory, as the memory build does: every
/// `capture_every`-th frame whose embedding changed enough. `sim` gives the built-in VLM the
/// render metadata of each frame's pose (simulator frames only).
pub async fn offer_keyframes(
    memory: &mut MemoryUpdateJob<'_>,
    cfg: &MemoryConfig,
    embedder: &dyn ImageTextEmbedder,
    sim: Option<&Simulator>,
    frames: Vec<ObservationRow>,
) -> Result<(), JobError> {
    let mut selector = KeyframeSelector::new(cfg);
    // A rendered goal view (step -1) is not something the agent saw.
    for o in frames.into_iter().filter(|o| o.step >= 0) {
        if o.step % cfg.capture_every.max(1) != 0 {
            continue;
        }
        let e = embedder.embed_images(&[&decode_row(&o)?])?.pop().unwrap_or_default();
        let Some(change) = selector.offer(o.step, &e) else { continue };
        memory.keyframe(keyframe_row(&o, change, &e));
        let meta = match (sim, o.pose_x, o.pose_y, o.pose_yaw) {
            (Some(sim), Some(x), Some(y), Some(yaw)) => sim.render_at([x, y, yaw], true).1,
            _ => None,
        };
        memory.offer(Candidate { obs: o, embedding: e, meta }).await?;
    }
    Ok(())
}

/// One episode walked by the policy towards a goal image: the lifelong explorer's walk in the
/// simulator, and the robot bridge's over its [`Environment`].
pub struct PolicyWalk<'a> {
    pub policy: &'a dyn GoalPolicy,
    pub version: i64,
    pub embedder: &'a dyn ImageTextEmbedder,
    pub reward: &'a RewardConfig,
    pub run_id: &'a str,
    pub episode_id: &'a str,
    pub goal_id: &'a str,
    /// `Some(seed)`: behind a [`crate::sim_episodes::BumpRecovery`] reflex with that seed
    /// (`crate::walker::WithBumpRecovery`); the transitions hold the actions taken (the
    /// reflex's where it turned).
    pub bump_recovery: Option<u64>,
}

impl PolicyWalk<'_> {
    /// [`Self::run_env`] in the simulator, frames stamped with the true pose.
    pub(crate) fn run(
        &self,
        sim: &mut Simulator,
        goal: &image::RgbImage,
        obs: &mut alldaynav_sim::Observation,
        clock: i64,
    ) -> Result<(Vec<ObservationRow>, Vec<TransitionRow>), JobError> {
        let (run_id, episode_id) = (self.run_id, self.episode_id);
        self.run_env(sim, goal, obs, &mut |sim: &Simulator, o| {
            frame_row(run_id, episode_id, o, sim.true_pose(), clock)
        })
    }

    /// Acts from `obs` until the policy stops or the episode ends: the frames (the first
    /// included, each made by `row`) and one transition per observed step with its rewards. A
    /// step the environment ended without an outcome is no transition.
    pub fn run_env<E: Environment + ?Sized>(
        &self,
        env: &mut E,
        goal: &image::RgbImage,
        obs: &mut alldaynav_sim::Observation,
        row: &mut dyn FnMut(&E, &alldaynav_sim::Observation) -> Result<ObservationRow, JobError>,
    ) -> Result<(Vec<ObservationRow>, Vec<TransitionRow>), JobError> {
        let session = self.policy.begin(goal)?;
        let mut session: Box<dyn GoalSession + '_> = match self.bump_recovery {
            Some(seed) => Box::new(WithBumpRecovery::new(session, seed)),
            None => session,
        };
        let goal_e = self.embedder.embed_images(&[goal])?.pop().unwrap_or_default();
        let mut reward = EpisodeReward::new(self.reward);
        let mut frames = vec![row(env, obs)?];
        let mut transitions = Vec::new();
        loop {
            let action = session.act(&obs.frame.to_image())?;
            let out = env.step(&action)?;
            session.executed(&action, out.collision);
            if out.ended_without_outcome {
                return Ok((frames, transitions));
            }
            *obs = out.observation;
            let next = row(env, obs)?;
            // The reward model scores the frame as stored (JPEG), as `alldaynav reward` does.
            let e = self.embedder.embed_images(&[&decode_row(&next)?])?.pop().unwrap_or_default();
            let sim_t = alldaynav_models::cosine(&e, &goal_e);
            let parts = reward.step(sim_t, action.stop, out.collision);
            let last = frames.last().expect("the first frame");
            let mut t = crate::pretrain_data::transition(
                last,
                &next,
                self.goal_id,
                &action,
                out.done,
                parts.succeeded,
            );
            parts.record(&mut t, sim_t);
            t.collision = out.collision;
            t.policy_version = self.version;
            transitions.push(t);
            frames.push(next);
            if out.done {
                return Ok((frames, transitions));
            }
        }
    }
}

fn decode_row(o: &ObservationRow) -> Result<image::RgbImage, JobError> {
    crate::reward::decode(&o.image, &o.obs_id)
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
pub(crate) fn nearest_of_category(
    sim: &Simulator,
    category: &str,
    from: [f32; 3],
) -> Option<[f32; 3]> {
    sim.nearest_viewpoint(from, |k, _| sim.scene().objects[k].category.name == category)
}

/// Before an episode of the lifelong explorer: the optimiser's newest policy checkpoint,
/// loaded when it is newer than `current`; in lock-step mode first waits until that
/// checkpoint covers every update owed for `transitions`.
pub async fn follow_checkpoint(
    lake: &Lake,
    f: &Following<'_>,
    transitions: u64,
    current: &mut Option<(VlaPolicy, i64)>,
) -> Result<(), JobError> {
    follow_checkpoint_with(lake, f, transitions, current, |row| {
        crate::checkpoints::load_checkpoint_policy(row, f.lake_dir, f.device)
    })
    .await
}

/// [`follow_checkpoint`] for any policy kind, loaded by `load` (the explorer's: the VLA
/// policy or the feature policy, by the row, [`crate::checkpoints::load_checkpoint_goal_policy`]).
pub async fn follow_checkpoint_with<P>(
    lake: &Lake,
    f: &Following<'_>,
    transitions: u64,
    current: &mut Option<(P, i64)>,
    load: impl Fn(&alldaynav_schemas::CheckpointRow) -> Result<P, JobError>,
) -> Result<(), JobError> {
    if !f.takes_checkpoints {
        return Ok(());
    }
    let owed = f.lockstep_update_every.map_or(0, |u| transitions / u.max(1));
    let mut waited = false;
    let row = loop {
        let row = crate::checkpoints::latest_policy_checkpoint(lake, f.optimiser_run).await?;
        let covered =
            row.as_ref().map_or(0, |r| crate::checkpoints::round_updates(&r.metrics_json));
        if covered >= owed {
            break row;
        }
        if !waited {
            info!(owed, covered, "explore: waiting for the optimiser (lock-step)");
            waited = true;
        }
        tokio::time::sleep(f.poll).await;
    };
    let Some(row) = row else { return Ok(()) };
    if current.as_ref().is_some_and(|(_, v)| *v >= row.version) {
        return Ok(());
    }
    let p = load(&row)?;
    info!(checkpoint = %row.checkpoint_id, version = row.version, "explore: acting with a new checkpoint");
    *current = Some((p, row.version));
    Ok(())
}

/// The memory is one place's: a lake whose memory holds keyframes that runs in another
/// simulated scene inserted is refused, since their captions would ground instructions to
/// poses of that scene (memory from logs without a scene does not count).
async fn refuse_memory_of_another_scene(lake: &Lake, scene: &str) -> Result<(), JobError> {
    let runs: Vec<RunRow> = lake.read(None, &Scan::default()).await?;
    let others: Vec<&RunRow> =
        runs.iter().filter(|r| r.scene.as_deref().is_some_and(|s| s != scene)).collect();
    if others.is_empty() {
        return Ok(());
    }
    let ids: Vec<String> = others.iter().map(|r| r.run_id.clone()).collect();
    let filter = format!("kind = 'insert' AND run_id IN ({})", alldaynav_lake::sql_strings(&ids));
    let mut inserted: Vec<alldaynav_schemas::MemoryEventRow> =
        lake.read(None, &Scan::default().filter(filter)).await?;
    inserted.sort_by(|a, b| a.run_id.cmp(&b.run_id));
    let Some(first) = inserted.first() else { return Ok(()) };
    let theirs = others.iter().find(|r| r.run_id == first.run_id).and_then(|r| r.scene.clone());
    Err(JobError::Config(format!(
        "explore: the lake's memory holds keyframes of scene {} (run `{}`), and memory is one \
         place's; explore {scene} in another lake (--lake)",
        theirs.unwrap_or_default(),
        first.run_id
    )))
}
