//! The paper's evaluation on our scenes (`alldaynav bench-paper`): every method and ablation
//! as a lifelong run per scene, each scored on the scene's held-out instructions as it runs
//! ([`crate::nav_eval::HeldOutNavJob`]), and one report of tables and curves generated from
//! the runs, so that no figure is typed by hand.
//!
//! What each method changes in a [`LifelongConfig`] is [`PaperMethod::configure`], the whole
//! of it; everything else (budget, seeds, evaluation protocol) is the same for all of them.
//! The runs themselves are started by the CLI (they are processes); this module holds the
//! methods, the record of a finished run ([`SuiteRun`], saved next to its report so that an
//! interrupted suite resumes) and the report.

use std::collections::BTreeMap;
use std::path::Path;

use alldaynav_queries::plot::{LinePlot, Series};
use serde::{Deserialize, Serialize};

use crate::JobError;
use crate::files::{io_error, write_text};
use crate::heldout::InstructionSet;
use crate::lifelong::{EvalPoint, LifelongConfig};

/// A method of the suite: ours, an ablation of ours, or a baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PaperMethod {
    /// AllDayNav as configured: curated cross-episode memory, self-instruction, CQL + BC.
    Alldaynav,
    /// Ablation: memory starts empty each episode (dedup within the episode only; goals are
    /// grounded in an empty memory, so they come from the gallery).
    NoMemory,
    /// Ablation: no self-instruction; each episode's goal is a random object's view.
    NoSelfInstruction,
    /// Ablation: CQL without the behaviour-cloning term (`bc_weight` 0).
    NoBc,
    /// Baseline: the pretrained policy with no online learning (the explorer alone).
    Pretrained,
    /// Baseline: a ReMEmbR-style memory (every sampled frame captioned and stored, no dedup
    /// or replacement; the VLM chooses among the top 5 entries by caption embedding) with
    /// our RL.
    Remembr,
    /// Baseline: an RL learner in the style of SERL in place of CQL + BC: SAC with twin
    /// critics and a learned temperature, half of each batch from the agent's own
    /// successful episodes ([`crate::cql::Learner::Sac`]).
    Serl,
    /// Baseline: an explicit-map memory (an occupancy grid and an object map built from the
    /// agent's frames; goals chosen by matching the instruction to the mapped objects'
    /// labels, [`crate::object_map`]) with our RL.
    Map,
}

impl PaperMethod {
    pub const ALL: [Self; 8] = [
        Self::Alldaynav,
        Self::NoMemory,
        Self::NoSelfInstruction,
        Self::NoBc,
        Self::Pretrained,
        Self::Remembr,
        Self::Serl,
        Self::Map,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Alldaynav => "alldaynav",
            Self::NoMemory => "no-memory",
            Self::NoSelfInstruction => "no-self-instruction",
            Self::NoBc => "no-bc",
            Self::Pretrained => "pretrained",
            Self::Remembr => "remembr",
            Self::Serl => "serl",
            Self::Map => "map",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// ours | ablation | baseline
    pub fn kind(self) -> &'static str {
        match self {
            Self::Alldaynav => "ours",
            Self::NoMemory | Self::NoSelfInstruction | Self::NoBc => "ablation",
            Self::Pretrained | Self::Remembr | Self::Serl | Self::Map => "baseline",
        }
    }

    pub fn description(self) -> &'static str {
        match self {
            Self::Alldaynav => "curated cross-episode memory, self-instruction, CQL + BC",
            Self::NoMemory => "memory emptied each episode (goals from the gallery)",
            Self::NoSelfInstruction => "random goal sampling instead of self-instruction",
            Self::NoBc => "CQL without behaviour cloning",
            Self::Pretrained => "pretrained policy, no online learning",
            Self::Remembr => "every captioned frame stored, top-5 caption retrieval, our RL",
            Self::Serl => "SAC (twin critics, learned temperature), half of each batch successful",
            Self::Map => "occupancy and object map, instruction matched to object labels, our RL",
        }
    }

    /// The lifelong config of this method on `scene`, from the suite's `base`: run id
    /// `paper-<method>-<scene>` (`-ambiguous` appended when evaluated on that set, so a
    /// suite folder never keeps a run scored on the other set), the method's changes, then
    /// resolved.
    pub fn configure(self, base: &LifelongConfig, scene: &str) -> LifelongConfig {
        let mut c = base.clone();
        c.scene = scene.to_string();
        c.run_id = match base.eval_set {
            InstructionSet::Standard => format!("paper-{}-{scene}", self.name()),
            InstructionSet::Ambiguous => format!("paper-{}-{scene}-ambiguous", self.name()),
        };
        c.method = self.name().to_string();
        match self {
            Self::Alldaynav => {}
            Self::NoMemory => c.explore.memory.clear_each_episode = true,
            Self::NoSelfInstruction => c.explore.self_instruction = false,
            Self::NoBc => c.cql.bc_weight = 0.0,
            Self::Pretrained => c.learn = false,
            Self::Remembr => {
                c.explore.memory.dedup = false;
                // Every sampled frame is a candidate (1 - cos is never below -1).
                c.explore.memory.change_threshold = -1.0;
                c.explore.goal.caption_top_k = Some(5);
            }
            Self::Serl => {
                c.cql.learner = crate::cql::Learner::Sac;
                c.cql.success_share = 0.5;
            }
            Self::Map => {
                c.explore.object_map = Some(crate::object_map::ObjectMapConfig::default());
            }
        }
        c.resolved()
    }
}

/// A finished run of the suite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteRun {
    pub method: PaperMethod,
    pub scene: String,
    pub run_id: String,
    pub wall_seconds: f64,
    /// The lake tag the run's data ends at.
    pub tag: String,
    /// Held-out evaluations in time order: before anything ran, while it ran, at the end.
    pub evals: Vec<EvalPoint>,
}

impl SuiteRun {
    pub fn first(&self) -> Option<&EvalPoint> {
        self.evals.first()
    }

    pub fn last(&self) -> Option<&EvalPoint> {
        self.evals.last()
    }
}

/// What the report says about how it was made.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SuiteSetup {
    /// The command line that made it.
    pub command: String,
    pub scenes: Vec<String>,
    pub methods: Vec<PaperMethod>,
    /// The resolved base config every method started from (before its changes).
    pub base: LifelongConfig,
    pub wall_seconds: f64,
    /// The machine, in words (CPU model and threads).
    pub machine: String,
    /// The policy every run starts from, in words (folder, size and FNV-1a hash of its
    /// weights), so a report says which checkpoint it measured.
    pub start_policy: String,
    /// Scenes that change during a run (the dynamic scene), and the first episode changed.
    pub scene_changes: BTreeMap<String, u32>,
}

/// `NAME (N bytes of weights, FNV-1a 0x...)` for the policy folder `dir`.
pub fn describe_policy(dir: &Path, name: &str) -> Result<String, JobError> {
    let path = dir.join("model.safetensors");
    let bytes = std::fs::read(&path).map_err(|e| io_error(&path, e))?;
    let h = bytes
        .iter()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
    Ok(format!("{name} ({} bytes of weights, FNV-1a {h:#018x})", bytes.len()))
}

/// The first episode a scene's events change (none for a static scene).
pub fn first_change(file: &alldaynav_sim::scene::SceneFile) -> Option<u32> {
    file.events.iter().map(|e| e.after_episode).min()
}

/// Extra evaluation points of a run on a scene that changes at episode `change`: once the
/// episode before it is complete (the scene still as it was) and once the first changed one
/// is (right after); the run's last evaluation is the recovered one.
pub fn change_eval_points(change: u32) -> Vec<u64> {
    vec![u64::from(change.saturating_sub(1)), u64::from(change) + 1]
}

/// One figure of an evaluation, as a plot's y value.
type Measure = fn(&EvalPoint) -> f64;

fn mean(xs: impl IntoIterator<Item = f64>) -> f64 {
    let (s, n) = xs.into_iter().fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 { f64::NAN } else { s / n as f64 }
}

fn fmt(x: f64, digits: usize) -> String {
    if x.is_nan() { "-".into() } else { format!("{x:.digits$}") }
}

/// Writes the suite's report to `out`: `report.md`, `runs.csv` (every held-out evaluation of
/// every run), a learning-curve plot per scene (SVG and PNG) and `setup.json`. Returns the
/// markdown, whose image links are relative to `out`.
pub fn write_suite_report(
    runs: &[SuiteRun],
    setup: &SuiteSetup,
    out: &Path,
) -> Result<String, JobError> {
    std::fs::create_dir_all(out).map_err(|e| io_error(out, e))?;
    write_text(&out.join("setup.json"), &serde_json::to_string_pretty(setup)?)?;
    let mut csv = String::from(
        "method,kind,scene,run_id,minutes,episodes,policy_version,checkpoint,instructions,sr_gt,sr_reward,sr_retrieval_aware,retrieval_accuracy,spl,mean_length\n",
    );
    for r in runs {
        for e in &r.evals {
            let s = &e.score;
            csv.push_str(&format!(
                "{},{},{},{},{:.2},{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.2}\n",
                r.method.name(),
                r.method.kind(),
                r.scene,
                r.run_id,
                e.minutes,
                e.episodes,
                e.policy_version,
                s.checkpoint,
                s.episodes,
                s.sr_gt,
                s.sr_reward,
                s.sr_retrieval_aware,
                s.retrieval_accuracy,
                s.spl,
                s.mean_length
            ));
        }
    }
    write_text(&out.join("runs.csv"), &csv)?;

    let by: BTreeMap<(PaperMethod, &str), &SuiteRun> =
        runs.iter().map(|r| ((r.method, r.scene.as_str()), r)).collect();
    let last = |m: PaperMethod, s: &str| by.get(&(m, s)).and_then(|r| r.last());
    let over_scenes = |m: PaperMethod, f: &dyn Fn(&EvalPoint) -> f64| {
        mean(setup.scenes.iter().filter_map(|s| last(m, s)).map(f))
    };

    let mut md = String::new();
    md.push_str("# Results: the paper's evaluation on our scenes\n\n");
    md.push_str(
        "Generated by `alldaynav bench-paper` from the runs below; do not edit by hand, run the \
         command again.\n\n",
    );
    md.push_str(&format!("- Command: `{}`\n", setup.command));
    md.push_str(&format!("- Machine: {}\n", setup.machine));
    md.push_str(&format!("- Every run starts from: {}\n", setup.start_policy));
    md.push_str(&format!(
        "- Wall time: {:.1} min for this invocation; the {} runs took {:.1} min between them \
         (runs recorded by an earlier invocation are kept, not run again)\n",
        setup.wall_seconds / 60.0,
        runs.len(),
        runs.iter().map(|r| r.wall_seconds).sum::<f64>() / 60.0
    ));
    let b = &setup.base;
    md.push_str(&format!(
        "- Budget per run: {}{}; one CQL + BC update of {} gradient steps per {} environment \
         steps; {} mode\n",
        if b.episodes == u32::MAX {
            "no episode limit".into()
        } else {
            format!("{} episodes", b.episodes)
        },
        b.minutes.map_or(String::new(), |m| format!(", at most {m} min")),
        b.steps_per_update,
        b.update_every,
        if b.lockstep { "lock-step (deterministic)" } else { "asynchronous (the paper's)" }
    ));
    md.push_str(&format!(
        "- Held-out protocol: the first {} of each scene's {}, fixed \
         starts, {}-step cap; evaluated before the run{} at the end{}. SR (gt): \
         stopped with the goal region in view by ground truth; SR (reward): stopped with \
         the embedder's similarity to the goal image >= {} (the paper's definition); SPL from \
         the ground-truth successes.\n\n",
        b.eval_instructions,
        match b.eval_set {
            InstructionSet::Standard => {
                "100 held-out instructions (in category order: up to 20 they are all object \
                 instructions)"
            }
            InstructionSet::Ambiguous => {
                "complex ambiguous instructions (`data_samples/heldout/ambiguous`, the kinds \
                 interleaved)"
            }
        },
        b.explore.max_steps,
        if b.eval_every_minutes > 0.0 {
            format!(", every {} min and", b.eval_every_minutes)
        } else {
            " and".to_string()
        },
        if setup.scene_changes.is_empty() {
            String::new()
        } else {
            // The points of `change_eval_points`, where the explorer waits to be scored.
            let at: Vec<String> = setup
                .scene_changes
                .iter()
                .map(|(scene, &c)| {
                    let p = change_eval_points(c);
                    format!("{scene} also with {} and {} episodes complete", p[0], p[1])
                })
                .collect();
            format!("; {} (the explorer waits at each until it is scored)", at.join(", "))
        },
        b.explore.reward.success_similarity
    ));

    md.push_str("## Methods\n\n| method | kind | what changes |\n|---|---|---|\n");
    for m in &setup.methods {
        md.push_str(&format!("| {} | {} | {} |\n", m.name(), m.kind(), m.description()));
    }

    md.push_str("\n## Final performance (last held-out evaluation of each run)\n\n");
    md.push_str("SR by ground truth per scene, then means over the scenes.\n\n| method |");
    for s in &setup.scenes {
        md.push_str(&format!(" {s} |"));
    }
    md.push_str(" mean SR (gt) | mean SR (reward) | mean SPL | mean length |\n|---|");
    md.push_str(&"---|".repeat(setup.scenes.len() + 4));
    md.push('\n');
    for &m in &setup.methods {
        md.push_str(&format!("| {} |", m.name()));
        for s in &setup.scenes {
            md.push_str(&format!(
                " {} |",
                last(m, s).map_or("-".into(), |e| fmt(e.score.sr_gt as f64, 2))
            ));
        }
        md.push_str(&format!(
            " {} | {} | {} | {} |\n",
            fmt(over_scenes(m, &|e| e.score.sr_gt as f64), 3),
            fmt(over_scenes(m, &|e| e.score.sr_reward as f64), 3),
            fmt(over_scenes(m, &|e| e.score.spl as f64), 3),
            fmt(over_scenes(m, &|e| e.score.mean_length as f64), 1)
        ));
    }

    md.push_str("\n## Start against end (means over the scenes)\n\n");
    md.push_str(
        "| method | SR (gt) start | SR (gt) end | SR (reward) start | SR (reward) end | policy versions | episodes |\n|---|---|---|---|---|---|---|\n",
    );
    for &m in &setup.methods {
        let at = |f: &dyn Fn(&SuiteRun) -> Option<f64>| {
            mean(setup.scenes.iter().filter_map(|s| by.get(&(m, s.as_str()))).filter_map(|r| f(r)))
        };
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            m.name(),
            fmt(at(&|r| r.first().map(|e| e.score.sr_gt as f64)), 3),
            fmt(at(&|r| r.last().map(|e| e.score.sr_gt as f64)), 3),
            fmt(at(&|r| r.first().map(|e| e.score.sr_reward as f64)), 3),
            fmt(at(&|r| r.last().map(|e| e.score.sr_reward as f64)), 3),
            fmt(at(&|r| r.last().map(|e| e.policy_version as f64)), 1),
            fmt(at(&|r| r.last().map(|e| e.episodes as f64)), 1),
        ));
    }

    md.push_str("\n## Retrieval-aware success (means over the scenes, last evaluation)\n\n");
    md.push_str(
        "Retrieval-aware SR also needs the retrieved goal to be right by ground truth.\n\n| method | SR (gt) | retrieval-aware SR | retrieval accuracy |\n|---|---|---|---|\n",
    );
    for &m in &setup.methods {
        md.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            m.name(),
            fmt(over_scenes(m, &|e| e.score.sr_gt as f64), 3),
            fmt(over_scenes(m, &|e| e.score.sr_retrieval_aware as f64), 3),
            fmt(over_scenes(m, &|e| e.score.retrieval_accuracy as f64), 3)
        ));
    }

    md.push_str(
        "\n## Learning curves (held-out SR by ground truth, and retrieval accuracy, against minutes)\n\n",
    );
    for s in &setup.scenes {
        let curves: [(&str, &str, Measure); 2] = [
            ("curve", "held-out SR (ground truth)", |e| e.score.sr_gt as f64),
            ("retrieval", "retrieval accuracy", |e| e.score.retrieval_accuracy as f64),
        ];
        for (prefix, what, value) in curves {
            let series: Vec<Series> = setup
                .methods
                .iter()
                .filter_map(|&m| by.get(&(m, s.as_str())))
                .map(|r| Series {
                    name: r.method.name().into(),
                    points: r.evals.iter().map(|e| (e.minutes, value(e))).collect(),
                })
                .collect();
            if series.is_empty() {
                continue;
            }
            let plot = LinePlot {
                title: format!("{s}: {what}"),
                x_label: "minutes".into(),
                y_label: what.into(),
                y_range: Some((0.0, 1.0)),
                series,
            };
            let name = format!("{prefix}_{s}");
            crate::lifelong::write_plot(out, &name, &plot)?;
            md.push_str(&format!("![{s}: {what}]({name}.png)\n\n"));
        }
    }

    for (scene, &change) in &setup.scene_changes {
        md.push_str(&format!(
            "## {scene}: before the change, right after it, recovered\n\n\
             The scene changes from episode {change} on. SR by ground truth (SR by the reward \
             model in brackets) and retrieval accuracy (scored against the scene as it is then: \
             the memory must replace what moved) of the last evaluation scored before the \
             change, the first scored after it and the run's last; `ep` is the episode whose \
             scene was scored.\n\n\
             | method | before | right after | recovered |\n|---|---|---|---|\n"
        ));
        let cell = |e: Option<&EvalPoint>| {
            e.map_or("not reached".into(), |e| {
                format!(
                    "SR {:.2} ({:.2}), retrieval {:.2} [ep {}]",
                    e.score.sr_gt,
                    e.score.sr_reward,
                    e.score.retrieval_accuracy,
                    e.score.scene_episode
                )
            })
        };
        for &m in &setup.methods {
            let Some(r) = by.get(&(m, scene.as_str())) else { continue };
            let before = r.evals.iter().rev().find(|e| e.score.scene_episode < change);
            let after = r.evals.iter().find(|e| e.score.scene_episode >= change);
            let end = r.last().filter(|e| e.score.scene_episode >= change);
            md.push_str(&format!(
                "| {} | {} | {} | {} |\n",
                m.name(),
                cell(before),
                cell(after),
                cell(end)
            ));
        }
        md.push('\n');
    }

    md.push_str("## Every run\n\n");
    md.push_str(
        "| method | scene | episodes | policy version | SR (gt) | SR (reward) | retrieval-aware SR | retrieval accuracy | SPL | length | wall (min) | lake tag |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for &m in &setup.methods {
        for s in &setup.scenes {
            let Some(r) = by.get(&(m, s.as_str())) else { continue };
            let Some(e) = r.last() else { continue };
            let x = &e.score;
            md.push_str(&format!(
                "| {} | {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.3} | {:.1} | {:.1} | `{}` |\n",
                m.name(),
                s,
                e.episodes,
                e.policy_version,
                x.sr_gt,
                x.sr_reward,
                x.sr_retrieval_aware,
                x.retrieval_accuracy,
                x.spl,
                x.mean_length,
                r.wall_seconds / 60.0,
                r.tag
            ));
        }
    }
    md.push_str(
        "\nEach run's own report (held-out and online curves, memory growth, exploration \
         heatmaps) is in `runs/<run_id>/` of the suite's folder, and its lake in \
         `lakes/<run_id>/`; `runs.csv` has every evaluation.\n",
    );
    write_text(&out.join("report.md"), &md)?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nav_eval::NavScore;

    fn point(minutes: f64, sr: f32) -> EvalPoint {
        EvalPoint {
            minutes,
            episodes: (minutes * 3.0) as u64,
            policy_version: minutes as i64,
            score: NavScore {
                checkpoint: format!("c{minutes}"),
                episodes: 10,
                sr_reward: sr / 2.0,
                sr_gt: sr,
                sr_retrieval_aware: sr / 4.0,
                retrieval_accuracy: 0.5,
                spl: sr / 3.0,
                mean_length: 100.0,
                seconds: 1.0,
                scene_episode: minutes as u32,
            },
            policy_alone: None,
        }
    }

    #[test]
    fn every_method_changes_only_what_it_names() {
        let base = LifelongConfig::default();
        let ours = PaperMethod::Alldaynav.configure(&base, "S2");
        assert_eq!(ours.run_id, "paper-alldaynav-S2");
        assert_eq!(ours.explore.scene, "S2");
        let ambiguous = LifelongConfig { eval_set: InstructionSet::Ambiguous, ..base.clone() };
        let on_ambiguous = PaperMethod::Alldaynav.configure(&ambiguous, "S2");
        assert_eq!(on_ambiguous.run_id, "paper-alldaynav-S2-ambiguous");
        assert_eq!(on_ambiguous.eval_set, InstructionSet::Ambiguous);
        for m in PaperMethod::ALL {
            assert_eq!(PaperMethod::from_name(m.name()), Some(m));
            let mut c = m.configure(&base, "S2");
            assert_eq!(c.method, m.name());
            // Undo the method's change: what is left must be ours.
            match m {
                PaperMethod::Alldaynav => {}
                PaperMethod::NoMemory => {
                    assert!(c.explore.memory.clear_each_episode);
                    c.explore.memory.clear_each_episode = false;
                }
                PaperMethod::NoSelfInstruction => {
                    assert!(!c.explore.self_instruction);
                    c.explore.self_instruction = true;
                }
                PaperMethod::NoBc => {
                    assert_eq!(c.cql.bc_weight, 0.0);
                    c.cql.bc_weight = ours.cql.bc_weight;
                }
                PaperMethod::Pretrained => {
                    assert!(!c.learn);
                    c.learn = true;
                }
                PaperMethod::Remembr => {
                    assert!(!c.explore.memory.dedup);
                    assert_eq!(c.explore.goal.caption_top_k, Some(5));
                    c.explore.memory = ours.explore.memory.clone();
                    c.explore.goal = ours.explore.goal;
                }
                PaperMethod::Serl => {
                    assert_eq!(c.cql.learner, crate::cql::Learner::Sac);
                    assert_eq!(c.cql.success_share, 0.5);
                    c.cql.learner = ours.cql.learner;
                    c.cql.success_share = ours.cql.success_share;
                }
                PaperMethod::Map => {
                    assert!(c.explore.object_map.is_some());
                    c.explore.object_map = None;
                }
            }
            c.run_id = ours.run_id.clone();
            c.explore.run_id = ours.explore.run_id.clone();
            c.cql.run_id = ours.cql.run_id.clone();
            c.cql.runs = ours.cql.runs.clone();
            c.method = ours.method.clone();
            assert_eq!(c, ours, "{}", m.name());
        }
        assert!(ours.cql.bc_weight > 0.0 && ours.learn && ours.explore.self_instruction);
    }

    #[test]
    fn the_report_is_computed_from_the_runs() {
        let runs: Vec<SuiteRun> =
            [(PaperMethod::Alldaynav, 0.2f32, 0.6f32), (PaperMethod::NoBc, 0.1, 0.3)]
                .iter()
                .flat_map(|&(m, a, b)| {
                    ["S1", "S2"].map(|s| SuiteRun {
                        method: m,
                        scene: s.into(),
                        run_id: format!("paper-{}-{s}", m.name()),
                        wall_seconds: 60.0,
                        tag: "t".into(),
                        evals: vec![point(0.0, a), point(5.0, if s == "S1" { b } else { a })],
                    })
                })
                .collect();
        let setup = SuiteSetup {
            command: "alldaynav bench-paper".into(),
            scenes: vec!["S1".into(), "S2".into()],
            methods: vec![PaperMethod::Alldaynav, PaperMethod::NoBc],
            base: LifelongConfig::default(),
            wall_seconds: 240.0,
            machine: "test".into(),
            start_policy: "p".into(),
            scene_changes: BTreeMap::from([("S2".to_string(), 3)]),
        };
        let dir = tempfile::tempdir().unwrap();
        let md = write_suite_report(&runs, &setup, dir.path()).unwrap();
        // Ours: S1 ends at 0.6, S2 at 0.2, mean 0.4; no-bc: 0.3 and 0.1, mean 0.2.
        assert!(md.contains("| alldaynav | 0.60 | 0.20 | 0.400 | 0.200 | 0.133 | 100.0 |"), "{md}");
        assert!(md.contains("| no-bc | 0.30 | 0.10 | 0.200 | 0.100 | 0.067 | 100.0 |"), "{md}");
        // Start 0.2 on both scenes, end mean 0.4.
        assert!(md.contains("| alldaynav | 0.200 | 0.400 | 0.100 | 0.200 | 5.0 | 15.0 |"), "{md}");
        assert!(md.contains("| alldaynav | 0.400 | 0.100 | 0.500 |"), "{md}");
        assert!(md.contains("4.0 min for this invocation; the 4 runs took 4.0 min"), "{md}");
        assert!(
            md.contains("at the end; S2 also with 2 and 4 episodes complete (the explorer waits"),
            "{md}"
        );
        // S2 "changes" at episode 3 here: scored at episodes 0 and 5 (the test's minutes).
        assert!(
            md.contains(
                "| alldaynav | SR 0.20 (0.10), retrieval 0.50 [ep 0] | SR 0.20 (0.10), retrieval 0.50 [ep 5] | SR 0.20 (0.10), retrieval 0.50 [ep 5] |"
            ),
            "{md}"
        );
        for f in [
            "report.md",
            "runs.csv",
            "setup.json",
            "curve_S1.png",
            "curve_S2.svg",
            "retrieval_S1.png",
        ] {
            assert!(dir.path().join(f).exists(), "{f}");
        }
        let csv = std::fs::read_to_string(dir.path().join("runs.csv")).unwrap();
        assert_eq!(csv.lines().count(), 1 + 8);
    }
}
