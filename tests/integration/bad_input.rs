//! Bad input gets a clear error naming the thing, and leaves the lake exactly as it was.

use std::sync::Arc;

use alldaynav_lake::{AsOf, Lake, LakeError, LakeOptions, WriteContext};
use alldaynav_queries::{LakeSql, QueryError};
use alldaynav_schemas::{LakeRow, RunRow, SchemaOptions, TimestampMicros};
use arrow_array::{Int32Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};

fn runs_batch() -> RecordBatch {
    RunRow::to_batch(
        &[RunRow {
            run_id: "r".into(),
            kind: "lifelong".into(),
            started_at: TimestampMicros(1),
            seed: 1,
            config_json: "{}".into(),
            code_version: "t".into(),
            scene: None,
            source: "sim".into(),
        }],
        &SchemaOptions::default(),
    )
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_folder_that_is_not_a_lake() {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(tmp.path().join("notes.txt"), "hello").unwrap();
    let err = Lake::open(tmp.path().to_str().unwrap(), LakeOptions::default()).await.unwrap_err();
    assert!(matches!(err, LakeError::NotALake { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("not an AllDayNav lake") && msg.contains("lake init"), "{msg}");
    // Nothing was created in the folder.
    let names: Vec<_> =
        std::fs::read_dir(tmp.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names.len(), 1);

    let missing = tmp.path().join("nowhere");
    let err = Lake::open(missing.to_str().unwrap(), LakeOptions::default()).await.unwrap_err();
    assert!(matches!(err, LakeError::NotALake { .. }));
    assert!(!missing.exists());

    let err = Lake::open("ftp://x/y", LakeOptions::default()).await.unwrap_err();
    assert!(err.to_string().contains("unsupported scheme `ftp`"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn appends_with_the_wrong_schema_change_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = Lake::create(tmp.path().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let ctx = WriteContext::new("t", "w");
    lake.append_batch("runs", runs_batch(), &ctx).await.unwrap();
    let before = lake.snapshot().await.unwrap();

    // Wrong table for the batch.
    let err = lake.append_batch("episodes", runs_batch(), &ctx).await.unwrap_err();
    assert!(matches!(err, LakeError::SchemaMismatch { .. }), "{err}");
    assert!(err.to_string().contains("`episodes`"), "{err}");

    // Missing column.
    let cut = runs_batch().project(&[0, 1, 2, 3, 4, 5, 6]).unwrap();
    let err = lake.append_batch("runs", cut, &ctx).await.unwrap_err().to_string();
    assert!(err.contains("missing column `source`"), "{err}");

    // Wrong type.
    let schema = Arc::new(Schema::new(vec![Field::new("run_id", DataType::Int32, false)]));
    let bad = RecordBatch::try_new(schema, vec![Arc::new(Int32Array::from(vec![1]))]).unwrap();
    let err = lake.append_batch("runs", bad, &ctx).await.unwrap_err().to_string();
    assert!(err.contains("missing column") || err.contains("type"), "{err}");
    let b = runs_batch();
    let mut cols = b.columns().to_vec();
    cols[3] = Arc::new(StringArray::from(vec!["one"]));
    let mut fields: Vec<Field> = b.schema().fields().iter().map(|f| f.as_ref().clone()).collect();
    fields[3] = Field::new("seed", DataType::Utf8, false);
    let wrong = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap();
    let err = lake.append_batch("runs", wrong, &ctx).await.unwrap_err().to_string();
    assert!(err.contains("column `seed` has type Utf8, expected Int64"), "{err}");

    // Unknown table; lineage is not writable from outside.
    assert!(matches!(
        lake.append_batch("nope", runs_batch(), &ctx).await.unwrap_err(),
        LakeError::UnknownTable(_)
    ));
    assert!(lake.append_batch("lineage", runs_batch(), &ctx).await.is_err());

    assert_eq!(lake.snapshot().await.unwrap(), before, "no table moved");
    assert_eq!(lake.count_rows("runs", None).await.unwrap(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_tags_versions_and_bad_queries() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = Lake::create(tmp.path().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    lake.append_batch("runs", runs_batch(), &WriteContext::new("t", "w")).await.unwrap();
    let before = lake.snapshot().await.unwrap();

    let err = lake.resolve(&AsOf::Tag("nope".into())).await.unwrap_err();
    assert!(err.to_string().contains("unknown tag `nope`"), "{err}");
    let err = lake.resolve(&AsOf::LakeVersion(999)).await.unwrap_err();
    assert!(err.to_string().contains("unknown lake version 999"), "{err}");
    let err = lake.scan("runs", Some(999), &Default::default()).await.unwrap_err();
    assert!(err.to_string().contains("no version 999"), "{err}");
    let err = lake
        .scan("runs", None, &alldaynav_lake::Scan::default().filter("no_such_col = 1"))
        .await
        .unwrap_err();
    assert!(err.to_string().contains("bad filter"), "{err}");

    let sql = LakeSql::new(&lake, &AsOf::Latest).await.unwrap();
    for (q, needle) in [
        ("SELECT * FROM no_such_table", "no_such_table"),
        ("SELECT no_such_column FROM runs", "no_such_column"),
        ("SELEC * FROM runs", "SELEC"),
        ("SELECT cosine_distance(run_id, run_id) FROM runs", "cosine_distance"),
    ] {
        let err = sql.sql(q).await.unwrap_err();
        assert!(matches!(err, QueryError::Sql(_)), "{q}: {err}");
        let msg = err.to_string();
        assert!(msg.contains(needle), "{q}: {msg}");
        assert!(!msg.contains('\n'), "one line: {msg}");
    }
    for q in
        ["CREATE TABLE x AS SELECT 1", "INSERT INTO runs SELECT * FROM runs", "DROP TABLE runs"]
    {
        assert!(sql.sql(q).await.is_err(), "{q} must be refused");
    }
    assert_eq!(lake.snapshot().await.unwrap(), before, "no table moved");
}

/// A lake made before the `features` and `hindsight` tables existed opens: the tables are
/// added, empty, and nothing already committed changes. A lake missing an original table is
/// still an error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lake_from_before_the_features_table_is_upgraded() {
    let tmp = tempfile::tempdir().unwrap();
    let uri = tmp.path().join("lake");
    let lake = Lake::create(uri.to_str().unwrap(), LakeOptions::default()).await.unwrap();
    lake.append_batch("runs", runs_batch(), &WriteContext::new("test", "t")).await.unwrap();
    drop(lake);
    std::fs::remove_dir_all(uri.join("features.lance")).unwrap();
    std::fs::remove_dir_all(uri.join("hindsight.lance")).unwrap();
    let lake = Lake::open(uri.to_str().unwrap(), LakeOptions::default()).await.unwrap();
    assert_eq!(lake.count_rows("features", None).await.unwrap(), 0);
    assert_eq!(lake.count_rows("hindsight", None).await.unwrap(), 0);
    assert_eq!(lake.count_rows("runs", None).await.unwrap(), 1);
    drop(lake);
    std::fs::remove_dir_all(uri.join("runs.lance")).unwrap();
    let err = Lake::open(uri.to_str().unwrap(), LakeOptions::default()).await.unwrap_err();
    assert!(matches!(err, LakeError::MissingTables { .. }), "{err}");
}

/// Issue 49: an object store that cannot be reached is one line saying why, not the AWS
/// SDK's 2 KB debug dump with its retries logged above it.
#[test]
fn an_unreachable_object_store_is_one_line() {
    // A port nothing listens on: refused at once, without a network.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(["--lake", "s3://no-bucket/lake", "lake", "info"])
        .env("AWS_ENDPOINT_URL", "http://127.0.0.1:9")
        .env("AWS_ALLOW_HTTP", "true")
        .env("AWS_ACCESS_KEY_ID", "x")
        .env("AWS_SECRET_ACCESS_KEY", "y")
        .env("AWS_REGION", "us-east-1")
        .env_remove("ALLDAYNAV_LOG")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(e.lines().count(), 1, "{e}");
    assert!(
        e.starts_with("error: cannot reach lake `s3://no-bucket/lake`: the endpoint refused"),
        "{e}"
    );
    assert!(e.len() < 300, "{e}");
}
