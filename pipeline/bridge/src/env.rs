//! [`BridgeEnvironment`]: the robot on the other end of a bridge session, as an
//! [`Environment`]. The HTTP and WebSocket handlers turn what the robot sends into
//! [`Request`]s on the session's channel; `step` answers the robot's pending frame with the
//! action's waypoints and waits for the next frame, so the same walk that drives the
//! simulator ([`alldaynav_jobs::explore::PolicyWalk`]) drives the robot.

use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::Duration;

use alldaynav_schemas::ObservationRow;
use alldaynav_schemas::TimestampMicros;
use alldaynav_sim::env::{Action, EpisodeSpec, Observation, STEP_MICROS, StepOutcome, StepTiming};
use alldaynav_sim::render::Frame;
use alldaynav_sim::{Environment, SimError};
use tokio::sync::oneshot;

use crate::protocol::{EpisodeEnded, GoalChosen, WaypointsReply};

/// An error answered to the robot: an HTTP status and a message.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub status: u16,
    pub message: String,
}

impl ApiError {
    pub fn new(status: u16, message: impl Into<String>) -> Self {
        Self { status, message: message.into() }
    }
}

pub(crate) type Reply<T> = oneshot::Sender<Result<T, ApiError>>;

/// A frame as the handler checked it: decoded, within the size limits.
#[derive(Debug, Clone)]
pub struct RobotFrame {
    pub t_micros: i64,
    /// The bytes the robot sent, stored as they are.
    pub jpeg: Vec<u8>,
    pub frame: Frame,
    pub odometry: Option<[f32; 3]>,
    pub collision: bool,
}

/// What a session's agent is asked to do.
pub(crate) enum Request {
    Instruction {
        text: Option<String>,
        reply: Reply<GoalChosen>,
    },
    Frame {
        frame: Box<RobotFrame>,
        reply: Reply<WaypointsReply>,
    },
    End {
        reason: Option<String>,
        reply: Reply<EpisodeEnded>,
    },
    /// The session is closed (`DELETE`, or the server shuts down).
    Close,
}

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndCause {
    Stopped,
    StepCap,
    EndedByRobot,
    NewInstruction,
    /// No frame within the frame timeout: the robot is slow or gone.
    Timeout,
    Closed,
}

impl EndCause {
    pub fn as_str(self) -> &'static str {
        match self {
            EndCause::Stopped => "stopped",
            EndCause::StepCap => "step_cap",
            EndCause::EndedByRobot => "ended_by_robot",
            EndCause::NewInstruction => "new_instruction",
            EndCause::Timeout => "timeout",
            EndCause::Closed => "closed",
        }
    }
}

/// The robot of one session during one episode.
pub struct BridgeEnvironment<'a> {
    pub(crate) name: String,
    pub(crate) rx: &'a Receiver<Request>,
    pub(crate) frame_timeout: Duration,
    pub(crate) episode_id: String,
    pub(crate) policy_version: i64,
    max_steps: u32,
    step: u32,
    /// The newest frame and the robot's request still waiting for its waypoints.
    last: Option<RobotFrame>,
    pending: Option<Reply<WaypointsReply>>,
    pub(crate) ended: Option<EndCause>,
    /// A request that ended the episode and is the agent's to answer (`End`) or to serve next
    /// (`Instruction`).
    pub(crate) deferred: Option<Request>,
}

impl<'a> BridgeEnvironment<'a> {
    /// An episode whose first frame is `first` (its reply still owed).
    pub(crate) fn new(
        name: String,
        rx: &'a Receiver<Request>,
        frame_timeout: Duration,
        episode_id: String,
        policy_version: i64,
        max_steps: u32,
        first: (RobotFrame, Reply<WaypointsReply>),
    ) -> Self {
        Self {
            name,
            rx,
            frame_timeout,
            episode_id,
            policy_version,
            max_steps,
            step: 0,
            last: Some(first.0),
            pending: Some(first.1),
            ended: None,
            deferred: None,
        }
    }

    fn observation(&self, collision: bool) -> Observation {
        let f = self.last.as_ref().expect("an episode has a frame");
        Observation { frame: f.frame.clone(), step: self.step, t_micros: f.t_micros, collision }
    }

    fn answer(&mut self, waypoints: [[f32; 3]; 8], stop: bool, episode_done: bool) {
        if let Some(reply) = self.pending.take() {
            // A robot that has gone away does not take its answer; nothing to do about it.
            let _ = reply.send(Ok(WaypointsReply {
                episode_id: self.episode_id.clone(),
                step: self.step,
                waypoints,
                stop,
                episode_done,
                policy_version: self.policy_version,
            }));
        }
    }

    /// Answers a frame still waiting (the episode ended without another action for it).
    pub(crate) fn finish(&mut self) {
        self.answer([[0.0; 3]; 8], false, true);
    }

    fn ended_here(&mut self, cause: EndCause) -> Result<StepOutcome, SimError> {
        self.ended = Some(cause);
        Ok(StepOutcome {
            observation: self.observation(false),
            collision: false,
            done: true,
            stopped: false,
            ended_without_outcome: true,
            timing: StepTiming::default(),
        })
    }

    /// The lake row of the current frame: the robot's JPEG as sent, its odometry and clock.
    /// After a stop the last frame is recorded again one step later (the robot did not move).
    pub(crate) fn frame_row(&self, run_id: &str, obs: &Observation) -> ObservationRow {
        let f = self.last.as_ref().expect("an episode has a frame");
        let restamped = (obs.step - self.step.min(obs.step)) as i64;
        ObservationRow {
            obs_id: format!("{}-s{:03}", self.episode_id, obs.step),
            run_id: run_id.to_string(),
            episode_id: Some(self.episode_id.clone()),
            step: obs.step as i64,
            t: TimestampMicros(obs.t_micros + restamped * STEP_MICROS),
            pose_x: f.odometry.map(|p| p[0]),
            pose_y: f.odometry.map(|p| p[1]),
            pose_yaw: f.odometry.map(|p| p[2]),
            pose_source: if f.odometry.is_some() { "odometry" } else { "none" }.into(),
            image: f.jpeg.clone(),
            image_format: "jpeg".into(),
            width: f.frame.width as i32,
            height: f.frame.height as i32,
            embedding: None,
            collision: obs.collision,
        }
    }

    pub(crate) fn first_odometry(&self) -> Option<[f32; 3]> {
        self.last.as_ref().and_then(|f| f.odometry)
    }
}

impl Environment for BridgeEnvironment<'_> {
    /// The episode's first frame (it arrived before the walk began).
    fn reset(&mut self, _spec: &EpisodeSpec) -> Result<Observation, SimError> {
        let collision = self.last.as_ref().is_some_and(|f| f.collision);
        Ok(self.observation(collision))
    }

    fn step(&mut self, action: &Action) -> Result<StepOutcome, SimError> {
        if self.ended.is_some() {
            return Err(SimError::EpisodeOver);
        }
        self.answer(action.waypoints, action.stop, action.stop);
        if action.stop {
            self.ended = Some(EndCause::Stopped);
            let mut observation = self.observation(false);
            observation.step += 1;
            return Ok(StepOutcome {
                observation,
                collision: false,
                done: true,
                stopped: true,
                ended_without_outcome: false,
                timing: StepTiming::default(),
            });
        }
        loop {
            match self.rx.recv_timeout(self.frame_timeout) {
                Ok(Request::Frame { frame, reply }) => {
                    let before = self.last.as_ref().map_or(i64::MIN, |f| f.t_micros);
                    if frame.t_micros < before {
                        let _ = reply.send(Err(ApiError::new(
                            400,
                            format!(
                                "t_micros {} is before the last frame's {before}: the robot's clock must not go backwards",
                                frame.t_micros
                            ),
                        )));
                        continue;
                    }
                    self.step += 1;
                    let collision = frame.collision;
                    self.last = Some(*frame);
                    self.pending = Some(reply);
                    let done = self.step >= self.max_steps;
                    if done {
                        self.ended = Some(EndCause::StepCap);
                        self.finish();
                    }
                    return Ok(StepOutcome {
                        observation: self.observation(collision),
                        collision,
                        done,
                        stopped: false,
                        ended_without_outcome: false,
                        timing: StepTiming::default(),
                    });
                }
                Ok(r @ Request::Instruction { .. }) => {
                    self.deferred = Some(r);
                    return self.ended_here(EndCause::NewInstruction);
                }
                Ok(r @ Request::End { .. }) => {
                    self.deferred = Some(r);
                    return self.ended_here(EndCause::EndedByRobot);
                }
                Ok(r @ Request::Close) => {
                    // The agent ends the session after committing the episode.
                    self.deferred = Some(r);
                    return self.ended_here(EndCause::Closed);
                }
                Err(RecvTimeoutError::Disconnected) => return self.ended_here(EndCause::Closed),
                Err(RecvTimeoutError::Timeout) => return self.ended_here(EndCause::Timeout),
            }
        }
    }

    fn source(&self) -> String {
        self.name.clone()
    }
}
