//! A session's agent and the server's memory worker.
//!
//! Each session runs on a thread of its own (the policy's forward pass is CPU work, and a
//! robot that is slow or gone must not hold anyone else up): it answers instructions with the
//! hybrid goal, walks each episode with [`PolicyWalk`] over a [`BridgeEnvironment`], and
//! commits the episode's frames, transitions and `episodes` row. The episode's frames then go
//! to the one memory worker, which offers their keyframes to the memory and runs the
//! self-instruction rounds, one episode at a time for all sessions (so no two sessions race
//! on a memory decision).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::Duration;

use alldaynav_jobs::explore::{Following, PolicyWalk, follow_checkpoint, offer_keyframes};
use alldaynav_jobs::goal::{GoalChoice, HybridGoalRetriever, MemorySnapshot};
use alldaynav_jobs::memory::MemoryUpdateJob;
use alldaynav_jobs::self_instruction::SelfInstructionJob;
use alldaynav_lake::{Lake, WriteContext};
use alldaynav_models::ImageTextEmbedder;
use alldaynav_models::policy::VlaPolicy;
use alldaynav_models::vlm::Vlm;
use alldaynav_schemas::{EpisodeRow, InstructionRow, ObservationRow, TimestampMicros};
use alldaynav_sim::env::EpisodeSpec;
use alldaynav_sim::{Environment, Simulator};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tracing::{info, warn};

use crate::BridgeError;
use crate::config::ServeConfig;
use crate::env::{ApiError, BridgeEnvironment, EndCause, Reply, Request, RobotFrame};
use crate::protocol::{EpisodeEnded, GoalChosen, WaypointsReply};

/// What every session shares.
pub(crate) struct Shared {
    pub lake: Lake,
    /// The local lake folder (checkpoint files are under it), when the lake is one.
    pub lake_dir: Option<PathBuf>,
    pub embedder: Arc<dyn ImageTextEmbedder>,
    pub vlm: Arc<dyn Vlm>,
    /// The policy before any optimiser checkpoint, and its version.
    pub policy: Arc<VlaPolicy>,
    pub policy_version: i64,
    pub config: ServeConfig,
    /// The next episode index of the run (the run's episodes are numbered across sessions).
    pub next_episode: AtomicU32,
    /// When this server started: session ids restart with each server, so commits name both.
    pub started_micros: i64,
    pub runtime: tokio::runtime::Handle,
}

/// One session: who it is and where its requests go.
pub(crate) struct SessionInfo {
    pub session_id: String,
    pub robot_id: String,
    /// Seeds the session's RNG (self-instruction sampling, the hybrid goal's draws).
    pub number: u64,
}

/// An episode's frames for the memory worker.
pub(crate) struct MemoryWork {
    pub episode_index: u32,
    pub frames: Vec<ObservationRow>,
}

/// The goal of the episode about to begin.
struct Goal {
    chosen: GoalChosen,
    image: image::RgbImage,
    instruction_id: Option<String>,
}

/// The session thread's body: serves requests until the session is closed or idle too long.
pub(crate) fn run_session(
    shared: Arc<Shared>,
    info: SessionInfo,
    rx: Receiver<Request>,
    memory: std::sync::mpsc::Sender<MemoryWork>,
) {
    let cfg = &shared.config;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    rng.set_stream(info.number + 1);
    let mut following: Option<(VlaPolicy, i64)> = None;
    let mut goal: Option<Goal> = None;
    let mut clock = 0i64;
    let mut next: Option<Request> = None;
    let idle = Duration::from_secs_f64(cfg.session_idle_s);
    info!(session = %info.session_id, robot = %info.robot_id, "bridge session opened");
    loop {
        let request = match next.take() {
            Some(r) => r,
            None => match rx.recv_timeout(idle) {
                Ok(r) => r,
                Err(RecvTimeoutError::Timeout) => {
                    info!(session = %info.session_id, "bridge session idle: closing it");
                    break;
                }
                Err(RecvTimeoutError::Disconnected) => break,
            },
        };
        match request {
            Request::Close => break,
            Request::Instruction { text, reply } => {
                let acting = match acting_policy(&shared, &mut following) {
                    Ok(v) => v,
                    Err(e) => {
                        let _ = reply.send(Err(ApiError::new(500, e.to_string())));
                        continue;
                    }
                };
                let index = shared.next_episode.fetch_add(1, Ordering::SeqCst);
                match choose_goal(&shared, text, index, acting, clock, &mut rng) {
                    Ok(g) => {
                        let _ = reply.send(Ok(g.chosen.clone()));
                        goal = Some(g);
                    }
                    Err(e) => {
                        let _ = reply.send(Err(e));
                    }
                }
            }
            Request::End { reply, .. } => {
                let _ = reply.send(Err(ApiError::new(
                    409,
                    "no episode in progress: an episode begins with its first frame after an instruction",
                )));
            }
            Request::Frame { frame, reply } => {
                let Some(g) = goal.take() else {
                    let _ = reply.send(Err(ApiError::new(
                        409,
                        "no episode: POST an instruction (or send an `instruction` message) before frames",
                    )));
                    continue;
                };
                clock = clock.max(frame.t_micros);
                let policy: &VlaPolicy = match &following {
                    Some((p, v)) if *v == g.chosen.policy_version => p,
                    _ => &shared.policy,
                };
                match walk_episode(&shared, &info, &rx, policy, &g, (*frame, reply), &memory) {
                    Ok((ended, deferred, last_t)) => {
                        clock = clock.max(last_t);
                        match deferred {
                            Some(Request::End { reply, reason }) => {
                                info!(session = %info.session_id, reason = reason.as_deref().unwrap_or(""), "episode ended by the robot");
                                let _ = reply.send(Ok(ended));
                            }
                            other => next = other,
                        }
                    }
                    Err(e) => {
                        warn!(session = %info.session_id, error = %e, "bridge episode failed")
                    }
                }
            }
        }
    }
    info!(session = %info.session_id, "bridge session closed");
}

/// The policy that acts in the next episode: with `follow_optimiser`, the newest checkpoint
/// of `<run>-optimiser` (loaded when it changed), else the server's policy.
fn acting_policy(
    shared: &Shared,
    following: &mut Option<(VlaPolicy, i64)>,
) -> Result<i64, BridgeError> {
    let cfg = &shared.config;
    if !cfg.follow_optimiser {
        return Ok(shared.policy_version);
    }
    let dir = shared.lake_dir.as_deref().ok_or_else(|| {
        BridgeError::Config("follow_optimiser needs a local lake folder (checkpoint files)".into())
    })?;
    let optimiser_run = format!("{}-optimiser", cfg.run_id);
    let f = Following {
        initial: shared.policy.as_ref(),
        takes_checkpoints: true,
        device: shared.policy.device(),
        optimiser_run: &optimiser_run,
        lake_dir: dir,
        lockstep_update_every: None,
        poll: Duration::from_secs(1),
        holds: None,
    };
    shared.runtime.block_on(follow_checkpoint(&shared.lake, &f, 0, following))?;
    Ok(following.as_ref().map_or(shared.policy_version, |(_, v)| *v))
}

/// The hybrid goal for `text` (or one of the server's self-instructions when `None`).
fn choose_goal(
    shared: &Shared,
    text: Option<String>,
    index: u32,
    policy_version: i64,
    now: i64,
    rng: &mut ChaCha8Rng,
) -> Result<Goal, ApiError> {
    let cfg = &shared.config;
    let internal = |e: &dyn std::fmt::Display| ApiError::new(500, e.to_string());
    // The server has refused empty and oversized texts (`ask_instruction`).
    let (text, instruction_id) = match text {
        Some(t) => (t, None),
        None => {
            let row: Option<InstructionRow> = shared
                .runtime
                .block_on(async {
                    let job =
                        SelfInstructionJob::resume(&shared.lake, &cfg.run_id, cfg.instructions)
                            .await?;
                    Ok::<_, alldaynav_jobs::JobError>(job.sample(rng).cloned())
                })
                .map_err(|e| internal(&e))?;
            let row = row.ok_or_else(|| {
                ApiError::new(
                    409,
                    "the server has no self-instructions yet (none before the memory has entries and a round has run): send an instruction text",
                )
            })?;
            (row.text, Some(row.instruction_id))
        }
    };
    let retriever = HybridGoalRetriever {
        lake: &shared.lake,
        vlm: shared.vlm.as_ref(),
        embedder: shared.embedder.as_ref(),
        config: cfg.goal,
    };
    let choice: GoalChoice = shared
        .runtime
        .block_on(async {
            let snapshot = MemorySnapshot::read(&shared.lake, None).await?;
            retriever.choose(&text, &snapshot, now, rng).await
        })
        .map_err(|e| internal(&e))?;
    let image =
        alldaynav_jobs::reward::decode(&choice.image, &choice.goal_id).map_err(|e| internal(&e))?;
    Ok(Goal {
        chosen: GoalChosen {
            episode_id: episode_id(&cfg.run_id, index),
            instruction: text,
            instruction_id: instruction_id.clone(),
            source: choice.source.as_str().to_string(),
            goal_id: choice.goal_id,
            caption: choice.caption,
            confidence: choice.confidence,
            fallback_reason: choice.fallback_reason.map(|r| r.as_str().to_string()),
            policy_version,
        },
        image,
        instruction_id,
    })
}

/// The run's episode id of index `index` (the optimiser orders a run's episodes by id).
pub(crate) fn episode_id(run_id: &str, index: u32) -> String {
    format!("{run_id}-ep{index:04}")
}

/// Walks one episode from its first frame and commits it. Returns what the robot is told,
/// the request that ended it (to answer or to serve next) and the robot's last clock.
fn walk_episode(
    shared: &Shared,
    info: &SessionInfo,
    rx: &Receiver<Request>,
    policy: &VlaPolicy,
    goal: &Goal,
    first: (RobotFrame, Reply<WaypointsReply>),
    memory: &std::sync::mpsc::Sender<MemoryWork>,
) -> Result<(EpisodeEnded, Option<Request>, i64), BridgeError> {
    let cfg = &shared.config;
    let g = &goal.chosen;
    let started = first.0.t_micros;
    let mut env = BridgeEnvironment::new(
        format!("bridge:{}", info.robot_id),
        rx,
        Duration::from_secs_f64(cfg.frame_timeout_s),
        g.episode_id.clone(),
        g.policy_version,
        cfg.max_steps,
        first,
    );
    let start = env.first_odometry();
    let index = episode_index(&g.episode_id);
    let mut obs = env.reset(&EpisodeSpec {
        start: start.unwrap_or([0.0; 3]),
        goal: None,
        episode_index: index,
        max_steps: cfg.max_steps,
    })?;
    let walk = PolicyWalk {
        policy,
        version: g.policy_version,
        embedder: shared.embedder.as_ref(),
        reward: &cfg.reward,
        run_id: &cfg.run_id,
        episode_id: &g.episode_id,
        goal_id: &g.goal_id,
        // A robot's own base handles bumps; the bridge drives the policy as it is.
        bump_recovery: None,
    };
    let run_id = cfg.run_id.clone();
    let walked =
        walk.run_env(&mut env, &goal.image, &mut obs, &mut |env, o| Ok(env.frame_row(&run_id, o)));
    // Whatever happened, no robot request is left waiting.
    env.finish();
    let (frames, transitions) = walked?;
    let cause = env.ended.unwrap_or(EndCause::Closed);
    let deferred = env.deferred.take();
    let success = transitions.last().is_some_and(|t| t.success);
    let episode_return: f32 = transitions.iter().map(|t| t.reward).sum();
    let last_t = frames.last().map_or(started, |f| f.t.0);
    let row = EpisodeRow {
        episode_id: g.episode_id.clone(),
        run_id: cfg.run_id.clone(),
        index: index as i64,
        scene: cfg.scene.clone(),
        instruction_id: goal.instruction_id.clone(),
        instruction: g.instruction.clone(),
        goal_source: g.source.clone(),
        goal_id: g.goal_id.clone(),
        confidence: g.confidence,
        fallback_reason: g.fallback_reason.clone(),
        start_x: start.map_or(0.0, |p| p[0]),
        start_y: start.map_or(0.0, |p| p[1]),
        start_yaw: start.map_or(0.0, |p| p[2]),
        outcome: match cause {
            _ if success => "success",
            EndCause::Stopped => "stopped_short",
            EndCause::StepCap | EndCause::Timeout => "timeout",
            EndCause::EndedByRobot | EndCause::NewInstruction | EndCause::Closed => "interrupted",
        }
        .into(),
        // No ground truth on a robot: success is the reward model's verdict.
        success,
        spl: None,
        length: transitions.len() as i64,
        policy_version: g.policy_version,
        started_at: TimestampMicros(started),
    };
    let ended = EpisodeEnded {
        episode_id: g.episode_id.clone(),
        frames: frames.len() as u32,
        transitions: transitions.len() as u32,
        reward_success: success,
        episode_return,
        ended: cause.as_str().into(),
    };
    // Frames and transitions first, the episode row last (it marks the episode complete
    // for the optimiser); the session and robot go into every commit's lineage params.
    let writer = format!("{}/{}", cfg.run_id, info.session_id);
    let params = serde_json::json!({
        "session": info.session_id,
        "robot": info.robot_id,
        "server_started_micros": shared.started_micros,
    });
    let ctx = WriteContext::new("bridge", &writer).with_params(&params);
    shared.runtime.block_on(async {
        shared.lake.append(&frames, &ctx).await?;
        if !transitions.is_empty() {
            shared.lake.append(&transitions, &ctx).await?;
        }
        shared.lake.append(&[row], &ctx).await
    })?;
    info!(
        session = %info.session_id, episode = %g.episode_id, frames = frames.len(),
        ended = cause.as_str(), success, "bridge episode committed"
    );
    // A memory worker that has stopped (shutdown) takes no more work; the episode is in.
    let _ = memory.send(MemoryWork { episode_index: index, frames });
    Ok((ended, deferred, last_t))
}

/// The index in an episode id made by [`episode_id`].
pub(crate) fn episode_index(episode_id: &str) -> u32 {
    alldaynav_jobs::sim_episodes::episode_index(episode_id).unwrap_or(0)
}

/// The memory worker: offers each episode's keyframes to the memory, then runs a
/// self-instruction round when one is due. Ends when every sender is gone.
pub(crate) fn run_memory_worker(shared: Arc<Shared>, rx: Receiver<MemoryWork>) {
    let cfg = &shared.config;
    let sim = match cfg.scene.as_deref().map(alldaynav_sim::scenes::load) {
        Some(Ok(file)) => Simulator::new(file, cfg.sim).ok(),
        Some(Err(e)) => {
            warn!(error = %e, "bridge memory: scene not loaded; captions need an image VLM");
            None
        }
        None => None,
    };
    let result: Result<(), alldaynav_jobs::JobError> = shared.runtime.block_on(async {
        let mut memory = MemoryUpdateJob::new(
            &shared.lake,
            shared.embedder.as_ref(),
            shared.vlm.as_ref(),
            cfg.memory.clone(),
            format!("{}/memory", cfg.run_id),
        );
        let mut instructions =
            SelfInstructionJob::resume(&shared.lake, &cfg.run_id, cfg.instructions).await?;
        let mut done = 0u64;
        while let Ok(work) = rx.recv() {
            let offered = offer_keyframes(
                &mut memory,
                &cfg.memory,
                shared.embedder.as_ref(),
                sim.as_ref(),
                work.frames,
            )
            .await;
            let flushed = match offered {
                Ok(()) => memory.flush().await,
                Err(e) => Err(e),
            };
            if let Err(e) = flushed {
                warn!(episode = work.episode_index, error = %e, "bridge memory update failed");
                continue;
            }
            done += 1;
            let size = shared.lake.count_rows("memory", None).await?;
            if cfg.self_instruction
                && instructions.due(done, size)
                && let Err(e) =
                    instructions.run_round(&shared.lake, shared.vlm.as_ref(), done).await
            {
                warn!(error = %e, "bridge self-instruction round failed");
            }
        }
        Ok(())
    });
    if let Err(e) = result {
        warn!(error = %e, "bridge memory worker stopped");
    }
}
