//! The experience lake: one API through which every job reads and writes.
//!
//! A lake is a LanceDB database (a local folder or an `s3://` URI) holding the tables of
//! [`alldaynav_schemas`]. Every append through [`Lake::append`] is one Lance commit and one
//! row in the `lineage` table naming the job, the writer and the table versions the job read;
//! the rows themselves carry that commit's `_write_id`, so any row traces back to its inputs.
//!
//! **Lake versions.** Lance versions are per table. The lake's own version is the version of
//! the `lineage` table: every commit adds one lineage row, so lineage version `V` fixes, for
//! every table, the newest table version recorded up to `V`. `--as-of V` resolves through
//! that; tags (`lake tag NAME`) are Lance tags set on every table at once, so a tagged
//! snapshot survives cleanup.
//!
//! **Crash safety.** Data is committed before its lineage row. A crash between the two leaves
//! rows whose write id has no lineage row; [`Lake::open`] finds such commits and records them
//! as job `unrecorded` (once the table has been quiet for [`RECOVERY_GRACE`], so a commit
//! another live process is still recording is not mistaken for one, and under a lake-wide
//! lock, so processes opening the lake together record an orphan once), so nothing committed
//! is ever invisible to lineage. What a crash can
//! lose is only what a [`BufferedWriter`] had not yet flushed.
//!
//! **Damage.** A table whose newest manifest does not read, or that is behind what lineage
//! recorded (a lost manifest), makes [`Lake::open`] fail naming it; [`check_lake`] reports
//! every table's state and [`repair_lake`] restores the last good version, recorded in
//! lineage, without reusing a version number. **Writers.** [`Lake::lease_run`] gives one
//! process a run to write (see [`WriterRole`]).

mod check;
mod error;
mod export;
mod guard;
mod lease;
mod writer;

pub mod progress;

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use alldaynav_schemas::{
    ADDED_TABLES, LakeRow, LineageRow, SchemaOptions, TABLE_NAMES, TimestampMicros,
    WRITE_ID_COLUMN, schema_for, stored_schema,
};
use arrow_array::cast::AsArray;
use arrow_array::{ArrayRef, RecordBatch, StringArray};
use arrow_schema::{DataType, Schema, SchemaRef};
use futures::TryStreamExt;
use lance::Dataset;
use lancedb::Table;
use serde::{Deserialize, Serialize};
use tracing::{debug, info, warn};

use crate::guard::{caught, lance_reason};

/// How long a table must have been left alone before [`Lake::open`] takes a commit of it
/// without a lineage row for a crashed writer's.
pub const RECOVERY_GRACE: Duration = Duration::from_secs(30);

pub use check::{
    LakeCheck, REPAIR_JOB, TableCheck, TableRepair, TableState, check_lake, repair_lake,
};
pub use error::{LakeError, Result};
pub use export::ExportedTable;
pub use lease::{LEASE_PATIENCE, LakeLock, RunLease, WriterRole};
pub use writer::{BufferedWriter, CommitPolicy};

/// The Lance file format of every table a lake creates, pinned (not Lance's moving
/// "stable") so that a Lance upgrade cannot change what other readers (pylance, lancedb in
/// Python, DuckDB's lance extension) are handed. Tables keep the format they were made with.
pub const LANCE_FILE_FORMAT: &str = "2.2";

/// The lake a command uses when none is named.
pub const DEFAULT_LAKE_URI: &str = "./lake";

/// How to open a lake.
#[derive(Debug, Clone, Default)]
pub struct LakeOptions {
    /// Object-store options (for `s3://`: `aws_endpoint`, `aws_access_key_id`,
    /// `aws_secret_access_key`, `aws_region`, `allow_http`).
    pub storage_options: Vec<(String, String)>,
    /// Schema options used when creating tables; an existing lake's own width wins.
    pub schema: SchemaOptions,
    /// How long a table must have been left alone before its commits without lineage are
    /// taken for a crashed writer's and recorded (`None`: [`RECOVERY_GRACE`]).
    pub recovery_grace: Option<Duration>,
    /// Open for reading only (`alldaynav sql`, `query`): no crash recovery on open (it reads
    /// all of lineage and may write), and every write is refused with
    /// [`LakeError::ReadOnly`]. A commit a crashed writer left without lineage stays
    /// readable and is recorded by the next writable open. (A table that a newer version of
    /// the schema added is still created, empty, so that old lakes open.)
    pub read_only: bool,
}

impl LakeOptions {
    /// [`Self::from_env`], opened for reading only ([`Self::read_only`]).
    pub fn read_only_from_env() -> Self {
        Self { read_only: true, ..Self::from_env() }
    }

    /// Options from `ALLDAYNAV_S3_*` / `AWS_*` environment variables, for `s3://` lakes.
    pub fn from_env() -> Self {
        let mut storage_options = Vec::new();
        for (env, key) in [
            ("AWS_ENDPOINT_URL", "aws_endpoint"),
            ("AWS_ACCESS_KEY_ID", "aws_access_key_id"),
            ("AWS_SECRET_ACCESS_KEY", "aws_secret_access_key"),
            ("AWS_REGION", "aws_region"),
            ("AWS_ALLOW_HTTP", "allow_http"),
        ] {
            if let Ok(v) = std::env::var(env) {
                storage_options.push((key.to_string(), v));
            }
        }
        Self { storage_options, ..Self::default() }
    }
}

/// Who is writing and from what: recorded in `lineage` with every commit.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WriteContext {
    /// The job, e.g. `memory_update`.
    pub job: String,
    /// The writer instance, e.g. `run-0001/explorer`.
    pub writer: String,
    /// Table versions the job read, as `table@version`.
    pub reads: Vec<String>,
    /// The job's parameters as JSON.
    pub params_json: String,
}

impl WriteContext {
    pub fn new(job: impl Into<String>, writer: impl Into<String>) -> Self {
        Self { job: job.into(), writer: writer.into(), reads: Vec::new(), params_json: "{}".into() }
    }

    /// Records that the job read `tables` at the versions of `snapshot`.
    pub fn reading(mut self, snapshot: &Snapshot, tables: &[&str]) -> Self {
        for t in tables {
            if let Some(v) = snapshot.versions.get(*t) {
                self.reads.push(format!("{t}@{v}"));
            }
        }
        self.reads.sort();
        self.reads.dedup();
        self
    }

    pub fn with_params(mut self, params: &impl Serialize) -> Self {
        self.params_json = serde_json::to_string(params).unwrap_or_else(|_| "{}".into());
        self
    }
}

/// The result of one commit.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Commit {
    pub table: String,
    pub table_version: u64,
    pub rows: u64,
    pub write_id: String,
    /// Lake version (lineage table version) after the commit.
    pub lake_version: u64,
}

/// A version of every table: what a consistent read of the lake sees.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Snapshot {
    /// Table name to Lance version, sorted.
    pub versions: BTreeMap<String, u64>,
    /// The lake version (lineage version) this snapshot was taken at.
    pub lake_version: u64,
}

/// Which state of the lake to read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AsOf {
    Latest,
    Tag(String),
    LakeVersion(u64),
}

impl AsOf {
    /// Parses `--as-of`: a number is a lake version, anything else a tag.
    pub fn parse(s: &str) -> Self {
        match s.parse::<u64>() {
            Ok(v) => Self::LakeVersion(v),
            Err(_) => Self::Tag(s.to_string()),
        }
    }
}

/// `s` as a SQL string literal: in single quotes, each quote doubled. Scan filters and
/// queries are SQL text; this is the one place a value is quoted into one.
pub fn sql_string(s: &str) -> String {
    format!("'{}'", s.replace('\'', "''"))
}

/// `values` as a comma-separated list of SQL string literals, for `IN (...)`.
pub fn sql_strings<S: AsRef<str>>(values: impl IntoIterator<Item = S>) -> String {
    values.into_iter().map(|v| sql_string(v.as_ref())).collect::<Vec<_>>().join(", ")
}

/// A scan request: optional SQL filter, projection and limit.
#[derive(Debug, Clone, Default)]
pub struct Scan {
    pub filter: Option<String>,
    pub columns: Option<Vec<String>>,
    pub limit: Option<i64>,
}

impl Scan {
    pub fn filter(mut self, f: impl Into<String>) -> Self {
        self.filter = Some(f.into());
        self
    }
    pub fn columns(mut self, cols: &[&str]) -> Self {
        self.columns = Some(cols.iter().map(|c| c.to_string()).collect());
        self
    }
    pub fn limit(mut self, n: i64) -> Self {
        self.limit = Some(n);
        self
    }
}

/// One version of one table.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct TableVersion {
    pub version: u64,
    pub timestamp_micros: i64,
}

/// `text` as a lake tag name: every character Lance does not allow in a tag (anything but
/// ASCII letters, digits, '.', '-' and '_') becomes '-', so a run on scene `train:40000`
/// tags `lifelong-train-40000-ep0030`.
pub fn tag_name(text: &str) -> String {
    text.chars()
        .map(|c| if c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_') { c } else { '-' })
        .collect()
}

/// A lake tag: one Lance tag of the same name on every table.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct LakeTag {
    pub name: String,
    pub versions: BTreeMap<String, u64>,
}

/// An open lake.
pub struct Lake {
    uri: String,
    storage_options: Vec<(String, String)>,
    schema: SchemaOptions,
    tables: BTreeMap<String, Table>,
    write_seq: AtomicU64,
    /// The newest version lineage records of each table: a table found below it was rolled
    /// back (a lost manifest), and no write may reuse its version numbers.
    recorded: Mutex<BTreeMap<String, u64>>,
    /// [`LakeOptions::recovery_grace`], resolved.
    recovery_grace: Duration,
    /// [`LakeOptions::read_only`].
    read_only: bool,
}

impl std::fmt::Debug for Lake {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Lake")
            .field("uri", &self.uri)
            .field("embedding_dim", &self.schema.embedding_dim)
            .finish()
    }
}

fn normalise_uri(uri: &str) -> Result<String> {
    if uri.is_empty() {
        return Err(LakeError::BadUri { uri: uri.into(), reason: "empty".into() });
    }
    if let Some((scheme, _)) = uri.split_once("://") {
        return match scheme {
            "s3" | "file" | "memory" => Ok(uri.trim_end_matches('/').to_string()),
            other => Err(LakeError::BadUri {
                uri: uri.into(),
                reason: format!("unsupported scheme `{other}` (use a folder path or s3://)"),
            }),
        };
    }
    Ok(uri.trim_end_matches('/').to_string())
}

/// An object-store lake that cannot be reached is one line saying why; a local one keeps
/// Lance's error.
fn unreachable_lake(uri: &str, e: lancedb::Error) -> LakeError {
    if is_local(uri) {
        return e.into();
    }
    LakeError::Unreachable {
        uri: uri.to_string(),
        reason: error::object_store_reason(&e.to_string()),
    }
}

fn is_local(uri: &str) -> bool {
    !uri.contains("://")
}

impl Lake {
    async fn connect(uri: &str, opts: &LakeOptions) -> Result<lancedb::Connection> {
        lancedb::connect(uri)
            .storage_options(opts.storage_options.clone())
            .storage_option("new_table_data_storage_version", LANCE_FILE_FORMAT)
            // Strong consistency: the explorer and optimiser are separate processes sharing
            // the lake, and each must see the other's commits on its next read.
            .read_consistency_interval(Duration::ZERO)
            .execute()
            .await
            .map_err(|e| unreachable_lake(uri, e))
    }

    /// The lake's table names: the first call that reaches the store.
    async fn table_names(uri: &str, db: &lancedb::Connection) -> Result<BTreeSet<String>> {
        let names = db.table_names().execute().await.map_err(|e| unreachable_lake(uri, e))?;
        Ok(names.into_iter().collect())
    }

    /// Creates a lake at `uri`, or adds whatever tables an existing lake lacks. Idempotent.
    pub async fn create(uri: &str, opts: LakeOptions) -> Result<Self> {
        let uri = normalise_uri(uri)?;
        if is_local(&uri) {
            std::fs::create_dir_all(&uri)
                .map_err(|source| LakeError::Io { path: uri.clone(), source })?;
        }
        let db = Self::connect(&uri, &opts).await?;
        let existing = Self::table_names(&uri, &db).await?;
        let mut schema_opts = opts.schema;
        if let Some(dim) = existing_embedding_dim(&db, &existing).await? {
            schema_opts.embedding_dim = dim;
        }
        for name in TABLE_NAMES {
            if !existing.contains(*name) {
                let schema = stored_schema(schema_for(name, &schema_opts)?.as_ref());
                match db.create_empty_table(*name, schema).execute().await {
                    Ok(_) => info!(table = name, "created table"),
                    // Another process creating the same lake at the same moment won.
                    Err(lancedb::Error::TableAlreadyExists { .. }) => {}
                    Err(e) => return Err(e.into()),
                }
            }
        }
        let grace = opts.recovery_grace.unwrap_or(RECOVERY_GRACE);
        let lake = Self::open_with(uri, db, opts.storage_options, schema_opts, grace).await?;
        lake.record_unrecorded_commits().await?;
        Ok(lake)
    }

    /// Opens an existing lake. A folder without lake tables is [`LakeError::NotALake`].
    pub async fn open(uri: &str, opts: LakeOptions) -> Result<Self> {
        let lake = Self::open_without_recovery(uri, opts).await?;
        if lake.read_only {
            // A reader records nothing, but a rolled-back table is still refused by name.
            lake.refuse_rolled_back(&lake.recorded_versions().await?).await?;
        } else {
            lake.record_unrecorded_commits().await?;
        }
        Ok(lake)
    }

    /// [`Lake::open`] without recording crashed writers' commits (the repair writes its
    /// placeholders first).
    pub(crate) async fn open_without_recovery(uri: &str, opts: LakeOptions) -> Result<Self> {
        let uri = normalise_uri(uri)?;
        if is_local(&uri) && !std::path::Path::new(&uri).is_dir() {
            return Err(LakeError::NotALake { uri });
        }
        let db = Self::connect(&uri, &opts).await?;
        let existing = Self::table_names(&uri, &db).await?;
        let missing: Vec<String> =
            TABLE_NAMES.iter().filter(|t| !existing.contains(**t)).map(|t| t.to_string()).collect();
        if missing.len() == TABLE_NAMES.len() {
            return Err(LakeError::NotALake { uri });
        }
        let (added, missing): (Vec<String>, Vec<String>) =
            missing.into_iter().partition(|t| ADDED_TABLES.contains(&t.as_str()));
        if !missing.is_empty() {
            return Err(LakeError::MissingTables { uri, missing });
        }
        let mut schema_opts = opts.schema;
        if let Some(dim) = existing_embedding_dim(&db, &existing).await? {
            schema_opts.embedding_dim = dim;
        }
        // A lake made before a table was added gets it, empty: nothing else changes.
        for name in &added {
            let schema = stored_schema(schema_for(name, &schema_opts)?.as_ref());
            match db.create_empty_table(name.as_str(), schema).execute().await {
                Ok(_) => info!(table = name.as_str(), "upgraded the lake: created table"),
                Err(lancedb::Error::TableAlreadyExists { .. }) => {}
                Err(e) => return Err(e.into()),
            }
        }
        let grace = opts.recovery_grace.unwrap_or(RECOVERY_GRACE);
        let mut lake = Self::open_with(uri, db, opts.storage_options, schema_opts, grace).await?;
        lake.read_only = opts.read_only;
        Ok(lake)
    }

    /// Refuses `action` on a lake opened with [`LakeOptions::read_only`].
    fn refuse_read_only(&self, action: &str) -> Result<()> {
        if self.read_only {
            return Err(LakeError::ReadOnly { uri: self.uri.clone(), action: action.to_string() });
        }
        Ok(())
    }

    async fn open_with(
        uri: String,
        db: lancedb::Connection,
        storage_options: Vec<(String, String)>,
        schema: SchemaOptions,
        recovery_grace: Duration,
    ) -> Result<Self> {
        let mut tables = BTreeMap::new();
        for name in TABLE_NAMES {
            let damaged = |reason: String| LakeError::DamagedTable {
                uri: uri.clone(),
                table: name.to_string(),
                reason,
            };
            // Opening loads the newest manifest, which is where a damaged one panics inside
            // Lance: it runs caught.
            let table = caught(db.open_table(*name).execute())
                .await
                .map_err(damaged)?
                .map_err(|e| damaged(lance_reason(&e)))?;
            tables.insert(name.to_string(), table);
        }
        let lake = Self {
            uri,
            storage_options,
            schema,
            tables,
            write_seq: AtomicU64::new(0),
            recorded: Mutex::new(BTreeMap::new()),
            recovery_grace,
            read_only: false,
        };
        let lineage_rows = lake.table("lineage")?.count_rows(None).await? as u64;
        lake.write_seq.store(lineage_rows, Ordering::SeqCst);
        Ok(lake)
    }

    pub fn uri(&self) -> &str {
        &self.uri
    }

    pub fn storage_options(&self) -> &[(String, String)] {
        &self.storage_options
    }

    pub fn schema_options(&self) -> SchemaOptions {
        self.schema
    }

    fn table(&self, name: &str) -> Result<&Table> {
        self.tables.get(name).ok_or_else(|| LakeError::UnknownTable(name.to_string()))
    }

    /// The stored schema of a table (logical columns plus `_write_id`).
    pub fn stored_schema(&self, table: &str) -> Result<SchemaRef> {
        let logical = schema_for(table, &self.schema)
            .map_err(|_| LakeError::UnknownTable(table.to_string()))?;
        Ok(stored_schema(logical.as_ref()))
    }

    /// Appends typed rows as one commit.
    pub async fn append<R: LakeRow>(&self, rows: &[R], ctx: &WriteContext) -> Result<Commit> {
        let batch = R::to_batch(rows, &self.schema)?;
        self.append_batch(R::TABLE, batch, ctx).await
    }

    /// Appends one batch to `table` as one commit, after checking it against the table's
    /// schema (column names, types and nullability; metadata is ignored). A rejected batch
    /// writes nothing.
    pub async fn append_batch(
        &self,
        table: &str,
        batch: RecordBatch,
        ctx: &WriteContext,
    ) -> Result<Commit> {
        self.refuse_read_only(&format!("an append to `{table}`"))?;
        if table == "lineage" {
            return Err(LakeError::SchemaMismatch {
                table: table.into(),
                reason: "the lineage table is written by the lake itself".into(),
            });
        }
        let tbl = self.table(table)?;
        let logical = schema_for(table, &self.schema)?;
        check_schema(table, &logical, batch.schema().as_ref())?;
        let rows = batch.num_rows() as u64;
        self.refuse_if_rolled_back(table).await?;
        let write_id = self.next_write_id(ctx);
        let stamped = stamp_write_id(&batch, &logical, &write_id)?;
        let added = tbl.add(stamped).execute().await?;
        let table_version = if added.version == 0 { tbl.version().await? } else { added.version };
        self.record_commit(table, table_version, rows, write_id, ctx).await
    }

    /// Writes the lineage row of a data commit and returns the commit.
    async fn record_commit(
        &self,
        table: &str,
        table_version: u64,
        rows: u64,
        write_id: String,
        ctx: &WriteContext,
    ) -> Result<Commit> {
        let lake_version = self
            .write_lineage(LineageRow {
                write_id: write_id.clone(),
                job: ctx.job.clone(),
                writer: ctx.writer.clone(),
                table_name: table.to_string(),
                table_version: table_version as i64,
                rows: rows as i64,
                reads: ctx.reads.clone(),
                params_json: ctx.params_json.clone(),
                committed_at: now_micros(),
            })
            .await?;
        self.note_recorded(table, table_version);
        debug!(table, table_version, rows, write_id, "committed");
        Ok(Commit { table: table.to_string(), table_version, rows, write_id, lake_version })
    }

    /// Replaces rows of `table` whose `key` matches, inserting the rest (one commit).
    pub async fn upsert<R: LakeRow>(
        &self,
        key: &str,
        rows: &[R],
        ctx: &WriteContext,
    ) -> Result<Commit> {
        let table = R::TABLE;
        self.refuse_read_only(&format!("an upsert into `{table}`"))?;
        let tbl = self.table(table)?;
        let logical = R::schema(&self.schema);
        let batch = R::to_batch(rows, &self.schema)?;
        self.refuse_if_rolled_back(table).await?;
        let write_id = self.next_write_id(ctx);
        let stamped = stamp_write_id(&batch, &logical, &write_id)?;
        let schema = stamped.schema();
        let reader = arrow_array::RecordBatchIterator::new(vec![Ok(stamped)], schema);
        let mut merge = tbl.merge_insert(&[key]);
        merge.when_matched_update_all(None).when_not_matched_insert_all();
        let res = merge.execute(Box::new(reader)).await?;
        let table_version = if res.version == 0 { tbl.version().await? } else { res.version };
        self.record_commit(table, table_version, rows.len() as u64, write_id, ctx).await
    }

    fn note_recorded(&self, table: &str, version: u64) {
        let mut recorded = self.recorded.lock().unwrap_or_else(PoisonError::into_inner);
        let e = recorded.entry(table.to_string()).or_default();
        *e = (*e).max(version);
    }

    /// Refuses a write to a table that is behind lineage: its next version number was
    /// already used by a commit whose manifest is gone, and reusing it would make a lake
    /// version that once read those rows read others.
    async fn refuse_if_rolled_back(&self, table: &str) -> Result<()> {
        let recorded = self
            .recorded
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .get(table)
            .copied()
            .unwrap_or(0);
        let latest = self.table(table)?.version().await?;
        if latest < recorded {
            return Err(self.rolled_back(table, latest, recorded));
        }
        Ok(())
    }

    fn rolled_back(&self, table: &str, latest: u64, recorded: u64) -> LakeError {
        LakeError::DamagedTable {
            uri: self.uri.clone(),
            table: table.to_string(),
            reason: format!(
                "its newest readable version is {latest} but lineage recorded version {recorded}: a manifest is missing or damaged, and its rows with it"
            ),
        }
    }

    /// Records a repair in lineage (job [`REPAIR_JOB`], zero rows); the lake version.
    pub(crate) async fn record_repair(
        &self,
        table: &str,
        table_version: u64,
        params: &serde_json::Value,
    ) -> Result<u64> {
        self.refuse_read_only("a repair")?;
        let ctx = WriteContext::new(REPAIR_JOB, REPAIR_JOB);
        let write_id = self.next_write_id(&ctx);
        self.note_recorded(table, table_version);
        self.write_lineage(LineageRow {
            write_id,
            job: ctx.job,
            writer: ctx.writer,
            table_name: table.to_string(),
            table_version: table_version as i64,
            rows: 0,
            reads: vec![],
            params_json: params.to_string(),
            committed_at: now_micros(),
        })
        .await
    }

    fn next_write_id(&self, ctx: &WriteContext) -> String {
        let seq = self.write_seq.fetch_add(1, Ordering::SeqCst) + 1;
        format!("{}:{}:{seq:08}", ctx.writer, ctx.job)
    }

    async fn write_lineage(&self, row: LineageRow) -> Result<u64> {
        let tbl = self.table("lineage")?;
        let logical = LineageRow::schema(&self.schema);
        let write_id = row.write_id.clone();
        let batch = LineageRow::to_batch(&[row], &self.schema)?;
        let stamped = stamp_write_id(&batch, &logical, &write_id)?;
        let added = tbl.add(stamped).execute().await?;
        Ok(if added.version == 0 { tbl.version().await? } else { added.version })
    }

    /// The newest version lineage records of each table, from lineage's two columns that
    /// say it (the full rows carry parameters and reads, and cost an open most of its time).
    async fn recorded_versions(&self) -> Result<BTreeMap<String, u64>> {
        let scan = Scan::default().columns(&["table_name", "table_version"]);
        let mut recorded: BTreeMap<String, u64> = BTreeMap::new();
        for b in self.scan("lineage", None, &scan).await? {
            let column = |c: &str| {
                b.column_by_name(c).cloned().ok_or_else(|| LakeError::DamagedTable {
                    uri: self.uri.clone(),
                    table: "lineage".into(),
                    reason: format!("no column `{c}`"),
                })
            };
            let (names, versions) = (column("table_name")?, column("table_version")?);
            let names = names.as_string::<i32>();
            let versions = versions.as_primitive::<arrow_array::types::Int64Type>();
            for (name, version) in names.iter().zip(versions.iter()) {
                if let (Some(name), Some(version)) = (name, version) {
                    let e = recorded.entry(name.to_string()).or_default();
                    *e = (*e).max(version as u64);
                }
            }
        }
        Ok(recorded)
    }

    /// Refuses a lake with a table behind what lineage records of it (a lost manifest).
    /// Returns each data table's latest version with the last one lineage records (version 1,
    /// the empty table made by `create`, where lineage has none).
    async fn refuse_rolled_back(
        &self,
        recorded: &BTreeMap<String, u64>,
    ) -> Result<Vec<(&'static str, u64, u64)>> {
        let mut versions = Vec::with_capacity(TABLE_NAMES.len());
        for name in TABLE_NAMES.iter().copied().filter(|t| *t != "lineage") {
            let latest = self.table(name)?.version().await?;
            let last_recorded = recorded.get(name).copied().unwrap_or(1);
            if latest < last_recorded {
                return Err(self.rolled_back(name, latest, last_recorded));
            }
            versions.push((name, latest, last_recorded));
        }
        Ok(versions)
    }

    /// Finds commits whose rows have no lineage row (a crash between the data commit and its
    /// lineage commit) and records them as job `unrecorded` (tables committed to within
    /// [`RECOVERY_GRACE`] are left for a later open).
    ///
    /// Several processes open a lake at once (`run`, its explorer and its optimiser), and each
    /// would find the same orphans: the recording runs under the lake's recovery lock
    /// ([`Lake::lock_lake`]), with lineage read again inside it, so an orphan is recorded once.
    async fn record_unrecorded_commits(&self) -> Result<()> {
        let recorded = self.recorded_versions().await?;
        let mut candidates = Vec::new();
        for (name, latest, last_recorded) in self.refuse_rolled_back(&recorded).await? {
            self.note_recorded(name, last_recorded);
            if latest == last_recorded {
                continue;
            }
            let ds = self.dataset(name, None).await?;
            // Another process may be between a data commit and its lineage row right now
            // (the explorer and optimiser share the lake): only a table left alone for
            // RECOVERY_GRACE is taken to hold a crashed writer's commit; a later open
            // records it.
            let age = chrono::Utc::now() - ds.version().timestamp;
            if age.to_std().unwrap_or_default() < self.recovery_grace {
                debug!(table = name, "newest commit is recent; recovery deferred");
                continue;
            }
            candidates.push(name);
        }
        if candidates.is_empty() {
            return Ok(());
        }
        let _lock = self.lock_lake("recovery").await?;
        // What another process recorded while this one waited for the lock is known now.
        let lineage = self.read_lineage(None).await?;
        let known: BTreeSet<&str> = lineage.iter().map(|l| l.write_id.as_str()).collect();
        for name in candidates {
            let ds = self.dataset(name, None).await?;
            let latest = ds.version().version;
            let mut scanner = ds.scan();
            scanner.project(&[WRITE_ID_COLUMN])?;
            let batches: Vec<RecordBatch> = scanner.try_into_stream().await?.try_collect().await?;
            let mut orphans = BTreeMap::<String, i64>::new();
            for b in &batches {
                for id in b.column(0).as_string::<i32>().iter().flatten() {
                    if !known.contains(id) {
                        *orphans.entry(id.to_string()).or_default() += 1;
                    }
                }
            }
            for (write_id, rows) in orphans {
                warn!(table = name, write_id, "recording a commit that had no lineage row");
                self.write_lineage(LineageRow {
                    write_id,
                    job: "unrecorded".into(),
                    writer: "lake-recovery".into(),
                    table_name: name.to_string(),
                    table_version: latest as i64,
                    rows,
                    reads: vec![],
                    params_json: "{}".into(),
                    committed_at: now_micros(),
                })
                .await?;
            }
        }
        Ok(())
    }

    /// The Lance dataset of `table`, at the latest version or a given one.
    pub async fn dataset(&self, table: &str, version: Option<u64>) -> Result<Arc<Dataset>> {
        let tbl = self.table(table)?;
        let wrapper = tbl.dataset().ok_or_else(|| LakeError::UnknownTable(table.to_string()))?;
        let ds = wrapper.get().await?;
        match version {
            None => Ok(ds),
            Some(v) if v == ds.version().version => Ok(ds),
            Some(v) => match ds.checkout_version(v).await {
                Ok(d) => Ok(Arc::new(d)),
                Err(_) => {
                    Err(LakeError::UnknownTableVersion { table: table.to_string(), version: v })
                }
            },
        }
    }

    /// Current version of every table.
    pub async fn snapshot(&self) -> Result<Snapshot> {
        let mut versions = BTreeMap::new();
        for (name, tbl) in &self.tables {
            versions.insert(name.clone(), tbl.version().await?);
        }
        let lake_version = versions.get("lineage").copied().unwrap_or(1);
        Ok(Snapshot { versions, lake_version })
    }

    /// Resolves `--as-of` to a version of every table. A snapshot that needs a version lost
    /// to damage (see [`repair_lake`]) is refused: those version numbers now hold other rows.
    pub async fn resolve(&self, as_of: &AsOf) -> Result<Snapshot> {
        let snap = self.resolve_versions(as_of).await?;
        if !matches!(as_of, AsOf::Latest) {
            self.refuse_lost_versions(&snap).await?;
        }
        Ok(snap)
    }

    async fn refuse_lost_versions(&self, snap: &Snapshot) -> Result<()> {
        let filter = format!("job = '{REPAIR_JOB}'");
        let batches = self.scan("lineage", None, &Scan::default().filter(filter)).await?;
        if batches.iter().all(|b| b.num_rows() == 0) {
            return Ok(());
        }
        let mut repairs = Vec::new();
        for b in &batches {
            repairs.extend(LineageRow::from_batch(b)?);
        }
        let lost = check::lost_versions(&repairs);
        for (table, version) in &snap.versions {
            let needs = if table == "lineage" { snap.lake_version } else { *version };
            if lost.get(table).is_some_and(|l| l.contains(&needs)) {
                let lineage = self.read_lineage(None).await?;
                return Err(LakeError::LostVersion {
                    lake_version: snap.lake_version,
                    table: table.clone(),
                    table_version: needs,
                    repaired_at: check::repaired_at(&lineage, table),
                });
            }
        }
        Ok(())
    }

    async fn resolve_versions(&self, as_of: &AsOf) -> Result<Snapshot> {
        match as_of {
            AsOf::Latest => self.snapshot().await,
            AsOf::Tag(name) => {
                let tags = self.tags().await?;
                let tag = tags
                    .into_iter()
                    .find(|t| &t.name == name)
                    .ok_or_else(|| LakeError::UnknownTag(name.clone()))?;
                let lake_version = tag.versions.get("lineage").copied().unwrap_or(1);
                Ok(Snapshot { versions: tag.versions, lake_version })
            }
            AsOf::LakeVersion(v) => {
                let latest = self.table("lineage")?.version().await?;
                if *v == 0 || *v > latest {
                    return Err(LakeError::UnknownVersion { version: *v, latest });
                }
                let lineage = self.read_lineage(Some(*v)).await?;
                let mut versions: BTreeMap<String, u64> =
                    TABLE_NAMES.iter().map(|t| (t.to_string(), 1)).collect();
                for l in lineage {
                    let e = versions.entry(l.table_name).or_insert(1);
                    *e = (*e).max(l.table_version as u64);
                }
                versions.insert("lineage".into(), *v);
                Ok(Snapshot { versions, lake_version: *v })
            }
        }
    }

    /// Lineage rows at a lineage version (latest when `None`) in commit order: the lineage
    /// table is append-only and never compacted, so its scan order is its commit order, and
    /// row `i` (from 0) was committed as lake version `i + 2` (version 1 is the empty table).
    pub async fn read_lineage(&self, version: Option<u64>) -> Result<Vec<LineageRow>> {
        lineage_rows(&*self.dataset("lineage", version).await?).await
    }

    /// Scans `table` at `version` (latest when `None`) with a filter, projection and limit.
    pub async fn scan(
        &self,
        table: &str,
        version: Option<u64>,
        scan: &Scan,
    ) -> Result<Vec<RecordBatch>> {
        let ds = self.dataset(table, version).await?;
        let mut scanner = ds.scan();
        if let Some(cols) = &scan.columns {
            let known: BTreeSet<String> =
                ds.schema().fields.iter().map(|f| f.name.clone()).collect();
            if let Some(bad) = cols.iter().find(|c| !known.contains(*c)) {
                return Err(LakeError::BadFilter {
                    table: table.into(),
                    filter: bad.clone(),
                    reason: format!("no column `{bad}`"),
                });
            }
            scanner.project(cols)?;
        }
        if let Some(f) = &scan.filter {
            scanner.filter(f).map_err(|e| LakeError::BadFilter {
                table: table.into(),
                filter: f.clone(),
                reason: first_line(&e.to_string()),
            })?;
        }
        if scan.limit.is_some() {
            scanner.limit(scan.limit, None)?;
        }
        let stream = scanner.try_into_stream().await.map_err(|e| {
            if let Some(f) = &scan.filter {
                LakeError::BadFilter {
                    table: table.into(),
                    filter: f.clone(),
                    reason: first_line(&e.to_string()),
                }
            } else {
                e.into()
            }
        })?;
        Ok(stream.try_collect().await?)
    }

    /// Builds (or rebuilds) an IVF-Flat cosine index on the vector column `column` of
    /// `table`, with about sqrt(rows) partitions; recorded in lineage like a data commit.
    pub async fn create_vector_index(
        &self,
        table: &str,
        column: &str,
        ctx: &WriteContext,
    ) -> Result<Commit> {
        self.refuse_read_only(&format!("a vector index on `{table}`"))?;
        let tbl = self.table(table)?;
        let rows = tbl.count_rows(None).await? as u64;
        let partitions = ((rows as f64).sqrt() as u32).clamp(1, 256);
        let builder = lancedb::index::vector::IvfFlatIndexBuilder::default()
            .distance_type(lancedb::DistanceType::Cosine)
            .num_partitions(partitions);
        tbl.create_index(&[column], lancedb::index::Index::IvfFlat(builder))
            .replace(true)
            .execute()
            .await?;
        let version = tbl.version().await?;
        let write_id = self.next_write_id(ctx);
        info!(table, column, partitions, rows, "vector index built");
        self.record_commit(table, version, 0, write_id, ctx).await
    }

    /// Rows covered and not covered by the ANN index on `column`, or `None` without one.
    pub async fn vector_index_stats(
        &self,
        table: &str,
        column: &str,
    ) -> Result<Option<(u64, u64)>> {
        let tbl = self.table(table)?;
        for idx in tbl.list_indices().await? {
            if idx.columns.iter().any(|c| c == column)
                && let Some(st) = tbl.index_stats(&idx.name).await?
            {
                return Ok(Some((st.num_indexed_rows as u64, st.num_unindexed_rows as u64)));
            }
        }
        Ok(None)
    }

    /// The `k` rows of `table` nearest to `query` by cosine distance in the vector column
    /// `column`, at `version` (latest when `None`), nearest first, each with a `_distance`
    /// column (1 - cosine). Exact unless `use_index` and the column has an ANN index.
    /// `filter` (SQL) restricts the candidates before the search.
    pub async fn nearest(
        &self,
        table: &str,
        column: &str,
        query: &[f32],
        k: usize,
        version: Option<u64>,
        use_index: bool,
        filter: Option<&str>,
    ) -> Result<Vec<RecordBatch>> {
        self.nearest_columns(table, column, query, k, version, use_index, filter, None).await
    }

    /// [`Lake::nearest`] returning only `columns` (and `_distance`): a lookup that does not
    /// read the images of its candidates.
    pub async fn nearest_columns(
        &self,
        table: &str,
        column: &str,
        query: &[f32],
        k: usize,
        version: Option<u64>,
        use_index: bool,
        filter: Option<&str>,
        columns: Option<&[&str]>,
    ) -> Result<Vec<RecordBatch>> {
        let ds = self.dataset(table, version).await?;
        if ds.count_rows(None).await? == 0 {
            return Ok(Vec::new());
        }
        let q = arrow_array::Float32Array::from(query.to_vec());
        let bad = |what: String, e: lance::Error| LakeError::BadFilter {
            table: table.into(),
            filter: what,
            reason: first_line(&e.to_string()),
        };
        let mut scanner = ds.scan();
        if let Some(f) = filter {
            scanner.prefilter(true).filter(f).map_err(|e| bad(f.into(), e))?;
        }
        if let Some(cols) = columns {
            // `_distance` named explicitly: lance includes it anyway for now and warns.
            let mut cols: Vec<&str> = cols.to_vec();
            if !cols.contains(&"_distance") {
                cols.push("_distance");
            }
            scanner.project(&cols).map_err(|e| bad(format!("columns {cols:?}"), e))?;
        }
        scanner
            .nearest(column, &q, k)
            .map_err(|e| bad(format!("nearest({column})"), e))?
            .distance_metric(lancedb::DistanceType::Cosine.into())
            .use_index(use_index);
        if use_index {
            // Probe enough partitions that the indexed answer is the exact one almost always
            // (a memory has thousands of entries, not billions).
            scanner.nprobes(32);
        }
        let batches: Vec<RecordBatch> = scanner.try_into_stream().await?.try_collect().await?;
        Ok(batches)
    }

    /// Reads typed rows of `R`'s table.
    pub async fn read<R: LakeRow>(&self, version: Option<u64>, scan: &Scan) -> Result<Vec<R>> {
        let batches = self.scan(R::TABLE, version, scan).await?;
        let mut out = Vec::new();
        for b in &batches {
            out.extend(R::from_batch(b)?);
        }
        Ok(out)
    }

    /// Row count of a table at a version.
    pub async fn count_rows(&self, table: &str, version: Option<u64>) -> Result<u64> {
        let ds = self.dataset(table, version).await?;
        Ok(ds.count_rows(None).await? as u64)
    }

    /// Rows of `table` (at `version`, else the latest) that match the SQL `filter`.
    pub async fn count_rows_where(
        &self,
        table: &str,
        version: Option<u64>,
        filter: &str,
    ) -> Result<u64> {
        let ds = self.dataset(table, version).await?;
        Ok(ds.count_rows(Some(filter.to_string())).await? as u64)
    }

    /// Every version of a table, oldest first.
    pub async fn versions(&self, table: &str) -> Result<Vec<TableVersion>> {
        let mut out: Vec<TableVersion> = self
            .table(table)?
            .list_versions()
            .await?
            .into_iter()
            .map(|v| TableVersion {
                version: v.version,
                timestamp_micros: v.timestamp.timestamp_micros(),
            })
            .collect();
        out.sort_by_key(|v| v.version);
        Ok(out)
    }

    /// Tags the current version of every table as `name` (letters, digits, '.', '-', '_':
    /// [`tag_name`] makes one from any text).
    pub async fn tag(&self, name: &str) -> Result<LakeTag> {
        self.refuse_read_only(&format!("tag `{name}`"))?;
        if name.is_empty() || tag_name(name) != name {
            return Err(LakeError::BadTagName(name.to_string()));
        }
        if self.tags().await?.iter().any(|t| t.name == name) {
            return Err(LakeError::TagExists(name.to_string()));
        }
        let snap = self.snapshot().await?;
        for (table, version) in &snap.versions {
            let ds = self.dataset(table, None).await?;
            ds.tags().create(name, *version).await?;
        }
        info!(tag = name, "tagged every table");
        Ok(LakeTag { name: name.to_string(), versions: snap.versions })
    }

    /// Lake tags: names present on every table, sorted by name.
    pub async fn tags(&self) -> Result<Vec<LakeTag>> {
        let mut by_name: BTreeMap<String, BTreeMap<String, u64>> = BTreeMap::new();
        for table in TABLE_NAMES {
            let ds = self.dataset(table, None).await?;
            for (name, contents) in ds.tags().list().await? {
                by_name.entry(name).or_default().insert(table.to_string(), contents.version);
            }
        }
        Ok(by_name
            .into_iter()
            .filter(|(_, v)| v.len() == TABLE_NAMES.len())
            .map(|(name, versions)| LakeTag { name, versions })
            .collect())
    }

    /// Compacts small fragments of every data table (each append is a fragment). Old versions
    /// stay readable and tagged versions are never removed. Each compaction is recorded in
    /// lineage (job `compact`, zero rows). The lineage table itself is never compacted: it is
    /// the lake's commit log, one fragment per commit in commit order, which is what maps a
    /// lake version to its commit.
    pub async fn compact(&self) -> Result<Vec<Commit>> {
        let mut commits = Vec::new();
        for name in self.tables.keys() {
            if name == "lineage" {
                continue;
            }
            if let Some(c) = self.compact_table(name, &WriteContext::new("compact", "lake")).await?
            {
                commits.push(c);
            }
        }
        Ok(commits)
    }

    /// Compacts one table's fragments (recorded in lineage under `ctx`'s job and writer);
    /// `None` when there was nothing to merge. The lineage table is never compacted (its
    /// scan order is the commit order).
    pub async fn compact_table(&self, name: &str, ctx: &WriteContext) -> Result<Option<Commit>> {
        self.refuse_read_only(&format!("compacting `{name}`"))?;
        if name == "lineage" {
            return Ok(None);
        }
        let tbl = self.table(name)?;
        let before = tbl.version().await?;
        tbl.optimize(lancedb::table::OptimizeAction::Compact {
            options: Default::default(),
            remap_options: None,
        })
        .await?;
        let after = tbl.version().await?;
        if after == before {
            return Ok(None);
        }
        let write_id = self.next_write_id(ctx);
        let lake_version = self
            .write_lineage(LineageRow {
                write_id: write_id.clone(),
                job: ctx.job.clone(),
                writer: ctx.writer.clone(),
                table_name: name.to_string(),
                table_version: after as i64,
                rows: 0,
                reads: vec![format!("{name}@{before}")],
                params_json: ctx.params_json.clone(),
                committed_at: now_micros(),
            })
            .await?;
        debug!(table = name, before, after, "compacted");
        Ok(Some(Commit {
            table: name.to_string(),
            table_version: after,
            rows: 0,
            write_id,
            lake_version,
        }))
    }
}

async fn existing_embedding_dim(
    db: &lancedb::Connection,
    existing: &BTreeSet<String>,
) -> Result<Option<i32>> {
    if !existing.contains("memory") {
        return Ok(None);
    }
    let schema = db.open_table("memory").execute().await?.schema().await?;
    Ok(schema.field_with_name("embedding").ok().and_then(|f| {
        if let DataType::FixedSizeList(_, n) = f.data_type() { Some(*n) } else { None }
    }))
}

/// Checks a batch against a table's logical schema: same column names in the same order,
/// same types, and no nulls where the table allows none.
fn check_schema(table: &str, expected: &Schema, found: &Schema) -> Result<()> {
    let mismatch = |reason: String| LakeError::SchemaMismatch { table: table.to_string(), reason };
    let exp: Vec<&str> = expected.fields().iter().map(|f| f.name().as_str()).collect();
    let got: Vec<&str> = found.fields().iter().map(|f| f.name().as_str()).collect();
    if let Some(missing) = exp.iter().find(|c| !got.contains(c)) {
        return Err(mismatch(format!("missing column `{missing}`")));
    }
    if let Some(extra) = got.iter().find(|c| !exp.contains(c)) {
        return Err(mismatch(format!("unexpected column `{extra}`")));
    }
    if exp != got {
        return Err(mismatch(format!("columns out of order: expected {exp:?}, found {got:?}")));
    }
    for (e, f) in expected.fields().iter().zip(found.fields()) {
        if !types_agree(e.data_type(), f.data_type()) {
            return Err(mismatch(format!(
                "column `{}` has type {}, expected {}",
                e.name(),
                f.data_type(),
                e.data_type()
            )));
        }
        if !e.is_nullable() && f.is_nullable() {
            // A nullable input column is fine as long as it holds no nulls; checked by the
            // caller's data, so only the declared type is compared here.
            continue;
        }
    }
    Ok(())
}

/// Types agree ignoring list item field names and nullability (writers differ on those).
fn types_agree(a: &DataType, b: &DataType) -> bool {
    match (a, b) {
        (DataType::FixedSizeList(fa, na), DataType::FixedSizeList(fb, nb)) => {
            na == nb && types_agree(fa.data_type(), fb.data_type())
        }
        (DataType::List(fa), DataType::List(fb)) => types_agree(fa.data_type(), fb.data_type()),
        _ => a == b,
    }
}

/// Rebuilds `batch` on the stored schema with every row's `_write_id` set.
fn stamp_write_id(batch: &RecordBatch, logical: &Schema, write_id: &str) -> Result<RecordBatch> {
    let stored = stored_schema(logical);
    let mut cols: Vec<ArrayRef> = Vec::with_capacity(stored.fields().len());
    for (i, field) in logical.fields().iter().enumerate() {
        let col = batch.column(i);
        if !field.is_nullable() && col.null_count() > 0 {
            return Err(LakeError::SchemaMismatch {
                table: alldaynav_schemas::schema_version_of(logical)
                    .map(|(t, _)| t)
                    .unwrap_or_default(),
                reason: format!("column `{}` holds nulls but is not nullable", field.name()),
            });
        }
        // Cast to the exact stored type (list item field names may differ).
        cols.push(if col.data_type() == field.data_type() {
            col.clone()
        } else {
            arrow::compute::cast(col, field.data_type())?
        });
    }
    cols.push(Arc::new(StringArray::from(vec![write_id; batch.num_rows()])));
    Ok(RecordBatch::try_new(stored, cols)?)
}

/// Every row of a lineage dataset, in scan order (its commit order: see
/// [`Lake::read_lineage`]).
pub(crate) async fn lineage_rows(ds: &Dataset) -> Result<Vec<LineageRow>> {
    let mut scanner = ds.scan();
    scanner.scan_in_order(true);
    let batches: Vec<RecordBatch> = scanner.try_into_stream().await?.try_collect().await?;
    let mut rows = Vec::new();
    for b in &batches {
        rows.extend(LineageRow::from_batch(b)?);
    }
    Ok(rows)
}

fn first_line(s: &str) -> String {
    s.lines().next().unwrap_or(s).to_string()
}

/// Wall-clock time now, for commit metadata only (never for data that must be reproducible).
pub fn now_micros() -> TimestampMicros {
    TimestampMicros(chrono::Utc::now().timestamp_micros())
}
