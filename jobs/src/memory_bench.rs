//! `alldaynav bench memory-lookup`: the memory update's nearest-entry lookup at growing
//! memory sizes, on synthetic vectors, in every way it can be answered: a LanceDB vector
//! search on the `memory` table (top 1 by cosine), exact and through the IVF index; the
//! update's in-process mirror of the table ([`crate::memory_mirror`], up to the size where
//! the update keeps one); and, as the reference, a plain in-process brute force over the
//! same unit vectors. With `export_dir` it also writes the vectors and queries as raw
//! little-endian f32 files, for the numpy peer (`scripts/bench/memory_lookup_numpy.py`).
//!
//! The vectors imitate a memory's: entries come in groups (views of one place) around
//! random unit centres, and each query is a revisit, a noisy copy of a stored entry. Rows
//! carry no image (the lookup reads only the vector column and the winner's row).

use std::time::Instant;

use alldaynav_lake::{Lake, LakeOptions, WriteContext};
use alldaynav_schemas::{Embedding, MemoryRow, TimestampMicros};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::JobError;

/// Every knob of the benchmark.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LookupBenchConfig {
    pub sizes: Vec<usize>,
    /// Timed lookups per size and mode (after 5 untimed ones).
    pub queries: usize,
    pub dim: usize,
    /// Entries per place (group of similar vectors).
    pub views_per_place: usize,
    pub seed: u64,
    /// Write `vectors-N.f32` and `queries-N.f32` (row-major, `dim` floats a row) here.
    pub export_dir: Option<std::path::PathBuf>,
}

impl Default for LookupBenchConfig {
    fn default() -> Self {
        Self {
            sizes: vec![1_000, 10_000, 100_000, 1_000_000],
            queries: 100,
            dim: alldaynav_schemas::DEFAULT_EMBEDDING_DIM as usize,
            views_per_place: 8,
            seed: 5,
            export_dir: None,
        }
    }
}

/// Latencies of one size and mode.
#[derive(Debug, Clone, Serialize)]
pub struct LookupFigures {
    pub entries: usize,
    pub mode: &'static str,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub mean_ms: f64,
    /// Share of queries whose top 1 equals the exact search's (1 for exact).
    pub agreement: f64,
    /// Seconds to build the index (indexed), to load the mirror from the lake (mirror).
    pub build_s: Option<f64>,
}

fn figures(
    entries: usize,
    mode: &'static str,
    mut times: Vec<f64>,
    agreement: f64,
    build_s: Option<f64>,
) -> LookupFigures {
    times.sort_by(f64::total_cmp);
    let mean_ms = times.iter().sum::<f64>() / times.len().max(1) as f64;
    LookupFigures {
        entries,
        mode,
        p50_ms: percentile(&times, 0.5),
        p99_ms: percentile(&times, 0.99),
        mean_ms,
        agreement,
        build_s,
    }
}

fn write_f32(path: &std::path::Path, rows: &[Vec<f32>]) -> Result<(), JobError> {
    let bytes: Vec<u8> = rows.iter().flatten().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(path, bytes).map_err(|e| crate::files::io_error(path, e))
}

fn unit(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
}

fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    // Box-Muller; rand_distr is not a dependency for one normal draw.
    let u: f32 = rng.random_range(f32::EPSILON..1.0);
    let v: f32 = rng.random_range(0.0..1.0);
    (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
}

/// `n` entry vectors: groups of `views` around random centres (noise 0.35 per axis before
/// normalising: views of one place at cosine about 0.9 to each other).
pub fn synthetic_vectors(n: usize, dim: usize, views: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        let mut centre: Vec<f32> = (0..dim).map(|_| gaussian(&mut rng)).collect();
        unit(&mut centre);
        for _ in 0..views.max(1) {
            if out.len() == n {
                break;
            }
            let s = 0.35 / (dim as f32).sqrt();
            let mut v: Vec<f32> = centre.iter().map(|c| c + s * gaussian(&mut rng)).collect();
            unit(&mut v);
            out.push(v);
        }
    }
    out
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

async fn top1(lake: &Lake, q: &[f32], use_index: bool) -> Result<String, JobError> {
    let hits = lake
        .nearest_columns("memory", "embedding", q, 1, None, use_index, None, Some(&["entry_id"]))
        .await
        .map_err(JobError::Lake)?;
    let id = hits
        .iter()
        .find(|b| b.num_rows() > 0)
        .and_then(|b| b.column_by_name("entry_id"))
        .and_then(|c| {
            use arrow_array::cast::AsArray;
            c.as_string_opt::<i32>().map(|s| s.value(0).to_string())
        })
        .unwrap_or_default();
    Ok(id)
}

/// Runs the benchmark, one scratch lake per size under `dir`.
pub async fn run(
    cfg: &LookupBenchConfig,
    dir: &std::path::Path,
) -> Result<Vec<LookupFigures>, JobError> {
    let mut out = Vec::new();
    for &n in &cfg.sizes {
        let uri = dir.join(format!("lookup-{n}"));
        let _ = std::fs::remove_dir_all(&uri);
        let uri = uri.to_string_lossy().to_string();
        let lake = Lake::create(&uri, LakeOptions::default()).await.map_err(JobError::Lake)?;
        let vectors = synthetic_vectors(n, cfg.dim, cfg.views_per_place, cfg.seed);
        let ctx = WriteContext::new("bench_memory_lookup", "bench");
        let loading = Instant::now();
        for (c, chunk) in vectors.chunks(100_000).enumerate() {
            let rows: Vec<MemoryRow> = chunk
                .iter()
                .enumerate()
                .map(|(i, v)| {
                    let k = c * 100_000 + i;
                    MemoryRow {
                        entry_id: format!("mem-{k:08}"),
                        image: Vec::new(),
                        image_format: "none".into(),
                        caption: String::new(),
                        timestamp: TimestampMicros(k as i64),
                        embedding: Embedding(v.clone()),
                        caption_embedding: Embedding(v.clone()),
                        pose_x: None,
                        pose_y: None,
                        pose_yaw: None,
                        source_obs_id: format!("obs-{k:08}"),
                        revision: 0,
                    }
                })
                .collect();
            lake.append(&rows, &ctx).await.map_err(JobError::Lake)?;
        }
        tracing::info!(entries = n, secs = loading.elapsed().as_secs_f64(), "memory loaded");
        // Revisits: a stored entry seen again with a little noise.
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x9e37);
        let queries: Vec<Vec<f32>> = (0..cfg.queries + 5)
            .map(|_| {
                let base = &vectors[rng.random_range(0..n)];
                let s = 0.2 / (cfg.dim as f32).sqrt();
                let mut q: Vec<f32> = base.iter().map(|x| x + s * gaussian(&mut rng)).collect();
                unit(&mut q);
                q
            })
            .collect();
        if let Some(d) = &cfg.export_dir {
            std::fs::create_dir_all(d).map_err(|e| crate::files::io_error(d, e))?;
            write_f32(&d.join(format!("vectors-{n}.f32")), &vectors)?;
            write_f32(&d.join(format!("queries-{n}.f32")), &queries[5..])?;
        }
        let mut exact_ids = Vec::new();
        for (mode, use_index) in [("exact", false), ("mirror", false), ("indexed", true)] {
            if mode == "mirror" {
                if n as u64 >= crate::memory_mirror::MIRROR_MAX_ENTRIES {
                    continue;
                }
                out.push(mirror_figures(&lake, &queries, &exact_ids).await?);
                out.push(brute_force_figures(&vectors, cfg.dim, &queries, &exact_ids));
                continue;
            }
            let build_s = if use_index {
                let t = Instant::now();
                lake.create_vector_index("memory", "embedding", &ctx)
                    .await
                    .map_err(JobError::Lake)?;
                Some(t.elapsed().as_secs_f64())
            } else {
                None
            };
            let mut times = Vec::new();
            let mut agree = 0usize;
            for (i, q) in queries.iter().enumerate() {
                let t = Instant::now();
                let id = top1(&lake, q, use_index).await?;
                let ms = t.elapsed().as_secs_f64() * 1e3;
                if i < 5 {
                    continue;
                }
                times.push(ms);
                if use_index {
                    agree += usize::from(exact_ids.get(i - 5) == Some(&id));
                } else {
                    exact_ids.push(id);
                }
            }
            let agreement = if use_index { agree as f64 / times.len().max(1) as f64 } else { 1.0 };
            let f = figures(n, mode, times, agreement, build_s);
            tracing::info!(?f, "lookup");
            out.push(f);
        }
        drop(lake);
        let _ = std::fs::remove_dir_all(&uri);
    }
    Ok(out)
}

/// The update's mirror: loaded once from the lake at its version, then searched in process.
async fn mirror_figures(
    lake: &Lake,
    queries: &[Vec<f32>],
    exact_ids: &[String],
) -> Result<LookupFigures, JobError> {
    let version = lake.snapshot().await.map_err(JobError::Lake)?.versions["memory"];
    let t = Instant::now();
    let mirror = crate::memory_mirror::MemoryMirror::load(lake, version).await?;
    let build_s = t.elapsed().as_secs_f64();
    let (mut times, mut agree) = (Vec::new(), 0usize);
    for (i, q) in queries.iter().enumerate() {
        let t = Instant::now();
        let id = mirror.nearest(q, |_| true).map(|(r, _)| r.entry_id.clone());
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if i >= 5 {
            times.push(ms);
            agree += usize::from(id.as_ref() == exact_ids.get(i - 5));
        }
    }
    let agreement = agree as f64 / times.len().max(1) as f64;
    Ok(figures(mirror.len(), "mirror", times, agreement, Some(build_s)))
}

/// The reference: a brute force over one contiguous block of the same unit vectors.
fn brute_force_figures(
    vectors: &[Vec<f32>],
    dim: usize,
    queries: &[Vec<f32>],
    exact_ids: &[String],
) -> LookupFigures {
    let block: Vec<f32> = vectors.iter().flatten().copied().collect();
    let (mut times, mut agree) = (Vec::new(), 0usize);
    for (i, q) in queries.iter().enumerate() {
        let t = Instant::now();
        let top = crate::memory_mirror::brute_force_top1(&block, dim, q);
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if i >= 5 {
            times.push(ms);
            let id = top.map(|k| format!("mem-{k:08}"));
            agree += usize::from(id.as_ref() == exact_ids.get(i - 5));
        }
    }
    let agreement = agree as f64 / times.len().max(1) as f64;
    figures(vectors.len(), "brute", times, agreement, None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_vectors_are_unit_seeded_and_grouped() {
        let a = synthetic_vectors(40, 32, 8, 1);
        assert_eq!(a, synthetic_vectors(40, 32, 8, 1));
        assert_ne!(a, synthetic_vectors(40, 32, 8, 2));
        for v in &a {
            let n: f32 = v.iter().map(|x| x * x).sum();
            assert!((n - 1.0).abs() < 1e-4);
        }
        let cos = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(a, b)| a * b).sum::<f32>();
        // Views of one place are close, places are not.
        assert!(cos(&a[0], &a[1]) > 0.8, "{}", cos(&a[0], &a[1]));
        assert!(cos(&a[0], &a[8]).abs() < 0.6, "{}", cos(&a[0], &a[8]));
    }
}
