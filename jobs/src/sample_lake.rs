//! `SampleLakeJob`: a deterministic generator of a small, coherent lake for tests, demos and
//! SQL examples.
//!
//! The data is synthetic and says so (`runs.kind = 'sample'`, `source = 'synthetic'`): a
//! point agent walks a six-room floor plan towards goals; frames are tiny procedurally drawn
//! PNGs and embeddings are seeded functions of the room and the nearest object. The memory,
//! reward and keyframe columns are computed with the paper's rules (DESIGN.md section 4) over
//! those embeddings, so the tables relate to each other as a real run's would: transitions
//! point at observations, memory events at keyframes, episodes at instructions, evaluations
//! at checkpoints. Same seed, same rows.

use std::path::Path;

use alldaynav_lake::{Lake, LakeError, WriteContext};
use alldaynav_schemas::{
    CheckpointRow, Embedding, EpisodeRow, EvaluationRow, FeatureRow, GalleryRow, InstructionRow,
    KeyframeRow, MemoryEventKind, MemoryEventRow, MemoryRow, ObservationRow, RunRow,
    TimestampMicros, TransitionRow, Waypoints,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::JobError;

/// Configuration of the sample lake. Sizes give a few hundred rows in the large tables.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SampleLakeConfig {
    /// Root seed: every RNG below is derived from it.
    pub seed: u64,
    pub runs: usize,
    pub episodes_per_run: usize,
    /// Step cap per episode.
    pub max_steps: usize,
    /// Gallery images.
    pub gallery_size: usize,
    /// Held-out instructions (evaluated once per checkpoint).
    pub held_out_instructions: usize,
    /// Image width and height of the tiny frames.
    pub image_size: (u32, u32),
    /// Memory novelty threshold: a keyframe is novel when its best cosine is <= this (paper).
    pub novelty_threshold: f32,
    /// Keyframe threshold: candidate when 1 - cos(e_t, e_last) > this (paper).
    pub keyframe_change: f32,
    /// Frames are considered for keyframes every this many steps (paper).
    pub keyframe_every: usize,
}

impl Default for SampleLakeConfig {
    fn default() -> Self {
        Self {
            seed: 7,
            runs: 3,
            episodes_per_run: 8,
            max_steps: 40,
            gallery_size: 60,
            held_out_instructions: 50,
            image_size: (32, 24),
            novelty_threshold: 0.7,
            keyframe_change: 0.15,
            keyframe_every: 5,
        }
    }
}

/// Rows written per table.
#[derive(Debug, Clone, Default, Serialize, PartialEq, Eq)]
pub struct SampleLakeSummary {
    pub rows: std::collections::BTreeMap<String, u64>,
}

/// A room's axis-aligned extent (x0, y0, x1, y1) in metres.
type Extent = (f32, f32, f32, f32);

const ROOMS: &[(&str, [u8; 3], Extent)] = &[
    // name, wall colour, extent
    ("kitchen", [214, 196, 150], (0.0, 0.0, 4.0, 4.0)),
    ("living room", [170, 190, 150], (4.0, 0.0, 9.0, 4.0)),
    ("bathroom", [150, 190, 214], (9.0, 0.0, 12.0, 4.0)),
    ("bedroom", [200, 160, 190], (0.0, 4.0, 5.0, 8.0)),
    ("hallway", [190, 190, 190], (5.0, 4.0, 7.0, 8.0)),
    ("office", [160, 170, 210], (7.0, 4.0, 12.0, 8.0)),
];

const OBJECTS: &[(&str, &str, [u8; 3], f32, f32)] = &[
    // category, colour word, rgb, x, y
    ("fridge", "white", [240, 240, 240], 0.5, 0.5),
    ("sink", "steel", [150, 150, 160], 3.2, 0.4),
    ("oven", "black", [30, 30, 30], 1.8, 0.4),
    ("sofa", "red", [200, 40, 40], 6.0, 1.0),
    ("tv", "black", [20, 20, 20], 6.5, 3.6),
    ("plant", "green", [40, 160, 60], 8.5, 0.5),
    ("toilet", "white", [235, 235, 235], 11.5, 0.6),
    ("bathtub", "white", [225, 230, 235], 10.0, 3.5),
    ("bed", "blue", [50, 80, 200], 1.5, 6.5),
    ("wardrobe", "brown", [120, 80, 40], 4.5, 7.5),
    ("shoe rack", "grey", [120, 120, 120], 6.0, 5.0),
    ("desk", "brown", [140, 100, 60], 9.5, 7.5),
    ("bookshelf", "yellow", [220, 200, 60], 11.5, 5.0),
];

const CATEGORIES: &[&str] = &["object", "functional", "spatial", "compositional", "temporal"];

const AFFORDANCE: &[(&str, &str)] = &[
    ("sink", "I need to wash my hands"),
    ("fridge", "I want a cold drink"),
    ("oven", "somewhere to bake bread"),
    ("sofa", "somewhere comfortable to sit"),
    ("tv", "I want to watch the news"),
    ("plant", "the plant needs watering"),
    ("toilet", "I need the toilet"),
    ("bathtub", "I want to take a bath"),
    ("bed", "I am tired and want to sleep"),
    ("wardrobe", "I need a clean shirt"),
    ("shoe rack", "I need to put my shoes away"),
    ("desk", "I need to charge my phone"),
    ("bookshelf", "a quiet place to read"),
];

fn room_at(x: f32, y: f32) -> usize {
    ROOMS
        .iter()
        .position(|(_, _, (x0, y0, x1, y1))| x >= *x0 && x < *x1 && y >= *y0 && y < *y1)
        .unwrap_or(4)
}

fn nearest_object(x: f32, y: f32) -> (usize, f32) {
    OBJECTS
        .iter()
        .enumerate()
        .map(|(i, o)| (i, ((o.3 - x).powi(2) + (o.4 - y).powi(2)).sqrt()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((0, f32::MAX))
}

fn normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
}

fn cosine(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Seeded basis vectors: one per room and one per object, shared by images and captions.
struct Basis {
    dim: usize,
    rooms: Vec<Vec<f32>>,
    objects: Vec<Vec<f32>>,
}

impl Basis {
    fn new(dim: usize, rng: &mut ChaCha8Rng) -> Self {
        let draw = |rng: &mut ChaCha8Rng| {
            let mut v: Vec<f32> = (0..dim).map(|_| rng.random::<f32>() - 0.5).collect();
            normalise(&mut v);
            v
        };
        Self {
            dim,
            rooms: (0..ROOMS.len()).map(|_| draw(rng)).collect(),
            objects: (0..OBJECTS.len()).map(|_| draw(rng)).collect(),
        }
    }

    /// Image embedding at a pose: room, nearest object weighted by closeness, heading, noise.
    fn image(&self, x: f32, y: f32, yaw: f32, rng: &mut ChaCha8Rng) -> Vec<f32> {
        let room = room_at(x, y);
        let (obj, d) = nearest_object(x, y);
        let w = (1.0 / (1.0 + d)).min(1.0);
        let mut v: Vec<f32> = (0..self.dim)
            .map(|i| {
                0.8 * self.rooms[room][i]
                    + 1.2 * w * self.objects[obj][i]
                    + 0.15 * (yaw + i as f32).sin() / (self.dim as f32).sqrt()
                    + 0.05 * (rng.random::<f32>() - 0.5)
            })
            .collect();
        normalise(&mut v);
        v
    }

    /// Caption text embedding: room and object, no pose noise.
    fn caption(&self, room: usize, obj: usize) -> Vec<f32> {
        let mut v: Vec<f32> =
            (0..self.dim).map(|i| 0.7 * self.rooms[room][i] + 1.0 * self.objects[obj][i]).collect();
        normalise(&mut v);
        v
    }
}

fn caption_of(room: usize, obj: usize) -> String {
    let o = OBJECTS[obj];
    format!("a {} {} in the {}", o.1, o.0, ROOMS[room].0)
}

/// Draws a tiny frame: wall in the room's colour, floor, and the nearest object as a block
/// whose size falls with distance.
fn render_png(x: f32, y: f32, size: (u32, u32)) -> Result<Vec<u8>, JobError> {
    let (w, h) = size;
    let room = room_at(x, y);
    let (obj, d) = nearest_object(x, y);
    let wall = ROOMS[room].1;
    let col = OBJECTS[obj].2;
    let half = (w as f32 * (0.45 / (1.0 + d))).max(1.0) as u32;
    let img = image::RgbImage::from_fn(w, h, |px, py| {
        let in_obj = px + half >= w / 2 && px < w / 2 + half && py >= h / 3 && py < 5 * h / 6;
        if in_obj {
            image::Rgb(col)
        } else if py < h / 2 {
            image::Rgb(wall)
        } else {
            image::Rgb([110, 90, 70])
        }
    });
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).map_err(|e| JobError::Image(e.to_string()))?;
    Ok(out.into_inner())
}

/// Epoch of the sample data: 2025-01-06T09:00:00Z, fixed so the lake is reproducible.
const EPOCH_MICROS: i64 = 1_736_154_000_000_000;
/// Simulated time per step (the paper's 5 Hz control rate).
const STEP_MICROS: i64 = 200_000;

struct MemEntry {
    row: MemoryRow,
    room: usize,
    obj: usize,
}

/// The job.
#[derive(Debug, Clone)]
pub struct SampleLakeJob {
    pub config: SampleLakeConfig,
}

impl SampleLakeJob {
    pub fn new(config: SampleLakeConfig) -> Self {
        Self { config }
    }

    /// Writes the sample into `lake` (normally a fresh one). Checkpoint files go to
    /// `checkpoint_dir` (relative paths are recorded relative to it).
    pub async fn run(
        &self,
        lake: &Lake,
        checkpoint_dir: &Path,
    ) -> Result<SampleLakeSummary, JobError> {
        let cfg = &self.config;
        let dim = lake.schema_options().embedding_dim as usize;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let basis = Basis::new(dim, &mut rng);
        let mut summary = SampleLakeSummary::default();
        let mut count = |table: &str, n: usize| {
            *summary.rows.entry(table.to_string()).or_default() += n as u64;
        };

        // Gallery: one or more "internet" views of every object category.
        let mut gallery = Vec::new();
        for g in 0..cfg.gallery_size {
            let obj = g % OBJECTS.len();
            let o = OBJECTS[obj];
            let (x, y) =
                (o.3 + 0.4 * (rng.random::<f32>() - 0.5), o.4 + 0.4 * (rng.random::<f32>() - 0.5));
            let room = room_at(o.3, o.4);
            let mut e = basis.image(x, y, 0.0, &mut rng);
            // Gallery images come from other homes: shift away from this house's rooms.
            for (i, v) in e.iter_mut().enumerate() {
                *v -= 0.3 * basis.rooms[room][i];
            }
            normalise(&mut e);
            gallery.push(GalleryRow {
                gallery_id: format!("gallery-{g:04}"),
                image: render_png(x, y, cfg.image_size)?,
                image_format: "png".into(),
                caption: format!("a {} {}", o.1, o.0),
                embedding: Embedding(e),
                source: "synthetic".into(),
            });
        }
        let gallery_ctx = WriteContext::new("sample_lake", "sample/gallery").with_params(cfg);
        lake.append(&gallery, &gallery_ctx).await?;
        count("gallery", gallery.len());

        // Held-out instructions: one per object per category, cycled.
        let mut held_out = Vec::new();
        for i in 0..cfg.held_out_instructions {
            let obj = i % OBJECTS.len();
            let cat = CATEGORIES[i % CATEGORIES.len()];
            held_out.push(InstructionRow {
                instruction_id: format!("heldout-{i:04}"),
                run_id: "heldout".into(),
                round: 0,
                text: instruction_text(cat, obj, room_at(OBJECTS[obj].3, OBJECTS[obj].4), i),
                category: cat.into(),
                memory_version: 0,
                held_out: true,
                created_at: TimestampMicros(EPOCH_MICROS),
            });
        }
        lake.append(&held_out, &WriteContext::new("sample_lake", "sample/heldout")).await?;
        count("instructions", held_out.len());

        std::fs::create_dir_all(checkpoint_dir)
            .map_err(|e| JobError::Io { path: checkpoint_dir.display().to_string(), source: e })?;

        // The memory persists across runs in the same home, as a robot's would.
        let mut memory: Vec<MemEntry> = Vec::new();
        let mut last_key: Option<Vec<f32>> = None;
        for r in 0..cfg.runs {
            let run_id = format!("sample-run-{r:02}");
            let writer = format!("{run_id}/explorer");
            let run_seed = cfg.seed.wrapping_mul(1_000_003).wrapping_add(r as u64);
            let mut rng = ChaCha8Rng::seed_from_u64(run_seed);
            let run_start = EPOCH_MICROS + r as i64 * 86_400_000_000;
            lake.append(
                &[RunRow {
                    run_id: run_id.clone(),
                    kind: "sample".into(),
                    started_at: TimestampMicros(run_start),
                    seed: run_seed as i64,
                    config_json: serde_json::to_string(cfg)?,
                    code_version: env!("CARGO_PKG_VERSION").into(),
                    scene: Some("sample-six-rooms".into()),
                    source: "synthetic".into(),
                }],
                &WriteContext::new("sample_lake", &writer).with_params(cfg),
            )
            .await?;
            count("runs", 1);

            let mut step_clock = 0i64;
            let mut instructions: Vec<InstructionRow> = Vec::new();
            let mut policy_version = 0i64;

            for ep in 0..cfg.episodes_per_run {
                let episode_id = format!("{run_id}-ep{ep:03}");
                // Self-instruction every 4 episodes (a scaled-down version of every 10).
                if ep % 4 == 0 && !memory.is_empty() {
                    let round = (ep / 4) as i64;
                    let mut round_rows = Vec::new();
                    for (k, m) in memory.iter().enumerate().take(10) {
                        let cat = CATEGORIES[(k + ep) % CATEGORIES.len()];
                        round_rows.push(InstructionRow {
                            instruction_id: format!("{run_id}-r{round}-{k:02}"),
                            run_id: run_id.clone(),
                            round,
                            text: instruction_text(cat, m.obj, m.room, k),
                            category: cat.into(),
                            memory_version: lake.snapshot().await?.versions["memory"] as i64,
                            held_out: false,
                            created_at: TimestampMicros(run_start + step_clock * STEP_MICROS),
                        });
                    }
                    let snap = lake.snapshot().await?;
                    lake.append(
                        &round_rows,
                        &WriteContext::new("self_instruction", &writer).reading(&snap, &["memory"]),
                    )
                    .await?;
                    count("instructions", round_rows.len());
                    instructions = round_rows;
                }

                // Goal: from memory when it has enough entries, else the gallery.
                let sparse = 1.0 - memory.len() as f32 / 20.0;
                let (instruction, goal_source, goal_id, goal_emb, goal_xy, confidence, fallback) =
                    if !instructions.is_empty() && rng.random::<f32>() >= sparse.max(0.0) {
                        let inst = &instructions[rng.random_range(0..instructions.len())];
                        let m = memory
                            .iter()
                            .max_by(|a, b| {
                                let ka = inst.text.contains(OBJECTS[a.obj].0) as u8;
                                let kb = inst.text.contains(OBJECTS[b.obj].0) as u8;
                                ka.cmp(&kb).then(b.row.entry_id.cmp(&a.row.entry_id))
                            })
                            .map(|m| (m.row.entry_id.clone(), m.row.embedding.0.clone(), m.obj));
                        let conf = 0.5 + 0.5 * rng.random::<f32>();
                        match m {
                            Some((id, e, obj)) if conf >= 0.6 => (
                                (Some(inst.instruction_id.clone()), inst.text.clone()),
                                "memory",
                                id,
                                e,
                                (OBJECTS[obj].3, OBJECTS[obj].4),
                                Some(conf),
                                None,
                            ),
                            _ => {
                                let g = &gallery[rng.random_range(0..gallery.len())];
                                let obj = gallery_obj(g);
                                (
                                    (Some(inst.instruction_id.clone()), inst.text.clone()),
                                    "gallery",
                                    g.gallery_id.clone(),
                                    g.embedding.0.clone(),
                                    (OBJECTS[obj].3, OBJECTS[obj].4),
                                    Some(conf),
                                    Some("low_confidence".to_string()),
                                )
                            }
                        }
                    } else {
                        let g = &gallery[rng.random_range(0..gallery.len())];
                        let obj = gallery_obj(g);
                        (
                            (None, format!("go to the {}", OBJECTS[obj].0)),
                            "gallery",
                            g.gallery_id.clone(),
                            g.embedding.0.clone(),
                            (OBJECTS[obj].3, OBJECTS[obj].4),
                            None,
                            Some(
                                if memory.is_empty() { "empty_memory" } else { "sparse_memory" }
                                    .to_string(),
                            ),
                        )
                    };

                // Walk: noisy steps towards the goal, with occasional collisions.
                let (mut x, mut y) =
                    (0.5 + 11.0 * rng.random::<f32>(), 0.5 + 7.0 * rng.random::<f32>());
                let (sx, sy) = (x, y);
                let mut yaw = rng.random::<f32>() * std::f32::consts::TAU - std::f32::consts::PI;
                let syaw = yaw;
                let geodesic = ((goal_xy.0 - x).powi(2) + (goal_xy.1 - y).powi(2)).sqrt();
                let skill = 0.55 + 0.4 * (r as f32 / cfg.runs.max(1) as f32) + 0.02 * ep as f32;
                let mut path = 0.0f32;
                let mut observations = Vec::new();
                let mut transitions = Vec::new();
                let mut keyframes = Vec::new();
                let mut events = Vec::new();
                let mut passed = [false; 3];
                let mut success = false;
                let mut stopped = false;
                let mut steps = 0usize;
                let obs_id = |s: usize| format!("{episode_id}-s{s:03}");
                let mut emb = basis.image(x, y, yaw, &mut rng);
                let mut collision = false;
                observations.push(observation(
                    &obs_id(0),
                    &run_id,
                    &episode_id,
                    0,
                    run_start + step_clock * STEP_MICROS,
                    (x, y, yaw),
                    &emb,
                    false,
                    cfg,
                )?);
                for s in 1..=cfg.max_steps {
                    step_clock += 1;
                    steps = s;
                    let (dx, dy) = (goal_xy.0 - x, goal_xy.1 - y);
                    let dist = (dx * dx + dy * dy).sqrt();
                    let heading = dy.atan2(dx)
                        + (1.0 - skill) * 2.0 * (rng.random::<f32>() - 0.5) * std::f32::consts::PI;
                    let step_len = dist.min(0.35);
                    let (nx, ny) = (x + step_len * heading.cos(), y + step_len * heading.sin());
                    collision = !(0.2..11.8).contains(&nx) || !(0.2..7.8).contains(&ny);
                    if !collision {
                        path += ((nx - x).powi(2) + (ny - y).powi(2)).sqrt();
                        x = nx;
                        y = ny;
                    }
                    yaw = heading;
                    let mut action = [0f32; 24];
                    for k in 0..8 {
                        let f = (k + 1) as f32 / 8.0;
                        action[3 * k] = (f * step_len * heading.cos() / 0.35).clamp(-1.0, 1.0);
                        action[3 * k + 1] = (f * step_len * heading.sin() / 0.35).clamp(-1.0, 1.0);
                        action[3 * k + 2] = ((heading - syaw).sin() * f).clamp(-1.0, 1.0);
                    }
                    emb = basis.image(x, y, yaw, &mut rng);
                    let t = run_start + step_clock * STEP_MICROS;
                    observations.push(observation(
                        &obs_id(s),
                        &run_id,
                        &episode_id,
                        s as i64,
                        t,
                        (x, y, yaw),
                        &emb,
                        collision,
                        cfg,
                    )?);
                    // Reward (paper): progress bonuses, success bonus, step and collision costs.
                    let sim = cosine(&emb, &goal_emb);
                    let mut progress = 0.0;
                    for (i, th) in [0.5f32, 0.6, 0.7].iter().enumerate() {
                        if sim >= *th && !passed[i] {
                            passed[i] = true;
                            progress += 2.0;
                        }
                    }
                    let near = ((goal_xy.0 - x).powi(2) + (goal_xy.1 - y).powi(2)).sqrt() < 0.8;
                    let stop = near || s == cfg.max_steps;
                    let succ = stop && near && sim >= 0.75;
                    let reward_success = if succ { 10.0 } else { 0.0 };
                    let reward_collision = if collision { -0.1 } else { 0.0 };
                    transitions.push(TransitionRow {
                        transition_id: format!("{episode_id}-t{s:03}"),
                        run_id: run_id.clone(),
                        episode_id: episode_id.clone(),
                        step: s as i64 - 1,
                        obs_id: obs_id(s - 1),
                        next_obs_id: obs_id(s),
                        goal_id: goal_id.clone(),
                        action: Waypoints(action),
                        stop,
                        reward: reward_success + progress - 0.01 + reward_collision,
                        reward_success,
                        reward_progress: progress,
                        reward_step: -0.01,
                        reward_collision,
                        similarity: sim,
                        done: stop,
                        success: succ,
                        collision,
                        policy_version,
                    });
                    // Keyframes every `keyframe_every` steps, memory update by the paper's rule.
                    if s % cfg.keyframe_every == 0 {
                        let change = last_key.as_ref().map_or(1.0, |k| 1.0 - cosine(k, &emb));
                        if change > cfg.keyframe_change {
                            last_key = Some(emb.clone());
                            let kid = format!("{episode_id}-k{s:03}");
                            keyframes.push(KeyframeRow {
                                keyframe_id: kid,
                                run_id: run_id.clone(),
                                obs_id: obs_id(s),
                                step: s as i64,
                                t: TimestampMicros(t),
                                change_score: change,
                                embedding: Embedding(emb.clone()),
                            });
                            let room = room_at(x, y);
                            let (obj, _) = nearest_object(x, y);
                            let best = memory
                                .iter_mut()
                                .map(|m| (cosine(&m.row.embedding.0, &emb), m))
                                .max_by(|a, b| a.0.total_cmp(&b.0));
                            let memory_version = lake.snapshot().await?.versions["memory"] as i64;
                            let event_id = format!("{episode_id}-m{s:03}");
                            match best {
                                Some((simm, m)) if simm > cfg.novelty_threshold => {
                                    let align_new = cosine(&emb, &m.row.caption_embedding.0);
                                    let align_old =
                                        cosine(&m.row.embedding.0, &m.row.caption_embedding.0);
                                    let kind = if align_new > align_old {
                                        MemoryEventKind::Replace
                                    } else {
                                        MemoryEventKind::SkipWorse
                                    };
                                    if kind == MemoryEventKind::Replace {
                                        m.row.embedding = Embedding(emb.clone());
                                        m.row.image = observations
                                            .last()
                                            .map(|o: &ObservationRow| o.image.clone())
                                            .unwrap_or_default();
                                        m.row.timestamp = TimestampMicros(t);
                                        m.row.source_obs_id = obs_id(s);
                                        m.row.pose_x = Some(x);
                                        m.row.pose_y = Some(y);
                                        m.row.pose_yaw = Some(yaw);
                                        m.row.revision += 1;
                                    }
                                    events.push(MemoryEventRow {
                                        event_id,
                                        run_id: run_id.clone(),
                                        t: TimestampMicros(t),
                                        kind: kind.to_string(),
                                        entry_id: Some(m.row.entry_id.clone()),
                                        obs_id: obs_id(s),
                                        similarity: Some(simm),
                                        align_new: Some(align_new),
                                        align_old: Some(align_old),
                                        memory_version,
                                        reason: None,
                                    });
                                }
                                other => {
                                    let best_similarity = other.map(|(s, _)| s);
                                    let entry_id = format!("mem-{:04}", memory.len());
                                    events.push(MemoryEventRow {
                                        event_id,
                                        run_id: run_id.clone(),
                                        t: TimestampMicros(t),
                                        kind: MemoryEventKind::Insert.to_string(),
                                        entry_id: Some(entry_id.clone()),
                                        obs_id: obs_id(s),
                                        similarity: best_similarity,
                                        align_new: None,
                                        align_old: None,
                                        memory_version,
                                        reason: None,
                                    });
                                    memory.push(MemEntry {
                                        row: MemoryRow {
                                            entry_id,
                                            image: observations
                                                .last()
                                                .map(|o: &ObservationRow| o.image.clone())
                                                .unwrap_or_default(),
                                            image_format: "png".into(),
                                            caption: caption_of(room, obj),
                                            timestamp: TimestampMicros(t),
                                            embedding: Embedding(emb.clone()),
                                            caption_embedding: Embedding(basis.caption(room, obj)),
                                            pose_x: Some(x),
                                            pose_y: Some(y),
                                            pose_yaw: Some(yaw),
                                            source_obs_id: obs_id(s),
                                            revision: 0,
                                        },
                                        room,
                                        obj,
                                    });
                                }
                            }
                        }
                    }
                    if stop {
                        stopped = near;
                        success = succ;
                        break;
                    }
                }
                let _ = collision;
                let snap = lake.snapshot().await?;
                let ctx = WriteContext::new("explore", &writer)
                    .reading(&snap, &["memory", "instructions", "checkpoints"]);
                lake.append(&observations, &ctx).await?;
                count("observations", observations.len());
                let features: Vec<FeatureRow> = observations.iter().map(sample_features).collect();
                let snap = lake.snapshot().await?;
                lake.append(
                    &features,
                    &WriteContext::new("features", &writer)
                        .reading(&snap, &["observations"])
                        .with_params(&serde_json::json!({"encoder": SAMPLE_ENCODER})),
                )
                .await?;
                count("features", features.len());
                lake.append(&transitions, &ctx).await?;
                count("transitions", transitions.len());
                if !keyframes.is_empty() {
                    lake.append(
                        &keyframes,
                        &WriteContext::new("keyframes", &writer).reading(&snap, &["observations"]),
                    )
                    .await?;
                    count("keyframes", keyframes.len());
                }
                if !events.is_empty() {
                    let changed: Vec<MemoryRow> = {
                        let mut ids: Vec<&str> = events
                            .iter()
                            .filter(|e| {
                                matches!(
                                    e.event_kind(),
                                    Ok(MemoryEventKind::Insert | MemoryEventKind::Replace)
                                )
                            })
                            .filter_map(|e| e.entry_id.as_deref())
                            .collect();
                        ids.sort_unstable();
                        ids.dedup();
                        memory
                            .iter()
                            .filter(|m| ids.contains(&m.row.entry_id.as_str()))
                            .map(|m| m.row.clone())
                            .collect()
                    };
                    let mctx = WriteContext::new("memory_update", &writer)
                        .reading(&snap, &["keyframes", "memory"]);
                    if !changed.is_empty() {
                        lake.upsert("entry_id", &changed, &mctx).await?;
                    }
                    lake.append(&events, &mctx).await?;
                    count("memory_events", events.len());
                }
                let spl = if success { geodesic / geodesic.max(path).max(1e-6) } else { 0.0 };
                lake.append(
                    &[EpisodeRow {
                        episode_id: episode_id.clone(),
                        run_id: run_id.clone(),
                        index: ep as i64,
                        scene: Some("sample-six-rooms".into()),
                        instruction_id: instruction.0,
                        instruction: instruction.1,
                        goal_source: goal_source.into(),
                        goal_id,
                        confidence,
                        fallback_reason: fallback,
                        start_x: sx,
                        start_y: sy,
                        start_yaw: syaw,
                        outcome: if success {
                            "success"
                        } else if stopped {
                            "stopped_short"
                        } else {
                            "timeout"
                        }
                        .into(),
                        success,
                        spl: Some(spl),
                        length: steps as i64,
                        policy_version,
                        started_at: TimestampMicros(
                            run_start + (step_clock - steps as i64) * STEP_MICROS,
                        ),
                    }],
                    &ctx,
                )
                .await?;
                count("episodes", 1);

                // Two checkpoints per run (policy and critic) every 4 episodes.
                if ep % 4 == 3 {
                    policy_version += 1;
                    let snap = lake.snapshot().await?;
                    let mut rows = Vec::new();
                    for kind in ["policy", "critic"] {
                        let file = format!("{run_id}-{kind}-v{policy_version:03}.safetensors");
                        write_tiny_checkpoint(
                            &checkpoint_dir.join(&file),
                            run_seed ^ policy_version as u64,
                        )?;
                        rows.push(CheckpointRow {
                            checkpoint_id: format!("{run_id}-{kind}-v{policy_version:03}"),
                            run_id: run_id.clone(),
                            kind: kind.into(),
                            version: policy_version,
                            path: format!("checkpoints/{file}"),
                            trained_from: ["transitions", "episodes"]
                                .iter()
                                .map(|t| format!("{t}@{}", snap.versions[*t]))
                                .collect(),
                            train_step: policy_version * 100,
                            metrics_json: format!("{{\"synthetic\":true,\"skill\":{skill:.3}}}"),
                            created_at: TimestampMicros(run_start + step_clock * STEP_MICROS),
                        });
                    }
                    lake.append(
                        &rows,
                        &WriteContext::new("cql", format!("{run_id}/optimiser"))
                            .reading(&snap, &["transitions", "episodes"]),
                    )
                    .await?;
                    count("checkpoints", rows.len());
                }
            }

            // Evaluate the run's last policy checkpoint on the held-out set.
            let ckpt = format!("{run_id}-policy-v{policy_version:03}");
            let skill = 0.55 + 0.4 * ((r + 1) as f32 / cfg.runs.max(1) as f32);
            let evals: Vec<EvaluationRow> = held_out
                .iter()
                .enumerate()
                .map(|(i, h)| {
                    let success_gt = rng.random::<f32>() < skill;
                    let success_reward =
                        if rng.random::<f32>() < 0.9 { success_gt } else { !success_gt };
                    let length = 20 + rng.random_range(0..80);
                    EvaluationRow {
                        evaluation_id: format!("{ckpt}-eval{i:04}"),
                        checkpoint_id: ckpt.clone(),
                        method: "alldaynav".into(),
                        scene: "sample-six-rooms".into(),
                        instruction_id: h.instruction_id.clone(),
                        success_reward,
                        success_gt,
                        spl: if success_gt { 0.4 + 0.5 * rng.random::<f32>() } else { 0.0 },
                        length,
                        created_at: TimestampMicros(
                            run_start + (step_clock + i as i64) * STEP_MICROS,
                        ),
                    }
                })
                .collect();
            let snap = lake.snapshot().await?;
            lake.append(
                &evals,
                &WriteContext::new("evaluate", format!("{run_id}/eval"))
                    .reading(&snap, &["checkpoints", "instructions"]),
            )
            .await?;
            count("evaluations", evals.len());
            info!(run = run_id, memory = memory.len(), "sample run written");
        }
        // Hindsight samples of every walk, by the real relabelling job (its default rule).
        let relabelled = alldaynav_nav::hindsight::relabel(
            lake,
            &alldaynav_nav::hindsight::RelabelConfig {
                success_bonus: crate::reward::RewardConfig::default().success_bonus,
                ..Default::default()
            },
        )
        .await?;
        count("hindsight", relabelled.samples as usize);
        let memory_rows = lake.count_rows("memory", None).await?;
        summary.rows.insert("memory".into(), memory_rows);
        Ok(summary)
    }
}

fn gallery_obj(g: &GalleryRow) -> usize {
    OBJECTS.iter().position(|o| g.caption.ends_with(o.0)).unwrap_or(0)
}

fn instruction_text(category: &str, obj: usize, room: usize, k: usize) -> String {
    let o = OBJECTS[obj];
    match category {
        "object" => format!("go to the {} {}", o.1, o.0),
        "functional" => AFFORDANCE
            .iter()
            .find(|(c, _)| *c == o.0)
            .map(|(_, t)| t.to_string())
            .unwrap_or_else(|| format!("I need the {}", o.0)),
        "spatial" => format!("the {} in the {}", o.0, ROOMS[room].0),
        "compositional" => format!("the {} {} near the {} wall", o.1, o.0, ROOMS[room].0),
        _ => format!("the {} I saw {} minutes ago", o.0, 1 + k % 9),
    }
}

/// The encoder name of the sample lake's features: synthetic, like its embeddings.
pub const SAMPLE_ENCODER: &str = "synthetic-sample";

/// A frame's synthetic features: 48 cells of 8 numbers, a seeded function of its embedding
/// (the real ones come from `alldaynav features`), quantised as the real ones are.
fn sample_features(o: &ObservationRow) -> FeatureRow {
    let emb = o.embedding.as_ref().map(|e| e.0.clone()).unwrap_or_default();
    let (cells, dim) = (48usize, 8usize);
    let v: Vec<f32> = (0..cells * dim)
        .map(|i| emb.get((i * 7) % emb.len().max(1)).copied().unwrap_or(0.0) * 8.0)
        .collect();
    FeatureRow {
        obs_id: o.obs_id.clone(),
        run_id: o.run_id.clone(),
        encoder: SAMPLE_ENCODER.into(),
        encoder_hash: "sample".into(),
        cells: cells as i32,
        cell_dim: dim as i32,
        features: alldaynav_models::nav::features::quantise(&v),
    }
}

fn observation(
    obs_id: &str,
    run_id: &str,
    episode_id: &str,
    step: i64,
    t: i64,
    pose: (f32, f32, f32),
    emb: &[f32],
    collision: bool,
    cfg: &SampleLakeConfig,
) -> Result<ObservationRow, JobError> {
    Ok(ObservationRow {
        obs_id: obs_id.to_string(),
        run_id: run_id.to_string(),
        episode_id: Some(episode_id.to_string()),
        step,
        t: TimestampMicros(t),
        pose_x: Some(pose.0),
        pose_y: Some(pose.1),
        pose_yaw: Some(pose.2),
        pose_source: "sim".into(),
        image: render_png(pose.0, pose.1, cfg.image_size)?,
        image_format: "png".into(),
        width: cfg.image_size.0 as i32,
        height: cfg.image_size.1 as i32,
        embedding: Some(Embedding(emb.to_vec())),
        collision,
    })
}

/// Writes a small real safetensors file (two seeded tensors) standing for a checkpoint.
fn write_tiny_checkpoint(path: &Path, seed: u64) -> Result<(), JobError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let w: Vec<f32> = (0..64).map(|_| rng.random::<f32>() - 0.5).collect();
    let b: Vec<f32> = (0..8).map(|_| 0.0).collect();
    let dev = candle_core::Device::Cpu;
    let tensors = std::collections::HashMap::from([
        ("head.weight".to_string(), candle_core::Tensor::from_vec(w, (8, 8), &dev)?),
        ("head.bias".to_string(), candle_core::Tensor::from_vec(b, 8, &dev)?),
    ]);
    candle_core::safetensors::save(&tensors, path)?;
    Ok(())
}

impl From<LakeError> for JobError {
    fn from(e: LakeError) -> Self {
        JobError::Lake(e)
    }
}
