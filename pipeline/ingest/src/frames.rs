//! Frame-level helpers without the lake: raw images to PNG, a compressed image's check, and
//! the pose at a frame's timestamp.

use crate::ros::Pose2;

/// Encodes a raw image (rgb8, bgr8, mono8, rgba8, bgra8) once, as PNG.
pub fn encode_raw(
    width: u32,
    height: u32,
    encoding: &str,
    step: u32,
    data: &[u8],
) -> Result<Vec<u8>, String> {
    let channels = match encoding {
        "rgb8" | "bgr8" | "8UC3" => 3u64,
        "mono8" | "8UC1" => 1,
        "rgba8" | "bgra8" => 4,
        other => {
            return Err(format!(
                "raw encoding `{other}` is not supported (rgb8, bgr8, mono8, rgba8, bgra8)"
            ));
        }
    };
    // Sizes in u64: a declared width or height near u32::MAX must be refused, not overflow.
    let row = u64::from(width) * channels;
    let step = if step == 0 { row } else { u64::from(step) };
    let needed = step.saturating_mul(u64::from(height).saturating_sub(1)).saturating_add(row);
    if step < row || (data.len() as u64) < needed || width == 0 || height == 0 {
        return Err(format!(
            "{width}x{height} {encoding} needs {} bytes, the message has {}",
            step.saturating_mul(u64::from(height)),
            data.len()
        ));
    }
    // Within `data`, so these fit in usize.
    let (row, step) = (row as usize, step as usize);
    let mut rgb = image::RgbImage::new(width, height);
    for y in 0..height as usize {
        let line = &data[y * step..y * step + row];
        for x in 0..width as usize {
            let px = &line[x * channels as usize..(x + 1) * channels as usize];
            let c = match encoding {
                "bgr8" | "bgra8" => [px[2], px[1], px[0]],
                "mono8" | "8UC1" => [px[0]; 3],
                _ => [px[0], px[1], px[2]],
            };
            rgb.put_pixel(x as u32, y as u32, image::Rgb(c));
        }
    }
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(rgb)
        .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// Checks a compressed image decodes; its format and size.
pub fn probe(data: &[u8]) -> Result<(String, u32, u32), String> {
    let format = match image::guess_format(data) {
        Ok(image::ImageFormat::Jpeg) => "jpeg",
        Ok(image::ImageFormat::Png) => "png",
        Ok(other) => return Err(format!("image format {other:?} is not supported (JPEG or PNG)")),
        Err(e) => return Err(format!("the image does not decode: {e}")),
    };
    let img =
        image::load_from_memory(data).map_err(|e| format!("the image does not decode: {e}"))?;
    Ok((format.into(), img.width(), img.height()))
}

fn lerp_yaw(a: f64, b: f64, w: f64) -> f64 {
    let d = (b - a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    let y = a + w * d;
    (y + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// The pose at `t` from time-sorted samples: exact within 1 ms, interpolated between
/// samples at most `gap` apart, else none.
pub fn pose_at(samples: &[(i64, Pose2)], t: i64, gap_ns: i64) -> Option<(Pose2, bool)> {
    let i = samples.partition_point(|(ts, _)| *ts < t);
    let exact = |k: usize| {
        samples.get(k).filter(|(ts, _)| (ts - t).abs() <= 1_000_000).map(|(_, p)| (*p, true))
    };
    if let Some(e) = exact(i).or_else(|| i.checked_sub(1).and_then(exact)) {
        return Some(e);
    }
    let (a, b) = (samples.get(i.checked_sub(1)?)?, samples.get(i)?);
    if b.0 - a.0 > gap_ns {
        return None;
    }
    let w = (t - a.0) as f64 / (b.0 - a.0) as f64;
    let p = Pose2 {
        x: a.1.x + w * (b.1.x - a.1.x),
        y: a.1.y + w * (b.1.y - a.1.y),
        yaw: lerp_yaw(a.1.yaw, b.1.yaw, w),
    };
    Some((p, false))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_interpolate_and_wrap() {
        let s = vec![
            (0, Pose2 { x: 0.0, y: 0.0, yaw: 3.0 }),
            (100_000_000, Pose2 { x: 1.0, y: 2.0, yaw: -3.0 }),
            (2_000_000_000, Pose2 { x: 5.0, y: 5.0, yaw: 0.0 }),
        ];
        let (p, exact) = pose_at(&s, 50_000_000, 500_000_000).unwrap();
        assert!(!exact && (p.x - 0.5).abs() < 1e-9 && (p.y - 1.0).abs() < 1e-9);
        // Halfway from 3.0 to -3.0 rad the short way round is near pi, not 0.
        assert!(p.yaw.abs() > 3.1, "{}", p.yaw);
        assert!(pose_at(&s, 100_500_000, 500_000_000).unwrap().1, "within 1 ms is exact");
        assert!(pose_at(&s, 1_000_000_000, 500_000_000).is_none(), "samples too far apart");
        assert!(pose_at(&s, 3_000_000_000, 500_000_000).is_none(), "after the last sample");
    }

    #[test]
    fn raw_images_encode_once_as_png() {
        let bgr = [0u8, 0, 255, 0, 255, 0]; // red, green
        let png = encode_raw(2, 1, "bgr8", 6, &bgr).unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.get_pixel(0, 0).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(1, 0).0, [0, 255, 0]);
        assert!(encode_raw(2, 1, "rgb8", 6, &bgr[..4]).unwrap_err().contains("needs"));
        assert!(encode_raw(2, 1, "yuv422", 4, &bgr).unwrap_err().contains("not supported"));
        let mono = encode_raw(1, 1, "mono8", 1, &[7]).unwrap();
        assert_eq!(image::load_from_memory(&mono).unwrap().to_rgb8().get_pixel(0, 0).0, [7, 7, 7]);
    }

    #[test]
    fn declared_sizes_that_overflow_are_refused_not_a_panic() {
        // The crafted recording of issue 49: width 0x55555556, rgb8 (3 x width wraps u32).
        let e = encode_raw(0x5555_5556, 1, "rgb8", 0, &[0u8; 16]).unwrap_err();
        assert!(e.contains("needs"), "{e}");
        for (w, h, step) in [(u32::MAX, u32::MAX, 0), (u32::MAX, 2, u32::MAX), (1, u32::MAX, 4)] {
            let e = encode_raw(w, h, "rgba8", step, &[0u8; 64]).unwrap_err();
            assert!(e.contains("needs"), "{w}x{h} step {step}: {e}");
        }
    }
}
