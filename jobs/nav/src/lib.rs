//! The navigation room (issue 43): the feature policy's data, training and evaluation.
//!
//! - [`generate`]: episodes on generated scenes, driven by the searching expert (with noise) or
//!   by a policy checkpoint (DAgger), every state labelled by the searching expert;
//! - [`dataset`]: the training set in memory (quantised frame features once, episodes as
//!   runs of frames with labels);
//! - [`features`]: frame features in the lake's `features` table, computed once per frame;
//! - [`hindsight`]: the walks' own frames as goals they reached (GCSL), in the `hindsight`
//!   table, and as training episodes;
//! - [`online`]: the lifelong optimiser's round (hindsight BC beside an expert replay);
//! - [`train`]: the trainer of [`alldaynav_models::nav::NavNet`] on cached features.

pub mod dataset;
pub mod encoder;
pub mod features;
pub mod generate;
pub mod hindsight;
pub mod online;
pub mod structural;
pub mod train;

/// The one error type of the navigation room.
#[derive(Debug, thiserror::Error)]
pub enum NavError {
    #[error(transparent)]
    Lake(#[from] alldaynav_lake::LakeError),
    #[error(transparent)]
    Sim(#[from] alldaynav_sim::SimError),
    #[error(transparent)]
    Model(#[from] alldaynav_models::ModelError),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    #[error("configuration: {0}")]
    Config(String),
    #[error("I/O error at `{path}`: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

impl NavError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Self::Io { path: path.display().to_string(), source }
    }
}

#[cfg(test)]
mod tests;
