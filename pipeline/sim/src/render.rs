//! The egocentric RGB camera: a column ray caster (walls through the grid, objects as
//! analytic boxes with category-specific silhouettes and patterns, textured floors and
//! ceilings). Pure integer/float arithmetic with hash noise: the same scene, pose and
//! lighting seed give the same bytes.

use serde::{Deserialize, Serialize};

use crate::geometry::{Grid, floor_fast, fract_euclid};
use crate::scene::{Object, Scene};
use crate::vocab::{FloorStyle, Shape, WallStyle};

/// Camera and lighting settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view, degrees (the paper's robot: 120).
    pub fov_deg: f32,
    /// Camera height, metres (the paper's robot: 0.6).
    pub height_m: f32,
    pub ceiling_m: f32,
    /// Per-room brightness variation in [0, 1): 0 renders every room at its base light.
    pub lighting_jitter: f32,
    /// Seed of the lighting variation.
    pub lighting_seed: u64,
    /// Furthest distance drawn, metres.
    pub max_dist: f32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width: 128,
            height: 96,
            fov_deg: 120.0,
            height_m: 0.6,
            ceiling_m: 2.5,
            lighting_jitter: 0.0,
            lighting_seed: 0,
            max_dist: 30.0,
        }
    }
}

/// An RGB frame, row-major, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

impl Frame {
    pub fn to_image(&self) -> image::RgbImage {
        image::RgbImage::from_raw(self.width, self.height, self.rgb.clone()).unwrap_or_default()
    }

    pub fn encode(&self, format: image::ImageFormat) -> Result<Vec<u8>, image::ImageError> {
        let mut out = std::io::Cursor::new(Vec::new());
        self.to_image().write_to(&mut out, format)?;
        Ok(out.into_inner())
    }

    pub fn to_png(&self) -> Result<Vec<u8>, image::ImageError> {
        self.encode(image::ImageFormat::Png)
    }

    pub fn to_jpeg(&self) -> Result<Vec<u8>, image::ImageError> {
        self.encode(image::ImageFormat::Jpeg)
    }
}

/// One object seen in a frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VisibleObject {
    pub id: String,
    pub category: String,
    pub colour: String,
    pub size: String,
    /// Share of the frame's pixels it covers.
    pub pixel_share: f32,
    /// Nearest visible distance, metres.
    pub distance: f32,
    /// Mean column of its pixels, 0 (left edge) to 1 (right edge).
    pub centre_x: f32,
    pub room: String,
    /// Share of each 16 x 16 pixel cell it covers, row-major from the top left
    /// (`(width / 16) x (height / 16)` cells): where in the frame it is.
    pub cell_share: Vec<f32>,
}

/// Side of the cells of [`VisibleObject::cell_share`], pixels (the feature grid's cells).
pub const META_CELL_PX: usize = 16;

/// What a frame shows, from the renderer's ground truth (for the built-in captioner only).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RenderMeta {
    /// Room the camera is in.
    pub room: String,
    /// That room's kind ("kitchen", "living room"...).
    pub room_kind: String,
    /// Visible objects, largest pixel share first.
    pub objects: Vec<VisibleObject>,
    /// Share of pixels showing a window.
    pub window_share: f32,
}

fn hash2(a: i32, b: i32, seed: u32) -> u32 {
    let mut h = (a as u32).wrapping_mul(0x9E37_79B1)
        ^ (b as u32).wrapping_mul(0x85EB_CA77)
        ^ seed.wrapping_mul(0xC2B2_AE3D);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297A_2D39);
    h ^ (h >> 15)
}

/// Deterministic noise in [0, 1).
fn noise(a: i32, b: i32, seed: u32) -> f32 {
    (hash2(a, b, seed) >> 8) as f32 / (1u32 << 24) as f32
}

fn scale(c: [u8; 3], f: f32) -> [u8; 3] {
    [
        (c[0] as f32 * f).clamp(0.0, 255.0) as u8,
        (c[1] as f32 * f).clamp(0.0, 255.0) as u8,
        (c[2] as f32 * f).clamp(0.0, 255.0) as u8,
    ]
}

fn mix(a: [u8; 3], b: [u8; 3], t: f32) -> [u8; 3] {
    let m = |x: u8, y: u8| (x as f32 * (1.0 - t) + y as f32 * t) as u8;
    [m(a[0], b[0]), m(a[1], b[1]), m(a[2], b[2])]
}

const DARK: [u8; 3] = [35, 32, 30];
const GLASS: [u8; 3] = [170, 210, 235];

fn wall_texture(style: WallStyle, base: [u8; 3], along: f32, z: f32) -> [u8; 3] {
    if z < 0.1 {
        return scale(base, 0.55); // baseboard
    }
    match style {
        WallStyle::Paint => {
            scale(base, 0.96 + 0.04 * noise((along * 20.0) as i32, (z * 20.0) as i32, 3))
        }
        WallStyle::Stripes => {
            if fract_euclid(along * 4.0) < 0.5 {
                base
            } else {
                scale(base, 0.85)
            }
        }
        WallStyle::Tiles => {
            let (u, v) = (fract_euclid(along * 5.0), fract_euclid(z * 5.0));
            if u < 0.06 || v < 0.06 { scale(base, 0.7) } else { base }
        }
        WallStyle::Wallpaper => {
            let (u, v) = (fract_euclid(along * 6.0) - 0.5, fract_euclid(z * 6.0) - 0.5);
            if u * u + v * v < 0.04 { scale(base, 0.75) } else { base }
        }
        WallStyle::Wood => {
            let plank = floor_fast(along * 6.0) as i32;
            let f = 0.85 + 0.15 * noise(plank, 0, 7);
            if fract_euclid(along * 6.0) < 0.05 { scale(base, 0.6) } else { scale(base, f) }
        }
    }
}

fn floor_texture(style: FloorStyle, base: [u8; 3], x: f32, y: f32) -> [u8; 3] {
    match style {
        FloorStyle::Planks => {
            let row = floor_fast(y * 5.0) as i32;
            let offset = noise(row, 1, 11) * 2.0;
            let col = floor_fast((x + offset) * 1.0) as i32;
            let f = 0.85 + 0.2 * noise(row, col, 13);
            if fract_euclid(y * 5.0) < 0.06 { scale(base, 0.6) } else { scale(base, f) }
        }
        FloorStyle::Tiles => {
            let (i, j) = (floor_fast(x * 2.5) as i32, floor_fast(y * 2.5) as i32);
            let (u, v) = (fract_euclid(x * 2.5), fract_euclid(y * 2.5));
            if u < 0.04 || v < 0.04 {
                scale(base, 0.6)
            } else if (i + j) % 2 == 0 {
                base
            } else {
                scale(base, 0.88)
            }
        }
        FloorStyle::Carpet => {
            scale(base, 0.9 + 0.15 * noise((x * 30.0) as i32, (y * 30.0) as i32, 17))
        }
        FloorStyle::Concrete => {
            scale(base, 0.92 + 0.1 * noise((x * 8.0) as i32, (y * 8.0) as i32, 19))
        }
    }
}

/// The silhouette and pattern of a shape at face coordinate `u` in [0, 1] and height `v` in
/// [0, 1]; `None` where the object is see-through (between legs).
fn profile(o: &Object, u: f32, v: f32) -> Option<[u8; 3]> {
    let c = o.rgb;
    let edge = !(0.03..=0.97).contains(&u);
    Some(match o.category.shape {
        Shape::Box => {
            // Doors and drawers: dark seams every third of the height, a handle.
            if edge || fract_euclid(v * 3.0) < 0.04 {
                scale(c, 0.7)
            } else if (0.85..0.9).contains(&u) && (0.45..0.6).contains(&v) {
                [90, 90, 95]
            } else {
                c
            }
        }
        Shape::Table => {
            if v > 0.88 {
                scale(c, if v > 0.97 { 1.1 } else { 0.9 })
            } else if !(0.08..=0.92).contains(&u) {
                scale(c, 0.8)
            } else {
                return None;
            }
        }
        Shape::Chair => {
            if (0.45..0.55).contains(&v) {
                c
            } else if v >= 0.55 && (0.1..0.9).contains(&u) {
                scale(c, 0.85)
            } else if v < 0.45 && !(0.1..=0.9).contains(&u) {
                DARK
            } else {
                return None;
            }
        }
        Shape::Sofa => {
            let arm = !(0.1..=0.9).contains(&u);
            if v < 0.12 {
                DARK
            } else if v < 0.55 || (arm && v < 0.75) {
                if fract_euclid(u * 3.0) < 0.02 { scale(c, 0.75) } else { c }
            } else if !arm {
                scale(c, 0.85)
            } else {
                return None;
            }
        }
        Shape::Bed => {
            if v < 0.15 {
                DARK
            } else if v < 0.7 {
                c
            } else if (0.15..0.45).contains(&u) || (0.55..0.85).contains(&u) {
                [240, 240, 240] // pillows
            } else {
                scale(c, 0.8)
            }
        }
        Shape::Plant => {
            if v < 0.3 {
                if (0.3..0.7).contains(&u) { [170, 90, 55] } else { return None }
            } else {
                let (du, dv) = (u - 0.5, (v - 0.65) / 0.35);
                if du * du / 0.25 + dv * dv < 1.0 {
                    scale(c, 0.75 + 0.35 * noise((u * 12.0) as i32, (v * 12.0) as i32, 23))
                } else {
                    return None;
                }
            }
        }
        Shape::Lamp => {
            if v > 0.75 {
                let w = 0.2 + (v - 0.75) * 1.2;
                if (u - 0.5).abs() < w { scale(c, 1.1) } else { return None }
            } else if (0.45..0.55).contains(&u) || (v < 0.05 && (0.25..0.75).contains(&u)) {
                DARK
            } else {
                return None;
            }
        }
        Shape::Screen => {
            if v > 0.35 {
                if edge || v > 0.96 { [20, 20, 20] } else { mix([25, 30, 45], c, 0.15) }
            } else if (0.4..0.6).contains(&u) {
                [60, 60, 60]
            } else {
                return None;
            }
        }
        Shape::Shelves => {
            if edge || fract_euclid(v * 5.0) < 0.08 {
                c
            } else {
                let book = floor_fast(u * 24.0) as i32;
                let shelf = floor_fast(v * 5.0) as i32;
                let k = hash2(book, shelf, 29) % 5;
                [[150, 40, 40], [40, 90, 150], [200, 170, 60], [50, 120, 60], [230, 230, 220]]
                    [k as usize]
            }
        }
        Shape::Drum => {
            let (du, dv) = (u - 0.5, (v - 0.5) * 0.9);
            let r2 = du * du + dv * dv;
            if r2 < 0.06 {
                [70, 80, 95]
            } else if r2 < 0.08 {
                [160, 160, 165]
            } else if v > 0.9 {
                scale(c, 0.85)
            } else {
                c
            }
        }
        Shape::Bowl => {
            if v > 0.6 {
                c
            } else if (0.3..0.7).contains(&u) {
                scale(c, 0.9)
            } else {
                return None;
            }
        }
        Shape::Tub => {
            if v > 0.85 {
                scale(c, 1.05)
            } else {
                c
            }
        }
        Shape::Flat => c,
    })
}

/// Renders one frame from pose (x, y, yaw), and optionally what it shows.
pub fn render(
    scene: &Scene,
    grid: &Grid,
    cam: &CameraConfig,
    pose: [f32; 3],
    meta: bool,
) -> (Frame, Option<RenderMeta>) {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut rgb = vec![0u8; w * h * 3];
    let mut owner = if meta { vec![u16::MAX; w * h] } else { Vec::new() };
    let mut nearest = vec![f32::INFINITY; scene.objects.len()];
    let mut window_px = 0usize;
    let f = (w as f32 / 2.0) / (cam.fov_deg.to_radians() / 2.0).tan();
    let horizon = h as f32 / 2.0;
    let light: Vec<f32> = (0..scene.rooms.len())
        .map(|r| {
            1.0 + cam.lighting_jitter * (2.0 * noise(r as i32, 0, cam.lighting_seed as u32) - 1.0)
        })
        .collect();
    // A room's light at distance `d`: every surface's shading factor.
    let light_at = |d: f32, room: usize| light.get(room).copied().unwrap_or(1.0) / (1.0 + 0.06 * d);
    let shade = |c: [u8; 3], d: f32, room: usize| scale(c, light_at(d, room));
    // The floor's and ceiling's distance along the view axis per row, before the division by
    // the column's cos(offset): the same division in the same order as per pixel, done once
    // per row (a row above the horizon has no floor, one below it no ceiling).
    let rows: Vec<f32> = (0..h).map(|row| row as f32 + 0.5).collect();
    let ceiling_axis: Vec<f32> =
        rows.iter().map(|r| (cam.ceiling_m - cam.height_m) * f / (horizon - r)).collect();
    let floor_axis: Vec<f32> = rows.iter().map(|r| cam.height_m * f / (r - horizon)).collect();
    let [x, y, yaw] = pose;
    let cam_room = scene.room_at(x, y).unwrap_or(0);
    // Object candidates once per frame: everything but what is behind a wall is tested per column.
    let objs: Vec<usize> = (0..scene.objects.len()).collect();
    let mut hits: Vec<(f32, f32, f32, usize)> = Vec::with_capacity(objs.len());
    for col in 0..w {
        let offset = ((w as f32 / 2.0 - col as f32 - 0.5) / f).atan();
        let angle = yaw + offset;
        let (dx, dy) = (angle.cos(), angle.sin());
        let cos_off = offset.cos();
        let wall = grid.cast(x, y, angle, cam.max_dist);
        let wall_perp = wall.dist * cos_off;
        let wall_top =
            (horizon - f * (cam.ceiling_m - cam.height_m) / wall_perp.max(1e-3)).max(0.0);
        let wall_bottom = (horizon + f * cam.height_m / wall_perp.max(1e-3)).min(h as f32);
        // Rows [0, top) are ceiling, [top, bottom) wall, [bottom, h) floor.
        let top = rows.iter().take_while(|r| **r < wall_top).count();
        let bottom = top + rows[top..].iter().take_while(|r| **r < wall_bottom).count();
        for (row, axis) in ceiling_axis[..top].iter().enumerate() {
            let d = axis / cos_off;
            let (cx, cy) = (x + dx * d, y + dy * d);
            let room = grid.cell_of(cx, cy).map_or(cam_room, |i| grid.room[i] as usize);
            let c = shade(
                scale(
                    [235, 232, 225],
                    0.97 + 0.03 * noise((cx * 4.0) as i32, (cy * 4.0) as i32, 31),
                ),
                d,
                room,
            );
            let px = (row * w + col) * 3;
            rgb[px..px + 3].copy_from_slice(&c);
        }
        // The wall's room, style and shading are the column's.
        let wall_room = (wall.room as usize).min(scene.rooms.len() - 1);
        let wall_kind = scene.rooms[wall_room].kind;
        let wall_light = light_at(wall.dist, wall_room);
        for (row, r) in rows.iter().enumerate().take(bottom).skip(top) {
            let z = cam.height_m + (horizon - r) * wall_perp / f;
            let mut c = if wall.window && (0.8..2.1).contains(&z) {
                if meta {
                    window_px += 1;
                }
                if fract_euclid(wall.along * 2.0) < 0.04 { [240, 240, 240] } else { GLASS }
            } else {
                wall_texture(wall_kind.wall, wall_kind.wall_rgb, wall.along, z)
            };
            if wall.x_side {
                c = scale(c, 0.85);
            }
            let px = (row * w + col) * 3;
            rgb[px..px + 3].copy_from_slice(&scale(c, wall_light));
        }
        for (row, axis) in floor_axis.iter().enumerate().skip(bottom) {
            let d = axis / cos_off;
            let (fx, fy) = (x + dx * d, y + dy * d);
            let room = grid
                .cell_of(fx, fy)
                .map(|i| grid.room[i] as usize)
                .filter(|r| *r < scene.rooms.len())
                .unwrap_or(cam_room);
            let k = scene.rooms[room].kind;
            let c = shade(floor_texture(k.floor, k.floor_rgb, fx, fy), d, room);
            let px = (row * w + col) * 3;
            rgb[px..px + 3].copy_from_slice(&c);
        }
        // Objects in front of the wall, far to near.
        hits.clear();
        let inverse = inverse_direction(dx, dy);
        for &k in &objs {
            let o = &scene.objects[k];
            let (tmin, tmax, face_x) = match slab_inv(x, y, inverse, o) {
                Some(t) => t,
                None => continue,
            };
            if tmin >= wall.dist || tmax <= 0.0 {
                continue;
            }
            let t_in = tmin.max(0.05);
            let along = if face_x {
                y + dy * t_in - (o.y - o.half[1])
            } else {
                x + dx * t_in - (o.x - o.half[0])
            };
            let width = if face_x { 2.0 * o.half[1] } else { 2.0 * o.half[0] };
            hits.push((t_in, tmax.min(wall.dist), (along / width).clamp(0.0, 1.0), k));
        }
        hits.sort_by(|a, b| b.0.total_cmp(&a.0));
        for &(t_in, t_out, u, k) in &hits {
            let o = &scene.objects[k];
            let d_in = t_in * cos_off;
            let d_out = t_out * cos_off;
            let top_front = horizon - f * (o.height - cam.height_m) / d_in;
            let bottom = (horizon + f * cam.height_m / d_in).min(h as f32);
            // The top surface is visible between its front and back edges when below the eye.
            let top_back = if o.height < cam.height_m {
                horizon - f * (o.height - cam.height_m) / d_out
            } else {
                top_front
            };
            let start = top_back.min(top_front).max(0.0) as usize;
            for row in start..bottom.max(0.0) as usize {
                let r = row as f32 + 0.5;
                let c = if r < top_front {
                    if o.category.shape == Shape::Table
                        || o.category.shape == Shape::Flat
                        || o.category.shape == Shape::Bed
                        || o.category.shape == Shape::Tub
                        || o.category.shape == Shape::Box
                    {
                        Some(scale(o.rgb, if o.category.shape == Shape::Tub { 0.6 } else { 1.08 }))
                    } else {
                        None
                    }
                } else {
                    let z = cam.height_m + (horizon - r) * d_in / f;
                    profile(o, u, (z / o.height).clamp(0.0, 1.0))
                };
                if let Some(c) = c {
                    let px = (row * w + col) * 3;
                    rgb[px..px + 3].copy_from_slice(&shade(c, t_in, o.room));
                    if meta {
                        owner[row * w + col] = k as u16;
                        nearest[k] = nearest[k].min(t_in);
                    }
                }
            }
        }
    }
    let frame = Frame { width: cam.width, height: cam.height, rgb };
    if !meta {
        return (frame, None);
    }
    let mut counts = vec![0usize; scene.objects.len()];
    let mut column_sum = vec![0usize; scene.objects.len()];
    let (gw, gh) = (w / META_CELL_PX, h / META_CELL_PX);
    let mut cells: std::collections::BTreeMap<usize, Vec<f32>> = Default::default();
    let per_cell = (META_CELL_PX * META_CELL_PX) as f32;
    for (px, o) in owner.iter().enumerate().filter(|(_, o)| **o != u16::MAX) {
        counts[*o as usize] += 1;
        column_sum[*o as usize] += px % w;
        let (cx, cy) = ((px % w) / META_CELL_PX, (px / w) / META_CELL_PX);
        if cx < gw && cy < gh {
            cells.entry(*o as usize).or_insert_with(|| vec![0.0; gw * gh])[cy * gw + cx] +=
                1.0 / per_cell;
        }
    }
    let total = (w * h) as f32;
    let mut objects: Vec<VisibleObject> = counts
        .iter()
        .enumerate()
        .filter(|(_, n)| **n > 0)
        .map(|(k, n)| {
            let o = &scene.objects[k];
            VisibleObject {
                id: o.id.clone(),
                category: o.category.name.to_string(),
                colour: o.colour_name.clone(),
                size: o.size_name.clone(),
                pixel_share: *n as f32 / total,
                distance: nearest[k],
                centre_x: (column_sum[k] as f32 / *n as f32 + 0.5) / w as f32,
                room: scene.rooms[o.room].name.clone(),
                cell_share: cells.remove(&k).unwrap_or_else(|| vec![0.0; gw * gh]),
            }
        })
        .collect();
    objects.sort_by(|a, b| b.pixel_share.total_cmp(&a.pixel_share).then(a.id.cmp(&b.id)));
    let meta = RenderMeta {
        room: scene.rooms[cam_room].name.clone(),
        room_kind: scene.rooms[cam_room].kind.name.to_string(),
        objects,
        window_share: window_px as f32 / total,
    };
    (frame, Some(meta))
}

/// Ray against an object's footprint box: (t_enter, t_exit, entered through an x face).
fn slab(x: f32, y: f32, dx: f32, dy: f32, o: &Object) -> Option<(f32, f32, bool)> {
    slab_inv(x, y, inverse_direction(dx, dy), o)
}

/// 1 / the ray direction's components (an infinity of the component's sign near zero): once
/// per ray, not once per object.
fn inverse_direction(dx: f32, dy: f32) -> (f32, f32) {
    let inv = |d: f32| if d.abs() < 1e-9 { f32::INFINITY.copysign(d) } else { 1.0 / d };
    (inv(dx), inv(dy))
}

/// [`slab`] with the direction's inverse computed already.
fn slab_inv(x: f32, y: f32, (ix, iy): (f32, f32), o: &Object) -> Option<(f32, f32, bool)> {
    let (x0, x1) = (o.x - o.half[0], o.x + o.half[0]);
    let (y0, y1) = (o.y - o.half[1], o.y + o.half[1]);
    let (mut tx0, mut tx1) = ((x0 - x) * ix, (x1 - x) * ix);
    if tx0 > tx1 {
        std::mem::swap(&mut tx0, &mut tx1);
    }
    let (mut ty0, mut ty1) = ((y0 - y) * iy, (y1 - y) * iy);
    if ty0 > ty1 {
        std::mem::swap(&mut ty0, &mut ty1);
    }
    if !(tx0.is_finite() || ty0.is_finite()) {
        return None;
    }
    let tmin = tx0.max(ty0);
    let tmax = tx1.min(ty1);
    if tmax < tmin || tmax <= 0.0 || tmin.is_nan() {
        return None;
    }
    Some((tmin, tmax, tx0 > ty0))
}

/// The range (metres, along the ray) to the first wall, window or obstacle object for
/// `columns` evenly spaced image columns of the camera at `pose`, left to right, at most
/// `cam.max_dist`: what a planar laser scanner at the camera would read over the field of
/// view. Rugs are not obstacles.
pub fn range_scan(
    scene: &Scene,
    grid: &Grid,
    cam: &CameraConfig,
    pose: [f32; 3],
    columns: usize,
) -> Vec<f32> {
    let w = cam.width as f32;
    let f = (w / 2.0) / (cam.fov_deg.to_radians() / 2.0).tan();
    let [x, y, yaw] = pose;
    (0..columns)
        .map(|i| {
            // The centre of the i-th of `columns` equal bands of the image.
            let col = (i as f32 + 0.5) * w / columns as f32;
            let angle = yaw + ((w / 2.0 - col) / f).atan();
            let (dx, dy) = (angle.cos(), angle.sin());
            let wall = grid.cast(x, y, angle, cam.max_dist).dist;
            scene
                .objects
                .iter()
                .filter(|o| o.category.shape != Shape::Flat)
                .filter_map(|o| slab(x, y, dx, dy, o).map(|(tmin, _, _)| tmin.max(0.0)))
                .fold(wall, f32::min)
        })
        .collect()
}
