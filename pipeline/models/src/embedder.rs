//! The image-text embedder role.

use image::RgbImage;

use crate::ModelError;

/// Images and texts to unit vectors in one space, batched.
///
/// Every vector it returns has length [`dim`](Self::dim) and L2 norm 1, so a dot product is
/// a cosine similarity.
pub trait ImageTextEmbedder: Send + Sync {
    /// A short name recorded with the embeddings it makes (lake `embedder` columns).
    fn name(&self) -> &str;
    fn dim(&self) -> usize;
    fn embed_images(&self, images: &[&RgbImage]) -> Result<Vec<Vec<f32>>, ModelError>;
    fn embed_texts(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, ModelError>;
}

/// Cosine similarity; 0 when either vector is zero.
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let (mut ab, mut aa, mut bb) = (0.0f32, 0.0f32, 0.0f32);
    for (x, y) in a.iter().zip(b) {
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    if aa == 0.0 || bb == 0.0 { 0.0 } else { ab / (aa.sqrt() * bb.sqrt()) }
}

/// Scales `v` to unit length (leaves a zero vector as it is).
pub fn l2_normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
}

/// Rows of a 2-D tensor as unit vectors.
pub(crate) fn unit_rows(t: &candle_core::Tensor) -> Result<Vec<Vec<f32>>, ModelError> {
    let mut rows: Vec<Vec<f32>> = t.to_dtype(candle_core::DType::F32)?.to_vec2()?;
    rows.iter_mut().for_each(|r| l2_normalise(r));
    Ok(rows)
}
