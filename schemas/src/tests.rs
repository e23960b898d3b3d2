//! Schema snapshots and row round trips.

use std::path::PathBuf;

use super::*;

fn snapshot_dir() -> PathBuf {
    // Run time first: a shared target cache may hold a binary built in another checkout,
    // and cargo does not rebuild when only the checkout's path differs.
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
        .join("snapshots")
}

/// Every stored schema must match `schemas/snapshots/<table>.txt`. After a deliberate
/// change, run with `UPDATE_SNAPSHOTS=1` and review the diff (and bump `version`).
#[test]
fn schemas_match_snapshots() {
    let opts = SchemaOptions::default();
    let update = std::env::var_os("UPDATE_SNAPSHOTS").is_some();
    let mut failures = Vec::new();
    for table in TABLE_NAMES {
        let rendered = render_schema(&stored_schema(&schema_for(table, &opts).unwrap()));
        let path = snapshot_dir().join(format!("{table}.txt"));
        if update {
            std::fs::write(&path, &rendered).unwrap();
            continue;
        }
        let expected = std::fs::read_to_string(&path).unwrap_or_default();
        if expected != rendered {
            failures.push(format!(
                "schema of `{table}` changed; review and rerun with UPDATE_SNAPSHOTS=1.\n--- {}\n{expected}\n+++ now\n{rendered}",
                path.display()
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn every_schema_has_version_and_name() {
    for table in TABLE_NAMES {
        let s = schema_for(table, &SchemaOptions::default()).unwrap();
        // memory_events is at 2: it gained `reason` (rejected candidates).
        let expected = if *table == "memory_events" { 2 } else { 1 };
        assert_eq!(schema_version_of(&s), Some((table.to_string(), expected)), "{table}");
    }
    assert!(matches!(
        schema_for("nope", &SchemaOptions::default()),
        Err(SchemaError::UnknownTable(_))
    ));
}

fn sample_observation(i: i64) -> ObservationRow {
    ObservationRow {
        obs_id: format!("o{i}"),
        run_id: "r".into(),
        episode_id: (i % 2 == 0).then(|| "e".to_string()),
        step: i,
        t: TimestampMicros(1_000 + i),
        pose_x: Some(i as f32),
        pose_y: None,
        pose_yaw: Some(0.5),
        pose_source: "sim".into(),
        image: vec![1, 2, 3, i as u8],
        image_format: "png".into(),
        width: 4,
        height: 1,
        embedding: (i % 3 != 0).then(|| Embedding(vec![i as f32; 4])),
        collision: i % 2 == 1,
    }
}

#[test]
fn rows_round_trip_through_batches() {
    let opts = SchemaOptions { embedding_dim: 4 };
    let rows: Vec<_> = (0..7).map(sample_observation).collect();
    let batch = ObservationRow::to_batch(&rows, &opts).unwrap();
    assert_eq!(batch.num_rows(), 7);
    assert_eq!(ObservationRow::from_batch(&batch).unwrap(), rows);

    let t = TransitionRow {
        transition_id: "t".into(),
        run_id: "r".into(),
        episode_id: "e".into(),
        step: 3,
        obs_id: "o1".into(),
        next_obs_id: "o2".into(),
        goal_id: "g".into(),
        action: Waypoints([0.25; ACTION_LEN]),
        stop: false,
        reward: -0.11,
        reward_success: 0.0,
        reward_progress: 0.0,
        reward_step: -0.01,
        reward_collision: -0.1,
        similarity: 0.4,
        done: false,
        success: false,
        collision: true,
        policy_version: 2,
    };
    let b = TransitionRow::to_batch(std::slice::from_ref(&t), &opts).unwrap();
    assert_eq!(TransitionRow::from_batch(&b).unwrap(), vec![t]);

    let l = LineageRow {
        write_id: "w".into(),
        job: "j".into(),
        writer: "x".into(),
        table_name: "memory".into(),
        table_version: 3,
        rows: 2,
        reads: vec!["keyframes@2".into(), "memory@2".into()],
        params_json: "{}".into(),
        committed_at: TimestampMicros(5),
    };
    let b = LineageRow::to_batch(std::slice::from_ref(&l), &opts).unwrap();
    assert_eq!(LineageRow::from_batch(&b).unwrap(), vec![l]);
}

#[test]
fn wrong_vector_width_is_a_clear_error() {
    let opts = SchemaOptions { embedding_dim: 8 };
    let err = ObservationRow::to_batch(&[sample_observation(1)], &opts).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("embedding") && msg.contains("expected 8"), "{msg}");
}

#[test]
fn missing_column_is_named() {
    let opts = SchemaOptions { embedding_dim: 4 };
    let batch = ObservationRow::to_batch(&[sample_observation(1)], &opts).unwrap();
    let cut = batch.project(&[0, 1, 2]).unwrap();
    let err = ObservationRow::from_batch(&cut).unwrap_err().to_string();
    assert!(err.contains("`step`") && err.contains("observations"), "{err}");
}

#[test]
fn memory_event_kinds_round_trip_and_an_unknown_one_is_named() {
    use crate::MemoryEventKind;
    for k in MemoryEventKind::ALL {
        assert_eq!(k.as_str().parse::<MemoryEventKind>().unwrap(), k);
    }
    let e = "skip_better".parse::<MemoryEventKind>().unwrap_err().to_string();
    assert!(e.contains("memory_events.kind") && e.contains("skip_better"), "{e}");
    assert!(e.contains("skip_worse"), "the known kinds are listed: {e}");
}
