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
    let filter = format!("checkpoint_id = {} AND kind = 'policy'", alldaynav_lake::sql_string(id));
    let rows: Vec<CheckpointRow> = lake.read(None, &Scan::default().filter(filter)).await?;
    Ok(rows.into_iter().next())
}

/// The latest policy checkpoint of training run `run_id` with its loss history, when the
/// run has one: where a stopped run resumes. A checkpoint made with another config than
/// `config` is refused (`what` names the kind of run in the message); both configs pass
/// through `normalise` first (which clears the fields a continuation may change).
pub(crate) async fn resume_point<C, L>(
    lake: &Lake,
    run_id: &str,
    config: &C,
    what: &str,
    normalise: impl Fn(&mut C),
) -> Result<Option<(CheckpointRow, Vec<L>)>, JobError>
where
    C: DeserializeOwned + PartialEq + Clone,
    L: DeserializeOwned,
{
    let Some(last) = latest_policy_checkpoint(lake, run_id).await? else { return Ok(None) };
    let meta: serde_json::Value = serde_json::from_str(&last.metrics_json)?;
    let mut made_with: C = serde_json::from_value(meta["config"].clone())?;
    let mut wanted = config.clone();
    normalise(&mut made_with);
    normalise(&mut wanted);
    if made_with != wanted {
        return Err(JobError::Config(format!(
            "{what} `{run_id}` has a checkpoint at step {} made with another config; resume with the same config or pick a new --run-id",
            last.train_step
        )));
    }
    let losses: Vec<L> = serde_json::from_value(meta["losses"].clone())?;
    Ok(Some((last, losses)))
}

/// The newest policy checkpoint of training run `run_id` (by step), if any. Only ids and
/// steps are scanned and one row is read whole: every row's `metrics_json` carries the loss
/// history, and the lifelong processes ask this every episode and every poll.
pub async fn latest_policy_checkpoint(
    lake: &Lake,
    run_id: &str,
) -> Result<Option<CheckpointRow>, JobError> {
    use arrow_array::cast::AsArray;
    let filter = format!("run_id = {} AND kind = 'policy'", alldaynav_lake::sql_string(run_id));
    let batches = lake
        .scan(
            "checkpoints",
            None,
            &Scan::default().filter(filter.clone()).columns(&["checkpoint_id", "train_step"]),
        )
        .await?;
    let newest = batches
        .iter()
        .flat_map(|b| {
            let ids = b.column(0).as_string::<i32>();
            let steps = b.column(1).as_primitive::<arrow_array::types::Int64Type>();
            (0..b.num_rows()).map(move |i| (steps.value(i), ids.value(i).to_string()))
        })
        .max();
    let Some((_, id)) = newest else { return Ok(None) };
    let one = format!("{filter} AND checkpoint_id = {}", alldaynav_lake::sql_string(&id));
    let rows: Vec<CheckpointRow> = lake.read(None, &Scan::default().filter(one)).await?;
    Ok(rows.into_iter().next())
}

/// The updates a lifelong optimiser round's checkpoint covers (`metrics_json.round.updates`;
/// 0 for any other checkpoint).
pub fn round_updates(metrics_json: &str) -> u64 {
    serde_json::from_str::<serde_json::Value>(metrics_json)
        .ok()
        .and_then(|m| m["round"]["updates"].as_u64())
        .unwrap_or(0)
}

/// Whether a checkpoint row holds the feature policy (a checkpoint folder written by the
/// online learner, `metrics_json.nav_policy`) rather than the VLA policy (a safetensors file).
pub fn is_nav_checkpoint(row: &CheckpointRow) -> bool {
    serde_json::from_str::<serde_json::Value>(&row.metrics_json)
        .is_ok_and(|m| m["nav_policy"].as_bool() == Some(true))
}

/// The local path of a row's `path`: a relative one is under the folder lake `lake_dir`.
pub fn checkpoint_path(row: &CheckpointRow, lake_dir: &Path) -> PathBuf {
    let p = Path::new(&row.path);
    if p.is_absolute() { p.to_path_buf() } else { lake_dir.join(p) }
}

/// The policy of a checkpoint row, whichever kind it holds.
pub fn load_checkpoint_goal_policy(
    row: &CheckpointRow,
    lake_dir: &Path,
    device: &candle_core::Device,
) -> Result<Box<dyn crate::walker::GoalPolicy>, JobError> {
    if is_nav_checkpoint(row) {
        let dir = checkpoint_path(row, lake_dir);
        Ok(Box::new(alldaynav_models::nav::NavPolicy::load_default_encoder(&dir, device)?))
    } else {
        Ok(Box::new(load_checkpoint_policy(row, lake_dir, device)?))
    }
}

/// Loads the policy of a checkpoint row; a relative `path` is under the folder lake `lake_dir`.
pub fn load_checkpoint_policy(
    row: &CheckpointRow,
    lake_dir: &Path,
    device: &candle_core::Device,
) -> Result<alldaynav_models::policy::VlaPolicy, JobError> {
    let cfg = checkpoint_policy_config(&row.metrics_json)?;
    let p = Path::new(&row.path);
    let path = if p.is_absolute() { p.to_path_buf() } else { lake_dir.join(p) };
    Ok(alldaynav_models::policy::load_policy_weights(&cfg, &path, device)?)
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
