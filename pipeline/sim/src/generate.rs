//! Procedural scenes: any number of distinct homes from a seed, for pretraining, plus the
//! held-out evaluation set (S1-S5, the large scene and the dynamic scene), which the
//! training generator never produces.

use std::collections::BTreeSet;
use std::hash::{Hash, Hasher};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::geometry::{Grid, check_reachability, main_component, viewpoint};
use crate::scene::{
    DoorSpec, EventKind, EventSpec, ObjectSpec, RoomSpec, SCENE_FORMAT_VERSION, SceneFile, Side,
    WindowSpec,
};
use crate::vocab::{CATEGORIES, Shape};

/// Generator settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeneratorConfig {
    /// Plan width and depth ranges, metres.
    pub width: (f32, f32),
    pub depth: (f32, f32),
    pub rooms: (usize, usize),
    /// Objects per room (besides rugs).
    pub objects_per_room: (usize, usize),
}

impl Default for GeneratorConfig {
    fn default() -> Self {
        Self { width: (8.0, 12.0), depth: (6.0, 9.0), rooms: (4, 6), objects_per_room: (2, 5) }
    }
}

impl GeneratorConfig {
    /// A home at least four times the area of a default one.
    pub fn large() -> Self {
        Self { width: (22.0, 24.0), depth: (16.0, 18.0), rooms: (11, 14), objects_per_room: (2, 5) }
    }
}

const KINDS: &[&str] = &[
    "living room",
    "kitchen",
    "bedroom",
    "bathroom",
    "office",
    "hallway",
    "dining room",
    "laundry room",
    "bedroom",
    "office",
    "living room",
    "bedroom",
    "bathroom",
    "kitchen",
];

/// Uniform in [lo, hi), or `lo` when the range is empty.
fn uniform(rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> f32 {
    if hi > lo { rng.random_range(lo..hi) } else { lo }
}

fn snap(v: f32) -> f32 {
    (v * 2.0).round() / 2.0
}

/// Splits the plan into rooms by recursive binary partition (rooms at least 2.5 m a side).
fn partition(rng: &mut ChaCha8Rng, w: f32, h: f32, n: usize) -> Vec<[f32; 4]> {
    let mut rooms = vec![[0.0, 0.0, w, h]];
    let mut guard = 0;
    while rooms.len() < n && guard < 200 {
        guard += 1;
        rooms.sort_by(|a, b| {
            ((b[2] - b[0]) * (b[3] - b[1])).total_cmp(&((a[2] - a[0]) * (a[3] - a[1])))
        });
        let pick = rng.random_range(0..rooms.len().min(2));
        let r = rooms[pick];
        let (rw, rh) = (r[2] - r[0], r[3] - r[1]);
        let vertical = if (rw - rh).abs() < 1.0 { rng.random_bool(0.5) } else { rw > rh };
        let len = if vertical { rw } else { rh };
        if len < 5.0 {
            continue;
        }
        let cut = snap(uniform(rng, 2.5, len - 2.5));
        rooms.remove(pick);
        if vertical {
            rooms.push([r[0], r[1], r[0] + cut, r[3]]);
            rooms.push([r[0] + cut, r[1], r[2], r[3]]);
        } else {
            rooms.push([r[0], r[1], r[2], r[1] + cut]);
            rooms.push([r[0], r[1] + cut, r[2], r[3]]);
        }
    }
    rooms.sort_by(|a, b| {
        (a[1], a[0]).partial_cmp(&(b[1], b[0])).unwrap_or(std::cmp::Ordering::Equal)
    });
    rooms
}

/// The shared wall of two rooms: (vertical, fixed coordinate, lo, hi), if at least 1.4 m long.
fn shared_wall(a: [f32; 4], b: [f32; 4]) -> Option<(bool, f32, f32, f32)> {
    let e = 1e-4;
    if (a[2] - b[0]).abs() < e || (b[2] - a[0]).abs() < e {
        let x = if (a[2] - b[0]).abs() < e { a[2] } else { a[0] };
        let (lo, hi) = (a[1].max(b[1]), a[3].min(b[3]));
        return (hi - lo >= 1.4).then_some((true, x, lo, hi));
    }
    if (a[3] - b[1]).abs() < e || (b[3] - a[1]).abs() < e {
        let y = if (a[3] - b[1]).abs() < e { a[3] } else { a[1] };
        let (lo, hi) = (a[0].max(b[0]), a[2].min(b[2]));
        return (hi - lo >= 1.4).then_some((false, y, lo, hi));
    }
    None
}

/// Generates one scene from `seed`. The result always validates and passes the
/// reachability checks (objects without a reachable viewpoint are left out).
pub fn generate(seed: u64, cfg: &GeneratorConfig, name: &str) -> SceneFile {
    for attempt in 0..64u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(
            seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(attempt),
        );
        if let Some(file) = try_generate(&mut rng, cfg, name) {
            return file;
        }
    }
    // Unreachable in practice; a single empty room is always valid.
    SceneFile {
        format: "alldaynav-scene".into(),
        version: SCENE_FORMAT_VERSION,
        name: name.into(),
        rooms: vec![RoomSpec {
            name: "living room".into(),
            kind: "living room".into(),
            rect: [0.0, 0.0, 6.0, 5.0],
        }],
        doors: vec![],
        windows: vec![],
        objects: vec![ObjectSpec {
            id: "sofa-1".into(),
            category: "sofa".into(),
            colour: "red".into(),
            size: "medium".into(),
            at: [3.0, 0.6],
            facing: Side::North,
        }],
        starts: vec![[3.0, 3.0, 0.0]],
        events: vec![],
    }
}

fn try_generate(rng: &mut ChaCha8Rng, cfg: &GeneratorConfig, name: &str) -> Option<SceneFile> {
    let w = snap(rng.random_range(cfg.width.0..=cfg.width.1));
    let h = snap(rng.random_range(cfg.depth.0..=cfg.depth.1));
    let n = rng.random_range(cfg.rooms.0..=cfg.rooms.1);
    let rects = partition(rng, w, h, n);
    let mut kinds: Vec<&str> = KINDS.iter().take(rects.len()).copied().collect();
    kinds.shuffle(rng);
    let mut counts = std::collections::BTreeMap::<&str, usize>::new();
    let rooms: Vec<RoomSpec> = rects
        .iter()
        .zip(&kinds)
        .map(|(r, k)| {
            let c = counts.entry(k).or_default();
            *c += 1;
            let name = if *c == 1 { k.to_string() } else { format!("{k} {c}") };
            RoomSpec { name, kind: k.to_string(), rect: *r }
        })
        .collect();
    // Doors: a random spanning tree over adjacent rooms plus a few extra.
    let mut edges = Vec::new();
    for i in 0..rooms.len() {
        for j in i + 1..rooms.len() {
            if let Some(wall) = shared_wall(rooms[i].rect, rooms[j].rect) {
                edges.push((i, j, wall));
            }
        }
    }
    edges.shuffle(rng);
    let mut parent: Vec<usize> = (0..rooms.len()).collect();
    fn find(p: &mut [usize], i: usize) -> usize {
        let mut i = i;
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    let mut doors = Vec::new();
    for (i, j, (vertical, fixed, lo, hi)) in edges {
        let (a, b) = (find(&mut parent, i), find(&mut parent, j));
        if a == b && !rng.random_bool(0.25) {
            continue;
        }
        parent[a] = b;
        let width = [0.9f32, 1.0, 1.2][rng.random_range(0..3)];
        let margin = width / 2.0 + 0.15;
        let pos = snap(uniform(rng, lo + margin, hi - margin));
        let pos = pos.clamp(lo + margin, hi - margin);
        let at = if vertical { [fixed, pos] } else { [pos, fixed] };
        doors.push(DoorSpec { rooms: [rooms[i].name.clone(), rooms[j].name.clone()], at, width });
    }
    // Windows on outer walls.
    let mut windows = Vec::new();
    for r in &rooms {
        let [x0, y0, x1, y1] = r.rect;
        let mut sides = Vec::new();
        if y1 >= h - 1e-4 {
            sides.push((Side::North, x0, x1));
        }
        if y0 <= 1e-4 {
            sides.push((Side::South, x0, x1));
        }
        if x1 >= w - 1e-4 {
            sides.push((Side::East, y0, y1));
        }
        if x0 <= 1e-4 {
            sides.push((Side::West, y0, y1));
        }
        if sides.is_empty() || !rng.random_bool(0.7) {
            continue;
        }
        let (side, lo, hi) = sides[rng.random_range(0..sides.len())];
        let span = (hi - lo - 0.6).min(if rng.random_bool(0.3) { 3.0 } else { 1.2 });
        if span < 0.6 {
            continue;
        }
        let from = snap(uniform(rng, lo + 0.3, hi - 0.3 - span)).max(lo + 0.3);
        windows.push(WindowSpec {
            room: r.name.clone(),
            side,
            from,
            to: (from + span).min(hi - 0.3),
        });
    }
    let mut file = SceneFile {
        format: "alldaynav-scene".into(),
        version: SCENE_FORMAT_VERSION,
        name: name.into(),
        rooms,
        doors,
        windows,
        objects: vec![],
        starts: vec![],
        events: vec![],
    };
    file.validate().ok()?;
    // Objects: against walls, facing into the room; each kept only if the scene stays valid.
    let mut per_cat = std::collections::BTreeMap::<&str, usize>::new();
    for r in file.rooms.clone() {
        let fits: Vec<_> = CATEGORIES
            .iter()
            .filter(|c| c.rooms.contains(&r.kind.as_str()) && c.shape != Shape::Flat)
            .collect();
        let k = rng.random_range(cfg.objects_per_room.0..=cfg.objects_per_room.1).min(fits.len());
        let mut chosen: Vec<_> = fits.clone();
        chosen.shuffle(rng);
        let mut wanted: Vec<_> = chosen.into_iter().take(k).collect();
        if rng.random_bool(0.4)
            && let Some(rug) = CATEGORIES
                .iter()
                .find(|c| c.shape == Shape::Flat && c.rooms.contains(&r.kind.as_str()))
        {
            wanted.push(rug);
        }
        for cat in wanted {
            let colour = cat.colours[rng.random_range(0..cat.colours.len())];
            let size = ["small", "medium", "medium", "large"][rng.random_range(0..4)];
            let n = per_cat.entry(cat.name).or_default();
            *n += 1;
            let id = format!("{}-{}", cat.name.replace(' ', "-"), n);
            for _ in 0..25 {
                let [x0, y0, x1, y1] = r.rect;
                let (at, facing) = if cat.shape == Shape::Flat {
                    ([snap((x0 + x1) / 2.0), snap((y0 + y1) / 2.0)], Side::North)
                } else {
                    let scale = crate::vocab::size_scale(size).unwrap_or(1.0);
                    let d = cat.depth * scale / 2.0 + 0.07;
                    match rng.random_range(0..4) {
                        0 => ([uniform(rng, x0 + 0.8, x1 - 0.8), y0 + d], Side::North),
                        1 => ([uniform(rng, x0 + 0.8, x1 - 0.8), y1 - d], Side::South),
                        2 => ([x0 + d, uniform(rng, y0 + 0.8, y1 - 0.8)], Side::East),
                        _ => ([x1 - d, uniform(rng, y0 + 0.8, y1 - 0.8)], Side::West),
                    }
                };
                let at = [(at[0] * 20.0).round() / 20.0, (at[1] * 20.0).round() / 20.0];
                file.objects.push(ObjectSpec {
                    id: id.clone(),
                    category: cat.name.into(),
                    colour: colour.into(),
                    size: size.into(),
                    at,
                    facing,
                });
                if file.validate().is_ok() {
                    break;
                }
                file.objects.pop();
            }
        }
    }
    // Keep only objects with a reachable viewpoint, and require every room to be reachable.
    let scene = file.validate().ok()?;
    let grid = Grid::build(&scene);
    let main = main_component(&grid);
    let keep: BTreeSet<String> = (0..scene.objects.len())
        .filter(|k| viewpoint(&scene, &grid, &main, *k).is_some())
        .map(|k| scene.objects[k].id.clone())
        .collect();
    file.objects.retain(|o| keep.contains(&o.id));
    let scene = file.validate().ok()?;
    let main = check_reachability(&scene, &Grid::build(&scene)).ok()?;
    if file.objects.len() < file.rooms.len() {
        return None;
    }
    // Fixed start poses for evaluation: spread over the reachable cells.
    let scene = file.validate().ok()?;
    let grid = Grid::build(&scene);
    let cells: Vec<usize> = (0..main.len()).filter(|c| main[*c] && grid.passable[*c]).collect();
    for k in 0..5 {
        let c = cells[(k * 7919 + rng.random_range(0..cells.len())) % cells.len()];
        let p = grid.centre_of(c);
        let yaw = [0.0f32, 90.0, 180.0, -90.0][rng.random_range(0..4)];
        file.starts.push([(p[0] * 20.0).round() / 20.0, (p[1] * 20.0).round() / 20.0, yaw]);
    }
    let scene = file.validate().ok()?;
    check_reachability(&scene, &Grid::build(&scene)).ok()?;
    Some(file)
}

/// A fingerprint of a scene's layout and furniture (not its name or schedule).
pub fn fingerprint(file: &SceneFile) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    let body =
        serde_json::json!({"rooms": file.rooms, "doors": file.doors, "objects": file.objects});
    body.to_string().hash(&mut h);
    h.finish()
}

/// Seeds of the held-out evaluation scenes (never used for training scenes).
const EVAL_SEEDS: [(&str, u64); 7] = [
    ("S1", 0xE7A1_0001),
    ("S2", 0xE7A1_0002),
    ("S3", 0xE7A1_0003),
    ("S4", 0xE7A1_0004),
    ("S5", 0xE7A1_0005),
    ("large", 0xE7A1_0100),
    ("dynamic", 0xE7A1_0200),
];

/// The evaluation scenes as the generator makes them (the committed files in
/// `data_samples/scenes/` are these, and a test keeps them equal).
pub fn eval_scene(name: &str) -> Option<SceneFile> {
    let (_, seed) = EVAL_SEEDS.iter().find(|(n, _)| *n == name)?;
    let mut file = match name {
        "large" => generate(*seed, &GeneratorConfig::large(), name),
        _ => generate(
            *seed,
            &GeneratorConfig { width: (10.0, 10.0), depth: (8.0, 8.0), ..Default::default() },
            name,
        ),
    };
    if name == "dynamic" {
        add_schedule(&mut file, *seed);
    }
    Some(file)
}

/// Names of the evaluation scenes.
pub fn eval_scene_names() -> Vec<&'static str> {
    EVAL_SEEDS.iter().map(|(n, _)| *n).collect()
}

/// The dynamic scene's schedule: after episode 30 two objects move, one is removed and one
/// is added (the paper's abrupt change), each checked to keep the scene valid.
fn add_schedule(file: &mut SceneFile, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xD1);
    let at = 30;
    let mut ids: Vec<String> =
        file.objects.iter().filter(|o| o.category != "rug").map(|o| o.id.clone()).collect();
    ids.shuffle(&mut rng);
    let try_event = |file: &mut SceneFile, ev: EventSpec| {
        file.events.push(ev);
        let ok = file
            .validate_at_episode(at)
            .ok()
            .is_some_and(|s| check_reachability(&s, &Grid::build(&s)).is_ok());
        if !ok {
            file.events.pop();
        }
        ok
    };
    let mut moved = 0;
    for id in ids.iter() {
        if moved == 2 {
            break;
        }
        for _ in 0..30 {
            let r = &file.rooms[rng.random_range(0..file.rooms.len())];
            let to = [
                snap(rng.random_range(r.rect[0] + 0.8..r.rect[2] - 0.8)),
                snap(rng.random_range(r.rect[1] + 0.8..r.rect[3] - 0.8)),
            ];
            if try_event(
                file,
                EventSpec {
                    after_episode: at,
                    change: EventKind::Move { object: id.clone(), to, facing: None },
                },
            ) {
                moved += 1;
                break;
            }
        }
    }
    if let Some(id) = ids.last().cloned() {
        try_event(file, EventSpec { after_episode: at, change: EventKind::Remove { object: id } });
    }
    for _ in 0..30 {
        let r = &file.rooms[rng.random_range(0..file.rooms.len())];
        let to = [
            snap(rng.random_range(r.rect[0] + 0.8..r.rect[2] - 0.8)),
            snap(rng.random_range(r.rect[1] + 0.8..r.rect[3] - 0.8)),
        ];
        let obj = ObjectSpec {
            id: "plant-new".into(),
            category: "plant".into(),
            colour: "green".into(),
            size: "large".into(),
            at: to,
            facing: Side::North,
        };
        if try_event(file, EventSpec { after_episode: at, change: EventKind::Add { object: obj } })
        {
            break;
        }
    }
}

/// A training scene: `generate` with a seed namespace disjoint from the evaluation seeds,
/// redrawn whenever its fingerprint equals an evaluation scene's.
pub fn training_scene(seed: u64) -> SceneFile {
    // Generating the seven evaluation scenes costs more than one training scene: once.
    static EVAL: std::sync::OnceLock<BTreeSet<u64>> = std::sync::OnceLock::new();
    let eval = EVAL.get_or_init(|| {
        eval_scene_names().iter().filter_map(|n| eval_scene(n)).map(|f| fingerprint(&f)).collect()
    });
    let mut k = 0u64;
    loop {
        let file = generate(
            seed.wrapping_mul(2).wrapping_add(k << 40) ^ 0x7A1A_0000_0000,
            &GeneratorConfig::default(),
            &format!("train-{seed}"),
        );
        if !eval.contains(&fingerprint(&file)) {
            return file;
        }
        k += 1;
    }
}
