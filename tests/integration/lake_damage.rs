//! Issue 49: a damaged lake. Copies of the sample lake get a truncated, zeroed or deleted
//! latest manifest, or lose a data file; every command then fails with one line naming the
//! table and pointing at `lake check` (no panic), writes are refused, `lake check` names the
//! state, and `lake repair` restores the last good version, recorded in lineage, with
//! `--as-of` a lost version refused from then on.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::{copy_dir, repo_root, shared_sample};

fn alldaynav(lake: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .arg("--lake")
        .arg(lake)
        .args(args)
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Rows of `table` through the SQL command (CSV, one number).
fn count(lake: &Path, table: &str, as_of: Option<&str>) -> Result<u64, String> {
    let sql = format!("SELECT count(*) AS n FROM {table}");
    let mut args = vec!["sql", "--format", "csv", sql.as_str()];
    if let Some(v) = as_of {
        args.extend(["--as-of", v]);
    }
    let o = alldaynav(lake, &args);
    if !o.status.success() {
        return Err(stderr(&o));
    }
    Ok(stdout(&o).lines().nth(1).unwrap().trim().parse().unwrap())
}

/// The manifest files of a table, newest first (Lance's V2 names count down from u64::MAX).
fn manifests(lake: &Path, table: &str) -> Vec<PathBuf> {
    let dir = lake.join(format!("{table}.lance/_versions"));
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "manifest"))
        .collect();
    v.sort();
    v
}

#[derive(Debug, Clone, Copy)]
enum Damage {
    TruncateManifest,
    ZeroManifest,
    DeleteManifest,
    DeleteDataFile,
}

fn damage(lake: &Path, table: &str, how: Damage) {
    let newest = manifests(lake, table).remove(0);
    match how {
        Damage::TruncateManifest => {
            std::fs::OpenOptions::new().write(true).open(&newest).unwrap().set_len(100).unwrap()
        }
        Damage::ZeroManifest => {
            let n = std::fs::metadata(&newest).unwrap().len() as usize;
            std::fs::write(&newest, vec![0u8; n]).unwrap()
        }
        Damage::DeleteManifest => std::fs::remove_file(&newest).unwrap(),
        Damage::DeleteDataFile => {
            let dir = lake.join(format!("{table}.lance/data"));
            let mut files: Vec<PathBuf> =
                std::fs::read_dir(&dir).unwrap().flatten().map(|e| e.path()).collect();
            files.sort();
            std::fs::remove_file(&files[0]).unwrap()
        }
    }
}

/// A command's failure is one line naming the table and `lake check`, never a panic.
fn assert_named_refusal(o: &Output, table: &str, what: &str) {
    let e = stderr(o);
    assert!(!o.status.success(), "{what} succeeded on a damaged lake");
    assert!(!e.contains("panicked at") && !e.contains("backtrace"), "{what} panicked: {e}");
    let last = e.lines().last().unwrap_or_default();
    assert!(
        last.starts_with("error: ")
            && last.contains(&format!("`{table}`"))
            && last.contains("lake check"),
        "{what}: {e}"
    );
}

#[test]
fn a_damaged_table_is_named_refused_and_repaired_to_its_last_good_version() {
    let tmp = tempfile::tempdir().unwrap();
    let sample = shared_sample();
    let table = "observations";
    let rows = count(sample, table, None).unwrap();
    let mcap = repo_root().join("data_samples/mcap/sim-s1-ros2.mcap");
    let mcap = mcap.to_str().unwrap();
    let mut outcomes = Vec::new();
    for how in [
        Damage::TruncateManifest,
        Damage::ZeroManifest,
        Damage::DeleteManifest,
        Damage::DeleteDataFile,
    ] {
        let lake = tmp.path().join(format!("{how:?}"));
        copy_dir(sample, &lake);
        let lake_version_before = manifests(&lake, "lineage").len() as u64;
        damage(&lake, table, how);

        // Reads and writes are refused by name.
        if !matches!(how, Damage::DeleteDataFile) {
            assert_named_refusal(&alldaynav(&lake, &["lake", "info"]), table, "lake info");
            assert_named_refusal(
                &alldaynav(&lake, &["ingest", mcap, "--run", "after-damage"]),
                table,
                "ingest",
            );
        }
        let all = format!("SELECT * FROM {table}");
        let o = alldaynav(&lake, &["sql", "--format", "csv", all.as_str()]);
        assert!(!o.status.success(), "{how:?}: every row read");
        let err = stderr(&o);
        assert!(
            err.contains(&format!("`{table}`")) && err.contains("lake check"),
            "{how:?}: {err}"
        );

        // The check names the state and fails.
        let o = alldaynav(&lake, &["lake", "check", "--json"]);
        assert!(!o.status.success(), "{how:?}: check passed a damaged lake");
        let check: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        let t = check["tables"].as_array().unwrap().iter().find(|t| t["table"] == table).unwrap();
        let expected =
            if matches!(how, Damage::DeleteManifest) { "rolled_back" } else { "unreadable" };
        assert_eq!(t["state"], expected, "{how:?}: {t}");
        let damaged: Vec<&str> = check["tables"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|t| t["state"] != "good")
            .map(|t| t["table"].as_str().unwrap())
            .collect();
        assert_eq!(damaged, [table], "{how:?}: only the damaged table is named");

        // Repair, then everything reads, the repair is in lineage and the lake takes writes.
        let o = alldaynav(&lake, &["lake", "repair"]);
        assert!(o.status.success(), "{how:?}: {}", stderr(&o));
        assert!(alldaynav(&lake, &["lake", "check"]).status.success(), "{how:?}: still damaged");
        let after = count(&lake, table, None).unwrap();
        assert!(
            after < rows,
            "{how:?}: the rows of the lost versions are gone ({after} of {rows})"
        );
        let moved = lake.join(format!("{table}.lance/_damaged"));
        assert_eq!(
            moved.is_dir(),
            !matches!(how, Damage::DeleteManifest),
            "{how:?}: damaged manifests are moved aside, not deleted"
        );
        let repairs = count(&lake, "lineage WHERE job = 'lake-repair'", None).unwrap();
        assert_eq!(repairs, 1, "{how:?}");
        // The last lake version before the damage needed the lost version: refused, not
        // answered with other rows.
        let e = count(&lake, table, Some(&lake_version_before.to_string())).unwrap_err();
        assert!(e.contains("lost to damage"), "{how:?}: {e}");
        let o = alldaynav(&lake, &["ingest", mcap, "--run", "after-repair"]);
        assert!(o.status.success(), "{how:?}: {}", stderr(&o));
        outcomes.push(format!("{how:?}: {expected}, {rows} -> {after} rows"));
    }
    eprintln!("{}", outcomes.join("\n"));
}

#[test]
fn a_damaged_lineage_table_is_repaired_without_reusing_a_lake_version() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("lake");
    copy_dir(shared_sample(), &lake);
    let newest = manifests(&lake, "lineage").len() as u64;
    damage(&lake, "lineage", Damage::TruncateManifest);
    assert_named_refusal(&alldaynav(&lake, &["lake", "info"]), "lineage", "lake info");
    let o = alldaynav(&lake, &["lake", "repair"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(alldaynav(&lake, &["lake", "check"]).status.success());
    // The lost lake version holds the repair's placeholder, and asking for it is refused.
    let e = count(&lake, "lineage", Some(&newest.to_string())).unwrap_err();
    assert!(e.contains("lost to damage"), "{e}");
    assert!(count(&lake, "lineage", Some(&(newest - 1).to_string())).is_ok());
}
