//! `PolicyEvalJob` (`alldaynav eval policy`): a navigation policy on the evaluation scenes with
//! **ground-truth goal images** (no memory, no retrieval): per scene `episodes` fixed
//! (start, goal) pairs drawn from `seed`, the goal image rendered at an object's viewpoint,
//! at most `max_steps` steps. Reported per scene and method: SR by ground truth (stopped within
//! the success radius and facing the goal), SR by the reward model (stopped with
//! `cos(e_frame, e_goal) >= success_similarity`), SPL, and mean episode length. Rows go to the
//! `evaluations` table.
//!
//! Methods, all behind the same episode loop:
//! - `policy`: the VLA policy with its caches ([`PolicySession`]), executing its first waypoint
//!   and stopping when its stop probability is above its config's `stop_threshold` (0.5: a
//!   positive logit); its variants (`policy+bump`, `policy+simS`, `policy@T`) are the same
//!   policy behind a bump reflex, with a stop by the embedder's similarity, or at another
//!   threshold ([`Method::Policy`]);
//! - `random`: a random smooth walk (blind), stopping with probability `blind_stop_rate` a step;
//! - `heading_only`: straight ahead, a random turn after a collision (blind), stopping like
//!   `random`.
//!
//! Scenes and methods run on `workers` threads; every episode's randomness comes from
//! (seed, scene, episode), so results do not depend on the number of workers.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Mutex;

use alldaynav_lake::{Lake, WriteContext};
use alldaynav_models::ImageTextEmbedder;
use alldaynav_models::policy::{PolicySession, VlaPolicy, image_tensor};
use alldaynav_schemas::{EvaluationRow, TimestampMicros};
use alldaynav_sim::env::{Action, Environment, EpisodeSpec, GroundTruth, WAYPOINTS};
use alldaynav_sim::{SimConfig, Simulator};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::JobError;
use crate::files::write_text;
use crate::sim_episodes::BumpRecovery;

/// Every setting of the evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyEvalConfig {
    pub scenes: Vec<String>,
    pub episodes: u32,
    /// The paper's 300-step cap.
    pub max_steps: u32,
    pub seed: u64,
    /// Starts are at least this far (geodesic, metres) from the goal viewpoint: farther
    /// than the success radius, so no episode starts solved.
    pub min_start_distance_m: f32,
    /// And at most this far (`None`, the paper's protocol: anywhere in the scene). A band
    /// such as 1.5-3 m asks only for the last approach, which tells "cannot find the goal"
    /// from "cannot walk to what it sees".
    pub max_start_distance_m: Option<f32>,
    /// Reward-model success: stopped with cosine to the goal image at least this.
    pub success_similarity: f32,
    /// Per-step stop probability of the blind baselines (about one stop per expert episode).
    pub blind_stop_rate: f32,
    pub workers: usize,
    /// Write each episode's top-down map with its trajectory here
    /// (`<scene>-<method>-<episode>.png`; `None`: no maps).
    pub trajectory_maps: Option<std::path::PathBuf>,
    /// What a goal image is: the goal object's canonical viewpoint (the protocol), or views
    /// of it like the memory keyframes a lifelong run retrieves.
    pub goal_views: GoalViews,
}

/// The goal images of the protocol's episodes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum GoalViews {
    /// The object's viewpoint (`Simulator::viewpoint`), object-centred.
    #[default]
    Viewpoint,
    /// A view of the object `distance_m` away covering at least `min_share` of the frame
    /// (`Simulator::view_of_object`); success is still the success region of that view.
    ObjectView { distance_m: [f32; 2], min_share: f32 },
}

impl Default for PolicyEvalConfig {
    fn default() -> Self {
        Self {
            scenes: ["S1", "S2", "S3", "S4", "S5"].map(String::from).to_vec(),
            episodes: 100,
            max_steps: 300,
            seed: 1,
            min_start_distance_m: 1.5,
            max_start_distance_m: None,
            success_similarity: 0.75,
            blind_stop_rate: 0.02,
            workers: 2,
            trajectory_maps: None,
            goal_views: GoalViews::Viewpoint,
        }
    }
}

/// A controller under evaluation.
#[derive(Clone, Copy)]
pub enum Method<'a> {
    /// With `bump_recovery`, behind a [`BumpRecovery`] reflex (the method `policy+bump`);
    /// with `sim_stop`, also stopping once the embedder's cosine between the current frame
    /// and the goal image reaches it (`policy+sim0.8`; not in the paper: the reward model as
    /// a stop detector); with `stop_threshold`, stopping above that stop probability instead
    /// of the policy config's (`policy@T`, `policy+bump@T`).
    Policy {
        policy: &'a VlaPolicy,
        checkpoint: &'a str,
        bump_recovery: bool,
        sim_stop: Option<f32>,
        stop_threshold: Option<f32>,
    },
    /// The feature policy (`alldaynav_models::nav`), its first waypoint executed, stopping
    /// when its stop head's probability reaches its threshold; `nav+bump` behind the bump
    /// reflex, `nav@T` at another threshold.
    Nav {
        policy: &'a alldaynav_models::nav::NavPolicy,
        checkpoint: &'a str,
        bump_recovery: bool,
        stop_threshold: Option<f32>,
    },
    Random,
    HeadingOnly,
}

impl Method<'_> {
    pub fn name(&self) -> String {
        match self {
            Self::Policy { bump_recovery, sim_stop, stop_threshold, .. } => {
                let mut name = String::from("policy");
                if *bump_recovery {
                    name.push_str("+bump");
                }
                if let Some(s) = sim_stop {
                    name.push_str(&format!("+sim{s}"));
                }
                if let Some(t) = stop_threshold {
                    name.push_str(&format!("@{t}"));
                }
                name
            }
            Self::Nav { bump_recovery, stop_threshold, .. } => {
                let mut name = String::from("nav");
                if *bump_recovery {
                    name.push_str("+bump");
                }
                if let Some(t) = stop_threshold {
                    name.push_str(&format!("@{t}"));
                }
                name
            }
            Self::Random => "random".into(),
            Self::HeadingOnly => "heading_only".into(),
        }
    }
    fn checkpoint(&self) -> String {
        match self {
            Self::Policy { checkpoint, .. } | Self::Nav { checkpoint, .. } => {
                checkpoint.to_string()
            }
            _ => "none".into(),
        }
    }
}

/// One evaluated episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeOutcome {
    pub scene: String,
    pub method: String,
    pub episode: u32,
    pub success_gt: bool,
    pub success_reward: bool,
    pub stopped: bool,
    pub spl: f32,
    pub length: u32,
    pub start_distance_m: f32,
    pub final_distance_m: f32,
    /// The smallest geodesic distance to the goal over the episode, start included.
    pub closest_distance_m: f32,
    /// At some step within the success radius and facing the goal: a success had it stopped
    /// there (steering apart from stopping).
    pub passed_goal: bool,
    /// Steps that ended in a collision (the robot pushing into a wall or an object).
    pub collisions: u32,
    /// The goal object covers at least [`IN_VIEW_MIN_PIXEL_SHARE`] of the first frame (by
    /// ground truth), so the first move could be read off the image.
    pub goal_in_view_at_start: bool,
    /// Stopped within the success radius, whatever the heading.
    pub stopped_inside_radius: bool,
    /// The final heading's difference from the goal view's, degrees (ground truth).
    pub final_heading_error_deg: f32,
    /// Which of the feature policy's controller rules ended the episode (`nav` methods that
    /// stopped; empty otherwise).
    pub stop_reason: String,
}

/// The smallest share of the frame's pixels an object covers to count as in view.
pub const IN_VIEW_MIN_PIXEL_SHARE: f32 = 0.005;

/// Start-distance bands of [`StartBreakdown`], metres (lower bounds; the last is open).
pub const START_BANDS_M: [f32; 3] = [0.0, 3.0, 6.0];

/// Where a method fails: its episodes grouped by what the start offered.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StartBreakdown {
    pub method: String,
    /// `goal in view` / `goal not in view` at the start, or a start-distance band
    /// (`start 3-6 m`).
    pub group: String,
    pub episodes: u32,
    pub sr_gt: f32,
    pub stop_rate: f32,
    pub mean_start_distance_m: f32,
    pub mean_final_distance_m: f32,
    pub mean_closest_distance_m: f32,
    /// Share of episodes that passed through the goal region ([`EpisodeOutcome::passed_goal`]).
    pub passed_goal_rate: f32,
    /// Share of episodes that stopped within the success radius, whatever the heading.
    pub stopped_inside_rate: f32,
    /// Share of steps that ended in a collision.
    pub collision_rate: f32,
}

/// The figures of one scene and method.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MethodScore {
    pub scene: String,
    pub method: String,
    pub episodes: u32,
    pub sr_gt: f32,
    pub sr_reward: f32,
    pub spl: f32,
    pub mean_length: f32,
    pub stop_rate: f32,
}

/// What the job measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PolicyEvalReport {
    pub config: PolicyEvalConfig,
    pub checkpoint: String,
    pub scores: Vec<MethodScore>,
    /// Every method's episodes over all scenes, by start (see [`start_breakdown`]).
    pub breakdown: Vec<StartBreakdown>,
    /// Every other method against the checkpoint's `policy` on the same episodes (empty when
    /// the checkpoint did not run).
    pub against_checkpoint: Vec<crate::mcnemar::McNemar>,
    pub episodes: Vec<EpisodeOutcome>,
    pub seconds: f64,
}

/// [`crate::mcnemar::mcnemar`] of every method in `methods` but `reference` against it, by
/// ground-truth success on the same (scene, episode).
pub fn paired_tests(
    methods: &[&str],
    reference: &str,
    episodes: &[EpisodeOutcome],
) -> Vec<crate::mcnemar::McNemar> {
    let outcomes = |m: &str| -> Vec<((String, u32), bool)> {
        episodes
            .iter()
            .filter(|e| e.method == m)
            .map(|e| ((e.scene.clone(), e.episode), e.success_gt))
            .collect()
    };
    let reference_outcomes = outcomes(reference);
    if reference_outcomes.is_empty() {
        return Vec::new();
    }
    methods
        .iter()
        .filter(|m| **m != reference)
        .map(|m| crate::mcnemar::mcnemar(m, reference, &outcomes(m), &reference_outcomes))
        .collect()
}

/// Every method's episodes (in `methods` order) grouped by whether the goal was in view at
/// the start and by start-distance band; empty groups are left out.
pub fn start_breakdown(methods: &[&str], episodes: &[EpisodeOutcome]) -> Vec<StartBreakdown> {
    let band = |d: f32| START_BANDS_M.iter().rposition(|lo| d >= *lo).unwrap_or(0);
    let band_name = |b: usize| match START_BANDS_M.get(b + 1) {
        Some(hi) => format!("start {}-{} m", START_BANDS_M[b], hi),
        None => format!("start >= {} m", START_BANDS_M[b]),
    };
    let mut out = Vec::new();
    for m in methods {
        let mine: Vec<&EpisodeOutcome> = episodes.iter().filter(|e| e.method == *m).collect();
        let mut groups: Vec<(String, Vec<&EpisodeOutcome>)> = [true, false]
            .iter()
            .map(|v| {
                let name = if *v { "goal in view" } else { "goal not in view" };
                (
                    name.into(),
                    mine.iter().copied().filter(|e| e.goal_in_view_at_start == *v).collect(),
                )
            })
            .collect();
        groups.extend((0..START_BANDS_M.len()).map(|b| {
            (band_name(b), mine.iter().copied().filter(|e| band(e.start_distance_m) == b).collect())
        }));
        for (group, eps) in groups.into_iter().filter(|(_, e)| !e.is_empty()) {
            let n = eps.len() as f32;
            let mean = |f: fn(&EpisodeOutcome) -> f32| eps.iter().map(|e| f(e)).sum::<f32>() / n;
            out.push(StartBreakdown {
                method: m.to_string(),
                group,
                episodes: eps.len() as u32,
                sr_gt: eps.iter().filter(|e| e.success_gt).count() as f32 / n,
                stop_rate: eps.iter().filter(|e| e.stopped).count() as f32 / n,
                mean_start_distance_m: mean(|e| e.start_distance_m),
                mean_final_distance_m: mean(|e| e.final_distance_m),
                mean_closest_distance_m: mean(|e| e.closest_distance_m),
                passed_goal_rate: eps.iter().filter(|e| e.passed_goal).count() as f32 / n,
                stopped_inside_rate: eps.iter().filter(|e| e.stopped_inside_radius).count() as f32
                    / n,
                collision_rate: eps.iter().map(|e| e.collisions).sum::<u32>() as f32
                    / eps.iter().map(|e| e.length).sum::<u32>().max(1) as f32,
            });
        }
    }
    out
}

/// An episode's start pose, goal viewpoint and goal object (index into the scene's objects).
type StartAndGoal = ([f32; 3], [f32; 3], usize);

/// The fixed episodes of a scene.
fn episode_specs(
    sim: &mut Simulator,
    cfg: &PolicyEvalConfig,
    scene: &str,
) -> Result<Vec<StartAndGoal>, JobError> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ fnv(scene));
    if !(0..sim.scene().objects.len()).any(|k| sim.viewpoint(k).is_some()) {
        return Err(JobError::Config(format!("scene {scene}: no object has a viewpoint")));
    }
    let max = cfg.max_start_distance_m.unwrap_or(f32::INFINITY);
    if max <= cfg.min_start_distance_m {
        return Err(JobError::Config(format!(
            "max_start_distance_m {max} is not above min_start_distance_m {}; widen the band",
            cfg.min_start_distance_m
        )));
    }
    let band = if max.is_finite() {
        format!("{}-{max} m", cfg.min_start_distance_m)
    } else {
        format!("{} m", cfg.min_start_distance_m)
    };
    let mut out = Vec::new();
    for i in 0..cfg.episodes {
        let mut tries = 0;
        loop {
            tries += 1;
            // A narrow band rejects most uniform starts; 20,000 draws cost milliseconds.
            if tries > 20_000 {
                return Err(JobError::Config(format!(
                    "scene {scene}: no start {band} from a goal after 20000 draws; widen the band"
                )));
            }
            let (object, mut goal) = crate::sim_episodes::random_object_view(sim, &mut rng);
            if let GoalViews::ObjectView { distance_m, min_share } = cfg.goal_views {
                match sim.view_of_object(object, distance_m, min_share, &mut rng) {
                    Some(view) => goal = view,
                    None => continue,
                }
            }
            let start = sim.random_pose(&mut rng);
            let spec = EpisodeSpec { start, goal: Some(goal), episode_index: i, max_steps: 1 };
            if sim.reset(&spec).is_err() {
                continue;
            }
            if sim.geodesic_to_goal().is_some_and(|d| d >= cfg.min_start_distance_m && d <= max) {
                out.push((start, goal, object));
                break;
            }
        }
    }
    Ok(out)
}

/// FNV-1a of a name (per-scene seeds).
pub(crate) fn fnv(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// The job.
pub struct PolicyEvalJob<'a> {
    pub config: PolicyEvalConfig,
    pub methods: Vec<Method<'a>>,
    /// For reward-model success; without one, `success_reward` is false throughout.
    pub embedder: Option<&'a dyn ImageTextEmbedder>,
}

impl PolicyEvalJob<'_> {
    /// Runs one episode of `method`.
    fn episode(
        &self,
        sim: &mut Simulator,
        method: Method<'_>,
        scene: &str,
        index: u32,
        (start, goal, object): StartAndGoal,
    ) -> Result<EpisodeOutcome, JobError> {
        let cfg = &self.config;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ fnv(scene) ^ ((index as u64 + 1) << 32));
        let spec =
            EpisodeSpec { start, goal: Some(goal), episode_index: index, max_steps: cfg.max_steps };
        let mut obs = sim.reset(&spec)?;
        // The goal image is rendered in the episode's scene state (dynamic scenes move).
        let goal_img = sim.render_at(goal, false).0.to_image();
        let start_distance_m = sim.geodesic_to_goal().unwrap_or(f32::NAN);
        let goal_in_view_at_start = {
            let id = &sim.scene().objects[object].id;
            let meta = sim.render_at(start, true).1;
            meta.is_some_and(|m| {
                m.objects.iter().any(|o| o.id == *id && o.pixel_share >= IN_VIEW_MIN_PIXEL_SHARE)
            })
        };
        let mut bump = match method {
            Method::Policy { bump_recovery: true, .. }
            | Method::Nav { bump_recovery: true, .. } => Some(BumpRecovery::new(rng.random())),
            _ => None,
        };
        let mut nav = match method {
            Method::Nav { policy, stop_threshold, .. } => {
                let s = policy.session(&goal_img)?;
                Some(match stop_threshold {
                    Some(t) => s.with_stop_threshold(t),
                    None => s,
                })
            }
            _ => None,
        };
        let mut session = match method {
            Method::Policy { policy, stop_threshold, .. } => {
                let goal = image_tensor(&goal_img, policy.config(), policy.device())?;
                let session = PolicySession::new(policy, &goal)?;
                Some(match stop_threshold {
                    Some(t) => session.with_stop_threshold(t)?,
                    None => session,
                })
            }
            _ => None,
        };
        // The goal's embedding, for a stop by similarity.
        let sim_stop = match (method, self.embedder) {
            (Method::Policy { sim_stop: Some(t), .. }, Some(e)) => {
                Some((t, e, e.embed_images(&[&goal_img])?.remove(0)))
            }
            (Method::Policy { sim_stop: Some(_), .. }, None) => {
                return Err(JobError::Config(
                    "policy eval: a similarity stop (sim_stop) needs the embedder".into(),
                ));
            }
            _ => None,
        };
        let mut turn_left = 0u32;
        let mut turn = 0f32;
        let mut collided = false;
        let mut closest_distance_m = start_distance_m;
        let mut passed_goal = sim.at_goal();
        let mut collisions = 0u32;
        let mut trajectory = vec![start];
        let stopped = loop {
            let action = match (&mut session, method) {
                (_, Method::Nav { .. }) => {
                    let s = nav.as_mut().expect("a nav session");
                    let d = s.decide(&obs.frame.to_image())?;
                    // Ground truth beside the net's estimates, for failure analysis only:
                    // the goal view in the robot frame, and in the odometry (start) frame
                    // the controller's belief lives in.
                    tracing::trace!(
                        scene,
                        episode = index,
                        step = obs.step,
                        primitive = d.primitive,
                        stop_p = d.stop_probability,
                        visible_p = d.visible_probability,
                        distance_m = d.distance_m,
                        true_distance_m = sim.geodesic_to_goal().unwrap_or(f32::NAN),
                        goal_pose = ?d.goal_pose,
                        true_goal_pose = ?alldaynav_models::nav::session::relative_pose(sim.true_pose(), goal),
                        belief = ?s.controller().and_then(|c| c.goal_belief()),
                        belief_fitted = s.controller().is_some_and(|c| c.belief_fitted()),
                        true_goal_in_odometry = ?alldaynav_models::nav::session::relative_pose(start, goal),
                        "nav decision"
                    );
                    let proposed = d.action;
                    match &mut bump {
                        Some(b) => b.action(proposed, collided),
                        None => proposed,
                    }
                }
                (Some(s), Method::Policy { policy, .. }) => {
                    let frame =
                        image_tensor(&obs.frame.to_image(), policy.config(), policy.device())?;
                    let mut proposed = crate::sim_episodes::decision_action(&s.step(&frame)?);
                    if let Some((t, e, goal)) = &sim_stop
                        && !proposed.stop
                    {
                        let v = e.embed_images(&[&obs.frame.to_image()])?;
                        if alldaynav_models::cosine(&v[0], goal) >= *t {
                            proposed = Action::stop();
                        }
                    }
                    match &mut bump {
                        Some(b) => b.action(proposed, collided),
                        None => proposed,
                    }
                }
                _ if rng.random::<f32>() < cfg.blind_stop_rate => Action::stop(),
                (_, Method::Random) => {
                    if obs.step % 5 == 0 {
                        turn = rng.random_range(-0.7..0.7);
                    }
                    let forward: f32 = rng.random_range(0.2..1.0);
                    Action { waypoints: [[forward, 0.0, turn]; WAYPOINTS], stop: false }
                }
                _ => {
                    // heading_only: straight on; after a collision, turn one way for a while.
                    if collided {
                        turn_left = rng.random_range(2..6);
                        turn = if rng.random::<bool>() { 1.0 } else { -1.0 };
                    }
                    if turn_left > 0 {
                        turn_left -= 1;
                        Action { waypoints: [[0.0, 0.0, turn]; WAYPOINTS], stop: false }
                    } else {
                        Action { waypoints: [[1.0, 0.0, 0.0]; WAYPOINTS], stop: false }
                    }
                }
            };
            let out = sim.step(&action)?;
            if let Some(s) = nav.as_mut() {
                s.advance(&action, out.collision);
            }
            tracing::trace!(
                scene,
                episode = index,
                step = obs.step,
                pose = ?sim.true_pose(),
                first_waypoint = ?action.waypoints[0],
                stop = action.stop,
                collision = out.collision,
                "eval step"
            );
            collided = out.collision;
            collisions += u32::from(out.collision);
            trajectory.push(sim.true_pose());
            obs = out.observation;
            if let Some(d) = sim.geodesic_to_goal() {
                closest_distance_m = closest_distance_m.min(d);
            }
            passed_goal |= sim.at_goal();
            if out.done {
                break out.stopped;
            }
        };
        if let Some(dir) = &cfg.trajectory_maps {
            std::fs::create_dir_all(dir).map_err(|e| crate::files::io_error(dir, e))?;
            let img =
                alldaynav_sim::map::top_down(sim.scene(), sim.grid(), &trajectory, Some(goal));
            let path = dir.join(format!("{scene}-{}-{index:03}.png", method.name()));
            img.save(&path).map_err(|e| JobError::Image(format!("{}: {e}", path.display())))?;
        }
        let success_reward = match (stopped, self.embedder) {
            (true, Some(e)) => {
                let v = e.embed_images(&[&obs.frame.to_image(), &goal_img])?;
                alldaynav_models::cosine(&v[0], &v[1]) >= cfg.success_similarity
            }
            _ => false,
        };
        Ok(EpisodeOutcome {
            scene: scene.to_string(),
            method: method.name(),
            episode: index,
            success_gt: sim.success(),
            success_reward,
            stopped,
            spl: sim.spl(),
            length: obs.step,
            start_distance_m,
            final_distance_m: sim.geodesic_to_goal().unwrap_or(f32::NAN),
            closest_distance_m,
            passed_goal,
            collisions,
            goal_in_view_at_start,
            stopped_inside_radius: stopped
                && sim.geodesic_to_goal().is_some_and(|d| d <= sim.config().success_radius_m),
            final_heading_error_deg: alldaynav_sim::sim::wrap(sim.true_pose()[2] - goal[2])
                .abs()
                .to_degrees(),
            stop_reason: nav
                .as_ref()
                .and_then(|s| s.controller())
                .and_then(|c| c.stop_reason())
                .map(|r| format!("{r:?}"))
                .unwrap_or_default(),
        })
    }

    /// Runs every scene and method, writes the rows when a lake is given, and returns the
    /// report (episodes sorted by scene, method, episode).
    pub async fn run(&self, lake: Option<&Lake>) -> Result<PolicyEvalReport, JobError> {
        let cfg = &self.config;
        let t0 = std::time::Instant::now();
        let mut specs = BTreeMap::new();
        for scene in &cfg.scenes {
            let mut sim =
                Simulator::new(alldaynav_sim::scenes::load(scene)?, SimConfig::default())?;
            specs.insert(scene.clone(), episode_specs(&mut sim, cfg, scene)?);
        }
        // Work items: (scene, method, episode range), handed out to the workers.
        let chunk = 10u32;
        let mut items = Vec::new();
        for scene in &cfg.scenes {
            for (m, _) in self.methods.iter().enumerate() {
                for lo in (0..cfg.episodes).step_by(chunk as usize) {
                    items.push((scene.clone(), m, lo, (lo + chunk).min(cfg.episodes)));
                }
            }
        }
        let total = (cfg.scenes.len() * self.methods.len()) as u64 * cfg.episodes as u64;
        let bar = crate::progress::bar(total, "policy evaluation (episodes)");
        let queue = Mutex::new(items);
        let results: Mutex<Vec<EpisodeOutcome>> = Mutex::new(Vec::new());
        let first_error: Mutex<Option<JobError>> = Mutex::new(None);
        std::thread::scope(|s| {
            for _ in 0..cfg.workers.max(1) {
                s.spawn(|| {
                    let mut sims: BTreeMap<String, Simulator> = BTreeMap::new();
                    while let Some((scene, m, lo, hi)) = queue.lock().ok().and_then(|mut q| q.pop())
                    {
                        let mut run = || -> Result<Vec<EpisodeOutcome>, JobError> {
                            if !sims.contains_key(&scene) {
                                let sim = Simulator::new(
                                    alldaynav_sim::scenes::load(&scene)?,
                                    SimConfig::default(),
                                )?;
                                sims.insert(scene.clone(), sim);
                            }
                            let sim = sims.get_mut(&scene).expect("inserted");
                            (lo..hi)
                                .map(|i| {
                                    let out = self.episode(
                                        sim,
                                        self.methods[m],
                                        &scene,
                                        i,
                                        specs[&scene][i as usize],
                                    );
                                    bar.inc(1);
                                    out
                                })
                                .collect()
                        };
                        match run() {
                            Ok(v) => results.lock().expect("results").extend(v),
                            Err(e) => {
                                first_error.lock().expect("error").get_or_insert(e);
                                break;
                            }
                        }
                    }
                });
            }
        });
        bar.finish_and_clear();
        if let Some(e) = first_error.into_inner().expect("error") {
            return Err(e);
        }
        let mut episodes = results.into_inner().expect("results");
        // The methods' names once (each is built from its settings), in the methods' order.
        let names: Vec<String> = self.methods.iter().map(Method::name).collect();
        let order = |m: &str| names.iter().position(|x| x == m).unwrap_or(usize::MAX);
        episodes.sort_by(|a, b| {
            (cfg.scenes.iter().position(|s| *s == a.scene), order(&a.method), a.episode).cmp(&(
                cfg.scenes.iter().position(|s| *s == b.scene),
                order(&b.method),
                b.episode,
            ))
        });
        let mut scores = Vec::new();
        for scene in cfg.scenes.iter().map(String::as_str).chain(["all"]) {
            for name in &names {
                let eps: Vec<&EpisodeOutcome> = episodes
                    .iter()
                    .filter(|e| (scene == "all" || e.scene == scene) && e.method == *name)
                    .collect();
                let n = eps.len().max(1) as f32;
                let share =
                    |f: fn(&EpisodeOutcome) -> bool| eps.iter().filter(|e| f(e)).count() as f32 / n;
                scores.push(MethodScore {
                    scene: scene.to_string(),
                    method: name.clone(),
                    episodes: eps.len() as u32,
                    sr_gt: share(|e| e.success_gt),
                    sr_reward: share(|e| e.success_reward),
                    spl: eps.iter().map(|e| e.spl).sum::<f32>() / n,
                    mean_length: eps.iter().map(|e| e.length as f32).sum::<f32>() / n,
                    stop_rate: share(|e| e.stopped),
                });
            }
        }
        // Each learned method's own checkpoint (the VLA's and the feature policy's differ).
        let checkpoints: std::collections::BTreeMap<String, String> = self
            .methods
            .iter()
            .filter(|m| matches!(m, Method::Policy { .. } | Method::Nav { .. }))
            .map(|m| (m.name(), m.checkpoint()))
            .collect();
        // The report's checkpoint: the VLA policy's when it ran, else the feature policy's.
        let checkpoint = self
            .methods
            .iter()
            .find(|m| matches!(m, Method::Policy { .. }))
            .or_else(|| self.methods.iter().find(|m| matches!(m, Method::Nav { .. })))
            .map(Method::checkpoint)
            .unwrap_or_else(|| "none".into());
        if let Some(lake) = lake {
            let now = alldaynav_lake::now_micros();
            let rows: Vec<EvaluationRow> = episodes
                .iter()
                .map(|e| {
                    let ckpt = checkpoints.get(&e.method).cloned().unwrap_or_else(|| "none".into());
                    EvaluationRow {
                        evaluation_id: format!(
                            "gt-goal-{}-{}-{}-{:03}",
                            ckpt, e.method, e.scene, e.episode
                        ),
                        checkpoint_id: ckpt,
                        method: format!("gt_goal:{}", e.method),
                        scene: e.scene.clone(),
                        instruction_id: format!("gt-goal-{}-{:03}", e.scene, e.episode),
                        success_reward: e.success_reward,
                        success_gt: e.success_gt,
                        spl: e.spl,
                        length: e.length as i64,
                        created_at: TimestampMicros(now.0),
                    }
                })
                .collect();
            lake.append(&rows, &WriteContext::new("policy_eval", "eval").with_params(cfg)).await?;
        }
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        Ok(PolicyEvalReport {
            config: cfg.clone(),
            checkpoint,
            scores,
            breakdown: start_breakdown(&names, &episodes),
            against_checkpoint: paired_tests(&names, "policy", &episodes),
            episodes,
            seconds: t0.elapsed().as_secs_f64(),
        })
    }
}

/// `report.md`, `results.json` and `episodes.csv` in `out`.
pub fn write_policy_eval_report(out: &Path, r: &PolicyEvalReport) -> Result<(), JobError> {
    std::fs::create_dir_all(out).map_err(|e| crate::files::io_error(out, e))?;
    let band = match r.config.max_start_distance_m {
        Some(max) => format!("{}-{max} m", r.config.min_start_distance_m),
        None => format!("at least {} m", r.config.min_start_distance_m),
    };
    let mut md = format!(
        "# Policy evaluation with ground-truth goal images\n\nCheckpoint `{}`; {} episodes per scene from fixed starts (seed {}), at most {} steps, starts {band} from the goal (geodesic); {:.0} s.\n\n| scene | method | SR (ground truth) | SR (reward model) | SPL | mean length | stop rate |\n|---|---|---|---|---|---|---|\n",
        r.checkpoint, r.config.episodes, r.config.seed, r.config.max_steps, r.seconds
    );
    for s in &r.scores {
        md.push_str(&format!(
            "| {} | {} | {:.2} | {:.2} | {:.3} | {:.1} | {:.2} |\n",
            s.scene, s.method, s.sr_gt, s.sr_reward, s.spl, s.mean_length, s.stop_rate
        ));
    }
    md.push_str(&format!(
        "\n## By start (all scenes)\n\nIn view: the goal object covers at least {:.1}% of the first frame.\n\n| method | start | episodes | SR (ground truth) | passed the goal | stopped | stopped within the radius | collisions a step | mean start distance (m) | mean final distance (m) | mean closest distance (m) |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        IN_VIEW_MIN_PIXEL_SHARE * 100.0
    ));
    for b in &r.breakdown {
        md.push_str(&format!(
            "| {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.3} | {:.2} | {:.2} | {:.2} |\n",
            b.method,
            b.group,
            b.episodes,
            b.sr_gt,
            b.passed_goal_rate,
            b.stop_rate,
            b.stopped_inside_rate,
            b.collision_rate,
            b.mean_start_distance_m,
            b.mean_final_distance_m,
            b.mean_closest_distance_m
        ));
    }
    if !r.against_checkpoint.is_empty() {
        md.push_str(&format!(
            "\n## Against `policy`, the checkpoint `{}` (McNemar, exact, paired episodes)\n\n| method | episodes | only it succeeded | only `policy` succeeded | p (two-sided) |\n|---|---|---|---|---|\n",
            r.checkpoint
        ));
        for t in &r.against_checkpoint {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {:.2e} |\n",
                t.method, t.pairs, t.only_method, t.only_reference, t.p_value
            ));
        }
    }
    write_text(&out.join("report.md"), &md)?;
    write_text(&out.join("results.json"), &serde_json::to_string_pretty(r)?)?;
    let mut csv = String::from(
        "scene,method,episode,success_gt,success_reward,stopped,stopped_inside_radius,spl,length,start_distance_m,final_distance_m,closest_distance_m,passed_goal,collisions,goal_in_view_at_start,final_heading_error_deg,stop_reason\n",
    );
    for e in &r.episodes {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            e.scene,
            e.method,
            e.episode,
            e.success_gt,
            e.success_reward,
            e.stopped,
            e.stopped_inside_radius,
            e.spl,
            e.length,
            e.start_distance_m,
            e.final_distance_m,
            e.closest_distance_m,
            e.passed_goal,
            e.collisions,
            e.goal_in_view_at_start,
            e.final_heading_error_deg,
            e.stop_reason
        ));
    }
    write_text(&out.join("episodes.csv"), &csv)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(method: &str, start: f32, in_view: bool, success: bool) -> EpisodeOutcome {
        EpisodeOutcome {
            scene: "S1".into(),
            method: method.into(),
            episode: 0,
            success_gt: success,
            success_reward: false,
            stopped: success,
            spl: 0.0,
            length: 10,
            start_distance_m: start,
            final_distance_m: if success { 0.5 } else { start },
            closest_distance_m: if success { 0.5 } else { start },
            passed_goal: success,
            collisions: if success { 0 } else { 5 },
            goal_in_view_at_start: in_view,
            stopped_inside_radius: success,
            final_heading_error_deg: 0.0,
            stop_reason: String::new(),
        }
    }

    #[test]
    fn start_breakdown_groups_by_view_and_band() {
        let eps = [
            outcome("policy", 2.0, true, true),
            outcome("policy", 2.5, false, false),
            outcome("policy", 7.0, false, false),
            outcome("random", 4.0, true, false),
        ];
        let b = start_breakdown(&["policy", "random"], &eps);
        let row = |m: &str, g: &str| {
            b.iter().find(|r| r.method == m && r.group == g).unwrap_or_else(|| panic!("{m} {g}"))
        };
        assert_eq!(row("policy", "goal in view").episodes, 1);
        assert_eq!(row("policy", "goal in view").sr_gt, 1.0);
        assert_eq!(row("policy", "goal not in view").episodes, 2);
        assert_eq!(row("policy", "goal not in view").sr_gt, 0.0);
        let near = row("policy", "start 0-3 m");
        assert_eq!((near.episodes, near.sr_gt, near.stop_rate), (2, 0.5, 0.5));
        assert!((near.mean_start_distance_m - 2.25).abs() < 1e-6);
        assert!((near.mean_final_distance_m - 1.5).abs() < 1e-6);
        assert!((near.mean_closest_distance_m - 1.5).abs() < 1e-6);
        assert_eq!(near.passed_goal_rate, 0.5);
        assert_eq!(near.collision_rate, 0.25, "5 of the 20 steps");
        assert_eq!(row("policy", "start >= 6 m").episodes, 1);
        assert_eq!(row("random", "start 3-6 m").episodes, 1);
        // Empty groups are left out; methods keep their order.
        assert!(b.iter().all(|r| r.episodes > 0));
        assert!(!b.iter().any(|r| r.method == "random" && r.group == "goal not in view"));
        assert_eq!(b[0].method, "policy");
    }

    #[test]
    fn start_band_bounds_the_episodes() {
        let mut sim =
            Simulator::new(alldaynav_sim::scenes::load("S1").unwrap(), SimConfig::default())
                .unwrap();
        let cfg = PolicyEvalConfig {
            episodes: 12,
            max_start_distance_m: Some(3.0),
            ..Default::default()
        };
        let specs = episode_specs(&mut sim, &cfg, "S1").unwrap();
        assert_eq!(specs.len(), 12);
        for (start, goal, object) in &specs {
            let spec =
                EpisodeSpec { start: *start, goal: Some(*goal), episode_index: 0, max_steps: 1 };
            sim.reset(&spec).unwrap();
            let d = sim.geodesic_to_goal().unwrap();
            assert!((1.5..=3.0).contains(&d), "start {d} m from the goal");
            let vp = sim.viewpoint(*object).unwrap();
            assert_eq!([vp.x, vp.y, vp.yaw], *goal);
        }
        // The same seed gives the same episodes; a band that is empty is refused by name.
        assert_eq!(episode_specs(&mut sim, &cfg, "S1").unwrap(), specs);
        let bad = PolicyEvalConfig { max_start_distance_m: Some(1.0), ..cfg };
        let e = episode_specs(&mut sim, &bad, "S1").unwrap_err().to_string();
        assert!(e.contains("max_start_distance_m"), "{e}");
    }
}

#[cfg(test)]
mod probe {
    use super::*;
    use alldaynav_sim::expert::ExpertConfig;

    use crate::pearson as corr;

    fn std(a: &[f32]) -> f32 {
        let n = a.len() as f32;
        let m = a.iter().sum::<f32>() / n;
        (a.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / n).sqrt()
    }

    /// What the learnability probes start from: a generated training scene, their RNG, and a
    /// tiny policy with seeded random weights and its optimiser.
    struct Fresh {
        dev: candle_core::Device,
        cfg: alldaynav_models::policy::PolicyConfig,
        sim: Simulator,
        rng: rand_chacha::ChaCha8Rng,
        vars: candle_nn::VarMap,
        p: VlaPolicy,
        opt: crate::optim::AdamWState,
    }

    #[allow(clippy::print_stdout)] // says where the weights came from, in a diagnostic
    fn fresh() -> Fresh {
        use candle_nn::{VarBuilder, VarMap};
        use rand::SeedableRng;
        let dev = candle_core::Device::Cpu;
        let cfg = alldaynav_models::policy::PolicyConfig::default();
        let sim =
            Simulator::new(alldaynav_sim::generate::training_scene(2000), SimConfig::default())
                .unwrap();
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, candle_core::DType::F32, &dev);
        let p = VlaPolicy::new(&cfg, vb).unwrap();
        alldaynav_models::tiny::randomise(&vars, 7, &[]).unwrap();
        // ALLDAYNAV_PROBE_INIT: start from a checkpoint's weights instead (parameters it
        // lacks keep their seeded values), to tell a hard task from a bad starting point.
        if let Some(init) = std::env::var_os("ALLDAYNAV_PROBE_INIT") {
            let kept = crate::pretrain::init_weights(&vars, std::path::Path::new(&init)).unwrap();
            println!("initial weights from {}; seeded: {kept:?}", init.to_string_lossy());
        }
        let opt = crate::optim::AdamWState::new(&vars, Default::default()).unwrap();
        let rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        Fresh { dev, cfg, sim, rng, vars, p, opt }
    }

    /// Can the tiny policy learn to match its goal at all? From random weights, its stop
    /// head alone is trained (BCE, AdamW) to fire when the goal image is the current frame
    /// and not when it is another view of the same scene, with no history; then scored on
    /// views it never saw. A net that cannot learn this cannot learn to stop at goals.
    /// `cargo test --profile tuned -p alldaynav-jobs probe_goal_matching -- --ignored --nocapture`
    #[test]
    #[ignore = "a diagnostic of the architecture; prints figures"]
    #[allow(clippy::print_stdout)] // a diagnostic run by hand with --nocapture
    fn probe_goal_matching_is_learnable() {
        use candle_core::Tensor;
        use rand::Rng;
        let Fresh { dev, cfg, sim, mut rng, vars: _vars, p, mut opt } = fresh();
        let frames: Vec<Tensor> = (0..160)
            .map(|_| {
                let img = sim.render_at(sim.random_pose(&mut rng), false).0.to_image();
                image_tensor(&img, &cfg, &dev).unwrap()
            })
            .collect();
        let (train, test) = frames.split_at(120);
        let batch = |set: &[Tensor], n: usize, rng: &mut rand_chacha::ChaCha8Rng| {
            let (mut g, mut c, mut y) = (vec![], vec![], vec![]);
            for k in 0..n {
                let a = rng.random_range(0..set.len());
                let b =
                    if k % 2 == 0 { a } else { (a + rng.random_range(1..set.len())) % set.len() };
                g.push(set[a].clone());
                c.push(set[b].clone());
                y.push(if a == b { 1.0f32 } else { 0.0 });
            }
            let enc = |v: Vec<Tensor>| p.encode_frames(&Tensor::cat(&v, 0).unwrap()).unwrap();
            (enc(g), enc(c), Tensor::from_vec(y, n, &dev).unwrap())
        };
        let accuracy = |logits: &Tensor, y: &Tensor| {
            let l: Vec<f32> = logits.to_vec1().unwrap();
            let y: Vec<f32> = y.to_vec1().unwrap();
            l.iter().zip(&y).filter(|(l, y)| (**l > 0.0) == (**y > 0.5)).count() as f32
                / y.len() as f32
        };
        for step in 0..=300 {
            let (g, c, y) = batch(train, 32, &mut rng);
            let out = p.forward_batch(&g, &c, None, None).unwrap();
            let z = &out.stop_logit;
            // BCE with logits: softplus(z) - y z.
            let sp = (z.relu().unwrap()
                + (z.abs().unwrap().neg().unwrap().exp().unwrap() + 1.0).unwrap().log().unwrap())
            .unwrap();
            let loss = (sp - (z * &y).unwrap()).unwrap().mean_all().unwrap();
            if step % 50 == 0 {
                let (tg, tc, ty) = batch(test, 64, &mut rng);
                let t = p.forward_batch(&tg, &tc, None, None).unwrap();
                println!(
                    "step {step}: train BCE {:.3}, accuracy {:.2}; unseen views: accuracy {:.2}",
                    loss.to_scalar::<f32>().unwrap(),
                    accuracy(z, &y),
                    accuracy(&t.stop_logit, &ty)
                );
            }
            opt.update(&loss.backward().unwrap(), 1e-3).unwrap();
        }
    }

    /// Can the tiny policy learn to turn towards its goal at all? From random weights, the
    /// first waypoint's turn alone is trained (MSE, AdamW) on pairs of views from the same
    /// place: the current view and the view turned by `d` (uniform in +-30 degrees, one
    /// control step's most), labelled `d / 30 degrees`; then its correlation with the label
    /// on places it never saw. The simplest steering there is: the goal is in view, shifted.
    /// `ALLDAYNAV_PROBE_STEPS` (default 250) sets the steps, `ALLDAYNAV_PROBE_LR` the
    /// learning rate (default 1e-3, constant); with `ALLDAYNAV_PROBE_SINCOS` set,
    /// the position embeddings start as fixed 2D sine-cosine codes at the tokens' scale
    /// instead of small random ones (does the net fail to learn where things are?).
    /// `cargo test --profile tuned --workspace --lib probe_steering -- --ignored --nocapture`
    #[test]
    #[ignore = "a diagnostic of the architecture; prints figures"]
    #[allow(clippy::print_stdout)] // a diagnostic run by hand with --nocapture
    fn probe_steering_is_learnable() {
        use alldaynav_sim::env::MAX_TURN_RAD;
        use candle_core::{IndexOp, Tensor};
        use rand::Rng;
        let Fresh { dev, cfg, sim, mut rng, vars, p, mut opt } = fresh();
        let poses: Vec<[f32; 3]> = (0..400).map(|_| sim.random_pose(&mut rng)).collect();
        let (train, test) = poses.split_at(300);
        if std::env::var_os("ALLDAYNAV_PROBE_SINCOS").is_some() {
            let pos = alldaynav_models::policy::sincos_position(cfg.grid, cfg.d_model);
            let t = Tensor::from_vec(pos, (cfg.tokens_per_frame(), cfg.d_model), &dev).unwrap();
            vars.data().lock().unwrap()["position"].set(&t).unwrap();
        }
        let view = |pose: [f32; 3]| {
            image_tensor(&sim.render_at(pose, false).0.to_image(), &cfg, &dev).unwrap()
        };
        let batch = |set: &[[f32; 3]], n: usize, rng: &mut rand_chacha::ChaCha8Rng| {
            let (mut g, mut c, mut y) = (vec![], vec![], vec![]);
            for _ in 0..n {
                let pose = set[rng.random_range(0..set.len())];
                let d = rng.random_range(-1.0f32..1.0);
                c.push(view(pose));
                g.push(view([pose[0], pose[1], pose[2] + d * MAX_TURN_RAD]));
                y.push(d);
            }
            let enc = |v: Vec<Tensor>| p.encode_frames(&Tensor::cat(&v, 0).unwrap()).unwrap();
            (enc(g), enc(c), y)
        };
        let steps: usize =
            std::env::var("ALLDAYNAV_PROBE_STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(250);
        let lr: f64 =
            std::env::var("ALLDAYNAV_PROBE_LR").ok().and_then(|s| s.parse().ok()).unwrap_or(1e-3);
        for step in 0..=steps {
            let (g, c, y) = batch(train, 32, &mut rng);
            let out = p.forward_batch(&g, &c, None, None).unwrap();
            let turn = out.waypoints.i((.., 0, 2)).unwrap();
            let target = Tensor::from_vec(y.clone(), y.len(), &dev).unwrap();
            let loss = (turn.clone() - target).unwrap().sqr().unwrap().mean_all().unwrap();
            if step % 50 == 0 || step == steps {
                let (tg, tc, ty) = batch(test, 64, &mut rng);
                let t = p.forward_batch(&tg, &tc, None, None).unwrap();
                let tt: Vec<f32> = t.waypoints.i((.., 0, 2)).unwrap().to_vec1().unwrap();
                let tr: Vec<f32> = turn.to_vec1().unwrap();
                println!(
                    "step {step}: train MSE {:.3} (label variance 0.333), corr {:.2}; unseen \
                     places: corr {:.2}, std {:.3}",
                    loss.to_scalar::<f32>().unwrap(),
                    corr(&tr, &y),
                    corr(&tt, &ty),
                    std(&tt)
                );
            }
            opt.update(&loss.backward().unwrap(), lr).unwrap();
        }
    }

    /// Does the shipped policy use its goal? At the first step of fixed episodes (no
    /// history): its total turn (sum of the 8 dtheta) with the true goal, with another
    /// episode's goal, and the expert's; its stop probability with the true goal and with the
    /// current frame as the goal (a policy that matches goals should stop there); and its turn
    /// with a near goal, the view the expert has 10 steps later (a hindsight goal, mostly in
    /// sight: the expert's turn towards it is its turn towards the true goal).
    /// `cargo test --profile tuned -p alldaynav-jobs probe_goal_use -- --ignored --nocapture`
    #[test]
    #[ignore = "a diagnostic of the shipped policy; prints figures"]
    #[allow(clippy::print_stdout)] // a diagnostic run by hand with --nocapture
    fn probe_goal_use() {
        // ALLDAYNAV_PROBE_POLICY: another policy folder (a candidate checkpoint) to probe.
        let dir = std::env::var_os("ALLDAYNAV_PROBE_POLICY").map_or_else(
            || alldaynav_models::repo_root().join(alldaynav_models::policy::SHIPPED_POLICY_DIR),
            std::path::PathBuf::from,
        );
        let p = alldaynav_models::policy::load_policy_dir(&dir, &candle_core::Device::Cpu).unwrap();
        let expert = ExpertConfig { face_within_deg: Some(30.0), ..Default::default() };
        let cfg = PolicyEvalConfig { episodes: 60, ..Default::default() };
        let scenes: Vec<(String, alldaynav_sim::SceneFile)> = vec![
            ("train-2000".into(), alldaynav_sim::generate::training_scene(2000)),
            ("train-2001".into(), alldaynav_sim::generate::training_scene(2001)),
            ("S1".into(), alldaynav_sim::scenes::load("S1").unwrap()),
            ("S3".into(), alldaynav_sim::scenes::load("S3").unwrap()),
        ];
        for (name, file) in scenes {
            let mut sim = Simulator::new(file, SimConfig::default()).unwrap();
            let specs = episode_specs(&mut sim, &cfg, &name).unwrap();
            let step = |goal: &image::RgbImage, frame: &image::RgbImage| {
                let t = |i: &image::RgbImage| image_tensor(i, p.config(), p.device()).unwrap();
                let mut s = PolicySession::new(&p, &t(goal)).unwrap();
                s.step(&t(frame)).unwrap()
            };
            let (mut own, mut other, mut exp, mut own_dx, mut exp_dx) =
                (vec![], vec![], vec![], vec![], vec![]);
            let (mut stop_own, mut stop_self) = (vec![], vec![]);
            let (mut near, mut near_exp) = (vec![], vec![]);
            for (i, &(start, goal, _)) in specs.iter().enumerate() {
                let (_, other_goal, _) = specs[(i + 1) % specs.len()];
                let spec =
                    EpisodeSpec { start, goal: Some(goal), episode_index: 0, max_steps: 300 };
                let obs = sim.reset(&spec).unwrap();
                let Some(e) = sim.expert_action(&expert) else { continue };
                let frame = obs.frame.to_image();
                let g = sim.render_at(goal, false).0.to_image();
                let g2 = sim.render_at(other_goal, false).0.to_image();
                let a = step(&g, &frame);
                let b = step(&g2, &frame);
                let c = step(&frame, &frame);
                let turn = |w: &[[f32; 3]]| w.iter().map(|q| q[2]).sum::<f32>();
                own.push(turn(&a.waypoints));
                other.push(turn(&b.waypoints));
                exp.push(turn(&e.waypoints));
                own_dx.push(a.waypoints.iter().map(|q| q[0]).sum::<f32>());
                exp_dx.push(e.waypoints.iter().map(|q| q[0]).sum::<f32>());
                stop_own.push(a.stop_probability);
                stop_self.push(c.stop_probability);
                let mut ahead = None;
                for _ in 0..10 {
                    let Some(a) = sim.expert_action(&expert).filter(|a| !a.stop) else { break };
                    ahead = Some(sim.step(&a).unwrap().observation.frame.to_image());
                }
                if let Some(g) = ahead {
                    near.push(turn(&step(&g, &frame).waypoints));
                    near_exp.push(turn(&e.waypoints));
                }
            }
            // 1 where the policy turns the expert's way, over the steps where the expert turns.
            let agreement = |policy: &[f32], expert: &[f32]| {
                policy
                    .iter()
                    .zip(expert)
                    .filter(|(_, e)| e.abs() > 0.5)
                    .map(|(a, e)| f32::from(a.signum() == e.signum()))
                    .collect::<Vec<_>>()
            };
            let (agree, near_agree) = (agreement(&own, &exp), agreement(&near, &near_exp));
            let diff: Vec<f32> = own.iter().zip(&other).map(|(a, b)| a - b).collect();
            let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
            println!(
                "{name}: n={} | turn: std policy {:.3}, expert {:.3}; corr(policy, expert) {:.2}; \
                 sign agreement where the expert turns {:.2} (n={}) | goal swap: std of the turn \
                 change {:.3}, corr(own, other goal) {:.2} | forward: corr {:.2} | stop p: true \
                 goal {:.4}, goal = current frame {:.4} | near goal (n={}): std policy {:.3}, \
                 corr(policy, expert) {:.2}, sign agreement {:.2} (n={})",
                own.len(),
                std(&own),
                std(&exp),
                corr(&own, &exp),
                mean(&agree),
                agree.len(),
                std(&diff),
                corr(&own, &other),
                corr(&own_dx, &exp_dx),
                mean(&stop_own),
                mean(&stop_self),
                near.len(),
                std(&near),
                corr(&near, &near_exp),
                mean(&near_agree),
                near_agree.len(),
            );
        }
    }
}
