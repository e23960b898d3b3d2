//! How well words are grounded to goals, by ground truth.
//!
//! - [`RetrievalEvalJob`]: the held-out instructions of a scene against the memory a run built
//!   there: accuracy of the VLM's memory selection and of the hybrid goal (gallery fallback
//!   included) by category, the fallback rate against memory size (memory table versions as
//!   the memory grew), and the reliability table (stated confidence against accuracy).
//! - [`SelectorCalibrationJob`]: fits the built-in selector's confidence calibration
//!   (temperature and "none of these" score) on generated training scenes, never on the
//!   evaluation scenes, by the log-loss of "the chosen entry is correct".

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use alldaynav_lake::{Lake, Scan};
use alldaynav_models::ImageTextEmbedder;
use alldaynav_models::vlm::{BuiltinVlm, MemoryChoice, SelectorCalibration, Vlm};
use alldaynav_queries::plot::{LinePlot, Series};
use alldaynav_sim::render::RenderMeta;
use alldaynav_sim::{SimConfig, Simulator};
use arrow_array::{Array, Float32Array, Int64Array, TimestampMicrosecondArray};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::JobError;
use crate::files::{io_error, write_text};
use crate::gallery::read_gallery;
use crate::goal::{GoalConfig, GoalSource, HybridGoalRetriever, MemorySnapshot};
use crate::heldout::{
    GoalTarget, GroundTruthScorer, HeldOutInstruction, Trajectory, held_out_set, read_held_out,
};

pub const CATEGORIES: [&str; 5] = ["object", "functional", "spatial", "compositional", "temporal"];

/// Reliability bins: stated confidence in [k/5, (k+1)/5).
const BINS: usize = 5;

/// One row of a reliability table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ReliabilityBin {
    pub lo: f32,
    pub hi: f32,
    pub count: usize,
    pub mean_confidence: f32,
    pub accuracy: f32,
}

/// Reliability table and expected calibration error of (confidence, correct) pairs.
pub fn reliability(pairs: &[(f32, bool)]) -> (Vec<ReliabilityBin>, f32) {
    let mut bins = Vec::new();
    let mut ece = 0.0;
    for k in 0..BINS {
        let (lo, hi) = (k as f32 / BINS as f32, (k + 1) as f32 / BINS as f32);
        let inside: Vec<&(f32, bool)> = pairs
            .iter()
            .filter(|(c, _)| *c >= lo && (*c < hi || (k == BINS - 1 && *c <= 1.0)))
            .collect();
        let n = inside.len();
        let mean_confidence =
            if n == 0 { 0.0 } else { inside.iter().map(|p| p.0).sum::<f32>() / n as f32 };
        let accuracy =
            if n == 0 { 0.0 } else { inside.iter().filter(|p| p.1).count() as f32 / n as f32 };
        if !pairs.is_empty() {
            ece += n as f32 / pairs.len() as f32 * (mean_confidence - accuracy).abs();
        }
        bins.push(ReliabilityBin { lo, hi, count: n, mean_confidence, accuracy });
    }
    (bins, ece)
}

/// Settings of a retrieval evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RetrievalEvalConfig {
    pub scene: String,
    /// The run whose frames built the memory (its trajectory anchors temporal instructions).
    pub run_id: String,
    /// Held-out file; `data_samples/heldout/<scene>.jsonl` when empty.
    pub held_out: Option<PathBuf>,
    pub goal: GoalConfig,
    /// Memory sizes at which the fallback rate is measured (memory versions as it grew).
    pub memory_sizes: Vec<usize>,
    /// Seed of the sparse-memory draws.
    pub seed: u64,
}

impl Default for RetrievalEvalConfig {
    fn default() -> Self {
        Self {
            scene: "S1".into(),
            run_id: "explore-S1".into(),
            held_out: None,
            goal: GoalConfig::default(),
            memory_sizes: vec![0, 5, 10, 15, 20, 30, 50, 100, 150],
            seed: 7,
        }
    }
}

/// One held-out instruction's outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct InstructionOutcome {
    pub instruction_id: String,
    pub category: String,
    pub text: String,
    pub memory_entry: String,
    pub memory_caption: String,
    /// Times the chosen entry's image was replaced (its caption is the first image's).
    pub memory_revision: i64,
    pub confidence: f32,
    pub memory_correct: bool,
    pub source: String,
    pub fallback_reason: Option<String>,
    pub goal_id: String,
    pub hybrid_correct: bool,
}

/// Fallback and accuracy at one memory size.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FallbackPoint {
    pub memory_size: usize,
    pub memory_version: u64,
    pub fallback_rate: f32,
    pub sparse_rate: f32,
    pub low_confidence_rate: f32,
    pub hybrid_accuracy: f32,
}

/// What the evaluation found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RetrievalReport {
    pub scene: String,
    pub run_id: String,
    pub vlm: String,
    pub embedder: String,
    pub memory_size: usize,
    pub memory_version: u64,
    /// Per category: (count, memory-selection accuracy, hybrid accuracy, gallery share).
    pub by_category: BTreeMap<String, (usize, f32, f32, f32)>,
    pub memory_accuracy: f32,
    pub hybrid_accuracy: f32,
    pub fallback: Vec<FallbackPoint>,
    pub reliability: Vec<ReliabilityBin>,
    pub ece: f32,
    pub outcomes: Vec<InstructionOutcome>,
    pub config: RetrievalEvalConfig,
}

fn column<'a, T: 'static>(b: &'a arrow_array::RecordBatch, name: &str) -> Result<&'a T, JobError> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| JobError::Config(format!("column `{name}` missing or of another type")))
}

/// The run's trajectory (frames with a known pose) and its last episode index.
pub async fn run_trajectory(lake: &Lake, run_id: &str) -> Result<(Trajectory, u32), JobError> {
    let esc = alldaynav_lake::sql_string(run_id);
    let batches = lake
        .scan(
            "observations",
            None,
            &Scan::default()
                .filter(format!("run_id = {esc}"))
                .columns(&["t", "pose_x", "pose_y", "pose_yaw"]),
        )
        .await?;
    let mut points = Vec::new();
    for b in &batches {
        let t = column::<TimestampMicrosecondArray>(b, "t")?;
        let (x, y, yaw) = (
            column::<Float32Array>(b, "pose_x")?,
            column::<Float32Array>(b, "pose_y")?,
            column::<Float32Array>(b, "pose_yaw")?,
        );
        for i in 0..b.num_rows() {
            if x.is_valid(i) && y.is_valid(i) && yaw.is_valid(i) {
                points.push((t.value(i), [x.value(i), y.value(i), yaw.value(i)]));
            }
        }
    }
    if points.is_empty() {
        return Err(JobError::Config(format!(
            "run `{run_id}` has no frames with poses: record one with `alldaynav sim episodes \
             --run {run_id}` (temporal ground truth needs where the agent was)"
        )));
    }
    points.sort_by_key(|p| p.0);
    let eps = lake
        .scan(
            "episodes",
            None,
            &Scan::default().filter(format!("run_id = {esc}")).columns(&["index"]),
        )
        .await?;
    let mut last = 0i64;
    for b in &eps {
        let idx = column::<Int64Array>(b, "index")?;
        last = last.max((0..b.num_rows()).map(|i| idx.value(i)).max().unwrap_or(0));
    }
    Ok((Trajectory(points), last as u32))
}

/// A memory entry's pose.
fn pose(e: &alldaynav_schemas::MemoryRow) -> Option<[f32; 3]> {
    Some([e.pose_x?, e.pose_y?, e.pose_yaw?])
}

/// The job.
pub struct RetrievalEvalJob<'a> {
    pub config: RetrievalEvalConfig,
    pub vlm: &'a dyn Vlm,
    pub embedder: &'a dyn ImageTextEmbedder,
}

impl RetrievalEvalJob<'_> {
    pub async fn run(&self, lake: &Lake) -> Result<RetrievalReport, JobError> {
        let cfg = &self.config;
        let file = alldaynav_sim::scenes::load(&cfg.scene)?;
        let path = cfg.held_out.clone().unwrap_or_else(|| {
            crate::heldout::default_held_out_dir()
                .join(crate::heldout::InstructionSet::Standard.file_name(&cfg.scene))
        });
        let set = read_held_out(&path)?;
        let (trajectory, last_episode) = run_trajectory(lake, &cfg.run_id).await?;
        let now = trajectory.end().unwrap_or(0);
        let scorer = GroundTruthScorer::new(file.clone(), last_episode, trajectory.clone(), now)?;
        let gallery_category: BTreeMap<String, String> =
            read_gallery(&crate::gallery::default_gallery_dir())?
                .into_iter()
                .map(|g| (g.gallery_id, g.category))
                .collect();
        let memory = MemorySnapshot::read(lake, None).await?;
        if memory.entries.is_empty() {
            return Err(JobError::Config(format!(
                "the memory is empty: run `alldaynav memory build --run {}` first",
                cfg.run_id
            )));
        }
        let retriever =
            HybridGoalRetriever { lake, vlm: self.vlm, embedder: self.embedder, config: cfg.goal };
        let choices = memory.choices();
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut outcomes = Vec::new();
        let mut pairs = Vec::new();
        let bar = crate::progress::bar(set.len() as u64, "held-out instructions");
        for h in &set {
            let sel = self.vlm.select(&h.text, &choices, now).await?;
            let entry = &memory.entries[sel.index];
            let memory_correct = pose(entry).is_some_and(|p| scorer.hit(&h.target, p));
            pairs.push((sel.confidence, memory_correct));
            let goal = retriever.choose(&h.text, &memory, now, &mut rng).await?;
            let hybrid_correct = match goal.source {
                GoalSource::Memory => memory_correct,
                // The hybrid retriever never answers from the object map.
                GoalSource::Map => false,
                GoalSource::Gallery => gallery_category
                    .get(&goal.goal_id)
                    .is_some_and(|c| scorer.category_hit(&h.target, c)),
            };
            outcomes.push(InstructionOutcome {
                instruction_id: h.instruction_id.clone(),
                category: h.category.clone(),
                text: h.text.clone(),
                memory_entry: entry.entry_id.clone(),
                memory_caption: entry.caption.clone(),
                memory_revision: entry.revision,
                confidence: sel.confidence,
                memory_correct,
                source: goal.source.as_str().into(),
                fallback_reason: goal.fallback_reason.map(|r| r.as_str().to_string()),
                goal_id: goal.goal_id,
                hybrid_correct,
            });
            bar.inc(1);
        }
        bar.finish_and_clear();
        let mut by_category = BTreeMap::new();
        // The set's own categories (the ambiguous set has kinds, not the five).
        let categories: std::collections::BTreeSet<&str> =
            set.iter().map(|i| i.category.as_str()).collect();
        for cat in categories {
            let rows: Vec<&InstructionOutcome> =
                outcomes.iter().filter(|o| o.category == cat).collect();
            let n = rows.len().max(1) as f32;
            by_category.insert(
                cat.to_string(),
                (
                    rows.len(),
                    rows.iter().filter(|o| o.memory_correct).count() as f32 / n,
                    rows.iter().filter(|o| o.hybrid_correct).count() as f32 / n,
                    rows.iter().filter(|o| o.source == "gallery").count() as f32 / n,
                ),
            );
        }
        let n = outcomes.len().max(1) as f32;
        let memory_accuracy = outcomes.iter().filter(|o| o.memory_correct).count() as f32 / n;
        let hybrid_accuracy = outcomes.iter().filter(|o| o.hybrid_correct).count() as f32 / n;
        let (reliability, ece) = reliability(&pairs);
        let fallback = self
            .fallback_curve(lake, &set, &file, &trajectory, last_episode, &gallery_category)
            .await?;
        Ok(RetrievalReport {
            scene: cfg.scene.clone(),
            run_id: cfg.run_id.clone(),
            vlm: self.vlm.name().into(),
            embedder: self.embedder.name().into(),
            memory_size: memory.entries.len(),
            memory_version: memory.version,
            by_category,
            memory_accuracy,
            hybrid_accuracy,
            fallback,
            reliability,
            ece,
            outcomes,
            config: cfg.clone(),
        })
    }

    /// The hybrid goal over the held-out set with the memory as it was when it first held
    /// each of `memory_sizes` entries; "now" is then the newest entry's time.
    async fn fallback_curve(
        &self,
        lake: &Lake,
        set: &[HeldOutInstruction],
        file: &alldaynav_sim::scene::SceneFile,
        trajectory: &Trajectory,
        last_episode: u32,
        gallery_category: &BTreeMap<String, String>,
    ) -> Result<Vec<FallbackPoint>, JobError> {
        let cfg = &self.config;
        let mut sizes: Vec<(u64, u64)> = Vec::new();
        // Versions oldest first, counted only until the largest size asked for is reached.
        let largest = cfg.memory_sizes.iter().copied().max().unwrap_or(0) as u64;
        for v in lake.versions("memory").await? {
            let n = lake.count_rows("memory", Some(v.version)).await?;
            sizes.push((v.version, n));
            if n >= largest {
                break;
            }
        }
        let retriever =
            HybridGoalRetriever { lake, vlm: self.vlm, embedder: self.embedder, config: cfg.goal };
        let mut out = Vec::new();
        for &k in &cfg.memory_sizes {
            let Some(&(version, _)) = sizes.iter().find(|(_, n)| *n as usize >= k) else {
                continue;
            };
            let memory = if k == 0 {
                MemorySnapshot { version, entries: Vec::new() }
            } else {
                MemorySnapshot::read(lake, Some(version)).await?
            };
            let now = memory
                .entries
                .iter()
                .map(|e| e.timestamp.0)
                .max()
                .unwrap_or(trajectory.start().unwrap_or(0));
            let scorer =
                GroundTruthScorer::new(file.clone(), last_episode, trajectory.clone(), now)?;
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ k as u64);
            let (mut sparse, mut low, mut correct) = (0usize, 0usize, 0usize);
            for h in set {
                let goal = retriever.choose(&h.text, &memory, now, &mut rng).await?;
                match goal.fallback_reason {
                    Some(crate::goal::FallbackReason::LowConfidence) => low += 1,
                    Some(_) => sparse += 1,
                    None => {}
                }
                let hit = match goal.source {
                    GoalSource::Memory | GoalSource::Map => {
                        goal.pose.is_some_and(|p| scorer.hit(&h.target, p))
                    }
                    GoalSource::Gallery => gallery_category
                        .get(&goal.goal_id)
                        .is_some_and(|c| scorer.category_hit(&h.target, c)),
                };
                correct += usize::from(hit);
            }
            let n = set.len().max(1) as f32;
            out.push(FallbackPoint {
                memory_size: memory.entries.len(),
                memory_version: version,
                fallback_rate: (sparse + low) as f32 / n,
                sparse_rate: sparse as f32 / n,
                low_confidence_rate: low as f32 / n,
                hybrid_accuracy: correct as f32 / n,
            });
            info!(
                memory = memory.entries.len(),
                fallback = (sparse + low) as f32 / n,
                "fallback point"
            );
        }
        Ok(out)
    }
}

/// Writes `report.md`, `results.json`, `outcomes.csv`, `fallback_vs_memory.svg` and
/// `reliability.svg` to `out`.
pub fn write_retrieval_report(r: &RetrievalReport, out: &Path) -> Result<(), JobError> {
    std::fs::create_dir_all(out).map_err(|e| io_error(out, e))?;
    write_text(&out.join("results.json"), &serde_json::to_string_pretty(r)?)?;
    let mut csv = String::from(
        "instruction_id,category,confidence,memory_correct,source,fallback_reason,hybrid_correct,text,memory_caption\n",
    );
    for o in &r.outcomes {
        let q = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
        csv.push_str(&format!(
            "{},{},{:.4},{},{},{},{},{},{}\n",
            o.instruction_id,
            o.category,
            o.confidence,
            o.memory_correct,
            o.source,
            o.fallback_reason.as_deref().unwrap_or(""),
            o.hybrid_correct,
            q(&o.text),
            q(&o.memory_caption)
        ));
    }
    write_text(&out.join("outcomes.csv"), &csv)?;
    write_text(&out.join("report.md"), &retrieval_markdown(r))?;
    let fallback = LinePlot {
        title: format!("{}: gallery fallback against memory size", r.scene),
        x_label: "memory entries".into(),
        y_label: "share of held-out instructions".into(),
        y_range: Some((0.0, 1.0)),
        series: vec![
            Series {
                name: "fallback (all)".into(),
                points: r
                    .fallback
                    .iter()
                    .map(|p| (p.memory_size as f64, p.fallback_rate as f64))
                    .collect(),
            },
            Series {
                name: "sparse/empty".into(),
                points: r
                    .fallback
                    .iter()
                    .map(|p| (p.memory_size as f64, p.sparse_rate as f64))
                    .collect(),
            },
            Series {
                name: "low confidence".into(),
                points: r
                    .fallback
                    .iter()
                    .map(|p| (p.memory_size as f64, p.low_confidence_rate as f64))
                    .collect(),
            },
            Series {
                name: "hybrid accuracy".into(),
                points: r
                    .fallback
                    .iter()
                    .map(|p| (p.memory_size as f64, p.hybrid_accuracy as f64))
                    .collect(),
            },
        ],
    };
    write_text(&out.join("fallback_vs_memory.svg"), &fallback.to_svg())?;
    write_text(
        &out.join("reliability.svg"),
        &reliability_plot(&format!("{}: selector reliability", r.scene), &r.reliability).to_svg(),
    )?;
    Ok(())
}

/// Stated confidence against accuracy, with the diagonal.
pub fn reliability_plot(title: &str, bins: &[ReliabilityBin]) -> LinePlot {
    LinePlot {
        title: title.into(),
        x_label: "stated confidence (bin mean)".into(),
        y_label: "accuracy".into(),
        y_range: Some((0.0, 1.0)),
        series: vec![
            Series {
                name: "selector".into(),
                points: bins
                    .iter()
                    .filter(|b| b.count > 0)
                    .map(|b| (b.mean_confidence as f64, b.accuracy as f64))
                    .collect(),
            },
            Series { name: "perfect".into(), points: vec![(0.0, 0.0), (1.0, 1.0)] },
        ],
    }
}

/// The reliability table in Markdown.
pub fn reliability_markdown(bins: &[ReliabilityBin], ece: f32) -> String {
    let mut s = String::from(
        "| stated confidence | instructions | mean confidence | accuracy |\n|---|---|---|---|\n",
    );
    for b in bins {
        s.push_str(&format!(
            "| {:.1}-{:.1} | {} | {} | {} |\n",
            b.lo,
            b.hi,
            b.count,
            if b.count > 0 { format!("{:.2}", b.mean_confidence) } else { "-".into() },
            if b.count > 0 { format!("{:.2}", b.accuracy) } else { "-".into() },
        ));
    }
    s.push_str(&format!("\nExpected calibration error: {ece:.3}\n"));
    s
}

fn retrieval_markdown(r: &RetrievalReport) -> String {
    let mut s = format!(
        "# Goal retrieval on {} (held-out instructions)\n\nMemory: {} entries (memory@{}) built by run `{}`; VLM `{}`, embedder `{}`.\n\
         Correct means the goal lies in a ground-truth region of the instruction (see `jobs/src/heldout.rs`); a gallery goal counts\n\
         as correct when it shows a category of an object target (rooms and moments cannot be met by a picture from elsewhere).\n\n\
         | category | instructions | memory selection | hybrid goal | gallery share |\n|---|---|---|---|---|\n",
        r.scene, r.memory_size, r.memory_version, r.run_id, r.vlm, r.embedder
    );
    for (cat, (n, m, h, g)) in &r.by_category {
        s.push_str(&format!("| {cat} | {n} | {m:.2} | {h:.2} | {g:.2} |\n"));
    }
    s.push_str(&format!(
        "| all | {} | {:.2} | {:.2} | |\n\n",
        r.outcomes.len(),
        r.memory_accuracy,
        r.hybrid_accuracy
    ));
    s.push_str("## Fallback against memory size\n\n| memory entries | memory version | fallback | sparse/empty | low confidence | hybrid accuracy |\n|---|---|---|---|---|---|\n");
    for p in &r.fallback {
        s.push_str(&format!(
            "| {} | {} | {:.2} | {:.2} | {:.2} | {:.2} |\n",
            p.memory_size,
            p.memory_version,
            p.fallback_rate,
            p.sparse_rate,
            p.low_confidence_rate,
            p.hybrid_accuracy
        ));
    }
    s.push_str(
        "\n![fallback](fallback_vs_memory.svg)\n\n## Reliability of the selection confidence\n\n",
    );
    s.push_str(&reliability_markdown(&r.reliability, r.ece));
    s.push_str("\n![reliability](reliability.svg)\n");
    s
}

// ---- calibration of the built-in selector ----

/// Logistic regression by Newton's method with a small ridge (so separable data stays
/// finite): weights `w` of `P(y) = sigmoid(w . x)`.
#[allow(clippy::needless_range_loop)] // gradient and Hessian indexed as in the formulas
pub fn logistic_fit(data: &[([f64; 3], bool)]) -> [f64; 3] {
    let mut w = [0.0f64; 3];
    for _ in 0..50 {
        let mut g = [0.0f64; 3];
        let mut h = [[0.0f64; 3]; 3];
        for (x, y) in data {
            let z: f64 = (0..3).map(|i| w[i] * x[i]).sum();
            let p = 1.0 / (1.0 + (-z).exp());
            let r = p - if *y { 1.0 } else { 0.0 };
            for i in 0..3 {
                g[i] += r * x[i];
                for j in 0..3 {
                    h[i][j] += p * (1.0 - p) * x[i] * x[j];
                }
            }
        }
        for i in 0..3 {
            g[i] += 1e-3 * w[i];
            h[i][i] += 1e-3;
        }
        let Some(step) = solve3(h, g) else { break };
        let mut moved = 0.0f64;
        for i in 0..3 {
            w[i] -= step[i];
            moved = moved.max(step[i].abs());
        }
        if moved < 1e-9 {
            break;
        }
    }
    w
}

/// Solves `a x = b` for 3x3 `a` by Gaussian elimination with partial pivoting.
#[allow(clippy::needless_range_loop)] // elimination reads two rows of `a` by index
fn solve3(mut a: [[f64; 3]; 3], mut b: [f64; 3]) -> Option<[f64; 3]> {
    for c in 0..3 {
        let p = (c..3).max_by(|i, j| a[*i][c].abs().total_cmp(&a[*j][c].abs()))?;
        if a[p][c].abs() < 1e-12 {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        for r in c + 1..3 {
            let f = a[r][c] / a[c][c];
            for k in c..3 {
                a[r][k] -= f * a[c][k];
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = [0.0f64; 3];
    for r in (0..3).rev() {
        let s: f64 = (r + 1..3).map(|k| a[r][k] * x[k]).sum();
        x[r] = (b[r] - s) / a[r][r];
    }
    Some(x)
}

/// Settings of the selector calibration fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SelectorCalibrationConfig {
    /// Generated training scenes (seeds 0..scenes of `training_scene`).
    pub scenes: u64,
    /// Expert episodes walked per scene (the pseudo-memory and the timeline come from them).
    pub episodes_per_scene: u32,
    pub seed: u64,
}

impl Default for SelectorCalibrationConfig {
    fn default() -> Self {
        Self { scenes: 8, episodes_per_scene: 200, seed: 5 }
    }
}

/// One instruction of the calibration set: the selector's scores over the entries and
/// which entries are correct.
#[derive(Debug, Clone)]
pub struct ScoredInstruction {
    pub category: String,
    pub scores: Vec<f32>,
    pub correct: Vec<bool>,
}

/// The fit's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SelectorCalibrationReport {
    pub fitted: SelectorCalibration,
    pub log_loss: f64,
    pub ece: f32,
    pub reliability: Vec<ReliabilityBin>,
    pub accuracy: f32,
    /// Per category: (instructions, accuracy, mean confidence).
    pub by_category: BTreeMap<String, (usize, f32, f32)>,
    pub instructions: usize,
    pub scenes_used: Vec<String>,
    pub config: SelectorCalibrationConfig,
}

/// The job.
pub struct SelectorCalibrationJob {
    pub config: SelectorCalibrationConfig,
}

impl SelectorCalibrationJob {
    /// Builds the calibration set. Per training scene the expert walks `episodes_per_scene`
    /// episodes between random objects (its trajectory anchors temporal instructions); every
    /// 5th frame whose room and visible objects are new becomes a captioned pseudo-memory
    /// entry, so the memory grows fast at first and slowly later, as a real one does; the
    /// scene's held-out-style instructions are scored against it.
    pub fn scored_set(&self) -> Result<(Vec<ScoredInstruction>, Vec<String>), JobError> {
        use alldaynav_sim::env::{Environment, EpisodeSpec, GroundTruth};
        let cfg = &self.config;
        let vlm = BuiltinVlm::new();
        let expert = alldaynav_sim::expert::ExpertConfig::default();
        let mut out = Vec::new();
        let mut used = Vec::new();
        for s in 0..cfg.scenes {
            let file = alldaynav_sim::generate::training_scene(1000 + s);
            let Ok(set) = held_out_set(&file) else { continue };
            let mut sim = Simulator::new(file.clone(), SimConfig::default())?;
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ s);
            let n_obj = sim.scene().objects.len();
            let mut trajectory = Vec::new();
            let mut entries: Vec<MemoryChoice> = Vec::new();
            let mut poses: Vec<[f32; 3]> = Vec::new();
            let mut views: Vec<RenderMeta> = Vec::new();
            let mut seen = std::collections::BTreeSet::new();
            let mut gap = 0i64;
            for ep in 0..cfg.episodes_per_scene {
                let Some(vp) = sim.viewpoint(rng.random_range(0..n_obj)) else { continue };
                let start = sim.random_pose(&mut rng);
                let spec = EpisodeSpec {
                    start,
                    goal: Some([vp.x, vp.y, vp.yaw]),
                    episode_index: ep,
                    max_steps: alldaynav_sim::env::MAX_STEPS,
                };
                let mut obs = sim.reset(&spec)?;
                loop {
                    let pose = sim.true_pose();
                    let t = gap + obs.t_micros;
                    trajectory.push((t, pose));
                    if obs.step % 5 == 0
                        && let (_, Some(meta)) = sim.render_at(pose, true)
                    {
                        let mut key: Vec<&str> = meta
                            .objects
                            .iter()
                            .filter(|o| o.pixel_share >= crate::heldout::MIN_TARGET_SHARE)
                            .take(3)
                            .map(|o| o.id.as_str())
                            .collect();
                        key.sort_unstable();
                        if seen.insert(format!("{}|{}", meta.room, key.join(","))) {
                            entries.push(MemoryChoice {
                                caption: alldaynav_models::vlm::caption_from_meta(
                                    &meta,
                                    rng.random(),
                                ),
                                timestamp_micros: t,
                            });
                            poses.push(pose);
                            views.push(meta);
                        }
                    }
                    let Some(action) = sim.expert_action(&expert) else { break };
                    let step = sim.step(&action)?;
                    obs = step.observation;
                    if step.done {
                        break;
                    }
                }
                gap += 1_000_000;
            }
            let now = trajectory.last().map_or(0, |(t, _)| *t);
            let scorer = GroundTruthScorer::new(file.clone(), 0, Trajectory(trajectory), now)?;
            for h in &set {
                let correct: Vec<bool> = poses
                    .iter()
                    .zip(&views)
                    .map(|(p, v)| match &h.target {
                        GoalTarget::Objects { ids } => v.objects.iter().any(|o| {
                            o.pixel_share >= crate::heldout::MIN_TARGET_SHARE && ids.contains(&o.id)
                        }),
                        _ => scorer.hit(&h.target, *p),
                    })
                    .collect();
                out.push(ScoredInstruction {
                    category: h.category.clone(),
                    scores: vlm.scores(&h.text, &entries, now),
                    correct,
                });
            }
            info!(scene = %file.name, entries = entries.len(), minutes = now as f64 / 60e6, "calibration memory");
            used.push(file.name.clone());
        }
        Ok((out, used))
    }

    /// Grid search of temperature, null score and tie margin; for each, the Platt weights
    /// by logistic regression (Newton's method); the lowest log-loss wins.
    pub fn run(&self) -> Result<SelectorCalibrationReport, JobError> {
        let (set, used) = self.scored_set()?;
        if set.is_empty() {
            return Err(JobError::Config("no training scene yields a calibration set".into()));
        }
        let evaluate = |c: &SelectorCalibration| -> (f64, Vec<(f32, bool)>) {
            let mut loss = 0.0;
            let mut pairs = Vec::with_capacity(set.len());
            for s in &set {
                let Some(sel) = c.select(&s.scores) else { continue };
                let ok = s.correct[sel.index];
                let p = (sel.confidence as f64).clamp(1e-6, 1.0 - 1e-6);
                loss -= if ok { p.ln() } else { (1.0 - p).ln() };
                pairs.push((sel.confidence, ok));
            }
            (loss / set.len() as f64, pairs)
        };
        let mut best: Option<(f64, SelectorCalibration)> = None;
        for temperature in [0.1f32, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0] {
            for null_score in [-4.0f32, -2.0, 0.0, 2.0, 4.0] {
                for tie_margin in [0.0f32, 0.25, 0.5, 1.0, 1.5] {
                    let mut c = SelectorCalibration {
                        temperature,
                        null_score,
                        tie_margin,
                        platt_share: 1.0,
                        platt_score: 0.0,
                        platt_bias: 0.0,
                    };
                    let data: Vec<([f64; 3], bool)> = set
                        .iter()
                        .filter_map(|s| {
                            let f = c.features(&s.scores)?;
                            Some((
                                [f.share_logit as f64, f.best_score as f64, 1.0],
                                s.correct[f.index],
                            ))
                        })
                        .collect();
                    let w = logistic_fit(&data);
                    c.platt_share = w[0] as f32;
                    c.platt_score = w[1] as f32;
                    c.platt_bias = w[2] as f32;
                    let (loss, _) = evaluate(&c);
                    if best.is_none_or(|(l, _)| loss < l - 1e-12) {
                        best = Some((loss, c));
                    }
                }
            }
        }
        let (log_loss, fitted) = best.ok_or_else(|| JobError::Config("empty grid".into()))?;
        let (_, pairs) = evaluate(&fitted);
        let (reliability, ece) = reliability(&pairs);
        let accuracy = pairs.iter().filter(|p| p.1).count() as f32 / pairs.len().max(1) as f32;
        let mut by_category = BTreeMap::new();
        for cat in CATEGORIES {
            let rows: Vec<(f32, bool)> = set
                .iter()
                .zip(&pairs)
                .filter(|(s, _)| s.category == cat)
                .map(|(_, p)| *p)
                .collect();
            let n = rows.len().max(1) as f32;
            by_category.insert(
                cat.to_string(),
                (
                    rows.len(),
                    rows.iter().filter(|p| p.1).count() as f32 / n,
                    rows.iter().map(|p| p.0).sum::<f32>() / n,
                ),
            );
        }
        info!(?fitted, log_loss, ece, accuracy, instructions = set.len(), "selector calibration");
        Ok(SelectorCalibrationReport {
            fitted,
            log_loss,
            ece,
            reliability,
            accuracy,
            by_category,
            instructions: set.len(),
            scenes_used: used,
            config: self.config.clone(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn committed_selector_calibration_is_the_fit() {
        let r =
            SelectorCalibrationJob { config: SelectorCalibrationConfig::default() }.run().unwrap();
        let c = SelectorCalibration::default();
        let (f, close) = (r.fitted, |a: f32, b: f32| (a - b).abs() < 1e-4);
        assert!(
            f.temperature == c.temperature
                && f.null_score == c.null_score
                && f.tie_margin == c.tie_margin
                && close(f.platt_share, c.platt_share)
                && close(f.platt_score, c.platt_score)
                && close(f.platt_bias, c.platt_bias),
            "the committed calibration is not the fit: paste {f:?} into FITTED_CALIBRATION \
             (pipeline/models/src/vlm/builtin.rs)"
        );
        assert!(r.ece < 0.05, "training-set ECE {}", r.ece);
    }

    #[test]
    fn reliability_table_and_logistic_fit() {
        let pairs = [(0.1, false), (0.15, false), (0.9, true), (0.95, true), (0.85, false)];
        let (bins, ece) = reliability(&pairs);
        assert_eq!(bins.iter().map(|b| b.count).sum::<usize>(), 5);
        assert_eq!(bins[0].count, 2);
        assert_eq!(bins[0].accuracy, 0.0);
        assert!((bins[4].accuracy - 2.0 / 3.0).abs() < 1e-6);
        assert!(ece > 0.0 && ece < 0.5);
        // y = 1 exactly when x > 0: the fit puts a large positive weight on x.
        let data: Vec<([f64; 3], bool)> =
            (-20..20).map(|i| ([i as f64 / 4.0, 0.0, 1.0], i > 0 || i == -3)).collect();
        let w = logistic_fit(&data);
        assert!(w[0] > 1.0 && w[1].abs() < 1e-6, "{w:?}");
    }
}
