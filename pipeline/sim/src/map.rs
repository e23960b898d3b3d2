//! Top-down maps of a scene, optionally with a trajectory, a start and a goal.

use image::{Rgb, RgbImage};

use crate::geometry::{Cell, Grid};
use crate::scene::Scene;

/// Pixels per grid cell in maps.
const PX: u32 = 2;

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, Rgb(c));
    }
}

fn to_px(grid: &Grid, p: [f32; 2]) -> (i64, i64) {
    let x = ((p[0] - grid.origin[0]) / crate::geometry::CELL * PX as f32) as i64;
    let y = ((grid.h as f32 - (p[1] - grid.origin[1]) / crate::geometry::CELL) * PX as f32) as i64;
    (x, y)
}

fn line(img: &mut RgbImage, a: (i64, i64), b: (i64, i64), c: [u8; 3]) {
    let n = (b.0 - a.0).abs().max((b.1 - a.1).abs()).max(1);
    for k in 0..=n {
        let x = a.0 + (b.0 - a.0) * k / n;
        let y = a.1 + (b.1 - a.1) * k / n;
        for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
            put(img, x + dx, y + dy, c);
        }
    }
}

fn disc(img: &mut RgbImage, p: (i64, i64), r: i64, c: [u8; 3]) {
    for dy in -r..=r {
        for dx in -r..=r {
            if dx * dx + dy * dy <= r * r {
                put(img, p.0 + dx, p.1 + dy, c);
            }
        }
    }
}

/// Renders the map: floors tinted by room kind, walls black, windows blue, objects in their
/// colour, unreachable free space hatched grey; then the trajectory (red), start (green) and
/// goal (blue, with its heading).
pub fn top_down(
    scene: &Scene,
    grid: &Grid,
    trajectory: &[[f32; 3]],
    goal: Option<[f32; 3]>,
) -> RgbImage {
    let mut img = RgbImage::new(grid.w as u32 * PX, grid.h as u32 * PX);
    for j in 0..grid.h {
        for i in 0..grid.w {
            let idx = j * grid.w + i;
            let c = match grid.cells[idx] {
                Cell::Wall => [20, 20, 20],
                Cell::Window => [80, 150, 230],
                Cell::Void => [255, 255, 255],
                Cell::Object(k) => scene.objects[k as usize].rgb,
                Cell::Free => {
                    let room = grid.room[idx] as usize;
                    let base = scene.rooms.get(room).map_or([200, 200, 200], |r| r.kind.floor_rgb);
                    let lift = |v: u8| (v as u16 + (255 - v as u16) * 3 / 5) as u8;
                    let c = [lift(base[0]), lift(base[1]), lift(base[2])];
                    if grid.passable[idx] || (i + j) % 3 != 0 { c } else { [170, 170, 170] }
                }
            };
            for dy in 0..PX {
                for dx in 0..PX {
                    img.put_pixel(i as u32 * PX + dx, (grid.h - 1 - j) as u32 * PX + dy, Rgb(c));
                }
            }
        }
    }
    for w in trajectory.windows(2) {
        line(
            &mut img,
            to_px(grid, [w[0][0], w[0][1]]),
            to_px(grid, [w[1][0], w[1][1]]),
            [220, 30, 30],
        );
    }
    if let Some(s) = trajectory.first() {
        disc(&mut img, to_px(grid, [s[0], s[1]]), 5, [30, 170, 50]);
    }
    if let Some(g) = goal {
        let p = to_px(grid, [g[0], g[1]]);
        disc(&mut img, p, 5, [40, 60, 220]);
        let tip = to_px(grid, [g[0] + 0.5 * g[2].cos(), g[1] + 0.5 * g[2].sin()]);
        line(&mut img, p, tip, [40, 60, 220]);
    }
    img
}
