//! `PretrainDataJob`: the policy's pretraining data (DESIGN.md section 4, "Pretraining"), from
//! generated scenes only (never S1-S5, large or dynamic: `training_scene` redraws any scene
//! whose fingerprint is an evaluation scene's, and the job checks again).
//!
//! Per scene one run (`kind = pretrain`), per episode either
//! - an **expert** episode (share `expert_share`, 80%): the shortest-path expert from a random
//!   start to an object's goal view; or
//! - a **random walk** (20%): smooth random motion with the goal switched to another object
//!   every `goal_switch_every` steps; or
//! - with `rollout_policy`, a **policy rollout** (share `rollout_share`, drawn first): the
//!   policy drives from a start at most `rollout_max_start_m` from its goal, and every state
//!   it reaches is labelled by the expert (DAgger's data step: the recovery from the states
//!   the policy gets itself into, such as a wall at arm's length, which no expert path
//!   passes).
//!
//! Every frame is an `observations` row; every goal image is an observation too (step -1,
//! `<episode>-goal<k>`); every step a `transitions` row whose `action` is the **expert's
//! label** for that state and goal (for a random walk the executed motion was random, so the
//! labels teach recovery from states the expert never visits), `stop` the label's stop, and
//! `goal_id` the goal observation. Rewards are zero: these are supervised labels, not RL
//! experience (`policy_version = -1`). Episodes record `goal_source = expert | random_walk`.
//! The job ends by tagging the lake, so a pretraining run re-trains from that snapshot.

use alldaynav_lake::{BufferedWriter, CommitPolicy, Lake, WriteContext};
use alldaynav_schemas::{EpisodeRow, ObservationRow, TransitionRow, Waypoints};
use alldaynav_sim::env::{Action, Environment, EpisodeSpec, GroundTruth, WAYPOINTS};
use alldaynav_sim::expert::{ExpertConfig, expert_action};
use alldaynav_sim::{SimConfig, Simulator};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tracing::info;

use alldaynav_models::policy::{PolicySession, VlaPolicy, image_tensor, load_policy_dir};
use candle_core::Device;

use crate::JobError;
use crate::sim_episodes::{
    EpisodeGoal, EpisodeStart, decision_action, episode_row, frame_row, random_object_view,
    sim_run_row,
};

/// Every setting of the pretraining data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainDataConfig {
    /// Generated scenes `training_scene(first_scene_seed ..)`.
    pub first_scene_seed: u64,
    pub scenes: u64,
    pub episodes_per_scene: u32,
    /// Share of expert episodes (the paper's 80%); the rest are random walks.
    pub expert_share: f32,
    /// A random walk switches its goal every this many steps.
    pub goal_switch_every: u32,
    pub max_steps: u32,
    pub seed: u64,
    /// Runs are `<prefix>-<scene>`; the lake tag is `<prefix>`.
    pub prefix: String,
    /// The expert moves only towards waypoints within this many degrees of its heading and
    /// turns in place first otherwise (`null`: the holonomic expert, which also moves
    /// sideways and backwards, towards path points the camera cannot see).
    pub expert_face_within_deg: Option<f32>,
    /// `Some(metres)`: the pursuit expert, which steers towards the furthest point of its
    /// shortest path within this arc that it can see (`ExpertConfig::lookahead_m`), with
    /// turns that follow the path's bends; `null`: the per-cell path follower, whose turns
    /// zigzag from cell to cell.
    pub expert_lookahead_m: Option<f32>,
    /// A policy folder (`config.json`, `model.safetensors`) whose rollouts are labelled by the
    /// expert (`null`: none).
    pub rollout_policy: Option<String>,
    /// Share of episodes that are policy rollouts (needs `rollout_policy`).
    pub rollout_share: f32,
    /// A rollout starts at most this geodesic distance from its goal (metres), as the
    /// near-start evaluation does, so that its goal is mostly in view.
    pub rollout_max_start_m: f32,
}

impl Default for PretrainDataConfig {
    fn default() -> Self {
        Self {
            first_scene_seed: 2000,
            scenes: 16,
            episodes_per_scene: 40,
            expert_share: 0.8,
            goal_switch_every: 25,
            max_steps: 150,
            seed: 3,
            prefix: "pretrain".into(),
            expert_face_within_deg: Some(30.0),
            expert_lookahead_m: None,
            rollout_policy: None,
            rollout_share: 0.0,
            rollout_max_start_m: 3.0,
        }
    }
}

/// What the job wrote.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PretrainDataSummary {
    pub runs: u64,
    pub expert_episodes: u32,
    pub random_walks: u32,
    pub policy_rollouts: u32,
    pub goal_switches: u32,
    pub frames: u64,
    pub transitions: u64,
    pub tag: String,
}

/// What drives an episode; every step is labelled by the expert alike.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Driver {
    Expert,
    RandomWalk,
    Policy,
}

impl Driver {
    /// The episode's `goal_source`.
    fn goal_source(self) -> &'static str {
        match self {
            Self::Expert => "expert",
            Self::RandomWalk => "random_walk",
            Self::Policy => "policy_rollout",
        }
    }
}

/// The job.
pub struct PretrainDataJob {
    pub config: PretrainDataConfig,
}

/// Smooth random motion: a forward speed and a turn rate held over the 8 waypoints.
fn random_action(rng: &mut ChaCha8Rng) -> Action {
    let forward: f32 = rng.random_range(0.2..1.0);
    let turn: f32 = rng.random_range(-0.7..0.7);
    Action { waypoints: [[forward, 0.0, turn]; WAYPOINTS], stop: false }
}

impl PretrainDataJob {
    pub async fn run(&self, lake: &Lake) -> Result<PretrainDataSummary, JobError> {
        let cfg = &self.config;
        let eval: Vec<u64> = alldaynav_sim::generate::eval_scene_names()
            .iter()
            .filter_map(|n| alldaynav_sim::generate::eval_scene(n))
            .map(|f| alldaynav_sim::generate::fingerprint(&f))
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let expert_cfg = ExpertConfig {
            face_within_deg: cfg.expert_face_within_deg,
            lookahead_m: cfg.expert_lookahead_m,
            ..Default::default()
        };
        let rollout_policy = self.rollout_policy()?;
        let mut summary = PretrainDataSummary { tag: cfg.prefix.clone(), ..Default::default() };
        let bar = crate::progress::bar(
            cfg.scenes * cfg.episodes_per_scene as u64,
            "pretraining data (episodes)",
        );
        for s in 0..cfg.scenes {
            let file = alldaynav_sim::generate::training_scene(cfg.first_scene_seed + s);
            if eval.contains(&alldaynav_sim::generate::fingerprint(&file)) {
                return Err(JobError::Config(format!(
                    "scene {} is an evaluation scene",
                    file.name
                )));
            }
            let mut sim = Simulator::new(file, SimConfig::default())?;
            let run_id = format!("{}-{}", cfg.prefix, sim.scene().name);
            let writer = format!("{run_id}/pretrain-data");
            lake.append(
                &[sim_run_row(&run_id, "pretrain", cfg.seed, serde_json::to_string(cfg)?, &sim)],
                &WriteContext::new("pretrain_data", &writer).with_params(cfg),
            )
            .await?;
            summary.runs += 1;
            let policy = CommitPolicy { max_rows: usize::MAX, ..Default::default() };
            let ctx = || WriteContext::new("pretrain_data", &writer);
            let mut obs_w = BufferedWriter::<ObservationRow>::new(ctx(), policy);
            let mut tr_w = BufferedWriter::<TransitionRow>::new(ctx(), policy);
            let mut ep_w = BufferedWriter::<EpisodeRow>::new(ctx(), policy);
            let mut gap = 0i64;
            for ep in 0..cfg.episodes_per_scene {
                // Drawn only with rollouts on, so data without them is what it was.
                let rollout = rollout_policy.is_some() && rng.random::<f32>() < cfg.rollout_share;
                let driver = if rollout {
                    Driver::Policy
                } else if rng.random::<f32>() < cfg.expert_share {
                    Driver::Expert
                } else {
                    Driver::RandomWalk
                };
                let episode_id = format!("{run_id}-ep{ep:04}");
                let mut goal_k = 0usize;
                let (start, (first_object, mut goal)) = if rollout {
                    near_start(&mut sim, cfg.rollout_max_start_m, cfg.max_steps, &mut rng)?
                } else {
                    let start = sim.random_pose(&mut rng);
                    (start, random_object_view(&sim, &mut rng))
                };
                let mut obs = sim.reset(&EpisodeSpec {
                    start,
                    goal: Some(goal),
                    episode_index: ep,
                    max_steps: cfg.max_steps,
                })?;
                let goal_row = |k: usize,
                                goal: [f32; 3],
                                sim: &Simulator,
                                t: i64|
                 -> Result<ObservationRow, JobError> {
                    let (frame, _) = sim.render_at(goal, false);
                    let o = alldaynav_sim::env::Observation {
                        frame,
                        step: 0,
                        t_micros: t,
                        collision: false,
                    };
                    let mut row = frame_row(&run_id, &episode_id, &o, goal, 0)?;
                    row.obs_id = format!("{episode_id}-goal{k}");
                    row.step = -1;
                    Ok(row)
                };
                let started = gap + obs.t_micros;
                let mut goal_id = format!("{episode_id}-goal{goal_k}");
                obs_w.push(lake, goal_row(goal_k, goal, &sim, started)?).await?;
                let mut field = sim.grid().distance_field([goal[0], goal[1]]);
                let mut current = frame_row(&run_id, &episode_id, &obs, sim.true_pose(), gap)?;
                let mut motion = random_action(&mut rng);
                let mut session = match (&rollout_policy, rollout) {
                    (Some(p), true) => {
                        let img = sim.render_at(goal, false).0.to_image();
                        Some(PolicySession::new(p, &image_tensor(&img, p.config(), p.device())?)?)
                    }
                    _ => None,
                };
                loop {
                    let pose = sim.true_pose();
                    if driver == Driver::RandomWalk
                        && obs.step > 0
                        && obs.step % cfg.goal_switch_every == 0
                    {
                        goal_k += 1;
                        summary.goal_switches += 1;
                        goal = random_object_view(&sim, &mut rng).1;
                        goal_id = format!("{episode_id}-goal{goal_k}");
                        obs_w.push(lake, goal_row(goal_k, goal, &sim, gap + obs.t_micros)?).await?;
                        field = sim.grid().distance_field([goal[0], goal[1]]);
                    }
                    // The label: what the expert does here for this goal.
                    let Some(label) = expert_action(sim.grid(), &field, pose, goal, &expert_cfg)
                    else {
                        break;
                    };
                    if driver == Driver::RandomWalk && obs.step % 5 == 0 {
                        motion = random_action(&mut rng);
                    }
                    let executed = match (driver, &mut session, &rollout_policy) {
                        (Driver::Policy, Some(s), Some(p)) => {
                            let frame =
                                image_tensor(&obs.frame.to_image(), p.config(), p.device())?;
                            decision_action(&s.step(&frame)?)
                        }
                        (Driver::Expert, ..) => label,
                        _ => motion,
                    };
                    // A stop ends the episode in the simulator too (so success is scored).
                    let out = sim.step(&executed)?;
                    obs = out.observation;
                    let next = frame_row(&run_id, &episode_id, &obs, sim.true_pose(), gap)?;
                    let done = out.done;
                    let success = done && sim.success();
                    let mut row = transition(&current, &next, &goal_id, &label, done, success);
                    row.collision = out.collision;
                    tr_w.push(lake, row).await?;
                    summary.transitions += 1;
                    obs_w.push(lake, std::mem::replace(&mut current, next)).await?;
                    summary.frames += 1;
                    if done {
                        break;
                    }
                }
                obs_w.push(lake, current).await?;
                summary.frames += 1;
                match driver {
                    Driver::Expert => summary.expert_episodes += 1,
                    Driver::RandomWalk => summary.random_walks += 1,
                    Driver::Policy => summary.policy_rollouts += 1,
                }
                let row = episode_row(
                    &sim,
                    EpisodeStart {
                        run_id: &run_id,
                        episode_id: &episode_id,
                        index: ep,
                        start,
                        started_at: started,
                    },
                    EpisodeGoal {
                        instruction_id: None,
                        instruction: String::new(),
                        goal_source: driver.goal_source().into(),
                        goal_id: sim.scene().objects[first_object].id.clone(),
                        confidence: None,
                        fallback_reason: None,
                    },
                    obs.step,
                    cfg.max_steps,
                    -1,
                );
                ep_w.push(lake, row).await?;
                gap += 1_000_000;
                bar.inc(1);
            }
            // Observations first: every transition refers to committed frames.
            obs_w.flush(lake).await?;
            tr_w.flush(lake).await?;
            ep_w.flush(lake).await?;
            info!(run = %run_id, "pretraining data for a scene");
        }
        bar.finish_and_clear();
        lake.tag(&cfg.prefix).await?;
        Ok(summary)
    }

    /// The rollout policy, loaded once; checks that the config asks for one consistently.
    fn rollout_policy(&self) -> Result<Option<VlaPolicy>, JobError> {
        let cfg = &self.config;
        if !(0.0..=1.0).contains(&cfg.rollout_share) || cfg.rollout_max_start_m <= 0.0 {
            return Err(JobError::Config(format!(
                "pretrain-data: rollout_share {} must be in [0, 1] and rollout_max_start_m {} above 0",
                cfg.rollout_share, cfg.rollout_max_start_m
            )));
        }
        match (&cfg.rollout_policy, cfg.rollout_share > 0.0) {
            (Some(dir), true) => {
                let policy = load_policy_dir(std::path::Path::new(dir), &Device::Cpu)?;
                info!(policy = %dir, share = cfg.rollout_share, "policy rollouts labelled by the expert");
                Ok(Some(policy))
            }
            (None, true) => Err(JobError::Config(format!(
                "pretrain-data: rollout_share {} needs rollout_policy, a policy folder (config.json, model.safetensors)",
                cfg.rollout_share
            ))),
            (_, false) => Ok(None),
        }
    }
}

/// A start pose, and the goal: the object's index and its viewpoint.
type StartAndGoal = ([f32; 3], (usize, [f32; 3]));

/// A start at most `max_m` (geodesic) from a goal view, and the goal.
fn near_start(
    sim: &mut Simulator,
    max_m: f32,
    max_steps: u32,
    rng: &mut ChaCha8Rng,
) -> Result<StartAndGoal, JobError> {
    // A narrow band rejects most uniform starts; 20,000 draws cost milliseconds.
    for _ in 0..20_000 {
        let (object, goal) = random_object_view(sim, rng);
        let start = sim.random_pose(rng);
        let spec = EpisodeSpec { start, goal: Some(goal), episode_index: 0, max_steps };
        if sim.reset(&spec).is_ok() && sim.geodesic_to_goal().is_some_and(|d| d <= max_m) {
            return Ok((start, (object, goal)));
        }
    }
    Err(JobError::Config(format!(
        "scene {}: no start within rollout_max_start_m {max_m} of a goal after 20000 draws; raise it",
        sim.scene().name
    )))
}

/// A labelled step.
pub(crate) fn transition(
    from: &ObservationRow,
    to: &ObservationRow,
    goal_id: &str,
    label: &Action,
    done: bool,
    success: bool,
) -> TransitionRow {
    TransitionRow {
        transition_id: format!("tr-{}", from.obs_id),
        run_id: from.run_id.clone(),
        episode_id: from.episode_id.clone().unwrap_or_default(),
        step: from.step,
        obs_id: from.obs_id.clone(),
        next_obs_id: to.obs_id.clone(),
        goal_id: goal_id.to_string(),
        action: Waypoints(label.flat()),
        stop: label.stop,
        reward: 0.0,
        reward_success: 0.0,
        reward_progress: 0.0,
        reward_step: 0.0,
        reward_collision: 0.0,
        similarity: 0.0,
        done,
        success,
        collision: false,
        policy_version: -1,
    }
}
