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
