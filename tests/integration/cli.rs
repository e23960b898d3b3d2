//! The `alldaynav` binary: commands, output formats, help, and one-line errors.

use std::path::Path;
use std::process::{Command, Output};

use alldaynav_lake::{Lake, LakeOptions};

fn alldaynav(lake: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .arg("--lake")
        .arg(lake)
        .args(args)
        .env_remove("ALLDAYNAV_LAKE")
        .output()
        .expect("run alldaynav")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn sample_copy(tmp: &Path) -> std::path::PathBuf {
    let copy = tmp.join("lake");
    crate::copy_dir(crate::shared_sample(), &copy);
    copy
}

async fn snapshot(lake: &Path) -> alldaynav_lake::Snapshot {
    Lake::open(lake.to_str().unwrap(), LakeOptions::default())
        .await
        .unwrap()
        .snapshot()
        .await
        .unwrap()
}

#[test]
fn init_info_and_versions() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("new");
    let o = alldaynav(&lake, &["lake", "init", "--embedding-dim", "32"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("embedding dim 32"));
    let o = alldaynav(&lake, &["lake", "info", "--schema"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    for t in alldaynav_schemas::TABLE_NAMES {
        assert!(out.contains(t), "{t} missing from lake info");
    }
    assert!(out.contains("FixedSizeList(32 x Float32)") || out.contains("32"), "{out}");
    let o = alldaynav(&lake, &["lake", "versions", "--table", "runs"]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Init is idempotent.
    assert!(alldaynav(&lake, &["lake", "init"]).status.success());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sql_formats_and_named_queries() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = sample_copy(tmp.path());
    let o = alldaynav(
        &lake,
        &["sql", "SELECT table_name FROM information_schema.tables ORDER BY table_name"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    for t in alldaynav_schemas::TABLE_NAMES {
        assert!(out.contains(t), "{t} not listed:\n{out}");
    }
    let o = alldaynav(
        &lake,
        &["sql", "SELECT obs_id, image, embedding FROM observations ORDER BY obs_id LIMIT 2"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("bytes>"), "images are summarised:\n{}", stdout(&o));
    let o = alldaynav(
        &lake,
        &["sql", "SELECT run_id, seed FROM runs ORDER BY run_id", "--format", "csv"],
    );
    assert_eq!(stdout(&o).lines().next(), Some("run_id,seed"));
    let o =
        alldaynav(&lake, &["sql", "SELECT run_id FROM runs ORDER BY run_id", "--format", "json"]);
    let first: serde_json::Value =
        serde_json::from_str(stdout(&o).lines().next().unwrap()).unwrap();
    assert_eq!(first["run_id"], "sample-run-00");
    let pq = tmp.path().join("out.parquet");
    let o = alldaynav(
        &lake,
        &["sql", "SELECT * FROM episodes", "--format", "parquet", "--out", pq.to_str().unwrap()],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(&std::fs::read(&pq).unwrap()[..4], b"PAR1");
    let o = alldaynav(&lake, &["query", "--list"]);
    assert!(stdout(&o).contains("run_summary"));
    let o = alldaynav(&lake, &["query", "run_summary"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("sample-run-02"));

    // Tag, then read as of the tag and as of an early lake version.
    let o = alldaynav(&lake, &["lake", "tag", "snap1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = alldaynav(
        &lake,
        &["sql", "SELECT COUNT(*) AS n FROM episodes", "--as-of", "snap1", "--format", "csv"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let o = alldaynav(
        &lake,
        &["sql", "SELECT COUNT(*) AS n FROM episodes", "--as-of", "3", "--format", "csv"],
    );
    assert_eq!(stdout(&o).trim(), "n\n0");
    let o = alldaynav(&lake, &["lake", "versions", "--limit", "5"]);
    assert!(stdout(&o).contains("tag snap1"), "{}", stdout(&o));
    let out = tmp.path().join("export");
    let o =
        alldaynav(&lake, &["lake", "export", "--out", out.to_str().unwrap(), "--as-of", "snap1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("memory/part-00000.parquet").is_file());
    let report = tmp.path().join("report");
    let o = alldaynav(&lake, &["report", "--out", report.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("| sample-run-00 | 8 |"), "{}", stdout(&o));
    for f in ["report.md", "success_ema.svg", "memory_growth.svg"] {
        assert!(report.join(f).is_file(), "{f}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_one_line_nonzero_and_changes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = sample_copy(tmp.path());
    let before = snapshot(&lake).await;
    for (args, needle) in [
        (vec!["sql", "SELECT * FROM nope"], "nope"),
        (vec!["sql", "SELECT nope_col FROM runs"], "nope_col"),
        (vec!["sql", "SELEKT 1"], "SELEKT"),
        (vec!["sql", "DELETE FROM runs"], "DML"),
        (vec!["sql", "SELECT 1", "--as-of", "no-such-tag"], "unknown tag `no-such-tag`"),
        (vec!["sql", "SELECT 1", "--as-of", "99999"], "unknown lake version 99999"),
        (vec!["sql", "SELECT 1", "--format", "xml"], "unknown format `xml`"),
        (vec!["query", "nope"], "unknown named query `nope`"),
        (vec!["lake", "versions", "--table", "nope"], "unknown table `nope`"),
        (vec!["lake", "tag", "123"], "is a number"),
    ] {
        let o = alldaynav(&lake, &args);
        assert!(!o.status.success(), "{args:?} should fail");
        let err = stderr(&o);
        let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(lines.len(), 1, "{args:?}: one line expected, got:\n{err}");
        assert!(lines[0].starts_with("error: "), "{args:?}: {err}");
        assert!(lines[0].contains(needle), "{args:?}: `{needle}` not in: {err}");
    }
    assert!(alldaynav(&lake, &["lake", "tag", "once"]).status.success());
    let o = alldaynav(&lake, &["lake", "tag", "once"]);
    assert!(stderr(&o).contains("already exists"));
    let after = snapshot(&lake).await;
    assert_eq!(
        before.versions.iter().filter(|(t, _)| *t != "lineage").collect::<Vec<_>>(),
        after.versions.iter().filter(|(t, _)| *t != "lineage").collect::<Vec<_>>(),
        "no data table moved"
    );

    let not_a_lake = tmp.path().join("empty");
    std::fs::create_dir_all(&not_a_lake).unwrap();
    let o = alldaynav(&not_a_lake, &["sql", "SELECT 1"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("is not an AllDayNav lake"), "{}", stderr(&o));
    assert_eq!(std::fs::read_dir(&not_a_lake).unwrap().count(), 0, "nothing created");
}

#[test]
fn every_command_has_help_with_an_example() {
    let tmp = tempfile::tempdir().unwrap();
    for cmd in [
        vec!["sql"],
        vec!["query"],
        vec!["sample-lake"],
        vec!["demo"],
        vec!["report"],
        vec!["lake", "init"],
        vec!["lake", "info"],
        vec!["lake", "versions"],
        vec!["lake", "tag"],
        vec!["lake", "export"],
        vec!["lake", "compact"],
        vec!["sim", "render"],
        vec!["sim", "map"],
        vec!["sim", "validate"],
        vec!["sim", "generate"],
        vec!["sim", "episodes"],
        vec!["bench", "render"],
    ] {
        let mut args = cmd.clone();
        args.push("--help");
        let o = alldaynav(tmp.path(), &args);
        assert!(o.status.success(), "{cmd:?}");
        assert!(
            stdout(&o).contains("Example: alldaynav"),
            "{cmd:?} help has no example:\n{}",
            stdout(&o)
        );
    }
}

/// Issue 49: a 350-term expression aborted with a stack overflow; an unknown tag's message
/// came twice; a closed pipe panicked; two documented named queries were unknown.
#[test]
fn deep_expressions_closed_pipes_and_messages_said_once() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("lake");
    assert!(alldaynav(&lake, &["lake", "init"]).status.success());
    let deep = format!("SELECT {} AS n", vec!["1"; 350].join("+"));
    let o = alldaynav(&lake, &["sql", &deep, "--format", "csv"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("350"), "{}", stdout(&o));

    let o = alldaynav(&lake, &["sql", "SELECT 1", "--as-of", "nosuchtag"]);
    let err = stderr(&o);
    assert!(!o.status.success());
    assert_eq!(err.matches("unknown tag `nosuchtag`").count(), 1, "{err}");

    for q in ["optimiser_rounds", "policy_versions"] {
        let o = alldaynav(&lake, &["query", q]);
        assert!(o.status.success(), "{q}: {}", stderr(&o));
    }

    // The reader goes away after the first byte: no panic message, no "error:" line.
    let mut child = Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .arg("--lake")
        .arg(&lake)
        .args(["lake", "info", "--schema"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    let err = stderr(&o);
    assert!(!err.contains("panicked") && !err.contains("Broken pipe"), "{err}");
}
