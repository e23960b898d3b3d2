//! The robot bridge (`alldaynav serve`): the paper's deployment, where the robot streams camera
//! frames to a server that runs the memory and the policy and answers with waypoints, while
//! every frame, transition, episode and memory decision goes into the lake as a run the
//! lifelong optimiser can train from.
//!
//! - [`protocol`]: the JSON messages of the HTTP and WebSocket API (`docs/bridge/`);
//! - [`server`]: the axum server: bearer token, size limits, sessions, WebSocket;
//! - [`env`]: [`env::BridgeEnvironment`], the robot as an `Environment`;
//! - `session`: a session's agent thread and the memory worker;
//! - [`client`]: the Rust client, and the robot-side loops that drive the simulator or
//!   replay a run (an ingested MCAP log) through a server;
//! - [`load`]: the loopback load test.

pub mod client;
pub mod config;
pub mod env;
pub mod load;
pub mod protocol;
pub mod server;
mod session;

pub use config::ServeConfig;
pub use server::{Bridge, BridgeOptions};

/// The bridge's errors.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error("configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Job(#[from] alldaynav_jobs::JobError),
    #[error(transparent)]
    Lake(#[from] alldaynav_lake::LakeError),
    #[error(transparent)]
    Sim(#[from] alldaynav_sim::SimError),
    #[error("I/O error at `{what}`: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("bridge client: {0}")]
    Client(String),
    /// An answer of the server other than success.
    #[error("bridge server answered {status}: {message}")]
    Server { status: u16, message: String },
}

impl From<BridgeError> for alldaynav_jobs::JobError {
    fn from(e: BridgeError) -> Self {
        match e {
            BridgeError::Job(j) => j,
            other => alldaynav_jobs::JobError::Config(other.to_string()),
        }
    }
}
