//! The memory table at one version, held in the process: the memory update's nearest-entry
//! search without a Lance query per candidate.
//!
//! The lake stays the source of truth. A mirror is loaded from the `memory` table at a known
//! version, and moves to a newer one only by applying a commit whose rows it knows (the
//! update's own upsert), when that commit is the very next version; any other change of
//! version reloads it. Each lookup is a brute-force scan: unit vectors in one contiguous
//! block, scored with an 8-lane dot product, then the few entries within [`RESCORE_MARGIN`]
//! of the best scored again with [`cosine`], the function every decision's similarity is
//! recorded with. So the entry chosen is the one with the highest recorded similarity (ties:
//! the smaller `entry_id`), the rule the update applies to its own uncommitted entries.
//! From [`MIRROR_MAX_ENTRIES`], or the size where the memory builds its ANN index
//! (`MemoryConfig::index_min_entries`), the update uses LanceDB's search (and its index)
//! instead.

use alldaynav_lake::{Lake, Scan};
use alldaynav_models::cosine;
use alldaynav_schemas::MemoryRow;

use crate::JobError;

/// Entries whose fast score is this close to the best are scored again exactly. The fast and
/// the exact score of unit vectors differ by rounding alone (below 1e-6 at 512 dimensions):
/// a margin a hundred times that cannot leave out the exact best.
pub const RESCORE_MARGIN: f32 = 1e-4;

/// The largest memory held in a mirror (three vectors an entry: 20,000 entries of 512 floats
/// are about 120 MB); a larger one is searched through LanceDB.
pub const MIRROR_MAX_ENTRIES: u64 = 20_000;

/// The memory's entries at one table version.
#[derive(Debug, Clone, Default)]
pub struct MemoryMirror {
    version: u64,
    dim: usize,
    /// The rows without their images (a decision never reads an entry's image: a replace
    /// takes the candidate's).
    rows: Vec<MemoryRow>,
    /// Row-major unit embeddings, `rows.len() x dim`.
    unit: Vec<f32>,
}

/// The dot product in 8 independent lanes (what the compiler vectorises).
fn dot8(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

fn unit(v: &[f32]) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 { v.iter().map(|x| x / n).collect() } else { vec![0.0; v.len()] }
}

impl MemoryMirror {
    /// The `memory` table of `lake` at `version`.
    pub async fn load(lake: &Lake, version: u64) -> Result<Self, JobError> {
        let mut rows: Vec<MemoryRow> =
            lake.read(Some(version), &Scan::default()).await.map_err(JobError::Lake)?;
        // Sorted, so that a scan's order (fragments after a compaction) cannot matter.
        rows.sort_by(|a, b| a.entry_id.cmp(&b.entry_id));
        let mut mirror = Self { version, dim: 0, rows: Vec::new(), unit: Vec::new() };
        mirror.extend(rows);
        tracing::debug!(version, entries = mirror.len(), "memory mirror loaded");
        Ok(mirror)
    }

    fn extend(&mut self, rows: Vec<MemoryRow>) {
        for mut row in rows {
            if self.dim == 0 {
                self.dim = row.embedding.0.len();
            }
            let mut u = unit(&row.embedding.0);
            u.resize(self.dim, 0.0);
            self.unit.extend(u);
            row.image = Vec::new();
            self.rows.push(row);
        }
    }

    /// The table version the mirror holds.
    pub fn version(&self) -> u64 {
        self.version
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// After a commit of `rows` (upserted by `entry_id`) that made table version
    /// `new_version`: applied when it is the next version, so that nothing else can have
    /// changed the table in between; otherwise `false`, and the mirror is stale.
    pub fn apply_upsert(&mut self, rows: &[MemoryRow], new_version: u64) -> bool {
        if new_version != self.version + 1 {
            return false;
        }
        let mut fresh = Vec::new();
        for r in rows {
            match self.rows.binary_search_by(|m| m.entry_id.cmp(&r.entry_id)) {
                Ok(i) => {
                    let mut row = r.clone();
                    row.image = Vec::new();
                    let mut u = unit(&row.embedding.0);
                    u.resize(self.dim, 0.0);
                    self.unit[i * self.dim..(i + 1) * self.dim].copy_from_slice(&u);
                    self.rows[i] = row;
                }
                Err(_) => fresh.push(r.clone()),
            }
        }
        if !fresh.is_empty() {
            let mut all: Vec<MemoryRow> = std::mem::take(&mut self.rows);
            all.extend(fresh);
            all.sort_by(|a, b| a.entry_id.cmp(&b.entry_id));
            self.unit.clear();
            self.extend(all);
        }
        self.version = new_version;
        true
    }

    /// After a commit that did not change the rows (a compaction, an index build) and made
    /// `new_version`: as [`Self::apply_upsert`].
    pub fn apply_unchanged(&mut self, new_version: u64) -> bool {
        if new_version != self.version + 1 {
            return false;
        }
        self.version = new_version;
        true
    }

    /// The entry most similar to `e` by [`cosine`] among those `visible` admits, with that
    /// similarity; ties go to the smaller `entry_id`.
    pub fn nearest(&self, e: &[f32], visible: impl Fn(&str) -> bool) -> Option<(&MemoryRow, f32)> {
        if self.rows.is_empty() || self.dim == 0 {
            return None;
        }
        let mut q = unit(e);
        q.resize(self.dim, 0.0);
        // One pass: the best fast score among visible rows, and every visible row that came
        // within the margin of the best so far (pruned to the final best below).
        let mut best = f32::NEG_INFINITY;
        let mut near: Vec<(usize, f32)> = Vec::new();
        for (i, u) in self.unit.chunks_exact(self.dim).enumerate() {
            let s = dot8(&q, u);
            // `visible` only for rows that could matter: a handful of calls.
            if s >= best - RESCORE_MARGIN && visible(&self.rows[i].entry_id) {
                best = best.max(s);
                near.push((i, s));
            }
        }
        let mut out: Option<(&MemoryRow, f32)> = None;
        // In row order, which is entry_id order: a tie keeps the earlier (smaller) id.
        for (i, _) in near.into_iter().filter(|(_, s)| *s >= best - RESCORE_MARGIN) {
            let row = &self.rows[i];
            let similarity = cosine(e, &row.embedding.0);
            if out.is_none_or(|(_, b)| similarity > b) {
                out = Some((row, similarity));
            }
        }
        out
    }
}

/// Brute force over a contiguous block of unit vectors, the same 8-lane dot product: the
/// in-process reference the memory lookup benchmark compares the mirror with.
pub fn brute_force_top1(unit_rows: &[f32], dim: usize, query_unit: &[f32]) -> Option<usize> {
    unit_rows
        .chunks_exact(dim)
        .map(|u| dot8(query_unit, u))
        .enumerate()
        .fold(None, |best: Option<(usize, f32)>, (i, s)| match best {
            Some((_, b)) if b >= s => best,
            _ => Some((i, s)),
        })
        .map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;
    use alldaynav_schemas::{Embedding, TimestampMicros};

    fn row(id: &str, v: Vec<f32>) -> MemoryRow {
        MemoryRow {
            entry_id: id.into(),
            image: vec![1, 2, 3],
            image_format: "jpeg".into(),
            caption: String::new(),
            timestamp: TimestampMicros(0),
            embedding: Embedding(v.clone()),
            caption_embedding: Embedding(v),
            pose_x: None,
            pose_y: None,
            pose_yaw: None,
            source_obs_id: id.into(),
            revision: 0,
        }
    }

    fn mirror(rows: Vec<MemoryRow>) -> MemoryMirror {
        let mut m = MemoryMirror { version: 3, ..Default::default() };
        m.extend(rows);
        m
    }

    #[test]
    fn nearest_is_the_highest_cosine_with_ties_to_the_smaller_id() {
        let m = mirror(vec![
            row("a", vec![1.0, 0.0, 0.0]),
            row("b", vec![0.0, 1.0, 0.0]),
            row("c", vec![0.0, 2.0, 0.0]),
        ]);
        let (r, s) = m.nearest(&[0.1, 1.0, 0.0], |_| true).unwrap();
        assert_eq!((r.entry_id.as_str(), s), ("b", cosine(&[0.1, 1.0, 0.0], &[0.0, 1.0, 0.0])));
        assert!(r.image.is_empty(), "a mirror holds no images");
        let (r, _) = m.nearest(&[0.1, 1.0, 0.0], |id| id != "b").unwrap();
        assert_eq!(r.entry_id, "c");
        assert!(m.nearest(&[1.0, 0.0, 0.0], |_| false).is_none());
    }

    #[test]
    fn agrees_with_cosine_over_every_row_on_random_vectors() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let vectors = crate::memory_bench::synthetic_vectors(500, 64, 8, 9);
        let m = mirror(
            vectors.iter().enumerate().map(|(i, v)| row(&format!("e{i:04}"), v.clone())).collect(),
        );
        for _ in 0..200 {
            let base = &vectors[rng.random_range(0..vectors.len())];
            let q: Vec<f32> = base.iter().map(|x| x + rng.random_range(-0.05..0.05)).collect();
            let expected = vectors
                .iter()
                .enumerate()
                .map(|(i, v)| (i, cosine(&q, v)))
                .fold(None, |b: Option<(usize, f32)>, (i, s)| match b {
                    Some((_, bs)) if bs >= s => b,
                    _ => Some((i, s)),
                })
                .unwrap();
            let (r, s) = m.nearest(&q, |_| true).unwrap();
            assert_eq!((r.entry_id.clone(), s), (format!("e{:04}", expected.0), expected.1));
        }
    }

    #[test]
    fn applies_only_the_next_version() {
        let mut m = mirror(vec![row("a", vec![1.0, 0.0]), row("c", vec![0.0, 1.0])]);
        assert!(!m.apply_upsert(&[row("b", vec![1.0, 1.0])], 5), "version 5 skips 4");
        assert_eq!((m.version(), m.len()), (3, 2));
        assert!(m.apply_upsert(&[row("b", vec![1.0, 1.0]), row("a", vec![-1.0, 0.0])], 4));
        assert_eq!((m.version(), m.len()), (4, 3));
        let (r, _) = m.nearest(&[-1.0, 0.1], |_| true).unwrap();
        assert_eq!(r.entry_id, "a", "the replaced vector is the one searched");
        assert!(m.apply_unchanged(5));
        assert_eq!(m.version(), 5);
    }
}
