//! Parquet export is read by DuckDB and pyarrow as it is.

use alldaynav_lake::{AsOf, Lake, LakeOptions};
use alldaynav_schemas::TABLE_NAMES;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_is_read_by_duckdb_and_pyarrow() {
    let lake =
        Lake::open(crate::shared_sample().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("parquet");
    let snap = lake.resolve(&AsOf::Latest).await.unwrap();
    let exported = lake.export_parquet(&out, &snap).await.unwrap();
    assert_eq!(exported.len(), TABLE_NAMES.len());
    for e in &exported {
        assert_eq!(e.rows, lake.count_rows(&e.table, None).await.unwrap(), "{}", e.table);
        assert!(e.path.is_file());
    }
    assert!(out.join("_snapshot.json").is_file());

    let script = crate::repo_root().join("scripts/check_parquet.py");
    let output = std::process::Command::new("python3").arg(&script).arg(&out).output();
    let output = match output {
        Ok(o) => o,
        Err(e) if !crate::required() => {
            eprintln!("skipping the DuckDB/pyarrow check: python3 not runnable ({e})");
            return;
        }
        Err(e) => panic!("python3: {e}"),
    };
    if output.status.code() == Some(2) && !crate::required() {
        eprintln!("skipping the DuckDB/pyarrow check: {}", String::from_utf8_lossy(&output.stderr));
        return;
    }
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    for e in &exported {
        let t = &report["tables"][&e.table];
        assert_eq!(t["pyarrow_rows"].as_u64(), Some(e.rows), "pyarrow {}", e.table);
        assert_eq!(t["duckdb_rows"].as_u64(), Some(e.rows), "duckdb {}", e.table);
    }
    assert_eq!(
        report["memory_embedding_len"].as_u64(),
        Some(lake.schema_options().embedding_dim as u64)
    );
    let join = report["duckdb_join"].as_array().unwrap();
    let steps: u64 = join.iter().map(|r| r[2].as_u64().unwrap()).sum();
    assert_eq!(steps, lake.count_rows("transitions", None).await.unwrap());
}

/// Issue 47: a lake is a plain LanceDB database; lancedb and pylance in Python list its
/// tables, read every row, search `memory.embedding` and scan with a filter, in the pinned
/// Lance file format. The lake is made fresh here, so it is in the format this build pins.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_lake_opens_in_lancedb_and_pylance() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("lake");
    let lake = crate::build_sample(&dir, 7).await;
    let script = crate::repo_root().join("scripts/check_lance.py");
    let output = match std::process::Command::new("python3")
        .arg(&script)
        .arg(&dir)
        .arg(TABLE_NAMES.join(","))
        .output()
    {
        Ok(o) => o,
        Err(e) if !crate::required() => {
            eprintln!("skipping the lancedb/pylance check: python3 not runnable ({e})");
            return;
        }
        Err(e) => panic!("python3: {e}"),
    };
    if output.status.code() == Some(2) && !crate::required() {
        eprintln!(
            "skipping the lancedb/pylance check: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        return;
    }
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    for table in TABLE_NAMES {
        assert_eq!(
            report["rows"][*table].as_u64(),
            Some(lake.count_rows(table, None).await.unwrap()),
            "rows of {table} in lancedb"
        );
    }
    assert_eq!(report["search_hits"], 3);
    assert_eq!(report["nearest_is_itself"], true, "{report}");
    assert!(report["filtered_rows"].as_u64().unwrap() > 0);
    assert!(report["filtered_max_step"].as_i64().unwrap() < 3);
    assert_eq!(report["observations_format"], alldaynav_lake::LANCE_FILE_FORMAT, "{report}");
}
