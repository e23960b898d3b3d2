//! The one error type of the lake crate, with conversions to and from the stack's errors.

use arrow_schema::ArrowError;
use datafusion::error::DataFusionError;

/// Everything the lake API can fail with. Messages name the thing and, where there is one,
/// the fix.
#[derive(Debug, thiserror::Error)]
pub enum LakeError {
    #[error(
        "`{uri}` is not an AllDayNav lake (no lake tables found); create one with `alldaynav lake init --lake {uri}`"
    )]
    NotALake { uri: String },
    #[error(
        "lake `{uri}` is missing tables {missing:?}; run `alldaynav lake init --lake {uri}` to add them"
    )]
    MissingTables { uri: String, missing: Vec<String> },
    #[error("unknown table `{0}` (known: {known})", known = alldaynav_schemas::TABLE_NAMES.join(", "))]
    UnknownTable(String),
    #[error(
        "the lake at {uri} was opened read-only (as `alldaynav sql` and `query` open it), so {action} was refused; nothing was written. Write through a command that opens it for writing"
    )]
    ReadOnly { uri: String, action: String },
    #[error("append to `{table}` rejected: {reason}; nothing was written")]
    SchemaMismatch { table: String, reason: String },
    #[error("unknown tag `{0}`; list tags with `alldaynav lake versions`")]
    UnknownTag(String),
    #[error("tag `{0}` already exists; pick another name or delete it first")]
    TagExists(String),
    #[error(
        "tag name `{0}` is not allowed: use letters, digits, '.', '-' and '_' (e.g. `{fixed}`)",
        fixed = crate::tag_name(.0)
    )]
    BadTagName(String),
    #[error(
        "unknown lake version {version} (latest is {latest}); list versions with `alldaynav lake versions`"
    )]
    UnknownVersion { version: u64, latest: u64 },
    #[error("table `{table}` has no version {version}")]
    UnknownTableVersion { table: String, version: u64 },
    #[error("bad filter `{filter}` on `{table}`: {reason}")]
    BadFilter { table: String, filter: String, reason: String },
    #[error("invalid lake URI `{uri}`: {reason}")]
    BadUri { uri: String, reason: String },
    #[error(
        "table `{table}` of lake `{uri}` is damaged ({reason}); see what is wrong with `alldaynav --lake {uri} lake check` and restore its last good version with `lake repair`"
    )]
    DamagedTable { uri: String, table: String, reason: String },
    #[error(
        "lake version {lake_version} needs `{table}` version {table_version}, which was lost to damage and replaced by `lake repair` at lake version {repaired_at}; use a lake version after {repaired_at}, or one from before the loss"
    )]
    LostVersion { lake_version: u64, table: String, table_version: u64, repaired_at: u64 },
    #[error("cannot reach lake `{uri}`: {reason}")]
    Unreachable { uri: String, reason: String },
    #[error("cannot repair table `{table}`: {reason}")]
    Unrepairable { table: String, reason: String },
    #[error(
        "run `{run}` is being written by another process ({holder}), so this {role} may not write it; wait for that one to end or stop it (lease file `{path}`)"
    )]
    RunLeased { run: String, role: String, holder: String, path: String },
    #[error("I/O error at `{path}`: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Schema(#[from] alldaynav_schemas::SchemaError),
    #[error(
        "table `{table}` is damaged: its data file `{file}` is missing; see what is wrong with `alldaynav lake check` and restore its last good version with `lake repair`"
    )]
    MissingDataFile { table: String, file: String },
    #[error("lancedb: {0}")]
    LanceDb(lancedb::Error),
    #[error("lance: {0}")]
    Lance(lance::Error),
    #[error("arrow: {0}")]
    Arrow(#[from] ArrowError),
    #[error("parquet: {0}")]
    Parquet(#[from] parquet::errors::ParquetError),
    #[error("datafusion: {0}")]
    DataFusion(#[from] DataFusionError),
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
}

impl LakeError {
    /// Recognises Lance's "Not found: <lake>/<table>.lance/data/<file>" (a data file that a
    /// manifest names is gone), in any error's text, as [`LakeError::MissingDataFile`].
    pub fn missing_data_file(text: &str) -> Option<LakeError> {
        let rest = &text[text.find("Not found: ")? + "Not found: ".len()..];
        let path = rest.split([',', ' ', '\n']).next()?;
        let (table_dir, file) = path.rsplit_once(".lance/data/")?;
        let table = table_dir.rsplit('/').next()?;
        Some(LakeError::MissingDataFile { table: table.to_string(), file: format!("data/{file}") })
    }
}

/// What went wrong reaching an object store, in one line, from the debug dump Lance gives
/// (the AWS SDK's error chain with source locations).
pub(crate) fn object_store_reason(text: &str) -> String {
    let has = |s: &str| text.contains(s);
    if has("Failed to get AWS credentials")
        || has("InvalidAccessKeyId")
        || has("SignatureDoesNotMatch")
    {
        "no valid AWS credentials (set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, or AWS_PROFILE)"
            .into()
    } else if has("NoSuchBucket") {
        "the bucket does not exist (create it, or check the URI)".into()
    } else if has("ConnectionRefused") || has("tcp connect error") {
        "the endpoint refused the connection (check AWS_ENDPOINT_URL, and that the server runs)"
            .into()
    } else if has("dns error") || has("failed to lookup address") {
        "the endpoint's host name does not resolve (check AWS_ENDPOINT_URL)".into()
    } else if has("AccessDenied") || has("Forbidden") {
        "access denied (check the credentials' permissions on the bucket)".into()
    } else {
        // The first clause, before Lance's `Debug` of its sources.
        let line = text.lines().next().unwrap_or(text);
        let cut = line.find(" {").or_else(|| line.find(" (")).unwrap_or(line.len());
        line[..cut.min(240)].to_string()
    }
}

impl From<lance::Error> for LakeError {
    fn from(e: lance::Error) -> Self {
        Self::missing_data_file(&e.to_string()).unwrap_or(LakeError::Lance(e))
    }
}

impl From<lancedb::Error> for LakeError {
    fn from(e: lancedb::Error) -> Self {
        Self::missing_data_file(&e.to_string()).unwrap_or(LakeError::LanceDb(e))
    }
}

impl From<LakeError> for DataFusionError {
    fn from(e: LakeError) -> Self {
        match e {
            LakeError::DataFusion(e) => e,
            other => DataFusionError::External(Box::new(other)),
        }
    }
}

impl From<LakeError> for ArrowError {
    fn from(e: LakeError) -> Self {
        match e {
            LakeError::Arrow(e) => e,
            other => ArrowError::ExternalError(Box::new(other)),
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = LakeError> = std::result::Result<T, E>;
