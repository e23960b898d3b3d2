//! `alldaynav memory show`: a contact sheet of the memory's entries. The PNG is a grid of
//! the entries' images, each numbered; the SVG beside it embeds the same images with their
//! captions as text (SVG draws text without a font file, PNG would need one).

use alldaynav_schemas::MemoryRow;
use base64::Engine;
use image::{Rgb, RgbImage};

use crate::JobError;

const TILE_W: u32 = 128;
const TILE_H: u32 = 96;
const GAP: u32 = 4;

/// 3x5 digits, rows top to bottom, 3 bits each.
const DIGITS: [[u8; 5]; 10] = [
    [7, 5, 5, 5, 7],
    [2, 6, 2, 2, 7],
    [7, 1, 7, 4, 7],
    [7, 1, 7, 1, 7],
    [5, 5, 7, 1, 1],
    [7, 4, 7, 1, 7],
    [7, 4, 7, 5, 7],
    [7, 1, 1, 1, 1],
    [7, 5, 7, 5, 7],
    [7, 5, 7, 1, 7],
];

fn draw_number(img: &mut RgbImage, x0: u32, y0: u32, n: usize) {
    let text = n.to_string();
    let scale = 2;
    let w = (text.len() as u32 * 4 + 1) * scale;
    let h = 7 * scale;
    for y in y0..(y0 + h).min(img.height()) {
        for x in x0..(x0 + w).min(img.width()) {
            img.put_pixel(x, y, Rgb([0, 0, 0]));
        }
    }
    for (i, ch) in text.bytes().enumerate() {
        let glyph = DIGITS[(ch - b'0') as usize];
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let x = x0 + (1 + i as u32 * 4 + col) * scale + dx;
                            let y = y0 + (1 + row as u32) * scale + dy;
                            if x < img.width() && y < img.height() {
                                img.put_pixel(x, y, Rgb([255, 255, 255]));
                            }
                        }
                    }
                }
            }
        }
    }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// Splits a caption into lines of at most `width` characters at spaces.
fn wrap(text: &str, width: usize) -> Vec<String> {
    let mut lines = vec![String::new()];
    for word in text.split_whitespace() {
        let last = lines.last_mut().unwrap_or_else(|| unreachable!("never empty"));
        if !last.is_empty() && last.len() + 1 + word.len() > width {
            lines.push(word.to_string());
        } else {
            if !last.is_empty() {
                last.push(' ');
            }
            last.push_str(word);
        }
    }
    lines
}

/// The PNG bytes and SVG text of a contact sheet of `entries` (in the order given).
pub fn contact_sheet(entries: &[MemoryRow], columns: u32) -> Result<(Vec<u8>, String), JobError> {
    let columns = columns.max(1);
    let rows = (entries.len() as u32).div_ceil(columns).max(1);
    let mut sheet = RgbImage::from_pixel(
        columns * (TILE_W + GAP) + GAP,
        rows * (TILE_H + GAP) + GAP,
        Rgb([245, 245, 245]),
    );
    let caption_h = 78;
    let (sw, sh) =
        (columns * (TILE_W * 2 + GAP) + GAP, rows * (TILE_H * 2 + caption_h + GAP) + GAP);
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{sw}\" height=\"{sh}\" \
         font-family=\"sans-serif\" font-size=\"11\">\n<rect width=\"100%\" height=\"100%\" fill=\"#f5f5f5\"/>\n"
    );
    for (i, e) in entries.iter().enumerate() {
        let (c, r) = (i as u32 % columns, i as u32 / columns);
        let img = image::load_from_memory(&e.image)
            .map_err(|err| JobError::Image(format!("memory entry {}: {err}", e.entry_id)))?
            .to_rgb8();
        let tile =
            image::imageops::resize(&img, TILE_W, TILE_H, image::imageops::FilterType::Triangle);
        let (x, y) = (GAP + c * (TILE_W + GAP), GAP + r * (TILE_H + GAP));
        image::imageops::replace(&mut sheet, &tile, x as i64, y as i64);
        draw_number(&mut sheet, x, y, i);

        let (sx, sy) = (GAP + c * (TILE_W * 2 + GAP), GAP + r * (TILE_H * 2 + caption_h + GAP));
        let uri = format!(
            "data:image/{};base64,{}",
            if e.image_format == "png" { "png" } else { "jpeg" },
            base64::engine::general_purpose::STANDARD.encode(&e.image)
        );
        svg.push_str(&format!(
            "<image x=\"{sx}\" y=\"{sy}\" width=\"{}\" height=\"{}\" href=\"{uri}\"/>\n",
            TILE_W * 2,
            TILE_H * 2
        ));
        let mut lines = vec![format!("{i}. {} (rev {})", e.entry_id, e.revision)];
        lines.extend(wrap(&e.caption, 44));
        for (k, line) in lines.iter().take(6).enumerate() {
            svg.push_str(&format!(
                "<text x=\"{sx}\" y=\"{}\"{}>{}</text>\n",
                sy + TILE_H * 2 + 13 + k as u32 * 12,
                if k == 0 { " font-weight=\"bold\"" } else { "" },
                escape(line)
            ));
        }
    }
    svg.push_str("</svg>\n");
    let mut png = Vec::new();
    sheet
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| JobError::Image(e.to_string()))?;
    Ok((png, svg))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wraps_and_numbers() {
        assert_eq!(wrap("a bb ccc dddd", 6), vec!["a bb", "ccc", "dddd"]);
        let mut img = RgbImage::new(40, 20);
        draw_number(&mut img, 0, 0, 10);
        // The "1" of "10": its top-middle cell is lit.
        assert_eq!(img.get_pixel(4, 2), &Rgb([255, 255, 255]));
        assert_eq!(img.get_pixel(2, 2), &Rgb([0, 0, 0]));
    }
}
