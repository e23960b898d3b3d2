//! Vector UDFs over embedding columns: `cosine_distance(a, b)` and `cosine_similarity(a, b)`.
//!
//! Either argument may be a column or a literal (`make_array(0.1, 0.2, ...)`), of
//! `FixedSizeList` or `List` of `Float32` or `Float64`. Rows where either side is null, the
//! widths differ, or a vector has zero norm give null.

use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::Float32Type;
use arrow_array::{Array, ArrayRef, Float32Array};
use arrow_schema::{DataType, Field};
use datafusion::common::{Result, exec_err, plan_err};
use datafusion::logical_expr::{
    ColumnarValue, ScalarFunctionArgs, ScalarUDF, ScalarUDFImpl, Signature, Volatility,
};

#[derive(Debug, PartialEq, Eq, Hash)]
struct CosineUdf {
    name: &'static str,
    distance: bool,
    signature: Signature,
}

/// `cosine_distance(a, b) = 1 - cos(a, b)`, the distance LanceDB's cosine search ranks by.
pub fn cosine_distance_udf() -> ScalarUDF {
    ScalarUDF::from(CosineUdf {
        name: "cosine_distance",
        distance: true,
        signature: Signature::any(2, Volatility::Immutable),
    })
}

/// `cosine_similarity(a, b) = cos(a, b)`, the memory's and the reward's similarity.
pub fn cosine_similarity_udf() -> ScalarUDF {
    ScalarUDF::from(CosineUdf {
        name: "cosine_similarity",
        distance: false,
        signature: Signature::any(2, Volatility::Immutable),
    })
}

fn is_vector(dt: &DataType) -> bool {
    match dt {
        DataType::FixedSizeList(f, _) | DataType::List(f) | DataType::LargeList(f) => {
            matches!(f.data_type(), DataType::Float32 | DataType::Float64 | DataType::Float16)
        }
        _ => false,
    }
}

/// Casts any accepted vector column to `List<Float32>`.
fn as_f32_list(a: &ArrayRef) -> Result<ArrayRef> {
    let target = DataType::List(Arc::new(Field::new("item", DataType::Float32, true)));
    Ok(arrow::compute::cast(a, &target)?)
}

impl ScalarUDFImpl for CosineUdf {
    fn name(&self) -> &str {
        self.name
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, arg_types: &[DataType]) -> Result<DataType> {
        for t in arg_types {
            if !is_vector(t) && !t.is_null() {
                return plan_err!(
                    "{}() takes two float vectors (embedding columns or make_array(...)), got {t}",
                    self.name
                );
            }
        }
        Ok(DataType::Float32)
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let n = args.number_rows;
        let [a, b] = args.args.as_slice() else {
            return exec_err!("{}() takes exactly two arguments", self.name);
        };
        let a = as_f32_list(&a.clone().into_array(n)?)?;
        let b = as_f32_list(&b.clone().into_array(n)?)?;
        let (a, b) = (a.as_list::<i32>(), b.as_list::<i32>());
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            if a.is_null(i) || b.is_null(i) {
                out.push(None);
                continue;
            }
            let (va, vb) = (a.value(i), b.value(i));
            let (va, vb) = (va.as_primitive::<Float32Type>(), vb.as_primitive::<Float32Type>());
            if va.len() != vb.len() || va.null_count() > 0 || vb.null_count() > 0 {
                out.push(None);
                continue;
            }
            let (mut dot, mut na, mut nb) = (0f64, 0f64, 0f64);
            for (x, y) in va.values().iter().zip(vb.values()) {
                let (x, y) = (*x as f64, *y as f64);
                dot += x * y;
                na += x * x;
                nb += y * y;
            }
            if na == 0.0 || nb == 0.0 {
                out.push(None);
                continue;
            }
            let cos = (dot / (na.sqrt() * nb.sqrt())) as f32;
            out.push(Some(if self.distance { 1.0 - cos } else { cos }));
        }
        Ok(ColumnarValue::Array(Arc::new(Float32Array::from(out))))
    }
}
