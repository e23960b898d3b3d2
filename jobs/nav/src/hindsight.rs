//! Hindsight relabelling (GCSL, Ghosh et al. 2019; HER, Andrychowicz et al. 2017; issue 44):
//! every walk is a success for the places it reached. For an episode that walked frames
//! `0..=T`, each goal step `g` (every `goal_stride`-th step and the last frame) relabels the
//! states `g - max_horizon ..= g` with the frame of step `g` as their goal: the steps from
//! `t` reached it in `g - t` steps. [`relabel`] writes those samples to the lake's
//! `hindsight` table, with lineage, so that a BC or CQL batch is a query over it
//! (`alldaynav sql "SELECT horizon, count(*) FROM hindsight GROUP BY 1"`);
//! [`hindsight_dataset`] turns them into training episodes for the feature policy.
//!
//! Poses come from dead reckoning of the executed moves and collision flags
//! ([`dead_reckon`], what the policy itself integrates), never from the frames' recorded
//! poses: on the simulator those are the true pose.

use std::collections::{BTreeMap, BTreeSet};

use alldaynav_lake::{Lake, Scan, WriteContext};
use alldaynav_models::nav::NavEncoder;
use alldaynav_models::nav::features::quantise;
use alldaynav_models::nav::session::{dead_reckon, relative_pose};
use alldaynav_schemas::{HindsightRow, TransitionRow};
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::NavError;
use crate::dataset::{GOAL_CELLS, NavDataset, NavEpisode, NavStep};
use alldaynav_lake::sql_string;

/// The relabelling rule's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RelabelConfig {
    /// Only this run's episodes (every run's when `None`).
    pub run_id: Option<String>,
    /// Only episodes whose id sorts at or before this one (a lifelong round's boundary: the
    /// explorer's newest complete episode). Not part of the rule.
    pub through_episode: Option<String>,
    /// Goals at most this many steps ahead of a state.
    pub max_horizon: u32,
    /// A goal at every this many steps of an episode (and at its last frame).
    pub goal_stride: u32,
    /// The success region around a goal view (the evaluation's: 1 m, 45 degrees).
    pub success_radius_m: f32,
    pub success_heading_deg: f32,
    /// The reward rule's success bonus (`RewardConfig::success_bonus`), given on the goal's
    /// own step.
    pub success_bonus: f32,
}

impl Default for RelabelConfig {
    fn default() -> Self {
        Self {
            run_id: None,
            through_episode: None,
            max_horizon: 48,
            goal_stride: 4,
            success_radius_m: 1.0,
            success_heading_deg: 45.0,
            success_bonus: 10.0,
        }
    }
}

impl RelabelConfig {
    /// The rule's name in `hindsight.rule`: samples of one rule are read together.
    pub fn rule(&self) -> String {
        format!(
            "future:horizon={},stride={},region={}m/{}deg",
            self.max_horizon, self.goal_stride, self.success_radius_m, self.success_heading_deg
        )
    }
}

/// What a relabelling job did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RelabelSummary {
    pub episodes: u64,
    /// Episodes that had samples of this rule already (left as they are).
    pub already_relabelled: u64,
    pub samples: u64,
    /// Of those, states inside their goal's success region (stop targets).
    pub reached: u64,
}

/// The frame executed from a transition: its first waypoint, or no motion for a stop.
fn executed(t: &TransitionRow) -> [f32; 3] {
    if t.stop { [0.0; 3] } else { [t.action.0[0], t.action.0[1], t.action.0[2]] }
}

/// The samples of one episode (its transitions in step order) under `cfg`'s rule.
pub fn relabel_episode(steps: &[TransitionRow], cfg: &RelabelConfig) -> Vec<HindsightRow> {
    let n = steps.len();
    if n == 0 {
        return Vec::new();
    }
    // Frame k is the state before transition k; frame n is the last transition's next frame.
    let mut poses = Vec::with_capacity(n + 1);
    let mut p = [0.0f32; 3];
    for t in steps {
        poses.push(p);
        p = dead_reckon(p, executed(t), t.collision);
    }
    poses.push(p);
    let frame_id = |k: usize| if k < n { &steps[k].obs_id } else { &steps[n - 1].next_obs_id };
    let stride = cfg.goal_stride.max(1) as usize;
    let mut goals: Vec<usize> = (stride..=n).step_by(stride).collect();
    if goals.last() != Some(&n) {
        goals.push(n);
    }
    let rule = cfg.rule();
    let heading = cfg.success_heading_deg.to_radians();
    let mut out = Vec::new();
    for g in goals {
        let first = g.saturating_sub(cfg.max_horizon as usize);
        // States with a transition of their own: the goal's own frame counts when it has one.
        for t in first..=g.min(n - 1) {
            let rel = relative_pose(poses[t], poses[g]);
            let distance = rel[0].hypot(rel[1]);
            let reached = distance <= cfg.success_radius_m && rel[2].abs() <= heading;
            let tr = &steps[t];
            let bonus = if t == g { cfg.success_bonus } else { 0.0 };
            out.push(HindsightRow {
                sample_id: format!("{}/g{g}/{}", tr.episode_id, tr.step),
                run_id: tr.run_id.clone(),
                episode_id: tr.episode_id.clone(),
                step: tr.step,
                obs_id: tr.obs_id.clone(),
                transition_id: tr.transition_id.clone(),
                goal_step: steps[0].step + g as i64,
                goal_obs_id: frame_id(g).clone(),
                horizon: (g - t) as i64,
                goal_x: rel[0],
                goal_y: rel[1],
                goal_yaw: rel[2],
                distance_m: distance,
                reached,
                reward: tr.reward_step + tr.reward_collision + bonus,
                rule: rule.clone(),
            });
        }
    }
    out
}

/// A run's (or every run's) transitions grouped by episode, each in step order; episodes in
/// id order.
async fn episodes(
    lake: &Lake,
    version: Option<u64>,
    run_id: Option<&str>,
) -> Result<BTreeMap<String, Vec<TransitionRow>>, NavError> {
    let mut scan = Scan::default();
    if let Some(run) = run_id {
        scan = scan.filter(format!("run_id = {}", sql_string(run)));
    }
    let rows: Vec<TransitionRow> = lake.read(version, &scan).await?;
    let mut by_episode: BTreeMap<String, Vec<TransitionRow>> = BTreeMap::new();
    for r in rows {
        by_episode.entry(r.episode_id.clone()).or_default().push(r);
    }
    for steps in by_episode.values_mut() {
        steps.sort_by_key(|t| t.step);
    }
    Ok(by_episode)
}

/// Relabels every episode of the latest `transitions` (of `cfg.run_id`) that has no samples
/// of this rule yet, one commit per episode (an interrupted job keeps what it wrote).
pub async fn relabel(lake: &Lake, cfg: &RelabelConfig) -> Result<RelabelSummary, NavError> {
    let snapshot = lake.resolve(&alldaynav_lake::AsOf::Latest).await?;
    let version = snapshot.versions.get("transitions").copied();
    let by_episode = episodes(lake, version, cfg.run_id.as_deref()).await?;
    let rule = cfg.rule();
    let mut filter = format!("rule = {}", sql_string(&rule));
    if let Some(run) = &cfg.run_id {
        filter = format!("{filter} AND run_id = {}", sql_string(run));
    }
    let scan = Scan::default().filter(filter).columns(&["episode_id"]);
    let mut done = BTreeSet::new();
    for b in lake.scan("hindsight", None, &scan).await? {
        if let Some(col) = b.column(0).as_any().downcast_ref::<arrow_array::StringArray>() {
            done.extend(col.iter().flatten().map(str::to_string));
        }
    }
    let ctx = WriteContext::new("relabel", "relabel")
        .reading(&snapshot, &["transitions"])
        .with_params(&serde_json::json!({ "config": cfg, "rule": rule }));
    let mut summary = RelabelSummary { episodes: by_episode.len() as u64, ..Default::default() };
    let bar = alldaynav_lake::progress::bar(by_episode.len() as u64, "relabel (episodes)");
    for (episode, steps) in &by_episode {
        bar.inc(1);
        if cfg.through_episode.as_ref().is_some_and(|last| episode > last) {
            continue;
        }
        if done.contains(episode) {
            summary.already_relabelled += 1;
            continue;
        }
        let rows = relabel_episode(steps, cfg);
        if rows.is_empty() {
            continue;
        }
        summary.samples += rows.len() as u64;
        summary.reached += rows.iter().filter(|r| r.reached).count() as u64;
        lake.append(&rows, &ctx).await?;
    }
    bar.finish_and_clear();
    info!(?summary, rule, "relabel");
    Ok(summary)
}

/// How hindsight samples become training episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HindsightDataConfig {
    /// Only this run's samples (every run's when `None`).
    pub run_id: Option<String>,
    /// The relabelling rule whose samples are read ([`RelabelConfig::rule`]).
    pub rule: String,
    /// The goal view's pose is a label where it lies within this many metres (farther, the
    /// goal is often around a corner and its pose not a thing a frame can tell).
    pub goal_pose_within_m: f32,
    /// Only episodes whose id sorts at or before this one ([`RelabelConfig::through_episode`]).
    pub through_episode: Option<String>,
}

impl Default for HindsightDataConfig {
    fn default() -> Self {
        Self {
            run_id: None,
            rule: RelabelConfig::default().rule(),
            goal_pose_within_m: 3.0,
            through_episode: None,
        }
    }
}

/// The hindsight samples of `cfg` as a [`NavDataset`]: every episode's frames once (their
/// features of `encoder`, read from the `features` table), and one training episode per
/// (episode, goal step) whose goal frame is the one reached. Labels a hindsight sample does
/// not have (whether the goal object is in view, the geodesic distance, the goal's cells) are
/// left at zero: the trainer masks them for this source
/// ([`crate::train::NavTrainConfig::hindsight_segments`]).
pub async fn hindsight_dataset(
    lake: &Lake,
    encoder: &NavEncoder,
    cfg: &HindsightDataConfig,
) -> Result<NavDataset, NavError> {
    let mut filter = format!("rule = {}", sql_string(&cfg.rule));
    if let Some(run) = &cfg.run_id {
        filter = format!("{filter} AND run_id = {}", sql_string(run));
    }
    if let Some(last) = &cfg.through_episode {
        filter = format!("{filter} AND episode_id <= {}", sql_string(last));
    }
    let samples: Vec<HindsightRow> = lake.read(None, &Scan::default().filter(filter)).await?;
    if samples.is_empty() {
        return Err(NavError::Config(format!(
            "table hindsight has no samples of rule `{}`{}; write them with `alldaynav relabel{}`",
            cfg.rule,
            cfg.run_id.as_ref().map(|r| format!(" for run {r}")).unwrap_or_default(),
            cfg.run_id.as_ref().map(|r| format!(" --run {r}")).unwrap_or_default(),
        )));
    }
    let by_episode = episodes(lake, None, cfg.run_id.as_deref()).await?;
    let mut groups: BTreeMap<(String, i64), Vec<HindsightRow>> = BTreeMap::new();
    for s in samples {
        groups.entry((s.episode_id.clone(), s.goal_step)).or_default().push(s);
    }
    let mut data = NavDataset::new(encoder.cells(), encoder.cell_dim());
    // Each episode's frames once, in step order: frame k of the episode at `base + k`.
    let mut base: BTreeMap<String, (u32, i64)> = BTreeMap::new();
    for (episode, steps) in &by_episode {
        if !groups.keys().any(|(e, _)| e == episode) {
            continue;
        }
        let mut ids: Vec<String> = steps.iter().map(|t| t.obs_id.clone()).collect();
        ids.extend(steps.last().map(|t| t.next_obs_id.clone()));
        let feats = crate::features::read_features(lake, encoder, &ids).await?;
        let first = data.frame_count() as u32;
        for f in &feats {
            data.push_frame(&quantise(f));
        }
        base.insert(episode.clone(), (first, steps[0].step));
    }
    for ((episode, goal_step), mut rows) in groups {
        let (Some(&(first, step0)), Some(steps)) = (base.get(&episode), by_episode.get(&episode))
        else {
            return Err(NavError::Config(format!(
                "hindsight samples of episode {episode} have no transitions in table transitions"
            )));
        };
        rows.sort_by_key(|r| r.step);
        let span = rows[rows.len() - 1].step - rows[0].step + 1;
        if span != rows.len() as i64 {
            return Err(NavError::Config(format!(
                "hindsight samples of episode {episode}, goal step {goal_step}: {} rows over {span} steps (a goal's states must be consecutive)",
                rows.len()
            )));
        }
        let by_step: BTreeMap<i64, &TransitionRow> = steps.iter().map(|t| (t.step, t)).collect();
        let nav_steps = rows
            .iter()
            .map(|r| {
                let t = by_step.get(&r.step).ok_or_else(|| {
                    NavError::Config(format!(
                        "hindsight sample {} names step {} that table transitions lacks",
                        r.sample_id, r.step
                    ))
                })?;
                let own_goal = r.horizon == 0;
                Ok(NavStep {
                    executed: executed(t),
                    collided: t.collision,
                    label: executed(t),
                    // The goal's own frame, or a stop of the walk: no motion to learn.
                    label_stop: own_goal || t.stop,
                    at_goal: r.reached,
                    geodesic_m: r.distance_m,
                    visible: false,
                    found: r.distance_m <= cfg.goal_pose_within_m,
                    goal_pose: [r.goal_x, r.goal_y, r.goal_yaw],
                    goal_cells: [0; GOAL_CELLS],
                })
            })
            .collect::<Result<Vec<_>, NavError>>()?;
        let first_step = rows[0].step;
        data.episodes.push(NavEpisode::new(
            first + (goal_step - step0) as u32,
            first + (first_step - step0) as u32,
            nav_steps,
        ));
    }
    info!(
        episodes = data.episodes.len(),
        steps = data.steps(),
        frames = data.frame_count(),
        rule = cfg.rule,
        "hindsight dataset"
    );
    Ok(data)
}
