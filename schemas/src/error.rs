//! The one error type of this crate.

use arrow_schema::ArrowError;

/// What can go wrong turning rows into batches and back.
#[derive(Debug, thiserror::Error)]
pub enum SchemaError {
    #[error("column `{column}` has type {found}, expected {expected}")]
    ColumnType { column: String, expected: String, found: String },
    #[error("column `{column}` is missing from the batch (table `{table}`)")]
    MissingColumn { table: String, column: String },
    #[error("column `{column}` row {row} is null but the column is not nullable")]
    UnexpectedNull { column: String, row: usize },
    #[error("column `{column}` row {row} has {found} values, expected {expected}")]
    VectorWidth { column: String, row: usize, expected: usize, found: usize },
    #[error("unknown lake table `{0}` (known: {known})", known = crate::TABLE_NAMES.join(", "))]
    UnknownTable(String),
    #[error("`{table}.{column}` holds `{found}`, which is not one of: {known}")]
    UnknownValue { table: String, column: String, found: String, known: String },
    #[error(transparent)]
    Arrow(#[from] ArrowError),
}

impl From<SchemaError> for ArrowError {
    fn from(e: SchemaError) -> Self {
        match e {
            SchemaError::Arrow(e) => e,
            other => ArrowError::SchemaError(other.to_string()),
        }
    }
}
