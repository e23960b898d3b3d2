//! Labelled episodes from generated scenes (never S1-S5, large or dynamic): a driver walks,
//! the searching expert ([`alldaynav_sim::search`]) labels every state it reaches.
//!
//! Drivers:
//! - **expert**: the searching expert itself (scan, frontier exploration, approach once the
//!   goal was in view), with temporally correlated noise: with probability
//!   [`NavDataConfig::noise`] a step starts a run of 1-4 random primitives (DART-style: the
//!   labels stay the expert's, the states leave its path, so the policy sees recoveries);
//! - **policy** (DAgger's data step): a checkpoint of the feature policy drives, mixed with
//!   the expert at [`NavDataConfig::expert_mix`] per step; a wrong stop does not end the
//!   episode (it is a labelled negative, and the expert moves on).
//!
//! Every episode's randomness comes from (seed, scene seed, episode), so the output does not
//! depend on the number of workers; episodes come out sorted by scene and index.

use alldaynav_models::nav::NavEncoder;
use alldaynav_models::nav::features::FrameFeatures;
use alldaynav_models::nav::policy::NavPolicy;
use alldaynav_models::nav::vocab::primitive_action;
use alldaynav_sim::env::{Action, Environment, EpisodeSpec, GroundTruth};
use alldaynav_sim::search::{SearchConfig, SearchExpert};
use alldaynav_sim::{SimConfig, Simulator};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::NavError;
use crate::dataset::{NavDataset, NavEpisode, NavStep};

/// Every setting of the data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NavDataConfig {
    /// Generated scenes `training_scene(first_scene_seed ..)`.
    pub first_scene_seed: u64,
    pub scenes: u64,
    pub episodes_per_scene: u32,
    /// Step cap per episode (the protocol's 300).
    pub max_steps: u32,
    pub seed: u64,
    /// Starts at least this geodesic distance from the goal view (metres)...
    pub min_start_m: f32,
    /// ...and this share of episodes at most `near_max_m` from it (the last approach).
    pub near_share: f32,
    pub near_max_m: f32,
    /// Per step, the probability that a run of random primitives starts.
    pub noise: f32,
    /// Policy rollouts: the share of steps the expert drives instead (`None`: no policy).
    pub expert_mix: f32,
    /// Parallel workers (each a simulator; one scene at a time).
    pub workers: usize,
    /// Share of episodes whose goal image is a *view of* the goal object rather than its
    /// canonical viewpoint: a pose `view_goal_m` away facing it, the object covering at least
    /// `view_goal_min_share` of the frame. That is what a memory keyframe is (a frame the
    /// explorer happened to take with the object in it), so a policy trained on both walks
    /// to the run's own retrieved goals, not only to object-centred ones. 0 draws nothing
    /// extra (earlier datasets stay as they were).
    pub view_goal_share: f32,
    pub view_goal_m: [f32; 2],
    pub view_goal_min_share: f32,
}

impl Default for NavDataConfig {
    fn default() -> Self {
        Self {
            first_scene_seed: 5000,
            scenes: 8,
            episodes_per_scene: 20,
            max_steps: 300,
            seed: 11,
            min_start_m: 1.5,
            near_share: 0.25,
            near_max_m: 3.0,
            noise: 0.05,
            expert_mix: 0.3,
            workers: 2,
            view_goal_share: 0.0,
            view_goal_m: [0.8, 4.0],
            view_goal_min_share: 0.02,
        }
    }
}

/// Who drove an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Driver {
    Expert,
    Policy,
}

impl Driver {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Expert => "search_expert",
            Self::Policy => "policy_rollout",
        }
    }
}

/// One generated episode with its frames.
#[derive(Debug, Clone)]
pub struct GeneratedEpisode {
    pub scene_seed: u64,
    pub scene: String,
    pub index: u32,
    pub driver: Driver,
    pub goal_object: String,
    pub start: [f32; 3],
    pub goal: [f32; 3],
    pub goal_image: RgbImage,
    pub goal_features: FrameFeatures,
    /// The frame before each step.
    pub frames: Vec<RgbImage>,
    pub features: Vec<FrameFeatures>,
    pub steps: Vec<NavStep>,
    /// True pose of each frame (lake rows; not the policy's).
    pub true_poses: Vec<[f32; 3]>,
    pub success: bool,
}

/// What a generation made.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct NavDataSummary {
    pub episodes: u64,
    pub steps: u64,
    pub successes: u64,
    pub seconds: f64,
}

/// Runs a step of a driver and records everything the labels need. Shared by the drivers.
struct Recorder<'a> {
    sim: &'a mut Simulator,
    expert: SearchExpert,
    goal: [f32; 3],
    goal_id: String,
    frames: Vec<RgbImage>,
    steps: Vec<NavStep>,
    true_poses: Vec<[f32; 3]>,
    search: SearchConfig,
}

impl Recorder<'_> {
    /// Labels the current state; returns the expert's action.
    fn label(&mut self, frame: &RgbImage) -> Result<Action, NavError> {
        let pose = self.sim.true_pose();
        let meta = self.sim.last_render_meta().cloned().ok_or_else(|| {
            NavError::Config("the simulator keeps no render metadata (set_keep_render_meta)".into())
        })?;
        self.expert.observe(self.sim, pose, &meta);
        let expert = self.expert.action(self.sim).unwrap_or_else(Action::stop);
        let mut step = label_state(self.sim, &meta, self.goal, &self.goal_id, &self.search);
        step.label = if expert.stop { [0.0; 3] } else { expert.waypoints[0] };
        step.label_stop = expert.stop;
        step.found = self.expert.goal_found();
        self.frames.push(frame.clone());
        self.true_poses.push(pose);
        self.steps.push(step);
        Ok(expert)
    }

    /// Executes `a`; returns (the next frame, done).
    fn execute(&mut self, a: &Action) -> Result<(RgbImage, bool, bool), NavError> {
        let out = self.sim.step(a)?;
        let last = self.steps.last_mut().expect("a labelled state");
        last.executed = if a.stop { [0.0; 3] } else { a.waypoints[0] };
        last.collided = out.collision;
        Ok((out.observation.frame.to_image(), out.done, out.collision))
    }
}

/// Draws an episode's goal object and start.
fn draw_episode(
    sim: &mut Simulator,
    cfg: &NavDataConfig,
    rng: &mut ChaCha8Rng,
) -> Result<(usize, [f32; 3], [f32; 3]), NavError> {
    let near = rng.random::<f32>() < cfg.near_share;
    let max = if near { cfg.near_max_m } else { f32::INFINITY };
    for _ in 0..20_000 {
        let k = rng.random_range(0..sim.scene().objects.len());
        let Some(vp) = sim.viewpoint(k) else { continue };
        let mut goal = [vp.x, vp.y, vp.yaw];
        if cfg.view_goal_share > 0.0 && rng.random::<f32>() < cfg.view_goal_share {
            let view = sim.view_of_object(k, cfg.view_goal_m, cfg.view_goal_min_share, rng);
            let Some(view) = view else { continue };
            goal = view;
        }
        let start = sim.random_pose(rng);
        let spec = EpisodeSpec { start, goal: Some(goal), episode_index: 0, max_steps: 1 };
        if sim.reset(&spec).is_err() {
            continue;
        }
        if sim.geodesic_to_goal().is_some_and(|d| d >= cfg.min_start_m && d <= max) {
            return Ok((k, start, goal));
        }
    }
    Err(NavError::Config(format!("scene {}: no start found in 20000 draws", sim.scene().name)))
}

/// One episode in scene `sim` with `policy` driving (mixed with the expert) or the expert.
#[allow(clippy::too_many_arguments)]
fn episode(
    sim: &mut Simulator,
    cfg: &NavDataConfig,
    encoder: &NavEncoder,
    policy: Option<&NavPolicy>,
    scene_seed: u64,
    index: u32,
) -> Result<GeneratedEpisode, NavError> {
    let mut rng = ChaCha8Rng::seed_from_u64(
        cfg.seed ^ scene_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((index as u64 + 1) << 40),
    );
    let (k, start, goal) = draw_episode(sim, cfg, &mut rng)?;
    let goal_id = sim.scene().objects[k].id.clone();
    let spec = EpisodeSpec { start, goal: Some(goal), episode_index: 0, max_steps: cfg.max_steps };
    let first = sim.reset(&spec)?;
    let goal_image = sim.render_at(goal, false).0.to_image();
    let search = SearchConfig::default();
    let expert = SearchExpert::new(sim, &goal_id, search);
    let mut session = match policy {
        Some(p) => Some(p.session(&goal_image)?),
        None => None,
    };
    let mut rec = Recorder {
        sim,
        expert,
        goal,
        goal_id: goal_id.clone(),
        frames: Vec::new(),
        steps: Vec::new(),
        true_poses: Vec::new(),
        search,
    };
    let primitives = alldaynav_models::nav::ActionVocab::default().primitives();
    let mut frame = first.frame.to_image();
    let mut noise_left = 0u32;
    let mut noise_action = Action::stop();
    let mut features = Vec::new();
    loop {
        let expert = rec.label(&frame)?;
        let mut action = expert;
        if let Some(s) = session.as_mut() {
            let f = encoder.encode(&[&frame])?.remove(0);
            let d = s.decide_features(&f.cells, Some(&f.embedding))?;
            features.push(f);
            let use_expert = rng.random::<f32>() < cfg.expert_mix;
            if !use_expert {
                action = d.action;
                if action.stop && !rec.sim.at_goal() {
                    // A wrong stop is a negative label; the expert walks on from here.
                    action = expert;
                }
            }
        }
        if noise_left == 0 && !action.stop && rng.random::<f32>() < cfg.noise {
            noise_left = rng.random_range(1..5);
            noise_action = primitive_action(primitives[rng.random_range(0..primitives.len())]);
        }
        if noise_left > 0 && !action.stop {
            noise_left -= 1;
            action = noise_action;
        }
        let (next, done, collided) = rec.execute(&action)?;
        if let Some(s) = session.as_mut() {
            s.advance(&action, collided);
        }
        if done {
            break;
        }
        frame = next;
    }
    let success = rec.sim.success();
    let Recorder { frames, steps, true_poses, .. } = rec;
    if session.is_none() {
        for chunk in frames.chunks(32) {
            let refs: Vec<&RgbImage> = chunk.iter().collect();
            features.extend(encoder.encode(&refs)?);
        }
    }
    let goal_features = encoder.encode(&[&goal_image])?.remove(0);
    Ok(GeneratedEpisode {
        scene_seed,
        scene: format!("train:{scene_seed}"),
        index,
        driver: if policy.is_some() { Driver::Policy } else { Driver::Expert },
        goal_object: goal_id,
        start,
        goal,
        goal_image,
        goal_features,
        frames,
        features,
        steps,
        true_poses,
        success,
    })
}

/// Generates every scene's episodes on `cfg.workers` threads and hands each episode, in
/// order, to `sink`.
pub fn generate(
    cfg: &NavDataConfig,
    encoder: &NavEncoder,
    policy: Option<&NavPolicy>,
    mut sink: impl FnMut(GeneratedEpisode) -> Result<(), NavError>,
) -> Result<NavDataSummary, NavError> {
    let t0 = std::time::Instant::now();
    let seeds: Vec<u64> = (0..cfg.scenes).map(|i| cfg.first_scene_seed + i).collect();
    let total = cfg.scenes * cfg.episodes_per_scene as u64;
    let bar = alldaynav_lake::progress::bar(total, "nav data (episodes)");

    let mut summary = NavDataSummary::default();
    for_each_scene_in_order(
        &seeds,
        cfg.workers,
        |seed| {
            let file = alldaynav_sim::generate::training_scene(seed);
            let mut sim = Simulator::new(file, SimConfig::default())?;
            sim.set_keep_render_meta(true);
            (0..cfg.episodes_per_scene)
                .map(|i| {
                    let e = episode(&mut sim, cfg, encoder, policy, seed, i);
                    bar.inc(1);
                    e
                })
                .collect()
        },
        |eps| {
            for e in eps {
                summary.episodes += 1;
                summary.steps += e.steps.len() as u64;
                summary.successes += u64::from(e.success);
                sink(e)?;
            }
            Ok(())
        },
    )?;
    bar.finish_and_clear();
    summary.seconds = t0.elapsed().as_secs_f64();
    Ok(summary)
}

/// Runs `work` for every scene seed on `workers` threads (one BLAS thread each) and hands
/// the results to `sink` on this thread in seed order, as soon as every earlier scene is
/// out. The first error stops the remaining work and is returned.
fn for_each_scene_in_order<T: Send>(
    seeds: &[u64],
    workers: usize,
    work: impl Fn(u64) -> Result<Vec<T>, NavError> + Sync,
    mut sink: impl FnMut(Vec<T>) -> Result<(), NavError>,
) -> Result<(), NavError> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let next_job = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    std::thread::scope(|s| {
        let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<Vec<T>, NavError>)>();
        for _ in 0..workers.max(1) {
            let tx = tx.clone();
            let (work, next_job, stop) = (&work, &next_job, &stop);
            s.spawn(move || {
                alldaynav_models::blas::with_product_threads(1, || {
                    while !stop.load(Ordering::Relaxed) {
                        let i = next_job.fetch_add(1, Ordering::Relaxed);
                        let Some(&seed) = seeds.get(i) else { break };
                        if tx.send((i, work(seed))).is_err() {
                            break;
                        }
                    }
                })
            });
        }
        drop(tx);
        // Finished scenes wait here until every earlier scene is out.
        let mut waiting = std::collections::BTreeMap::new();
        let mut next = 0usize;
        let result = (|| {
            for (i, r) in rx.iter() {
                waiting.insert(i, r?);
                while let Some(v) = waiting.remove(&next) {
                    sink(v)?;
                    next += 1;
                }
            }
            Ok(())
        })();
        stop.store(true, Ordering::Relaxed);
        result
    })
}

/// Appends an episode's quantised features and labels to a dataset.
pub fn push_episode(data: &mut NavDataset, e: &GeneratedEpisode) {
    let q = |f: &FrameFeatures| alldaynav_models::nav::features::quantise(&f.cells);
    let goal_frame = data.push_frame(&q(&e.goal_features));
    let first_frame = data.frame_count() as u32;
    for f in &e.features {
        data.push_frame(&q(f));
    }
    data.episodes.push(NavEpisode::new(goal_frame, first_frame, e.steps.clone()));
}

/// Settings of the perception pairs: a goal view and a current view of the same scene,
/// labelled with where the goal is (no motion label, no history). Most current views face
/// the goal object from 0.3-6 m, so that the goal localisation a policy needs at every
/// range is common; the rest are uniform (the goal mostly out of view) or near the goal
/// view (the stop head's positives).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PairDataConfig {
    pub first_scene_seed: u64,
    pub scenes: u64,
    /// Goal objects per scene, and current views per goal.
    pub goals_per_scene: u32,
    pub views_per_goal: u32,
    pub seed: u64,
    /// Shares of views facing the goal object and near the goal view (the rest uniform).
    pub facing_share: f32,
    pub near_share: f32,
    /// Near views are at most this far from the goal view (metres) and turned at most
    /// `near_max_turn_deg` from its heading: the success region's border from both sides.
    pub near_radius_m: f32,
    pub near_max_turn_deg: f32,
    pub max_distance_m: f32,
    pub workers: usize,
    /// Share of goals that are views of the goal object rather than its viewpoint, as
    /// [`NavDataConfig::view_goal_share`] (0 draws nothing extra).
    pub view_goal_share: f32,
    pub view_goal_m: [f32; 2],
    pub view_goal_min_share: f32,
}

impl Default for PairDataConfig {
    fn default() -> Self {
        Self {
            first_scene_seed: 20_000,
            scenes: 200,
            goals_per_scene: 8,
            views_per_goal: 64,
            seed: 17,
            facing_share: 0.6,
            near_share: 0.15,
            near_radius_m: 1.2,
            near_max_turn_deg: 57.0,
            max_distance_m: 6.0,
            workers: 2,
            view_goal_share: 0.0,
            view_goal_m: [0.8, 4.0],
            view_goal_min_share: 0.02,
        }
    }
}

/// A current view for a goal: facing the object from a range, near the goal view, or uniform.
fn pair_pose(
    sim: &Simulator,
    cfg: &PairDataConfig,
    k: usize,
    goal: [f32; 3],
    rng: &mut ChaCha8Rng,
) -> [f32; 3] {
    let r: f32 = rng.random();
    let o = &sim.scene().objects[k];
    for _ in 0..200 {
        let pose = if r < cfg.facing_share {
            let d = rng.random_range(0.3..cfg.max_distance_m);
            let a = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
            let (x, y) = (o.x + a.cos() * d, o.y + a.sin() * d);
            let yaw = (o.y - y).atan2(o.x - x) + rng.random_range(-0.6..0.6);
            [x, y, yaw]
        } else if r < cfg.facing_share + cfg.near_share {
            let d = rng.random_range(0.0..cfg.near_radius_m);
            let a = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
            let turn = cfg.near_max_turn_deg.to_radians();
            [goal[0] + a.cos() * d, goal[1] + a.sin() * d, goal[2] + rng.random_range(-turn..turn)]
        } else {
            return sim.random_pose(rng);
        };
        let c = sim.grid().cell_of(pose[0], pose[1]);
        if c.is_some_and(|c| sim.reachable()[c])
            && sim.grid().line_of_sight([pose[0], pose[1]], [o.x, o.y])
        {
            return pose;
        }
    }
    sim.random_pose(rng)
}

/// Generates perception pairs; each comes out as a one-step episode (the goal frame and the
/// current frame, no motion label) in scene order.
pub fn generate_pairs(
    cfg: &PairDataConfig,
    encoder: &NavEncoder,
    mut sink: impl FnMut(GeneratedEpisode) -> Result<(), NavError>,
) -> Result<NavDataSummary, NavError> {
    let t0 = std::time::Instant::now();
    let search = SearchConfig::default();
    let seeds: Vec<u64> = (0..cfg.scenes).map(|i| cfg.first_scene_seed + i).collect();
    let bar = alldaynav_lake::progress::bar(cfg.scenes, "nav pairs (scenes)");
    let mut summary = NavDataSummary::default();
    let scene_pairs = |seed: u64| -> Result<Vec<GeneratedEpisode>, NavError> {
        let mut sim =
            Simulator::new(alldaynav_sim::generate::training_scene(seed), SimConfig::default())?;
        let mut rng =
            ChaCha8Rng::seed_from_u64(cfg.seed ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let mut out = Vec::new();
        for g in 0..cfg.goals_per_scene {
            let (k, mut goal) = random_object_view(&sim, &mut rng);
            if cfg.view_goal_share > 0.0 && rng.random::<f32>() < cfg.view_goal_share {
                let view =
                    sim.view_of_object(k, cfg.view_goal_m, cfg.view_goal_min_share, &mut rng);
                goal = view.unwrap_or(goal);
            }
            let goal_id = sim.scene().objects[k].id.clone();
            let goal_image = sim.render_at(goal, false).0.to_image();
            let goal_features = encoder.encode(&[&goal_image])?.remove(0);
            let mut frames = Vec::new();
            let mut steps = Vec::new();
            let mut poses = Vec::new();
            for _ in 0..cfg.views_per_goal {
                let pose = pair_pose(&sim, cfg, k, goal, &mut rng);
                let spec =
                    EpisodeSpec { start: pose, goal: Some(goal), episode_index: 0, max_steps: 1 };
                if sim.reset(&spec).is_err() {
                    continue;
                }
                let (frame, meta) = sim.render_at(pose, true);
                let meta = meta.expect("rendered with metadata");
                let mut step = label_state(&sim, &meta, goal, &goal_id, &search);
                step.found = step.visible;
                frames.push(frame.to_image());
                steps.push(step);
                poses.push(pose);
            }
            let mut features = Vec::new();
            for chunk in frames.chunks(32) {
                let refs: Vec<&RgbImage> = chunk.iter().collect();
                features.extend(encoder.encode(&refs)?);
            }
            for (i, ((frame, f), (step, pose))) in
                frames.into_iter().zip(features).zip(steps.into_iter().zip(poses)).enumerate()
            {
                out.push(GeneratedEpisode {
                    scene_seed: seed,
                    scene: format!("train:{seed}"),
                    index: g * cfg.views_per_goal + i as u32,
                    driver: Driver::Expert,
                    goal_object: goal_id.clone(),
                    start: pose,
                    goal,
                    goal_image: goal_image.clone(),
                    goal_features: goal_features.clone(),
                    frames: vec![frame],
                    features: vec![f],
                    steps: vec![step],
                    true_poses: vec![pose],
                    success: false,
                });
            }
        }
        Ok(out)
    };
    for_each_scene_in_order(
        &seeds,
        cfg.workers,
        |seed| {
            let v = scene_pairs(seed)?;
            bar.inc(1);
            Ok(v)
        },
        |eps| {
            for e in eps {
                summary.episodes += 1;
                summary.steps += 1;
                sink(e)?;
            }
            Ok(())
        },
    )?;
    bar.finish_and_clear();
    summary.seconds = t0.elapsed().as_secs_f64();
    Ok(summary)
}

/// The object-view labels of the simulator's current state (pose, goal) from a frame's
/// metadata; motion labels left empty (`label_stop`, no motion).
pub fn label_state(
    sim: &Simulator,
    meta: &alldaynav_sim::RenderMeta,
    goal: [f32; 3],
    goal_id: &str,
    search: &SearchConfig,
) -> NavStep {
    let pose = sim.true_pose();
    let goal_seen = meta.objects.iter().find(|o| o.id == goal_id);
    let visible = goal_seen.is_some_and(|o| {
        o.pixel_share >= search.goal_min_pixel_share && o.distance <= search.goal_max_distance_m
    });
    let mut goal_cells = [0u8; crate::dataset::GOAL_CELLS];
    if let Some(o) = goal_seen {
        for (d, v) in goal_cells.iter_mut().zip(&o.cell_share) {
            *d = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
    NavStep {
        executed: [0.0; 3],
        collided: false,
        label: [0.0; 3],
        label_stop: true,
        at_goal: sim.at_goal(),
        geodesic_m: sim.geodesic_to_goal().unwrap_or(30.0),
        visible,
        found: false,
        goal_pose: alldaynav_models::nav::session::relative_pose(pose, goal),
        goal_cells,
    }
}

/// An object with a viewpoint, drawn uniformly.
fn random_object_view(sim: &Simulator, rng: &mut ChaCha8Rng) -> (usize, [f32; 3]) {
    loop {
        let k = rng.random_range(0..sim.scene().objects.len());
        if let Some(vp) = sim.viewpoint(k) {
            return (k, [vp.x, vp.y, vp.yaw]);
        }
    }
}
