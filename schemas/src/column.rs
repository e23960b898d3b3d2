//! Column types: how one Rust field maps to one Arrow column and back.
//!
//! Every typed row in [`crate::tables`] is a struct of fields whose types implement
//! [`Column`]; the `lake_table!` macro derives the table's schema and its `RecordBatch`
//! conversions from them, so a row type and its schema cannot drift apart.

use std::sync::Arc;

use arrow_array::builder::{
    BinaryBuilder, BooleanBuilder, FixedSizeListBuilder, Float32Builder, Float64Builder,
    Int32Builder, Int64Builder, ListBuilder, StringBuilder, TimestampMicrosecondBuilder,
};
use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int32Type, Int64Type, TimestampMicrosecondType,
};
use arrow_array::{Array, ArrayRef};
use arrow_schema::{DataType, Field, TimeUnit};
use serde::{Deserialize, Serialize};

use crate::error::SchemaError;

/// Options that shape a lake's schemas. Embedding width is a property of a lake (it is fixed by
/// the embedder the lake was created with), so vector columns read it from here.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SchemaOptions {
    /// Width of every image and text embedding column (`FixedSizeList<Float32, D>`).
    pub embedding_dim: i32,
}

impl Default for SchemaOptions {
    fn default() -> Self {
        Self { embedding_dim: DEFAULT_EMBEDDING_DIM }
    }
}

/// Embedding width of a lake created without an explicit one *(ours)*.
pub const DEFAULT_EMBEDDING_DIM: i32 = 256;

/// Number of floats in a policy action: 8 waypoints of (dx, dy, dtheta).
pub const ACTION_LEN: usize = 24;

/// A timestamp in microseconds since the Unix epoch, UTC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct TimestampMicros(pub i64);

/// A unit (or raw) embedding vector stored as `FixedSizeList<Float32, embedding_dim>`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Embedding(pub Vec<f32>);

/// A policy action: 8 egocentric waypoints of (dx, dy, dtheta), row-major, normalised to
/// [-1, 1]; stored as `FixedSizeList<Float32, 24>`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Waypoints(pub [f32; ACTION_LEN]);

impl Default for Waypoints {
    fn default() -> Self {
        Self([0.0; ACTION_LEN])
    }
}

/// A Rust value that is one Arrow column.
pub trait Column: Sized {
    /// The column's Arrow type under the lake's options.
    fn data_type(opts: &SchemaOptions) -> DataType;
    /// Whether the column may hold nulls.
    const NULLABLE: bool;
    /// Build a column from values.
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        opts: &SchemaOptions,
        name: &str,
    ) -> Result<ArrayRef, SchemaError>
    where
        Self: 'a;
    /// Read a column back.
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError>;
}

fn type_mismatch(name: &str, expected: &DataType, found: &DataType) -> SchemaError {
    SchemaError::ColumnType {
        column: name.to_string(),
        expected: expected.to_string(),
        found: found.to_string(),
    }
}

fn unexpected_null(name: &str, row: usize) -> SchemaError {
    SchemaError::UnexpectedNull { column: name.to_string(), row }
}

/// Implements [`Column`] for a primitive type and its `Option`.
macro_rules! primitive_column {
    ($rust:ty, $arrow:ty, $builder:ty, $dt:expr) => {
        impl Column for $rust {
            fn data_type(_: &SchemaOptions) -> DataType {
                $dt
            }
            const NULLABLE: bool = false;
            fn to_array<'a>(
                values: impl ExactSizeIterator<Item = &'a Self>,
                _: &SchemaOptions,
                _: &str,
            ) -> Result<ArrayRef, SchemaError> {
                let mut b = <$builder>::with_capacity(values.len());
                for v in values {
                    b.append_value(*v);
                }
                Ok(Arc::new(b.finish()))
            }
            fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
                let arr = array
                    .as_primitive_opt::<$arrow>()
                    .ok_or_else(|| type_mismatch(name, &$dt, array.data_type()))?;
                (0..arr.len())
                    .map(|i| {
                        if arr.is_null(i) {
                            Err(unexpected_null(name, i))
                        } else {
                            Ok(arr.value(i))
                        }
                    })
                    .collect()
            }
        }
        impl Column for Option<$rust> {
            fn data_type(_: &SchemaOptions) -> DataType {
                $dt
            }
            const NULLABLE: bool = true;
            fn to_array<'a>(
                values: impl ExactSizeIterator<Item = &'a Self>,
                _: &SchemaOptions,
                _: &str,
            ) -> Result<ArrayRef, SchemaError> {
                let mut b = <$builder>::with_capacity(values.len());
                for v in values {
                    b.append_option(*v);
                }
                Ok(Arc::new(b.finish()))
            }
            fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
                let arr = array
                    .as_primitive_opt::<$arrow>()
                    .ok_or_else(|| type_mismatch(name, &$dt, array.data_type()))?;
                Ok((0..arr.len()).map(|i| (!arr.is_null(i)).then(|| arr.value(i))).collect())
            }
        }
    };
}

primitive_column!(i64, Int64Type, Int64Builder, DataType::Int64);
primitive_column!(i32, Int32Type, Int32Builder, DataType::Int32);
primitive_column!(f32, Float32Type, Float32Builder, DataType::Float32);
primitive_column!(f64, Float64Type, Float64Builder, DataType::Float64);

fn ts_type() -> DataType {
    DataType::Timestamp(TimeUnit::Microsecond, Some("UTC".into()))
}

impl Column for TimestampMicros {
    fn data_type(_: &SchemaOptions) -> DataType {
        ts_type()
    }
    const NULLABLE: bool = false;
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        _: &SchemaOptions,
        _: &str,
    ) -> Result<ArrayRef, SchemaError> {
        let mut b = TimestampMicrosecondBuilder::with_capacity(values.len());
        for v in values {
            b.append_value(v.0);
        }
        Ok(Arc::new(b.finish().with_timezone("UTC")))
    }
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
        let arr = array
            .as_primitive_opt::<TimestampMicrosecondType>()
            .ok_or_else(|| type_mismatch(name, &ts_type(), array.data_type()))?;
        (0..arr.len())
            .map(|i| {
                if arr.is_null(i) {
                    Err(unexpected_null(name, i))
                } else {
                    Ok(TimestampMicros(arr.value(i)))
                }
            })
            .collect()
    }
}

impl Column for bool {
    fn data_type(_: &SchemaOptions) -> DataType {
        DataType::Boolean
    }
    const NULLABLE: bool = false;
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        _: &SchemaOptions,
        _: &str,
    ) -> Result<ArrayRef, SchemaError> {
        let mut b = BooleanBuilder::with_capacity(values.len());
        for v in values {
            b.append_value(*v);
        }
        Ok(Arc::new(b.finish()))
    }
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
        let arr = array
            .as_boolean_opt()
            .ok_or_else(|| type_mismatch(name, &DataType::Boolean, array.data_type()))?;
        (0..arr.len())
            .map(|i| if arr.is_null(i) { Err(unexpected_null(name, i)) } else { Ok(arr.value(i)) })
            .collect()
    }
}

/// Reads a `Utf8` or `LargeUtf8` column as optional strings.
fn read_strings(array: &dyn Array, name: &str) -> Result<Vec<Option<String>>, SchemaError> {
    if let Some(arr) = array.as_string_opt::<i32>() {
        Ok(arr.iter().map(|v| v.map(str::to_owned)).collect())
    } else if let Some(arr) = array.as_string_opt::<i64>() {
        Ok(arr.iter().map(|v| v.map(str::to_owned)).collect())
    } else {
        Err(type_mismatch(name, &DataType::Utf8, array.data_type()))
    }
}

impl Column for String {
    fn data_type(_: &SchemaOptions) -> DataType {
        DataType::Utf8
    }
    const NULLABLE: bool = false;
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        _: &SchemaOptions,
        _: &str,
    ) -> Result<ArrayRef, SchemaError> {
        let mut b = StringBuilder::with_capacity(values.len(), 16 * values.len());
        for v in values {
            b.append_value(v);
        }
        Ok(Arc::new(b.finish()))
    }
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
        read_strings(array, name)?
            .into_iter()
            .enumerate()
            .map(|(i, v)| v.ok_or_else(|| unexpected_null(name, i)))
            .collect()
    }
}

impl Column for Option<String> {
    fn data_type(_: &SchemaOptions) -> DataType {
        DataType::Utf8
    }
    const NULLABLE: bool = true;
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        _: &SchemaOptions,
        _: &str,
    ) -> Result<ArrayRef, SchemaError> {
        let mut b = StringBuilder::with_capacity(values.len(), 16 * values.len());
        for v in values {
            b.append_option(v.as_deref());
        }
        Ok(Arc::new(b.finish()))
    }
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
        read_strings(array, name)
    }
}

fn read_binary(array: &dyn Array, name: &str) -> Result<Vec<Option<Vec<u8>>>, SchemaError> {
    if let Some(arr) = array.as_binary_opt::<i32>() {
        Ok(arr.iter().map(|v| v.map(<[u8]>::to_vec)).collect())
    } else if let Some(arr) = array.as_binary_opt::<i64>() {
        Ok(arr.iter().map(|v| v.map(<[u8]>::to_vec)).collect())
    } else {
        Err(type_mismatch(name, &DataType::Binary, array.data_type()))
    }
}

impl Column for Vec<u8> {
    fn data_type(_: &SchemaOptions) -> DataType {
        DataType::Binary
    }
    const NULLABLE: bool = false;
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        _: &SchemaOptions,
        _: &str,
    ) -> Result<ArrayRef, SchemaError> {
        // Sized once: images are most of a batch's bytes, and a growing buffer copies them
        // again at every doubling.
        let values: Vec<&Vec<u8>> = values.collect();
        let bytes = values.iter().map(|v| v.len()).sum();
        let mut b = BinaryBuilder::with_capacity(values.len(), bytes);
        for v in values {
            b.append_value(v);
        }
        Ok(Arc::new(b.finish()))
    }
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
        read_binary(array, name)?
            .into_iter()
            .enumerate()
            .map(|(i, v)| v.ok_or_else(|| unexpected_null(name, i)))
            .collect()
    }
}

impl Column for Option<Vec<u8>> {
    fn data_type(_: &SchemaOptions) -> DataType {
        DataType::Binary
    }
    const NULLABLE: bool = true;
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        _: &SchemaOptions,
        _: &str,
    ) -> Result<ArrayRef, SchemaError> {
        let values: Vec<&Option<Vec<u8>>> = values.collect();
        let bytes = values.iter().map(|v| v.as_ref().map_or(0, Vec::len)).sum();
        let mut b = BinaryBuilder::with_capacity(values.len(), bytes);
        for v in values {
            b.append_option(v.as_deref());
        }
        Ok(Arc::new(b.finish()))
    }
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
        read_binary(array, name)
    }
}

fn list_item(dt: DataType) -> Arc<Field> {
    Arc::new(Field::new("item", dt, true))
}

impl Column for Vec<String> {
    fn data_type(_: &SchemaOptions) -> DataType {
        DataType::List(list_item(DataType::Utf8))
    }
    const NULLABLE: bool = false;
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        _: &SchemaOptions,
        _: &str,
    ) -> Result<ArrayRef, SchemaError> {
        let mut b = ListBuilder::new(StringBuilder::new()).with_field(list_item(DataType::Utf8));
        for v in values {
            for s in v {
                b.values().append_value(s);
            }
            b.append(true);
        }
        Ok(Arc::new(b.finish()))
    }
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
        let expected = Self::data_type(&SchemaOptions::default());
        let arr = array
            .as_list_opt::<i32>()
            .ok_or_else(|| type_mismatch(name, &expected, array.data_type()))?;
        (0..arr.len())
            .map(|i| {
                if arr.is_null(i) {
                    return Err(unexpected_null(name, i));
                }
                read_strings(arr.value(i).as_ref(), name)?
                    .into_iter()
                    .map(|s| s.ok_or_else(|| unexpected_null(name, i)))
                    .collect()
            })
            .collect()
    }
}

/// Writes fixed-width float vectors; `None` entries become null list slots.
fn fixed_f32_array<'a>(
    values: impl ExactSizeIterator<Item = Option<&'a [f32]>>,
    width: i32,
    name: &str,
) -> Result<ArrayRef, SchemaError> {
    let n = values.len();
    let mut b = FixedSizeListBuilder::with_capacity(
        Float32Builder::with_capacity(n * width as usize),
        width,
        n,
    )
    .with_field(list_item(DataType::Float32));
    for (row, v) in values.enumerate() {
        match v {
            Some(v) => {
                if v.len() != width as usize {
                    return Err(SchemaError::VectorWidth {
                        column: name.to_string(),
                        row,
                        expected: width as usize,
                        found: v.len(),
                    });
                }
                b.values().append_slice(v);
                b.append(true);
            }
            None => {
                for _ in 0..width {
                    b.values().append_null();
                }
                b.append(false);
            }
        }
    }
    Ok(Arc::new(b.finish()))
}

fn read_fixed_f32(array: &dyn Array, name: &str) -> Result<Vec<Option<Vec<f32>>>, SchemaError> {
    let arr = array.as_fixed_size_list_opt().ok_or_else(|| {
        type_mismatch(
            name,
            &DataType::FixedSizeList(list_item(DataType::Float32), 0),
            array.data_type(),
        )
    })?;
    let width = arr.value_length() as usize;
    let values = arr
        .values()
        .as_primitive_opt::<Float32Type>()
        .ok_or_else(|| type_mismatch(name, &DataType::Float32, arr.values().data_type()))?;
    Ok((0..arr.len())
        .map(|i| {
            (!arr.is_null(i)).then(|| {
                let start = (arr.offset() + i) * width;
                values.values()[start..start + width].to_vec()
            })
        })
        .collect())
}

impl Column for Embedding {
    fn data_type(opts: &SchemaOptions) -> DataType {
        DataType::FixedSizeList(list_item(DataType::Float32), opts.embedding_dim)
    }
    const NULLABLE: bool = false;
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        opts: &SchemaOptions,
        name: &str,
    ) -> Result<ArrayRef, SchemaError> {
        fixed_f32_array(values.map(|v| Some(v.0.as_slice())), opts.embedding_dim, name)
    }
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
        read_fixed_f32(array, name)?
            .into_iter()
            .enumerate()
            .map(|(i, v)| v.map(Embedding).ok_or_else(|| unexpected_null(name, i)))
            .collect()
    }
}

impl Column for Option<Embedding> {
    fn data_type(opts: &SchemaOptions) -> DataType {
        Embedding::data_type(opts)
    }
    const NULLABLE: bool = true;
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        opts: &SchemaOptions,
        name: &str,
    ) -> Result<ArrayRef, SchemaError> {
        fixed_f32_array(
            values.map(|v| v.as_ref().map(|e| e.0.as_slice())),
            opts.embedding_dim,
            name,
        )
    }
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
        Ok(read_fixed_f32(array, name)?.into_iter().map(|v| v.map(Embedding)).collect())
    }
}

fn waypoints_from(v: Vec<f32>, name: &str, row: usize) -> Result<Waypoints, SchemaError> {
    let found = v.len();
    let arr: [f32; ACTION_LEN] = v.try_into().map_err(|_| SchemaError::VectorWidth {
        column: name.to_string(),
        row,
        expected: ACTION_LEN,
        found,
    })?;
    Ok(Waypoints(arr))
}

impl Column for Waypoints {
    fn data_type(_: &SchemaOptions) -> DataType {
        DataType::FixedSizeList(list_item(DataType::Float32), ACTION_LEN as i32)
    }
    const NULLABLE: bool = false;
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        _: &SchemaOptions,
        name: &str,
    ) -> Result<ArrayRef, SchemaError> {
        fixed_f32_array(values.map(|v| Some(v.0.as_slice())), ACTION_LEN as i32, name)
    }
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
        read_fixed_f32(array, name)?
            .into_iter()
            .enumerate()
            .map(|(i, v)| {
                v.ok_or_else(|| unexpected_null(name, i)).and_then(|v| waypoints_from(v, name, i))
            })
            .collect()
    }
}

impl Column for Option<Waypoints> {
    fn data_type(opts: &SchemaOptions) -> DataType {
        Waypoints::data_type(opts)
    }
    const NULLABLE: bool = true;
    fn to_array<'a>(
        values: impl ExactSizeIterator<Item = &'a Self>,
        _: &SchemaOptions,
        name: &str,
    ) -> Result<ArrayRef, SchemaError> {
        fixed_f32_array(values.map(|v| v.as_ref().map(|w| w.0.as_slice())), ACTION_LEN as i32, name)
    }
    fn from_array(array: &dyn Array, name: &str) -> Result<Vec<Self>, SchemaError> {
        read_fixed_f32(array, name)?
            .into_iter()
            .enumerate()
            .map(|(i, v)| v.map(|v| waypoints_from(v, name, i)).transpose())
            .collect()
    }
}
