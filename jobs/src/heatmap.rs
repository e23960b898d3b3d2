//! Exploration heatmaps: where a run's frames were taken, over the scene's plan, at four
//! stages of the run (its episodes split into quarters by index), as in the paper's figure.

use std::path::Path;

use alldaynav_lake::{Lake, Scan};
use alldaynav_sim::{SimConfig, Simulator};
use arrow_array::cast::AsArray;
use arrow_array::types::Float32Type;
use image::{Rgb, RgbImage};

use crate::JobError;
use crate::files::io_error;

/// Pixels per grid cell.
const SCALE: u32 = 3;

/// Writes `heatmap_stage{1..4}.png` into `out`; returns (file name, episodes, frames) per
/// stage.
pub async fn write_stage_heatmaps(
    lake: &Lake,
    run_id: &str,
    scene: &str,
    out: &Path,
) -> Result<Vec<(String, String, usize)>, JobError> {
    let sim = Simulator::new(alldaynav_sim::scenes::load(scene)?, SimConfig::default())?;
    let esc = alldaynav_lake::sql_string(run_id);
    let batches = lake
        .scan(
            "observations",
            None,
            &Scan::default()
                .filter(format!("run_id = {esc} AND step >= 0 AND pose_x IS NOT NULL"))
                .columns(&["episode_id", "pose_x", "pose_y"]),
        )
        .await?;
    let mut points: Vec<(u32, f32, f32)> = Vec::new();
    for b in &batches {
        let ids = b.column(0).as_string::<i32>();
        let (x, y) =
            (b.column(1).as_primitive::<Float32Type>(), b.column(2).as_primitive::<Float32Type>());
        for i in 0..b.num_rows() {
            let ep = crate::sim_episodes::episode_index(ids.value(i));
            if let Some(ep) = ep {
                points.push((ep, x.value(i), y.value(i)));
            }
        }
    }
    let last = points.iter().map(|p| p.0).max().unwrap_or(0) + 1;
    let mut written = Vec::new();
    for stage in 0..4u32 {
        let (lo, hi) = (last * stage / 4, last * (stage + 1) / 4);
        let grid = sim.grid();
        let mut counts = vec![0u32; grid.w * grid.h];
        let mut frames = 0;
        for (_, x, y) in points.iter().filter(|p| p.0 >= lo && p.0 < hi.max(lo + 1)) {
            if let Some(c) = grid.cell_of(*x, *y) {
                counts[c] += 1;
                frames += 1;
            }
        }
        let max = counts.iter().copied().max().unwrap_or(0).max(1) as f32;
        let mut img = RgbImage::new(grid.w as u32 * SCALE, grid.h as u32 * SCALE);
        for (c, &n) in counts.iter().enumerate() {
            let base = if grid.passable[c] { Rgb([235, 235, 235]) } else { Rgb([70, 70, 70]) };
            let px = if n > 0 {
                // Log scale, yellow (few) to red (many).
                let t = ((n as f32).ln_1p() / max.ln_1p()).clamp(0.0, 1.0);
                Rgb([255, (220.0 * (1.0 - t)) as u8, 0])
            } else {
                base
            };
            let (i, j) = ((c % grid.w) as u32, (c / grid.w) as u32);
            // Image rows go down, the plan's y goes up.
            let row = grid.h as u32 - 1 - j;
            for dx in 0..SCALE {
                for dy in 0..SCALE {
                    img.put_pixel(i * SCALE + dx, row * SCALE + dy, px);
                }
            }
        }
        let name = format!("heatmap_stage{}.png", stage + 1);
        let path = out.join(&name);
        img.save(&path).map_err(|e| io_error(&path, std::io::Error::other(e)))?;
        written.push((name, format!("episodes {lo}..{}", hi.max(lo + 1) - 1), frames));
    }
    Ok(written)
}
