//! `lake check` and `lake repair`: every table's manifests and data files against lineage.
//!
//! Lineage records, for every commit, the table version it made, so it knows the newest
//! version each table must have. A table is **good** when its newest manifest and every data
//! file that manifest names read, and that version is at least what lineage recorded. It is
//! **unreadable** when its newest manifest (truncated, zeroed) or a data file fails; the check
//! walks down to the newest version that reads whole. It is **rolled back** when every
//! manifest reads but lineage recorded a newer version than the newest on storage (a deleted
//! manifest), which is the case that otherwise loses rows silently.
//!
//! **Repair** restores a damaged table to its last good version and records that in lineage
//! (job [`REPAIR_JOB`]). Manifests newer than the good version are moved aside to
//! `<table>.lance/_damaged/<time>/`, never deleted. Lance numbers versions `latest + 1`, so
//! the good version is committed again (Lance's restore) until the table is past every
//! version lineage ever recorded: no version number is reused for other rows, and the lost
//! ones are named in the repair's lineage row, so `--as-of` a lake version that needs one is
//! refused instead of answered with other rows. The lineage table itself is repaired by
//! moving its damaged manifests aside and appending one placeholder row per lost lake
//! version, which keeps "lineage row `i` is lake version `i + 2`" true.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use alldaynav_schemas::{ADDED_TABLES, LineageRow, TABLE_NAMES};
use lance::Dataset;
use lance::dataset::builder::DatasetBuilder;
use serde::{Deserialize, Serialize};
use tracing::{info, warn};

use crate::guard::{caught, lance_reason};
use crate::{Lake, LakeError, LakeOptions, Result, is_local, normalise_uri};

/// The lineage job of a repair.
pub const REPAIR_JOB: &str = "lake-repair";

/// What the check found in one table.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum TableState {
    /// The newest manifest and its data files read, and lineage records no newer version.
    Good,
    /// The newest manifest, or a data file it names, does not read.
    Unreadable {
        reason: String,
        /// The newest version whose manifest and data files read.
        last_readable: Option<u64>,
    },
    /// Every manifest reads, but lineage recorded a newer version than any on storage.
    RolledBack,
}

/// One table's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct TableCheck {
    pub table: String,
    /// The newest version with a manifest on storage.
    pub newest: Option<u64>,
    /// The newest version lineage recorded for the table (0: none).
    pub recorded: u64,
    #[serde(flatten)]
    pub state: TableState,
}

impl TableCheck {
    pub fn is_good(&self) -> bool {
        self.state == TableState::Good
    }

    /// The version a repair restores.
    fn good_version(&self) -> Option<u64> {
        match &self.state {
            TableState::Good => self.newest,
            TableState::RolledBack => self.newest,
            TableState::Unreadable { last_readable, .. } => *last_readable,
        }
    }
}

/// Every table's outcome, lineage first.
#[derive(Debug, Clone, Serialize)]
pub struct LakeCheck {
    pub uri: String,
    pub tables: Vec<TableCheck>,
}

impl LakeCheck {
    pub fn is_good(&self) -> bool {
        self.tables.iter().all(TableCheck::is_good)
    }
}

/// What a repair did to one table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TableRepair {
    pub table: String,
    pub restored_from: u64,
    /// The table's version after the repair.
    pub new_version: u64,
    /// Versions whose rows are gone (lake versions, for the lineage table).
    pub lost_versions: Vec<u64>,
    /// Rows lineage recorded in the lost versions.
    pub rows_lost: i64,
    /// Manifests moved under `_damaged/`.
    pub moved_aside: Vec<String>,
    pub reason: String,
}

/// Where a table's Lance dataset lives, with the lake's object-store options.
struct TableAt {
    uri: String,
    storage: HashMap<String, String>,
}

impl TableAt {
    fn new(lake_uri: &str, table: &str, opts: &LakeOptions) -> Self {
        Self {
            uri: format!("{lake_uri}/{table}.lance"),
            storage: opts.storage_options.iter().cloned().collect(),
        }
    }

    fn builder(&self) -> DatasetBuilder {
        DatasetBuilder::from_uri(&self.uri).with_storage_options(self.storage.clone())
    }

    /// Versions with a manifest on storage, newest first.
    async fn manifests(&self) -> std::result::Result<Vec<(u64, String)>, String> {
        let found = caught(self.builder().list_manifest_locations()).await?;
        let mut v: Vec<(u64, String)> = found
            .map_err(|e| lance_reason(&e))?
            .into_iter()
            .map(|l| (l.version, l.path.to_string()))
            .collect();
        v.sort_by_key(|m| std::cmp::Reverse(m.0));
        Ok(v)
    }

    async fn load(&self, version: u64) -> std::result::Result<Dataset, String> {
        caught(self.builder().with_version(version).load()).await?.map_err(|e| lance_reason(&e))
    }

    /// The dataset at `version` if its manifest and every data file it names read.
    async fn load_whole(&self, version: u64) -> std::result::Result<Dataset, String> {
        let ds = self.load(version).await?;
        caught(ds.validate()).await?.map_err(|e| lance_reason(&e))?;
        Ok(ds)
    }

    /// The newest version that reads whole, and why the ones above it did not.
    async fn newest_whole(&self, newest_first: &[(u64, String)]) -> (Option<u64>, Option<String>) {
        let mut first_failure = None;
        for (v, _) in newest_first {
            match self.load_whole(*v).await {
                Ok(_) => return (Some(*v), first_failure),
                Err(reason) => {
                    first_failure.get_or_insert(format!("version {v}: {reason}"));
                }
            }
        }
        (None, first_failure)
    }
}

fn lake_uri(uri: &str) -> Result<String> {
    let uri = normalise_uri(uri)?;
    if is_local(&uri) {
        if !std::path::Path::new(&uri).is_dir() {
            return Err(LakeError::NotALake { uri });
        }
        return std::fs::canonicalize(&uri)
            .map(|p| p.to_string_lossy().into_owned())
            .map_err(|source| LakeError::Io { path: uri, source });
    }
    Ok(uri)
}

async fn check_table(at: &TableAt, table: &str, recorded: u64) -> TableCheck {
    let manifests = match at.manifests().await {
        Ok(m) => m,
        Err(reason) => {
            return TableCheck {
                table: table.into(),
                newest: None,
                recorded,
                state: TableState::Unreadable { reason, last_readable: None },
            };
        }
    };
    let newest = manifests.first().map(|m| m.0);
    let (whole, failure) = at.newest_whole(&manifests).await;
    let state = match (whole, failure) {
        (Some(v), None) if v >= recorded => TableState::Good,
        (Some(_), None) => TableState::RolledBack,
        (last_readable, failure) => TableState::Unreadable {
            reason: failure.unwrap_or_else(|| "no manifest".into()),
            last_readable,
        },
    };
    TableCheck { table: table.into(), newest, recorded, state }
}

/// Lineage rows of the lineage table at `version`, in commit order.
async fn lineage_of(at: &TableAt, version: u64) -> Result<Vec<LineageRow>> {
    let ds = at.load(version).await.map_err(|reason| LakeError::DamagedTable {
        uri: at.uri.clone(),
        table: "lineage".into(),
        reason,
    })?;
    crate::lineage_rows(&ds).await
}

/// Checks every table of the lake at `uri` without opening it as a [`Lake`] (which refuses
/// a damaged one).
pub async fn check_lake(uri: &str, opts: &LakeOptions) -> Result<LakeCheck> {
    let uri = lake_uri(uri)?;
    let lineage_at = TableAt::new(&uri, "lineage", opts);
    let lineage = check_table(&lineage_at, "lineage", 0).await;
    if lineage.newest.is_none() && matches!(lineage.state, TableState::Unreadable { .. }) {
        let any = TABLE_NAMES
            .iter()
            .any(|t| !is_local(&uri) || std::path::Path::new(&format!("{uri}/{t}.lance")).is_dir());
        if !any {
            return Err(LakeError::NotALake { uri });
        }
    }
    let mut recorded = BTreeMap::<String, u64>::new();
    if let Some(v) = lineage.good_version() {
        for row in lineage_of(&lineage_at, v).await? {
            let e = recorded.entry(row.table_name).or_default();
            *e = (*e).max(row.table_version.max(0) as u64);
        }
    }
    let mut tables = vec![lineage];
    for table in TABLE_NAMES.iter().filter(|t| **t != "lineage") {
        let at = TableAt::new(&uri, table, opts);
        let rec = recorded.get(*table).copied().unwrap_or(0);
        let c = check_table(&at, table, rec).await;
        // A lake made before a table was added does not have it yet; `open` adds it.
        if c.newest.is_none() && rec == 0 && ADDED_TABLES.contains(table) {
            continue;
        }
        tables.push(c);
    }
    Ok(LakeCheck { uri, tables })
}

/// Moves every manifest newer than `keep` under `_damaged/<stamp>/`: copied, then removed.
async fn move_aside(
    at: &TableAt,
    manifests: &[(u64, String)],
    keep: u64,
    stamp: &str,
) -> Result<Vec<String>> {
    let mut moved = Vec::new();
    let newer: Vec<&(u64, String)> = manifests.iter().filter(|m| m.0 > keep).collect();
    if newer.is_empty() {
        return Ok(moved);
    }
    let (store, _, _) = at.builder().build_object_store().await?;
    for (_, path) in newer {
        let to_text = path.replacen("_versions/", &format!("_damaged/{stamp}/"), 1);
        store.copy(&store_path(path), &store_path(&to_text)).await?;
        store.delete(&store_path(path)).await?;
        warn!(from = path, to = to_text, "moved a damaged manifest aside");
        moved.push(to_text);
    }
    Ok(moved)
}

/// An object-store path from its text, its type inferred from where it goes (the lake crate
/// does not depend on `object_store` itself).
fn store_path<P: From<String>>(text: &str) -> P {
    P::from(text.to_string())
}

/// Restores every damaged table of the lake at `uri` to its last good version (see the
/// module docs) and records each repair in lineage. Returns what was done; an empty list
/// when the lake was good.
pub async fn repair_lake(uri: &str, opts: &LakeOptions) -> Result<Vec<TableRepair>> {
    let check = check_lake(uri, opts).await?;
    let uri = check.uri.clone();
    let stamp = chrono::Utc::now().format("%Y%m%dT%H%M%S%.3fZ").to_string();
    let mut repairs = Vec::new();
    for t in check.tables.iter().filter(|t| !t.is_good()) {
        let reason = match &t.state {
            TableState::Unreadable { reason, .. } => reason.clone(),
            TableState::RolledBack => format!(
                "newest version {} is behind lineage's {}",
                t.newest.unwrap_or(0),
                t.recorded
            ),
            TableState::Good => unreachable!("filtered"),
        };
        let good = t.good_version().ok_or_else(|| LakeError::Unrepairable {
            table: t.table.clone(),
            reason: format!("no version of it reads ({reason}); restore the lake from a copy"),
        })?;
        let at = TableAt::new(&uri, &t.table, opts);
        let manifests = at
            .manifests()
            .await
            .map_err(|reason| LakeError::Unrepairable { table: t.table.clone(), reason })?;
        let moved_aside = move_aside(&at, &manifests, good, &stamp).await?;
        let past = t.recorded.max(t.newest.unwrap_or(0));
        let (new_version, lost_versions) = if t.table == "lineage" {
            // Placeholders are appended below, through the lake, once it opens.
            (good, (good + 1..=past).collect())
        } else {
            let mut version = good;
            while version <= past {
                let mut ds = at
                    .load(good)
                    .await
                    .map_err(|reason| LakeError::Unrepairable { table: t.table.clone(), reason })?;
                ds.restore().await?;
                version = ds.version().version;
            }
            (version, (good + 1..=past).collect())
        };
        info!(table = t.table, good, new_version, "restored the last good version");
        repairs.push(TableRepair {
            table: t.table.clone(),
            restored_from: good,
            new_version,
            lost_versions,
            rows_lost: 0,
            moved_aside,
            reason,
        });
    }
    if repairs.is_empty() {
        return Ok(repairs);
    }
    // Opened without recovery: lost lake versions get their placeholders before any
    // recovered commit could take their numbers.
    let lake = Lake::open_without_recovery(&uri, opts.clone()).await?;
    let lineage = lake.read_lineage(None).await?;
    for r in &mut repairs {
        let lost: BTreeSet<u64> = r.lost_versions.iter().copied().collect();
        r.rows_lost = if r.table == "lineage" {
            lost.len() as i64
        } else {
            lineage
                .iter()
                .filter(|l| {
                    l.table_name == r.table && lost.contains(&(l.table_version.max(0) as u64))
                })
                .map(|l| l.rows)
                .sum()
        };
    }
    // The lineage table first: one placeholder row per lost lake version (the last one with
    // the repair's summary) keeps every lost number from being reused.
    repairs.sort_by_key(|r| r.table != "lineage");
    for r in &mut repairs {
        if r.table == "lineage" {
            let lost = r.lost_versions.clone();
            for (i, v) in lost.iter().enumerate() {
                let mut params = if i + 1 == lost.len() {
                    serde_json::to_value(&*r)?
                } else {
                    serde_json::json!({})
                };
                params["lost_lake_version"] = serde_json::json!(v);
                r.new_version = lake.record_repair("lineage", *v, &params).await?;
            }
        } else {
            lake.record_repair(&r.table, r.new_version, &serde_json::to_value(&*r)?).await?;
        }
    }
    Ok(repairs)
}

/// Versions lost to damage, by table (lake versions under `lineage`), from repair rows.
pub(crate) fn lost_versions(lineage: &[LineageRow]) -> BTreeMap<String, BTreeSet<u64>> {
    let mut lost: BTreeMap<String, BTreeSet<u64>> = BTreeMap::new();
    for l in lineage.iter().filter(|l| l.job == REPAIR_JOB) {
        let Ok(params) = serde_json::from_str::<serde_json::Value>(&l.params_json) else {
            continue;
        };
        let versions = params
            .get("lost_versions")
            .and_then(|v| v.as_array())
            .map(|a| a.iter().filter_map(|v| v.as_u64()).collect::<Vec<_>>())
            .unwrap_or_default();
        lost.entry(l.table_name.clone()).or_default().extend(versions);
        if let Some(v) = params.get("lost_lake_version").and_then(|v| v.as_u64()) {
            lost.entry("lineage".into()).or_default().insert(v);
        }
    }
    lost
}

/// The lake version a repair row was committed as, for the error that names it.
pub(crate) fn repaired_at(lineage: &[LineageRow], table: &str) -> u64 {
    lineage
        .iter()
        .enumerate()
        .filter(|(_, l)| l.job == REPAIR_JOB && l.table_name == table)
        .map(|(i, _)| i as u64 + 2)
        .next_back()
        .unwrap_or(0)
}
