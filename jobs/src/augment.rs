//! Image augmentations for policy pretraining (DESIGN.md section 4, "Pretraining"), applied
//! independently to the current and the goal frame: motion blur (kernel 3-7), brightness and
//! contrast (+-30%), saturation (+-20%), Gaussian noise (sigma 0-0.1), camera shake, a
//! lighting change, random colour blocks, and random region removal filled inwards from the
//! boundary. Every augmentation is drawn as a value (its parameters) before it is applied, so a
//! training batch can record exactly what was done to each frame.

use image::{Rgb, RgbImage};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Augmentation strengths (the paper's ranges) and how often each is applied.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentConfig {
    /// Probability that each augmentation is applied to a frame (independently).
    pub probability: f32,
    /// Motion blur kernel length range, pixels (odd lengths).
    pub blur_kernel: [u32; 2],
    /// Brightness offset and contrast factor: +- this fraction.
    pub brightness: f32,
    pub contrast: f32,
    /// Saturation factor: +- this fraction.
    pub saturation: f32,
    /// Gaussian noise sigma drawn from [0, this], in units of full scale.
    pub noise_sigma: f32,
    /// Camera shake: translation up to this share of the width, rotation up to this angle.
    pub shake_shift: f32,
    pub shake_deg: f32,
    /// Lighting change: a linear gradient of up to +- this factor across the frame, and a
    /// colour temperature shift of up to +- half of it.
    pub lighting: f32,
    /// Colour blocks: up to this many, each up to this share of the width and height.
    pub max_blocks: u32,
    pub block_size: f32,
    /// Region removal: a rectangle up to this share of the width and height.
    pub removal_size: f32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        Self {
            probability: 0.5,
            blur_kernel: [3, 7],
            brightness: 0.3,
            contrast: 0.3,
            saturation: 0.2,
            noise_sigma: 0.1,
            shake_shift: 0.05,
            shake_deg: 4.0,
            lighting: 0.3,
            max_blocks: 3,
            block_size: 0.2,
            removal_size: 0.35,
        }
    }
}

/// The eight kinds, in the order they are applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AugmentKind {
    MotionBlur,
    BrightnessContrast,
    Saturation,
    Noise,
    CameraShake,
    Lighting,
    ColourBlocks,
    RegionRemoval,
}

impl AugmentKind {
    pub const ALL: [Self; 8] = [
        Self::MotionBlur,
        Self::BrightnessContrast,
        Self::Saturation,
        Self::Noise,
        Self::CameraShake,
        Self::Lighting,
        Self::ColourBlocks,
        Self::RegionRemoval,
    ];
}

/// One drawn augmentation: its kind and parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Augmentation {
    MotionBlur {
        kernel: u32,
        angle: f32,
    },
    BrightnessContrast {
        brightness: f32,
        contrast: f32,
    },
    Saturation {
        factor: f32,
    },
    /// `seed` drives the per-pixel noise.
    Noise {
        sigma: f32,
        seed: u64,
    },
    CameraShake {
        dx: f32,
        dy: f32,
        angle: f32,
    },
    Lighting {
        gx: f32,
        gy: f32,
        warm: f32,
    },
    /// (x, y, w, h, colour) in pixels.
    ColourBlocks {
        blocks: Vec<(u32, u32, u32, u32, [u8; 3])>,
    },
    RegionRemoval {
        x: u32,
        y: u32,
        w: u32,
        h: u32,
    },
}

impl Augmentation {
    /// Draws the parameters of `kind` for a `width` x `height` frame.
    pub fn draw(
        kind: AugmentKind,
        cfg: &AugmentConfig,
        width: u32,
        height: u32,
        rng: &mut impl Rng,
    ) -> Self {
        let sym = |rng: &mut dyn rand::RngCore, a: f32| {
            if a > 0.0 { rng.random_range(-a..=a) } else { 0.0 }
        };
        match kind {
            AugmentKind::MotionBlur => {
                let (lo, hi) =
                    (cfg.blur_kernel[0].max(1), cfg.blur_kernel[1].max(cfg.blur_kernel[0]).max(1));
                let odd: Vec<u32> = (lo..=hi).filter(|k| k % 2 == 1).collect();
                let kernel = if odd.is_empty() { lo } else { odd[rng.random_range(0..odd.len())] };
                Self::MotionBlur { kernel, angle: rng.random_range(0.0..std::f32::consts::PI) }
            }
            AugmentKind::BrightnessContrast => Self::BrightnessContrast {
                brightness: sym(rng, cfg.brightness),
                contrast: 1.0 + sym(rng, cfg.contrast),
            },
            AugmentKind::Saturation => Self::Saturation { factor: 1.0 + sym(rng, cfg.saturation) },
            AugmentKind::Noise => Self::Noise {
                sigma: if cfg.noise_sigma > 0.0 {
                    rng.random_range(0.0..=cfg.noise_sigma)
                } else {
                    0.0
                },
                seed: rng.random(),
            },
            AugmentKind::CameraShake => Self::CameraShake {
                dx: sym(rng, cfg.shake_shift) * width as f32,
                dy: sym(rng, cfg.shake_shift) * height as f32,
                angle: sym(rng, cfg.shake_deg).to_radians(),
            },
            AugmentKind::Lighting => Self::Lighting {
                gx: sym(rng, cfg.lighting),
                gy: sym(rng, cfg.lighting),
                warm: sym(rng, cfg.lighting * 0.5),
            },
            AugmentKind::ColourBlocks => {
                let n = rng.random_range(1..=cfg.max_blocks.max(1));
                let blocks = (0..n)
                    .map(|_| {
                        let w =
                            rng.random_range(2..=((cfg.block_size * width as f32) as u32).max(2));
                        let h =
                            rng.random_range(2..=((cfg.block_size * height as f32) as u32).max(2));
                        let x = rng.random_range(0..width.saturating_sub(w).max(1));
                        let y = rng.random_range(0..height.saturating_sub(h).max(1));
                        (x, y, w, h, [rng.random(), rng.random(), rng.random()])
                    })
                    .collect();
                Self::ColourBlocks { blocks }
            }
            AugmentKind::RegionRemoval => {
                let w = rng.random_range(3..=((cfg.removal_size * width as f32) as u32).max(3));
                let h = rng.random_range(3..=((cfg.removal_size * height as f32) as u32).max(3));
                // Strictly inside, so the region has a boundary to fill from.
                let x = rng.random_range(1..width.saturating_sub(w + 1).max(2));
                let y = rng.random_range(1..height.saturating_sub(h + 1).max(2));
                Self::RegionRemoval { x, y, w, h }
            }
        }
    }

    /// Applies it.
    pub fn apply(&self, img: &RgbImage) -> RgbImage {
        match self {
            Self::MotionBlur { kernel, angle } => motion_blur(img, *kernel, *angle),
            Self::BrightnessContrast { brightness, contrast } => {
                map_pixels(img, |p| p.map(|v| (v - 0.5) * contrast + 0.5 + brightness))
            }
            Self::Saturation { factor } => map_pixels(img, |p| {
                let grey = 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
                p.map(|v| grey + (v - grey) * factor)
            }),
            Self::Noise { sigma, seed } => noise(img, *sigma, *seed),
            Self::CameraShake { dx, dy, angle } => shake(img, *dx, *dy, *angle),
            Self::Lighting { gx, gy, warm } => lighting(img, *gx, *gy, *warm),
            Self::ColourBlocks { blocks } => {
                let mut out = img.clone();
                for (x, y, w, h, c) in blocks {
                    for yy in *y..(*y + *h).min(img.height()) {
                        for xx in *x..(*x + *w).min(img.width()) {
                            out.put_pixel(xx, yy, Rgb(*c));
                        }
                    }
                }
                out
            }
            Self::RegionRemoval { x, y, w, h } => fill_inwards(img, *x, *y, *w, *h),
        }
    }
}

/// Draws each augmentation with the configured probability and applies those drawn, in the
/// fixed order of [`AugmentKind::ALL`]. Returns the frame and what was done to it.
pub fn augment(
    img: &RgbImage,
    cfg: &AugmentConfig,
    rng: &mut impl Rng,
) -> (RgbImage, Vec<Augmentation>) {
    let mut out = img.clone();
    let mut done = Vec::new();
    for kind in AugmentKind::ALL {
        // Draw the coin and the parameters whatever the outcome, so one frame's augmentations
        // do not shift the random stream of the next.
        let coin: f32 = rng.random();
        let a = Augmentation::draw(kind, cfg, img.width(), img.height(), rng);
        if coin < cfg.probability {
            out = a.apply(&out);
            done.push(a);
        }
    }
    (out, done)
}

fn to_f(p: &Rgb<u8>) -> [f32; 3] {
    [p.0[0] as f32 / 255.0, p.0[1] as f32 / 255.0, p.0[2] as f32 / 255.0]
}

fn to_u8(v: [f32; 3]) -> Rgb<u8> {
    Rgb(v.map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8))
}

fn map_pixels(img: &RgbImage, f: impl Fn([f32; 3]) -> [f32; 3]) -> RgbImage {
    let mut out = img.clone();
    for p in out.pixels_mut() {
        *p = to_u8(f(to_f(p)));
    }
    out
}

/// Bilinear sample with the edges clamped.
fn sample(img: &RgbImage, x: f32, y: f32) -> [f32; 3] {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let at = |xi: i64, yi: i64| {
        to_f(img.get_pixel(xi.clamp(0, w - 1) as u32, yi.clamp(0, h - 1) as u32))
    };
    let (x0, y0) = (x0 as i64, y0 as i64);
    let (a, b, c, d) = (at(x0, y0), at(x0 + 1, y0), at(x0, y0 + 1), at(x0 + 1, y0 + 1));
    let mut out = [0.0; 3];
    for i in 0..3 {
        out[i] =
            (a[i] * (1.0 - fx) + b[i] * fx) * (1.0 - fy) + (c[i] * (1.0 - fx) + d[i] * fx) * fy;
    }
    out
}

/// The mean of `kernel` samples along a line through each pixel at `angle`.
fn motion_blur(img: &RgbImage, kernel: u32, angle: f32) -> RgbImage {
    let (dx, dy) = (angle.cos(), angle.sin());
    let half = (kernel as f32 - 1.0) / 2.0;
    let mut out = img.clone();
    for (x, y, p) in out.enumerate_pixels_mut() {
        let mut acc = [0.0f32; 3];
        for k in 0..kernel {
            let t = k as f32 - half;
            let s = sample(img, x as f32 + t * dx, y as f32 + t * dy);
            for i in 0..3 {
                acc[i] += s[i];
            }
        }
        *p = to_u8(acc.map(|v| v / kernel as f32));
    }
    out
}

/// Gaussian noise (Box-Muller) from its own seeded stream.
fn noise(img: &RgbImage, sigma: f32, seed: u64) -> RgbImage {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = img.clone();
    for p in out.pixels_mut() {
        let mut v = to_f(p);
        for c in v.iter_mut() {
            let u1: f32 = rng.random_range(f32::EPSILON..1.0);
            let u2: f32 = rng.random();
            *c += sigma * (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
        }
        *p = to_u8(v);
    }
    out
}

/// Rotation about the centre and a shift, edges clamped: the frame of a shaken camera.
fn shake(img: &RgbImage, dx: f32, dy: f32, angle: f32) -> RgbImage {
    let (cx, cy) = (img.width() as f32 / 2.0, img.height() as f32 / 2.0);
    let (c, s) = (angle.cos(), angle.sin());
    let mut out = img.clone();
    for (x, y, p) in out.enumerate_pixels_mut() {
        // Inverse map: where in the source this output pixel comes from.
        let (u, v) = (x as f32 - cx - dx, y as f32 - cy - dy);
        let (sx, sy) = (c * u + s * v + cx, -s * u + c * v + cy);
        *p = to_u8(sample(img, sx, sy));
    }
    out
}

/// A light gradient across the frame and a warmer or cooler colour.
fn lighting(img: &RgbImage, gx: f32, gy: f32, warm: f32) -> RgbImage {
    let (w, h) = (img.width() as f32, img.height() as f32);
    let mut out = img.clone();
    for (x, y, p) in out.enumerate_pixels_mut() {
        let g = 1.0 + gx * (x as f32 / w - 0.5) * 2.0 + gy * (y as f32 / h - 0.5) * 2.0;
        let v = to_f(p);
        *p = to_u8([v[0] * g * (1.0 + warm), v[1] * g, v[2] * g * (1.0 - warm)]);
    }
    out
}

/// Removes the rectangle and fills it from its boundary inwards, one ring of pixels at a time,
/// each the mean of its already known 8-neighbours (onion-peel inpainting).
fn fill_inwards(img: &RgbImage, x0: u32, y0: u32, w: u32, h: u32) -> RgbImage {
    let (iw, ih) = (img.width(), img.height());
    let (x1, y1) = ((x0 + w).min(iw), (y0 + h).min(ih));
    let mut known = vec![true; (iw * ih) as usize];
    let mut val: Vec<[f32; 3]> = img.pixels().map(to_f).collect();
    for y in y0..y1 {
        for x in x0..x1 {
            known[(y * iw + x) as usize] = false;
        }
    }
    loop {
        let mut ring = Vec::new();
        for y in y0..y1 {
            for x in x0..x1 {
                let i = (y * iw + x) as usize;
                if known[i] {
                    continue;
                }
                let (mut acc, mut n) = ([0.0f32; 3], 0);
                for (ddx, ddy) in
                    [(-1i64, -1i64), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)]
                {
                    let (nx, ny) = (x as i64 + ddx, y as i64 + ddy);
                    if nx < 0 || ny < 0 || nx >= iw as i64 || ny >= ih as i64 {
                        continue;
                    }
                    let j = (ny as u32 * iw + nx as u32) as usize;
                    if known[j] {
                        for c in 0..3 {
                            acc[c] += val[j][c];
                        }
                        n += 1;
                    }
                }
                if n > 0 {
                    ring.push((i, acc.map(|v| v / n as f32)));
                }
            }
        }
        if ring.is_empty() {
            break;
        }
        // The whole ring at once, so the fill does not depend on scan order.
        for (i, v) in ring {
            val[i] = v;
            known[i] = true;
        }
    }
    let mut out = img.clone();
    for (i, p) in out.pixels_mut().enumerate() {
        *p = to_u8(val[i]);
    }
    out
}

/// A grid for `alldaynav augment --show`: per frame a row with the original, each of the
/// eight augmentations alone (drawn from `rng`), and `combos` random combinations.
pub fn augment_grid(
    frames: &[RgbImage],
    cfg: &AugmentConfig,
    combos: usize,
    rng: &mut impl Rng,
) -> RgbImage {
    let (w, h) = frames.first().map_or((1, 1), |f| (f.width(), f.height()));
    let cols = 1 + AugmentKind::ALL.len() as u32 + combos as u32;
    let pad = 2;
    let mut grid = RgbImage::from_pixel(
        cols * (w + pad) + pad,
        frames.len() as u32 * (h + pad) + pad,
        Rgb([255, 255, 255]),
    );
    for (r, f) in frames.iter().enumerate() {
        let mut tiles = vec![f.clone()];
        for kind in AugmentKind::ALL {
            tiles.push(Augmentation::draw(kind, cfg, w, h, rng).apply(f));
        }
        let every = AugmentConfig { probability: 0.6, ..cfg.clone() };
        for _ in 0..combos {
            tiles.push(augment(f, &every, rng).0);
        }
        for (c, t) in tiles.iter().enumerate() {
            image::imageops::replace(
                &mut grid,
                t,
                (pad + c as u32 * (w + pad)) as i64,
                (pad + r as u32 * (h + pad)) as i64,
            );
        }
    }
    grid
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn frame() -> RgbImage {
        let sim = alldaynav_sim::Simulator::new(
            alldaynav_sim::scenes::load("S1").unwrap(),
            alldaynav_sim::SimConfig::default(),
        )
        .unwrap();
        let vp = sim.viewpoint(0).unwrap();
        sim.render_at([vp.x, vp.y, vp.yaw], false).0.to_image()
    }

    fn mean(img: &RgbImage) -> f32 {
        img.pixels().flat_map(|p| p.0).map(|v| v as f32 / 255.0).sum::<f32>() / (img.len() as f32)
    }

    fn std(img: &RgbImage) -> f32 {
        let m = mean(img);
        (img.pixels().flat_map(|p| p.0).map(|v| (v as f32 / 255.0 - m).powi(2)).sum::<f32>()
            / img.len() as f32)
            .sqrt()
    }

    /// Mean absolute difference of horizontal and vertical neighbours: sharpness.
    fn edges(img: &RgbImage) -> f32 {
        let mut s = 0.0;
        for y in 1..img.height() {
            for x in 1..img.width() {
                let p = to_f(img.get_pixel(x, y));
                let l = to_f(img.get_pixel(x - 1, y));
                let u = to_f(img.get_pixel(x, y - 1));
                s += (0..3).map(|i| (p[i] - l[i]).abs() + (p[i] - u[i]).abs()).sum::<f32>();
            }
        }
        s / img.len() as f32
    }

    fn chroma(img: &RgbImage) -> f32 {
        img.pixels()
            .map(|p| {
                let v = to_f(p);
                v.iter().cloned().fold(f32::MIN, f32::max)
                    - v.iter().cloned().fold(f32::MAX, f32::min)
            })
            .sum::<f32>()
            / (img.width() * img.height()) as f32
    }

    #[test]
    fn each_augmentation_does_what_it_says_on_a_fixed_seed() {
        let img = frame();
        let cfg = AugmentConfig::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let (w, h) = (img.width(), img.height());
        for kind in AugmentKind::ALL {
            let a = Augmentation::draw(kind, &cfg, w, h, &mut rng);
            let out = a.apply(&img);
            assert_eq!(out, a.apply(&img), "{a:?} is deterministic");
            assert_ne!(out, img, "{a:?} changed nothing");
            match &a {
                Augmentation::MotionBlur { kernel, .. } => {
                    assert!((3..=7).contains(kernel) && kernel % 2 == 1);
                    assert!(edges(&out) < 0.8 * edges(&img), "blur keeps edges: {a:?}");
                }
                Augmentation::BrightnessContrast { brightness, contrast } => {
                    assert!(brightness.abs() <= 0.3 && (contrast - 1.0).abs() <= 0.3);
                    // Per channel value v -> clamp((v - 0.5) c + 0.5 + b), from the definition.
                    let expect_mean = img
                        .pixels()
                        .flat_map(|p| p.0)
                        .map(|v| {
                            ((v as f32 / 255.0 - 0.5) * contrast + 0.5 + brightness).clamp(0.0, 1.0)
                        })
                        .sum::<f32>()
                        / img.len() as f32;
                    assert!((mean(&out) - expect_mean).abs() < 0.01, "{a:?}: mean {}", mean(&out));
                }
                Augmentation::Saturation { factor } => {
                    assert!((factor - 1.0).abs() <= 0.2);
                    let ratio = chroma(&out) / chroma(&img);
                    assert!((ratio - factor).abs() < 0.05, "{a:?}: chroma ratio {ratio}");
                }
                Augmentation::Noise { sigma, .. } => {
                    assert!(*sigma <= 0.1);
                    let diff: Vec<f32> = out
                        .pixels()
                        .zip(img.pixels())
                        .flat_map(|(a, b)| {
                            (0..3).map(move |i| (a.0[i] as f32 - b.0[i] as f32) / 255.0)
                        })
                        .collect();
                    let sd = (diff.iter().map(|d| d * d).sum::<f32>() / diff.len() as f32).sqrt();
                    // Clipping at 0 and 1 takes a little off.
                    assert!(sd > 0.6 * sigma && sd < 1.1 * sigma + 0.01, "{a:?}: residual sd {sd}");
                }
                Augmentation::CameraShake { dx, dy, angle } => {
                    assert!(dx.abs() <= 0.05 * w as f32 && dy.abs() <= 0.05 * h as f32);
                    assert!(angle.abs() <= 4f32.to_radians());
                    // The centre pixel comes from near the centre, moved by the shift.
                    let same = shake(&img, *dx, *dy, 0.0);
                    let (cx, cy) = (w / 2, h / 2);
                    let moved = (cx as f32 + dx).round() as u32;
                    let movedy = (cy as f32 + dy).round() as u32;
                    let a0 = to_f(same.get_pixel(moved.min(w - 1), movedy.min(h - 1)));
                    let b0 = to_f(img.get_pixel(cx, cy));
                    assert!((0..3).all(|i| (a0[i] - b0[i]).abs() < 0.2), "shift moves content");
                }
                Augmentation::Lighting { gx, .. } => {
                    // Left and right halves change brightness in the gradient's direction.
                    let half = |im: &RgbImage, right: bool| {
                        let xs = if right { w / 2..w } else { 0..w / 2 };
                        let mut s = 0.0;
                        for y in 0..h {
                            for x in xs.clone() {
                                s += to_f(im.get_pixel(x, y)).iter().sum::<f32>();
                            }
                        }
                        s
                    };
                    let change = (half(&out, true) / half(&img, true))
                        - (half(&out, false) / half(&img, false));
                    assert!(change * gx > 0.0, "{a:?}: right-left change {change}");
                }
                Augmentation::ColourBlocks { blocks } => {
                    assert!(!blocks.is_empty() && blocks.len() <= 3);
                    let (x, y, _, _, c) = blocks.last().unwrap();
                    assert_eq!(out.get_pixel(*x, *y).0, *c);
                }
                Augmentation::RegionRemoval { x, y, w: rw, h: rh } => {
                    // Outside unchanged; inside filled with colours from its boundary's range.
                    for (px, py, p) in out.enumerate_pixels() {
                        let inside = px >= *x && px < x + rw && py >= *y && py < y + rh;
                        if !inside {
                            assert_eq!(p, img.get_pixel(px, py));
                        }
                    }
                    let mut lo = [255u8; 3];
                    let mut hi = [0u8; 3];
                    for py in y - 1..=y + rh {
                        for px in x - 1..=x + rw {
                            let border = px == x - 1 || py == y - 1 || px == x + rw || py == y + rh;
                            if border && px < w && py < h {
                                let p = img.get_pixel(px, py).0;
                                for i in 0..3 {
                                    lo[i] = lo[i].min(p[i]);
                                    hi[i] = hi[i].max(p[i]);
                                }
                            }
                        }
                    }
                    for py in *y..y + rh {
                        for px in *x..x + rw {
                            let p = out.get_pixel(px, py).0;
                            assert!((0..3).all(|i| p[i] >= lo[i].saturating_sub(1)
                                && p[i] <= hi[i].saturating_add(1)));
                        }
                    }
                }
            }
        }
        // Contrast moves the spread as well as the mean.
        let c = Augmentation::BrightnessContrast { brightness: 0.0, contrast: 1.3 }.apply(&img);
        assert!(std(&c) > 1.15 * std(&img));
    }

    #[test]
    fn augment_is_seeded_and_frames_draw_independently() {
        let img = frame();
        let cfg = AugmentConfig::default();
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut b = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (x1, d1) = augment(&img, &cfg, &mut a);
        let (x2, d2) = augment(&img, &cfg, &mut b);
        assert_eq!((x1, &d1), (x2, &d2));
        // The goal frame draws its own augmentations from the same stream: different ones.
        let (_, goal) = augment(&img, &cfg, &mut a);
        assert_ne!(d1, goal);
        let all = AugmentConfig { probability: 1.0, ..cfg };
        assert_eq!(augment(&img, &all, &mut a).1.len(), 8);
        let none = AugmentConfig { probability: 0.0, ..AugmentConfig::default() };
        assert_eq!(augment(&img, &none, &mut a), (img.clone(), Vec::new()));
    }
}
