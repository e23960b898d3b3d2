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
