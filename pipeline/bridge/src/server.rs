//! The bridge server: axum on tokio.
//!
//! Security and bad input: every endpoint but `GET /v1/health` and `GET /v1/openapi.json`
//! needs `Authorization: Bearer <token>` (the token comes from the operator, never a default,
//! and is compared in constant time); bodies are limited to what the largest frame needs;
//! malformed JSON, unknown fields, frames that are not JPEG or do not decode, frames over the
//! size limits and unknown sessions get a 4xx answer whose JSON body says what was wrong
//! ([`ErrorBody`]). Each session has its own thread and a bounded queue, so a robot that is
//! slow or gone holds up only itself: its episode ends after `frame_timeout_s` without frames,
//! its session after `session_idle_s` without requests.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::mpsc::{Sender, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use alldaynav_lake::{Lake, Scan, WriteContext};
use alldaynav_models::ImageTextEmbedder;
use alldaynav_models::policy::VlaPolicy;
use alldaynav_models::vlm::Vlm;
use alldaynav_schemas::RunRow;
use axum::Router;
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::ws::{
    Message, WebSocket, WebSocketUpgrade, rejection::WebSocketUpgradeRejection,
};
use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use base64::Engine;
use serde::Serialize;
use serde::de::DeserializeOwned;
use tokio::sync::oneshot;
use tracing::{info, warn};

use crate::BridgeError;
use crate::config::ServeConfig;
use crate::env::{ApiError, Request, RobotFrame};
use crate::protocol::{
    ClientMessage, EndEpisode, ErrorBody, FrameMessage, Health, InstructionRequest, OpenSession,
    PROTOCOL_VERSION, ServerMessage, SessionOpened, valid_robot_id,
};
use crate::session::{MemoryWork, SessionInfo, Shared, run_memory_worker, run_session};

/// The OpenAPI description served at `GET /v1/openapi.json`.
pub const OPENAPI: &str = include_str!("../../../docs/bridge/openapi.json");

/// Shortest bearer token accepted.
pub const MIN_TOKEN_LEN: usize = 16;

/// What a server is made of.
pub struct BridgeOptions {
    pub lake: Lake,
    /// The local lake folder, for `follow_optimiser` (checkpoint files live under it).
    pub lake_dir: Option<PathBuf>,
    pub embedder: Arc<dyn ImageTextEmbedder>,
    pub vlm: Arc<dyn Vlm>,
    pub policy: VlaPolicy,
    /// The policy's checkpoint version (0 for the shipped pretrained one).
    pub policy_version: i64,
    pub config: ServeConfig,
    pub token: String,
}

/// An open session.
struct SessionHandle {
    tx: SyncSender<Request>,
    thread: std::thread::JoinHandle<()>,
}

/// A running bridge.
pub struct Bridge {
    shared: Arc<Shared>,
    token: String,
    sessions: Mutex<BTreeMap<String, SessionHandle>>,
    next_session: AtomicU64,
    memory_tx: Mutex<Option<Sender<MemoryWork>>>,
    memory_thread: Mutex<Option<std::thread::JoinHandle<()>>>,
    /// The run's lease, held while the bridge serves (one writer per run).
    _lease: Option<alldaynav_lake::RunLease>,
}

impl Bridge {
    /// Records the run (or continues it) and starts the memory worker. Must be called inside
    /// a multi-threaded tokio runtime.
    pub async fn start(opts: BridgeOptions) -> Result<Arc<Self>, BridgeError> {
        let cfg = opts.config;
        cfg.check()?;
        if opts.token.len() < MIN_TOKEN_LEN {
            return Err(BridgeError::Config(format!(
                "the bearer token must be at least {MIN_TOKEN_LEN} characters (set ALLDAYNAV_BRIDGE_TOKEN or --token-file)"
            )));
        }
        let lease = opts.lake.lease_run(&cfg.run_id, alldaynav_lake::WriterRole::Bridge)?;
        let next = continue_run(&opts.lake, &cfg).await?;
        // The hybrid goal falls back to the gallery: load it into a lake that lacks it.
        alldaynav_jobs::gallery::ensure_gallery(&opts.lake, opts.embedder.as_ref()).await?;
        let shared = Arc::new(Shared {
            lake: opts.lake,
            lake_dir: opts.lake_dir,
            embedder: opts.embedder,
            vlm: opts.vlm,
            policy: Arc::new(opts.policy),
            policy_version: opts.policy_version,
            config: cfg,
            next_episode: AtomicU32::new(next),
            started_micros: alldaynav_lake::now_micros().0,
            runtime: tokio::runtime::Handle::current(),
        });
        let (memory_tx, memory_rx) = std::sync::mpsc::channel();
        let worker = {
            let shared = shared.clone();
            std::thread::Builder::new()
                .name("bridge-memory".into())
                .spawn(move || run_memory_worker(shared, memory_rx))
                .map_err(|e| BridgeError::Io { what: "memory worker thread".into(), source: e })?
        };
        info!(run = %shared.config.run_id, first_episode = next, "bridge started");
        Ok(Arc::new(Self {
            shared,
            token: opts.token,
            sessions: Mutex::new(BTreeMap::new()),
            next_session: AtomicU64::new(0),
            memory_tx: Mutex::new(Some(memory_tx)),
            memory_thread: Mutex::new(Some(worker)),
            _lease: lease,
        }))
    }

    pub fn config(&self) -> &ServeConfig {
        &self.shared.config
    }

    /// The HTTP and WebSocket routes.
    pub fn router(self: &Arc<Self>) -> Router {
        let cfg = &self.shared.config;
        // A frame body: the JPEG in base64 plus a little JSON around it.
        let body_limit = cfg.max_frame_bytes.div_ceil(3) * 4 + 4096;
        let protected = Router::new()
            .route("/v1/sessions", post(open_session))
            .route("/v1/sessions/{id}", axum::routing::delete(close_session))
            .route("/v1/sessions/{id}/instruction", post(instruction))
            .route("/v1/sessions/{id}/frames", post(frame))
            .route("/v1/sessions/{id}/end", post(end_episode))
            .route("/v1/sessions/{id}/ws", get(websocket))
            .route_layer(axum::middleware::from_fn_with_state(self.clone(), authorise))
            .layer(DefaultBodyLimit::max(body_limit));
        Router::new()
            .route("/v1/health", get(health))
            .route("/v1/openapi.json", get(openapi))
            .merge(protected)
            .fallback(|| async { error(404, "no such endpoint; see GET /v1/openapi.json") })
            .with_state(self.clone())
    }

    /// Serves on `listener` until `shutdown` resolves, then closes every session.
    pub async fn serve(
        self: Arc<Self>,
        listener: tokio::net::TcpListener,
        shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    ) -> Result<(), BridgeError> {
        let app = self.router();
        axum::serve(listener, app)
            .with_graceful_shutdown(shutdown)
            .await
            .map_err(|e| BridgeError::Io { what: "bridge server".into(), source: e })?;
        let me = self.clone();
        tokio::task::spawn_blocking(move || me.shutdown())
            .await
            .map_err(|e| BridgeError::Config(format!("bridge shutdown: {e}")))?;
        Ok(())
    }

    /// Closes every session (an episode in progress is committed as `closed`) and waits for
    /// the memory worker to finish its queue. Blocks: call it off the runtime's threads.
    pub fn shutdown(&self) {
        let sessions = std::mem::take(&mut *self.sessions.lock().expect("sessions lock"));
        for (_, s) in sessions {
            let _ = s.tx.send(Request::Close);
            if s.thread.join().is_err() {
                warn!("a bridge session thread panicked");
            }
        }
        drop(self.memory_tx.lock().expect("memory lock").take());
        let worker = self.memory_thread.lock().expect("memory lock").take();
        if worker.is_some_and(|t| t.join().is_err()) {
            warn!("the bridge memory worker panicked");
        }
    }

    fn open(&self, robot_id: String) -> Result<SessionOpened, ApiError> {
        let cfg = &self.shared.config;
        if !valid_robot_id(&robot_id) {
            return Err(ApiError::new(
                400,
                "robot_id: 1 to 64 letters, digits, `-` or `_` (it becomes part of row ids)",
            ));
        }
        let mut sessions = self.sessions.lock().expect("sessions lock");
        sessions.retain(|_, s| !s.thread.is_finished());
        if sessions.len() >= cfg.max_sessions {
            return Err(ApiError::new(
                503,
                format!(
                    "{} sessions are open, the most this server takes; close one",
                    sessions.len()
                ),
            ));
        }
        let number = self.next_session.fetch_add(1, Ordering::SeqCst);
        let session_id = format!("{robot_id}-{number:04}");
        let (tx, rx) = std::sync::mpsc::sync_channel(cfg.queue_per_session);
        let memory = self
            .memory_tx
            .lock()
            .expect("memory lock")
            .clone()
            .ok_or_else(|| ApiError::new(503, "the server is shutting down"))?;
        let info =
            SessionInfo { session_id: session_id.clone(), robot_id: robot_id.clone(), number };
        let shared = self.shared.clone();
        let thread = std::thread::Builder::new()
            .name(format!("bridge-{session_id}"))
            .spawn(move || run_session(shared, info, rx, memory))
            .map_err(|e| ApiError::new(500, format!("cannot start the session thread: {e}")))?;
        sessions.insert(session_id.clone(), SessionHandle { tx, thread });
        Ok(SessionOpened {
            session_id,
            run_id: cfg.run_id.clone(),
            robot_id,
            max_frame_bytes: cfg.max_frame_bytes,
            max_steps: cfg.max_steps,
        })
    }

    fn close(&self, id: &str) -> Result<(), ApiError> {
        let s = self.sessions.lock().expect("sessions lock").remove(id);
        let s = s.ok_or_else(|| unknown_session(id))?;
        // Never block the async thread: with a full queue, dropping the last sender closes
        // the session as soon as the requests already queued are served.
        let _ = s.tx.try_send(Request::Close);
        Ok(())
    }

    /// Sends `make(reply)` to session `id` and waits for the answer.
    async fn ask<T>(
        &self,
        id: &str,
        make: impl FnOnce(oneshot::Sender<Result<T, ApiError>>) -> Request,
    ) -> Result<T, ApiError> {
        let tx = {
            let sessions = self.sessions.lock().expect("sessions lock");
            sessions.get(id).map(|s| s.tx.clone()).ok_or_else(|| unknown_session(id))?
        };
        let (reply, answer) = oneshot::channel();
        match tx.try_send(make(reply)) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                return Err(ApiError::new(
                    429,
                    format!(
                        "session `{id}` has {} requests waiting; wait for each answer before the next",
                        self.shared.config.queue_per_session
                    ),
                ));
            }
            Err(TrySendError::Disconnected(_)) => {
                self.sessions.lock().expect("sessions lock").remove(id);
                return Err(ApiError::new(
                    404,
                    format!("session `{id}` was closed (idle too long); open a new one"),
                ));
            }
        }
        let wait = Duration::from_secs_f64(self.shared.config.reply_timeout_s);
        match tokio::time::timeout(wait, answer).await {
            Ok(Ok(r)) => r,
            Ok(Err(_)) => Err(ApiError::new(500, format!("session `{id}` ended before answering"))),
            Err(_) => Err(ApiError::new(504, format!("session `{id}` did not answer in {wait:?}"))),
        }
    }

    /// Base64 and JPEG decoding and the size limits, off the async threads.
    async fn decode_frame(&self, m: FrameMessage) -> Result<RobotFrame, ApiError> {
        let (max_bytes, max_pixels) =
            (self.shared.config.max_frame_bytes, self.shared.config.max_frame_pixels);
        tokio::task::spawn_blocking(move || decode_frame(m, max_bytes, max_pixels))
            .await
            .map_err(|e| ApiError::new(500, format!("frame decoding: {e}")))?
    }
}

/// The episode index a run continues from (0 for a new run, which is recorded).
async fn continue_run(lake: &Lake, cfg: &ServeConfig) -> Result<u32, BridgeError> {
    let filter = format!("run_id = {}", alldaynav_lake::sql_string(&cfg.run_id));
    let runs: Vec<RunRow> = lake.read(None, &Scan::default().filter(filter)).await?;
    if let Some(run) = runs.first() {
        if run.kind != "bridge" {
            return Err(BridgeError::Config(format!(
                "run `{}` is in the lake as a `{}` run, not a bridge run; serve with another --run",
                cfg.run_id, run.kind
            )));
        }
        // An episode cut off by a crash has frames and no row: its index is not reused.
        let (next, _) = alldaynav_jobs::explore::episodes_begun(lake, &cfg.run_id).await?;
        return Ok(next);
    }
    let row = RunRow {
        run_id: cfg.run_id.clone(),
        kind: "bridge".into(),
        // A robot run is real time: its start is the wall clock's.
        started_at: alldaynav_lake::now_micros(),
        seed: cfg.seed as i64,
        config_json: serde_json::to_string(cfg).map_err(alldaynav_jobs::JobError::from)?,
        code_version: env!("CARGO_PKG_VERSION").into(),
        scene: cfg.scene.clone(),
        source: "bridge".into(),
    };
    lake.append(
        &[row],
        &WriteContext::new("bridge", format!("{}/server", cfg.run_id)).with_params(cfg),
    )
    .await?;
    Ok(0)
}

/// A frame as the robot sent it, checked and decoded.
pub(crate) fn decode_frame(
    m: FrameMessage,
    max_bytes: usize,
    max_pixels: u64,
) -> Result<RobotFrame, ApiError> {
    if m.jpeg_b64.len() > max_bytes.div_ceil(3) * 4 {
        return Err(ApiError::new(413, format!("frame over {max_bytes} bytes of JPEG")));
    }
    let jpeg = base64::engine::general_purpose::STANDARD
        .decode(m.jpeg_b64.as_bytes())
        .map_err(|e| ApiError::new(400, format!("jpeg_b64 is not base64: {e}")))?;
    if jpeg.len() > max_bytes {
        return Err(ApiError::new(413, format!("frame over {max_bytes} bytes of JPEG")));
    }
    if !jpeg.starts_with(&[0xFF, 0xD8]) {
        return Err(ApiError::new(415, "jpeg_b64 is not a JPEG (no FF D8 start of image)"));
    }
    let reader =
        image::ImageReader::with_format(std::io::Cursor::new(&jpeg), image::ImageFormat::Jpeg);
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| ApiError::new(400, format!("the JPEG does not decode: {e}")))?;
    if w as u64 * h as u64 > max_pixels {
        return Err(ApiError::new(
            413,
            format!("frame is {w}x{h}, over the limit of {max_pixels} pixels"),
        ));
    }
    let img = image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg)
        .map_err(|e| ApiError::new(400, format!("the JPEG does not decode: {e}")))?
        .to_rgb8();
    if m.odometry.is_some_and(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(ApiError::new(400, "odometry holds a value that is not finite"));
    }
    let (width, height) = img.dimensions();
    Ok(RobotFrame {
        t_micros: m.t_micros,
        jpeg,
        frame: alldaynav_sim::Frame { width, height, rgb: img.into_raw() },
        odometry: m.odometry,
        collision: m.collision,
    })
}

fn unknown_session(id: &str) -> ApiError {
    ApiError::new(404, format!("no session `{id}`; open one with POST /v1/sessions"))
}

fn error(status: u16, message: impl Into<String>) -> Response {
    let body = ErrorBody { status, error: message.into() };
    let code = StatusCode::from_u16(status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
    (code, axum::Json(body)).into_response()
}

fn answer<T: Serialize>(r: Result<T, ApiError>) -> Response {
    match r {
        Ok(v) => axum::Json(v).into_response(),
        Err(e) => error(e.status, e.message),
    }
}

/// A JSON body of type `T`, or the 4xx that says why not.
fn parse<T: DeserializeOwned>(body: Result<Bytes, BytesRejection>) -> Result<T, ApiError> {
    let bytes = body.map_err(|r| {
        let status = r.status().as_u16();
        if status == 413 {
            ApiError::new(413, "request body over the size limit")
        } else {
            ApiError::new(status, r.body_text())
        }
    })?;
    serde_json::from_slice(&bytes).map_err(|e| ApiError::new(400, format!("malformed JSON: {e}")))
}

async fn authorise(
    State(b): State<Arc<Bridge>>,
    headers: HeaderMap,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let given = headers
        .get(axum::http::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    match given {
        Some(t) if constant_time_eq(t.as_bytes(), b.token.as_bytes()) => next.run(request).await,
        Some(_) => error(401, "wrong bearer token"),
        None => error(401, "missing `Authorization: Bearer <token>`"),
    }
}

/// Equal slices, in time that does not depend on where they differ.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn health(State(b): State<Arc<Bridge>>) -> Response {
    let sessions = b
        .sessions
        .lock()
        .expect("sessions lock")
        .values()
        .filter(|s| !s.thread.is_finished())
        .count();
    axum::Json(Health {
        status: "ok".into(),
        run_id: b.shared.config.run_id.clone(),
        sessions,
        protocol: PROTOCOL_VERSION.into(),
    })
    .into_response()
}

async fn openapi() -> Response {
    ([(axum::http::header::CONTENT_TYPE, "application/json")], OPENAPI).into_response()
}

async fn open_session(
    State(b): State<Arc<Bridge>>,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    match parse::<OpenSession>(body).and_then(|m| b.open(m.robot_id)) {
        Ok(s) => (StatusCode::CREATED, axum::Json(s)).into_response(),
        Err(e) => error(e.status, e.message),
    }
}

async fn close_session(State(b): State<Arc<Bridge>>, Path(id): Path<String>) -> Response {
    match b.close(&id) {
        Ok(()) => StatusCode::NO_CONTENT.into_response(),
        Err(e) => error(e.status, e.message),
    }
}

async fn instruction(
    State(b): State<Arc<Bridge>>,
    Path(id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    let r = match parse::<InstructionRequest>(body) {
        Ok(m) => ask_instruction(&b, &id, m.text).await,
        Err(e) => Err(e),
    };
    answer(r)
}

async fn frame(
    State(b): State<Arc<Bridge>>,
    Path(id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    answer(serve_frame(&b, &id, parse::<FrameMessage>(body)).await)
}

async fn serve_frame(
    b: &Bridge,
    id: &str,
    m: Result<FrameMessage, ApiError>,
) -> Result<crate::protocol::WaypointsReply, ApiError> {
    let f = b.decode_frame(m?).await?;
    b.ask(id, |reply| Request::Frame { frame: Box::new(f), reply }).await
}

async fn end_episode(
    State(b): State<Arc<Bridge>>,
    Path(id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    let r = match parse::<EndEpisode>(body) {
        Ok(m) => b.ask(&id, |reply| Request::End { reason: m.reason, reply }).await,
        Err(e) => Err(e),
    };
    answer(r)
}

async fn websocket(
    State(b): State<Arc<Bridge>>,
    Path(id): Path<String>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    let ws = match ws {
        Ok(ws) => ws,
        Err(r) => return error(r.status().as_u16(), r.body_text()),
    };
    if !b.sessions.lock().expect("sessions lock").contains_key(&id) {
        let e = unknown_session(&id);
        return error(e.status, e.message);
    }
    let limit = b.shared.config.max_frame_bytes.div_ceil(3) * 4 + 4096;
    ws.max_message_size(limit).on_upgrade(move |socket| serve_websocket(b, id, socket))
}

/// One answer per message, in order, until the robot closes the socket.
async fn serve_websocket(b: Arc<Bridge>, id: String, mut socket: WebSocket) {
    while let Some(Ok(msg)) = socket.recv().await {
        let reply = match msg {
            Message::Text(text) => match serde_json::from_str::<ClientMessage>(&text) {
                Ok(m) => serve_message(&b, &id, m).await,
                Err(e) => ServerMessage::Error(ErrorBody {
                    status: 400,
                    error: format!("malformed message: {e}"),
                }),
            },
            Message::Binary(_) => ServerMessage::Error(ErrorBody {
                status: 400,
                error: "send JSON text messages (see docs/bridge/README.md)".into(),
            }),
            Message::Close(_) => break,
            Message::Ping(_) | Message::Pong(_) => continue,
        };
        let text = serde_json::to_string(&reply).unwrap_or_default();
        if socket.send(Message::Text(text.into())).await.is_err() {
            break;
        }
    }
}

/// Asks session `id` for the goal of an instruction (or of one of the server's own when
/// `None`). A text that is empty or over 2,000 bytes is refused (400) here, before it reaches
/// the session: there it would end the episode in progress and use up an episode number.
async fn ask_instruction(
    b: &Bridge,
    id: &str,
    text: Option<String>,
) -> Result<crate::protocol::GoalChosen, ApiError> {
    match text.as_deref() {
        Some(t) if t.trim().is_empty() => {
            return Err(ApiError::new(400, "instruction text is empty"));
        }
        Some(t) if t.len() > 2_000 => {
            return Err(ApiError::new(400, "instruction text is longer than 2,000 bytes"));
        }
        _ => {}
    }
    b.ask(id, |reply| Request::Instruction { text, reply }).await
}

async fn serve_message(b: &Bridge, id: &str, m: ClientMessage) -> ServerMessage {
    let r = match m {
        ClientMessage::Instruction(i) => {
            ask_instruction(b, id, i.text).await.map(ServerMessage::Goal)
        }
        ClientMessage::Frame(f) => serve_frame(b, id, Ok(f)).await.map(ServerMessage::Waypoints),
        ClientMessage::EndEpisode(e) => b
            .ask(id, |reply| Request::End { reason: e.reason, reply })
            .await
            .map(ServerMessage::EpisodeEnded),
    };
    r.unwrap_or_else(|e| ServerMessage::Error(ErrorBody { status: e.status, error: e.message }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_comparison() {
        assert!(constant_time_eq(b"abcdef", b"abcdef"));
        assert!(!constant_time_eq(b"abcdef", b"abcdeg"));
        assert!(!constant_time_eq(b"abc", b"abcdef"));
    }

    #[test]
    fn frames_are_checked() {
        let img = image::RgbImage::from_pixel(8, 6, image::Rgb([10, 200, 30]));
        let mut jpeg = std::io::Cursor::new(Vec::new());
        img.write_to(&mut jpeg, image::ImageFormat::Jpeg).unwrap();
        let jpeg = jpeg.into_inner();
        let b64 = |b: &[u8]| base64::engine::general_purpose::STANDARD.encode(b);
        let msg =
            |s: String| FrameMessage { t_micros: 1, jpeg_b64: s, odometry: None, collision: false };
        let f = decode_frame(msg(b64(&jpeg)), 1 << 20, 1 << 20).unwrap();
        assert_eq!((f.frame.width, f.frame.height), (8, 6));
        assert_eq!(decode_frame(msg("@@".into()), 1 << 20, 1 << 20).unwrap_err().status, 400);
        assert_eq!(
            decode_frame(msg(b64(b"\x89PNG....")), 1 << 20, 1 << 20).unwrap_err().status,
            415
        );
        let mut cut = jpeg.clone();
        cut.truncate(20);
        assert_eq!(decode_frame(msg(b64(&cut)), 1 << 20, 1 << 20).unwrap_err().status, 400);
        assert_eq!(decode_frame(msg(b64(&jpeg)), 1 << 20, 47).unwrap_err().status, 413);
        assert_eq!(decode_frame(msg(b64(&jpeg)), 16, 1 << 20).unwrap_err().status, 413);
        let mut m = msg(b64(&jpeg));
        m.odometry = Some([0.0, f32::NAN, 0.0]);
        assert_eq!(decode_frame(m, 1 << 20, 1 << 20).unwrap_err().status, 400);
    }
}
