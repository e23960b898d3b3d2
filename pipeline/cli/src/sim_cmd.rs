//! `alldaynav sim ...` and `alldaynav bench render`.
#![allow(clippy::print_stdout)] // commands print their results

use std::path::PathBuf;
use std::time::Instant;

use alldaynav_sim::env::{Environment, EpisodeSpec, GroundTruth, MAX_STEPS};
use alldaynav_sim::expert::ExpertConfig;
use alldaynav_sim::{SimConfig, Simulator, generate, map, scenes};
use anyhow::{Context, Result, bail};
use clap::Subcommand;
use rand::SeedableRng;

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Render one camera frame to PNG.
    ///
    /// Example: alldaynav sim render --scene S1 --pose 2.0,3.5,90 --out frame.png
    Render {
        /// Scene name (S1..S5, large, dynamic, train:SEED) or path to a scene file.
        #[arg(long, default_value = "S1")]
        scene: String,
        /// x,y,heading in metres and degrees; the scene's first start pose when absent.
        #[arg(long, allow_hyphen_values = true)]
        pose: Option<String>,
        /// Render the goal image of this object (from its viewpoint) instead of --pose.
        #[arg(long, conflicts_with = "pose")]
        at_object: Option<String>,
        #[arg(long, default_value = "frame.png")]
        out: PathBuf,
        /// Also print what the frame shows (objects, pixel shares, room).
        #[arg(long)]
        meta: bool,
        #[arg(long, default_value_t = 128)]
        width: u32,
        #[arg(long, default_value_t = 96)]
        height: u32,
    },
    /// Top-down PNG of a scene, with an expert trajectory to an object if asked.
    ///
    /// Example: alldaynav sim map --scene large --goal-object sofa-1 --out map.png
    ///          alldaynav sim map --scene S2 --episode sim-expert-ep0001 --out ep1.png
    Map {
        #[arg(long, default_value = "S1")]
        scene: String,
        #[arg(long, default_value = "map.png")]
        out: PathBuf,
        /// Draw the expert's path from the first start pose to this object's viewpoint.
        #[arg(long, conflicts_with = "episode")]
        goal_object: Option<String>,
        /// Draw the trajectory of a recorded episode, read from the lake's observations.
        #[arg(long)]
        episode: Option<String>,
    },
    /// Check a scene file and report the first problem, naming the item.
    ///
    /// Example: alldaynav sim validate data_samples/scenes/S1.json
    Validate {
        /// Scene file (or built-in name).
        file: String,
    },
    /// Record expert episodes (every frame and episode) in the lake.
    ///
    /// Example: alldaynav sim episodes --scene S1 --episodes 5 --seed 1
    Episodes {
        #[arg(long, default_value = "S1")]
        scene: String,
        #[arg(long, default_value_t = 3)]
        episodes: u32,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Run id of the recorded run.
        #[arg(long, default_value = "sim-expert")]
        run: String,
    },
    /// Write generated scenes: the evaluation set, or training scenes from seeds.
    ///
    /// Example: alldaynav sim generate --eval --out data_samples/scenes
    Generate {
        #[arg(long)]
        out: PathBuf,
        /// Write the evaluation set (S1-S5, large, dynamic).
        #[arg(long)]
        eval: bool,
        /// Training scene seeds to write (train-SEED.json).
        #[arg(long, value_delimiter = ',')]
        seeds: Vec<u64>,
    },
}

fn parse_pose(s: &str) -> Result<[f32; 3]> {
    let v: Vec<f32> = s
        .split(',')
        .map(|p| p.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--pose `{s}` must be x,y,heading_degrees"))?;
    if v.len() != 3 {
        bail!("--pose `{s}` must be x,y,heading_degrees");
    }
    Ok([v[0], v[1], v[2].to_radians()])
}

pub async fn run(cmd: SimCommand, lake_uri: &str) -> Result<()> {
    match cmd {
        SimCommand::Episodes { scene, episodes, seed, run } => {
            let lake =
                alldaynav_lake::Lake::create(lake_uri, alldaynav_lake::LakeOptions::from_env())
                    .await?;
            let job = alldaynav_jobs::SimExpertEpisodesJob {
                config: alldaynav_jobs::SimExpertEpisodesConfig {
                    scene,
                    episodes,
                    seed,
                    run_id: run,
                    ..Default::default()
                },
            };
            let s = job.run(&lake).await?;
            println!(
                "recorded {} episodes, {} frames, {} transitions, {} successes, mean SPL {:.3} in {}",
                s.episodes,
                s.frames,
                s.transitions,
                s.successes,
                s.mean_spl,
                lake.uri()
            );
            Ok(())
        }
        SimCommand::Render { scene, pose, at_object, out, meta, width, height } => {
            let mut cfg = SimConfig::default();
            cfg.camera.width = width;
            cfg.camera.height = height;
            let sim = Simulator::new(scenes::load(&scene)?, cfg)?;
            let pose = match (pose, at_object) {
                (Some(p), _) => parse_pose(&p)?,
                (None, Some(id)) => object_goal(&sim, &scene, &id)?,
                (None, None) => first_start(&sim),
            };
            if !sim.grid().is_passable(pose[0], pose[1]) {
                bail!("pose ({}, {}) is not a free position in scene `{scene}`", pose[0], pose[1]);
            }
            let (frame, m) = sim.render_at(pose, meta);
            std::fs::write(&out, frame.to_png()?)
                .with_context(|| format!("cannot write `{}`", out.display()))?;
            println!("wrote {} ({}x{})", out.display(), frame.width, frame.height);
            if let Some(m) = m {
                println!("{}", serde_json::to_string_pretty(&m)?);
            }
            Ok(())
        }
        SimCommand::Map { scene, out, goal_object, episode } => {
            let mut sim = Simulator::new(scenes::load(&scene)?, SimConfig::default())?;
            let (trajectory, goal) = match (goal_object, episode) {
                (None, Some(ep)) => (recorded_trajectory(lake_uri, &ep).await?, None),
                (None, None) => (vec![], None),
                (Some(id), _) => {
                    let goal = object_goal(&sim, &scene, &id)?;
                    let start = first_start(&sim);
                    let traj = expert_rollout(&mut sim, start, goal)?;
                    (traj, Some(goal))
                }
            };
            let img = map::top_down(sim.scene(), sim.grid(), &trajectory, goal);
            img.save(&out).with_context(|| format!("cannot write `{}`", out.display()))?;
            println!("wrote {} ({})", out.display(), summary(&sim));
            Ok(())
        }
        SimCommand::Validate { file } => {
            let sim = Simulator::new(scenes::load(&file)?, SimConfig::default())?;
            let s = sim.scene();
            println!(
                "ok: `{}` has {} rooms, {} doors, {} windows, {} objects, {} starts, {} events; {:.1} m2",
                s.name,
                s.rooms.len(),
                s.doors.len(),
                s.windows.len(),
                s.objects.len(),
                s.starts.len(),
                s.file.events.len(),
                s.area()
            );
            Ok(())
        }
        SimCommand::Generate { out, eval, seeds } => {
            std::fs::create_dir_all(&out)?;
            let mut files = Vec::new();
            if eval {
                for name in generate::eval_scene_names() {
                    files.push(generate::eval_scene(name).context("eval scene")?);
                }
            }
            for s in seeds {
                files.push(generate::training_scene(s));
            }
            for f in files {
                let path = out.join(format!("{}.json", f.name));
                std::fs::write(&path, f.to_json() + "\n")?;
                let sim = Simulator::new(f, SimConfig::default())?;
                println!("wrote {} ({})", path.display(), summary(&sim));
            }
            Ok(())
        }
    }
}

/// The goal viewpoint (x, y, yaw) of object `id`.
fn object_goal(sim: &Simulator, scene: &str, id: &str) -> Result<[f32; 3]> {
    let k = sim
        .scene()
        .objects
        .iter()
        .position(|o| o.id == id)
        .with_context(|| format!("scene `{scene}` has no object `{id}`"))?;
    let vp = sim.viewpoint(k).context("object has no viewpoint")?;
    Ok([vp.x, vp.y, vp.yaw])
}

/// The scene's first fixed start pose, heading in radians.
fn first_start(sim: &Simulator) -> [f32; 3] {
    let s = sim.scene().starts.first().copied().unwrap_or([1.0, 1.0, 0.0]);
    [s[0], s[1], s[2].to_radians()]
}

/// "80 m2, 6 rooms, 21 objects"
fn summary(sim: &Simulator) -> String {
    let s = sim.scene();
    format!("{:.0} m2, {} rooms, {} objects", s.area(), s.rooms.len(), s.objects.len())
}

/// Poses of a recorded episode, in step order, from the lake's observations.
async fn recorded_trajectory(lake_uri: &str, episode: &str) -> Result<Vec<[f32; 3]>> {
    let lake =
        alldaynav_lake::Lake::open(lake_uri, alldaynav_lake::LakeOptions::from_env()).await?;
    let filter = format!("episode_id = {}", alldaynav_lake::sql_string(episode));
    let scan = alldaynav_lake::Scan::default()
        .filter(filter)
        .columns(&["step", "pose_x", "pose_y", "pose_yaw"]);
    let mut rows: Vec<(i64, [f32; 3])> = Vec::new();
    for b in lake.scan("observations", None, &scan).await? {
        use arrow::array::{Array, AsArray};
        use arrow::datatypes::{Float32Type, Int64Type};
        let step = b.column(0).as_primitive::<Int64Type>();
        let (x, y, yaw) = (
            b.column(1).as_primitive::<Float32Type>(),
            b.column(2).as_primitive::<Float32Type>(),
            b.column(3).as_primitive::<Float32Type>(),
        );
        for i in 0..b.num_rows() {
            if x.is_valid(i) && y.is_valid(i) {
                rows.push((
                    step.value(i),
                    [x.value(i), y.value(i), if yaw.is_valid(i) { yaw.value(i) } else { 0.0 }],
                ));
            }
        }
    }
    if rows.is_empty() {
        bail!("episode `{episode}` has no observations with poses in lake `{lake_uri}`");
    }
    rows.sort_by_key(|r| r.0);
    Ok(rows.into_iter().map(|r| r.1).collect())
}

/// Runs the expert from `start` to `goal` and returns the poses visited.
pub fn expert_rollout(
    sim: &mut Simulator,
    start: [f32; 3],
    goal: [f32; 3],
) -> Result<Vec<[f32; 3]>> {
    sim.reset(&EpisodeSpec { start, goal: Some(goal), episode_index: 0, max_steps: MAX_STEPS })?;
    let mut traj = vec![sim.true_pose()];
    let cfg = ExpertConfig::default();
    loop {
        let action = sim.expert_action(&cfg).context("goal unreachable from the current pose")?;
        let out = sim.step(&action)?;
        traj.push(sim.true_pose());
        if out.done {
            break;
        }
    }
    Ok(traj)
}

/// `alldaynav bench render`: frames per second on one core.
pub fn bench_render(scene: &str, frames: u32, width: u32, height: u32) -> Result<()> {
    let mut cfg = SimConfig::default();
    cfg.camera.width = width;
    cfg.camera.height = height;
    let sim = Simulator::new(scenes::load(scene)?, cfg)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let poses: Vec<[f32; 3]> = (0..256).map(|_| sim.random_pose(&mut rng)).collect();
    for p in poses.iter().take(32) {
        std::hint::black_box(sim.render_at(*p, false));
    }
    let t0 = Instant::now();
    let mut checksum = 0u64;
    for i in 0..frames {
        let (f, _) = sim.render_at(poses[i as usize % poses.len()], false);
        checksum = checksum.wrapping_add(f.rgb[f.rgb.len() / 2] as u64);
    }
    let dt = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    for i in 0..frames / 4 {
        std::hint::black_box(sim.render_at(poses[i as usize % poses.len()], true));
    }
    let dt_meta = t1.elapsed().as_secs_f64();
    println!("scene {scene}, {width}x{height}, {frames} frames on one thread");
    println!(
        "render:           {:8.0} frames/s  ({:.1} us/frame)",
        frames as f64 / dt,
        dt * 1e6 / frames as f64
    );
    println!("render + metadata {:8.0} frames/s", (frames / 4) as f64 / dt_meta);
    println!("(checksum {checksum})");
    Ok(())
}
