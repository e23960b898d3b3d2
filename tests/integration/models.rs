//! The model roles through the CLI: training SceneClip, calibrating an embedder, and the
//! shipped weights doing their job on a scene they never saw.

use std::process::Command;

use alldaynav_models::{ImageTextEmbedder, SceneClipEmbedder, cosine};
use alldaynav_sim::{SimConfig, Simulator};
use image::RgbImage;
use rand::SeedableRng;

fn alldaynav(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_alldaynav")).args(args).output().unwrap()
}

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

#[test]
fn train_embedder_is_deterministic_and_loadable() {
    if !crate::have_minilm() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("cfg.json");
    std::fs::write(
        &cfg,
        r#"{"scenes": 1, "views_per_scene": 24, "holdout_scenes": 1,
            "holdout_views_per_scene": 10, "epochs": 1, "batch": 8, "warmup_steps": 1}"#,
    )
    .unwrap();
    let mut bytes = Vec::new();
    for run in ["a", "b"] {
        let out = tmp.path().join(run);
        let o = alldaynav(&[
            "train",
            "embedder",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        bytes.push(std::fs::read(out.join("model.safetensors")).unwrap());
        let training: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("training.json")).unwrap())
                .unwrap();
        // The resolved config is saved next to the result.
        assert_eq!(training["config"]["views_per_scene"], 24);
        assert_eq!(training["config"]["lr"], 2e-3);
        assert_eq!(training["summary"]["steps"], 3);
    }
    assert!(bytes[0] == bytes[1], "same seed, different weights");
    let e = SceneClipEmbedder::load(&tmp.path().join("a"), &candle_core::Device::Cpu).unwrap();
    assert_eq!(e.dim(), 256);

    // A config with a misspelt field is refused, naming the file.
    std::fs::write(&cfg, r#"{"epoch": 3}"#).unwrap();
    let o = alldaynav(&["train", "embedder", "--config", cfg.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("cfg.json") && stderr(&o).contains("unknown field `epoch`"),
        "{}",
        stderr(&o)
    );
}

fn render(sim: &Simulator, pose: [f32; 3]) -> RgbImage {
    let cam = &sim.config().camera;
    RgbImage::from_raw(cam.width, cam.height, sim.render_at(pose, false).0.rgb).unwrap()
}

/// The committed weights on S1 (an evaluation scene, never trained on): captions find their
/// views, and image similarity falls with distance from a goal view.
#[test]
fn shipped_scene_clip_grounds_captions_and_places() {
    if !crate::have_minilm() {
        return;
    }
    let e = SceneClipEmbedder::load(&SceneClipEmbedder::default_dir(), &candle_core::Device::Cpu)
        .expect("the shipped SceneClip weights load");
    let sim =
        Simulator::new(alldaynav_sim::scenes::load("S1").unwrap(), SimConfig::default()).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
    let views = alldaynav_jobs::embedder_train::render_views(&sim, 40, None, &mut rng);
    let cam = &sim.config().camera;
    let images: Vec<RgbImage> = views
        .iter()
        .map(|(v, _)| RgbImage::from_raw(cam.width, cam.height, v.rgb.clone()).unwrap())
        .collect();
    let refs: Vec<&RgbImage> = images.iter().collect();
    let img = e.embed_images(&refs).unwrap();
    let keys: Vec<String> = views.iter().map(|(v, _)| v.key.clone()).collect();
    let krefs: Vec<&str> = keys.iter().map(String::as_str).collect();
    let txt = e.embed_texts(&krefs).unwrap();
    let (r1, r5) = alldaynav_jobs::embedder_train::recall_at(
        &img,
        &txt,
        &keys,
        std::slice::from_ref(&(0..40)),
    );
    // Chance is 1/40 and 5/40.
    assert!(r1 > 0.15 && r5 > 0.45, "recall@1 {r1}, recall@5 {r5}");

    // Near a goal view versus far from it, over several goals.
    let (mut near, mut far) = (0.0, 0.0);
    let mut n = 0;
    for k in 0..sim.scene().objects.len() {
        let Some(v) = sim.viewpoint(k) else { continue };
        let goal = [v.x, v.y, v.yaw];
        let close = [v.x - 0.3 * v.yaw.cos(), v.y - 0.3 * v.yaw.sin(), v.yaw + 0.1];
        if !sim.grid().is_passable(close[0], close[1]) {
            continue;
        }
        let away = sim.random_pose(&mut rng);
        let em = e
            .embed_images(&[&render(&sim, goal), &render(&sim, close), &render(&sim, away)])
            .unwrap();
        near += cosine(&em[0], &em[1]);
        far += cosine(&em[0], &em[2]);
        n += 1;
        if n == 10 {
            break;
        }
    }
    assert!(n >= 5);
    let (near, far) = (near / n as f32, far / n as f32);
    assert!(near > far + 0.2, "near {near} far {far}");
}

#[test]
fn calibration_writes_its_report() {
    if !crate::have_minilm() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cal");
    let o = alldaynav(&["eval", "embedder", "--goals", "2", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("success   paper 0.75"), "{stdout}");
    for f in [
        "calibration.json",
        "pairs.csv",
        "report.md",
        "cosine_vs_distance.svg",
        "cosine_vs_heading.svg",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let cal: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("calibration.json")).unwrap())
            .unwrap();
    let t = &cal["thresholds"];
    for k in ["change", "duplicate", "success"] {
        let v = t[k].as_f64().unwrap();
        assert!((-1.0..=1.0).contains(&v), "{k} = {v}");
    }
    let pairs = std::fs::read_to_string(out.join("pairs.csv")).unwrap();
    assert!(pairs.lines().count() > 100);
}

#[test]
fn bad_model_specs_are_clear_errors() {
    let o = alldaynav(&["eval", "embedder", "--embedder", "clip:/nonexistent/clip-vit"]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("/nonexistent/clip-vit") && e.contains("no such folder"), "{e}");
    let o = alldaynav(&["bench", "embedder", "--embedder", "dino:/x"]);
    assert!(
        stderr(&o).contains("use scene-clip, scene-clip:DIR, clip:DIR or siglip:DIR"),
        "{}",
        stderr(&o)
    );
}

/// Expert episodes in S1, then the keyframe and memory jobs over them: every candidate is
/// one decision row, entries carry captions, and the same input gives the same memory.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn memory_build_over_a_simulator_run() {
    if !crate::have_minilm() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let mut memories = Vec::new();
    let mut decisions = Vec::new();
    for name in ["a", "b"] {
        let lake_dir = tmp.path().join(name);
        let lake = lake_dir.to_str().unwrap();
        crate::sim_expert_episodes(lake, "S1", 3, 4);
        // Lake b commits every decision on its own; a's batches must decide the same.
        let cfg = tmp.path().join("one-per-commit.json");
        std::fs::write(&cfg, r#"{"commit_every": 1}"#).unwrap();
        let mut args = vec!["--lake", lake, "memory", "build", "--run", "sim-expert"];
        if name == "b" {
            args.extend(["--config", cfg.to_str().unwrap()]);
        }
        let o = alldaynav(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        let out = String::from_utf8_lossy(&o.stdout).to_string();
        assert!(out.contains("memory holds"), "{out}");

        let lake =
            alldaynav_lake::Lake::open(lake, alldaynav_lake::LakeOptions::default()).await.unwrap();
        let scan = alldaynav_lake::Scan::default();
        let keyframes: Vec<alldaynav_schemas::KeyframeRow> = lake.read(None, &scan).await.unwrap();
        let events: Vec<alldaynav_schemas::MemoryEventRow> = lake.read(None, &scan).await.unwrap();
        let mut memory: Vec<alldaynav_schemas::MemoryRow> = lake.read(None, &scan).await.unwrap();
        assert!(!keyframes.is_empty());
        assert_eq!(events.len(), keyframes.len(), "one decision per candidate");
        let inserts = events.iter().filter(|e| e.kind == "insert").count();
        assert_eq!(inserts, memory.len());
        assert!(memory.len() >= 3, "{} entries", memory.len());
        for e in &events {
            assert!(
                ["insert", "replace", "skip_duplicate", "skip_worse"].contains(&e.kind.as_str())
            );
            if e.kind != "insert" {
                assert!(e.similarity.unwrap() > 0.7, "{e:?}");
                assert!(e.align_new.is_some() && e.align_old.is_some());
            }
            if e.kind == "replace" {
                assert!(e.align_new > e.align_old);
            }
        }
        let replaced: usize = memory.iter().map(|m| m.revision as usize).sum();
        assert_eq!(replaced, events.iter().filter(|e| e.kind == "replace").count());
        for m in &memory {
            assert!(!m.caption.is_empty() && m.caption.ends_with('.'), "{}", m.caption);
        }
        memory.sort_by(|a, b| a.entry_id.cmp(&b.entry_id));
        memories.push(
            memory
                .into_iter()
                .map(|m| (m.entry_id, m.caption, m.revision, m.source_obs_id, m.embedding))
                .collect::<Vec<_>>(),
        );
        let mut events = events;
        events.sort_by(|a, b| a.event_id.cmp(&b.event_id));
        for e in &mut events {
            e.memory_version = 0;
        }
        decisions.push(events);
    }
    assert_eq!(memories[0], memories[1], "same episodes, same memory, whatever the batch size");
    assert_eq!(decisions[0], decisions[1], "same decisions, whatever the batch size");

    // The ReMEmbR-style memory: every sampled frame a candidate and every candidate an entry.
    {
        let lake_dir = tmp.path().join("c");
        let lake = lake_dir.to_str().unwrap();
        crate::sim_expert_episodes(lake, "S1", 3, 4);
        let cfg = tmp.path().join("store-all.json");
        std::fs::write(&cfg, r#"{"dedup": false, "change_threshold": -1.0}"#).unwrap();
        let o = alldaynav(&[
            "--lake",
            lake,
            "memory",
            "build",
            "--run",
            "sim-expert",
            "--config",
            cfg.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let lake =
            alldaynav_lake::Lake::open(lake, alldaynav_lake::LakeOptions::default()).await.unwrap();
        let scan = alldaynav_lake::Scan::default();
        let keyframes: Vec<alldaynav_schemas::KeyframeRow> = lake.read(None, &scan).await.unwrap();
        let events: Vec<alldaynav_schemas::MemoryEventRow> = lake.read(None, &scan).await.unwrap();
        let memory: Vec<alldaynav_schemas::MemoryRow> = lake.read(None, &scan).await.unwrap();
        assert_eq!(events.len(), keyframes.len());
        assert!(events.iter().all(|e| e.kind == "insert" && e.similarity.is_none()));
        assert_eq!(memory.len(), events.len());
        assert!(memory.len() > memories[0].len(), "{} vs {}", memory.len(), memories[0].len());
        assert!(memory.iter().all(|m| !m.caption.is_empty() && m.revision == 0));
    }

    // Replay from the observation log alone, whole and up to an earlier lake version.
    let lake_a = tmp.path().join("a");
    let la = lake_a.to_str().unwrap();
    // A version in the middle of the build: just after its first memory commit, before that
    // batch's decisions were committed (the replay snaps back to the last whole batch).
    let mid = {
        let lake =
            alldaynav_lake::Lake::open(la, alldaynav_lake::LakeOptions::default()).await.unwrap();
        let lineage = lake.read_lineage(None).await.unwrap();
        let memory_commits: Vec<usize> = lineage
            .iter()
            .enumerate()
            .filter(|(_, l)| l.job == "memory_update" && l.table_name == "memory")
            .map(|(i, _)| i)
            .collect();
        assert!(memory_commits.len() >= 2, "{} memory commits", memory_commits.len());
        (memory_commits[1] + 2).to_string()
    };
    for until in [None, Some(mid.as_str())] {
        let scratch = tmp.path().join(format!("scratch-{}", until.unwrap_or("all")));
        let mut args = vec![
            "--lake",
            la,
            "memory",
            "replay",
            "--run",
            "sim-expert",
            "--scratch",
            scratch.to_str().unwrap(),
        ];
        if let Some(u) = until {
            args.extend(["--until", u]);
        }
        let o = alldaynav(&args);
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success() && out.contains("identical"), "{out}\n{}", stderr(&o));
    }
    // A replay with another VLM than the record's is refused, naming both.
    let o = alldaynav(&[
        "--lake",
        la,
        "memory",
        "replay",
        "--run",
        "sim-expert",
        "--vlm",
        "openai:http://127.0.0.1:9/v1",
    ]);
    assert!(stderr(&o).contains("builtin-vlm"), "{}", stderr(&o));
    // History of the first entry.
    let first = &memories[0][0].0;
    let o = alldaynav(&["--lake", la, "memory", "history", first]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && out.contains("insert"), "{out}");

    // The contact sheet: a PNG of numbered images and an SVG with the captions.
    let sheet = tmp.path().join("sheet/memory");
    let o = alldaynav(&["--lake", la, "memory", "show", "--out", sheet.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let png = image::open(sheet.with_extension("png")).unwrap();
    assert!(png.width() > 128 && png.height() > 96);
    let svg = std::fs::read_to_string(sheet.with_extension("svg")).unwrap();
    assert_eq!(svg.matches("<image ").count(), memories[0].len());
    assert!(
        svg.contains(&memories[0][0].1.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
    );

    // The ablation: no entry of an earlier episode is matched, so every episode starts with
    // an insert and nothing is replaced across episodes.
    let lake_c = tmp.path().join("c");
    let lc = lake_c.to_str().unwrap();
    crate::sim_expert_episodes(lc, "S1", 3, 4);
    // A corrupt frame in the log: rejected with its reason, and the job goes on.
    {
        let lake =
            alldaynav_lake::Lake::open(lc, alldaynav_lake::LakeOptions::default()).await.unwrap();
        let mut bad: Vec<alldaynav_schemas::ObservationRow> = lake
            .read(None, &alldaynav_lake::Scan::default().filter("step = 0").limit(1))
            .await
            .unwrap();
        bad[0].obs_id = "sim-expert-ep9999-s000".into();
        bad[0].episode_id = Some("sim-expert-ep9999".into());
        bad[0].image = b"not a jpeg".to_vec();
        lake.append(&bad, &alldaynav_lake::WriteContext::new("test", "test")).await.unwrap();
    }
    let o = alldaynav(&[
        "--lake",
        lc,
        "memory",
        "build",
        "--run",
        "sim-expert",
        "--no-cross-episode-memory",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lake =
        alldaynav_lake::Lake::open(lc, alldaynav_lake::LakeOptions::default()).await.unwrap();
    let events: Vec<alldaynav_schemas::MemoryEventRow> =
        lake.read(None, &alldaynav_lake::Scan::default()).await.unwrap();
    let episode =
        |id: &str| id.trim_start_matches("mem-").split("-s").next().unwrap_or("").to_string();
    for e in events.iter().filter(|e| e.kind != "insert" && e.kind != "reject") {
        let entry = e.entry_id.as_deref().unwrap();
        assert_eq!(episode(entry), episode(&e.obs_id), "{e:?} matched another episode's entry");
    }
    assert!(events.iter().filter(|e| e.kind == "insert").count() > memories[0].len());
    let rejected: Vec<_> = events.iter().filter(|e| e.kind == "reject").collect();
    assert_eq!(rejected.len(), 1);
    assert_eq!(rejected[0].obs_id, "sim-expert-ep9999-s000");
    assert!(
        rejected[0].reason.as_deref().unwrap().contains("does not decode"),
        "{:?}",
        rejected[0]
    );

    let o = alldaynav(&[
        "--lake",
        tmp.path().join("a").to_str().unwrap(),
        "memory",
        "build",
        "--run",
        "nope",
    ]);
    assert!(stderr(&o).contains("no run `nope`"), "{}", stderr(&o));
}

/// The ANN index on the memory table answers like the exact search.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn indexed_and_exact_nearest_entries_agree() {
    use rand::Rng;
    let tmp = tempfile::tempdir().unwrap();
    let lake =
        alldaynav_lake::Lake::create(tmp.path().join("l").to_str().unwrap(), Default::default())
            .await
            .unwrap();
    let dim = lake.schema_options().embedding_dim as usize;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let unit = |rng: &mut rand_chacha::ChaCha8Rng| {
        let mut v: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        alldaynav_models::l2_normalise(&mut v);
        v
    };
    let rows: Vec<alldaynav_schemas::MemoryRow> = (0..800)
        .map(|i| alldaynav_schemas::MemoryRow {
            entry_id: format!("mem-{i:04}"),
            image: vec![0xFF, 0xD8],
            image_format: "jpeg".into(),
            caption: format!("entry {i}"),
            timestamp: alldaynav_schemas::TimestampMicros(i),
            embedding: alldaynav_schemas::Embedding(unit(&mut rng)),
            caption_embedding: alldaynav_schemas::Embedding(unit(&mut rng)),
            pose_x: None,
            pose_y: None,
            pose_yaw: None,
            source_obs_id: format!("obs-{i}"),
            revision: 0,
        })
        .collect();
    let ctx = alldaynav_lake::WriteContext::new("test", "test");
    lake.append(&rows, &ctx).await.unwrap();
    lake.create_vector_index(
        "memory",
        "embedding",
        &alldaynav_lake::WriteContext::new("index", "test"),
    )
    .await
    .unwrap();
    let lineage = lake.read_lineage(None).await.unwrap();
    assert_eq!(lineage.last().unwrap().job, "index");

    let top = |batches: Vec<arrow_array::RecordBatch>| {
        let b = batches.into_iter().find(|b| b.num_rows() > 0).unwrap();
        let col = b.column_by_name("entry_id").unwrap();
        arrow_array::cast::AsArray::as_string::<i32>(col).value(0).to_string()
    };
    let mut agree = 0;
    for q in 0..40 {
        // Half are noisy copies of an entry (that entry must come back), half random.
        let query: Vec<f32> = if q % 2 == 0 {
            let noise = unit(&mut rng);
            let mut v: Vec<f32> =
                rows[q * 17].embedding.0.iter().zip(&noise).map(|(a, b)| a + 0.3 * b).collect();
            alldaynav_models::l2_normalise(&mut v);
            v
        } else {
            unit(&mut rng)
        };
        let exact =
            top(lake.nearest("memory", "embedding", &query, 1, None, false, None).await.unwrap());
        let indexed =
            top(lake.nearest("memory", "embedding", &query, 1, None, true, None).await.unwrap());
        if q % 2 == 0 {
            assert_eq!(exact, rows[q * 17].entry_id);
        }
        agree += (exact == indexed) as usize;
    }
    assert!(agree >= 38, "indexed and exact agree on {agree} of 40");
}

/// A VLM that cannot caption some frames (a server that errs on them), deterministically.
struct FlakyVlm(alldaynav_models::vlm::BuiltinVlm);

#[async_trait::async_trait]
impl alldaynav_models::vlm::Vlm for FlakyVlm {
    fn name(&self) -> &str {
        "flaky-builtin"
    }
    async fn caption(
        &self,
        frame: &alldaynav_models::vlm::VlmFrame,
    ) -> Result<String, alldaynav_models::ModelError> {
        let caption = self.0.caption(frame).await?;
        let odd = caption.bytes().map(u32::from).sum::<u32>() % 3 == 0;
        if odd {
            return Err(alldaynav_models::ModelError::Server {
                url: "http://flaky".into(),
                reason: "503 Service Unavailable".into(),
            });
        }
        Ok(caption)
    }
    async fn generate_instructions(
        &self,
        captions: &[String],
        n: usize,
    ) -> Result<Vec<alldaynav_models::vlm::VlmInstruction>, alldaynav_models::ModelError> {
        self.0.generate_instructions(captions, n).await
    }
    async fn select(
        &self,
        instruction: &str,
        entries: &[alldaynav_models::vlm::MemoryChoice],
        now_micros: i64,
    ) -> Result<alldaynav_models::vlm::Selection, alldaynav_models::ModelError> {
        self.0.select(instruction, entries, now_micros).await
    }
}

/// Deferred, batched captioning decides exactly as captioning every insert at once, also
/// when captions fail (each failed insert a `reject`, and later decisions never see it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deferred_captions_decide_like_immediate_ones() {
    if !crate::have_minilm() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let embedder =
        alldaynav_models::load_embedder("scene-clip", &candle_core::Device::Cpu).unwrap();
    let vlm = FlakyVlm(alldaynav_models::vlm::BuiltinVlm::new());
    let mut outcomes = Vec::new();
    for commit_every in [1, 64] {
        let dir = tmp.path().join(format!("c{commit_every}"));
        let lake = dir.to_str().unwrap();
        crate::sim_expert_episodes(lake, "S2", 2, 5);
        let lake =
            alldaynav_lake::Lake::open(lake, alldaynav_lake::LakeOptions::default()).await.unwrap();
        let cfg = alldaynav_jobs::MemoryConfig { commit_every, ..Default::default() };
        let s = alldaynav_jobs::MemoryBuildJob {
            lake: &lake,
            embedder: embedder.as_ref(),
            vlm: &vlm,
            cfg,
            max_decisions: None,
        }
        .run("sim-expert")
        .await
        .unwrap();
        assert!(s.rejects > 0 && s.inserts > 0, "{s:?}");
        let mut events: Vec<alldaynav_schemas::MemoryEventRow> =
            lake.read(None, &alldaynav_lake::Scan::default()).await.unwrap();
        events.sort_by(|a, b| a.event_id.cmp(&b.event_id));
        for e in &mut events {
            e.memory_version = 0;
        }
        let mut memory: Vec<alldaynav_schemas::MemoryRow> =
            lake.read(None, &alldaynav_lake::Scan::default()).await.unwrap();
        memory.sort_by(|a, b| a.entry_id.cmp(&b.entry_id));
        for r in events.iter().filter(|e| e.kind == "reject") {
            assert!(r.reason.as_deref().unwrap().contains("503"), "{r:?}");
            let id = format!("mem-{}", r.obs_id);
            assert!(memory.iter().all(|m| m.entry_id != id));
            assert!(events.iter().all(|e| e.entry_id.as_deref() != Some(id.as_str())));
        }
        assert!(memory.iter().all(|m| !m.caption.is_empty() && !m.caption_embedding.0.is_empty()));
        outcomes.push((events, memory));
    }
    assert_eq!(outcomes[0], outcomes[1]);
}
