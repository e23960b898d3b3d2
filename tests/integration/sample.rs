//! The sample lake is deterministic: same seed, same content, here and in `data_samples/lake`.

use std::collections::BTreeMap;

use alldaynav_lake::{Lake, LakeOptions};
use alldaynav_schemas::TABLE_NAMES;
use arrow::util::display::{ArrayFormatter, FormatOptions};

/// Every table's rows rendered as sorted text, without wall-clock commit times.
pub async fn lake_content(lake: &Lake) -> BTreeMap<String, Vec<String>> {
    let mut out = BTreeMap::new();
    for table in TABLE_NAMES {
        let batches = lake.scan(table, None, &Default::default()).await.unwrap();
        let mut rows = Vec::new();
        for b in &batches {
            let opts = FormatOptions::default();
            let keep: Vec<usize> = (0..b.num_columns())
                .filter(|i| !(*table == "lineage" && b.schema().field(*i).name() == "committed_at"))
                .collect();
            let fmts: Vec<_> = keep
                .iter()
                .map(|i| ArrayFormatter::try_new(b.column(*i).as_ref(), &opts).unwrap())
                .collect();
            for r in 0..b.num_rows() {
                rows.push(
                    fmts.iter().map(|f| f.value(r).to_string()).collect::<Vec<_>>().join("|"),
                );
            }
        }
        rows.sort();
        out.insert(table.to_string(), rows);
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn same_seed_same_lake_content() {
    let shared =
        Lake::open(crate::shared_sample().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let a = lake_content(&shared).await;
    let tmp = tempfile::tempdir().unwrap();
    let b = lake_content(&crate::build_sample(&tmp.path().join("again"), 7).await).await;
    for table in TABLE_NAMES {
        assert_eq!(a[*table].len(), b[*table].len(), "{table} row count");
        assert!(a[*table] == b[*table], "{table} content differs between two runs of seed 7");
    }
    // Every table is populated; the big ones have hundreds of rows.
    for table in TABLE_NAMES {
        assert!(!a[*table].is_empty(), "{table} is empty");
    }
    for table in ["observations", "transitions", "evaluations", "lineage"] {
        assert!(a[table].len() >= 100, "{table} has {} rows", a[table].len());
    }
    // Checkpoint files are identical too.
    for entry in std::fs::read_dir(crate::shared_sample().join("checkpoints")).unwrap() {
        let entry = entry.unwrap();
        let other = tmp.path().join("again/checkpoints").join(entry.file_name());
        assert_eq!(std::fs::read(entry.path()).unwrap(), std::fs::read(other).unwrap());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_seed_another_lake() {
    let tmp = tempfile::tempdir().unwrap();
    let a = lake_content(&crate::build_sample(&tmp.path().join("s8"), 8).await).await;
    let shared =
        Lake::open(crate::shared_sample().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let b = lake_content(&shared).await;
    assert_ne!(a["observations"], b["observations"]);
}

/// `data_samples/lake` is the generator's output for seed 7, committed for people to explore.
/// After a deliberate generator change: `scripts/make-sample-lake.sh`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn committed_sample_lake_matches_the_generator() {
    let committed = crate::repo_root().join("data_samples/lake");
    assert!(committed.is_dir(), "data_samples/lake is missing; run scripts/make-sample-lake.sh");
    let tmp = tempfile::tempdir().unwrap();
    let copy = tmp.path().join("lake");
    crate::copy_dir(&committed, &copy);
    let lake = Lake::open(copy.to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let shared =
        Lake::open(crate::shared_sample().to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let (a, b) = (lake_content(&lake).await, lake_content(&shared).await);
    for table in TABLE_NAMES {
        assert!(
            a[*table] == b[*table],
            "data_samples/lake table `{table}` differs from the generator; run scripts/make-sample-lake.sh"
        );
    }
}
