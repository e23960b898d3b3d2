//! Simulator tests: geometry against brute force, determinism, the scene set, bad scene files,
//! motion and the expert.

use rand::{Rng, SeedableRng};

use crate::env::{Action, Environment, EpisodeSpec, GroundTruth, MAX_STEPS};
use crate::expert::ExpertConfig;
use crate::generate::{eval_scene, eval_scene_names, fingerprint, training_scene};
use crate::geometry::{CELL, Grid};
use crate::scene::{EventKind, SceneFile};
use crate::{SimConfig, SimError, Simulator, scenes};

fn sim(name: &str) -> Simulator {
    Simulator::new(scenes::load(name).unwrap(), SimConfig::default()).unwrap()
}

/// Bellman-Ford: relax every edge until nothing changes. Slow and obviously right.
fn brute_force(grid: &Grid, goal: usize) -> Vec<f32> {
    let mut d = vec![f32::INFINITY; grid.w * grid.h];
    d[goal] = 0.0;
    loop {
        let mut changed = false;
        for c in 0..d.len() {
            if !grid.passable[c] {
                continue;
            }
            for (n, cost) in grid.neighbours(c) {
                if d[n] + cost < d[c] - 1e-6 {
                    d[c] = d[n] + cost;
                    changed = true;
                }
            }
        }
        if !changed {
            return d;
        }
    }
}

#[test]
fn geodesic_distances_match_brute_force() {
    let s = sim("S2");
    let grid = s.grid();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for _ in 0..3 {
        let goal = s.random_pose(&mut rng);
        let field = grid.distance_field([goal[0], goal[1]]);
        let g = grid.cell_of(goal[0], goal[1]).unwrap();
        let bf = brute_force(grid, g);
        let mut finite = 0;
        for c in 0..field.len() {
            assert_eq!(field[c].is_finite(), bf[c].is_finite(), "reachability differs at cell {c}");
            if field[c].is_finite() {
                finite += 1;
                assert!(
                    (field[c] - bf[c]).abs() < 1e-3,
                    "cell {c}: dijkstra {} vs brute force {}",
                    field[c],
                    bf[c]
                );
            }
        }
        assert!(finite > 1000);
        // Geodesic >= straight line, and the descended path realises the distance.
        let start = s.random_pose(&mut rng);
        let sc = grid.cell_of(start[0], start[1]).unwrap();
        let straight = ((start[0] - goal[0]).powi(2) + (start[1] - goal[1]).powi(2)).sqrt();
        assert!(field[sc] + CELL >= straight);
        let path = grid.descend(&field, [start[0], start[1]]).unwrap();
        let len: f32 = path
            .windows(2)
            .map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt())
            .sum();
        assert!((len - field[sc]).abs() < 1e-2, "path {len} vs field {}", field[sc]);
    }
}

fn pixel_hash(rgb: &[u8]) -> u64 {
    rgb.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ *b as u64).wrapping_mul(0x0100_0000_01b3))
}

#[test]
fn rendering_is_deterministic_to_the_bit() {
    let a = sim("S1");
    let b = sim("S1");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    for _ in 0..10 {
        let pose = a.random_pose(&mut rng);
        let (fa, ma) = a.render_at(pose, true);
        let (fb, mb) = b.render_at(pose, true);
        assert_eq!(pixel_hash(&fa.rgb), pixel_hash(&fb.rgb));
        assert_eq!(ma, mb);
        assert_eq!(fa.rgb.len(), 128 * 96 * 3);
    }
    // Lighting variation changes pixels only when asked, and deterministically.
    let mut cfg = SimConfig::default();
    cfg.camera.lighting_jitter = 0.3;
    cfg.camera.lighting_seed = 9;
    let lit = Simulator::new(scenes::load("S1").unwrap(), cfg).unwrap();
    let pose = a.random_pose(&mut rng);
    assert_eq!(
        pixel_hash(&lit.render_at(pose, false).0.rgb),
        pixel_hash(&lit.render_at(pose, false).0.rgb)
    );
    assert_ne!(
        pixel_hash(&lit.render_at(pose, false).0.rgb),
        pixel_hash(&a.render_at(pose, false).0.rgb)
    );
}

#[test]
fn frames_look_like_rooms_and_metadata_names_the_goal() {
    let s = sim("S1");
    for k in 0..s.scene().objects.len() {
        let vp = s.viewpoint(k).unwrap();
        let (frame, meta) = s.render_at([vp.x, vp.y, vp.yaw], true);
        let meta = meta.unwrap();
        let o = &s.scene().objects[k];
        let seen = meta.objects.iter().find(|v| v.id == o.id);
        assert!(
            seen.is_some(),
            "goal `{}` not visible from its viewpoint: {:?}",
            o.id,
            meta.objects
        );
        // Not a flat image: many distinct colours.
        let mut colours: Vec<[u8; 3]> = frame.rgb.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
        colours.sort_unstable();
        colours.dedup();
        assert!(colours.len() > 50, "{} colours", colours.len());
    }
}

#[test]
fn committed_scene_files_are_the_generators_and_disjoint_from_training() {
    let mut eval_prints = std::collections::BTreeSet::new();
    for name in eval_scene_names() {
        let committed = scenes::load(name).unwrap();
        assert_eq!(
            committed,
            eval_scene(name).unwrap(),
            "data_samples/scenes/{name}.json differs from the generator; run `alldaynav sim generate --eval --out data_samples/scenes`"
        );
        Simulator::new(committed.clone(), SimConfig::default()).unwrap();
        eval_prints.insert(fingerprint(&committed));
    }
    let mut train_prints = std::collections::BTreeSet::new();
    for seed in 0..40 {
        let f = training_scene(seed);
        let p = fingerprint(&f);
        assert!(!eval_prints.contains(&p), "training seed {seed} produced an evaluation scene");
        train_prints.insert(p);
        Simulator::new(f, SimConfig::default()).unwrap();
    }
    assert_eq!(train_prints.len(), 40, "training scenes are distinct");
    assert_eq!(training_scene(7), training_scene(7), "same seed, same scene");
}

#[test]
fn scene_set_covers_the_home() {
    let s1 = sim("S1");
    let large = sim("large");
    assert!(
        large.scene().area() >= 4.0 * s1.scene().area(),
        "large {} vs S1 {}",
        large.scene().area(),
        s1.scene().area()
    );
    let mut kinds = std::collections::BTreeSet::new();
    let mut cats = std::collections::BTreeSet::new();
    for name in eval_scene_names() {
        let s = sim(name);
        kinds.extend(s.scene().rooms.iter().map(|r| r.kind.name));
        cats.extend(s.scene().objects.iter().map(|o| o.category.name));
        assert_eq!(s.scene().starts.len(), 5, "{name} has fixed starts");
    }
    for k in ["kitchen", "bathroom", "bedroom", "living room", "office", "hallway"] {
        assert!(kinds.contains(k), "no {k} in the evaluation set");
    }
    assert!(cats.len() >= 20, "{} categories used", cats.len());
    // The dynamic scene moves, removes and adds objects after episode 30.
    let file = scenes::load("dynamic").unwrap();
    let kinds: Vec<_> = file.events.iter().map(|e| std::mem::discriminant(&e.change)).collect();
    assert!(file.events.iter().any(|e| matches!(e.change, EventKind::Move { .. })));
    assert!(file.events.iter().any(|e| matches!(e.change, EventKind::Remove { .. })));
    assert!(file.events.iter().any(|e| matches!(e.change, EventKind::Add { .. })));
    assert!(!kinds.is_empty());
    let mut d = sim("dynamic");
    let before = d.scene().objects.clone();
    assert!(!d.set_episode(29).unwrap());
    assert!(d.set_episode(30).unwrap());
    assert_ne!(before, d.scene().objects);
}

fn mutate(text: &str, f: impl FnOnce(&mut serde_json::Value)) -> String {
    let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
    f(&mut v);
    v.to_string()
}

fn reject(text: &str) -> String {
    let file = match SceneFile::parse(text) {
        Ok(f) => f,
        Err(e) => return e.to_string(),
    };
    match Simulator::new(file, SimConfig::default()) {
        Ok(_) => panic!("scene was accepted"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_scene_files_are_rejected_naming_the_item() {
    let s1 = scenes::BUILTIN[0].1;
    let e = reject(&mutate(s1, |v| v["objects"][2]["category"] = "spaceship".into()));
    assert!(e.contains("objects[2]") && e.contains("unknown category `spaceship`"), "{e}");
    let e = reject(&mutate(s1, |v| {
        let r = v["rooms"][0]["rect"].clone();
        v["rooms"][1]["rect"] = r;
    }));
    assert!(e.contains("rooms[1]") && e.contains("overlaps"), "{e}");
    // An open wall: a door that is not on a wall shared by its two rooms.
    let e = reject(&mutate(s1, |v| v["doors"][0]["at"] = serde_json::json!([0.0, 0.0])));
    assert!(e.contains("doors[0]") && e.contains("not within the wall"), "{e}");
    let e = reject(&mutate(s1, |v| v["windows"][0]["side"] = "north".into()));
    assert!(e.contains("windows[0]"), "{e}");
    // An object pushed into a wall.
    let e = reject(&mutate(s1, |v| {
        let room = v["rooms"][0]["rect"].clone();
        v["objects"][0]["at"] =
            serde_json::json!([room[0].as_f64().unwrap() + 0.05, room[1].as_f64().unwrap() + 1.5]);
    }));
    assert!(
        e.contains("objects[0]") && (e.contains("crosses a wall") || e.contains("outside")),
        "{e}"
    );
    // An unreachable goal: a room whose doors are all removed.
    let e = reject(&mutate(s1, |v| v["doors"] = serde_json::json!([])));
    assert!(e.contains("cannot be reached") || e.contains("unreachable goal"), "{e}");
    let e = reject("{\n  \"format\": \"alldaynav-scene\",\n  \"version\": 1,\n  oops\n}");
    assert!(e.contains("line 4"), "{e}");
    let e = reject(&mutate(s1, |v| v["version"] = 99.into()));
    assert!(e.contains("unsupported version 99"), "{e}");
    let e = reject(&mutate(s1, |v| v["rooms"][0]["colour"] = "red".into()));
    assert!(e.contains("unknown field `colour`"), "{e}");
}

#[test]
fn arbitrary_edits_never_panic() {
    let s1 = scenes::BUILTIN[0].1;
    let base: serde_json::Value = serde_json::from_str(s1).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    use rand::Rng;
    for _ in 0..150 {
        let mut v = base.clone();
        let n = v["objects"].as_array().unwrap().len();
        let k = rng.random_range(0..n);
        match rng.random_range(0..5) {
            0 => {
                v["objects"][k]["at"] = serde_json::json!([
                    rng.random_range(-5.0..30.0f32),
                    rng.random_range(-5.0..30.0f32)
                ])
            }
            1 => {
                v["rooms"][0]["rect"][rng.random_range(0..4)] =
                    serde_json::json!(rng.random_range(-5.0..30.0f32))
            }
            2 => v["doors"][0]["width"] = serde_json::json!(rng.random_range(-1.0..5.0f32)),
            3 => {
                v["starts"][0] = serde_json::json!([
                    rng.random_range(-5.0..30.0f32),
                    rng.random_range(-5.0..30.0f32),
                    0.0
                ])
            }
            _ => {
                v["objects"][k]["facing"] =
                    serde_json::json!(["north", "south", "up"][rng.random_range(0..3)])
            }
        }
        let text = v.to_string();
        let result = std::panic::catch_unwind(|| {
            SceneFile::parse(&text)
                .and_then(|f| Simulator::new(f, SimConfig::default()).map(|_| ()))
        });
        assert!(result.is_ok(), "panicked on {text}");
    }
}

#[test]
fn walking_into_a_wall_is_a_collision_and_stops_there() {
    let mut s = sim("S1");
    let start = s.scene().starts[0];
    let start = [start[0], start[1], start[2].to_radians()];
    s.reset(&EpisodeSpec { start, goal: None, episode_index: 0, max_steps: MAX_STEPS }).unwrap();
    let forward = Action { waypoints: [[1.0, 0.0, 0.0]; 8], stop: false };
    let mut collided = false;
    for _ in 0..200 {
        let out = s.step(&forward).unwrap();
        let p = s.true_pose();
        assert!(s.grid().is_passable(p[0], p[1]), "agent inside an obstacle at {p:?}");
        if out.collision {
            collided = true;
            let before = s.true_pose();
            let again = s.step(&forward).unwrap();
            assert!(again.collision);
            assert_eq!(before, s.true_pose(), "no motion into the wall");
            break;
        }
    }
    assert!(collided, "walked 200 steps without meeting a wall");
    // Speed limit: one step moves at most 0.25 m whatever the action says.
    s.reset(&EpisodeSpec { start, goal: None, episode_index: 0, max_steps: 3 }).unwrap();
    let p0 = s.true_pose();
    let huge = Action { waypoints: [[50.0, 50.0, 50.0]; 8], stop: false };
    s.step(&huge).unwrap();
    let p1 = s.true_pose();
    assert!(((p1[0] - p0[0]).powi(2) + (p1[1] - p0[1]).powi(2)).sqrt() <= 0.2501);
    assert!(crate::sim::wrap(p1[2] - p0[2]).abs() <= std::f32::consts::PI / 6.0 + 1e-4);
    s.step(&Action::stop()).unwrap();
    assert!(matches!(s.step(&huge), Err(SimError::EpisodeOver)));
}

#[test]
fn the_step_cap_ends_an_episode() {
    let mut s = sim("S3");
    let st = s.scene().starts[1];
    s.reset(&EpisodeSpec {
        start: [st[0], st[1], 0.0],
        goal: None,
        episode_index: 0,
        max_steps: MAX_STEPS,
    })
    .unwrap();
    let spin = Action { waypoints: [[0.0, 0.0, 1.0]; 8], stop: false };
    let mut steps = 0;
    loop {
        steps += 1;
        if s.step(&spin).unwrap().done {
            break;
        }
    }
    assert_eq!(steps, 300);
    assert!(!s.success() && !s.at_goal(), "no goal, no goal region");
}

#[test]
fn the_expert_reaches_every_kind_of_goal() {
    expert_reaches_goals(ExpertConfig::default(), 0.8);
}

/// The face-first expert moves only where it looks: a step that translates is within 30
/// degrees of the heading; it still reaches every goal, with the detours of turning first.
#[test]
fn the_face_first_expert_travels_where_it_looks() {
    expert_reaches_goals(ExpertConfig { face_within_deg: Some(30.0), ..Default::default() }, 0.6);
}

/// The pursuit expert also reaches every goal, moving only within 30 degrees of where it
/// looks.
#[test]
fn the_pursuit_expert_reaches_every_kind_of_goal() {
    let cfg =
        ExpertConfig { face_within_deg: Some(30.0), lookahead_m: Some(0.8), ..Default::default() };
    expert_reaches_goals(cfg, 0.6);
}

/// Labels a policy can learn from images: while it moves, the pursuit expert's turn changes
/// little from one step to the next (the mean absolute change of the executed waypoint's turn
/// between consecutive moving steps is well under the face-first expert's, whose per-cell
/// headings zigzag), and what it plans is what it then does (each step's plan after its first
/// waypoint is about the next step's plan).
#[test]
fn the_pursuit_experts_labels_are_smooth() {
    let face = ExpertConfig { face_within_deg: Some(30.0), ..Default::default() };
    let pursuit = ExpertConfig { lookahead_m: Some(0.8), ..face };
    let roughness = |cfg: &ExpertConfig| -> (f32, f32) {
        let (mut turn_change, mut plan_change, mut n) = (0.0, 0.0, 0);
        for name in ["S1", "S3", "S5"] {
            let mut s = sim(name);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(23);
            use rand::Rng;
            for _ in 0..4 {
                let k = rng.random_range(0..s.scene().objects.len());
                let vp = s.viewpoint(k).unwrap();
                let start = s.random_pose(&mut rng);
                let spec = EpisodeSpec {
                    start,
                    goal: Some([vp.x, vp.y, vp.yaw]),
                    episode_index: 0,
                    max_steps: MAX_STEPS,
                };
                s.reset(&spec).unwrap();
                let mut prev: Option<crate::env::Action> = None;
                loop {
                    let a = s.expert_action(cfg).unwrap();
                    let moves = |a: &crate::env::Action| a.waypoints[0][0] > 1e-3;
                    if let Some(p) = prev.as_ref().filter(|p| moves(&a) && moves(p)) {
                        turn_change += (a.waypoints[0][2] - p.waypoints[0][2]).abs();
                        plan_change += (0..7)
                            .map(|i| (a.waypoints[i][2] - p.waypoints[i + 1][2]).abs())
                            .sum::<f32>()
                            / 7.0;
                        n += 1;
                    }
                    if s.step(&a).unwrap().done {
                        break;
                    }
                    prev = Some(a);
                }
            }
        }
        (turn_change / n as f32, plan_change / n as f32)
    };
    let (face_turn, face_plan) = roughness(&face);
    let (pursuit_turn, pursuit_plan) = roughness(&pursuit);
    // Measured 2026-12-18: turn change 0.292 (face-first) against 0.098 (pursuit).
    assert!(pursuit_turn < 0.5 * face_turn, "turn change {pursuit_turn} vs {face_turn}");
    assert!(pursuit_plan < 0.1, "plan change {pursuit_plan} (face-first {face_plan})");
}

fn expert_reaches_goals(cfg: ExpertConfig, min_spl: f32) {
    for name in ["S1", "S2", "S3", "S4", "S5", "large"] {
        let mut s = sim(name);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        use rand::Rng;
        for _ in 0..6 {
            let k = rng.random_range(0..s.scene().objects.len());
            let vp = s.viewpoint(k).unwrap();
            let goal = [vp.x, vp.y, vp.yaw];
            let start = s.random_pose(&mut rng);
            s.reset(&EpisodeSpec {
                start,
                goal: Some(goal),
                episode_index: 0,
                max_steps: MAX_STEPS,
            })
            .unwrap();
            loop {
                let a = s.expert_action(&cfg).unwrap();
                assert!(a.waypoints.iter().flatten().all(|v| (-1.0..=1.0).contains(v)), "{a:?}");
                if let Some(deg) = cfg.face_within_deg {
                    for w in &a.waypoints {
                        let moves = w[0].abs() + w[1].abs() > 1e-6;
                        assert!(
                            !moves || w[1].atan2(w[0]).abs() <= deg.to_radians() + 1e-4,
                            "{w:?}"
                        );
                    }
                }
                if a.stop {
                    // Where the expert stops is in the goal region already.
                    assert!(s.at_goal(), "{name}: stopped short of {}", s.scene().objects[k].id);
                }
                if s.step(&a).unwrap().done {
                    break;
                }
            }
            assert!(
                s.success(),
                "{name}: expert failed to reach {} from {start:?}",
                s.scene().objects[k].id
            );
            let spl = s.spl();
            assert!(spl > min_spl && spl <= 1.0, "{name}: spl {spl}");
        }
    }
}

/// A goal pose in a blocked cell moves to the nearest cell of the main component, keeping its
/// yaw, and `reset` then accepts it from a start; a reachable pose stays as it is.
#[test]
fn a_goal_outside_the_main_component_moves_to_the_nearest_reachable_cell() {
    let sim = sim("S2");
    let main = sim.reachable().to_vec();
    let blocked = (0..main.len()).find(|&c| !main[c]).expect("S2 has cells outside the plan");
    let p = sim.grid().centre_of(blocked);
    let moved = sim.nearest_reachable([p[0], p[1], 0.7]);
    let cell = sim.grid().cell_of(moved[0], moved[1]).unwrap();
    assert!(main[cell] && moved[2] == 0.7, "{moved:?}");
    let d = |q: [f32; 2]| (q[0] - p[0]).hypot(q[1] - p[1]);
    let nearest = (0..main.len())
        .filter(|&c| main[c])
        .map(|c| d(sim.grid().centre_of(c)))
        .fold(f32::INFINITY, f32::min);
    assert_eq!(d([moved[0], moved[1]]), nearest);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let start = sim.random_pose(&mut rng);
    assert_eq!(sim.nearest_reachable(start), start);
    let mut sim = sim;
    let spec = |goal| EpisodeSpec { start, goal: Some(goal), episode_index: 0, max_steps: 10 };
    sim.reset(&spec(moved)).unwrap();
}

/// The searching expert on issue 7's protocol (starts anywhere at least 1.5 m from an object's
/// viewpoint, 300 steps): how often it finds and reaches the goal. Prints its figures.
#[test]
#[ignore = "a measurement: cargo test -p alldaynav-sim search_expert_protocol -- --ignored --nocapture"]
#[allow(clippy::print_stdout)] // a measurement run by hand with --nocapture
fn search_expert_protocol() {
    use crate::search::{SearchConfig, SearchExpert};
    use rand::Rng;
    let cfg = SearchConfig::default();
    let (mut n, mut ok, mut found, mut steps, mut steps_ok) = (0, 0, 0, 0u64, 0u64);
    for scene in ["S1", "S2", "S3", "S4", "S5"] {
        let mut s = sim(scene);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut done = 0;
        while done < 100 {
            let k = rng.random_range(0..s.scene().objects.len());
            let Some(vp) = s.viewpoint(k) else { continue };
            let goal = [vp.x, vp.y, vp.yaw];
            let start = s.random_pose(&mut rng);
            let spec =
                EpisodeSpec { start, goal: Some(goal), episode_index: 0, max_steps: MAX_STEPS };
            if s.reset(&spec).is_err() || s.geodesic_to_goal().is_none_or(|d| d < 1.5) {
                continue;
            }
            done += 1;
            let id = s.scene().objects[k].id.clone();
            let mut e = SearchExpert::new(&s, &id, cfg);
            let mut t = 0;
            loop {
                let pose = s.true_pose();
                let meta = s.render_at(pose, true).1.unwrap();
                e.observe(&s, pose, &meta);
                let a = e.action(&s).unwrap_or(Action::stop());
                let out = s.step(&a).unwrap();
                t += 1;
                if out.done {
                    break;
                }
            }
            n += 1;
            steps += t;
            if e.goal_found() {
                found += 1;
            }
            if s.success() {
                ok += 1;
                steps_ok += t;
            }
        }
    }
    println!(
        "search expert: SR {:.3} ({ok}/{n}), goal found {:.3}, mean length {:.1}, mean length of successes {:.1}",
        ok as f32 / n as f32,
        found as f32 / n as f32,
        steps as f32 / n as f32,
        steps_ok as f32 / ok.max(1) as f32
    );
    assert!(ok as f32 >= 0.9 * n as f32, "the searching expert reaches most protocol goals");
}

#[test]
fn camera_sizes_out_of_range_are_refused_before_anything_is_allocated() {
    for (w, h) in [(0, 96), (128, 0), (100_000, 100_000), (crate::sim::MAX_CAMERA_SIDE + 1, 96)] {
        let mut cfg = SimConfig::default();
        cfg.camera.width = w;
        cfg.camera.height = h;
        let e = Simulator::new(scenes::load("S1").unwrap(), cfg).unwrap_err();
        assert!(matches!(e, SimError::BadCamera { .. }), "{w}x{h}: {e}");
        assert!(e.to_string().contains("1-4096 pixels"), "{e}");
    }
}

#[test]
fn views_of_an_object_face_it_and_show_it() {
    let s = sim("S1");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut found = 0;
    for k in 0..s.scene().objects.len() {
        let Some(p) = s.view_of_object(k, [0.8, 4.0], 0.02, &mut rng) else { continue };
        let o = &s.scene().objects[k];
        let d = (o.x - p[0]).hypot(o.y - p[1]);
        assert!((0.8..=4.0).contains(&d), "object {k}: {d} m away");
        let meta = s.render_at(p, true).1.unwrap();
        let share = meta.objects.iter().find(|v| v.id == o.id).map_or(0.0, |v| v.pixel_share);
        assert!(share >= 0.02, "object {k}: covers {share}");
        found += 1;
    }
    assert!(found * 2 >= s.scene().objects.len(), "only {found} objects have a view");
}

/// The renderer's output, pinned: a faster renderer must draw the same bytes (every shipped
/// model and figure was made on them). The hash covers 40 seeded poses in S1 and the large
/// scene, frames and metadata.
#[test]
fn rendered_bytes_are_pinned() {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for scene in ["S1", "large"] {
        let s = sim(scene);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for _ in 0..20 {
            let pose = s.random_pose(&mut rng);
            let (f, m) = s.render_at(pose, true);
            h = (h ^ pixel_hash(&f.rgb)).wrapping_mul(0x0100_0000_01b3);
            let meta = serde_json::to_string(&m).expect("metadata serialises");
            h = (h ^ pixel_hash(meta.as_bytes())).wrapping_mul(0x0100_0000_01b3);
        }
    }
    assert_eq!(h, 0xde18_20bf_8093_4c6e, "rendered bytes changed: hash {h:#x}");
}

#[test]
fn fast_floor_and_fraction_match_std() {
    use crate::geometry::{floor_fast, fract_euclid};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut values: Vec<f32> = vec![0.0, -0.0, 1.0, -1.0, 0.5, -0.5, 1e-9, -1e-9, 2.5e9, -2.5e9];
    values.extend([f32::MAX, f32::MIN, f32::INFINITY, f32::NEG_INFINITY]);
    for _ in 0..200_000 {
        let scale = [1.0f32, 30.0, 1e4, 1e8][rng.random_range(0..4)];
        values.push(rng.random_range(-1.0f32..1.0) * scale);
    }
    for v in values {
        assert_eq!(floor_fast(v), v.floor(), "floor of {v}");
        if v.is_finite() {
            let (a, b) = (fract_euclid(v), v.rem_euclid(1.0));
            // Equal as numbers (a zero's sign may differ, which no comparison sees).
            assert!(a == b, "fraction of {v}: {a} against {b}");
        }
    }
    assert!(floor_fast(f32::NAN).is_nan());
}
