//! The reward job and offline CQL on a lake snapshot: every reward component stored and
//! re-scoring stable, unscored data refused, the same seed and snapshot giving the same
//! policy and critic checkpoints with the snapshot as their lineage.

use alldaynav_lake::{Lake, LakeOptions, Scan};
use alldaynav_schemas::{CheckpointRow, TransitionRow};

fn run(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_alldaynav")).args(args).output().unwrap()
}

fn ok(o: &std::process::Output) -> String {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).to_string()
}

async fn scored(lake: &str) -> Vec<TransitionRow> {
    let l = Lake::open(lake, LakeOptions::default()).await.unwrap();
    let mut t: Vec<TransitionRow> = l.read(None, &Scan::default()).await.unwrap();
    t.sort_by(|a, b| a.transition_id.cmp(&b.transition_id));
    t
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rewards_are_stored_and_cql_trains_reproducibly_from_a_snapshot() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("lake");
    let l = lake.to_str().unwrap();
    ok(&run(&["--lake", l, "pretrain-data", "--scenes", "1", "--episodes", "4", "--seed", "5"]));
    let run_id = "pretrain-train-2000";
    let shipped = crate::repo_root().join("data_samples/models/policy-tiny/model.safetensors");
    let shipped = shipped.to_str().unwrap();
    let cql = |run_id: &str| {
        run(&[
            "--lake",
            l,
            "train",
            "cql",
            "--from",
            "scored",
            "--steps",
            "3",
            "--run-id",
            run_id,
            "--init-from",
            shipped,
            "--threads",
            "1",
        ])
    };

    // Unscored transitions (the pretraining labels carry no reward) are refused.
    ok(&run(&["--lake", l, "lake", "tag", "scored"]));
    let e = String::from_utf8_lossy(&cql("c0").stderr).to_string();
    assert!(e.contains("carry no rewards") && e.contains("alldaynav reward"), "{e}");

    let said = ok(&run(&["--lake", l, "reward", "--run", run_id]));
    assert!(said.contains("4 successful stops"), "{said}");
    let first = scored(l).await;
    for t in &first {
        let sum = t.reward_success + t.reward_progress + t.reward_step + t.reward_collision;
        assert!((t.reward - sum).abs() < 1e-5, "{t:?}");
        assert_eq!(t.reward_step, -0.01);
        assert_eq!(t.reward_collision, if t.collision { -0.1 } else { 0.0 });
        assert!((-1.0..=1.0).contains(&t.similarity));
        assert_eq!(t.success, t.stop && t.similarity >= 0.75);
        assert_eq!(t.reward_success, if t.success { 10.0 } else { 0.0 });
    }
    // Progress pays at most once per threshold and goal.
    let mut per_goal: std::collections::BTreeMap<(&str, &str), f32> = Default::default();
    for t in &first {
        *per_goal.entry((&t.episode_id, &t.goal_id)).or_default() += t.reward_progress;
    }
    assert!(per_goal.values().all(|p| *p <= 6.0 + 1e-6), "{per_goal:?}");
    // Scoring again changes nothing.
    ok(&run(&["--lake", l, "reward", "--run", run_id]));
    let again = scored(l).await;
    assert_eq!(first.len(), again.len());
    for (a, b) in first.iter().zip(&again) {
        assert_eq!(format!("{a:?}"), format!("{b:?}"));
    }

    // An unscored run (expert demonstrations naming goal objects) in the same lake is left
    // out when no --runs are given, and changes nothing.
    crate::sim_expert_episodes(l, "S1", 1, 3);
    // Offline CQL from the tagged snapshot, twice with the same seed: the same checkpoints.
    ok(&run(&["--lake", l, "lake", "tag", "scored-2"]));
    let mut said = Vec::new();
    for id in ["c1", "c2"] {
        let o = run(&[
            "--lake",
            l,
            "train",
            "cql",
            "--from",
            "scored-2",
            "--steps",
            "3",
            "--run-id",
            id,
            "--init-from",
            shipped,
            "--threads",
            "1",
        ]);
        said.push(ok(&o));
    }
    assert!(said[0].contains("CQL steps 0..3"), "{}", said[0]);
    let ck = tmp.path().join("lake/checkpoints");
    for kind in ["", "critic-"] {
        let a = std::fs::read(ck.join(format!("c1-{kind}s000003.safetensors"))).unwrap();
        let b = std::fs::read(ck.join(format!("c2-{kind}s000003.safetensors"))).unwrap();
        assert!(a == b, "same seed and snapshot, same {kind}checkpoint");
    }
    assert!(ck.join("c1-loss.png").is_file() && ck.join("c1-loss.csv").is_file());
    // The fields beyond the paper's CQL come through `--config`, change the run (here
    // `stop_from_q`: these expert episodes all succeed, so no hindsight stop is added) and
    // are in the checkpoint's resolved config.
    let beyond = tmp.path().join("beyond.json");
    std::fs::write(
        &beyond,
        r#"{"hindsight_stops": true, "stop_from_q": false, "conservative_gap_floor": 0.0,
            "critic_state": "start"}"#,
    )
    .unwrap();
    let a = ["train", "cql", "--from", "scored-2", "--steps", "3", "--run-id", "c6"];
    let b = ["--init-from", shipped, "--threads", "1", "--config", beyond.to_str().unwrap()];
    ok(&run(&[&["--lake", l][..], &a, &b].concat()));
    let (a, b) = (ck.join("c1-s000003.safetensors"), ck.join("c6-s000003.safetensors"));
    assert!(std::fs::read(a).unwrap() != std::fs::read(b).unwrap(), "the fields change the run");
    // `policy_train_only` updates the policy's parameters with those prefixes alone: the
    // trunk stays the shipped one, where the paper's CQL (c1) moves it.
    let only = tmp.path().join("only.json");
    std::fs::write(&only, r#"{"policy_train_only": ["head."]}"#).unwrap();
    let a = ["train", "cql", "--from", "scored-2", "--steps", "3", "--run-id", "c7"];
    let b = ["--init-from", shipped, "--threads", "1", "--config", only.to_str().unwrap()];
    ok(&run(&[&["--lake", l][..], &a, &b].concat()));
    let load = |p: &std::path::Path| {
        let t = candle_core::safetensors::load(p, &candle_core::Device::Cpu).unwrap();
        let flat = |v: &candle_core::Tensor| v.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        t.iter().map(|(k, v)| (k.clone(), flat(v))).collect::<std::collections::BTreeMap<_, _>>()
    };
    let start = load(std::path::Path::new(shipped));
    let (c7, c1) =
        (load(&ck.join("c7-s000003.safetensors")), load(&ck.join("c1-s000003.safetensors")));
    for (name, w) in &start {
        assert_eq!(&c7[name] == w, !name.starts_with("head."), "c7's {name}");
    }
    let moved = start.iter().filter(|(n, w)| !n.starts_with("head.") && &c1[*n] != *w).count();
    assert!(moved > 10, "the paper's CQL moves the trunk ({moved} tensors)");
    // A prefix that names no parameter is refused, naming the field.
    let none = tmp.path().join("none.json");
    std::fs::write(&none, r#"{"policy_train_only": ["heads."]}"#).unwrap();
    let a = ["train", "cql", "--from", "scored-2", "--steps", "3", "--run-id", "c8"];
    let b = ["--init-from", shipped, "--threads", "1", "--config", none.to_str().unwrap()];
    let e = run(&[&["--lake", l][..], &a, &b].concat());
    let said = String::from_utf8_lossy(&e.stderr);
    assert!(!e.status.success() && said.contains("policy_train_only [\"heads.\"]"), "{said}");
    // Stopped after one step (as if killed) and run again: it resumes from its checkpoint
    // (weights, target critic, both optimisers) to exactly the uninterrupted result.
    let resumable = |extra: &[&str]| {
        let mut a = vec![
            "--lake",
            l,
            "train",
            "cql",
            "--from",
            "scored-2",
            "--steps",
            "3",
            "--run-id",
            "c3",
            "--init-from",
            shipped,
            "--threads",
            "1",
        ];
        a.extend_from_slice(extra);
        run(&a)
    };
    ok(&resumable(&["--stop-after", "1"]));
    let said = ok(&resumable(&[]));
    assert!(said.contains("CQL steps 1..3"), "{said}");
    for kind in ["", "critic-"] {
        let a = std::fs::read(ck.join(format!("c1-{kind}s000003.safetensors"))).unwrap();
        let b = std::fs::read(ck.join(format!("c3-{kind}s000003.safetensors"))).unwrap();
        assert!(a == b, "a resumed run ends where an uninterrupted one does ({kind}checkpoint)");
    }
    // Another config under the same run id is refused, naming the run.
    let e = resumable(&["--seed", "12"]);
    assert!(String::from_utf8_lossy(&e.stderr).contains("CQL run `c3` has a checkpoint"));
    let lk = Lake::open(l, LakeOptions::default()).await.unwrap();
    let rows: Vec<CheckpointRow> =
        lk.read(None, &Scan::default().filter("run_id = 'c1'")).await.unwrap();
    let kinds: std::collections::BTreeSet<&str> = rows.iter().map(|r| r.kind.as_str()).collect();
    assert_eq!(kinds, ["critic", "policy"].into_iter().collect());
    let c6: Vec<CheckpointRow> =
        lk.read(None, &Scan::default().filter("checkpoint_id = 'c6-s000003'")).await.unwrap();
    let config = &serde_json::from_str::<serde_json::Value>(&c6[0].metrics_json).unwrap()["config"];
    assert_eq!(
        (&config["hindsight_stops"], &config["stop_from_q"], &config["conservative_gap_floor"]),
        (&serde_json::json!(true), &serde_json::json!(false), &serde_json::json!(0.0))
    );
    assert_eq!(config["critic_state"], serde_json::json!("start"));
    let snap = lk.resolve(&alldaynav_lake::AsOf::parse("scored-2")).await.unwrap();
    let want = format!("transitions@{}", snap.versions["transitions"]);
    assert!(rows.iter().all(|r| r.trained_from.contains(&want)), "{:?}", rows[0].trained_from);
    // The CQL policy checkpoint is a policy like any other: the explorer loads it by id
    // (its architecture from the row's metrics), and CQL can start from it.
    let cfg = tmp.path().join("explore.json");
    std::fs::write(&cfg, r#"{"max_steps": 5}"#).unwrap();
    let said = ok(&run(&[
        "--lake",
        l,
        "explore",
        "--episodes",
        "1",
        "--run",
        "ex-cql",
        "--policy",
        "c1-s000003",
        "--config",
        cfg.to_str().unwrap(),
    ]));
    assert!(said.contains("policy: 5 transitions"), "{said}");
    let one_cql_step = |run_id: &str, init: &str| {
        let a = ["train", "cql", "--from", "scored-2", "--steps", "1", "--run-id", run_id];
        ok(&run(&[&["--lake", l][..], &a, &["--init-from", init, "--threads", "1"]].concat()))
    };
    one_cql_step("c4", "c1-s000003");
    // An early-fusion policy (its CNN reads the goal and current frames themselves) trains
    // with CQL too: the batches carry the frames beside their tokens.
    let fused_cfg = tmp.path().join("fused.json");
    std::fs::write(
        &fused_cfg,
        r#"{"run_id": "fused", "steps": 1, "segments": 2, "segment_len": 2, "train_history": 2,
            "checkpoint_every": 1, "policy": {"early_fusion": true}}"#,
    )
    .unwrap();
    ok(&run(&["--lake", l, "pretrain", "--config", fused_cfg.to_str().unwrap(), "--threads", "1"]));
    let said = one_cql_step("c5", "fused-s000001");
    assert!(said.contains("CQL steps 0..1"), "{said}");
    let weights =
        |f: &str| candle_core::safetensors::load(ck.join(f), &candle_core::Device::Cpu).unwrap();
    let (before, after) = (weights("fused-s000001.safetensors"), weights("c5-s000001.safetensors"));
    let kernel = "fusion.conv.0.weight";
    let moved = (&before[kernel] - &after[kernel]).unwrap().abs().unwrap().max_all().unwrap();
    assert!(moved.to_scalar::<f32>().unwrap() > 0.0, "CQL's gradient reaches the fusion CNN");
    // The SERL-style learner (SAC, half of each batch from successful episodes) on the same
    // snapshot: its own checkpoints (twin critics, the actor's std and temperature beside
    // them), and a resumed run ends where an uninterrupted one does.
    let sac_cfg = tmp.path().join("sac.json");
    std::fs::write(&sac_cfg, r#"{"learner": "sac", "success_share": 0.5}"#).unwrap();
    let sac = |id: &str, extra: &[&str]| {
        let mut a = vec![
            "--lake",
            l,
            "train",
            "cql",
            "--from",
            "scored-2",
            "--steps",
            "3",
            "--run-id",
            id,
            "--init-from",
            shipped,
            "--threads",
            "1",
            "--config",
            sac_cfg.to_str().unwrap(),
        ];
        a.extend_from_slice(extra);
        ok(&run(&a))
    };
    sac("sac1", &[]);
    sac("sac2", &["--stop-after", "1"]);
    assert!(sac("sac2", &[]).contains("CQL steps 1..3"));
    for file in ["s000003", "critic-s000003", "critic-s000003.sac", "critic-s000003.target"] {
        let a = std::fs::read(ck.join(format!("sac1-{file}.safetensors"))).unwrap();
        let b = std::fs::read(ck.join(format!("sac2-{file}.safetensors"))).unwrap();
        assert!(a == b, "SAC resumed and uninterrupted differ in {file}");
    }
    let cql_policy = std::fs::read(ck.join("c1-s000003.safetensors")).unwrap();
    assert!(cql_policy != std::fs::read(ck.join("sac1-s000003.safetensors")).unwrap());
    let sac_rows: Vec<CheckpointRow> =
        lk.read(None, &Scan::default().filter("run_id = 'sac1'")).await.unwrap();
    let losses =
        &serde_json::from_str::<serde_json::Value>(&sac_rows[0].metrics_json).unwrap()["losses"];
    let temperatures: Vec<f64> =
        losses.as_array().unwrap().iter().map(|p| p["temperature"].as_f64().unwrap()).collect();
    assert_eq!(temperatures.len(), 3);
    assert!(temperatures.iter().all(|t| *t > 0.0 && t.is_finite()), "{temperatures:?}");
    assert!(losses[0]["conservative"].as_f64() == Some(0.0));
    // A missing start policy is named.
    let e = run(&["--lake", l, "train", "cql", "--from", "scored-2", "--init-from", "nope"]);
    assert!(String::from_utf8_lossy(&e.stderr).contains("no policy weights at nope"));
}

/// The explorer with the policy walking: a transition per step with its rewards computed
/// online, which the reward job, scoring the run again afterwards, reproduces exactly.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_policy_explores_and_its_online_rewards_match_the_reward_job() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("lake");
    let l = lake.to_str().unwrap();
    let cfg = tmp.path().join("explore.json");
    std::fs::write(&cfg, r#"{"max_steps": 25}"#).unwrap();
    let policy = crate::repo_root().join("data_samples/models/policy-tiny");
    let said = ok(&run(&[
        "--lake",
        l,
        "explore",
        "--scene",
        "S1",
        "--episodes",
        "3",
        "--run",
        "ex",
        "--config",
        cfg.to_str().unwrap(),
        "--policy",
        policy.to_str().unwrap(),
    ]));
    assert!(said.contains("policy: ") && said.contains(" transitions"), "{said}");
    let online: Vec<TransitionRow> =
        scored(l).await.into_iter().filter(|t| t.run_id == "ex").collect();
    let lk = Lake::open(l, LakeOptions::default()).await.unwrap();
    let obs: Vec<alldaynav_schemas::ObservationRow> =
        lk.read(None, &Scan::default().filter("run_id = 'ex' AND step >= 0")).await.unwrap();
    assert_eq!(online.len(), obs.len() - 3, "one transition per step of each episode");
    for t in &online {
        assert_eq!(t.policy_version, 0);
        let sum = t.reward_success + t.reward_progress + t.reward_step + t.reward_collision;
        assert!((t.reward - sum).abs() < 1e-5);
        assert!(obs.iter().any(|o| o.obs_id == t.next_obs_id));
    }
    // The "no self-instruction" ablation: no rounds, every goal a random object's view.
    std::fs::write(&cfg, r#"{"max_steps": 25, "self_instruction": false}"#).unwrap();
    let said = ok(&run(&[
        "--lake",
        l,
        "explore",
        "--episodes",
        "3",
        "--run",
        "ex-no-si",
        "--config",
        cfg.to_str().unwrap(),
    ]));
    assert!(said.contains("0 self-instruction rounds; goals from exploration 3,"), "{said}");
    ok(&run(&["--lake", l, "reward", "--run", "ex"]));
    let rescored: Vec<TransitionRow> =
        scored(l).await.into_iter().filter(|t| t.run_id == "ex").collect();
    for (a, b) in online.iter().zip(&rescored) {
        assert_eq!(a.transition_id, b.transition_id);
        assert!((a.similarity - b.similarity).abs() < 1e-5, "{a:?} vs {b:?}");
        assert_eq!(
            (a.reward, a.reward_progress, a.success),
            (b.reward, b.reward_progress, b.success)
        );
    }
}
