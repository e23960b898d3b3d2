//! The lifelong loop: the explorer and optimiser processes killed with SIGKILL mid-run and
//! restarted lose nothing committed and carry on from the lake; two lock-step runs with the
//! same seed write the same lake content; `alldaynav run` writes its report.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use alldaynav_lake::{Lake, LakeOptions, Scan};
use alldaynav_schemas::{
    CheckpointRow, EpisodeRow, EvaluationRow, InstructionRow, KeyframeRow, MemoryEventRow,
    MemoryRow, ObservationRow, RunRow, TransitionRow,
};

/// A loop small enough for a test: 25-step episodes, an update per 20 steps of 2 gradient
/// steps on batches of 4.
const CONFIG: &str = r#"{
  "run_id": "ll", "scene": "S1", "seed": 3, "episodes": 6,
  "update_every": 20, "steps_per_update": 2, "max_updates_per_round": 2,
  "poll_seconds": 0.2, "eval_every_minutes": 0, "eval_instructions": 2,
  "explore": {"max_steps": 25},
  "cql": {"batch": 4, "history": 2, "episodes_per_group": 4, "steps_per_group": 2,
          "critic_hidden": 32}
}"#;

fn spawn(lake: &str, args: &[&str], log: &Path) -> Child {
    let f = std::fs::File::create(log).unwrap();
    Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(["--lake", lake, "loop"])
        .args(args)
        .env("ALLDAYNAV_LOG", "info")
        .stdout(f.try_clone().unwrap())
        .stderr(f)
        .stdin(Stdio::null())
        .spawn()
        .unwrap()
}

async fn open(lake: &str) -> Lake {
    Lake::open(lake, LakeOptions::default()).await.unwrap()
}

async fn rows<R: alldaynav_schemas::LakeRow>(lake: &str) -> Vec<R> {
    open(lake).await.read(None, &Scan::default()).await.unwrap()
}

/// Waits (at most 240 s) until `cond` holds on the lake; fails when a process has died.
async fn wait_for(
    lake: &str,
    what: &str,
    procs: &mut [(&mut Child, &Path)],
    cond: impl AsyncFn(&Lake) -> bool,
) {
    let t = Instant::now();
    loop {
        for (c, log) in procs.iter_mut() {
            if let Some(s) = c.try_wait().unwrap() {
                panic!(
                    "{} exited ({s}):\n{}",
                    log.display(),
                    std::fs::read_to_string(log).unwrap_or_default()
                );
            }
        }
        if let Ok(l) = Lake::open(lake, LakeOptions::default()).await
            && cond(&l).await
        {
            return;
        }
        assert!(t.elapsed() < Duration::from_secs(240), "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

fn finish(mut c: Child, log: &Path) {
    let status = c.wait().unwrap();
    assert!(status.success(), "{}", std::fs::read_to_string(log).unwrap_or_default());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn explorer_and_optimiser_survive_kill_9_and_resume_from_the_lake() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("lake");
    let l = lake.to_str().unwrap();
    let cfg = tmp.path().join("config.json");
    std::fs::write(&cfg, CONFIG.replace(r#""episodes": 6"#, r#""episodes": 10"#)).unwrap();
    let cfg = cfg.to_str().unwrap();
    let stop = tmp.path().join("stop");
    let stop = stop.to_str().unwrap();
    let (elog, olog) = (tmp.path().join("explorer.log"), tmp.path().join("optimiser.log"));
    let explorer = || spawn(l, &["explorer", "--config", cfg], &elog);
    let optimiser = || spawn(l, &["optimiser", "--config", cfg, "--stop-file", stop], &olog);

    let mut e = explorer();
    let mut o = optimiser();
    // Kill the explorer once two episodes are in (most likely in the middle of the third),
    // then the optimiser once it has published.
    wait_for(l, "two episodes", &mut [(&mut e, &elog), (&mut o, &olog)], async |lk| {
        lk.count_rows_where("episodes", None, "run_id = 'll'").await.unwrap_or(0) >= 2
    })
    .await;
    e.kill().unwrap();
    e.wait().unwrap();
    wait_for(l, "a checkpoint", &mut [(&mut o, &olog)], async |lk| {
        lk.count_rows_where("checkpoints", None, "kind = 'policy'").await.unwrap_or(0) >= 1
    })
    .await;
    o.kill().unwrap();
    o.wait().unwrap();

    let obs_before: Vec<ObservationRow> = rows(l).await;
    let tr_before: Vec<TransitionRow> = rows(l).await;
    let ep_before: Vec<EpisodeRow> = rows(l).await;
    let ev_before: Vec<MemoryEventRow> = rows(l).await;
    let ck_before: Vec<CheckpointRow> = rows(l).await;
    assert!(!ck_before.is_empty() && ep_before.len() >= 2);

    // Restart both; the explorer runs to the episode target, then the optimiser pays what
    // is owed and stops.
    let e = explorer();
    let o = optimiser();
    finish(e, &elog);
    std::fs::write(stop, "done").unwrap();
    finish(o, &olog);

    let obs: Vec<ObservationRow> = rows(l).await;
    let tr: Vec<TransitionRow> = rows(l).await;
    let eps: Vec<EpisodeRow> = rows(l).await;
    let evs: Vec<MemoryEventRow> = rows(l).await;
    let cks: Vec<CheckpointRow> = rows(l).await;
    // Nothing committed before the kills is lost or changed, and nothing is written twice.
    for (what, before, after) in [
        ("observations", ids(&obs_before, |o| o.obs_id.clone()), ids(&obs, |o| o.obs_id.clone())),
        ("transitions", ids(&tr_before, |t| format!("{t:?}")), ids(&tr, |t| format!("{t:?}"))),
        ("episodes", ids(&ep_before, |e| format!("{e:?}")), ids(&eps, |e| format!("{e:?}"))),
        ("memory_events", ids(&ev_before, |e| format!("{e:?}")), ids(&evs, |e| format!("{e:?}"))),
        (
            "checkpoints",
            ids(&ck_before, |c| c.checkpoint_id.clone()),
            ids(&cks, |c| c.checkpoint_id.clone()),
        ),
    ] {
        assert!(before.is_subset(&after), "{what}: rows committed before the kill are gone");
    }
    assert_eq!(ids(&obs, |o| o.obs_id.clone()).len(), obs.len(), "an observation twice");
    assert_eq!(ids(&tr, |t| t.transition_id.clone()).len(), tr.len(), "a transition twice");
    // The explorer went on past every episode begun; the run reached its target.
    let idx: std::collections::BTreeSet<i64> = eps.iter().map(|e| e.index).collect();
    assert_eq!(idx.len(), eps.len());
    assert!(eps.iter().any(|e| e.index == 9), "{idx:?}");
    let begun_before = obs_before
        .iter()
        .filter(|o| o.run_id == "ll")
        .filter_map(|o| o.episode_id.as_deref()?.rsplit("-ep").next()?.parse::<i64>().ok())
        .max()
        .unwrap();
    let resumed_at = *idx.iter().find(|i| !ep_before.iter().any(|e| e.index == **i)).unwrap();
    let new_eps: Vec<i64> = idx.iter().copied().filter(|i| *i >= resumed_at).collect();
    assert_eq!(new_eps, (resumed_at..10).collect::<Vec<_>>(), "{idx:?}");
    assert_eq!(resumed_at, begun_before + 1, "resumed after the last episode begun");
    // The optimiser continued its run: steps and versions go up one update at a time, and
    // later episodes acted with its checkpoints.
    let mut pol: Vec<&CheckpointRow> = cks.iter().filter(|c| c.kind == "policy").collect();
    pol.sort_by_key(|c| c.train_step);
    for (k, c) in pol.iter().enumerate() {
        assert_eq!(
            c.version,
            k as i64 + 1,
            "{:?}",
            pol.iter().map(|c| c.version).collect::<Vec<_>>()
        );
        assert_eq!(c.train_step, 2 * (k as i64 + 1));
        assert_eq!(c.run_id, "ll-optimiser");
    }
    assert!(eps.iter().any(|e| e.policy_version > 0), "no episode acted with a checkpoint");
    for t in tr.iter().filter(|t| t.run_id == "ll") {
        let e = eps.iter().find(|e| e.episode_id == t.episode_id);
        if let Some(e) = e {
            assert_eq!(t.policy_version, e.policy_version);
        }
    }
    // Every update owed for the data was paid or, when behind, recorded as dropped.
    let last = pol.last().unwrap();
    let meta: serde_json::Value = serde_json::from_str(&last.metrics_json).unwrap();
    let steps_total = tr.iter().filter(|t| t.run_id == "ll").count() as u64;
    assert_eq!(meta["round"]["updates"].as_u64().unwrap(), steps_total / 20, "{}", meta["round"]);

    // Any checkpoint on the held-out instructions, grounded in the run's memory.
    let o = Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(["--lake", l, "eval", "heldout", "--run", "ll", "--instructions", "2"])
        .args(["--checkpoint", &last.checkpoint_id])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{said}{}", String::from_utf8_lossy(&o.stderr));
    assert!(said.contains("(2 instructions, memory of ll): SR (reward)"), "{said}");
    let evals: Vec<EvaluationRow> = rows(l).await;
    assert_eq!(evals.iter().filter(|e| e.checkpoint_id == last.checkpoint_id).count(), 2);
    // ... and on the complex ambiguous set, whose first two are of two different kinds.
    let out = tmp.path().join("ambiguous");
    let o = Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(["--lake", l, "eval", "heldout", "--run", "ll", "--instructions", "2"])
        .args(["--set", "ambiguous", "--checkpoint", &last.checkpoint_id])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{said}{}", String::from_utf8_lossy(&o.stderr));
    let csv = std::fs::read_to_string(out.join("outcomes.csv")).unwrap();
    assert!(
        csv.contains("\nS1-a000,underspecified,") && csv.contains("\nS1-a001,either_or,"),
        "{csv}"
    );
    let evals: Vec<EvaluationRow> = rows(l).await;
    assert_eq!(evals.iter().filter(|e| e.checkpoint_id == last.checkpoint_id).count(), 4);
    let o = Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(["--lake", l, "eval", "heldout", "--run", "ll", "--set", "vague"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("the sets are standard, ambiguous"), "{err}");

    // A restart with another config is refused, naming the run.
    let other = tmp.path().join("other.json");
    std::fs::write(&other, CONFIG.replace(r#""max_steps": 25"#, r#""max_steps": 30"#)).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(["--lake", l, "loop", "explorer", "--config", other.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("run `ll` was made with another config"), "{err}");
}

fn ids<R>(rows: &[R], key: impl Fn(&R) -> String) -> std::collections::BTreeSet<String> {
    rows.iter().map(key).collect()
}

/// A table's rows as sorted text, with the wall-clock columns blanked.
async fn content(lake: &str) -> Vec<String> {
    let mut out = Vec::new();
    fn sorted<R>(v: Vec<R>, f: impl Fn(R) -> String) -> Vec<String> {
        let mut s: Vec<String> = v.into_iter().map(f).collect();
        s.sort();
        s
    }
    out.extend(sorted(rows::<ObservationRow>(lake).await, |r| format!("{r:?}")));
    out.extend(sorted(rows::<TransitionRow>(lake).await, |r| format!("{r:?}")));
    out.extend(sorted(rows::<EpisodeRow>(lake).await, |r| format!("{r:?}")));
    out.extend(sorted(rows::<KeyframeRow>(lake).await, |r| format!("{r:?}")));
    out.extend(sorted(rows::<MemoryRow>(lake).await, |r| format!("{r:?}")));
    out.extend(sorted(rows::<MemoryEventRow>(lake).await, |r| format!("{r:?}")));
    out.extend(sorted(rows::<InstructionRow>(lake).await, |mut r| {
        r.created_at = alldaynav_schemas::TimestampMicros(0);
        format!("{r:?}")
    }));
    out.extend(sorted(rows::<RunRow>(lake).await, |mut r| {
        r.started_at = alldaynav_schemas::TimestampMicros(0);
        format!("{r:?}")
    }));
    out.extend(sorted(rows::<EvaluationRow>(lake).await, |mut r| {
        r.created_at = alldaynav_schemas::TimestampMicros(0);
        format!("{r:?}")
    }));
    out.extend(sorted(rows::<CheckpointRow>(lake).await, |mut r| {
        r.created_at = alldaynav_schemas::TimestampMicros(0);
        // The snapshot a round read is named by lake version, which counts commits of
        // every writer (the evaluator's included); the table versions it read stay.
        let mut m: serde_json::Value = serde_json::from_str(&r.metrics_json).unwrap();
        m["lake_version"] = serde_json::Value::Null;
        m["from"] = serde_json::Value::Null;
        m["config"]["from"] = serde_json::Value::Null;
        r.metrics_json = m.to_string();
        format!("{r:?}")
    }));
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_lockstep_runs_with_one_seed_write_the_same_lake_and_a_report() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("config.json");
    std::fs::write(&cfg, CONFIG.replace(r#""episodes": 6"#, r#""episodes": 4"#)).unwrap();
    let mut lakes = Vec::new();
    for k in 0..2 {
        let lake = tmp.path().join(format!("lake{k}"));
        let out = tmp.path().join(format!("report{k}"));
        let o = Command::new(env!("CARGO_BIN_EXE_alldaynav"))
            .args(["--lake", lake.to_str().unwrap(), "run", "--scene", "S1", "--run-id", "ll"])
            .args(["--lockstep", "--config", cfg.to_str().unwrap()])
            .args(["--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        let said = String::from_utf8_lossy(&o.stdout).to_string();
        assert!(o.status.success(), "{said}\n{}", String::from_utf8_lossy(&o.stderr));
        assert!(said.contains("held-out SR (ground truth)"), "{said}");
        for f in [
            "report.md",
            "config.json",
            "evaluations.csv",
            "online.csv",
            "memory.csv",
            "heldout_sr.png",
            "online_ema.png",
            "online_collisions.png",
            "memory_growth.png",
            "heatmap_stage1.png",
            "heatmap_stage4.png",
        ] {
            assert!(out.join(f).is_file(), "{f} missing from the report");
        }
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        assert!(md.contains("## Held-out evaluation") && md.contains("| 2 |"), "{md}");
        lakes.push(lake);
    }
    let (a, b) =
        (content(lakes[0].to_str().unwrap()).await, content(lakes[1].to_str().unwrap()).await);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x, y);
    }
    // Lock-step: every episode after an update acted with the checkpoint that paid it.
    let eps: Vec<EpisodeRow> = rows(lakes[0].to_str().unwrap()).await;
    assert!(eps.iter().any(|e| e.policy_version > 0));
    let evals: Vec<EvaluationRow> = rows(lakes[0].to_str().unwrap()).await;
    assert_eq!(evals.len(), 4, "two instructions at the start and at the end");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_walks_with_the_feature_policy_and_scores_it_alone_beside_its_retrieved_goals() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("config.json");
    std::fs::write(&cfg, CONFIG.replace(r#""episodes": 6"#, r#""episodes": 2"#)).unwrap();
    let lake = tmp.path().join("lake");
    let out = tmp.path().join("report");
    let run = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_alldaynav"))
            .args(["--lake", lake.to_str().unwrap(), "run", "--scene", "S1", "--run-id", "ll"])
            .args(["--config", cfg.to_str().unwrap(), "--out", out.to_str().unwrap()])
            .args(["--policy", "nav"])
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&["--no-learn", "--eval-policy-alone"]);
    let said = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success(), "{said}\n{}", String::from_utf8_lossy(&o.stderr));
    assert!(said.contains("explorer (no online learning)"), "{said}");
    assert!(said.contains("ground-truth goal images (policy alone, 2 instructions)"), "{said}");
    let csv = std::fs::read_to_string(out.join("evaluations.csv")).unwrap();
    for line in csv.lines().skip(1) {
        let cols: Vec<&str> = line.split(',').collect();
        assert_eq!(cols[12], "2", "the policy-alone figure of every point: {csv}");
    }
    let evals: Vec<EvaluationRow> = rows(lake.to_str().unwrap()).await;
    let methods: std::collections::BTreeSet<&str> =
        evals.iter().map(|e| e.method.as_str()).collect();
    assert_eq!(methods, ["lifelong", "lifelong-gt-goals"].into_iter().collect());
    assert_eq!(evals.len(), 8, "two instructions, both ways, at the start and the end");
    // No optimiser ran, so no checkpoints; every step acted with version 0.
    let eps: Vec<EpisodeRow> = rows(lake.to_str().unwrap()).await;
    assert_eq!(eps.len(), 2);
    assert!(eps.iter().all(|e| e.policy_version == 0));
    assert!(!out.join("optimiser.log").exists());
}

/// The feature policy learns online: in lock-step, the optimiser relabels the explorer's
/// walks into `hindsight`, computes their features, trains a round from the last checkpoint
/// beside its replay and publishes a checkpoint folder; the explorer walks with it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_feature_policy_learns_online_from_hindsight_in_lock_step() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("config.json");
    let nav_online = r#""nav_online": {
        "replay": {"expert": {"first_scene_seed": 5000, "scenes": 1, "episodes_per_scene": 2,
                              "max_steps": 40},
                   "pairs": [{"first_scene_seed": 20000, "scenes": 1, "goals_per_scene": 2,
                              "views_per_goal": 8}]},
        "train": {"segments": 2, "segment_len": 4, "pair_samples": 8, "hindsight_segments": 2,
                  "hindsight_segment_len": 4, "warmup_steps": 0}},
      "cql":"#;
    std::fs::write(
        &cfg,
        CONFIG.replace(r#""episodes": 6"#, r#""episodes": 3"#).replace(r#""cql":"#, nav_online),
    )
    .unwrap();
    let lake = tmp.path().join("lake");
    let out = tmp.path().join("report");
    let o = Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(["--lake", lake.to_str().unwrap(), "run", "--scene", "S1", "--run-id", "ll"])
        .args(["--config", cfg.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .args(["--policy", "nav", "--lockstep"])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&o.stdout).to_string();
    let log = std::fs::read_to_string(out.join("optimiser.log")).unwrap_or_default();
    assert!(o.status.success(), "{said}\n{}\n{log}", String::from_utf8_lossy(&o.stderr));
    let lake = lake.to_str().unwrap();
    let checkpoints: Vec<CheckpointRow> = rows(lake).await;
    assert!(!checkpoints.is_empty(), "{log}");
    for c in &checkpoints {
        assert!(c.metrics_json.contains(r#""nav_policy":true"#), "{}", c.metrics_json);
        let dir = Path::new(lake).join(&c.path);
        assert!(dir.join("model.safetensors").is_file() && dir.join("config.json").is_file());
    }
    let hindsight = open(lake).await.count_rows("hindsight", None).await.unwrap();
    assert!(hindsight > 0);
    // Every update owed was paid (lock-step), and the episodes after the first walked with
    // the checkpoints that paid them.
    let transitions: Vec<TransitionRow> = rows(lake).await;
    let owed = transitions.len() as u64 / 20;
    let paid = checkpoints
        .iter()
        .map(|c| alldaynav_jobs::checkpoints::round_updates(&c.metrics_json))
        .max()
        .unwrap_or(0);
    assert_eq!(paid, owed, "updates paid / owed");
    let steps = checkpoints.iter().map(|c| c.train_step).max().unwrap_or(0);
    assert_eq!(steps as u64, 2 * owed, "2 gradient steps an update");
    let eps: Vec<EpisodeRow> = rows(lake).await;
    assert_eq!(eps.len(), 3);
    assert!(eps.iter().any(|e| e.policy_version > 0), "{eps:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_evaluation_point_holds_the_explorer_until_it_is_scored() {
    // Episodes of 25 steps take well under the supervisor's 2 s poll, so without the hold
    // the explorer would be past the point (or done) before it was scored.
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("config.json");
    let config = CONFIG.replace(r#""episodes": 6"#, r#""episodes": 5"#).replace(
        r#""eval_instructions": 2"#,
        r#""eval_instructions": 1, "eval_at_episodes": [1, 3]"#,
    );
    std::fs::write(&cfg, config).unwrap();
    let lake = tmp.path().join("lake");
    let out = tmp.path().join("report");
    let o = Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(["--lake", lake.to_str().unwrap(), "run", "--scene", "S1", "--run-id", "ll"])
        .args(["--config", cfg.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success(), "{said}\n{}", String::from_utf8_lossy(&o.stderr));
    let csv = std::fs::read_to_string(out.join("evaluations.csv")).unwrap();
    // Start, the two points, the end: the episode counts they were scored at.
    let at: Vec<u64> =
        csv.lines().skip(1).map(|l| l.split(',').nth(1).unwrap().parse().unwrap()).collect();
    assert_eq!(at, [0, 1, 3, 5], "{csv}");
    for p in [1, 3] {
        assert!(out.join(format!("evaluated-ep{p:04}")).is_file());
    }
    let explorer = std::fs::read_to_string(out.join("explorer.log")).unwrap();
    assert!(explorer.contains("waiting for the evaluation"), "{explorer}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bench_paper_runs_each_method_on_its_own_lake_and_reports_them() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("config.json");
    std::fs::write(&cfg, CONFIG).unwrap();
    let root = tmp.path().join("paper");
    let page = tmp.path().join("docs").join("results.md");
    let suite = || {
        Command::new(env!("CARGO_BIN_EXE_alldaynav"))
            .args(["bench-paper", "--scenes", "S1", "--methods", "pretrained,map"])
            .args(["--episodes", "2", "--lockstep", "--config", cfg.to_str().unwrap()])
            .args(["--root", root.to_str().unwrap(), "--results", page.to_str().unwrap()])
            .output()
            .unwrap()
    };
    let o = suite();
    let said = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success(), "{said}\n{}", String::from_utf8_lossy(&o.stderr));
    for (method, learns) in [("pretrained", false), ("map", true)] {
        let lake = root.join("lakes").join(format!("paper-{method}-S1"));
        let lake = lake.to_str().unwrap();
        let evals: Vec<EvaluationRow> = rows(lake).await;
        assert_eq!(evals.len(), 4, "{method}: two instructions at the start and at the end");
        assert!(evals.iter().all(|e| e.method == method), "{method}");
        let eps: Vec<EpisodeRow> = rows(lake).await;
        assert_eq!(eps.len(), 2, "{method}");
        let checkpoints: Vec<CheckpointRow> = rows(lake).await;
        let trained = checkpoints.iter().any(|c| c.run_id.ends_with("-optimiser"));
        assert_eq!(trained, learns, "{method}: optimiser checkpoints");
        if !learns {
            assert!(eps.iter().all(|e| e.policy_version == 0));
        }
        assert!(
            root.join("runs").join(format!("paper-{method}-S1")).join("suite_run.json").is_file()
        );
    }
    let md = std::fs::read_to_string(root.join("report.md")).unwrap();
    assert!(md.contains("| pretrained | baseline |") && md.contains("| map | baseline |"), "{md}");
    assert!(
        md.contains("## Final performance")
            && md.contains("(curve_S1.png)")
            && md.contains("(retrieval_S1.png)"),
        "{md}"
    );
    let doc = std::fs::read_to_string(&page).unwrap();
    assert!(doc.contains("](results/curve_S1.png)") && doc.contains("](results/retrieval_S1.png)"));
    for f in ["curve_S1.png", "retrieval_S1.svg"] {
        assert!(page.parent().unwrap().join("results").join(f).is_file(), "{f}");
    }
    // Again: the recorded runs are kept, not run again.
    let o = suite();
    let said = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success(), "{said}");
    assert_eq!(said.matches("done before, kept").count(), 2, "{said}");
    // A suite on the ambiguous set, its page beside the first: its own plots, the standard
    // suite's left as they were.
    let standard_plot = std::fs::read(page.parent().unwrap().join("results/curve_S1.png")).unwrap();
    let ambiguous_page = page.with_file_name("results-ambiguous.md");
    let o = Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(["bench-paper", "--scenes", "S1", "--methods", "pretrained", "--eval-set"])
        .args(["ambiguous", "--episodes", "1", "--lockstep", "--config", cfg.to_str().unwrap()])
        .args(["--root", root.to_str().unwrap(), "--results", ambiguous_page.to_str().unwrap()])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success(), "{said}\n{}", String::from_utf8_lossy(&o.stderr));
    let doc = std::fs::read_to_string(&ambiguous_page).unwrap();
    assert!(doc.contains("](results/curve_S1-ambiguous.png)"), "{doc}");
    assert!(doc.contains("](results/retrieval_S1-ambiguous.png)"), "{doc}");
    assert!(page.parent().unwrap().join("results/curve_S1-ambiguous.png").is_file());
    assert_eq!(
        std::fs::read(page.parent().unwrap().join("results/curve_S1.png")).unwrap(),
        standard_plot,
        "the standard suite's plot is not overwritten"
    );
}

/// The process ids of `pid`'s children (Linux's /proc; each thread lists those it started).
fn children_of(pid: u32) -> Vec<u32> {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).unwrap();
    let mut out: Vec<u32> = tasks
        .flatten()
        .flat_map(|t| {
            std::fs::read_to_string(t.path().join("children"))
                .unwrap_or_default()
                .split_whitespace()
                .filter_map(|p| p.parse().ok())
                .collect::<Vec<u32>>()
        })
        .collect();
    out.sort_unstable();
    out
}

/// Whether `pid` is gone or a zombie (ended, not yet reaped by whoever adopted it).
fn ended(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| s.rsplit(')').next().is_some_and(|rest| rest.trim_start().starts_with('Z')))
        .unwrap_or(true)
}

/// `alldaynav run` of run `ll` on S1 with `config`, its output in `log`.
fn spawn_run(lake: &str, config: &Path, out: &Path, log: &Path) -> Child {
    let f = std::fs::File::create(log).unwrap();
    Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args(["--lake", lake, "run", "--scene", "S1", "--run-id", "ll"])
        .args(["--config", config.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .stdout(f.try_clone().unwrap())
        .stderr(f)
        .stdin(Stdio::null())
        .spawn()
        .unwrap()
}

/// Issue 49: with `run` killed by SIGKILL, its explorer and optimiser end too, instead of
/// an orphaned optimiser publishing beside the one a resumed run starts.
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_children_of_run_end_when_it_is_killed() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("lake");
    let l = lake.to_str().unwrap();
    let cfg = tmp.path().join("config.json");
    std::fs::write(&cfg, CONFIG.replace(r#""episodes": 6"#, r#""episodes": 40"#)).unwrap();
    let log = tmp.path().join("run.log");
    let mut run = spawn_run(l, &cfg, &tmp.path().join("out"), &log);
    let pid = run.id();
    wait_for(l, "an episode", &mut [(&mut run, &log)], async |lk| {
        lk.count_rows_where("episodes", None, "run_id = 'll'").await.unwrap_or(0) >= 1
    })
    .await;
    let children = children_of(pid);
    assert_eq!(children.len(), 2, "explorer and optimiser: {children:?}");
    run.kill().unwrap();
    run.wait().unwrap();
    let t = Instant::now();
    while !children.iter().all(|&c| ended(c)) {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "children {children:?} still running 10 s after `run` was killed"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Which child of `run` a process is, from its command line.
fn role_of(pid: u32) -> String {
    let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
    let args: Vec<String> =
        cmd.split(|b| *b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
    args.iter().find(|a| *a == "explorer" || *a == "optimiser").cloned().unwrap_or_default()
}

/// The id column of every table whose rows are never replaced under a new id.
const ID_COLUMNS: [(&str, &str); 11] = [
    ("runs", "run_id"),
    ("observations", "obs_id"),
    ("transitions", "transition_id"),
    ("keyframes", "keyframe_id"),
    ("memory_events", "event_id"),
    ("instructions", "instruction_id"),
    ("episodes", "episode_id"),
    ("checkpoints", "checkpoint_id"),
    ("evaluations", "evaluation_id"),
    ("gallery", "gallery_id"),
    ("lineage", "write_id"),
];

/// Issue 49: `run`, its explorer and its optimiser killed with SIGKILL at 20 points of a
/// seeded schedule, `run` started again after each. After every kill: no committed row is
/// lost, no id is in any table twice, and the policy checkpoints' versions rise strictly in
/// commit order (a second optimiser would publish the same ones).
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn run_survives_a_seeded_schedule_of_20_kills() {
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("lake");
    let l = lake.to_str().unwrap();
    let cfg = tmp.path().join("config.json");
    std::fs::write(&cfg, CONFIG.replace(r#""episodes": 6"#, r#""episodes": 400"#)).unwrap();
    let out = tmp.path().join("out");
    // splitmix64: the schedule is the same on every machine (ALLDAYNAV_KILL_SEED picks
    // another one, to look for other windows by hand).
    let mut state: u64 =
        std::env::var("ALLDAYNAV_KILL_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(49);
    let mut next = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let mut seen: std::collections::BTreeMap<&str, std::collections::BTreeSet<String>> =
        Default::default();
    let (mut kills, mut rows_checked) = (std::collections::BTreeMap::<String, u32>::new(), 0usize);
    for point in 0..20 {
        let log = tmp.path().join(format!("run-{point}.log"));
        let mut run = spawn_run(l, &cfg, &out, &log);
        let pid = run.id();
        let delay = Duration::from_millis(1_500 + next() % 6_000);
        let t = Instant::now();
        while t.elapsed() < delay {
            if let Some(s) = run.try_wait().unwrap() {
                panic!(
                    "run ended ({s}) before kill {point}:\n{}",
                    std::fs::read_to_string(&log).unwrap()
                );
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let children = children_of(pid);
        let wanted = ["run", "explorer", "optimiser"][(next() % 3) as usize];
        let victim = children.iter().copied().find(|c| role_of(*c) == wanted);
        let (victim, killed) = match victim {
            Some(c) => (c, wanted),
            None => (pid, "run"),
        };
        let status = Command::new("kill").args(["-9", &victim.to_string()]).status().unwrap();
        assert!(status.success());
        *kills.entry(killed.to_string()).or_default() += 1;
        // `run` ends when a child dies (it stops the other); its children end when it dies.
        let t = Instant::now();
        while run.try_wait().unwrap().is_none() || !children.iter().all(|&c| ended(c)) {
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "kill {point} ({killed}): processes still running after 30 s"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }

        let lk = open(l).await;
        for (table, column) in ID_COLUMNS {
            let batches = lk.scan(table, None, &Scan::default().columns(&[column])).await.unwrap();
            let mut ids = Vec::new();
            for b in &batches {
                use arrow::array::AsArray;
                ids.extend(b.column(0).as_string::<i32>().iter().flatten().map(str::to_string));
            }
            let set: std::collections::BTreeSet<String> = ids.iter().cloned().collect();
            assert_eq!(ids.len(), set.len(), "kill {point} ({killed}): an id twice in `{table}`");
            let prior = seen.entry(table).or_default();
            let lost: Vec<&String> = prior.difference(&set).collect();
            assert!(lost.is_empty(), "kill {point} ({killed}): `{table}` lost {lost:?}");
            rows_checked += ids.len();
            *prior = set;
        }
        let mut ck: Vec<CheckpointRow> =
            lk.read(None, &Scan::default().filter("kind = 'policy'")).await.unwrap();
        ck.sort_by_key(|c| c.created_at.0);
        for w in ck.windows(2) {
            assert!(
                w[1].version > w[0].version,
                "kill {point} ({killed}): checkpoint versions {} then {}",
                w[0].version,
                w[1].version
            );
        }
    }
    let episodes = seen["episodes"].len();
    let checkpoints = seen["checkpoints"].len();
    eprintln!(
        "kill schedule: 20 kills survived ({kills:?}); {rows_checked} rows checked over 20 checks; duplicates 0, lost 0; {episodes} episodes and {checkpoints} checkpoints at the end"
    );
    assert!(episodes >= 2 && checkpoints >= 1, "the run made progress across the resumes");
}
