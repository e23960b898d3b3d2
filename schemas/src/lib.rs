//! Arrow schemas of every experience-lake table, with typed rows.
//!
//! Each table is declared once with [`lake_table!`]: the declaration gives the row struct, the
//! Arrow schema (with `schema_version` and per-column docs in its metadata) and the conversions
//! to and from `RecordBatch`. The snapshot test in `tests` renders every schema to
//! `schemas/snapshots/`, so a schema change shows up as a reviewed diff.

mod column;
mod error;
pub mod tables;

use std::collections::HashMap;
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_schema::{DataType, Field, Schema, SchemaRef};

pub use column::{
    ACTION_LEN, Column, DEFAULT_EMBEDDING_DIM, Embedding, SchemaOptions, TimestampMicros, Waypoints,
};
pub use error::SchemaError;
pub use tables::*;

/// Suffix of the schema metadata key holding a table's schema version: the key is
/// `<table>.schema_version`. Keys are namespaced by table because DataFusion merges the
/// metadata of both sides of a join; a shared key with different values would make a join's
/// schema depend on which side the optimiser puts first.
pub const SCHEMA_VERSION_KEY: &str = "schema_version";
/// Field metadata key holding a column's documentation.
pub const DOC_KEY: &str = "doc";
/// The column the lake adds to every stored row: the lineage `write_id` of the commit that
/// wrote it, so any row can be traced to its job and the table versions that job read.
pub const WRITE_ID_COLUMN: &str = "_write_id";

/// A row of one lake table.
pub trait LakeRow: Sized {
    /// Table name in the lake.
    const TABLE: &'static str;
    /// Bumped whenever the table's columns change.
    const SCHEMA_VERSION: u32;
    /// The logical schema: what a writer hands the lake (no `_write_id`).
    fn schema(opts: &SchemaOptions) -> SchemaRef;
    /// Rows to one batch with [`Self::schema`].
    fn to_batch(rows: &[Self], opts: &SchemaOptions) -> Result<RecordBatch, SchemaError>;
    /// A batch back to rows. Columns are found by name, so extra columns (such as
    /// `_write_id`) and any column order are accepted.
    fn from_batch(batch: &RecordBatch) -> Result<Vec<Self>, SchemaError>;
}

/// Declares a lake table: row struct, schema and batch conversions.
#[macro_export]
macro_rules! lake_table {
    (
        $(#[doc = $doc:literal])*
        $name:ident, table = $table:literal, version = $version:literal,
        {
            $(
                $(#[doc = $fdoc:literal])*
                $field:ident : $ty:ty
            ),* $(,)?
        }
    ) => {
        $(#[doc = $doc])*
        #[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
        pub struct $name {
            $(
                $(#[doc = $fdoc])*
                pub $field: $ty,
            )*
        }

        impl $crate::LakeRow for $name {
            const TABLE: &'static str = $table;
            const SCHEMA_VERSION: u32 = $version;

            fn schema(opts: &$crate::SchemaOptions) -> arrow_schema::SchemaRef {
                let fields = vec![
                    $(
                        $crate::documented_field(
                            stringify!($field),
                            <$ty as $crate::Column>::data_type(opts),
                            <$ty as $crate::Column>::NULLABLE,
                            concat!($($fdoc),*).trim(),
                        ),
                    )*
                ];
                $crate::table_schema($table, $version, concat!($($doc),*).trim(), fields)
            }

            fn to_batch(
                rows: &[Self],
                opts: &$crate::SchemaOptions,
            ) -> Result<arrow_array::RecordBatch, $crate::SchemaError> {
                let columns: Vec<arrow_array::ArrayRef> = vec![
                    $(
                        <$ty as $crate::Column>::to_array(
                            rows.iter().map(|r| &r.$field),
                            opts,
                            stringify!($field),
                        )?,
                    )*
                ];
                Ok(arrow_array::RecordBatch::try_new(Self::schema(opts), columns)?)
            }

            fn from_batch(
                batch: &arrow_array::RecordBatch,
            ) -> Result<Vec<Self>, $crate::SchemaError> {
                $(
                    let $field = <$ty as $crate::Column>::from_array(
                        batch.column_by_name(stringify!($field)).ok_or_else(|| {
                            $crate::SchemaError::MissingColumn {
                                table: $table.to_string(),
                                column: stringify!($field).to_string(),
                            }
                        })?.as_ref(),
                        stringify!($field),
                    )?;
                    let mut $field = $field.into_iter();
                )*
                let mut out = Vec::with_capacity(batch.num_rows());
                for _ in 0..batch.num_rows() {
                    out.push(Self {
                        $(
                            $field: $field.next().ok_or_else(|| {
                                $crate::SchemaError::MissingColumn {
                                    table: $table.to_string(),
                                    column: stringify!($field).to_string(),
                                }
                            })?,
                        )*
                    });
                }
                Ok(out)
            }
        }
    };
}

#[doc(hidden)]
pub fn documented_field(name: &str, dt: DataType, nullable: bool, doc: &str) -> Field {
    let f = Field::new(name, dt, nullable);
    if doc.is_empty() {
        f
    } else {
        f.with_metadata(HashMap::from([(DOC_KEY.to_string(), doc.to_string())]))
    }
}

#[doc(hidden)]
pub fn table_schema(table: &str, version: u32, doc: &str, fields: Vec<Field>) -> SchemaRef {
    let mut md = HashMap::from([(format!("{table}.{SCHEMA_VERSION_KEY}"), version.to_string())]);
    if !doc.is_empty() {
        md.insert(format!("{table}.{DOC_KEY}"), doc.to_string());
    }
    Arc::new(Schema::new_with_metadata(fields, md))
}

/// The schema a table is stored with: its logical schema plus [`WRITE_ID_COLUMN`].
pub fn stored_schema(logical: &Schema) -> SchemaRef {
    let mut fields: Vec<Field> = logical.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields.push(documented_field(
        WRITE_ID_COLUMN,
        DataType::Utf8,
        false,
        "lineage.write_id of the commit that wrote this row",
    ));
    Arc::new(Schema::new_with_metadata(fields, logical.metadata().clone()))
}

/// The table name and schema version recorded in a schema's metadata, if any.
pub fn schema_version_of(schema: &Schema) -> Option<(String, u32)> {
    let suffix = format!(".{SCHEMA_VERSION_KEY}");
    let mut found: Vec<_> = schema
        .metadata()
        .iter()
        .filter_map(|(k, v)| Some((k.strip_suffix(&suffix)?.to_string(), v.parse().ok()?)))
        .collect();
    found.sort();
    found.into_iter().next()
}

/// The logical schema of the table called `name`.
pub fn schema_for(name: &str, opts: &SchemaOptions) -> Result<SchemaRef, SchemaError> {
    macro_rules! pick {
        ($($row:ty),*) => {
            $(if name == <$row as LakeRow>::TABLE { return Ok(<$row as LakeRow>::schema(opts)); })*
        };
    }
    pick!(
        RunRow,
        ObservationRow,
        TransitionRow,
        KeyframeRow,
        MemoryRow,
        MemoryEventRow,
        InstructionRow,
        EpisodeRow,
        CheckpointRow,
        EvaluationRow,
        GalleryRow,
        FeatureRow,
        HindsightRow,
        LineageRow
    );
    Err(SchemaError::UnknownTable(name.to_string()))
}

/// Every table of a lake, in creation order. `lineage` is last: it records the others.
pub const TABLE_NAMES: &[&str] = &[
    "runs",
    "observations",
    "transitions",
    "keyframes",
    "memory",
    "memory_events",
    "instructions",
    "episodes",
    "checkpoints",
    "evaluations",
    "gallery",
    "features",
    "hindsight",
    "lineage",
];

/// Tables added after the first lakes were made: opening a lake without one creates it
/// empty (an upgrade that loses nothing), where a lake missing any other table is an error.
pub const ADDED_TABLES: &[&str] = &["features", "hindsight"];

/// Renders a schema as stable text: one line per column with type, nullability and doc,
/// then the metadata sorted by key. Used by the snapshot tests and `lake info`.
pub fn render_schema(schema: &Schema) -> String {
    let mut out = String::new();
    let mut md: Vec<_> = schema.metadata().iter().collect();
    md.sort();
    for (k, v) in md {
        out.push_str(&format!("# {k}: {v}\n"));
    }
    for f in schema.fields() {
        let doc = f.metadata().get(DOC_KEY).map(String::as_str).unwrap_or("");
        out.push_str(&format!(
            "{:<20} {:<44} {:<8} {}\n",
            f.name(),
            f.data_type().to_string(),
            if f.is_nullable() { "null" } else { "not null" },
            doc
        ));
    }
    out
}

#[cfg(test)]
mod tests;
