//! Jobs that read and write the experience lake.
//!
//! Each job reads the lake at a known snapshot and writes through the lake API, so its output
//! is traceable (lineage) and replayable. This crate grows with the memory, self-instruction,
//! reward, pretraining and CQL jobs.

pub mod allocator;
pub mod augment;
pub mod checkpoints;
pub mod cql;
pub mod cql_fast;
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
pub mod mcnemar;
pub mod memory;
pub mod memory_bench;
pub mod memory_mirror;
pub mod memory_sheet;
pub mod nav_eval;
pub mod object_map;
/// AdamW with saved state (it lives beside the trainable layers in the models crate).
pub use alldaynav_models::optim;
pub mod paper_suite;
pub mod policy_eval;
pub mod pretrain;
pub mod pretrain_data;
pub use alldaynav_lake::progress;
pub mod retrieval_eval;
pub mod reward;
pub mod sample_lake;
pub mod self_instruction;
pub mod sim_episodes;
pub mod walker;

pub use embedder_train::{TrainEmbedderConfig, TrainEmbedderJob, TrainEmbedderSummary};
pub use memory::{
    MemoryBuildJob, MemoryBuildSummary, MemoryConfig, MemoryParams, MemoryReplayJob,
    MemoryUpdateJob, ReplayReport,
};
pub use sample_lake::{SampleLakeConfig, SampleLakeJob, SampleLakeSummary};
pub use sim_episodes::{SimEpisodesSummary, SimExpertEpisodesConfig, SimExpertEpisodesJob};

/// Pearson correlation of two equally long series (0 where either is constant).
pub(crate) fn pearson(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().max(1) as f32;
    let (ma, mb) = (a.iter().sum::<f32>() / n, b.iter().sum::<f32>() / n);
    let cov: f32 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f32 = a.iter().map(|x| (x - ma) * (x - ma)).sum();
    let vb: f32 = b.iter().map(|y| (y - mb) * (y - mb)).sum();
    cov / (va.sqrt() * vb.sqrt()).max(1e-12)
}

/// The one error type of the jobs crate.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error(transparent)]
    Lake(alldaynav_lake::LakeError),
    #[error(transparent)]
    Sim(#[from] alldaynav_sim::SimError),
    #[error(transparent)]
    Schema(#[from] alldaynav_schemas::SchemaError),
    #[error("configuration: {0}")]
    Config(String),
    #[error("image: {0}")]
    Image(String),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Model(#[from] alldaynav_models::ModelError),
    /// From the navigation room (`alldaynav-nav`: features, hindsight samples).
    #[error(transparent)]
    Nav(#[from] alldaynav_nav::NavError),
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    #[error("I/O error at `{path}`: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

#[cfg(test)]
mod stats_tests {
    #[test]
    fn pearson_is_one_for_a_line_and_zero_for_a_constant() {
        let a = [1.0, 2.0, 3.0, 4.0];
        assert!((super::pearson(&a, &[3.0, 5.0, 7.0, 9.0]) - 1.0).abs() < 1e-6);
        assert!((super::pearson(&a, &[4.0, 3.0, 2.0, 1.0]) + 1.0).abs() < 1e-6);
        assert_eq!(super::pearson(&a, &[2.0; 4]), 0.0);
    }
}
