//! The bridge's wire protocol: JSON bodies of the HTTP API and the messages of the WebSocket
//! API (the same structs; a WebSocket message adds a `"type"` tag). Documented in
//! `docs/bridge/README.md` and `docs/bridge/openapi.json`; a test checks the documents'
//! examples against these types.

use serde::{Deserialize, Serialize};

/// The protocol's version, in the path of every endpoint (`/v1/...`).
pub const PROTOCOL_VERSION: &str = "v1";

/// `POST /v1/sessions`: a robot opens a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenSession {
    /// The robot's name: letters, digits, `-` and `_`, at most 64 (it is part of row ids).
    pub robot_id: String,
}

/// The answer to [`OpenSession`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionOpened {
    pub session_id: String,
    /// The lake run every episode of the session is written to.
    pub run_id: String,
    pub robot_id: String,
    /// Largest frame body accepted, bytes of JPEG.
    pub max_frame_bytes: usize,
    /// An episode ends by itself after this many steps (the paper's 300).
    pub max_steps: u32,
}

/// `POST /v1/sessions/{id}/instruction`: starts an episode towards a goal. `text: null` asks
/// the server to pick one of its own self-instructions (from the latest round over the
/// memory). An instruction during an episode ends that episode first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InstructionRequest {
    pub text: Option<String>,
}

/// The goal the hybrid retriever chose for an instruction; the episode has begun.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalChosen {
    pub episode_id: String,
    pub instruction: String,
    /// Set when the instruction was one of the server's own.
    pub instruction_id: Option<String>,
    /// `memory` or `gallery`.
    pub source: String,
    /// Memory entry id or gallery id.
    pub goal_id: String,
    pub caption: String,
    /// The VLM's selection confidence (also when the gallery was used because it was low).
    pub confidence: Option<f32>,
    /// Why the gallery was used (`empty_memory`, `sparse_memory`, `low_confidence`).
    pub fallback_reason: Option<String>,
    /// The checkpoint version that will act (0 = the shipped pretrained policy).
    pub policy_version: i64,
}

/// One camera frame. `POST /v1/sessions/{id}/frames`, or a WebSocket `frame` message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameMessage {
    /// The robot's clock, microseconds (any epoch; it must not go backwards in a session).
    pub t_micros: i64,
    /// The camera image, JPEG, base64 (standard alphabet, with padding).
    pub jpeg_b64: String,
    /// Odometry pose (x, y, yaw in radians) in the robot's map frame, when it has one.
    #[serde(default)]
    pub odometry: Option<[f32; 3]>,
    /// The robot's bumper or laser says it collided during the last step.
    #[serde(default)]
    pub collision: bool,
}

/// The answer to a frame: 8 egocentric waypoints (the paper's action, see
/// `alldaynav_sim::env::Action`) to execute the first of, and whether the episode is over.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaypointsReply {
    pub episode_id: String,
    /// The frame's step within the episode (0 = the first frame after the instruction).
    pub step: u32,
    /// (dx, dy, dtheta) each in [-1, 1]: dx, dy times 0.25 m, dtheta times 30 degrees, each
    /// relative to the waypoint before (the first to the current pose), x forward, y left.
    pub waypoints: [[f32; 3]; 8],
    /// The policy stops here: the episode is over.
    pub stop: bool,
    /// The episode is over (stopped, or this frame reached the step cap): send an
    /// instruction to begin the next one.
    pub episode_done: bool,
    pub policy_version: i64,
}

/// `POST /v1/sessions/{id}/end`: the robot ends the episode itself (an operator, a fault).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EndEpisode {
    /// Free text recorded in the server's log.
    #[serde(default)]
    pub reason: Option<String>,
}

/// An episode written to the lake.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeEnded {
    pub episode_id: String,
    /// Frames recorded (the first included).
    pub frames: u32,
    /// Transitions recorded (steps whose result was seen).
    pub transitions: u32,
    /// The policy stopped and the reward model called it a success (similarity >= 0.75).
    pub reward_success: bool,
    /// The sum of the episode's rewards.
    pub episode_return: f32,
    /// `stopped`, `step_cap`, `ended_by_robot`, `new_instruction`, `timeout` or `closed`.
    pub ended: String,
}

/// The body of every 4xx and 5xx answer, and of a WebSocket `error` message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ErrorBody {
    pub status: u16,
    pub error: String,
}

/// `GET /v1/health` (no token needed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Health {
    pub status: String,
    pub run_id: String,
    pub sessions: usize,
    pub protocol: String,
}

/// A message from the robot on `GET /v1/sessions/{id}/ws`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ClientMessage {
    Instruction(InstructionRequest),
    Frame(FrameMessage),
    EndEpisode(EndEpisode),
}

/// A message from the server on the WebSocket: one per client message, in order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    Goal(GoalChosen),
    Waypoints(WaypointsReply),
    EpisodeEnded(EpisodeEnded),
    Error(ErrorBody),
}

/// A robot id that is safe in row ids and file names.
pub fn valid_robot_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 64
        && id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn websocket_messages_are_tagged() {
        let m = ClientMessage::Instruction(InstructionRequest { text: Some("go".into()) });
        let j = serde_json::to_string(&m).unwrap();
        assert_eq!(j, r#"{"type":"instruction","text":"go"}"#);
        let back: ClientMessage =
            serde_json::from_str(r#"{"type":"frame","t_micros":5,"jpeg_b64":"AA=="}"#).unwrap();
        assert_eq!(
            back,
            ClientMessage::Frame(FrameMessage {
                t_micros: 5,
                jpeg_b64: "AA==".into(),
                odometry: None,
                collision: false
            })
        );
        assert!(serde_json::from_str::<ClientMessage>(r#"{"type":"dance"}"#).is_err());
        assert!(
            serde_json::from_str::<OpenSession>(r#"{"robot_id":"a","extra":1}"#).is_err(),
            "unknown fields are refused"
        );
    }

    /// Every JSON example in docs/bridge/README.md is one of our messages, and the OpenAPI
    /// document names every route of the router.
    #[test]
    fn the_documents_match_the_types() {
        let doc = include_str!("../../../docs/bridge/README.md");
        let mut n = 0;
        for block in doc.split("```json").skip(1) {
            let json = block.split("```").next().unwrap().trim();
            let ok = serde_json::from_str::<ClientMessage>(json).is_ok()
                || serde_json::from_str::<ServerMessage>(json).is_ok()
                || serde_json::from_str::<FrameMessage>(json).is_ok()
                || serde_json::from_str::<WaypointsReply>(json).is_ok()
                || serde_json::from_str::<GoalChosen>(json).is_ok()
                || serde_json::from_str::<EpisodeEnded>(json).is_ok();
            assert!(ok, "not a protocol message: {json}");
            n += 1;
        }
        assert!(n >= 8, "{n} examples");
        let api: serde_json::Value = serde_json::from_str(crate::server::OPENAPI).unwrap();
        for path in [
            "/v1/health",
            "/v1/openapi.json",
            "/v1/sessions",
            "/v1/sessions/{id}",
            "/v1/sessions/{id}/instruction",
            "/v1/sessions/{id}/frames",
            "/v1/sessions/{id}/end",
            "/v1/sessions/{id}/ws",
        ] {
            assert!(api["paths"].get(path).is_some(), "{path} missing from openapi.json");
        }
        let server_rs = include_str!("server.rs");
        let routes = server_rs.matches(".route(\"").count();
        assert_eq!(routes, 8, "a route was added: document it in openapi.json");
    }

    #[test]
    fn robot_ids() {
        assert!(valid_robot_id("tb4-kitchen_2"));
        assert!(!valid_robot_id(""));
        assert!(!valid_robot_id("a'b"));
        assert!(!valid_robot_id(&"x".repeat(65)));
    }
}
