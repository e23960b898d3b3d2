//! The Rust client of the bridge, and the robot-side loops built on it: the built-in
//! simulator as a robot ([`drive_simulator`]), and the replay of a recorded run, such as an
//! ingested MCAP log ([`replay_frames`]). `scripts/bridge_client.py` is the same client in
//! Python (standard library only).

use std::time::Duration;

use alldaynav_sim::env::{Action, EpisodeSpec};
use alldaynav_sim::{Environment, GroundTruth, SimConfig, Simulator};
use base64::Engine;
use futures::{SinkExt, StreamExt};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use serde::de::DeserializeOwned;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

use crate::BridgeError;
use crate::protocol::{
    ClientMessage, EndEpisode, EpisodeEnded, ErrorBody, FrameMessage, GoalChosen, Health,
    InstructionRequest, OpenSession, ServerMessage, SessionOpened, WaypointsReply,
};

/// The HTTP API.
#[derive(Debug, Clone)]
pub struct BridgeClient {
    http: reqwest::Client,
    base: String,
    token: String,
}

impl BridgeClient {
    /// `base` like `http://127.0.0.1:8765`.
    pub fn new(base: impl Into<String>, token: impl Into<String>) -> Result<Self, BridgeError> {
        let http = reqwest::Client::builder()
            .timeout(Duration::from_secs(60))
            .build()
            .map_err(|e| BridgeError::Client(e.to_string()))?;
        Ok(Self { http, base: base.into().trim_end_matches('/').to_string(), token: token.into() })
    }

    async fn call<B: Serialize, T: DeserializeOwned>(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<&B>,
    ) -> Result<T, BridgeError> {
        let mut req =
            self.http.request(method, format!("{}{path}", self.base)).bearer_auth(&self.token);
        if let Some(b) = body {
            req = req.json(b);
        }
        let res = req.send().await.map_err(|e| BridgeError::Client(e.to_string()))?;
        let status = res.status();
        let bytes = res.bytes().await.map_err(|e| BridgeError::Client(e.to_string()))?;
        if !status.is_success() {
            let message = serde_json::from_slice::<ErrorBody>(&bytes)
                .map(|e| e.error)
                .unwrap_or_else(|_| String::from_utf8_lossy(&bytes).into_owned());
            return Err(BridgeError::Server { status: status.as_u16(), message });
        }
        let bytes = if bytes.is_empty() { &b"null"[..] } else { &bytes[..] };
        serde_json::from_slice(bytes)
            .map_err(|e| BridgeError::Client(format!("unexpected answer to {path}: {e}")))
    }

    pub async fn health(&self) -> Result<Health, BridgeError> {
        self.call::<(), _>(reqwest::Method::GET, "/v1/health", None).await
    }

    pub async fn open(&self, robot_id: &str) -> Result<SessionOpened, BridgeError> {
        let body = OpenSession { robot_id: robot_id.into() };
        self.call(reqwest::Method::POST, "/v1/sessions", Some(&body)).await
    }

    pub async fn instruction(
        &self,
        session: &str,
        text: Option<&str>,
    ) -> Result<GoalChosen, BridgeError> {
        let body = InstructionRequest { text: text.map(str::to_string) };
        self.call(
            reqwest::Method::POST,
            &format!("/v1/sessions/{session}/instruction"),
            Some(&body),
        )
        .await
    }

    pub async fn frame(
        &self,
        session: &str,
        frame: &FrameMessage,
    ) -> Result<WaypointsReply, BridgeError> {
        self.call(reqwest::Method::POST, &format!("/v1/sessions/{session}/frames"), Some(frame))
            .await
    }

    pub async fn end(&self, session: &str, reason: &str) -> Result<EpisodeEnded, BridgeError> {
        let body = EndEpisode { reason: Some(reason.into()) };
        self.call(reqwest::Method::POST, &format!("/v1/sessions/{session}/end"), Some(&body)).await
    }

    pub async fn close(&self, session: &str) -> Result<(), BridgeError> {
        self.call::<(), ()>(reqwest::Method::DELETE, &format!("/v1/sessions/{session}"), None).await
    }

    /// The session's WebSocket.
    pub async fn websocket(&self, session: &str) -> Result<WsSession, BridgeError> {
        let url = format!("{}/v1/sessions/{session}/ws", self.base.replacen("http", "ws", 1));
        let mut req = url.into_client_request().map_err(|e| BridgeError::Client(e.to_string()))?;
        let auth = format!("Bearer {}", self.token)
            .parse()
            .map_err(|_| BridgeError::Client("the token is not a valid header value".into()))?;
        req.headers_mut().insert("authorization", auth);
        let (ws, _) = tokio_tungstenite::connect_async(req)
            .await
            .map_err(|e| BridgeError::Client(format!("WebSocket: {e}")))?;
        Ok(WsSession { ws })
    }
}

/// A session's WebSocket: one answer per message.
pub struct WsSession {
    ws: tokio_tungstenite::WebSocketStream<
        tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>,
    >,
}

impl WsSession {
    pub async fn request(&mut self, m: &ClientMessage) -> Result<ServerMessage, BridgeError> {
        let text = serde_json::to_string(m).map_err(|e| BridgeError::Client(e.to_string()))?;
        self.ws
            .send(Message::Text(text.into()))
            .await
            .map_err(|e| BridgeError::Client(format!("WebSocket send: {e}")))?;
        loop {
            let msg = self
                .ws
                .next()
                .await
                .ok_or_else(|| BridgeError::Client("WebSocket closed by the server".into()))?
                .map_err(|e| BridgeError::Client(format!("WebSocket: {e}")))?;
            if let Message::Text(t) = msg {
                return serde_json::from_str(&t)
                    .map_err(|e| BridgeError::Client(format!("unexpected message: {e}")));
            }
        }
    }

    pub async fn close(mut self) -> Result<(), BridgeError> {
        self.ws.close(None).await.map_err(|e| BridgeError::Client(e.to_string()))
    }
}

/// One session, over HTTP requests or its WebSocket.
pub enum Link {
    Http {
        client: BridgeClient,
        session: String,
    },
    /// Boxed: the socket's state is large beside an HTTP client.
    Ws(Box<WsSession>),
}

fn server_error(e: ErrorBody) -> BridgeError {
    BridgeError::Server { status: e.status, message: e.error }
}

fn unexpected(m: &ServerMessage) -> BridgeError {
    BridgeError::Client(format!("unexpected message {m:?}"))
}

impl Link {
    pub async fn instruction(&mut self, text: Option<&str>) -> Result<GoalChosen, BridgeError> {
        match self {
            Link::Http { client, session } => client.instruction(session, text).await,
            Link::Ws(ws) => {
                let m = ClientMessage::Instruction(InstructionRequest {
                    text: text.map(str::to_string),
                });
                match ws.request(&m).await? {
                    ServerMessage::Goal(g) => Ok(g),
                    ServerMessage::Error(e) => Err(server_error(e)),
                    other => Err(unexpected(&other)),
                }
            }
        }
    }

    pub async fn frame(&mut self, f: FrameMessage) -> Result<WaypointsReply, BridgeError> {
        match self {
            Link::Http { client, session } => client.frame(session, &f).await,
            Link::Ws(ws) => match ws.request(&ClientMessage::Frame(f)).await? {
                ServerMessage::Waypoints(w) => Ok(w),
                ServerMessage::Error(e) => Err(server_error(e)),
                other => Err(unexpected(&other)),
            },
        }
    }

    pub async fn end(&mut self, reason: &str) -> Result<EpisodeEnded, BridgeError> {
        match self {
            Link::Http { client, session } => client.end(session, reason).await,
            Link::Ws(ws) => {
                let m = ClientMessage::EndEpisode(EndEpisode { reason: Some(reason.into()) });
                match ws.request(&m).await? {
                    ServerMessage::EpisodeEnded(e) => Ok(e),
                    ServerMessage::Error(e) => Err(server_error(e)),
                    other => Err(unexpected(&other)),
                }
            }
        }
    }
}

/// A frame message for a JPEG.
pub fn frame_message(
    jpeg: &[u8],
    t_micros: i64,
    odometry: Option<[f32; 3]>,
    collision: bool,
) -> FrameMessage {
    FrameMessage {
        t_micros,
        jpeg_b64: base64::engine::general_purpose::STANDARD.encode(jpeg),
        odometry,
        collision,
    }
}

/// The built-in simulator as the robot.
#[derive(Debug, Clone, PartialEq)]
pub struct SimRobot {
    pub scene: String,
    pub episodes: u32,
    pub seed: u64,
    /// Cycled over the episodes; empty asks the server for its own instructions.
    pub instructions: Vec<String>,
}

/// What one episode driven through the bridge did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DrivenEpisode {
    pub episode_id: String,
    pub instruction: String,
    pub goal_source: String,
    pub frames: u32,
    pub stopped: bool,
    pub collisions: u32,
    pub path_length_m: f32,
}

/// Drives the simulator with the server's waypoints: per episode a random start, an
/// instruction, then frame, waypoints, step, until the server says the episode is over.
pub async fn drive_simulator(
    link: &mut Link,
    robot: &SimRobot,
) -> Result<Vec<DrivenEpisode>, BridgeError> {
    let file = alldaynav_sim::scenes::load(&robot.scene)?;
    let mut sim = Simulator::new(file, SimConfig::default())?;
    let mut rng = ChaCha8Rng::seed_from_u64(robot.seed);
    let mut out = Vec::new();
    for ep in 0..robot.episodes {
        sim.set_episode(ep)?;
        let start = sim.random_pose(&mut rng);
        // The server ends the episode (at its own step cap); the simulator does not.
        let spec = EpisodeSpec { start, goal: None, episode_index: ep, max_steps: u32::MAX };
        let mut obs = sim.reset(&spec)?;
        let text = match robot.instructions.len() {
            0 => None,
            n => Some(robot.instructions[ep as usize % n].as_str()),
        };
        let goal = link.instruction(text).await?;
        let mut done = DrivenEpisode {
            episode_id: goal.episode_id,
            instruction: goal.instruction,
            goal_source: goal.source,
            frames: 0,
            stopped: false,
            collisions: 0,
            path_length_m: 0.0,
        };
        loop {
            let jpeg = obs.frame.to_jpeg().map_err(|e| BridgeError::Client(e.to_string()))?;
            let reply = link
                .frame(frame_message(&jpeg, obs.t_micros, Some(sim.true_pose()), obs.collision))
                .await?;
            done.frames += 1;
            if reply.episode_done {
                done.stopped = reply.stop;
                break;
            }
            let step = sim.step(&Action { waypoints: reply.waypoints, stop: reply.stop })?;
            done.collisions += u32::from(step.collision);
            obs = step.observation;
        }
        done.path_length_m = sim.path_length();
        out.push(done);
    }
    Ok(out)
}

/// A recorded frame to replay.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedFrame {
    pub t_micros: i64,
    pub jpeg: Vec<u8>,
    pub odometry: Option<[f32; 3]>,
    pub collision: bool,
}

/// Replays recorded frames through the server (the waypoints are logged, not executed):
/// an instruction, then frames in order; a new instruction whenever the server ends the
/// episode. `rate_hz` paces the frames (`None`: as fast as answers come). Returns the
/// episodes begun.
pub async fn replay_frames(
    link: &mut Link,
    frames: &[RecordedFrame],
    instruction: Option<&str>,
    rate_hz: Option<f64>,
) -> Result<Vec<String>, BridgeError> {
    let mut episodes = Vec::new();
    let mut in_episode = false;
    let mut ticker = rate_hz.map(|hz| {
        let mut t = tokio::time::interval(Duration::from_secs_f64(1.0 / hz.max(1e-3)));
        t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        t
    });
    for f in frames {
        if !in_episode {
            episodes.push(link.instruction(instruction).await?.episode_id);
        }
        if let Some(t) = ticker.as_mut() {
            t.tick().await;
        }
        let reply = link.frame(frame_message(&f.jpeg, f.t_micros, f.odometry, f.collision)).await?;
        tracing::debug!(step = reply.step, first = ?reply.waypoints[0], stop = reply.stop, "replayed frame");
        in_episode = !reply.episode_done;
    }
    if in_episode {
        link.end("end of the recording").await?;
    }
    Ok(episodes)
}
