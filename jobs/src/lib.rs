//! Jobs that read and write the experience lake.
//!
//! Each job reads the lake at a known snapshot and writes through the lake API, so its output
//! is traceable (lineage) and replayable. This crate grows with the memory, self-instruction,
//! reward, pretraining and CQL jobs.

pub mod allocator;
pub mod augment;
pub mod checkpoints;
pub mod cql;
pub mod embedder_calibration;
pub mod embedder_train;
pub mod explore;
pub mod fast_mlp;
mod files;
pub mod gallery;
pub mod goal;
pub mod heatmap;
pub mod heldout;
pub mod lifelong;
pub mod memory;
pub mod memory_bench;
pub mod memory_sheet;
pub mod nav_eval;
pub mod object_map;
pub mod optim;
pub mod paper_suite;
pub mod policy_eval;
pub mod pretrain;
pub mod pretrain_data;
pub mod progress;
pub mod retrieval_eval;
pub mod reward;
pub mod sample_lake;
pub mod self_instruction;
pub mod sim_episodes;

pub use embedder_train::{TrainEmbedderConfig, TrainEmbedderJob, TrainEmbedderSummary};
pub use memory::{
    MemoryBuildJob, MemoryBuildSummary, MemoryConfig, MemoryParams, MemoryReplayJob,
    MemoryUpdateJob, ReplayReport,
};
pub use sample_lake::{SampleLakeConfig, SampleLakeJob, SampleLakeSummary};
pub use sim_episodes::{SimEpisodesSummary, SimExpertEpisodesConfig, SimExpertEpisodesJob};

/// `'a', 'b', ...`: ids as a SQL list, quotes doubled.
pub(crate) fn sql_list<'s>(ids: impl IntoIterator<Item = &'s String>) -> String {
    ids.into_iter().map(|i| format!("'{}'", i.replace('\'', "''"))).collect::<Vec<_>>().join(", ")
}

/// The one error type of the jobs crate.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error(transparent)]
    Lake(alldaynav_lake::LakeError),
    #[error(transparent)]
    Sim(#[from] alldaynav_sim::SimError),
    #[error("configuration: {0}")]
    Config(String),
    #[error("image: {0}")]
    Image(String),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Model(#[from] alldaynav_models::ModelError),
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    #[error("I/O error at `{path}`: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}
