//! The workspace's integration suite: one binary, deterministic, on temporary lakes.
#![allow(clippy::print_stderr)] // tests say on stderr why an optional check was skipped

mod bad_input;
mod bridge;
mod cli;
mod export;
mod goal;
mod ingest;
mod lake_api;
mod lake_damage;
mod lifelong;
mod models;
mod pretrain;
mod rl;
mod s3;
mod sample;
mod sim;
mod sql;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use alldaynav_jobs::{SampleLakeConfig, SampleLakeJob};
use alldaynav_lake::{Lake, LakeOptions};

/// Repository root.
pub fn repo_root() -> PathBuf {
    // Run time first (see alldaynav_models::repo_root).
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
        .join("../..")
        .canonicalize()
        .expect("repo root")
}

/// Records `episodes` expert episodes of `scene` (seeded) into the lake at `lake` through the
/// CLI, as run `sim-expert`.
pub fn sim_expert_episodes(lake: &str, scene: &str, episodes: u32, seed: u64) {
    let (n, seed) = (episodes.to_string(), seed.to_string());
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_alldaynav"))
        .args([
            "--lake",
            lake,
            "sim",
            "episodes",
            "--scene",
            scene,
            "--episodes",
            &n,
            "--seed",
            &seed,
        ])
        .output()
        .expect("run alldaynav");
    assert!(o.status.success(), "sim episodes: {}", String::from_utf8_lossy(&o.stderr));
}

/// MiniLM is fetched by scripts/setup.sh; without it the model tests skip (or fail under CI).
pub fn have_minilm() -> bool {
    let ok = alldaynav_models::MiniLm::default_dir().join("model.safetensors").is_file();
    if !ok {
        assert!(!required(), "all-MiniLM-L6-v2 missing: run scripts/setup.sh");
        eprintln!("skipped: all-MiniLM-L6-v2 not fetched (scripts/setup.sh)");
    }
    ok
}

/// Whether a missing optional tool must fail the test (CI) rather than skip it.
pub fn required() -> bool {
    std::env::var_os("CI").is_some() || std::env::var_os("ALLDAYNAV_REQUIRE_ALL").is_some()
}

/// Builds the sample lake at `dir` with the default configuration.
pub async fn build_sample(dir: &Path, seed: u64) -> Lake {
    let lake =
        Lake::create(dir.to_str().unwrap(), LakeOptions::default()).await.expect("create lake");
    SampleLakeJob::new(SampleLakeConfig { seed, ..Default::default() })
        .run(&lake, &dir.join("checkpoints"))
        .await
        .expect("sample lake job");
    lake
}

/// A sample lake built once per test process (read-only use only).
pub fn shared_sample() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &DIR.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("sample");
        let p = path.clone();
        std::thread::spawn(move || {
            tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .unwrap()
                .block_on(async { build_sample(&p, 7).await });
        })
        .join()
        .unwrap();
        (tmp, path)
    })
    .1
}

/// Copies a folder tree (to work on a copy of the shared sample).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}
