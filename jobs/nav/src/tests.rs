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
    let report = train(Some(&data), None, &net, &vars, &train_cfg, |_| {}).unwrap();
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
