//! `SimExpertEpisodesJob`: runs expert episodes in the built-in simulator and records every
//! frame in `observations`, every step in `transitions` and every episode in `episodes`
//! (source `sim`), through buffered
//! writers that commit once per episode.

use alldaynav_lake::{BufferedWriter, CommitPolicy, Lake, WriteContext};
use alldaynav_schemas::{
    Embedding, EpisodeRow, ObservationRow, RunRow, TimestampMicros, TransitionRow,
};
use alldaynav_sim::env::{Action, Environment, EpisodeSpec, GroundTruth, MAX_STEPS};
use alldaynav_sim::expert::ExpertConfig;
use alldaynav_sim::{SimConfig, Simulator};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::JobError;

/// Configuration of a batch of expert episodes.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SimExpertEpisodesConfig {
    pub scene: String,
    pub episodes: u32,
    pub seed: u64,
    pub run_id: String,
    pub max_steps: u32,
    pub sim: SimConfig,
}

impl Default for SimExpertEpisodesConfig {
    fn default() -> Self {
        Self {
            scene: "S1".into(),
            episodes: 3,
            seed: 1,
            run_id: "sim-expert".into(),
            max_steps: MAX_STEPS,
            sim: SimConfig::default(),
        }
    }
}

/// What the job wrote.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct SimEpisodesSummary {
    pub episodes: u32,
    pub frames: u64,
    pub transitions: u64,
    pub successes: u32,
    pub mean_spl: f32,
}

/// The job.
#[derive(Debug, Clone)]
pub struct SimExpertEpisodesJob {
    pub config: SimExpertEpisodesConfig,
}

impl SimExpertEpisodesJob {
    pub async fn run(&self, lake: &Lake) -> Result<SimEpisodesSummary, JobError> {
        let cfg = &self.config;
        let file = alldaynav_sim::scenes::load(&cfg.scene)?;
        let mut sim = Simulator::new(file, cfg.sim)?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let writer = format!("{}/explorer", cfg.run_id);
        lake.append(
            &[sim_run_row(&cfg.run_id, "sim_expert", cfg.seed, serde_json::to_string(cfg)?, &sim)],
            &WriteContext::new("sim_expert_episodes", &writer).with_params(cfg),
        )
        .await?;
        let policy = CommitPolicy { max_rows: 1024, ..Default::default() };
        let mut obs_writer = BufferedWriter::<ObservationRow>::new(
            WriteContext::new("sim_expert_episodes", &writer),
            policy,
        );
        let mut tr_writer = BufferedWriter::<TransitionRow>::new(
            WriteContext::new("sim_expert_episodes", &writer),
            policy,
        );
        let mut ep_writer = BufferedWriter::<EpisodeRow>::new(
            WriteContext::new("sim_expert_episodes", &writer),
            policy,
        );
        let expert = ExpertConfig::default();
        let mut summary = SimEpisodesSummary::default();
        let mut spl_sum = 0.0;
        let mut clock = 0i64;
        for ep in 0..cfg.episodes {
            sim.set_episode(ep)?;
            let k = rng.random_range(0..sim.scene().objects.len());
            let object = sim.scene().objects[k].clone();
            let vp = sim.viewpoint(k).ok_or_else(|| {
                JobError::Sim(alldaynav_sim::SimError::InvalidScene {
                    item: object.id.clone(),
                    reason: "no viewpoint".into(),
                })
            })?;
            let goal = [vp.x, vp.y, vp.yaw];
            let start = sim.random_pose(&mut rng);
            let episode_id = format!("{}-ep{ep:04}", cfg.run_id);
            let mut obs = sim.reset(&EpisodeSpec {
                start,
                goal: Some(goal),
                episode_index: ep,
                max_steps: cfg.max_steps,
            })?;
            let started = obs.t_micros;
            let walk = expert_walk(&mut sim, &expert, &cfg.run_id, &episode_id, &mut obs, clock)?;
            summary.frames += walk.frames.len() as u64;
            let row = episode_row(
                &sim,
                EpisodeStart {
                    run_id: &cfg.run_id,
                    episode_id: &episode_id,
                    index: ep,
                    start,
                    started_at: clock + started,
                },
                EpisodeGoal {
                    instruction_id: None,
                    instruction: format!("go to the {}", object.describe()),
                    goal_source: "viewpoint".into(),
                    goal_id: object.id.clone(),
                    confidence: None,
                    fallback_reason: None,
                },
                obs.step,
                cfg.max_steps,
                0,
            );
            let (success, spl) = (row.success, row.spl.unwrap_or(0.0));
            for t in walk.transitions(&object.id, success) {
                tr_writer.push(lake, t).await?;
            }
            summary.transitions += walk.actions.len() as u64;
            for f in walk.frames {
                obs_writer.push(lake, f).await?;
            }
            summary.episodes += 1;
            summary.successes += u32::from(success);
            spl_sum += spl;
            ep_writer.push(lake, row).await?;
            // The simulator's clock runs on across episodes; a 1 s gap separates them.
            clock += 1_000_000;
            // One commit per episode for each table.
            obs_writer.flush(lake).await?;
            tr_writer.flush(lake).await?;
            ep_writer.flush(lake).await?;
            info!(episode = ep, success, spl, steps = obs.step, "expert episode recorded");
        }
        summary.mean_spl = spl_sum / summary.episodes.max(1) as f32;
        Ok(summary)
    }
}

/// The `runs` row of a simulator run.
pub(crate) fn sim_run_row(
    run_id: &str,
    kind: &str,
    seed: u64,
    config_json: String,
    sim: &Simulator,
) -> RunRow {
    RunRow {
        run_id: run_id.into(),
        kind: kind.into(),
        started_at: TimestampMicros(0),
        seed: seed as i64,
        config_json,
        code_version: env!("CARGO_PKG_VERSION").into(),
        scene: Some(sim.scene().name.clone()),
        source: sim.source(),
    }
}

/// Walks the expert from the episode's current observation `obs` until it stops, fails or
/// the episode ends: every frame as an observations row (times offset by `clock`). Leaves
/// the last observation in `obs`.
pub(crate) fn expert_walk(
    sim: &mut Simulator,
    expert: &ExpertConfig,
    run_id: &str,
    episode_id: &str,
    obs: &mut alldaynav_sim::Observation,
    clock: i64,
) -> Result<ExpertWalk, JobError> {
    let mut walk = ExpertWalk {
        frames: vec![frame_row(run_id, episode_id, obs, sim.true_pose(), clock)?],
        actions: Vec::new(),
    };
    while let Some(action) = sim.expert_action(expert) {
        let out = sim.step(&action)?;
        *obs = out.observation;
        walk.actions.push(action);
        walk.frames.push(frame_row(run_id, episode_id, obs, sim.true_pose(), clock)?);
        if out.done {
            break;
        }
    }
    Ok(walk)
}

/// An expert episode: its frames, and the action taken after each but the last.
pub(crate) struct ExpertWalk {
    pub frames: Vec<ObservationRow>,
    /// `actions[i]` led from `frames[i]` to `frames[i + 1]`.
    pub actions: Vec<Action>,
}

impl ExpertWalk {
    /// One `transitions` row per step: the executed action, the collision it caused, and
    /// `done` / `success` on the last. `goal_id` names the goal object (there is no goal
    /// image); rewards and `similarity` stay zero, as for the pretraining labels: expert
    /// demonstrations, not RL experience (`policy_version = -1`).
    pub(crate) fn transitions(&self, goal_id: &str, success: bool) -> Vec<TransitionRow> {
        let n = self.actions.len();
        self.actions
            .iter()
            .enumerate()
            .map(|(i, a)| {
                let last = i + 1 == n;
                let mut t = crate::pretrain_data::transition(
                    &self.frames[i],
                    &self.frames[i + 1],
                    goal_id,
                    a,
                    last,
                    last && success,
                );
                t.collision = self.frames[i + 1].collision;
                t
            })
            .collect()
    }
}

/// Where and when an episode began, for its `episodes` row.
pub(crate) struct EpisodeStart<'a> {
    pub run_id: &'a str,
    pub episode_id: &'a str,
    pub index: u32,
    pub start: [f32; 3],
    pub started_at: i64,
}

/// What an episode was asked to do, for its `episodes` row.
pub(crate) struct EpisodeGoal {
    pub instruction_id: Option<String>,
    pub instruction: String,
    pub goal_source: String,
    pub goal_id: String,
    pub confidence: Option<f32>,
    pub fallback_reason: Option<String>,
}

/// The `episodes` row of a finished simulator episode: outcome, success and SPL from the
/// simulator's ground truth.
/// The index in an episode id `<run>-epNNNN`.
pub fn episode_index(episode_id: &str) -> Option<u32> {
    episode_id.rsplit("-ep").next()?.parse().ok()
}

pub(crate) fn episode_row(
    sim: &Simulator,
    at: EpisodeStart<'_>,
    goal: EpisodeGoal,
    steps: u32,
    max_steps: u32,
    policy_version: i64,
) -> EpisodeRow {
    let success = sim.success();
    EpisodeRow {
        episode_id: at.episode_id.into(),
        run_id: at.run_id.into(),
        index: at.index as i64,
        scene: Some(sim.scene().name.clone()),
        instruction_id: goal.instruction_id,
        instruction: goal.instruction,
        goal_source: goal.goal_source,
        goal_id: goal.goal_id,
        confidence: goal.confidence,
        fallback_reason: goal.fallback_reason,
        start_x: at.start[0],
        start_y: at.start[1],
        start_yaw: at.start[2],
        outcome: outcome(success, steps, max_steps).into(),
        success,
        spl: Some(sim.spl()),
        length: steps as i64,
        policy_version,
        started_at: TimestampMicros(at.started_at),
    }
}

/// An episode's `outcome` column.
fn outcome(success: bool, steps: u32, max_steps: u32) -> &'static str {
    if success {
        "success"
    } else if steps >= max_steps {
        "timeout"
    } else {
        "stopped_short"
    }
}

/// One frame as an observations row (JPEG, pose from the simulator).
pub(crate) fn frame_row(
    run_id: &str,
    episode_id: &str,
    obs: &alldaynav_sim::Observation,
    pose: [f32; 3],
    clock: i64,
) -> Result<ObservationRow, JobError> {
    Ok(ObservationRow {
        obs_id: format!("{episode_id}-s{:03}", obs.step),
        run_id: run_id.to_string(),
        episode_id: Some(episode_id.to_string()),
        step: obs.step as i64,
        t: TimestampMicros(clock + obs.t_micros),
        pose_x: Some(pose[0]),
        pose_y: Some(pose[1]),
        pose_yaw: Some(pose[2]),
        pose_source: "sim".into(),
        image: obs.frame.to_jpeg().map_err(|e| JobError::Image(e.to_string()))?,
        image_format: "jpeg".into(),
        width: obs.frame.width as i32,
        height: obs.frame.height as i32,
        embedding: None::<Embedding>,
        collision: obs.collision,
    })
}

/// A uniformly drawn object that has a viewpoint, and that viewpoint (objects without one are
/// drawn again).
pub(crate) fn random_object_view(sim: &Simulator, rng: &mut impl rand::Rng) -> (usize, [f32; 3]) {
    loop {
        let k = rng.random_range(0..sim.scene().objects.len());
        if let Some(vp) = sim.viewpoint(k) {
            return (k, [vp.x, vp.y, vp.yaw]);
        }
    }
}

/// A policy's decision as the simulator's action: stop, or its first `WAYPOINTS` waypoints
/// (the explorer, the evaluation and the rollouts of the pretraining data alike).
pub(crate) fn decision_action(d: &alldaynav_models::policy::PolicyDecision) -> Action {
    if d.stop {
        return Action::stop();
    }
    let mut waypoints = [[0f32; 3]; alldaynav_sim::env::WAYPOINTS];
    for (w, p) in waypoints.iter_mut().zip(&d.waypoints) {
        *w = *p;
    }
    Action { waypoints, stop: false }
}

/// A bump reflex around a policy: after a step that ended in a collision it turns in place,
/// one way, for 2-5 steps (direction and count drawn from its own generator), then hands the
/// robot back to the policy. A memoryless deterministic policy pushed against a wall sees the
/// same frame again and repeats its move: about a third of the shipped policy's evaluation
/// steps were spent so. The heading-only baseline turns the same way after a bump. A stop
/// always goes through.
#[derive(Debug, Clone)]
pub struct BumpRecovery {
    rng: ChaCha8Rng,
    turns_left: u32,
    turn: f32,
}

impl BumpRecovery {
    pub fn new(seed: u64) -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(seed), turns_left: 0, turn: 0.0 }
    }

    /// The action to take: `proposed`, unless the last step collided or a turn is under way.
    pub fn action(&mut self, proposed: Action, last_step_collided: bool) -> Action {
        if proposed.stop {
            self.turns_left = 0;
            return proposed;
        }
        if last_step_collided && self.turns_left == 0 {
            self.turns_left = self.rng.random_range(2..6);
            self.turn = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        }
        if self.turns_left == 0 {
            return proposed;
        }
        self.turns_left -= 1;
        Action { waypoints: [[0.0, 0.0, self.turn]; alldaynav_sim::env::WAYPOINTS], stop: false }
    }

    /// Whether the next action will be the reflex's rather than the policy's.
    pub fn turning(&self) -> bool {
        self.turns_left > 0
    }
}

#[cfg(test)]
mod bump_recovery_tests {
    use super::*;

    #[test]
    fn turns_in_place_after_a_bump_then_hands_back() {
        let forward =
            Action { waypoints: [[1.0, 0.0, 0.0]; alldaynav_sim::env::WAYPOINTS], stop: false };
        let mut r = BumpRecovery::new(7);
        assert_eq!(r.action(forward, false), forward, "no bump: the policy's move");
        let first = r.action(forward, true);
        let turn = first.waypoints[0][2];
        assert!(turn.abs() == 1.0 && first.waypoints.iter().all(|w| w == &[0.0, 0.0, turn]));
        let mut turns = 1;
        while r.turning() {
            let a = r.action(forward, true);
            assert_eq!(a.waypoints[0], [0.0, 0.0, turn], "one direction for the whole turn");
            turns += 1;
        }
        assert!((2..6).contains(&turns), "{turns} turning steps");
        assert_eq!(r.action(forward, false), forward, "then the policy again");
        r.action(forward, true);
        assert!(r.action(Action::stop(), false).stop, "a stop goes through a turn");
        assert!(!r.turning());
    }
}
