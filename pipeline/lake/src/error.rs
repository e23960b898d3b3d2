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
    #[error("I/O error at `{path}`: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Schema(#[from] alldaynav_schemas::SchemaError),
    #[error("lancedb: {0}")]
    LanceDb(#[from] lancedb::Error),
    #[error("lance: {0}")]
    Lance(#[from] lance::Error),
    #[error("arrow: {0}")]
    Arrow(#[from] ArrowError),
    #[error("parquet: {0}")]
    Parquet(#[from] parquet::errors::ParquetError),
    #[error("datafusion: {0}")]
    DataFusion(#[from] DataFusionError),
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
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
