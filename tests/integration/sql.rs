//! SQL over the lake: the `.slt` files of `tests/slt/` (sqllogictest) against the sample
//! lake, the vector UDFs, named queries and `--as-of` reads.

use alldaynav_lake::{AsOf, Lake, LakeOptions};
use alldaynav_queries::{LakeSql, QueryError, named_queries};
use arrow::util::display::{ArrayFormatter, FormatOptions};
use arrow_schema::DataType;
use sqllogictest::{DBOutput, DefaultColumnType};

/// sqllogictest's view of a lake session.
struct SltLake {
    sql: LakeSql,
}

fn column_type(dt: &DataType) -> DefaultColumnType {
    if dt.is_integer() {
        DefaultColumnType::Integer
    } else if dt.is_floating() || matches!(dt, DataType::Decimal128(..)) {
        DefaultColumnType::FloatingPoint
    } else if matches!(dt, DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View) {
        DefaultColumnType::Text
    } else {
        DefaultColumnType::Any
    }
}

#[async_trait::async_trait]
impl sqllogictest::AsyncDB for SltLake {
    type Error = QueryError;
    type ColumnType = DefaultColumnType;

    async fn run(&mut self, sql: &str) -> Result<DBOutput<Self::ColumnType>, Self::Error> {
        let result = self.sql.sql(sql).await?;
        let types = result.schema.fields().iter().map(|f| column_type(f.data_type())).collect();
        let opts = FormatOptions::default().with_null("NULL");
        let mut rows = Vec::new();
        for b in &result.batches {
            let fmts: Vec<_> = b
                .columns()
                .iter()
                .map(|c| ArrayFormatter::try_new(c.as_ref(), &opts))
                .collect::<Result<_, _>>()
                .map_err(|e| QueryError::Output(e.to_string()))?;
            for r in 0..b.num_rows() {
                rows.push(
                    fmts.iter()
                        .map(|f| {
                            let s = f.value(r).to_string();
                            if s.is_empty() { "(empty)".to_string() } else { s }
                        })
                        .collect(),
                );
            }
        }
        Ok(DBOutput::Rows { types, rows })
    }

    async fn shutdown(&mut self) {}

    fn engine_name(&self) -> &str {
        "alldaynav-datafusion"
    }
}

/// Runs every `tests/slt/*.slt` against the sample lake. `UPDATE_SLT=1` rewrites the expected
/// results in place (review the diff).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqllogictest_files() {
    let lake =
        Lake::open(crate::shared_sample().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let sql = LakeSql::new(&lake, &AsOf::Latest).await.unwrap();
    let dir = crate::repo_root().join("tests/slt");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "slt"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no .slt files in {}", dir.display());
    for file in files {
        let s = sql.clone();
        let mut runner = sqllogictest::Runner::new(move || {
            let s = s.clone();
            async move { Ok::<_, QueryError>(SltLake { sql: s }) }
        });
        if std::env::var_os("UPDATE_SLT").is_some() {
            runner
                .update_test_file(
                    &file,
                    " ",
                    sqllogictest::default_validator,
                    sqllogictest::default_normalizer,
                    sqllogictest::default_column_validator,
                )
                .await
                .unwrap();
        } else if let Err(e) = runner.run_file_async(&file).await {
            panic!("{}: {e}", file.display());
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_named_query_runs() {
    let lake =
        Lake::open(crate::shared_sample().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let sql = LakeSql::new(&lake, &AsOf::Latest).await.unwrap();
    let all = named_queries();
    assert!(all.len() >= 8);
    for q in all {
        assert!(!q.description.is_empty(), "{} has no description", q.name);
        let r = sql.named(q.name).await.unwrap_or_else(|e| panic!("{}: {e}", q.name));
        assert!(r.num_rows() > 0, "{} returned nothing on the sample lake", q.name);
    }
    assert!(matches!(sql.named("nope").await, Err(QueryError::UnknownQuery { .. })));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn as_of_reads_an_old_snapshot() {
    let tmp = tempfile::tempdir().unwrap();
    let copy = tmp.path().join("lake");
    crate::copy_dir(crate::shared_sample(), &copy);
    let lake = Lake::open(copy.to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let count = |s: LakeSql| async move {
        let r = s.sql("SELECT COUNT(*) AS n FROM episodes").await.unwrap();
        r.batches[0].column(0).as_any().downcast_ref::<arrow_array::Int64Array>().unwrap().value(0)
    };
    // Lake version 5 is early in the first run: fewer episodes than now.
    let early = count(LakeSql::new(&lake, &AsOf::LakeVersion(5)).await.unwrap()).await;
    let now = count(LakeSql::new(&lake, &AsOf::Latest).await.unwrap()).await;
    assert!(early < now, "{early} < {now}");
    lake.tag("t1").await.unwrap();
    let tagged = count(LakeSql::new(&lake, &AsOf::Tag("t1".into())).await.unwrap()).await;
    assert_eq!(tagged, now);
}
