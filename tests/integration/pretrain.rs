//! The policy's pretraining data: generated scenes only, expert labels on every step, goal
//! images as observations, a tagged snapshot; the same seed gives the same lake content.

use alldaynav_lake::{Lake, LakeOptions, Scan};
use alldaynav_schemas::{EpisodeRow, ObservationRow, RunRow, TransitionRow};

fn text(o: &std::process::Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

#[test]
fn pretraining_data_is_labelled_referential_and_deterministic() {
    let tmp = tempfile::tempdir().unwrap();
    let mut contents = Vec::new();
    for name in ["a", "b"] {
        let lake = tmp.path().join(name);
        let lake = lake.to_str().unwrap();
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_alldaynav"))
            .args([
                "--lake",
                lake,
                "pretrain-data",
                "--scenes",
                "2",
                "--episodes",
                "12",
                "--seed",
                "5",
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o));
        assert!(text(&o).contains("lake tagged `pretrain`"), "{}", text(&o));
        let rt = tokio::runtime::Runtime::new().unwrap();
        contents.push(rt.block_on(async {
            let l = Lake::open(lake, LakeOptions::default()).await.unwrap();
            let s = Scan::default();
            let runs: Vec<RunRow> = l.read(None, &s).await.unwrap();
            let mut obs: Vec<ObservationRow> = l.read(None, &s).await.unwrap();
            obs.sort_by(|a, b| a.obs_id.cmp(&b.obs_id));
            let mut tr: Vec<TransitionRow> = l.read(None, &s).await.unwrap();
            tr.sort_by(|a, b| a.transition_id.cmp(&b.transition_id));
            let mut eps: Vec<EpisodeRow> = l.read(None, &s).await.unwrap();
            eps.sort_by(|a, b| a.episode_id.cmp(&b.episode_id));
            assert!(l.tags().await.unwrap().iter().any(|t| t.name == "pretrain"));
            (runs, obs, tr, eps)
        }));
    }
    assert!(contents[0] == contents[1], "same seed, same pretraining data");
    let (runs, obs, tr, eps) = &contents[0];
    assert_eq!(runs.len(), 2);
    let eval: Vec<String> =
        alldaynav_sim::generate::eval_scene_names().iter().map(|s| s.to_string()).collect();
    for r in runs {
        assert_eq!(r.kind, "pretrain");
        let scene = r.scene.clone().unwrap();
        assert!(scene.starts_with("train-") && !eval.contains(&scene), "{scene}");
    }
    assert_eq!(eps.len(), 24);
    let experts = eps.iter().filter(|e| e.goal_source == "expert").count();
    assert!((12..24).contains(&experts), "{experts} expert episodes of 24 (80% asked)");
    assert!(
        eps.iter().filter(|e| e.goal_source == "expert").all(|e| e.success),
        "the expert reaches its goals"
    );
    let ids: std::collections::BTreeSet<&str> = obs.iter().map(|o| o.obs_id.as_str()).collect();
    for t in tr {
        assert!(ids.contains(t.obs_id.as_str()) && ids.contains(t.next_obs_id.as_str()), "{t:?}");
        let goal = obs.iter().find(|o| o.obs_id == t.goal_id).expect("goal image stored");
        assert_eq!(goal.step, -1);
        assert!(t.action.0.iter().all(|v| v.abs() <= 1.0 + 1e-6));
        assert_eq!(t.policy_version, -1);
    }
    // Each expert episode ends with the expert's stop; random walks switch goals.
    for e in eps.iter().filter(|e| e.goal_source == "expert") {
        let last =
            tr.iter().filter(|t| t.episode_id == e.episode_id).max_by_key(|t| t.step).unwrap();
        assert!(last.stop && last.done && last.success, "{last:?}");
    }
    for e in eps.iter().filter(|e| e.goal_source == "random_walk" && e.length > 25) {
        let goals: std::collections::BTreeSet<&str> = tr
            .iter()
            .filter(|t| t.episode_id == e.episode_id)
            .map(|t| t.goal_id.as_str())
            .collect();
        assert!(goals.len() >= 2, "{}: one goal in a {}-step walk", e.episode_id, e.length);
    }
}

/// Policy rollouts (DAgger's data step): the shipped policy drives from near starts, and
/// every state it reaches is labelled with what the expert does there for the episode's goal,
/// recomputed here from the stored poses. A rollout share without a policy, or a policy
/// folder that is not there, is refused by name before any episode is written.
#[test]
fn policy_rollouts_are_labelled_by_the_expert() {
    use alldaynav_sim::Simulator;
    use alldaynav_sim::expert::{ExpertConfig, expert_action};
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("lake");
    let lake = lake.to_str().unwrap();
    let policy = crate::repo_root().join("data_samples/models/policy-tiny");
    let cfg = |policy: Option<&str>| {
        let path = tmp.path().join("rollouts.json");
        let v = serde_json::json!({
            "scenes": 1, "episodes_per_scene": 6, "max_steps": 40, "seed": 5,
            "rollout_share": 0.5, "rollout_policy": policy,
        });
        std::fs::write(&path, v.to_string()).unwrap();
        path.to_str().unwrap().to_string()
    };
    for (bad, says) in [(None, "rollout_policy"), (Some("/no/such/policy"), "/no/such/policy")] {
        let o = alldaynav(&["--lake", lake, "pretrain-data", "--config", &cfg(bad)]);
        assert!(!o.status.success() && text(&o).contains(says), "{}", text(&o));
    }
    let o = alldaynav(&["--lake", lake, "pretrain-data", "--config", &cfg(policy.to_str())]);
    assert!(o.status.success() && text(&o).contains("policy rollouts"), "{}", text(&o));
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (obs, tr, eps) = rt.block_on(async {
        let l = Lake::open(lake, LakeOptions::default()).await.unwrap();
        let s = Scan::default();
        let obs: Vec<ObservationRow> = l.read(None, &s).await.unwrap();
        let tr: Vec<TransitionRow> = l.read(None, &s).await.unwrap();
        let eps: Vec<EpisodeRow> = l.read(None, &s).await.unwrap();
        (obs, tr, eps)
    });
    let rollouts: Vec<&EpisodeRow> =
        eps.iter().filter(|e| e.goal_source == "policy_rollout").collect();
    assert!(!rollouts.is_empty() && rollouts.len() < eps.len(), "{eps:?}");
    let sim = Simulator::new(
        alldaynav_sim::generate::training_scene(2000),
        alldaynav_sim::SimConfig::default(),
    )
    .unwrap();
    let pose = |id: &str| {
        let o = obs.iter().find(|o| o.obs_id == id).unwrap();
        [o.pose_x.unwrap(), o.pose_y.unwrap(), o.pose_yaw.unwrap()]
    };
    let expert = ExpertConfig { face_within_deg: Some(30.0), ..Default::default() };
    let mut labelled = 0;
    for e in &rollouts {
        let steps: Vec<&TransitionRow> =
            tr.iter().filter(|t| t.episode_id == e.episode_id).collect();
        assert!(!steps.is_empty());
        for t in steps {
            let goal = pose(&t.goal_id);
            let field = sim.grid().distance_field([goal[0], goal[1]]);
            let want = expert_action(sim.grid(), &field, pose(&t.obs_id), goal, &expert).unwrap();
            assert_eq!(t.action.0, want.flat(), "{}", t.transition_id);
            assert_eq!((t.stop, t.policy_version), (want.stop, -1));
            labelled += 1;
        }
    }
    assert!(labelled >= rollouts.len(), "{labelled} labelled rollout steps");
}

fn alldaynav(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_alldaynav")).args(args).output().unwrap()
}

fn tensors(p: &std::path::Path) -> Vec<(String, Vec<f32>)> {
    let t = candle_core::safetensors::load(p, &candle_core::Device::Cpu).unwrap();
    let mut v: Vec<(String, Vec<f32>)> =
        t.into_iter().map(|(k, x)| (k, x.flatten_all().unwrap().to_vec1().unwrap())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Pretraining from the tagged snapshot: checkpoints in the checkpoints table with the
/// snapshot they came from, a loss curve, an interrupted run that resumes to exactly the
/// weights of an uninterrupted one, and the checkpoint evaluated against the baselines with
/// the same figures whatever the number of workers.
#[test]
fn pretraining_resumes_exactly_and_its_checkpoint_evaluates() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("lake");
    let lake = lake.to_str().unwrap();
    // No pretraining data yet: the error says what to run.
    let o = alldaynav(&["--lake", lake, "lake", "init"]);
    assert!(o.status.success(), "{}", text(&o));
    let o = alldaynav(&["--lake", lake, "pretrain", "--from", "0", "--steps", "1"]);
    assert!(!o.status.success());
    let o = alldaynav(&["--lake", lake, "pretrain", "--steps", "1"]);
    assert!(!o.status.success() && text(&o).contains("pretrain"), "{}", text(&o));
    let o = alldaynav(&["--lake", lake, "pretrain-data", "--scenes", "1", "--episodes", "6"]);
    assert!(o.status.success(), "{}", text(&o));
    let cfg = tmp.path().join("small.json");
    std::fs::write(
        &cfg,
        r#"{"segments": 2, "segment_len": 3, "train_history": 8, "episodes_per_group": 3,
            "steps_per_group": 2, "checkpoint_every": 3, "warmup_steps": 2,
            "approach_share": 0.5}"#,
    )
    .unwrap();
    let cfg = cfg.to_str().unwrap();
    let base = ["--lake", lake, "pretrain", "--steps", "6", "--config", cfg, "--threads", "1"];
    let o = alldaynav(&[&base[..], &["--run-id", "straight"]].concat());
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("steps 0..6"), "{}", text(&o));
    let o = alldaynav(&[&base[..], &["--run-id", "resumed", "--stop-after", "3"]].concat());
    assert!(o.status.success() && text(&o).contains("steps 0..3"), "{}", text(&o));
    let o = alldaynav(&[&base[..], &["--run-id", "resumed"]].concat());
    assert!(o.status.success() && text(&o).contains("steps 3..6"), "{}", text(&o));
    // A resume with another config is refused, naming the run.
    let o = alldaynav(&[
        "--lake",
        lake,
        "pretrain",
        "--steps",
        "9",
        "--config",
        cfg,
        "--run-id",
        "resumed",
        "--threads",
        "1",
    ]);
    assert!(!o.status.success() && text(&o).contains("another config"), "{}", text(&o));

    // Fine-tuning from a checkpoint, with more segments near the expert's stop.
    let finetune = |run: &str, init: &str| {
        alldaynav(
            &[
                &base[..4],
                &["2", "--config", cfg, "--threads", "1", "--run-id", run, "--init-from", init],
            ]
            .concat(),
        )
    };
    let o = finetune("tuned", "straight-s000006");
    assert!(o.status.success(), "{}", text(&o));
    // ... and with goal-matching pairs (stop-only samples) and hindsight goals.
    let matching = tmp.path().join("matching.json");
    let small = std::fs::read_to_string(cfg).unwrap();
    std::fs::write(
        &matching,
        small.replace('}', r#", "goal_match_pairs": 2, "hindsight_share": 0.5}"#),
    )
    .unwrap();
    let o = alldaynav(
        &[
            &base[..4],
            &["2", "--config", matching.to_str().unwrap(), "--threads", "1", "--run-id", "matched"],
        ]
        .concat(),
    );
    assert!(o.status.success(), "{}", text(&o));
    let o = finetune("lost", "no-such-checkpoint");
    assert!(!o.status.success() && text(&o).contains("no-such-checkpoint"), "{}", text(&o));

    let files = tmp.path().join("lake/checkpoints");
    assert_eq!(
        tensors(&files.join("straight-s000006.safetensors")),
        tensors(&files.join("resumed-s000006.safetensors")),
        "an interrupted and resumed run ends with the weights of an uninterrupted one"
    );
    for f in ["straight-loss.png", "straight-loss.svg", "straight-loss.csv"] {
        assert!(files.join(f).is_file(), "{f}");
    }
    let csv = std::fs::read_to_string(files.join("resumed-loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), 7, "one loss row per step across the resume: {csv}");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let rows: Vec<alldaynav_schemas::CheckpointRow> = rt.block_on(async {
        let l = Lake::open(lake, LakeOptions::default()).await.unwrap();
        l.read(None, &Scan::default().filter("run_id = 'straight'")).await.unwrap()
    });
    let mut steps: Vec<i64> = rows.iter().map(|r| r.train_step).collect();
    steps.sort();
    assert_eq!(steps, [3, 6]);
    for r in &rows {
        assert_eq!(r.kind, "policy");
        assert!(r.path.starts_with("checkpoints/straight-s00000"), "{}", r.path);
        assert!(r.trained_from.iter().any(|t| t.starts_with("transitions@")), "{r:?}");
        let meta: serde_json::Value = serde_json::from_str(&r.metrics_json).unwrap();
        assert_eq!(meta["from"], "pretrain");
        assert_eq!(meta["config"]["segments"], 2);
    }

    // Evaluation with ground-truth goals: same figures with one worker or two.
    let mut results = Vec::new();
    for workers in ["2", "1"] {
        let out = tmp.path().join(format!("eval-{workers}"));
        let o = alldaynav(&[
            "--lake",
            lake,
            "eval",
            "policy",
            "--checkpoint",
            "straight-s000006",
            "--scenes",
            "S1",
            "--episodes",
            "2",
            "--workers",
            workers,
            "--stop-thresholds",
            "0.5",
            "--sim-stops",
            "-0.99",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", text(&o));
        assert!(text(&o).contains("heading_only"), "{}", text(&o));
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap())
                .unwrap();
        assert!(std::fs::read_to_string(out.join("report.md")).unwrap().contains("By start"));
        // Every method's episodes by start: the in-view and not-in-view groups split them.
        let groups = r["breakdown"].as_array().unwrap();
        let in_view_split: u64 = groups
            .iter()
            .filter(|g| g["method"] == "policy" && g["group"].as_str().unwrap().contains("in view"))
            .map(|g| g["episodes"].as_u64().unwrap())
            .sum();
        assert_eq!(in_view_split, 2, "{groups:?}");
        // `policy@0.5` stops where the config's threshold (0.5) does: the same episodes.
        let of = |m: &str| -> Vec<serde_json::Value> {
            let eps = r["episodes"].as_array().unwrap().iter().filter(|e| e["method"] == m);
            eps.map(|e| {
                let mut e = e.clone();
                e["method"] = "-".into();
                e
            })
            .collect()
        };
        assert_eq!(of("policy").len(), 2);
        assert_eq!(of("policy"), of("policy@0.5"));
        // A similarity stop at -0.99 fires at the first frame: one-step episodes, stopped.
        for e in of("policy+sim-0.99").iter().chain(&of("policy+sim-0.99@0.5")) {
            assert_eq!((e["length"].as_u64(), e["stopped"].as_bool()), (Some(1), Some(true)));
        }
        results.push((r["scores"].clone(), r["episodes"].clone()));
    }
    assert_eq!(results[0], results[1]);
    let evals: Vec<alldaynav_schemas::EvaluationRow> = rt.block_on(async {
        let l = Lake::open(lake, LakeOptions::default()).await.unwrap();
        l.read(None, &Scan::default()).await.unwrap()
    });
    assert_eq!(evals.len(), 2 * 2 * 6, "two runs of 2 episodes x 6 methods");
    for e in &evals {
        let policy = e.method.starts_with("gt_goal:policy");
        assert_eq!(e.checkpoint_id == "straight-s000006", policy, "{e:?}");
    }
    let o = alldaynav(&["eval", "policy", "--stop-thresholds", "0.3,1.5", "--no-lake"]);
    assert!(!o.status.success() && text(&o).contains("--stop-thresholds 1.5"), "{}", text(&o));
    let o = alldaynav(&["--lake", lake, "eval", "policy", "--checkpoint", "nope", "--no-lake"]);
    assert!(!o.status.success() && text(&o).contains("neither a policy folder"), "{}", text(&o));
}
