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

/// A compressed image's format and size from its header, on the ingest's hot path: the
/// structure is checked (a JPEG's markers up to its frame header and its end-of-image marker,
/// a PNG's signature, header chunk and end chunk), so a truncated or foreign payload is
/// refused, but the pixels are not decoded. A frame is fully decoded where it is used (the
/// memory job rejects one that does not decode, with its reason).
pub fn probe(data: &[u8]) -> Result<(String, u32, u32), String> {
    if data.starts_with(&[0xFF, 0xD8]) {
        let (width, height) = jpeg_size(data)?;
        return Ok(("jpeg".into(), width, height));
    }
    if data.starts_with(PNG_SIGNATURE) {
        let (width, height) = png_size(data)?;
        return Ok(("png".into(), width, height));
    }
    match image::guess_format(data) {
        Ok(other) => Err(format!("image format {other:?} is not supported (JPEG or PNG)")),
        Err(e) => Err(format!("the image does not decode: {e}")),
    }
}

const PNG_SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";

/// Walks a JPEG's marker segments to its frame header (SOF0-SOF15 but DHT, JPG and DAC) and
/// checks that the entropy-coded data ends with the end-of-image marker.
fn jpeg_size(data: &[u8]) -> Result<(u32, u32), String> {
    let bad = |what: &str| Err(format!("the image does not decode: JPEG {what}"));
    // An encoder may pad after EOI; a truncated file has no EOI at its end.
    let end = data.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    if end < 4 || data[end - 2..end] != [0xFF, 0xD9] {
        return bad("has no end-of-image marker (truncated?)");
    }
    let mut i = 2;
    while i + 4 <= end {
        if data[i] != 0xFF {
            return bad(&format!("has no marker at byte {i}"));
        }
        let marker = data[i + 1];
        match marker {
            // Fill bytes before a marker.
            0xFF => {
                i += 1;
                continue;
            }
            // Markers without a length.
            0x01 | 0xD0..=0xD7 => {
                i += 2;
                continue;
            }
            0xD9 | 0xDA => return bad("ends before its frame header"),
            _ => {}
        }
        let len = usize::from(u16::from_be_bytes([data[i + 2], data[i + 3]]));
        if len < 2 || i + 2 + len > end {
            return bad(&format!("segment 0x{marker:02X} at byte {i} runs past the end"));
        }
        let is_frame_header =
            matches!(marker, 0xC0..=0xCF) && !matches!(marker, 0xC4 | 0xC8 | 0xCC);
        if is_frame_header {
            // Length, precision, height, width, components.
            if len < 8 {
                return bad("frame header is too short");
            }
            let s = &data[i + 4..];
            let height = u32::from(u16::from_be_bytes([s[1], s[2]]));
            let width = u32::from(u16::from_be_bytes([s[3], s[4]]));
            if width == 0 || height == 0 {
                return bad(&format!("frame header says {width}x{height}"));
            }
            return Ok((width, height));
        }
        i += 2 + len;
    }
    bad("ends before its frame header")
}

/// A PNG's size from its IHDR chunk; the file must end with the IEND chunk.
fn png_size(data: &[u8]) -> Result<(u32, u32), String> {
    const IEND: &[u8] = &[0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82];
    let bad = |what: &str| Err(format!("the image does not decode: PNG {what}"));
    if data.len() < 33 + IEND.len() || &data[12..16] != b"IHDR" {
        return bad("has no header chunk");
    }
    if !data.ends_with(IEND) {
        return bad("has no end chunk (truncated?)");
    }
    let width = u32::from_be_bytes([data[16], data[17], data[18], data[19]]);
    let height = u32::from_be_bytes([data[20], data[21], data[22], data[23]]);
    if width == 0 || height == 0 {
        return bad(&format!("header says {width}x{height}"));
    }
    Ok((width, height))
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

    fn jpeg(width: u32, height: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(width, height, |x, y| {
            image::Rgb([(x * 7) as u8, (y * 13) as u8, ((x + y) * 3) as u8])
        });
        let mut out = Vec::new();
        image::DynamicImage::ImageRgb8(img)
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Jpeg)
            .unwrap();
        out
    }

    #[test]
    fn headers_give_the_decoded_size_and_truncation_is_refused() {
        for (w, h) in [(128, 96), (1, 1), (640, 480), (37, 5)] {
            let j = jpeg(w, h);
            let full = image::load_from_memory(&j).unwrap();
            assert_eq!(probe(&j).unwrap(), ("jpeg".into(), full.width(), full.height()));
            // Cut anywhere after the header: no end-of-image marker.
            for cut in [j.len() / 2, j.len() - 1, 20] {
                let e = probe(&j[..cut]).unwrap_err();
                assert!(e.contains("does not decode"), "{w}x{h} cut at {cut}: {e}");
            }
            let mut padded = j.clone();
            padded.extend_from_slice(&[0, 0, 0]);
            assert_eq!(probe(&padded).unwrap().1, w, "zero padding after EOI is kept");
        }
        let png = encode_raw(3, 2, "rgb8", 9, &[9u8; 18]).unwrap();
        assert_eq!(probe(&png).unwrap(), ("png".into(), 3, 2));
        assert!(probe(&png[..png.len() - 4]).unwrap_err().contains("truncated"));
        assert!(probe(b"not a jpeg").unwrap_err().contains("does not decode"));
        assert!(probe(&[0xFF, 0xD8, 0xFF, 0xD9]).unwrap_err().contains("frame header"));
        let gif = b"GIF89a\x01\x00\x01\x00\x00\x00\x00;";
        assert!(probe(gif).unwrap_err().contains("not supported"));
    }
}
