//! `alldaynav export lerobot --run R --out DIR`: a run as a LeRobot v3.0 dataset (the
//! layout of lerobot's `LeRobotDataset` v3: `meta/info.json`, `meta/stats.json`,
//! `meta/tasks.parquet`, `meta/episodes/chunk-000/file-000.parquet`,
//! `data/chunk-000/file-000.parquet`), images as an `image` feature (PNG/JPEG bytes in the
//! Parquet file, no video).
//!
//! Features: `observation.image`, `observation.state` = (x, y, yaw) of the frame's pose,
//! `action` = the motion to the next frame in the robot's frame (forward, left, turn; zero on
//! an episode's last frame), and LeRobot's index columns. Frames without a pose get state
//! and action 0. Tasks are the episodes' instructions (`episodes.instruction`), or
//! "explore" for runs without episodes.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use alldaynav_lake::{Lake, Scan};
use alldaynav_schemas::{EpisodeRow, ObservationRow};
use arrow_array::builder::{BinaryBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, FixedSizeListArray, Float32Array, Int64Array, ListArray, RecordBatch, StringArray,
    StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};

use crate::IngestError;

/// What an export wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LeRobotSummary {
    pub episodes: usize,
    pub frames: usize,
    pub tasks: usize,
    pub fps: f64,
}

fn io(path: &Path, e: std::io::Error) -> IngestError {
    IngestError::Io { path: path.display().to_string(), source: e }
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<(), IngestError> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|e| io(d, e))?;
    }
    let f = std::fs::File::create(path).map_err(|e| io(path, e))?;
    let mut w = parquet::arrow::ArrowWriter::try_new(f, batch.schema(), None)
        .map_err(|e| IngestError::Input(format!("{}: {e}", path.display())))?;
    w.write(batch).map_err(|e| IngestError::Input(format!("{}: {e}", path.display())))?;
    w.close().map_err(|e| IngestError::Input(format!("{}: {e}", path.display())))?;
    Ok(())
}

/// `meta/tasks.parquet` as LeRobot writes it, with pandas: a DataFrame of `task_index`
/// indexed by the task text. LeRobot reads the text from the index
/// (`tasks.iloc[i].name`), so the index is declared in the `pandas` schema metadata that
/// pyarrow restores, not left a plain column.
fn tasks_table(tasks: &[String]) -> Result<RecordBatch, IngestError> {
    let pandas = serde_json::json!({
        "index_columns": ["task"],
        "column_indexes": [{
            "name": null, "field_name": null, "pandas_type": "unicode",
            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}
        }],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "alldaynav", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    let schema = Schema::new(vec![
        Field::new("task_index", DataType::Int64, false),
        Field::new("task", DataType::Utf8, false),
    ])
    .with_metadata([("pandas".to_string(), pandas.to_string())].into());
    RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from((0..tasks.len() as i64).collect::<Vec<_>>())),
            Arc::new(StringArray::from(tasks.to_vec())),
        ],
    )
    .map_err(|e| IngestError::Input(e.to_string()))
}

fn vec3(values: Vec<f32>) -> Result<ArrayRef, IngestError> {
    let field = Arc::new(Field::new("item", DataType::Float32, true));
    let a = FixedSizeListArray::try_new(field, 3, Arc::new(Float32Array::from(values)), None)
        .map_err(|e| IngestError::Input(e.to_string()))?;
    Ok(Arc::new(a))
}

/// The step from pose `a` to pose `b` in `a`'s frame: (forward, left, turn).
fn relative(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let (s, c) = a[2].sin_cos();
    let turn = (b[2] - a[2] + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU)
        - std::f32::consts::PI;
    [c * dx + s * dy, -s * dx + c * dy, turn]
}

pub async fn export_lerobot(
    lake: &Lake,
    run_id: &str,
    out: &Path,
) -> Result<LeRobotSummary, IngestError> {
    let q = alldaynav_lake::sql_string(run_id);
    let by_run = Scan::default().filter(format!("run_id = {q}"));
    let mut obs: Vec<ObservationRow> = lake.read(None, &by_run).await?;
    if obs.is_empty() {
        return Err(IngestError::Input(format!(
            "run `{run_id}` has no observations to export (see `alldaynav query run_summary`)"
        )));
    }
    if out.join("meta/info.json").exists() {
        return Err(IngestError::Input(format!(
            "{} already holds a LeRobot dataset; choose another --out",
            out.display()
        )));
    }
    obs.sort_by(|a, b| {
        a.episode_id.cmp(&b.episode_id).then(a.step.cmp(&b.step)).then(a.obs_id.cmp(&b.obs_id))
    });
    let episodes: Vec<EpisodeRow> = lake.read(None, &by_run).await?;
    let instruction: BTreeMap<String, String> =
        episodes.into_iter().map(|e| (e.episode_id, e.instruction)).collect();

    // Episodes in order, tasks numbered by first appearance.
    let mut groups: Vec<(Option<String>, Vec<&ObservationRow>)> = Vec::new();
    for o in &obs {
        match groups.last_mut() {
            Some((id, rows)) if *id == o.episode_id => rows.push(o),
            _ => groups.push((o.episode_id.clone(), vec![o])),
        }
    }
    let mut tasks: Vec<String> = Vec::new();
    let mut task_of = Vec::new();
    for (id, _) in &groups {
        let t = id
            .as_ref()
            .and_then(|i| instruction.get(i))
            .filter(|t| !t.is_empty())
            .cloned()
            .unwrap_or_else(|| "explore".to_string());
        let k = tasks.iter().position(|x| *x == t).unwrap_or_else(|| {
            tasks.push(t);
            tasks.len() - 1
        });
        task_of.push(k as i64);
    }

    let mut images = BinaryBuilder::new();
    let mut paths = StringBuilder::new();
    let (mut state, mut action, mut timestamp) = (Vec::new(), Vec::new(), Vec::new());
    let (mut frame_index, mut episode_index, mut index, mut task_index) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut ep_rows = Vec::new();
    let mut intervals = Vec::new();
    let (mut height, mut width) = (0, 0);
    for (e, (_, rows)) in groups.iter().enumerate() {
        let from = index.len() as i64;
        let t0 = rows[0].t.0;
        for (k, o) in rows.iter().enumerate() {
            let pose = |o: &ObservationRow| match (o.pose_x, o.pose_y, o.pose_yaw) {
                (Some(x), Some(y), Some(yaw)) => Some([x, y, yaw]),
                _ => None,
            };
            let p = pose(o);
            let next = rows.get(k + 1).and_then(|n| pose(n));
            state.extend(p.unwrap_or([0.0; 3]));
            action.extend(match (p, next) {
                (Some(a), Some(b)) => relative(a, b),
                _ => [0.0; 3],
            });
            if let Some(n) = rows.get(k + 1) {
                intervals.push(n.t.0 - o.t.0);
            }
            images.append_value(&o.image);
            paths.append_value(format!(
                "{}.{}",
                o.obs_id,
                if o.image_format == "png" { "png" } else { "jpg" }
            ));
            timestamp.push((o.t.0 - t0) as f32 / 1e6);
            frame_index.push(k as i64);
            episode_index.push(e as i64);
            index.push(index.len() as i64);
            task_index.push(task_of[e]);
            height = height.max(o.height);
            width = width.max(o.width);
        }
        ep_rows.push((
            e as i64,
            tasks[task_of[e] as usize].clone(),
            rows.len() as i64,
            from,
            index.len() as i64,
        ));
    }
    intervals.sort_unstable();
    let fps = match intervals.get(intervals.len() / 2) {
        Some(&dt) if dt > 0 => (1e6 / dt as f64 * 1000.0).round() / 1000.0,
        _ => 1.0,
    };

    let image_fields = Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]);
    let image = StructArray::try_new(
        image_fields.clone(),
        vec![Arc::new(images.finish()) as ArrayRef, Arc::new(paths.finish())],
        None,
    )
    .map_err(|e| IngestError::Input(e.to_string()))?;
    let list3 = DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, true)), 3);
    let schema = Arc::new(Schema::new(vec![
        Field::new("observation.image", DataType::Struct(image_fields), true),
        Field::new("observation.state", list3.clone(), true),
        Field::new("action", list3, true),
        Field::new("timestamp", DataType::Float32, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new("episode_index", DataType::Int64, false),
        Field::new("index", DataType::Int64, false),
        Field::new("task_index", DataType::Int64, false),
    ]));
    let stats_of = |v: &[f32], dims: usize| {
        let mut s = serde_json::Map::new();
        let n = (v.len() / dims.max(1)).max(1) as f64;
        let col = |d: usize| v.iter().skip(d).step_by(dims).map(|x| *x as f64).collect::<Vec<_>>();
        let mean: Vec<f64> = (0..dims).map(|d| col(d).iter().sum::<f64>() / n).collect();
        let std: Vec<f64> = (0..dims)
            .map(|d| (col(d).iter().map(|x| (x - mean[d]).powi(2)).sum::<f64>() / n).sqrt())
            .collect();
        let min: Vec<f64> =
            (0..dims).map(|d| col(d).into_iter().fold(f64::INFINITY, f64::min)).collect();
        let max: Vec<f64> =
            (0..dims).map(|d| col(d).into_iter().fold(f64::NEG_INFINITY, f64::max)).collect();
        s.insert("mean".into(), serde_json::json!(mean));
        s.insert("std".into(), serde_json::json!(std));
        s.insert("min".into(), serde_json::json!(min));
        s.insert("max".into(), serde_json::json!(max));
        s.insert("count".into(), serde_json::json!([n as i64]));
        serde_json::Value::Object(s)
    };
    let stats = serde_json::json!({
        "observation.state": stats_of(&state, 3),
        "action": stats_of(&action, 3),
        "timestamp": stats_of(&timestamp, 1),
    });
    let frames = index.len();
    let batch = RecordBatch::try_new(
        schema,
        vec![
            Arc::new(image),
            vec3(state)?,
            vec3(action)?,
            Arc::new(Float32Array::from(timestamp)),
            Arc::new(Int64Array::from(frame_index)),
            Arc::new(Int64Array::from(episode_index)),
            Arc::new(Int64Array::from(index)),
            Arc::new(Int64Array::from(task_index)),
        ],
    )
    .map_err(|e| IngestError::Input(e.to_string()))?;
    write_parquet(&out.join("data/chunk-000/file-000.parquet"), &batch)?;

    write_parquet(&out.join("meta/tasks.parquet"), &tasks_table(&tasks)?)?;

    let n = ep_rows.len();
    let mut task_lists = arrow_array::builder::ListBuilder::new(StringBuilder::new());
    for r in &ep_rows {
        task_lists.values().append_value(&r.1);
        task_lists.append(true);
    }
    let task_lists: ListArray = task_lists.finish();
    let zeros = || Arc::new(Int64Array::from(vec![0i64; n])) as ArrayRef;
    let episodes_batch = RecordBatch::try_from_iter(vec![
        (
            "episode_index",
            Arc::new(Int64Array::from(ep_rows.iter().map(|r| r.0).collect::<Vec<_>>())) as ArrayRef,
        ),
        ("tasks", Arc::new(task_lists)),
        ("length", Arc::new(Int64Array::from(ep_rows.iter().map(|r| r.2).collect::<Vec<_>>()))),
        ("data/chunk_index", zeros()),
        ("data/file_index", zeros()),
        (
            "dataset_from_index",
            Arc::new(Int64Array::from(ep_rows.iter().map(|r| r.3).collect::<Vec<_>>())),
        ),
        (
            "dataset_to_index",
            Arc::new(Int64Array::from(ep_rows.iter().map(|r| r.4).collect::<Vec<_>>())),
        ),
        ("meta/episodes/chunk_index", zeros()),
        ("meta/episodes/file_index", zeros()),
    ])
    .map_err(|e| IngestError::Input(e.to_string()))?;
    write_parquet(&out.join("meta/episodes/chunk-000/file-000.parquet"), &episodes_batch)?;

    let scalar = |dtype: &str| serde_json::json!({ "dtype": dtype, "shape": [1], "names": null });
    let info = serde_json::json!({
        "codebase_version": "v3.0",
        "robot_type": "alldaynav",
        "total_episodes": n,
        "total_frames": frames,
        "total_tasks": tasks.len(),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": { "train": format!("0:{n}") },
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": null,
        "features": {
            "observation.image": { "dtype": "image", "shape": [height, width, 3], "names": ["height", "width", "channels"] },
            "observation.state": { "dtype": "float32", "shape": [3], "names": ["x", "y", "yaw"] },
            "action": { "dtype": "float32", "shape": [3], "names": ["forward", "left", "turn"] },
            "timestamp": scalar("float32"),
            "frame_index": scalar("int64"),
            "episode_index": scalar("int64"),
            "index": scalar("int64"),
            "task_index": scalar("int64"),
        },
        "alldaynav": { "run": run_id },
    });
    let write_json = |p: &Path, v: &serde_json::Value| -> Result<(), IngestError> {
        std::fs::write(p, serde_json::to_string_pretty(v).unwrap_or_default()).map_err(|e| io(p, e))
    };
    write_json(&out.join("meta/info.json"), &info)?;
    write_json(&out.join("meta/stats.json"), &stats)?;
    Ok(LeRobotSummary { episodes: n, frames, tasks: tasks.len(), fps })
}

#[cfg(test)]
mod tests {
    #[test]
    fn relative_motion_is_in_the_robot_frame() {
        // Facing +y (yaw 90 degrees), a step to +y is forward; turning past pi wraps.
        let r = super::relative([1.0, 1.0, std::f32::consts::FRAC_PI_2], [1.0, 1.5, 3.0]);
        assert!((r[0] - 0.5).abs() < 1e-6 && r[1].abs() < 1e-6, "{r:?}");
        let r = super::relative([0.0, 0.0, 3.0], [0.0, 0.0, -3.0]);
        assert!((r[2] - (std::f32::consts::TAU - 6.0)).abs() < 1e-5, "{r:?}");
    }
}
