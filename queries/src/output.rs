//! Query output: an aligned table, CSV, JSON (one object per line) or Parquet.

use std::io::Write;
use std::sync::Arc;

use arrow::util::display::{ArrayFormatter, FormatOptions};
use arrow_array::cast::AsArray;
use arrow_array::{Array, ArrayRef, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema, SchemaRef};

use crate::{QueryError, QueryResult};

/// How `alldaynav sql` prints results.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OutputFormat {
    #[default]
    Table,
    Csv,
    Json,
    Parquet,
}

impl std::str::FromStr for OutputFormat {
    type Err = QueryError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "table" => Ok(Self::Table),
            "csv" => Ok(Self::Csv),
            "json" => Ok(Self::Json),
            "parquet" => Ok(Self::Parquet),
            other => Err(QueryError::Output(format!(
                "unknown format `{other}` (use table, csv, json or parquet)"
            ))),
        }
    }
}

/// Longest vector shown in full in table and CSV output.
const SHOWN_VECTOR_LEN: usize = 8;

/// Replaces binary columns by `<N bytes>` and long vectors by their head and length, so that
/// images and embeddings do not flood a terminal. JSON and Parquet keep full values.
fn summarise(batch: &RecordBatch) -> Result<RecordBatch, QueryError> {
    let opts = FormatOptions::default();
    let mut fields = Vec::new();
    let mut cols: Vec<ArrayRef> = Vec::new();
    for (f, col) in batch.schema().fields().iter().zip(batch.columns()) {
        let text: Option<Vec<Option<String>>> = match col.data_type() {
            DataType::Binary | DataType::LargeBinary => Some(
                (0..col.len())
                    .map(|i| {
                        (!col.is_null(i)).then(|| {
                            let n = match col.data_type() {
                                DataType::Binary => col.as_binary::<i32>().value(i).len(),
                                _ => col.as_binary::<i64>().value(i).len(),
                            };
                            format!("<{n} bytes>")
                        })
                    })
                    .collect(),
            ),
            DataType::FixedSizeList(_, _) | DataType::List(_) => {
                let fmt = ArrayFormatter::try_new(col.as_ref(), &opts)
                    .map_err(|e| QueryError::Output(e.to_string()))?;
                Some(
                    (0..col.len())
                        .map(|i| {
                            if col.is_null(i) {
                                return None;
                            }
                            let len = match col.data_type() {
                                DataType::FixedSizeList(_, n) => *n as usize,
                                _ => col.as_list::<i32>().value(i).len(),
                            };
                            if len <= SHOWN_VECTOR_LEN {
                                Some(fmt.value(i).to_string())
                            } else {
                                let full = fmt.value(i).to_string();
                                let head: Vec<&str> =
                                    full.trim_matches(['[', ']']).split(", ").take(3).collect();
                                Some(format!("[{}, ... ({len})]", head.join(", ")))
                            }
                        })
                        .collect(),
                )
            }
            _ => None,
        };
        match text {
            Some(t) => {
                fields.push(Field::new(f.name(), DataType::Utf8, true));
                cols.push(Arc::new(StringArray::from(t)));
            }
            None => {
                fields.push(f.as_ref().clone());
                cols.push(col.clone());
            }
        }
    }
    RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
        .map_err(|e| QueryError::Output(e.to_string()))
}

/// Formats results as text (table, CSV or JSON lines).
pub fn format_batches(result: &QueryResult, format: OutputFormat) -> Result<String, QueryError> {
    let err = |e: arrow_schema::ArrowError| QueryError::Output(e.to_string());
    match format {
        OutputFormat::Table => {
            let batches = result.batches.iter().map(summarise).collect::<Result<Vec<_>, _>>()?;
            if batches.is_empty() {
                let empty = RecordBatch::new_empty(result.schema.clone());
                return Ok(arrow::util::pretty::pretty_format_batches(&[summarise(&empty)?])
                    .map_err(err)?
                    .to_string());
            }
            Ok(arrow::util::pretty::pretty_format_batches(&batches).map_err(err)?.to_string())
        }
        OutputFormat::Csv => {
            let mut buf = Vec::new();
            {
                let mut w = arrow::csv::WriterBuilder::new().with_header(true).build(&mut buf);
                if result.batches.is_empty() {
                    w.write(&summarise(&RecordBatch::new_empty(result.schema.clone()))?)
                        .map_err(err)?;
                }
                for b in &result.batches {
                    w.write(&summarise(b)?).map_err(err)?;
                }
            }
            String::from_utf8(buf).map_err(|e| QueryError::Output(e.to_string()))
        }
        OutputFormat::Json => {
            let mut buf = Vec::new();
            {
                let mut w = arrow::json::LineDelimitedWriter::new(&mut buf);
                for b in &result.batches {
                    w.write(b).map_err(err)?;
                }
                w.finish().map_err(err)?;
            }
            String::from_utf8(buf).map_err(|e| QueryError::Output(e.to_string()))
        }
        OutputFormat::Parquet => {
            Err(QueryError::Output("parquet output needs a file: add --out FILE".into()))
        }
    }
}

/// Writes results to `out` in `format` (Parquet is written as a file).
pub fn write_batches(
    result: &QueryResult,
    format: OutputFormat,
    out: &mut dyn Write,
) -> Result<(), QueryError> {
    if format == OutputFormat::Parquet {
        let schema: SchemaRef = result.schema.clone();
        let mut buf = Vec::new();
        {
            let mut w = parquet::arrow::ArrowWriter::try_new(&mut buf, schema, None)
                .map_err(|e| QueryError::Output(e.to_string()))?;
            for b in &result.batches {
                w.write(b).map_err(|e| QueryError::Output(e.to_string()))?;
            }
            w.close().map_err(|e| QueryError::Output(e.to_string()))?;
        }
        return out.write_all(&buf).map_err(|e| QueryError::Output(e.to_string()));
    }
    let text = format_batches(result, format)?;
    out.write_all(text.as_bytes())
        .and_then(|_| if text.ends_with('\n') { Ok(()) } else { out.write_all(b"\n") })
        .map_err(|e| QueryError::Output(e.to_string()))
}
