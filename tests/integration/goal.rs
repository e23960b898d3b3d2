//! Self-instruction rounds, the hybrid goal and its fallbacks, `alldaynav goal`, and the
//! retrieval evaluation on held-out instructions.

use std::process::Command;

use alldaynav_jobs::gallery::{default_gallery_dir, load_gallery};
use alldaynav_jobs::goal::{
    FallbackReason, GoalConfig, GoalSource, HybridGoalRetriever, MemorySnapshot,
};
use alldaynav_lake::{Lake, LakeOptions, Scan, WriteContext};
use alldaynav_models::ModelError;
use alldaynav_models::vlm::{MemoryChoice, Selection, Vlm, VlmFrame, VlmInstruction};
use alldaynav_schemas::{Embedding, InstructionRow, LineageRow, MemoryRow, TimestampMicros};
use async_trait::async_trait;
use rand::SeedableRng;

fn alldaynav(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_alldaynav")).args(args).output().unwrap()
}

fn text(o: &std::process::Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// A selector that always answers the first (or the last) entry it is offered with a set
/// confidence: the retriever's fallback rules are what is under test here, not the selector.
struct FixedSelector(f32, bool);

#[async_trait]
impl Vlm for FixedSelector {
    fn name(&self) -> &str {
        "fixed"
    }
    async fn caption(&self, _: &VlmFrame) -> Result<String, ModelError> {
        Ok("a room".into())
    }
    async fn generate_instructions(
        &self,
        _: &[String],
        _: usize,
    ) -> Result<Vec<VlmInstruction>, ModelError> {
        Ok(Vec::new())
    }
    async fn select(
        &self,
        _: &str,
        choices: &[MemoryChoice],
        _: i64,
    ) -> Result<Selection, ModelError> {
        let index = if self.1 { choices.len() - 1 } else { 0 };
        Ok(Selection { index, confidence: self.0 })
    }
}

fn entry(i: usize) -> MemoryRow {
    let mut e = vec![0.0f32; alldaynav_schemas::DEFAULT_EMBEDDING_DIM as usize];
    let n = e.len();
    e[i % n] = 1.0;
    MemoryRow {
        entry_id: format!("m-{i:03}"),
        image: vec![0xFF, 0xD8],
        image_format: "jpeg".into(),
        caption: format!("A kitchen with a white sink, view {i}."),
        timestamp: TimestampMicros(i as i64 * 1_000_000),
        embedding: Embedding(e.clone()),
        caption_embedding: Embedding(e),
        pose_x: Some(1.0),
        pose_y: Some(2.0),
        pose_yaw: Some(0.5),
        source_obs_id: format!("obs-{i}"),
        revision: 0,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hybrid_goal_falls_back_as_the_paper_says() {
    if !crate::have_minilm() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let lake =
        Lake::create(tmp.path().join("l").to_str().unwrap(), LakeOptions::default()).await.unwrap();
    let embedder =
        alldaynav_models::load_embedder("scene-clip", &candle_core::Device::Cpu).unwrap();
    let loaded = load_gallery(&lake, &default_gallery_dir(), embedder.as_ref()).await.unwrap();
    assert_eq!(loaded as u64, lake.count_rows("gallery", None).await.unwrap());
    // Loading again is an upsert: nothing doubles.
    load_gallery(&lake, &default_gallery_dir(), embedder.as_ref()).await.unwrap();
    assert_eq!(loaded as u64, lake.count_rows("gallery", None).await.unwrap());

    let (sure, unsure) = (FixedSelector(0.9, false), FixedSelector(0.5, false));
    let config = GoalConfig::default();
    let r_sure =
        HybridGoalRetriever { lake: &lake, vlm: &sure, embedder: embedder.as_ref(), config };
    let r_unsure =
        HybridGoalRetriever { lake: &lake, vlm: &unsure, embedder: embedder.as_ref(), config };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);

    // Empty memory: always the gallery, and the gallery image shows what was asked for.
    let empty = MemorySnapshot::default();
    let g = r_sure.choose("go to the red sofa", &empty, 0, &mut rng).await.unwrap();
    assert_eq!(
        (g.source, g.fallback_reason),
        (GoalSource::Gallery, Some(FallbackReason::EmptyMemory))
    );
    assert!(g.goal_id.starts_with("gallery-"), "{}", g.goal_id);
    assert!(image::load_from_memory(&g.image).is_ok());

    // 10 entries: the gallery with probability 1 - 10/20 = 0.5.
    let ctx = WriteContext::new("test", "test");
    lake.append(&(0..10).map(entry).collect::<Vec<_>>(), &ctx).await.unwrap();
    let memory = MemorySnapshot::read(&lake, None).await.unwrap();
    assert_eq!(memory.entries.len(), 10);
    let mut sparse = 0;
    for _ in 0..200 {
        let g = r_sure.choose("go to the sink", &memory, 0, &mut rng).await.unwrap();
        match g.fallback_reason {
            Some(FallbackReason::SparseMemory) => sparse += 1,
            None => assert_eq!(
                (g.source, g.goal_id.as_str(), g.confidence),
                (GoalSource::Memory, "m-000", Some(0.9))
            ),
            other => panic!("unexpected fallback {other:?}"),
        }
    }
    assert!((70..130).contains(&sparse), "{sparse} of 200 sparse fallbacks, expected about 100");

    // 20 entries: never sparse; an unsure choice falls back and keeps what it chose.
    lake.append(&(10..20).map(entry).collect::<Vec<_>>(), &ctx).await.unwrap();
    let memory = MemorySnapshot::read(&lake, None).await.unwrap();
    for _ in 0..20 {
        let g = r_sure.choose("go to the sink", &memory, 0, &mut rng).await.unwrap();
        assert_eq!(g.source, GoalSource::Memory);
        assert_eq!(g.pose, Some([1.0, 2.0, 0.5]));
        let g = r_unsure.choose("go to the sink", &memory, 0, &mut rng).await.unwrap();
        assert_eq!(g.source, GoalSource::Gallery);
        assert_eq!(g.fallback_reason, Some(FallbackReason::LowConfidence));
        assert_eq!((g.confidence, g.memory_choice.as_deref()), (Some(0.5), Some("m-000")));
    }

    // ReMEmbR-style retrieval: the VLM is offered only the 3 entries whose caption embedding
    // is nearest the instruction's, nearest first (this selector takes the last offered).
    let q = embedder.embed_texts(&["go to the sink"]).unwrap().remove(0);
    let mut order: Vec<usize> = (0..20).collect();
    // Entry i's caption embedding is the unit vector e_i, so its score is q[i].
    order.sort_by(|&a, &b| q[b].total_cmp(&q[a]).then(a.cmp(&b)));
    let last = FixedSelector(0.9, true);
    let top3 = HybridGoalRetriever {
        lake: &lake,
        vlm: &last,
        embedder: embedder.as_ref(),
        config: GoalConfig { caption_top_k: Some(3), ..config },
    };
    let g = top3.choose("go to the sink", &memory, 0, &mut rng).await.unwrap();
    assert_eq!(g.source, GoalSource::Memory);
    assert_eq!(g.goal_id, format!("m-{:03}", order[2]));
    let all = HybridGoalRetriever { lake: &lake, vlm: &last, embedder: embedder.as_ref(), config };
    let g = all.choose("go to the sink", &memory, 0, &mut rng).await.unwrap();
    assert_eq!(g.goal_id, "m-019", "without top-k every entry is offered, in table order");
}

#[test]
fn self_instruction_goal_and_retrieval_eval_over_a_built_memory() {
    if !crate::have_minilm() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let lake_dir = tmp.path().join("lake");
    let lake = lake_dir.to_str().unwrap();
    crate::sim_expert_episodes(lake, "S1", 4, 2);
    let o = alldaynav(&["--lake", lake, "memory", "build", "--run", "sim-expert"]);
    assert!(o.status.success(), "{}", text(&o));

    // No round yet: one is due.
    let o = alldaynav(&["--lake", lake, "instruct", "--run", "sim-expert"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("round 1:"), "{}", text(&o));
    // Three episodes later, memory unchanged: not due.
    let o = alldaynav(&["--lake", lake, "instruct", "--run", "sim-expert", "--episode", "3"]);
    assert!(text(&o).contains("no round due"), "{}", text(&o));
    // Ten episodes after the first round: due (the schedule is resumed from the lake).
    let o = alldaynav(&["--lake", lake, "instruct", "--run", "sim-expert", "--episode", "10"]);
    assert!(text(&o).contains("round 2:"), "{}", text(&o));

    let (rows, lineage, memory_versions) =
        tokio::runtime::Runtime::new().unwrap().block_on(async {
            let l = Lake::open(lake, LakeOptions::default()).await.unwrap();
            let rows: Vec<InstructionRow> = l.read(None, &Scan::default()).await.unwrap();
            let lineage: Vec<LineageRow> = l.read_lineage(None).await.unwrap();
            let versions: Vec<u64> =
                l.versions("memory").await.unwrap().iter().map(|v| v.version).collect();
            (rows, lineage, versions)
        });
    for round in [1, 2] {
        let r: Vec<&InstructionRow> = rows.iter().filter(|r| r.round == round).collect();
        assert!(r.len() >= 25 && r.len() <= 50, "round {round}: {} instructions", r.len());
        for cat in ["object", "functional", "spatial", "compositional", "temporal"] {
            assert!(r.iter().any(|i| i.category == cat), "round {round} has no {cat}");
        }
        assert!(
            r.iter().all(|i| !i.held_out && memory_versions.contains(&(i.memory_version as u64)))
        );
    }
    let rounds: Vec<&LineageRow> = lineage.iter().filter(|l| l.job == "self_instruction").collect();
    assert_eq!(rounds.len(), 2);
    assert!(rounds.iter().all(|l| l.reads.iter().any(|r| r.starts_with("memory@"))));

    // The goal command: a gallery item or a memory entry, its image written.
    let out = tmp.path().join("goal");
    let o = alldaynav(&[
        "--lake",
        lake,
        "goal",
        "I need to wash my hands",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("goal:") && t.contains("confidence:") && t.contains("image:"), "{t}");
    let img = std::fs::read(out.with_extension("jpg")).unwrap();
    assert!(image::load_from_memory(&img).is_ok());

    // The retrieval evaluation on S1's held-out set against this small memory.
    let report = tmp.path().join("retrieval");
    let o = alldaynav(&[
        "--lake",
        lake,
        "eval",
        "retrieval",
        "--scene",
        "S1",
        "--run",
        "sim-expert",
        "--out",
        report.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("results.json")).unwrap())
            .unwrap();
    assert_eq!(results["outcomes"].as_array().unwrap().len(), 100);
    assert_eq!(results["by_category"].as_object().unwrap().len(), 5);
    let bins = results["reliability"].as_array().unwrap();
    let counted: u64 = bins.iter().map(|b| b["count"].as_u64().unwrap()).sum();
    assert_eq!(counted, 100);
    for f in ["report.md", "outcomes.csv", "fallback_vs_memory.svg", "reliability.svg"] {
        assert!(report.join(f).is_file(), "{f} missing");
    }
    // A missing held-out run is a clear error.
    let o = alldaynav(&["--lake", lake, "eval", "retrieval", "--scene", "S1", "--run", "nope"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("run `nope` has no frames"), "{}", text(&o));
}

/// `alldaynav explore`: self-instruction rounds, hybrid goals recorded on every episode row,
/// the memory growing online; the same seed gives the same lake content.
#[test]
fn explore_records_instructions_and_goals_deterministically() {
    if !crate::have_minilm() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let mut runs = Vec::new();
    for name in ["a", "b"] {
        let lake = tmp.path().join(name);
        let lake = lake.to_str().unwrap();
        let o = alldaynav(&[
            "--lake",
            lake,
            "explore",
            "--scene",
            "S1",
            "--episodes",
            "12",
            "--seed",
            "4",
        ]);
        assert!(o.status.success(), "{}", text(&o));
        assert!(text(&o).contains("12 episodes"), "{}", text(&o));
        let rt = tokio::runtime::Runtime::new().unwrap();
        runs.push(rt.block_on(async {
            let l = Lake::open(lake, LakeOptions::default()).await.unwrap();
            let mut eps: Vec<alldaynav_schemas::EpisodeRow> =
                l.read(None, &Scan::default()).await.unwrap();
            eps.sort_by_key(|e| e.index);
            let mut ins: Vec<InstructionRow> = l.read(None, &Scan::default()).await.unwrap();
            ins.sort_by(|a, b| a.instruction_id.cmp(&b.instruction_id));
            // Wall-clock columns aside, the lake content must match.
            ins.iter_mut().for_each(|i| i.created_at = TimestampMicros(0));
            let mut mem: Vec<MemoryRow> = l.read(None, &Scan::default()).await.unwrap();
            mem.sort_by(|a, b| a.entry_id.cmp(&b.entry_id));
            (eps, ins, mem)
        }));
    }
    let (eps, ins, mem) = &runs[0];
    assert_eq!(runs[0], runs[1], "same seed, same episodes, instructions and memory");
    assert_eq!(eps.len(), 12);
    assert!(!mem.is_empty());
    assert_eq!(eps[0].goal_source, "exploration", "no memory, no instructions yet");
    assert!(eps.iter().any(|e| e.goal_source == "memory"));
    for e in eps.iter().filter(|e| e.goal_source != "exploration") {
        let id = e.instruction_id.as_deref().unwrap();
        let row = ins.iter().find(|i| i.instruction_id == id).expect("instruction in the lake");
        assert_eq!(row.text, e.instruction);
        match (e.goal_source.as_str(), e.fallback_reason.as_deref()) {
            // Below 0.6 only for an instruction about the robot's own past, which no
            // gallery image can show.
            ("memory", None) => assert!(
                e.confidence.unwrap() >= 0.6
                    || alldaynav_models::vlm::refers_to_own_past(&e.instruction),
                "{e:?}"
            ),
            ("gallery", Some("low_confidence")) => assert!(e.confidence.unwrap() < 0.6, "{e:?}"),
            ("gallery", Some("sparse_memory" | "empty_memory")) => assert!(e.confidence.is_none()),
            other => panic!("unexpected goal record {other:?}"),
        }
        if e.goal_source == "memory" {
            assert!(mem.iter().any(|m| m.entry_id == e.goal_id) || e.goal_id.starts_with("mem-"));
        } else {
            assert!(e.goal_id.starts_with("gallery-"), "{e:?}");
        }
    }
    let rounds: std::collections::BTreeSet<i64> = ins.iter().map(|i| i.round).collect();
    assert!(rounds.len() >= 2, "rounds {rounds:?}");
    // The memory is one place's: exploring another scene in the same lake is refused, naming
    // the scene and run the memory came from, and leaves the lake as it was.
    let lake = tmp.path().join("a");
    let lake = lake.to_str().unwrap();
    let o = alldaynav(&["--lake", lake, "explore", "--scene", "S2", "--episodes", "2"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("memory holds keyframes of scene S1"), "{}", text(&o));
    assert!(text(&o).contains("explore S2 in another lake"), "{}", text(&o));
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (n_eps, n_mem) = rt.block_on(async {
        let l = Lake::open(lake, LakeOptions::default()).await.unwrap();
        (l.count_rows("episodes", None).await.unwrap(), l.count_rows("memory", None).await.unwrap())
    });
    assert_eq!((n_eps as usize, n_mem as usize), (eps.len(), mem.len()));
}

/// The explicit-map baseline: the explorer grounds instructions in an object map of its own
/// frames (goal = the best view of the matched object), never in the memory; the map the
/// held-out evaluation rebuilds from the lake names the same views.
#[test]
fn the_map_baseline_grounds_instructions_in_its_object_map() {
    if !crate::have_minilm() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let lake = tmp.path().join("lake");
    let lake = lake.to_str().unwrap();
    let cfg = tmp.path().join("map.json");
    std::fs::write(&cfg, r#"{"object_map": {}}"#).unwrap();
    let o = alldaynav(&[
        "--lake",
        lake,
        "explore",
        "--scene",
        "S1",
        "--episodes",
        "12",
        "--seed",
        "4",
        "--run",
        "m",
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let l = Lake::open(lake, LakeOptions::default()).await.unwrap();
        let eps: Vec<alldaynav_schemas::EpisodeRow> = l.read(None, &Scan::default()).await.unwrap();
        let obs: Vec<alldaynav_schemas::ObservationRow> =
            l.read(None, &Scan::default()).await.unwrap();
        assert!(eps.iter().all(|e| e.goal_source != "memory"), "the map replaces the memory");
        let map_goals: Vec<_> = eps.iter().filter(|e| e.goal_source == "map").collect();
        assert!(
            !map_goals.is_empty(),
            "{:?}",
            eps.iter().map(|e| &e.goal_source).collect::<Vec<_>>()
        );
        for e in &map_goals {
            let view = obs.iter().find(|o| o.obs_id == e.goal_id).expect("the goal is a frame");
            assert!(view.step >= 0 && view.episode_id.as_deref() < Some(e.episode_id.as_str()));
            assert!(e.confidence.unwrap() >= 0.3, "{e:?}");
        }
        let file = alldaynav_sim::scenes::load("S1").unwrap();
        let sim = alldaynav_sim::Simulator::new(file, alldaynav_sim::SimConfig::default()).unwrap();
        let cfg = alldaynav_jobs::object_map::ObjectMapConfig::default();
        let map =
            alldaynav_jobs::object_map::ObjectMap::from_run(&l, "m", &sim, cfg).await.unwrap();
        assert!(map.objects.len() >= 3 && !map.occupancy.is_empty());
        for o in map.objects.values() {
            assert!(obs.iter().any(|f| f.obs_id == o.view_obs_id), "{o:?}");
        }
    });
}
