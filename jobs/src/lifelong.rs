//! The lifelong loop of the paper's Algorithm 1: an **explorer** and an **optimiser**, two
//! processes that share only the lake.
//!
//! - The explorer is [`ExploreJob`](crate::explore::ExploreJob) with
//!   [`Actor::Learning`](crate::explore::Actor::Learning): self-instruction, hybrid goal, the
//!   policy's walk with online rewards, observations, transitions and memory to the lake;
//!   before each episode it takes up the optimiser's newest policy checkpoint.
//! - The optimiser is [`OptimiserJob`]: it watches the explorer's completed episodes (an
//!   episode is complete when its `episodes` row is in); each `update_every` environment
//!   steps owe one update of `steps_per_update` CQL + BC gradient steps. A round pays what is
//!   owed (at most `max_updates_per_round` updates; an optimiser that falls behind trains on
//!   the newest data rather than queueing) as one [`CqlJob`] on the lake snapshot of that
//!   moment, restricted to episodes up to the newest complete one, continuing the critic,
//!   target, policy and both optimisers of its last checkpoint; the checkpoints it writes are
//!   what the explorer picks up.
//! - Both resume from the lake: killed at any moment and restarted, the explorer goes on from
//!   the episode after the last one begun, the optimiser from its last checkpoint. Nothing
//!   committed is lost; an episode cut off keeps its rows and gets no `episodes` row.
//! - **Lock-step** (`lockstep: true`) makes a run deterministic: the explorer waits before an
//!   episode until the optimiser has paid every update owed so far, so which checkpoint acts
//!   in which episode no longer depends on timing. Asynchronous (the paper's) by default.
//!
//! [`write_lifelong_report`] turns a run's tables into the report folder.

use std::path::{Path, PathBuf};
use std::time::Duration;

use alldaynav_lake::{Lake, Scan};
use alldaynav_queries::plot::{LinePlot, Series};
use alldaynav_schemas::EpisodeRow;
use candle_core::Device;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::JobError;
use crate::cql::{CqlConfig, CqlJob, OnlineRound};
use crate::explore::ExploreConfig;
use crate::files::{io_error, write_text};
use crate::nav_eval::NavScore;

/// Every setting of a lifelong run: the loop's own, and the explorer's, optimiser's and
/// evaluation's (their seeds and run ids are derived from this one's by [`Self::resolved`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LifelongConfig {
    /// The explorer's run id; the optimiser's checkpoints are run `<run_id>-optimiser`.
    pub run_id: String,
    /// The `method` column of the run's held-out `evaluations` rows (`bench-paper` names
    /// its methods and ablations here).
    pub method: String,
    /// `false` runs the explorer alone: the pretrained policy walks every episode and no
    /// optimiser trains it (the "no online learning" baseline). Memory, self-instruction and
    /// rewards run as usual.
    pub learn: bool,
    /// The policy the explorer and the held-out evaluations walk with, and the optimiser
    /// trains: `vla` by the paper's CQL + BC (`cql`), `nav` by hindsight BC (`nav_online`).
    pub policy: crate::walker::WalkingPolicy,
    /// The feature policy's folder that `policy: nav` walks with (`None`: the shipped
    /// `data_samples/models/nav-policy`). A run continued after a hindsight round
    /// (`scripts/recipes/hindsight-rounds.sh`) names the round's checkpoint here.
    pub nav_policy: Option<std::path::PathBuf>,
    pub scene: String,
    /// The root seed.
    pub seed: u64,
    /// The explorer stops after this many episodes in all (resumed ones counted).
    pub episodes: u32,
    /// ... or once this many minutes have passed (whichever comes first).
    pub minutes: Option<f64>,
    /// One update is owed per this many environment steps (the paper's 100).
    pub update_every: u64,
    /// Gradient steps per update.
    pub steps_per_update: u64,
    /// Updates one optimiser round pays at most; the rest are dropped (logged).
    pub max_updates_per_round: u64,
    pub lockstep: bool,
    /// How often the processes look at the lake, seconds.
    pub poll_seconds: f64,
    /// Held-out evaluation of the current checkpoint every this many minutes (0: only at the
    /// start and the end).
    pub eval_every_minutes: f64,
    /// Held-out instructions per evaluation (the paper's 100).
    pub eval_instructions: u32,
    /// Which held-out set the evaluations draw them from (the standard 100, or the complex
    /// ambiguous instructions of the paper's hard cases).
    pub eval_set: crate::heldout::InstructionSet,
    /// Also evaluate once the explorer has completed each of these numbers of episodes
    /// (`bench-paper` puts points either side of the dynamic scene's change here); the
    /// explorer waits at each until it is scored (`explore::EvaluationHolds`).
    pub eval_at_episodes: Vec<u64>,
    /// Each evaluation point also walks the same instructions to ground-truth goal images
    /// (`nav_eval::GoalImages::GroundTruth`): the policy alone, beside the run's own
    /// retrieved goals, so the curve separates what memory contributes from what the policy
    /// does.
    pub eval_policy_alone: bool,
    /// Rate of the online exponential moving averages of SR, SPL and length.
    pub ema_rate: f64,
    pub explore: ExploreConfig,
    pub cql: CqlConfig,
    /// The feature policy's online learner (`policy: nav`): relabelling, the replay, the
    /// trainer of its rounds.
    pub nav_online: alldaynav_nav::online::NavOnlineConfig,
}

impl Default for LifelongConfig {
    fn default() -> Self {
        Self {
            run_id: "lifelong-S1".into(),
            method: "lifelong".into(),
            learn: true,
            policy: crate::walker::WalkingPolicy::Vla,
            nav_policy: None,
            scene: "S1".into(),
            seed: 1,
            episodes: 200,
            minutes: None,
            update_every: 100,
            steps_per_update: 20,
            max_updates_per_round: 3,
            lockstep: false,
            poll_seconds: 1.0,
            eval_every_minutes: 10.0,
            eval_instructions: 100,
            eval_set: crate::heldout::InstructionSet::Standard,
            eval_at_episodes: Vec::new(),
            eval_policy_alone: false,
            ema_rate: 0.05,
            explore: ExploreConfig::default(),
            cql: CqlConfig::default(),
            nav_online: alldaynav_nav::online::NavOnlineConfig::default(),
        }
    }
}

impl LifelongConfig {
    pub fn optimiser_run(&self) -> String {
        format!("{}-optimiser", self.run_id)
    }

    /// The config with the parts' shared fields filled in from the loop's: scene, run ids,
    /// seeds (derived from the root seed), the episode target, and the optimiser's data (the
    /// explorer's run) and checkpoint rhythm (one per update).
    pub fn resolved(&self) -> Self {
        let mut c = self.clone();
        c.explore.scene = c.scene.clone();
        c.explore.run_id = c.run_id.clone();
        c.explore.seed = c.seed;
        c.explore.episodes = c.episodes;
        c.cql.run_id = c.optimiser_run();
        c.cql.runs = vec![c.run_id.clone()];
        c.cql.seed = c.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xC41;
        c.cql.checkpoint_every = c.steps_per_update.max(1);
        c.cql.steps = 0;
        c.cql.from.clear();
        c
    }

    pub fn check(&self) -> Result<(), JobError> {
        if self.update_every == 0 || self.steps_per_update == 0 || self.max_updates_per_round == 0 {
            return Err(JobError::Config(
                "lifelong: update_every, steps_per_update and max_updates_per_round must be at least 1"
                    .into(),
            ));
        }
        if self.minutes.is_some_and(|m| m <= 0.0)
            || self.poll_seconds.is_nan()
            || self.poll_seconds <= 0.0
        {
            return Err(JobError::Config(
                "lifelong: minutes and poll_seconds must be positive".into(),
            ));
        }
        Ok(())
    }

    pub fn poll(&self) -> Duration {
        Duration::from_secs_f64(self.poll_seconds)
    }
}

/// The data boundary the explorer has reached: its newest complete episode and the updates
/// owed for the steps up to it.
#[derive(Debug, Clone, PartialEq)]
pub struct Boundary {
    pub last_episode: String,
    pub env_steps: u64,
    pub updates: u64,
}

/// The explorer run's boundary in the lake as it is now (`None` before its first episode).
pub async fn boundary(
    lake: &Lake,
    run_id: &str,
    update_every: u64,
) -> Result<Option<Boundary>, JobError> {
    let esc = alldaynav_lake::sql_string(run_id);
    let eps = lake
        .scan(
            "episodes",
            None,
            &Scan::default().filter(format!("run_id = {esc}")).columns(&["episode_id"]),
        )
        .await?;
    use arrow_array::cast::AsArray;
    let last = eps
        .iter()
        .flat_map(|b| b.column(0).as_string::<i32>().iter().flatten().map(str::to_string))
        .max();
    let Some(last) = last else { return Ok(None) };
    let filter = format!("run_id = {esc} AND episode_id <= {}", alldaynav_lake::sql_string(&last));
    let env_steps = lake.count_rows_where("transitions", None, &filter).await?;
    Ok(Some(Boundary { last_episode: last, env_steps, updates: env_steps / update_every.max(1) }))
}

/// What an optimiser process did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct OptimiserSummary {
    pub rounds: u64,
    pub updates_paid: u64,
    pub updates_dropped: u64,
    pub gradient_steps: u64,
    pub last_checkpoint: Option<String>,
}

/// The optimiser process.
pub struct OptimiserJob {
    /// A resolved config ([`LifelongConfig::resolved`]).
    pub config: LifelongConfig,
    pub files: PathBuf,
    pub path_prefix: String,
    pub shipped_policy: PathBuf,
    pub device: Device,
    /// Stop once this file exists and nothing is owed.
    pub stop_file: Option<PathBuf>,
    /// Stop after this many rounds (tests).
    pub max_rounds: Option<u64>,
}

impl OptimiserJob {
    pub async fn run(&self, lake: &Lake) -> Result<OptimiserSummary, JobError> {
        let cfg = &self.config;
        cfg.check()?;
        let run = cfg.optimiser_run();
        // Held to the end: a second optimiser would publish the same checkpoint ids.
        let _lease = lake
            .lease_run_within(
                &cfg.run_id,
                alldaynav_lake::WriterRole::Optimiser,
                alldaynav_lake::LEASE_PATIENCE,
            )
            .await?;
        let mut summary = OptimiserSummary::default();
        // The feature policy's replay, made (or read) before the first boundary is read, so
        // that the first round trains on every episode complete by then.
        let replay = match cfg.policy {
            crate::walker::WalkingPolicy::Nav => Some(self.nav_replay()?),
            crate::walker::WalkingPolicy::Vla => None,
        };
        loop {
            let last = crate::checkpoints::latest_policy_checkpoint(lake, &run).await?;
            let (paid, steps) = last.as_ref().map_or((0, 0), |r| {
                (crate::checkpoints::round_updates(&r.metrics_json), r.train_step as u64)
            });
            let at = boundary(lake, &cfg.run_id, cfg.update_every).await?;
            let owed = at.as_ref().map_or(0, |b| b.updates.saturating_sub(paid));
            if owed == 0 {
                let stop = self.stop_file.as_ref().is_some_and(|f| f.exists())
                    || self.max_rounds.is_some_and(|m| summary.rounds >= m);
                if stop {
                    return Ok(summary);
                }
                tokio::time::sleep(cfg.poll()).await;
                continue;
            }
            let b = at.expect("owed > 0 needs a boundary");
            let cap = match cfg.policy {
                crate::walker::WalkingPolicy::Vla => cfg.max_updates_per_round,
                crate::walker::WalkingPolicy::Nav => cfg.nav_online.max_updates_per_round,
            };
            let pay = owed.min(cap);
            if pay < owed {
                info!(owed, pay, "optimiser: behind the explorer; dropping the oldest updates");
            }
            let round = OnlineRound {
                last_episode: b.last_episode.clone(),
                updates: b.updates,
                env_steps: b.env_steps,
            };
            if let Some(replay) = &replay {
                let steps_now = pay * cfg.steps_per_update;
                let id =
                    self.nav_round(lake, last.as_ref(), replay, round, steps, steps_now).await?;
                summary.rounds += 1;
                summary.updates_paid += pay;
                summary.updates_dropped += owed - pay;
                summary.gradient_steps += steps_now;
                summary.last_checkpoint = Some(id);
                continue;
            }
            let snap = lake.snapshot().await?;
            let mut cql = cfg.cql.clone();
            cql.from = snap.lake_version.to_string();
            cql.steps = steps + pay * cfg.steps_per_update;
            let job = CqlJob {
                config: cql,
                files: self.files.clone(),
                path_prefix: self.path_prefix.clone(),
                shipped_policy: self.shipped_policy.clone(),
                device: self.device.clone(),
                stop_after: None,
                round: Some(round),
            };
            let s = job.run(lake).await?;
            info!(
                round = summary.rounds,
                episode = %b.last_episode,
                steps = s.steps,
                checkpoint = %s.policy_checkpoint,
                "optimiser: published"
            );
            summary.rounds += 1;
            summary.updates_paid += pay;
            summary.updates_dropped += owed - pay;
            summary.gradient_steps += s.steps - s.resumed_from_step;
            summary.last_checkpoint = Some(s.policy_checkpoint);
        }
    }
}

impl OptimiserJob {
    /// The feature policy's replay, kept beside the run's checkpoints
    /// (`<files>/<optimiser run>-replay`).
    fn nav_replay(&self) -> Result<alldaynav_nav::online::Replay, JobError> {
        let encoder = alldaynav_models::nav::NavEncoder::load(
            &alldaynav_models::nav::NavEncoder::default_dir(),
            &self.device,
        )?;
        let dir = self.files.join(format!("{}-replay", self.config.optimiser_run()));
        Ok(alldaynav_nav::online::Replay::load_or_generate(
            &dir,
            &encoder,
            &self.config.nav_online.replay,
        )?)
    }

    /// One round of the feature policy's online learner: `steps_now` gradient steps from
    /// the last checkpoint (the starting policy before the first), published as the
    /// checkpoint folder `<files>/<optimiser run>-sNNNNNN` and its `checkpoints` row.
    async fn nav_round(
        &self,
        lake: &Lake,
        last: Option<&alldaynav_schemas::CheckpointRow>,
        replay: &alldaynav_nav::online::Replay,
        round: OnlineRound,
        steps_before: u64,
        steps_now: u64,
    ) -> Result<String, JobError> {
        let cfg = &self.config;
        let run = cfg.optimiser_run();
        let init = match last {
            Some(r) => crate::checkpoints::checkpoint_file(&self.files, &self.path_prefix, &r.path),
            None => {
                cfg.nav_policy.clone().unwrap_or_else(alldaynav_models::nav::NavPolicy::default_dir)
            }
        };
        let step = steps_before + steps_now;
        let id = format!("{run}-s{step:06}");
        let outcome = alldaynav_nav::online::train_round(alldaynav_nav::online::Round {
            lake,
            config: &cfg.nav_online,
            replay,
            run_id: &cfg.run_id,
            through_episode: &round.last_episode,
            init: &init,
            out: self.files.join(&id),
            steps: steps_now,
            seed: cfg.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step,
        })
        .await?;
        // The versions after the round: its own `hindsight` and `features` commits, and
        // `transitions` as far as the explorer has got (the round read only the episodes
        // through `round.last_episode`, which its `metrics_json.round` records).
        let snap = lake.snapshot().await?;
        let tables = ["transitions", "hindsight", "features"];
        let trained_from = tables
            .iter()
            .filter_map(|t| snap.versions.get(*t).map(|v| format!("{t}@{v}")))
            .collect();
        let row = alldaynav_schemas::CheckpointRow {
            checkpoint_id: id.clone(),
            run_id: run.clone(),
            kind: "policy".into(),
            version: last.map_or(1, |r| r.version + 1),
            path: format!("{}{id}", self.path_prefix),
            trained_from,
            train_step: step as i64,
            metrics_json: serde_json::to_string(&serde_json::json!({
                "nav_policy": true,
                "round": round,
                "outcome": outcome,
            }))?,
            created_at: alldaynav_lake::now_micros(),
        };
        lake.append(
            &[row],
            &alldaynav_lake::WriteContext::new("nav_online", &run)
                .reading(&snap, &tables)
                .with_params(&cfg.nav_online),
        )
        .await?;
        info!(checkpoint = %id, steps = steps_now, hindsight_steps = outcome.hindsight_steps, "optimiser: published a feature-policy checkpoint");
        Ok(id)
    }
}

/// Whether an evaluation is due now that `completed` episodes are complete, given the
/// points still ahead (`eval_at_episodes`, sorted); points reached are dropped, so several
/// passed at once make one evaluation.
pub fn episode_point_due(ahead: &mut Vec<u64>, completed: u64) -> bool {
    let due = ahead.first().is_some_and(|&n| completed >= n);
    ahead.retain(|&n| n > completed);
    due
}

/// One held-out evaluation during a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalPoint {
    pub minutes: f64,
    /// Explorer episodes complete at the time.
    pub episodes: u64,
    pub policy_version: i64,
    pub score: NavScore,
    /// The same instructions walked to ground-truth goal images (the policy alone), when
    /// the run evaluates that ([`LifelongConfig::eval_policy_alone`]).
    #[serde(default)]
    pub policy_alone: Option<NavScore>,
}

/// Online EMA of (success, SPL, length) over a run's episodes in index order.
pub fn online_ema(episodes: &[EpisodeRow], rate: f64) -> Vec<(i64, f64, f64, f64)> {
    let mut out = Vec::with_capacity(episodes.len());
    let mut ema: Option<(f64, f64, f64)> = None;
    for e in episodes {
        let x = (f64::from(u8::from(e.success)), e.spl.unwrap_or(0.0) as f64, e.length as f64);
        let v = match ema {
            None => x,
            Some(m) => {
                (m.0 + rate * (x.0 - m.0), m.1 + rate * (x.1 - m.1), m.2 + rate * (x.2 - m.2))
            }
        };
        ema = Some(v);
        out.push((e.index, v.0, v.1, v.2));
    }
    out
}

/// A run's episodes in index order.
pub async fn run_episodes(lake: &Lake, run_id: &str) -> Result<Vec<EpisodeRow>, JobError> {
    let filter = format!("run_id = {}", alldaynav_lake::sql_string(run_id));
    let mut eps: Vec<EpisodeRow> = lake.read(None, &Scan::default().filter(filter)).await?;
    eps.sort_by_key(|e| e.index);
    Ok(eps)
}

/// `NAME.svg` and `NAME.png` of `plot` in `dir`.
pub(crate) fn write_plot(dir: &Path, name: &str, plot: &LinePlot) -> Result<(), JobError> {
    let svg = plot.to_svg();
    write_text(&dir.join(format!("{name}.svg")), &svg)?;
    let png = alldaynav_queries::plot::svg_to_png(&svg)
        .map_err(|e| JobError::Image(format!("{name}: {e}")))?;
    let path = dir.join(format!("{name}.png"));
    std::fs::write(&path, png).map_err(|e| io_error(&path, e))
}

fn series(name: &str, points: Vec<(f64, f64)>) -> Series {
    Series { name: name.into(), points }
}

/// The report folder of a run: `report.md`, `evaluations.csv`, `online.csv`, `memory.csv`,
/// `config.json`, and plots (held-out SR, SPL and length over time; online EMAs; memory
/// growth; exploration heatmaps at four stages).
pub async fn write_lifelong_report(
    lake: &Lake,
    config: &LifelongConfig,
    evals: &[EvalPoint],
    wall_seconds: f64,
    tag: Option<&str>,
    out: &Path,
) -> Result<(), JobError> {
    std::fs::create_dir_all(out).map_err(|e| io_error(out, e))?;
    write_text(&out.join("config.json"), &serde_json::to_string_pretty(config)?)?;
    let episodes = run_episodes(lake, &config.run_id).await?;
    let ema = online_ema(&episodes, config.ema_rate);

    // Held-out evaluations.
    let mut csv = String::from(
        "minutes,episodes,policy_version,checkpoint,instructions,sr_reward,sr_gt,sr_retrieval_aware,retrieval_accuracy,spl,mean_length,eval_seconds,gt_goals_instructions,gt_goals_sr_gt,gt_goals_spl\n",
    );
    for e in evals {
        let s = &e.score;
        let alone = match &e.policy_alone {
            Some(a) => format!("{},{:.4},{:.4}", a.episodes, a.sr_gt, a.spl),
            None => ",,".into(),
        };
        csv.push_str(&format!(
            "{:.2},{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.2},{:.1},{alone}\n",
            e.minutes,
            e.episodes,
            e.policy_version,
            s.checkpoint,
            s.episodes,
            s.sr_reward,
            s.sr_gt,
            s.sr_retrieval_aware,
            s.retrieval_accuracy,
            s.spl,
            s.mean_length,
            s.seconds
        ));
    }
    write_text(&out.join("evaluations.csv"), &csv)?;
    let pts = |f: &dyn Fn(&EvalPoint) -> f64| -> Vec<(f64, f64)> {
        evals.iter().map(|e| (e.minutes, f(e))).collect()
    };
    write_plot(
        out,
        "heldout_sr",
        &LinePlot {
            title: format!("{}: held-out success rate", config.run_id),
            x_label: "minutes".into(),
            y_label: "SR".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![
                series("SR (reward model)", pts(&|e| e.score.sr_reward as f64)),
                series("SR (ground truth)", pts(&|e| e.score.sr_gt as f64)),
                series("SPL", pts(&|e| e.score.spl as f64)),
            ]
            .into_iter()
            .chain(evals.iter().any(|e| e.policy_alone.is_some()).then(|| {
                let alone = evals
                    .iter()
                    .filter_map(|e| Some((e.minutes, e.policy_alone.as_ref()?.sr_gt as f64)));
                series("SR, ground-truth goal images (policy alone)", alone.collect())
            }))
            .collect(),
        },
    )?;
    write_plot(
        out,
        "heldout_length",
        &LinePlot {
            title: format!("{}: held-out episode length", config.run_id),
            x_label: "minutes".into(),
            y_label: "steps".into(),
            y_range: None,
            series: vec![series("mean length", pts(&|e| e.score.mean_length as f64))],
        },
    )?;

    // Online EMAs, with what the reward model saw per episode (collisions, reward per step):
    // the dense part of the signal, which moves before success does.
    let steps = episode_step_stats(lake, &config.run_id).await?;
    let mut csv = String::from(
        "episode,success,spl,length,policy_version,collision_rate,reward_per_step,stops,ema_sr,ema_spl,ema_length\n",
    );
    let mut coll_ema: Vec<(f64, f64)> = Vec::new();
    let mut reward_ema: Vec<(f64, f64)> = Vec::new();
    for (e, m) in episodes.iter().zip(&ema) {
        let st = steps.get(&e.episode_id).copied().unwrap_or_default();
        let n = st.steps.max(1) as f64;
        let (c, r) = (st.collisions as f64 / n, st.reward / n);
        let rate = config.ema_rate;
        let next = |v: &Vec<(f64, f64)>, x: f64| v.last().map_or(x, |p| p.1 + rate * (x - p.1));
        coll_ema.push((e.index as f64, next(&coll_ema, c)));
        reward_ema.push((e.index as f64, next(&reward_ema, r)));
        csv.push_str(&format!(
            "{},{},{:.4},{},{},{:.4},{:.5},{},{:.4},{:.4},{:.2}\n",
            e.index,
            e.success,
            e.spl.unwrap_or(0.0),
            e.length,
            e.policy_version,
            c,
            r,
            st.stops,
            m.1,
            m.2,
            m.3
        ));
    }
    write_plot(
        out,
        "online_collisions",
        &LinePlot {
            title: format!("{}: online EMA of collisions and reward per step", config.run_id),
            x_label: "episode".into(),
            y_label: "per step".into(),
            y_range: None,
            series: vec![
                series("collision rate", coll_ema),
                series("10 x reward", reward_ema.iter().map(|p| (p.0, p.1 * 10.0)).collect()),
            ],
        },
    )?;
    write_text(&out.join("online.csv"), &csv)?;
    write_plot(
        out,
        "online_ema",
        &LinePlot {
            title: format!("{}: online EMA (rate {})", config.run_id, config.ema_rate),
            x_label: "episode".into(),
            y_label: "SR / SPL".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![
                series("SR", ema.iter().map(|m| (m.0 as f64, m.1)).collect()),
                series("SPL", ema.iter().map(|m| (m.0 as f64, m.2)).collect()),
            ],
        },
    )?;
    write_plot(
        out,
        "online_length",
        &LinePlot {
            title: format!("{}: online EMA of episode length", config.run_id),
            x_label: "episode".into(),
            y_label: "steps".into(),
            y_range: None,
            series: vec![series("length", ema.iter().map(|m| (m.0 as f64, m.3)).collect())],
        },
    )?;

    // Memory growth: entries at each memory commit of the run.
    let growth = memory_growth(lake, &config.run_id).await?;
    let mut csv = String::from("lake_version,memory_version,entries\n");
    for (lv, mv, n) in &growth {
        csv.push_str(&format!("{lv},{mv},{n}\n"));
    }
    write_text(&out.join("memory.csv"), &csv)?;
    write_plot(
        out,
        "memory_growth",
        &LinePlot {
            title: format!("{}: memory entries", config.run_id),
            x_label: "memory commit".into(),
            y_label: "entries".into(),
            y_range: None,
            series: vec![series(
                "entries",
                growth.iter().enumerate().map(|(i, g)| (i as f64, g.2 as f64)).collect(),
            )],
        },
    )?;

    let stages =
        crate::heatmap::write_stage_heatmaps(lake, &config.run_id, &config.scene, out).await?;
    write_text(
        &out.join("report.md"),
        &report_markdown(
            evals,
            &episodes,
            &ema,
            &growth,
            &stages,
            report_header(config, episodes.len(), wall_seconds, tag),
        ),
    )?;
    Ok(())
}

/// Per episode: steps, collisions, stops and summed reward of its transitions.
#[derive(Debug, Clone, Copy, Default)]
struct StepStats {
    steps: u64,
    collisions: u64,
    stops: u64,
    reward: f64,
}

async fn episode_step_stats(
    lake: &Lake,
    run_id: &str,
) -> Result<std::collections::BTreeMap<String, StepStats>, JobError> {
    use arrow_array::cast::AsArray;
    let batches = lake
        .scan(
            "transitions",
            None,
            &Scan::default()
                .filter(format!("run_id = {}", alldaynav_lake::sql_string(run_id)))
                .columns(&["episode_id", "collision", "stop", "reward"]),
        )
        .await?;
    let mut out: std::collections::BTreeMap<String, StepStats> = Default::default();
    for b in &batches {
        let ids = b.column(0).as_string::<i32>();
        let (coll, stop) = (b.column(1).as_boolean(), b.column(2).as_boolean());
        let reward = b.column(3).as_primitive::<arrow_array::types::Float32Type>();
        for i in 0..b.num_rows() {
            let s = out.entry(ids.value(i).to_string()).or_default();
            s.steps += 1;
            s.collisions += u64::from(coll.value(i));
            s.stops += u64::from(stop.value(i));
            s.reward += reward.value(i) as f64;
        }
    }
    Ok(out)
}

/// (lake version, memory table version, entries) after each memory commit of the run's
/// memory writer, at most 60 points (evenly spaced).
async fn memory_growth(lake: &Lake, run_id: &str) -> Result<Vec<(u64, u64, u64)>, JobError> {
    let writer = format!("{run_id}/memory");
    let mut commits: Vec<(u64, u64)> = Vec::new();
    let lineage = lake.read_lineage(None).await?;
    for (k, l) in lineage.iter().enumerate() {
        if l.table_name == "memory" && l.writer == writer {
            commits.push((k as u64 + 1, l.table_version as u64));
        }
    }
    let step = commits.len().div_ceil(60).max(1);
    let mut out = Vec::new();
    for (i, (lv, mv)) in commits.iter().enumerate() {
        if i % step == 0 || i + 1 == commits.len() {
            out.push((*lv, *mv, lake.count_rows("memory", Some(*mv)).await?));
        }
    }
    Ok(out)
}

fn report_header(
    config: &LifelongConfig,
    episodes: usize,
    wall_seconds: f64,
    tag: Option<&str>,
) -> String {
    let mut md = format!(
        "# Lifelong run `{}` on {}\n\nSeed {}, {} episodes, {} mode, wall time {:.1} min. Config: `config.json`.\n\n",
        config.run_id,
        config.scene,
        config.seed,
        episodes,
        if config.lockstep { "lock-step" } else { "asynchronous" },
        wall_seconds / 60.0
    );
    if let Some(t) = tag {
        md.push_str(&format!(
            "The lake is tagged `{t}` at the end of the run: `alldaynav train cql --from {t} --runs {}` re-trains offline on exactly its transitions.\n\n",
            config.run_id
        ));
    }
    md
}

fn report_markdown(
    evals: &[EvalPoint],
    episodes: &[EpisodeRow],
    ema: &[(i64, f64, f64, f64)],
    growth: &[(u64, u64, u64)],
    stages: &[(String, String, usize)],
    header: String,
) -> String {
    let mut md = header;
    md.push_str("## Held-out evaluation\n\n");
    md.push_str(
        "| minutes | episodes | policy version | instructions | SR (reward) | SR (ground truth) | SR (retrieval-aware) | retrieval acc. | SPL | length | SR, ground-truth goal images (policy alone) |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for e in evals {
        let s = &e.score;
        let alone = match &e.policy_alone {
            Some(a) => format!("{:.2} (SPL {:.3}, {} instructions)", a.sr_gt, a.spl, a.episodes),
            None => "not evaluated".into(),
        };
        md.push_str(&format!(
            "| {:.1} | {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.3} | {:.1} | {alone} |\n",
            e.minutes,
            e.episodes,
            e.policy_version,
            s.episodes,
            s.sr_reward,
            s.sr_gt,
            s.sr_retrieval_aware,
            s.retrieval_accuracy,
            s.spl,
            s.mean_length
        ));
    }
    md.push_str("\n![held-out SR](heldout_sr.png)\n![held-out length](heldout_length.png)\n\n");
    md.push_str("## Online (explorer episodes)\n\n");
    let n = episodes.len();
    let succ = episodes.iter().filter(|e| e.success).count();
    let versions: std::collections::BTreeSet<i64> =
        episodes.iter().map(|e| e.policy_version).collect();
    md.push_str(&format!(
        "{succ} of {n} episodes reached their goal by ground truth; {} policy versions acted ({} to {}). Per-episode collision rate, reward per step and stops: `online.csv`.\n\n",
        versions.len(),
        versions.first().copied().unwrap_or(0),
        versions.last().copied().unwrap_or(0),
    ));
    if let Some(last) = ema.last() {
        md.push_str(&format!(
            "Final EMA: SR {:.3}, SPL {:.3}, length {:.1}.\n\n",
            last.1, last.2, last.3
        ));
    }
    md.push_str(
        "![online EMA](online_ema.png)\n![online length](online_length.png)\n![online collisions](online_collisions.png)\n\n",
    );
    md.push_str("## Memory\n\n");
    if let Some(g) = growth.last() {
        md.push_str(&format!("{} entries after {} sampled memory commits.\n\n", g.2, growth.len()));
    }
    md.push_str("![memory growth](memory_growth.png)\n\n## Exploration heatmaps\n\n");
    md.push_str("| stage | episodes | frames |\n|---|---|---|\n");
    for (k, (_, eps, frames)) in stages.iter().enumerate() {
        md.push_str(&format!("| {} | {eps} | {frames} |\n", k + 1));
    }
    md.push('\n');
    for (file, eps, _) in stages {
        md.push_str(&format!("![{eps}]({file}) "));
    }
    md.push('\n');
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_points_fire_once_each_and_merge_when_passed_together() {
        let mut ahead = vec![29, 31];
        assert!(!episode_point_due(&mut ahead, 28));
        assert!(episode_point_due(&mut ahead, 29));
        assert!(!episode_point_due(&mut ahead, 29), "once");
        assert!(!episode_point_due(&mut ahead, 30));
        assert!(episode_point_due(&mut ahead, 33));
        assert!(ahead.is_empty());
        let mut both = vec![2, 3];
        assert!(episode_point_due(&mut both, 5), "both passed: one evaluation");
        assert!(both.is_empty());
    }
}
