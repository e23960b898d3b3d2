//! `alldaynav ingest`: robot logs (MCAP from ROS 2 or Foxglove) into lake runs, and `export
//! mcap` back out. Decoders for ROS 2 CDR (`cdr`, `ros`) and the Foxglove schemas
//! (`foxglove`), the MCAP reading and topic discovery (`read`, also of a file still being
//! written), velocity commands as actions (`commands`), the ingest job (`ingest`) and the
//! writers (`export`, `lerobot`).
//!
//! An ingest is all or nothing: every file is read and every frame decoded before the first
//! write; then the observations go in one commit, the transitions (from velocity commands,
//! `commands`) in a second and the `runs` row in a third, last, so a run that a crash cut
//! short has no `runs` row and no job (`memory build`, queries by run) sees it; a re-ingest under the same name replaces nothing (the name is
//! refused while a `runs` row has it).

pub mod cdr;
pub mod commands;
#[cfg(feature = "lake")]
pub mod export;
pub mod foxglove;
pub mod frames;
#[cfg(feature = "lake")]
pub mod ingest;
#[cfg(feature = "lake")]
pub mod lerobot;
pub mod read;
pub mod ros;

#[cfg(feature = "lake")]
pub use export::{ExportFlavour, McapExportJob};
#[cfg(feature = "lake")]
pub use ingest::{IngestConfig, IngestJob, IngestSummary};
pub use read::{TopicInfo, TopicKind};

/// Everything an ingest or export can fail with; messages name the file, topic or field
/// and the fix.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("CDR: at byte {at}: {reason}")]
    Cdr { at: usize, reason: String },
    #[error("{0}")]
    Decode(String),
    #[error("{file}: {reason}")]
    Mcap { file: String, reason: String },
    #[error("I/O error at `{path}`: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{0}")]
    Topics(String),
    #[error("{0}")]
    Input(String),
    #[cfg(feature = "lake")]
    #[error(transparent)]
    Lake(#[from] alldaynav_lake::LakeError),
}
