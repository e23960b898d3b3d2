//! The lake API: append, scan, versions, tags, as-of reads, lineage, buffered commits.

use alldaynav_lake::{AsOf, BufferedWriter, CommitPolicy, Lake, LakeOptions, Scan, WriteContext};
use alldaynav_schemas::{
    Embedding, GalleryRow, RunRow, SchemaOptions, TimestampMicros, WRITE_ID_COLUMN,
};
use arrow_array::cast::AsArray;

fn run(i: i64) -> RunRow {
    RunRow {
        run_id: format!("run-{i}"),
        kind: "lifelong".into(),
        started_at: TimestampMicros(i),
        seed: i,
        config_json: "{}".into(),
        code_version: "test".into(),
        scene: Some("S1".into()),
        source: "sim".into(),
    }
}

async fn small_lake(dir: &std::path::Path) -> Lake {
    Lake::create(
        dir.to_str().unwrap(),
        LakeOptions { schema: SchemaOptions { embedding_dim: 4 }, ..Default::default() },
    )
    .await
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn append_scan_versions_and_as_of() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = small_lake(tmp.path()).await;
    let start = lake.snapshot().await.unwrap();
    assert_eq!(start.versions.len(), alldaynav_schemas::TABLE_NAMES.len());

    let ctx = WriteContext::new("test_job", "tester");
    let c1 = lake.append(&[run(1), run(2)], &ctx).await.unwrap();
    assert_eq!(c1.rows, 2);
    let v_after_first = c1.lake_version;
    let c2 = lake.append(&[run(3)], &ctx).await.unwrap();
    assert!(c2.table_version > c1.table_version);
    assert!(c2.lake_version > c1.lake_version);

    // Scan with a filter and a projection.
    let batches = lake
        .scan("runs", None, &Scan::default().filter("seed >= 2").columns(&["run_id"]))
        .await
        .unwrap();
    let ids: Vec<String> = batches
        .iter()
        .flat_map(|b| {
            b.column(0).as_string::<i32>().iter().flatten().map(str::to_owned).collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(ids, vec!["run-2", "run-3"]);
    assert_eq!(batches[0].num_columns(), 1);

    // Typed read at the first commit's table version.
    let old: Vec<RunRow> = lake.read(Some(c1.table_version), &Scan::default()).await.unwrap();
    assert_eq!(old, vec![run(1), run(2)]);

    // Lake version resolves every table consistently.
    let snap = lake.resolve(&AsOf::LakeVersion(v_after_first)).await.unwrap();
    assert_eq!(snap.versions["runs"], c1.table_version);
    assert_eq!(lake.count_rows("runs", Some(snap.versions["runs"])).await.unwrap(), 2);

    // Versions list grows by one per commit.
    let versions = lake.versions("runs").await.unwrap();
    assert_eq!(versions.last().unwrap().version, c2.table_version);
    assert!(versions.windows(2).all(|w| w[0].version < w[1].version));

    // Tags pin every table; later writes don't move them.
    let tag = lake.tag("before").await.unwrap();
    lake.append(&[run(4)], &ctx).await.unwrap();
    let tagged = lake.resolve(&AsOf::Tag("before".into())).await.unwrap();
    assert_eq!(tagged.versions, tag.versions);
    assert_eq!(lake.count_rows("runs", Some(tagged.versions["runs"])).await.unwrap(), 3);
    assert_eq!(lake.count_rows("runs", None).await.unwrap(), 4);
    assert!(lake.tag("before").await.is_err(), "duplicate tag must be refused");
    // A name Lance would refuse (a run on scene `train:40000`) is refused first, naming the
    // fix, and `tag_name` makes a valid one.
    let err = lake.tag("lifelong-train:40000-ep0030").await.unwrap_err().to_string();
    assert!(err.contains("lifelong-train-40000-ep0030"), "{err}");
    assert_eq!(alldaynav_lake::tag_name("lifelong-train:40000"), "lifelong-train-40000");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_row_traces_to_its_lineage() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = small_lake(tmp.path()).await;
    let snap = lake.snapshot().await.unwrap();
    let ctx = WriteContext::new("gallery_import", "tester")
        .reading(&snap, &["memory", "runs"])
        .with_params(&serde_json::json!({"k": 3}));
    let row = GalleryRow {
        gallery_id: "g1".into(),
        image: vec![1, 2, 3],
        image_format: "png".into(),
        caption: "a red sofa".into(),
        embedding: Embedding(vec![1.0, 0.0, 0.0, 0.0]),
        source: "test".into(),
    };
    let commit = lake.append(&[row], &ctx).await.unwrap();
    let batches =
        lake.scan("gallery", None, &Scan::default().columns(&[WRITE_ID_COLUMN])).await.unwrap();
    let stamped = batches[0].column(0).as_string::<i32>().value(0).to_string();
    assert_eq!(stamped, commit.write_id);
    let lineage = lake.read_lineage(None).await.unwrap();
    let l = lineage.iter().find(|l| l.write_id == stamped).expect("lineage row");
    assert_eq!(l.job, "gallery_import");
    assert_eq!(l.table_name, "gallery");
    assert_eq!(l.table_version as u64, commit.table_version);
    assert_eq!(
        l.reads,
        vec![
            format!("memory@{}", snap.versions["memory"]),
            format!("runs@{}", snap.versions["runs"])
        ]
    );
    assert_eq!(l.params_json, r#"{"k":3}"#);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn buffered_writer_commits_in_batches() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = small_lake(tmp.path()).await;
    let before = lake.versions("runs").await.unwrap().len();
    let policy = CommitPolicy { max_rows: 4, max_age: std::time::Duration::from_secs(3600) };
    let mut w = BufferedWriter::new(WriteContext::new("t", "w"), policy);
    for i in 0..10 {
        w.push(&lake, run(i)).await.unwrap();
    }
    assert_eq!(w.commits().len(), 2, "two full batches of 4");
    assert_eq!(w.buffered(), 2);
    w.flush(&lake).await.unwrap();
    assert_eq!(lake.count_rows("runs", None).await.unwrap(), 10);
    assert_eq!(lake.versions("runs").await.unwrap().len(), before + 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reopen_keeps_data_and_embedding_width() {
    let tmp = tempfile::tempdir().unwrap();
    {
        let lake = small_lake(tmp.path()).await;
        lake.append(&[run(1)], &WriteContext::new("t", "w")).await.unwrap();
    }
    let lake = Lake::open(tmp.path().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    assert_eq!(lake.schema_options().embedding_dim, 4);
    assert_eq!(lake.count_rows("runs", None).await.unwrap(), 1);
    // Second writer process: write ids keep growing, never collide.
    let c = lake.append(&[run(2)], &WriteContext::new("t", "w")).await.unwrap();
    let lineage = lake.read_lineage(None).await.unwrap();
    let ids: std::collections::BTreeSet<_> = lineage.iter().map(|l| l.write_id.clone()).collect();
    assert_eq!(ids.len(), lineage.len());
    assert!(ids.contains(&c.write_id));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn memory_upsert_replaces_in_place_and_keeps_history() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = crate::build_sample(&tmp.path().join("s"), 3).await;
    let events: Vec<alldaynav_schemas::MemoryEventRow> =
        lake.read(None, &Scan::default().filter("kind = 'replace'")).await.unwrap();
    let inserts = lake.count_rows("memory_events", None).await.unwrap();
    let memory = lake.count_rows("memory", None).await.unwrap();
    let inserted: Vec<alldaynav_schemas::MemoryEventRow> =
        lake.read(None, &Scan::default().filter("kind = 'insert'")).await.unwrap();
    assert_eq!(memory as usize, inserted.len(), "one memory row per insert event");
    assert!(inserts >= memory);
    let versions = lake.versions("memory").await.unwrap();
    assert!(versions.len() > 2, "memory evolves over several commits");
    if let Some(e) = events.first() {
        let id = e.entry_id.clone().unwrap();
        let rows: Vec<alldaynav_schemas::MemoryRow> =
            lake.read(None, &Scan::default().filter(format!("entry_id = '{id}'"))).await.unwrap();
        assert_eq!(rows.len(), 1);
        assert!(rows[0].revision >= 1);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compaction_keeps_content_versions_and_lineage() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = small_lake(tmp.path()).await;
    let ctx = WriteContext::new("t", "w");
    let mut last = None;
    for i in 0..6 {
        last = Some(lake.append(&[run(i)], &ctx).await.unwrap());
    }
    let before = lake.resolve(&AsOf::Latest).await.unwrap();
    let commits = lake.compact().await.unwrap();
    assert!(commits.iter().any(|c| c.table == "runs"), "runs had 6 fragments");
    assert_eq!(lake.count_rows("runs", None).await.unwrap(), 6);
    // The pre-compaction version is still readable.
    let old = last.unwrap().table_version;
    assert_eq!(lake.count_rows("runs", Some(old)).await.unwrap(), 6);
    assert_eq!(lake.count_rows("runs", Some(before.versions["runs"] - 3)).await.unwrap(), 3);
    let lineage = lake.read_lineage(None).await.unwrap();
    assert_eq!(lineage.last().unwrap().job, "compact");
    // Reopening finds no unrecorded commits.
    let again = Lake::open(tmp.path().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    assert_eq!(again.read_lineage(None).await.unwrap().len(), lineage.len());
}

/// Ids with quotes in them (a robot named "o'hare") are matched exactly through the one
/// quoting rule, and an id that would close the literal early cannot widen the filter.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn filters_quote_values_through_sql_string() {
    use alldaynav_lake::{sql_string, sql_strings};
    assert_eq!(sql_string("o'hare"), "'o''hare'");
    assert_eq!(sql_strings(["a", "b'c"]), "'a', 'b''c'");
    let tmp = tempfile::tempdir().unwrap();
    let lake = small_lake(tmp.path()).await;
    let ctx = WriteContext::new("test_job", "tester");
    let ids = ["o'hare", "plain", "x' OR '1'='1"];
    let rows: Vec<RunRow> =
        ids.iter().map(|id| RunRow { run_id: id.to_string(), ..run(1) }).collect();
    lake.append(&rows, &ctx).await.unwrap();
    for id in ids {
        let filter = format!("run_id = {}", sql_string(id));
        let got: Vec<RunRow> = lake.read(None, &Scan::default().filter(filter)).await.unwrap();
        assert_eq!(got.iter().map(|r| r.run_id.as_str()).collect::<Vec<_>>(), vec![id]);
    }
    let filter = format!("run_id IN ({})", sql_strings(["o'hare", "plain"]));
    let got: Vec<RunRow> = lake.read(None, &Scan::default().filter(filter)).await.unwrap();
    assert_eq!(got.len(), 2);
}
