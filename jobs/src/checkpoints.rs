//! Reading the `checkpoints` table: a policy checkpoint by id, a training run's resume point,
//! where a row's file is, and which policy architecture a row holds. Shared by pretraining,
//! CQL and the commands that load a policy.

use std::path::{Path, PathBuf};

use alldaynav_lake::{Lake, Scan};
use alldaynav_models::policy::PolicyConfig;
use alldaynav_schemas::CheckpointRow;
use serde::de::DeserializeOwned;

use crate::JobError;

/// The policy checkpoint row `id`, if the lake has one.
pub async fn policy_checkpoint(lake: &Lake, id: &str) -> Result<Option<CheckpointRow>, JobError> {
    let filter = format!("checkpoint_id = '{}' AND kind = 'policy'", id.replace('\'', "''"));
    let rows: Vec<CheckpointRow> = lake.read(None, &Scan::default().filter(filter)).await?;
    Ok(rows.into_iter().next())
}

/// The latest policy checkpoint of training run `run_id` with its loss history, when the
/// run has one: where a stopped run resumes. A checkpoint made with another config than
/// `config` is refused (`what` names the kind of run in the message).
pub(crate) async fn resume_point<C, L>(
    lake: &Lake,
    run_id: &str,
    config: &C,
    what: &str,
) -> Result<Option<(CheckpointRow, Vec<L>)>, JobError>
where
    C: DeserializeOwned + PartialEq,
    L: DeserializeOwned,
{
    let filter = format!("run_id = '{}' AND kind = 'policy'", run_id.replace('\'', "''"));
    let rows: Vec<CheckpointRow> = lake.read(None, &Scan::default().filter(filter)).await?;
    let Some(last) = rows.into_iter().max_by_key(|r| r.train_step) else { return Ok(None) };
    let meta: serde_json::Value = serde_json::from_str(&last.metrics_json)?;
    let made_with: C = serde_json::from_value(meta["config"].clone())?;
    if &made_with != config {
        return Err(JobError::Config(format!(
            "{what} `{run_id}` has a checkpoint at step {} made with another config; resume with the same config or pick a new --run-id",
            last.train_step
        )));
    }
    let losses: Vec<L> = serde_json::from_value(meta["losses"].clone())?;
    Ok(Some((last, losses)))
}

/// The local file of a checkpoint row's `path`: under `files` when it starts with the
/// lake-relative `prefix`, else the path as written.
pub(crate) fn checkpoint_file(files: &Path, prefix: &str, p: &str) -> PathBuf {
    match p.strip_prefix(prefix) {
        Some(rest) if !prefix.is_empty() => files.join(rest),
        _ => PathBuf::from(p),
    }
}

/// The policy architecture of a policy checkpoint row: `metrics_json.policy` (CQL) or
/// `metrics_json.config.policy` (pretraining).
pub fn checkpoint_policy_config(metrics_json: &str) -> Result<PolicyConfig, JobError> {
    let meta: serde_json::Value = serde_json::from_str(metrics_json)?;
    let v = if meta["policy"].is_object() { &meta["policy"] } else { &meta["config"]["policy"] };
    serde_json::from_value(v.clone()).map_err(|e| {
        JobError::Config(format!("a policy checkpoint's metrics_json has no policy config: {e}"))
    })
}
