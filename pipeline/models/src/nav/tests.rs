//! Unit tests of the feature policy's parts: the action vocabulary, the feature codec, the
//! pose arithmetic, the occupancy map and the net's shapes.

use super::features::{QUANT_RANGE, dequantise, quantise, symmetric_eigen};
use super::mapping::{Known, MapConfig, OccupancyMap};
use super::net::{NavNet, NavNetConfig, zero_inputs};
use super::session::{dead_reckon, relative_pose};
use super::vocab::ActionVocab;
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};

#[test]
fn every_primitive_is_its_own_nearest() {
    let vocab = ActionVocab::default();
    let p = vocab.primitives();
    assert_eq!(p.len(), vocab.len());
    assert_eq!(p.len(), 74);
    for (i, w) in p.iter().enumerate() {
        assert_eq!(vocab.nearest(&p, *w), i, "primitive {i} {w:?}");
    }
    // Turns in place come first and do not translate.
    assert!(p[..vocab.turns_in_place.len()].iter().all(|w| w[0] == 0.0 && w[1] == 0.0));
}

#[test]
fn quantised_features_round_trip_within_a_step() {
    let v: Vec<f32> = (0..200).map(|i| (i as f32 - 100.0) / 20.0).collect();
    let back = dequantise(&quantise(&v));
    let step = QUANT_RANGE / 127.0;
    for (a, b) in v.iter().zip(&back) {
        let clamped = a.clamp(-QUANT_RANGE, QUANT_RANGE);
        assert!((clamped - b).abs() <= step * 0.5 + 1e-6, "{a} -> {b}");
    }
}

#[test]
fn eigen_decomposition_of_a_known_matrix() {
    // [[2, 1], [1, 2]]: eigenvalues 3 and 1.
    let (values, vectors) = symmetric_eigen(&[2.0, 1.0, 1.0, 2.0], 2);
    let mut sorted = values.clone();
    sorted.sort_by(f64::total_cmp);
    assert!((sorted[0] - 1.0).abs() < 1e-9 && (sorted[1] - 3.0).abs() < 1e-9, "{values:?}");
    assert_eq!(vectors.len(), 4);
}

#[test]
fn dead_reckoning_and_relative_pose_agree() {
    let start = [1.0, 2.0, std::f32::consts::FRAC_PI_2];
    // One step of 0.25 m straight on (waypoints are normalised: 1 = 0.25 m).
    let moved = dead_reckon(start, [1.0, 0.0, 0.0], false);
    assert!((moved[0] - 1.0).abs() < 1e-5 && (moved[1] - 2.25).abs() < 1e-5, "{moved:?}");
    // A collision leaves the position where it was.
    let blocked = dead_reckon(start, [1.0, 0.0, 0.0], true);
    assert!((blocked[0] - 1.0).abs() < 1e-5 && (blocked[1] - 2.0).abs() < 1e-5, "{blocked:?}");
    // The start, seen from the moved pose, is 0.25 m behind.
    let rel = relative_pose(moved, start);
    assert!((rel[0] + 0.25).abs() < 1e-5 && rel[1].abs() < 1e-5 && rel[2].abs() < 1e-5);
    assert_eq!(relative_pose(start, start), [0.0, 0.0, 0.0]);
}

#[test]
fn a_scan_maps_free_space_and_the_wall_and_plans_around_it() {
    let mut map = OccupancyMap::new(MapConfig::default());
    // A wall 2 m ahead of the start, seen by 31 rays over 60 degrees, read three times.
    let angles: Vec<f32> = (0..31).map(|i| (i as f32 - 15.0).to_radians() * 2.0).collect();
    let ranges: Vec<f32> = angles.iter().map(|a| 2.0 / a.cos()).collect();
    for _ in 0..3 {
        map.integrate_scan([0.0, 0.0, 0.0], &angles, &ranges);
    }
    let free = map.cell_of(1.0, 0.0).unwrap();
    let wall = map.cell_of(2.0, 0.0).unwrap();
    let behind = map.cell_of(3.0, 0.0).unwrap();
    assert_eq!(map.known(free), Known::Free);
    assert_eq!(map.known(wall), Known::Occupied);
    assert_eq!(map.known(behind), Known::Unknown);
    // Through known space only, the wall is in the way; through unknown space the path
    // goes round it and never crosses an occupied cell.
    let (_, known_only) = map.distances_from([0.0, 0.0], false).unwrap();
    assert!(!known_only[behind].is_finite());
    let (_, dist) = map.distances_from([0.0, 0.0], true).unwrap();
    let path = map.path_to(&dist, behind).expect("a path round the wall");
    assert!(path.len() > 30, "longer than the straight 3 m: {} cells", path.len());
    for p in &path {
        let c = map.cell_of(p[0], p[1]).unwrap();
        assert_ne!(map.known(c), Known::Occupied, "{p:?}");
    }
}

#[test]
fn a_bump_stays_an_obstacle() {
    let mut map = OccupancyMap::new(MapConfig::default());
    map.mark_bump(0.5, 0.0);
    // Free readings through the bumped cell do not clear it.
    for _ in 0..10 {
        map.integrate_scan([0.0, 0.0, 0.0], &[0.0], &[3.0]);
    }
    let c = map.cell_of(0.5, 0.0).unwrap();
    assert_eq!(map.known(c), Known::Occupied);
    assert!(map.blocked(c));
}

#[test]
fn the_net_outputs_one_row_per_sample() {
    let cfg =
        NavNetConfig { history_window: 8, trunk_hidden: 32, trunk_blocks: 1, ..Default::default() };
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let net = NavNet::new(&cfg, vb).unwrap();
    let out = net.forward(&zero_inputs(&cfg, 3, 2, &Device::Cpu).unwrap()).unwrap();
    assert_eq!(out.action_logits.dims(), &[3, cfg.vocab.len()]);
    assert_eq!(out.stop_logit.dims(), &[3]);
    assert_eq!(out.distance.dims(), &[3]);
    assert_eq!(out.visible_logit.dims(), &[3]);
    assert_eq!(out.goal_pose.dims(), &[3, 4]);
    assert_eq!(out.goal_cell_logits.dims(), &[3, cfg.cells]);
}

/// The embedding similarity vetoes a confident stop head below its veto, lets a less sure
/// one stop above its trigger, and changes nothing where it is not configured.
#[test]
fn the_similarity_detector_vetoes_and_confirms_stops() {
    use crate::nav::controller::{Controller, ControllerConfig, Perception};
    let perceive = |stop_probability: f32, goal_similarity: Option<f32>| Perception {
        visible_probability: 0.0,
        goal_pose: [0.0; 3],
        distance_m: 0.5,
        stop_probability,
        ranges: vec![3.0; 8],
        goal_similarity,
    };
    let stops = |cfg: &ControllerConfig, p: &Perception| {
        Controller::new(cfg.clone(), 120.0, 128, 8).step([0.0; 3], None, p).stop
    };
    let plain = ControllerConfig::default();
    assert!(stops(&plain, &perceive(0.99, Some(0.1))));
    assert!(!stops(&plain, &perceive(0.6, Some(0.9))));
    let gated = ControllerConfig {
        similarity_veto_below: Some(0.3),
        similarity_stop_at: Some(0.8),
        stop_threshold_similar: 0.5,
        ..ControllerConfig::default()
    };
    assert!(!stops(&gated, &perceive(0.99, Some(0.1))), "vetoed below 0.3");
    assert!(stops(&gated, &perceive(0.99, Some(0.5))));
    assert!(stops(&gated, &perceive(0.6, Some(0.9))), "similar and fairly sure");
    assert!(!stops(&gated, &perceive(0.4, Some(0.9))), "similar but the head says no");
    // Without an embedding (features from the lake only), the stop head alone.
    assert!(stops(&gated, &perceive(0.99, None)));
}

/// At a goal belief the stop head keeps disagreeing with: the controller drops the belief and
/// searches again, and with `stop_after_give_ups` it stops there on that give-up instead of
/// walking until the step cap (an episode that never stops always fails).
#[test]
fn the_controller_stops_at_its_belief_after_the_configured_give_ups() {
    use crate::nav::controller::{Controller, ControllerConfig, Perception, Phase};
    // The goal view is where the robot stands, facing its way, seen in every frame; the stop
    // head is never sure.
    let p = Perception {
        visible_probability: 0.9,
        goal_pose: [0.0; 3],
        distance_m: 0.2,
        stop_probability: 0.1,
        ranges: vec![3.0; 8],
        goal_similarity: None,
    };
    let steps_to_stop = |give_ups: u32| {
        let cfg = ControllerConfig {
            stop_after_give_ups: give_ups,
            last_give_up_to_best_guess: false,
            ..ControllerConfig::default()
        };
        let mut c = Controller::new(cfg, 120.0, 128, 8);
        let stopped = (1..=200u32).find(|_| c.step([0.0; 3], None, &p).stop);
        if stopped.is_some() {
            assert_eq!(c.stop_reason(), Some(crate::nav::controller::StopReason::GaveUp));
        }
        stopped.map(|n| (n, c.phase()))
    };
    assert_eq!(steps_to_stop(0), None, "never: the old behaviour");
    let (one, phase) = steps_to_stop(1).expect("stops on the first give-up");
    assert_eq!(phase, Phase::Stop);
    let (two, _) = steps_to_stop(2).expect("stops on the second give-up");
    let g = ControllerConfig::default().give_up_steps;
    assert_eq!(one, g + 1);
    assert!(two > one + g, "{two} steps for two give-ups, {one} for one");
    assert_eq!(ControllerConfig::default().stop_after_give_ups, 2);
}

/// With a best guess configured, an episode that has not stopped by then walks back to the
/// pose where the goal looked most like the goal image and stops there; without one, the
/// same episode searches until the step cap.
#[test]
fn the_best_guess_walks_back_to_the_most_similar_pose_and_stops() {
    use crate::nav::controller::{BestGuessScore, Controller, ControllerConfig, Perception};
    use crate::nav::session::dead_reckon;
    let peak_step = 60u32;
    let walk = |cfg: ControllerConfig| {
        let mut c = Controller::new(cfg, 120.0, 128, 8);
        let (mut pose, mut peak) = ([0.0f32; 3], None);
        for step in 1..=300u32 {
            let p = Perception {
                visible_probability: 0.0,
                goal_pose: [0.0; 3],
                distance_m: 3.0,
                stop_probability: 0.1,
                // Nothing in range: open floor, frontiers at the edge of what is trusted.
                ranges: vec![10.0; 8],
                goal_similarity: Some(if step == peak_step { 0.9 } else { 0.2 }),
            };
            if step == peak_step {
                peak = Some(pose);
            }
            let a = c.step(pose, None, &p);
            if a.stop {
                assert_eq!(c.stop_reason(), Some(crate::nav::controller::StopReason::BestGuess));
                return Some((step, pose, peak.unwrap()));
            }
            pose = dead_reckon(pose, a.waypoints[0], false);
        }
        None
    };
    let without = ControllerConfig { best_guess_after_steps: None, ..ControllerConfig::default() };
    assert_eq!(walk(without), None, "no best guess: never stops");
    let after = 100;
    let cfg = ControllerConfig {
        best_guess_after_steps: Some(after),
        best_guess_score: BestGuessScore::Similarity,
        ..ControllerConfig::default()
    };
    let (step, at, peak) = walk(cfg.clone()).expect("stops on its best guess");
    assert!(step > after, "stopped at step {step}, before the best guess");
    let dist = (at[0] - peak[0]).hypot(at[1] - peak[1]);
    assert!(peak[0].hypot(peak[1]) > 0.3, "the peak pose {peak:?} is away from the start");
    assert!(dist <= cfg.arrive_m, "stopped {dist} m from the most similar pose");
    let yaw = alldaynav_sim::sim::wrap(at[2] - peak[2]).abs();
    assert!(yaw <= cfg.aligned_deg.to_radians(), "stopped {yaw} rad off its heading");
}

/// With `last_give_up_to_best_guess`, the give-up that ends the episode stops at the best
/// guess (the pose whose frame looked most like the goal image), not where it gave up.
#[test]
fn the_last_give_up_stops_at_the_best_guess() {
    use crate::nav::controller::{Controller, ControllerConfig, Perception, StopReason};
    let p = |similarity: f32| Perception {
        visible_probability: 0.9,
        goal_pose: [0.0; 3],
        distance_m: 0.2,
        stop_probability: 0.1,
        ranges: vec![3.0; 8],
        goal_similarity: Some(similarity),
    };
    for (to_best_guess, reason) in [(true, StopReason::BestGuess), (false, StopReason::GaveUp)] {
        let cfg =
            ControllerConfig { last_give_up_to_best_guess: to_best_guess, ..Default::default() };
        let mut c = Controller::new(cfg, 120.0, 128, 8);
        let stopped =
            (1..=200u32).find(|n| c.step([0.0; 3], None, &p(if *n == 1 { 0.9 } else { 0.2 })).stop);
        assert!(stopped.is_some(), "stops on the second give-up");
        assert_eq!(c.stop_reason(), Some(reason));
    }
}

/// A goal seen only at an in-view probability below `visible_threshold` still gives a belief
/// once the look-around ends, from the surest such frame, when a fallback is configured.
#[test]
fn the_surest_sighting_becomes_the_belief_after_the_look_around() {
    use crate::nav::controller::{Controller, ControllerConfig, Perception};
    let run = |fallback: Option<f32>| {
        let cfg = ControllerConfig { fallback_visible_threshold: fallback, ..Default::default() };
        let scan = cfg.scan_steps;
        let mut c = Controller::new(cfg, 120.0, 128, 8);
        let mut yaw = 0.0f32;
        for step in 0..=scan {
            // Seen once, fairly surely, 2 m ahead at the third step of the turn.
            let seen = step == 2;
            let p = Perception {
                visible_probability: if seen { 0.45 } else { 0.05 },
                goal_pose: if seen { [2.0, 0.0, 0.0] } else { [0.5, 0.5, 0.0] },
                distance_m: 2.0,
                stop_probability: 0.0,
                ranges: vec![5.0; 8],
                goal_similarity: None,
            };
            let a = c.step([0.0, 0.0, yaw], None, &p);
            yaw = alldaynav_sim::sim::wrap(
                yaw + a.waypoints[0][2] * alldaynav_sim::env::MAX_TURN_RAD,
            );
            if seen {
                // Where that frame put the goal, in the odometry frame.
                assert!(c.goal_belief().is_none(), "below visible_threshold: no belief yet");
            }
        }
        c.goal_belief()
    };
    assert_eq!(run(None), None, "without the fallback: still no belief");
    let b = run(Some(0.3)).expect("a belief from the surest sighting");
    let yaw_then = 2.0 * alldaynav_sim::env::MAX_TURN_RAD;
    let (x, y) = (2.0 * yaw_then.cos(), 2.0 * yaw_then.sin());
    assert!((b[0] - x).hypot(b[1] - y) < 1e-3, "belief {b:?}, sighting at ({x}, {y})");
}
