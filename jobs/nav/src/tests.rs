//! The navigation room's tests: the dataset file, training on a seeded dataset, and episode
//! generation with the shipped encoder on a generated scene.

use crate::dataset::NavDataset;
use crate::generate::{NavDataConfig, generate, push_episode};
use crate::train::{NavTrainConfig, train};
use alldaynav_models::nav::{NavEncoder, NavNet, NavNetConfig};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};

fn small_net(cfg: &NavNetConfig) -> (NavNet, VarMap) {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    (NavNet::new(cfg, vb).unwrap(), vars)
}

fn small_cfg() -> NavNetConfig {
    NavNetConfig { history_window: 8, trunk_hidden: 64, trunk_blocks: 1, ..Default::default() }
}

#[test]
fn a_dataset_file_round_trips() {
    let data = NavDataset::synthetic(48, 64, 3, 5, 1);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.bin");
    data.save(&path).unwrap();
    let back = NavDataset::load(&path).unwrap();
    assert_eq!(back.frames, data.frames);
    assert_eq!(back.pooled, data.pooled);
    assert_eq!(back.episodes, data.episodes);
}

#[test]
fn a_damaged_dataset_file_is_a_clear_error() {
    let data = NavDataset::synthetic(48, 64, 1, 3, 2);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.bin");
    data.save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 10]).unwrap();
    let err = NavDataset::load(&path).unwrap_err().to_string();
    assert!(err.contains("d.bin") && err.contains("frames"), "{err}");
    std::fs::write(&path, b"not a dataset").unwrap();
    let err = NavDataset::load(&path).unwrap_err().to_string();
    assert!(err.contains("no header line"), "{err}");
}

/// The trainer learns: on a fixed small dataset its loss falls well below where it starts
/// (memorising random labels exercises every head and the optimiser).
#[test]
fn training_lowers_the_loss_on_a_small_dataset() {
    let data = NavDataset::synthetic(48, 64, 4, 12, 3);
    let cfg = small_cfg();
    let (net, vars) = small_net(&cfg);
    let train_cfg = NavTrainConfig {
        steps: 150,
        segments: 4,
        segment_len: 4,
        pair_samples: 0,
        warmup_steps: 10,
        log_every: 50,
        ..Default::default()
    };
    let data = crate::train::TrainData { episodes: Some(&data), ..Default::default() };
    let report = train(data, &net, &vars, &train_cfg, |_| {}).unwrap();
    assert_eq!(report.steps, 150);
    let first = report.curve.first().unwrap().loss;
    let last = report.curve.last().unwrap().loss;
    assert!(last < 0.7 * first, "loss {first} -> {last}");
}

/// Two expert episodes on a generated scene with the shipped encoder: labelled steps whose
/// features decode to the dataset's shape, the same for the same seed.
#[test]
fn generated_episodes_are_labelled_and_deterministic() {
    let encoder = NavEncoder::load(&NavEncoder::default_dir(), &Device::Cpu).unwrap();
    let cfg = NavDataConfig {
        first_scene_seed: 5000,
        scenes: 1,
        episodes_per_scene: 2,
        max_steps: 40,
        near_share: 1.0,
        workers: 1,
        ..Default::default()
    };
    let run = || {
        let mut data = NavDataset::new(encoder.cells(), encoder.cell_dim());
        let summary = generate(&cfg, &encoder, None, |e| {
            assert_eq!(e.frames.len(), e.steps.len());
            push_episode(&mut data, &e);
            Ok(())
        })
        .unwrap();
        (summary, data)
    };
    let (summary, data) = run();
    assert_eq!(summary.episodes, 2);
    assert_eq!(data.episodes.len(), 2);
    assert!(data.steps() > 0 && data.steps() <= 80);
    assert_eq!(data.frames.len(), data.frame_count() * encoder.cells() * encoder.cell_dim());
    // Every state's geodesic label is a distance; the last step of a successful episode is
    // the expert's stop.
    for e in &data.episodes {
        assert!(e.steps.iter().all(|s| s.geodesic_m.is_finite() && s.geodesic_m >= 0.0));
    }
    let (_, again) = run();
    assert_eq!(again.frames, data.frames);
    assert_eq!(again.episodes, data.episodes);
}

/// `features` over a lake's frames: one row per frame with the encoder's hash, nothing
/// computed twice, the stored features equal to the encoder's (up to quantisation), and a
/// frame without them a clear error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn features_are_computed_once_per_frame_and_read_by_encoder() {
    use crate::features::{FeatureJobConfig, compute_features, read_features};
    use alldaynav_lake::{AsOf, Lake, LakeOptions, WriteContext};
    use alldaynav_schemas::{Embedding, ObservationRow, TimestampMicros};
    use alldaynav_sim::{SimConfig, Simulator};

    let dir = tempfile::tempdir().unwrap();
    let uri = dir.path().join("lake").display().to_string();
    let lake = Lake::create(&uri, LakeOptions::default()).await.unwrap();
    let sim = Simulator::new(alldaynav_sim::generate::training_scene(5000), SimConfig::default())
        .unwrap();
    let mut frames = Vec::new();
    let rows: Vec<ObservationRow> = (0..5)
        .map(|i| {
            let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(i);
            let pose = sim.random_pose(&mut rng);
            let frame = sim.render_at(pose, false).0.to_image();
            let mut jpeg = std::io::Cursor::new(Vec::new());
            frame.write_to(&mut jpeg, image::ImageFormat::Jpeg).unwrap();
            frames.push(image::load_from_memory(jpeg.get_ref()).unwrap().to_rgb8());
            ObservationRow {
                obs_id: format!("r-s{i:03}"),
                run_id: "r".into(),
                episode_id: None,
                step: i as i64,
                t: TimestampMicros(i as i64),
                pose_x: None,
                pose_y: None,
                pose_yaw: None,
                pose_source: "none".into(),
                image: jpeg.into_inner(),
                image_format: "jpeg".into(),
                width: frame.width() as i32,
                height: frame.height() as i32,
                embedding: None::<Embedding>,
                collision: false,
            }
        })
        .collect();
    lake.append(&rows, &WriteContext::new("test", "test")).await.unwrap();
    let encoder = NavEncoder::load(&NavEncoder::default_dir(), &Device::Cpu).unwrap();
    let cfg = FeatureJobConfig { batch: 2, ..Default::default() };
    let first = compute_features(&lake, &encoder, &AsOf::Latest, &cfg).await.unwrap();
    assert_eq!((first.frames, first.computed, first.already_computed), (5, 5, 0));
    let again = compute_features(&lake, &encoder, &AsOf::Latest, &cfg).await.unwrap();
    assert_eq!((again.computed, again.already_computed), (0, 5));
    assert_eq!(lake.count_rows("features", None).await.unwrap(), 5);
    // Stored features are the encoder's own, within a quantisation step.
    let ids: Vec<String> = rows.iter().map(|r| r.obs_id.clone()).collect();
    let stored = read_features(&lake, &encoder, &ids).await.unwrap();
    let direct = encoder.encode(&frames.iter().collect::<Vec<_>>()).unwrap();
    for (s, d) in stored.iter().zip(&direct) {
        for (a, b) in s.iter().zip(&d.cells) {
            assert!((a - b.clamp(-4.0, 4.0)).abs() <= 4.0 / 127.0, "{a} vs {b}");
        }
    }
    let err = read_features(&lake, &encoder, &["nope".to_string()]).await.unwrap_err().to_string();
    assert!(
        err.contains("frame nope of table observations") && err.contains("alldaynav features"),
        "{err}"
    );
}

/// The shipped checkpoint loads with the shipped encoder and drives a few steps.
#[test]
fn the_shipped_policy_loads_and_drives() {
    use alldaynav_models::nav::NavPolicy;
    use alldaynav_sim::{Environment, EpisodeSpec, SimConfig, Simulator};
    let policy = NavPolicy::load_default_encoder(&NavPolicy::default_dir(), &Device::Cpu).unwrap();
    let mut sim =
        Simulator::new(alldaynav_sim::generate::training_scene(5000), SimConfig::default())
            .unwrap();
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
    let start = sim.random_pose(&mut rng);
    let goal = sim.random_pose(&mut rng);
    let goal_image = sim.render_at(goal, false).0.to_image();
    let spec = EpisodeSpec { start, goal: None, episode_index: 0, max_steps: 10 };
    let mut obs = sim.reset(&spec).unwrap();
    let mut session = policy.session(&goal_image).unwrap();
    for _ in 0..10 {
        let d = session.decide(&obs.frame.to_image()).unwrap();
        assert!((0.0..=1.0).contains(&d.stop_probability));
        if d.action.stop {
            break;
        }
        let out = sim.step(&d.action).unwrap();
        session.advance(&d.action, out.collision);
        obs = out.observation;
        if out.done {
            break;
        }
    }
}

/// A transition of a test episode: `w` the first waypoint executed (normalised).
fn transition(step: i64, w: [f32; 3], stop: bool) -> alldaynav_schemas::TransitionRow {
    let mut action = [0.0; 24];
    action[..3].copy_from_slice(&w);
    alldaynav_schemas::TransitionRow {
        transition_id: format!("r/e0/t{step}"),
        run_id: "r".into(),
        episode_id: "r-e0".into(),
        step,
        obs_id: format!("r-e0-s{step:03}"),
        next_obs_id: format!("r-e0-s{:03}", step + 1),
        goal_id: "g".into(),
        action: alldaynav_schemas::Waypoints(action),
        stop,
        reward: -0.01,
        reward_success: 0.0,
        reward_progress: 0.0,
        reward_step: -0.01,
        reward_collision: 0.0,
        similarity: 0.0,
        done: false,
        success: false,
        collision: false,
        policy_version: 0,
    }
}

/// The hindsight rule on a walk of 6 steps straight ahead then 4 turns of 30 degrees: goals
/// at every 4th step and the last frame, each over the states up to `max_horizon` before it;
/// the goal's pose from dead reckoning, the stop target by the success region, the success
/// bonus on the goal's own step only.
#[test]
fn hindsight_relabels_each_goal_over_the_steps_that_reached_it() {
    use crate::hindsight::{RelabelConfig, relabel_episode};
    let steps: Vec<_> = (0..10)
        .map(|i| transition(i, if i < 6 { [1.0, 0.0, 0.0] } else { [0.0, 0.0, 1.0] }, false))
        .collect();
    let cfg = RelabelConfig { max_horizon: 5, ..Default::default() };
    let rows = relabel_episode(&steps, &cfg);
    // Goals 4, 8 and 10 (the last frame); states 0..=4, 3..=8 and 5..=9.
    let goals: Vec<(i64, usize)> = [4, 8, 10]
        .iter()
        .map(|g| (*g, rows.iter().filter(|r| r.goal_step == *g).count()))
        .collect();
    assert_eq!(goals, vec![(4, 5), (8, 6), (10, 5)]);
    assert!(rows.iter().all(|r| r.horizon == r.goal_step - r.step && r.horizon <= 5));
    let at = |g: i64, t: i64| rows.iter().find(|r| r.goal_step == g && r.step == t).unwrap();
    // Four steps of 0.25 m straight ahead.
    let r = at(4, 0);
    assert!((r.goal_x - 1.0).abs() < 1e-5 && r.goal_y.abs() < 1e-5 && r.goal_yaw.abs() < 1e-5);
    assert!(r.reached && r.reward == -0.01, "1 m ahead, facing the same way: inside");
    assert!(!at(8, 3).reached, "0.75 m away but turned 60 degrees");
    let own = at(8, 8);
    assert!(own.reached && own.horizon == 0 && (own.reward - 9.99).abs() < 1e-5);
    assert_eq!(own.goal_obs_id, "r-e0-s008");
    assert_eq!(at(10, 9).goal_obs_id, "r-e0-s010", "the last frame is the last next_obs_id");
    // From step 6 (after the straight part), goal 10 lies 4 turns = 120 degrees to the left.
    assert!((at(10, 6).goal_yaw - 4.0 * std::f32::consts::PI / 6.0).abs() < 1e-4);
    assert!(!at(10, 6).reached);
    assert_eq!(relabel_episode(&steps, &cfg), rows, "the rule is a pure function");
}

/// `relabel` over a lake: samples once per episode and rule, and back as training episodes
/// with their frames' features; a run without samples is a clear error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn relabelled_walks_become_training_episodes() {
    use crate::features::{FeatureJobConfig, compute_features};
    use crate::hindsight::{HindsightDataConfig, RelabelConfig, hindsight_dataset, relabel};
    use alldaynav_lake::{AsOf, Lake, LakeOptions, WriteContext};
    use alldaynav_schemas::{ObservationRow, TimestampMicros};
    use alldaynav_sim::{SimConfig, Simulator};

    let dir = tempfile::tempdir().unwrap();
    let uri = dir.path().join("lake").display().to_string();
    let lake = Lake::create(&uri, LakeOptions::default()).await.unwrap();
    let sim = Simulator::new(alldaynav_sim::generate::training_scene(5000), SimConfig::default())
        .unwrap();
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(4);
    let steps: Vec<_> = (0..9).map(|i| transition(i, [0.0, 0.0, 1.0], i == 8)).collect();
    let frames: Vec<ObservationRow> = (0..10)
        .map(|i| {
            let frame = sim.render_at(sim.random_pose(&mut rng), false).0.to_image();
            let mut jpeg = std::io::Cursor::new(Vec::new());
            frame.write_to(&mut jpeg, image::ImageFormat::Jpeg).unwrap();
            ObservationRow {
                obs_id: format!("r-e0-s{i:03}"),
                run_id: "r".into(),
                episode_id: Some("r-e0".into()),
                step: i,
                t: TimestampMicros(i),
                pose_x: None,
                pose_y: None,
                pose_yaw: None,
                pose_source: "none".into(),
                image: jpeg.into_inner(),
                image_format: "jpeg".into(),
                width: frame.width() as i32,
                height: frame.height() as i32,
                embedding: None,
                collision: false,
            }
        })
        .collect();
    let ctx = WriteContext::new("test", "test");
    lake.append(&frames, &ctx).await.unwrap();
    lake.append(&steps, &ctx).await.unwrap();
    let encoder = NavEncoder::load(&NavEncoder::default_dir(), &Device::Cpu).unwrap();
    let data_cfg = HindsightDataConfig { run_id: Some("r".into()), ..Default::default() };
    let err = hindsight_dataset(&lake, &encoder, &data_cfg).await.unwrap_err().to_string();
    assert!(err.contains("alldaynav relabel --run r"), "{err}");

    let cfg = RelabelConfig { run_id: Some("r".into()), ..Default::default() };
    let first = relabel(&lake, &cfg).await.unwrap();
    // Goals 4, 8 and 9 (the last frame) over states 0..=4, 0..=8 and 0..=8.
    assert_eq!((first.episodes, first.samples, first.already_relabelled), (1, 23, 0));
    let again = relabel(&lake, &cfg).await.unwrap();
    assert_eq!((again.samples, again.already_relabelled), (0, 1));
    assert_eq!(lake.count_rows("hindsight", None).await.unwrap(), 23);

    let err = hindsight_dataset(&lake, &encoder, &data_cfg).await.unwrap_err().to_string();
    assert!(err.contains("no features") && err.contains("alldaynav features"), "{err}");
    let feature_cfg = FeatureJobConfig { run_id: Some("r".into()), ..Default::default() };
    compute_features(&lake, &encoder, &AsOf::Latest, &feature_cfg).await.unwrap();
    let data = hindsight_dataset(&lake, &encoder, &data_cfg).await.unwrap();
    assert_eq!((data.frame_count(), data.episodes.len(), data.steps()), (10, 3, 23));
    let e = data.episodes.iter().find(|e| e.goal_frame == 4).unwrap();
    assert_eq!((e.first_frame, e.steps.len()), (0, 5));
    // Turning in place: every state of a goal lies at its position, inside by distance;
    // the goal's own step and the walk's stop carry no motion label.
    assert!(e.steps.iter().all(|s| s.geodesic_m < 1e-4 && s.found));
    assert!(e.steps[4].label_stop && e.steps[4].at_goal && !e.steps[0].label_stop);
    let last = data.episodes.iter().find(|e| e.goal_frame == 9).unwrap();
    assert!(last.steps[8].label_stop, "the walk's own stop");

    // Hindsight alone trains (its masked heads included).
    let (net, vars) = small_net(&NavNetConfig {
        cells: encoder.cells(),
        cell_dim: encoder.cell_dim(),
        ..small_cfg()
    });
    let train_cfg = NavTrainConfig {
        steps: 3,
        segments: 0,
        pair_samples: 0,
        hindsight_segments: 2,
        hindsight_segment_len: 4,
        warmup_steps: 1,
        log_every: 3,
        ..Default::default()
    };
    let data = crate::train::TrainData { hindsight: Some(&data), ..Default::default() };
    let report = train(data, &net, &vars, &train_cfg, |_| {}).unwrap();
    assert!(report.curve.iter().all(|r| r.loss.is_finite() && r.visible_bce == 0.0));
}
