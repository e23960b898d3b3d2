//! `alldaynav bench-paper`: every method of [`PaperMethod`] as a lifelong run on every scene,
//! each on a lake of its own (the memory table is a lake's, so methods must not share one),
//! then the suite's report, and with `--results` the same report as a page of the docs.
#![allow(clippy::print_stdout)] // commands print their results

use std::path::{Path, PathBuf};
use std::time::Instant;

use alldaynav_jobs::lifelong::LifelongConfig;
use alldaynav_jobs::paper_suite::{PaperMethod, SuiteRun, SuiteSetup, write_suite_report};
use anyhow::{Context, Result, bail};
use clap::Args;

/// `alldaynav bench-paper`.
#[derive(Debug, Args)]
pub struct BenchPaperArgs {
    /// Scenes, comma-separated (S1..S5, large, dynamic).
    #[arg(long, value_delimiter = ',', default_value = "S1,S2,S3,S4,S5")]
    pub scenes: Vec<String>,
    /// Methods, comma-separated: alldaynav, no-memory, no-self-instruction, no-bc,
    /// pretrained, remembr, serl, map (default all).
    #[arg(long, value_delimiter = ',')]
    pub methods: Vec<String>,
    /// Explorer episodes per run.
    #[arg(long, default_value_t = 30)]
    pub episodes: u32,
    /// ... or at most this many minutes per run (whichever comes first).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Held-out instructions per evaluation (the paper's 100).
    #[arg(long)]
    pub eval_instructions: Option<u32>,
    /// The held-out set: `standard` (the 100) or `ambiguous` (the complex ambiguous ones,
    /// the paper's third hard case).
    #[arg(long, value_parser = crate::run_cmd::parse_instruction_set)]
    pub eval_set: Option<alldaynav_jobs::heldout::InstructionSet>,
    /// Held-out evaluation every this many minutes of a run (besides its start and end).
    #[arg(long)]
    pub eval_every: Option<f64>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Deterministic runs: each explorer waits for the updates its optimiser owes.
    #[arg(long)]
    pub lockstep: bool,
    /// A JSON file of `LifelongConfig` fields, the base of every method; the flags apply on
    /// top of it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The suite's folder: `lakes/<run>`, `runs/<run>` and the report. A run whose record
    /// (`runs/<run>/suite_run.json`) is there is not run again.
    #[arg(long, default_value = "out/paper")]
    pub root: PathBuf,
    /// Also write the report here as a page (e.g. docs/results.md), its plots beside it in
    /// a `results/` folder.
    #[arg(long)]
    pub results: Option<PathBuf>,
    #[arg(long, default_value = "scene-clip")]
    pub embedder: String,
    #[arg(long, default_value = "builtin")]
    pub vlm: String,
}

/// The CPU model and thread count, from /proc/cpuinfo where there is one.
fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let threads = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {threads} threads")
}

fn read_run(path: &Path) -> Result<SuiteRun> {
    serde_json::from_str(
        &std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| {
        format!("{}: not a suite run record (delete it to run that run again)", path.display())
    })
}

pub async fn bench_paper(args: BenchPaperArgs) -> Result<()> {
    let t0 = Instant::now();
    let mut base: LifelongConfig = match &args.config {
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("{}: not a LifelongConfig", p.display()))?,
        None => LifelongConfig::default(),
    };
    base.seed = args.seed.unwrap_or(base.seed);
    base.episodes = args.episodes;
    base.minutes = args.minutes.or(base.minutes);
    base.eval_instructions = args.eval_instructions.unwrap_or(base.eval_instructions);
    base.eval_set = args.eval_set.unwrap_or(base.eval_set);
    base.eval_every_minutes = args.eval_every.unwrap_or(base.eval_every_minutes);
    base.lockstep |= args.lockstep;
    base.check()?;
    let methods: Vec<PaperMethod> = if args.methods.is_empty() {
        PaperMethod::ALL.to_vec()
    } else {
        args.methods
            .iter()
            .map(|n| {
                PaperMethod::from_name(n).with_context(|| {
                    let known: Vec<&str> = PaperMethod::ALL.iter().map(|m| m.name()).collect();
                    format!("unknown method `{n}`; the methods are {}", known.join(", "))
                })
            })
            .collect::<Result<_>>()?
    };
    let mut scene_changes = std::collections::BTreeMap::new();
    for s in &args.scenes {
        let file = alldaynav_sim::scenes::load(s).with_context(|| format!("scene `{s}`"))?;
        if let Some(c) = alldaynav_jobs::paper_suite::first_change(&file) {
            scene_changes.insert(s.clone(), c);
            if u64::from(c) + 1 >= u64::from(args.episodes) {
                println!(
                    "note: {s} changes at episode {c}; with --episodes {} no run sees it recover (give more)",
                    args.episodes
                );
            }
        }
    }
    if args.scenes.is_empty() {
        bail!("--scenes is empty");
    }
    let mut runs = Vec::new();
    let total = methods.len() * args.scenes.len();
    for &m in &methods {
        for scene in &args.scenes {
            let mut config = m.configure(&base, scene);
            if let Some(&c) = scene_changes.get(scene) {
                config.eval_at_episodes = alldaynav_jobs::paper_suite::change_eval_points(c);
            }
            let out = args.root.join("runs").join(&config.run_id);
            let record = out.join("suite_run.json");
            if record.exists() {
                let r = read_run(&record)?;
                println!("{} ({}/{total}): done before, kept", config.run_id, runs.len() + 1);
                runs.push(r);
                continue;
            }
            let lake = args.root.join("lakes").join(&config.run_id);
            std::fs::create_dir_all(&lake)
                .with_context(|| format!("creating {}", lake.display()))?;
            println!(
                "{} ({}/{total}): {} on {scene}, lake {}",
                config.run_id,
                runs.len() + 1,
                m.description(),
                lake.display()
            );
            let r = crate::run_cmd::run_lifelong(
                &config,
                &lake.to_string_lossy(),
                &args.embedder,
                &args.vlm,
                &out,
            )
            .await
            .with_context(|| format!("run {} of the suite", config.run_id))?;
            let run = SuiteRun {
                method: m,
                scene: scene.clone(),
                run_id: config.run_id.clone(),
                wall_seconds: r.wall_seconds,
                tag: r.tag,
                evals: r.evals,
            };
            std::fs::write(&record, serde_json::to_string_pretty(&run)?)
                .with_context(|| format!("writing {}", record.display()))?;
            if let (Some(a), Some(b)) = (run.first(), run.last()) {
                println!(
                    "{}: SR (gt) {:.2} -> {:.2}, SR (reward) {:.2} -> {:.2} in {:.1} min",
                    run.run_id,
                    a.score.sr_gt,
                    b.score.sr_gt,
                    a.score.sr_reward,
                    b.score.sr_reward,
                    run.wall_seconds / 60.0
                );
            }
            runs.push(run);
        }
    }
    let setup = SuiteSetup {
        // The program's name, not the path it ran from.
        command: std::iter::once("alldaynav".to_string())
            .chain(std::env::args().skip(1))
            .collect::<Vec<_>>()
            .join(" "),
        scenes: args.scenes.clone(),
        methods,
        base: base.resolved(),
        wall_seconds: t0.elapsed().as_secs_f64(),
        machine: machine(),
        start_policy: {
            let dir = alldaynav_models::policy::SHIPPED_POLICY_DIR;
            let shipped = alldaynav_jobs::paper_suite::describe_policy(
                &alldaynav_models::repo_root().join(dir),
                dir,
            )?;
            match &base.cql.init_from {
                Some(x) => format!("{shipped}; the optimisers start from {x}"),
                None => shipped,
            }
        },
        scene_changes,
    };
    let md = write_suite_report(&runs, &setup, &args.root)?;
    println!("report: {}", args.root.join("report.md").display());
    if let Some(page) = &args.results {
        // Every page's plots share one `results/` folder beside it, named by scene; a suite on
        // another held-out set gets the set in the names, so it never overwrites the
        // standard suite's plots of the same scenes.
        let suffix = match base.eval_set {
            alldaynav_jobs::heldout::InstructionSet::Standard => String::new(),
            other => format!("-{}", other.name()),
        };
        let dir = page.parent().unwrap_or(Path::new(".")).join("results");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut linked = md;
        for s in &setup.scenes {
            for (prefix, ext) in
                [("curve", "png"), ("curve", "svg"), ("retrieval", "png"), ("retrieval", "svg")]
            {
                let name = format!("{prefix}_{s}.{ext}");
                let copy = format!("{prefix}_{s}{suffix}.{ext}");
                let from = args.root.join(&name);
                if from.exists() {
                    std::fs::copy(&from, dir.join(&copy))
                        .with_context(|| format!("copying {}", from.display()))?;
                }
                linked = linked.replace(&format!("]({name})"), &format!("](results/{copy})"));
            }
        }
        std::fs::write(page, linked).with_context(|| format!("writing {}", page.display()))?;
        println!("page: {}", page.display());
    }
    Ok(())
}
