//! Images to model inputs.

use candle_core::{Device, Tensor};
use image::RgbImage;
use image::imageops::FilterType;

use crate::ModelError;

/// A batch as (B, H, W, 3) f32 in [0, 1], every image resized to `width` x `height` first
/// when it differs (the built-in image tower works in NHWC).
pub fn batch_nhwc(
    images: &[&RgbImage],
    width: u32,
    height: u32,
    device: &Device,
) -> Result<Tensor, ModelError> {
    if images.is_empty() {
        return Err(ModelError::Input("an empty image batch".into()));
    }
    let mut data = Vec::with_capacity(images.len() * (width * height * 3) as usize);
    for img in images {
        if img.width() == width && img.height() == height {
            data.extend(img.as_raw().iter().map(|v| *v as f32 / 255.0));
        } else {
            let r = image::imageops::resize(*img, width, height, FilterType::Triangle);
            data.extend(r.as_raw().iter().map(|v| *v as f32 / 255.0));
        }
    }
    Ok(Tensor::from_vec(data, (images.len(), height as usize, width as usize, 3), device)?)
}

/// A batch as (B, 3, S, S), resized to a square of side `size` and normalised per channel
/// with `mean` and `std` (the CLIP and SigLIP processors).
pub fn batch_nchw_normalised(
    images: &[&RgbImage],
    size: u32,
    mean: [f32; 3],
    std: [f32; 3],
    device: &Device,
) -> Result<Tensor, ModelError> {
    batch_nchw_normalised_rect(images, size, size, mean, std, device)
}

/// As [`batch_nchw_normalised`], to `width` x `height`.
pub fn batch_nchw_normalised_rect(
    images: &[&RgbImage],
    width: u32,
    height: u32,
    mean: [f32; 3],
    std: [f32; 3],
    device: &Device,
) -> Result<Tensor, ModelError> {
    if images.is_empty() {
        return Err(ModelError::Input("an empty image batch".into()));
    }
    let plane = (width * height) as usize;
    let mut data = vec![0f32; images.len() * 3 * plane];
    for (b, img) in images.iter().enumerate() {
        let r = image::imageops::resize(*img, width, height, FilterType::Triangle);
        for (i, px) in r.pixels().enumerate() {
            for c in 0..3 {
                data[(b * 3 + c) * plane + i] = (px[c] as f32 / 255.0 - mean[c]) / std[c];
            }
        }
    }
    Ok(Tensor::from_vec(data, (images.len(), 3, height as usize, width as usize), device)?)
}
