//! The reward model (DESIGN.md section 4, "Reward"; the paper's self-supervised reward) and
//! `RewardJob`, which scores a run's transitions in the lake.
//!
//! `sim_t = cos(e_t, e_goal)`, the embedder's cosine between the frame after the step and the
//! goal image. Per step: +10 when the agent stops with `sim_t >= 0.75`; +2 the first time in
//! the episode `sim_t` passes each of 0.5, 0.6 and 0.7; -0.01 per step; -0.1 per collision.
//! [`EpisodeReward`] is that rule, step by step, with no lake or model in it, so the explorer
//! and the job compute the same numbers.
//!
//! The job runs off the control loop's critical path: it reads the transitions of a run,
//! embeds the next frames and the goal images with the lake's embedder, and writes every
//! component back (`similarity`, `reward_success`, `reward_progress`, `reward_step`,
//! `reward_collision`, their sum `reward`, and `success` = the reward model's verdict) with
//! one upsert keyed by `transition_id`. Scoring again gives the same rows; transitions
//! without a goal image (robot logs) are left as they are and counted.

use std::collections::{BTreeMap, BTreeSet};

use alldaynav_lake::{Lake, Scan, WriteContext};
use alldaynav_models::{ImageTextEmbedder, cosine};
use alldaynav_schemas::{GalleryRow, MemoryRow, ObservationRow, TransitionRow};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::JobError;

/// Every constant of the reward, with the paper's values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Stopping with at least this similarity is a success.
    pub success_similarity: f32,
    pub success_bonus: f32,
    /// Progress bonuses: the first time the similarity passes each of these.
    pub progress_thresholds: Vec<f32>,
    pub progress_bonus: f32,
    /// Added every step (negative).
    pub step_penalty: f32,
    /// Added on every colliding step (negative).
    pub collision_penalty: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            success_similarity: 0.75,
            success_bonus: 10.0,
            progress_thresholds: vec![0.5, 0.6, 0.7],
            progress_bonus: 2.0,
            step_penalty: -0.01,
            collision_penalty: -0.1,
        }
    }
}

/// The reward of one step, by component.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RewardParts {
    pub success: f32,
    pub progress: f32,
    pub step: f32,
    pub collision: f32,
    /// Whether the step was a successful stop.
    pub succeeded: bool,
}

impl RewardParts {
    pub fn total(&self) -> f32 {
        self.success + self.progress + self.step + self.collision
    }

    /// Writes the step's similarity, every component, their sum and the verdict into `t`.
    pub fn record(&self, t: &mut TransitionRow, similarity: f32) {
        t.similarity = similarity;
        t.reward_success = self.success;
        t.reward_progress = self.progress;
        t.reward_step = self.step;
        t.reward_collision = self.collision;
        t.reward = self.total();
        t.success = self.succeeded;
    }
}

/// The reward over one episode: remembers which progress thresholds were passed.
#[derive(Debug, Clone)]
pub struct EpisodeReward<'a> {
    cfg: &'a RewardConfig,
    passed: Vec<bool>,
}

impl<'a> EpisodeReward<'a> {
    pub fn new(cfg: &'a RewardConfig) -> Self {
        Self { cfg, passed: vec![false; cfg.progress_thresholds.len()] }
    }

    /// The reward of a step that ended with similarity `sim` to the goal.
    pub fn step(&mut self, sim: f32, stopped: bool, collision: bool) -> RewardParts {
        let c = self.cfg;
        let mut progress = 0.0;
        for (th, passed) in c.progress_thresholds.iter().zip(&mut self.passed) {
            if !*passed && sim >= *th {
                *passed = true;
                progress += c.progress_bonus;
            }
        }
        let succeeded = stopped && sim >= c.success_similarity;
        RewardParts {
            success: if succeeded { c.success_bonus } else { 0.0 },
            progress,
            step: c.step_penalty,
            collision: if collision { c.collision_penalty } else { 0.0 },
            succeeded,
        }
    }
}

/// What a scoring pass did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RewardSummary {
    pub run_id: String,
    pub episodes: usize,
    pub transitions: usize,
    /// Transitions without a goal image, left as they were.
    pub without_goal: usize,
    /// Successful stops by the reward model.
    pub successes: usize,
    pub total_reward: f64,
    pub mean_similarity: f64,
}

/// `alldaynav reward --run R`.
pub struct RewardJob<'a> {
    pub config: RewardConfig,
    pub embedder: &'a dyn ImageTextEmbedder,
}

/// Decodes stored image bytes; `what` names them in the error.
pub fn decode(bytes: &[u8], what: &str) -> Result<RgbImage, JobError> {
    image::load_from_memory(bytes)
        .map(|i| i.to_rgb8())
        .map_err(|e| JobError::Image(format!("{what}: {e}")))
}

impl RewardJob<'_> {
    pub async fn run(&self, lake: &Lake, run_id: &str) -> Result<RewardSummary, JobError> {
        let snap = lake.snapshot().await?;
        let q = alldaynav_lake::sql_string(run_id);
        let mut trs: Vec<TransitionRow> = lake
            .read(
                Some(snap.versions["transitions"]),
                &Scan::default().filter(format!("run_id = {q}")),
            )
            .await?;
        if trs.is_empty() {
            return Err(JobError::Config(format!(
                "run `{run_id}` has no transitions to score (see `alldaynav query run_summary`)"
            )));
        }
        let mut summary = RewardSummary { run_id: run_id.into(), ..Default::default() };
        let (with_goal, without): (Vec<TransitionRow>, Vec<TransitionRow>) =
            std::mem::take(&mut trs).into_iter().partition(|t| !t.goal_id.is_empty());
        summary.without_goal = without.len();
        if with_goal.is_empty() {
            info!(run = run_id, "no transition has a goal image; nothing to score");
            return Ok(summary);
        }
        let embeddings = self.embed_images(lake, &snap, &q, &with_goal).await?;
        // Episodes in step order.
        let mut episodes: BTreeMap<String, Vec<TransitionRow>> = BTreeMap::new();
        for t in with_goal {
            episodes.entry(t.episode_id.clone()).or_default().push(t);
        }
        let mut scored = Vec::new();
        let mut sim_sum = 0.0f64;
        for (_, mut steps) in episodes {
            steps.sort_by_key(|t| t.step);
            let mut reward = EpisodeReward::new(&self.config);
            // A goal switch (random walks) starts the thresholds again.
            let mut goal = String::new();
            for mut t in steps {
                if t.goal_id != goal {
                    reward = EpisodeReward::new(&self.config);
                    goal.clone_from(&t.goal_id);
                }
                let sim = cosine(&embeddings[&t.next_obs_id], &embeddings[&t.goal_id]);
                let parts = reward.step(sim, t.stop, t.collision);
                parts.record(&mut t, sim);
                summary.successes += usize::from(parts.succeeded);
                summary.total_reward += t.reward as f64;
                sim_sum += sim as f64;
                scored.push(t);
            }
            summary.episodes += 1;
        }
        summary.transitions = scored.len();
        summary.mean_similarity = sim_sum / scored.len().max(1) as f64;
        scored.sort_by(|a, b| a.transition_id.cmp(&b.transition_id));
        let ctx = WriteContext::new("reward", format!("{run_id}/reward"))
            .reading(&snap, &["transitions", "observations", "memory", "gallery"])
            .with_params(
                &serde_json::json!({ "reward": &self.config, "embedder": self.embedder.name() }),
            );
        lake.upsert("transition_id", &scored, &ctx).await?;
        info!(
            run = run_id,
            transitions = summary.transitions,
            successes = summary.successes,
            "rewards written"
        );
        Ok(summary)
    }

    /// Embeddings of every next frame and goal image the transitions name.
    async fn embed_images(
        &self,
        lake: &Lake,
        snap: &alldaynav_lake::Snapshot,
        // The run id as a SQL literal.
        run: &str,
        trs: &[TransitionRow],
    ) -> Result<BTreeMap<String, Vec<f32>>, JobError> {
        let mut wanted: BTreeSet<String> = trs.iter().map(|t| t.next_obs_id.clone()).collect();
        wanted.extend(trs.iter().map(|t| t.goal_id.clone()));
        let obs: Vec<ObservationRow> = lake
            .read(
                Some(snap.versions["observations"]),
                &Scan::default().filter(format!("run_id = {run}")),
            )
            .await?;
        let images = images_by_id(lake, snap, &obs, &wanted).await.map_err(|e| match e {
            JobError::Config(m) => JobError::Config(format!("run `{run}`: {m}")),
            e => e,
        })?;
        let ids: Vec<&String> = images.keys().collect();
        let mut out = BTreeMap::new();
        for chunk in ids.chunks(64) {
            let imgs: Vec<&RgbImage> = chunk.iter().map(|i| &images[*i]).collect();
            for (id, e) in chunk.iter().zip(self.embedder.embed_images(&imgs)?) {
                out.insert((*id).clone(), e);
            }
        }
        Ok(out)
    }
}

/// The images `wanted` names, decoded: from the observations `obs` (already read), else
/// memory entries, else gallery items, as transitions' `goal_id`s may name any of them.
pub(crate) async fn images_by_id(
    lake: &Lake,
    snap: &alldaynav_lake::Snapshot,
    obs: &[ObservationRow],
    wanted: &BTreeSet<String>,
) -> Result<BTreeMap<String, RgbImage>, JobError> {
    let mut images: BTreeMap<String, RgbImage> = BTreeMap::new();
    for o in obs.iter().filter(|o| wanted.contains(&o.obs_id)) {
        images.insert(o.obs_id.clone(), decode(&o.image, &format!("observation {}", o.obs_id))?);
    }
    let missing: Vec<&String> = wanted.iter().filter(|w| !images.contains_key(*w)).collect();
    if !missing.is_empty() {
        let list = alldaynav_lake::sql_strings(missing);
        let mem: Vec<MemoryRow> = lake
            .read(
                Some(snap.versions["memory"]),
                &Scan::default().filter(format!("entry_id IN ({list})")),
            )
            .await?;
        for m in mem {
            let img = decode(&m.image, &format!("memory entry {}", m.entry_id))?;
            images.insert(m.entry_id, img);
        }
        let gal: Vec<GalleryRow> = lake
            .read(
                Some(snap.versions["gallery"]),
                &Scan::default().filter(format!("gallery_id IN ({list})")),
            )
            .await?;
        for g in gal {
            let img = decode(&g.image, &format!("gallery item {}", g.gallery_id))?;
            images.insert(g.gallery_id, img);
        }
        // An earlier frame of the run as the goal (the explicit-map baseline's best views).
        let still: Vec<&String> = wanted.iter().filter(|w| !images.contains_key(*w)).collect();
        if !still.is_empty() {
            let list = alldaynav_lake::sql_strings(still);
            let frames: Vec<ObservationRow> = lake
                .read(
                    Some(snap.versions["observations"]),
                    &Scan::default().filter(format!("obs_id IN ({list})")),
                )
                .await?;
            for o in frames {
                let img = decode(&o.image, &format!("observation {}", o.obs_id))?;
                images.insert(o.obs_id, img);
            }
        }
    }
    if let Some(absent) = wanted.iter().find(|w| !images.contains_key(*w)) {
        return Err(JobError::Config(format!(
            "image `{absent}` named by a transition is neither an observation, a memory entry nor a gallery item (the transitions of `alldaynav sim episodes` name their goal object, not an image: expert demonstrations, not scored)"
        )));
    }
    Ok(images)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_pays_once_per_threshold_and_success_needs_a_stop() {
        let cfg = RewardConfig::default();
        let mut r = EpisodeReward::new(&cfg);
        let a = r.step(0.55, false, false);
        assert_eq!((a.progress, a.success, a.step, a.collision), (2.0, 0.0, -0.01, 0.0));
        // Dropping back and passing 0.5 again pays nothing; 0.72 passes 0.6 and 0.7 at once.
        assert_eq!(r.step(0.3, false, true).collision, -0.1);
        assert_eq!(r.step(0.56, false, false).progress, 0.0);
        let b = r.step(0.72, false, false);
        assert_eq!(b.progress, 4.0);
        // A close view without stopping is no success; a stop below 0.75 is none either.
        assert!(!r.step(0.9, false, false).succeeded);
        assert!(!r.step(0.74, true, false).succeeded);
        let s = r.step(0.8, true, false);
        assert!(s.succeeded && s.success == 10.0 && s.progress == 0.0);
        assert!((s.total() - 9.99).abs() < 1e-6);
    }
}
