//! `CqlJob`: conservative Q-learning with behaviour cloning on transitions of the lake
//! (DESIGN.md section 4, "CQL"; the paper's optimiser), readable top to bottom as CORL's
//! `cql.py` is.
//!
//! - **State** `s`: the policy's readout state (what its action head reads) for the goal
//!   image, the current frame and the `history` frames before it; the critic sees it without
//!   gradient. **Action** `a`: the 24 normalised waypoint floats and the stop decision as a
//!   25th in [-1, 1] (+1 stop), so the critic can credit the stop that earns the success
//!   reward.
//! - **Critic** `Q(s, a)`: a `critic_layers`-layer ReLU MLP on `[s; a]`, with an EMA target
//!   (`tau`). TD target `r + gamma (1 - done) Q_target(s', pi(s'))`.
//! - **Conservative term** (CQL(H) with importance sampling, as CORL and d3rlpy do it):
//!   `alpha * (logsumexp_j [Q(s, a_j) - log mu(a_j)] - log 2n - Q(s, a_data))` over `n`
//!   uniform actions on [-1, 1]^25 (density 2^-25) and `n` policy actions `pi(s) + N(0,
//!   sigma)` (clamped, Gaussian density), pushing Q down off the data and up on it.
//! - **Policy loss**: `-Q(s, pi(s)) + bc_weight * BC`, BC the squared error to the data action
//!   on transitions of successful episodes only (the paper's 0.1 * BC); only the policy's
//!   parameters step on it.
//! - **Hindsight stops** (`hindsight_stops`, off by default): an episode that passed a frame
//!   at the success similarity without stopping gets the stop it could have taken there, as
//!   one more transition with the reward model's reward for it; the steps up to it then
//!   count as a successful trajectory for BC ([`hindsight_stop`]).
//! - **Beyond the paper**, off by default: `stop_from_q = false` keeps the Q term off the
//!   stop, `conservative_gap_floor` clamps each sample's gap from below (CORL's
//!   `cql_clip_diff_min`), and `critic_state: start` has the critic read the start policy's
//!   readout, kept fixed, in place of the moving one of the policy being trained;
//!   `policy_train_only` limits the policy's update to parameters by name prefix.
//! - **Fast critic** (`fast_critic`, the default on the CPU): the critic's update, the
//!   policy's action gradient and the target's EMA run on the fast MLP (`crate::cql_fast`),
//!   the same step as the candle graph (`CqlJob::cql_step_graph`) within 1e-5 in a test.
//! - **Shards** (`shard_samples`): a batch's policy forward, and on the fast critic's path its
//!   backward, run in shards of samples that share no frame with gradient, side by side on
//!   rayon's threads, as pretraining's batch split does; a test holds the states, actions and
//!   policy gradients to the whole batch's.
//! - **`learner: sac`** swaps the two losses above for SERL's SAC (the `serl` baseline of
//!   `bench-paper`; [`Learner::Sac`] says what it computes), on the same batches, states and
//!   checkpoints.
//!
//! Batches come from the lake: the transitions of a snapshot (`from`, a tag or a lake
//! version), a group of episodes at a time read by `episode_id IN (...)` with their frames
//! and goal images, `batch` transitions drawn uniformly per step from the step's own RNG, so
//! the same seed and snapshot give the same checkpoints. Rewards must be in the transitions
//! (`alldaynav reward --run R` scores a run). Checkpoints: the policy (`kind = policy`) and
//! the critic (`kind = critic`) as safetensors in the checkpoints table, with the snapshot's
//! table versions as lineage and the resolved config and losses in `metrics_json`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::Instant;

use alldaynav_lake::{AsOf, Lake, Scan, Snapshot, WriteContext};
use alldaynav_models::policy::{MASKED, PolicyConfig, VlaPolicy, image_tensor};
use alldaynav_models::trainable::{Linear, linear};
use alldaynav_schemas::{CheckpointRow, RunRow, TransitionRow};
use candle_core::{D, DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tracing::{info, warn};

use crate::JobError;
use crate::checkpoints::checkpoint_policy_config;
use crate::cql_fast::FastCqlCritic;
use crate::files::io_error;
use crate::optim::{AdamWSettings, AdamWState};
use crate::pretrain::{SHARD_SAMPLES, optimiser_path};

/// Every hyperparameter of a CQL run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CqlConfig {
    /// Root seed: critic weights, episode order, batches, proposal actions.
    pub seed: u64,
    /// The lake snapshot to train on: a tag, or a lake version.
    pub from: String,
    /// Runs whose transitions to use (empty: every run with scored transitions).
    pub runs: Vec<String>,
    /// Checkpoints and rows are under this run id.
    pub run_id: String,
    /// Gradient steps (one critic and one policy update each).
    pub steps: u64,
    /// Transitions per batch.
    pub batch: usize,
    /// History frames before the current one that the policy attends to (fewer than the 64
    /// it can take, to keep a step affordable on 2 cores; capped at the policy's window).
    pub history: usize,
    pub gamma: f64,
    /// Weight of the conservative term (the paper's 5.0).
    pub alpha: f64,
    /// EMA rate of the target critic.
    pub tau: f64,
    /// Proposal actions per kind (uniform, policy) for the logsumexp (CORL's 10).
    pub proposal_actions: usize,
    /// Std of the Gaussian around the policy's action for the policy proposal. In 25
    /// dimensions its importance weight `1 / p(a)` is `e^-22` at 0.1 (the policy's half of
    /// the logsumexp then vanishes and only uniform actions are pushed down, so the actor
    /// climbs an unpenalised Q: over 200 steps on pretraining data the TD error's running
    /// mean rose from 3 to over 30) and about `2^25`, the uniform's, at 0.5, so both halves
    /// count (the same run stayed under 6; BENCHMARKS.md).
    pub policy_noise: f64,
    /// Weight of behaviour cloning in the policy loss (the paper's 0.1; 0 is the "no BC"
    /// ablation).
    pub bc_weight: f64,
    pub critic_hidden: usize,
    pub critic_layers: usize,
    pub critic_lr: f64,
    pub policy_lr: f64,
    pub optimiser: AdamWSettings,
    pub episodes_per_group: usize,
    pub steps_per_group: u64,
    pub checkpoint_every: u64,
    /// The policy to start from: a policy checkpoint id of the lake, a safetensors path, or
    /// (null) the shipped pretrained tiny policy.
    pub init_from: Option<String>,
    /// `cql` (ours) or `sac` (the SERL-style baseline; see [`Learner`]).
    pub learner: Learner,
    /// Share of each batch drawn from transitions of successful episodes (SERL's half; 0:
    /// uniform over the group). Falls back to uniform while no episode has succeeded.
    pub success_share: f64,
    /// SAC: learning rate of the actor's log std and of the temperature.
    pub sac_lr: f64,
    /// SAC: the actor's initial std around the policy's action, and the initial temperature.
    pub sac_init_std: f64,
    pub sac_init_temperature: f64,
    /// CQL's critic update on the fast MLP path (`cql_fast`: the same losses and gradients
    /// on pre-allocated buffers, a test holds it to the graph within 1e-5 over 10 steps);
    /// false builds it as a candle graph. The CPU only; SAC always uses the graph.
    pub fast_critic: bool,
    /// Samples per shard of a batch's policy forward and backward (about: a shard is whole
    /// groups of samples that share a goal or current frame), the shards side by side on
    /// rayon's threads as in pretraining; 0: the whole batch as one graph.
    pub shard_samples: usize,
    /// Hindsight stops: an episode that did not end in a success, but whose frame after some
    /// step reached the reward model's success similarity, would have succeeded by stopping
    /// at that frame (a stop ends the episode without moving, so its reward is known: the
    /// step penalty and the success bonus). Each group adds that stop as a transition after
    /// the step, and the episode's transitions up to it, back to where the episode took up
    /// that goal, count as a successful trajectory for BC and for `success_share`. See
    /// [`hindsight_stop`] and [`success_span`].
    pub hindsight_stops: bool,
    /// Whether the policy's Q term reaches its stop (the action's 25th value). `false`: the
    /// Q term moves the waypoints only and the stop learns from BC alone (CQL; SAC always
    /// moves both).
    pub stop_from_q: bool,
    /// Each sample's conservative gap `logsumexp - Q(s, a_data)` is clamped from below to
    /// this (CORL's `cql_clip_diff_min`; `None`, the paper's CQL, clamps nothing).
    /// Below the floor a sample's term is a constant: it no longer pushes Q(data) up by
    /// `alpha` nor the proposals down. Without a floor, once the critic has pushed the
    /// proposals far below the data, that push holds Q(data) `alpha / 2` above its TD target
    /// at every bootstrap (BENCHMARKS.md, issue 9: the gap fell to -25 and the TD error rose
    /// from 0.006 to 10-17 over 300 steps).
    pub conservative_gap_floor: Option<f64>,
    /// Whose readout the critic reads as the state ([`CriticState`]; `policy`, the policy
    /// being trained, unless named).
    pub critic_state: CriticState,
    /// Only the policy's parameters whose names start with one of these are updated
    /// (`["head.", "stop."]`: the action head and the stop MLP, the trunk kept as it
    /// started); empty: every parameter, the paper's.
    pub policy_train_only: Vec<String>,
    /// The reward model's success rule that hindsight stops apply (`success_similarity`,
    /// `success_bonus`; the other fields are unused here).
    pub reward: crate::reward::RewardConfig,
}

/// Whose readout state `s` the critic's `Q(s, a)` reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CriticState {
    /// The readout of the policy being trained: the state moves under the critic as the
    /// policy's encoder and backbone step.
    Policy,
    /// The readout of the start policy (`init_from`), kept as it was: a fixed state encoder
    /// for the critic, one more forward pass of the policy per batch without gradient. The
    /// policy's action still comes from the policy being trained.
    Start,
}

/// The off-policy learner of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Learner {
    /// Conservative Q-learning with behaviour cloning (the paper's).
    Cql,
    /// SAC as SERL runs it: twin critics and their EMA targets, the TD target
    /// `r + gamma (1 - done) (min_k Q'_k(s', a') - temperature log pi(a'|s'))`, a Gaussian
    /// actor around the policy's action with a learned per-dimension log std, the actor loss
    /// `temperature log pi(a|s) - min_k Q_k(s, a)` (reparameterised), the temperature tuned
    /// to an entropy of -25; no conservative term and no BC (`alpha` and `bc_weight` unused).
    /// Actions are clamped to [-1, 1] rather than tanh-squashed, since the policy's own
    /// output is already bounded.
    Sac,
}

impl Default for CqlConfig {
    fn default() -> Self {
        Self {
            seed: 11,
            from: "latest".into(),
            runs: Vec::new(),
            run_id: "cql".into(),
            steps: 200,
            batch: 32,
            history: 8,
            gamma: 0.99,
            alpha: 5.0,
            tau: 0.005,
            proposal_actions: 10,
            policy_noise: 0.5,
            bc_weight: 0.1,
            critic_hidden: 256,
            critic_layers: 4,
            critic_lr: 3e-4,
            policy_lr: 1e-5,
            optimiser: AdamWSettings::default(),
            episodes_per_group: 32,
            steps_per_group: 20,
            checkpoint_every: 100,
            init_from: None,
            learner: Learner::Cql,
            success_share: 0.0,
            sac_lr: 3e-4,
            sac_init_std: 0.3,
            sac_init_temperature: 0.1,
            fast_critic: true,
            shard_samples: SHARD_SAMPLES,
            hindsight_stops: false,
            stop_from_q: true,
            conservative_gap_floor: None,
            critic_state: CriticState::Policy,
            policy_train_only: Vec::new(),
            reward: crate::reward::RewardConfig::default(),
        }
    }
}

/// Action width: 24 waypoint floats and the stop.
pub const ACTION_DIM: usize = 25;

/// The critic: `layers` Linear layers, ReLU between, one output.
#[derive(Debug, Clone)]
pub struct Critic {
    layers: Vec<Linear>,
}

impl Critic {
    /// Parameter names `l0.weight`, `l0.bias`, ... (the fast MLP's and candle's).
    pub fn new(
        input: usize,
        hidden: usize,
        layers: usize,
        vb: VarBuilder<'_>,
    ) -> candle_core::Result<Self> {
        let n = layers.max(2);
        let layers = (0..n)
            .map(|i| {
                let (i_dim, o_dim) =
                    (if i == 0 { input } else { hidden }, if i + 1 == n { 1 } else { hidden });
                linear(i_dim, o_dim, vb.pp(format!("l{i}")))
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { layers })
    }

    /// Q for `state` `[N, d]` and `action` `[N, 25]`: `[N]`.
    pub fn q(&self, state: &Tensor, action: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = Tensor::cat(&[state, action], 1)?;
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x)?;
            if i < last {
                x = x.relu()?;
            }
        }
        x.squeeze(1)
    }
}

/// One loss record.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CqlLoss {
    pub step: u64,
    pub critic: f32,
    pub td: f32,
    pub conservative: f32,
    pub policy: f32,
    pub bc: f32,
    pub q_data: f32,
    /// SAC's temperature (0 for CQL).
    #[serde(default)]
    pub temperature: f32,
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct CqlSummary {
    pub run_id: String,
    pub resumed_from_step: u64,
    /// The step the run reached.
    pub steps: u64,
    pub transitions: usize,
    pub seconds: f64,
    pub policy_checkpoint: String,
    pub critic_checkpoint: String,
    pub policy_path: PathBuf,
    pub trained_from: Vec<String>,
    pub last: Option<CqlLoss>,
}

/// `alldaynav train cql --from TAG|VERSION`.
pub struct CqlJob {
    pub config: CqlConfig,
    /// Where checkpoint files go, and the prefix their `path` column gets.
    pub files: PathBuf,
    pub path_prefix: String,
    /// The repository's shipped policy folder (the default start).
    pub shipped_policy: PathBuf,
    pub device: Device,
    /// Stop (with a checkpoint) after this step, as if killed; the next run resumes.
    pub stop_after: Option<u64>,
    /// Set by the lifelong optimiser: this run is one round of an online run (see
    /// [`OnlineRound`]).
    pub round: Option<OnlineRound>,
}

/// One round of the lifelong optimiser: it continues the run's last checkpoint even though
/// `steps` (the new total) and `from` (the round's snapshot) differ from the last round's,
/// trains only on transitions of episodes up to `last_episode` (the data boundary the
/// round was scheduled for), and records itself in the checkpoint's `metrics_json.round`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OnlineRound {
    /// The newest completed episode whose transitions the round may use (ids sort by index).
    pub last_episode: String,
    /// Updates owed for the data up to `last_episode` (one per `update_every` env steps):
    /// the explorer in lock-step waits for a checkpoint with at least its own count.
    pub updates: u64,
    /// Environment steps (transitions) up to `last_episode`.
    pub env_steps: u64,
}

/// One episode of the current group: frames by step, goal images, its transitions (by step).
struct EpisodeData {
    frames: BTreeMap<i64, RgbImage>,
    transitions: Vec<TransitionRow>,
    /// Transitions `first..=last` make a successful trajectory: the final stretch towards
    /// one goal of an episode that ended in a success, or of one that reached a hindsight stop
    /// ([`hindsight_stop`]), up to that stop; or none. See [`success_span`].
    success_span: Option<(usize, usize)>,
}

impl EpisodeData {
    /// Whether transition `i` is part of a successful trajectory (BC's data).
    fn in_success(&self, i: usize) -> bool {
        self.success_span.is_some_and(|(first, last)| (first..=last).contains(&i))
    }
}

/// The successful trajectory that ends at transition `last` (a success or a hindsight stop):
/// the steps back to where the episode took up `last`'s goal. An episode that switches goals
/// (the pretraining data's random walks do) succeeded for its last goal only, and the steps
/// towards an earlier goal are no demonstration of reaching this one.
fn success_span(transitions: &[TransitionRow], last: usize) -> (usize, usize) {
    let goal = &transitions[last].goal_id;
    let first = transitions[..last].iter().rposition(|t| &t.goal_id != goal).map_or(0, |i| i + 1);
    (first, last)
}

/// Adds the hindsight stop of an episode that did not succeed (`CqlConfig::hindsight_stops`):
/// at the first step whose next frame reached `reward.success_similarity`, a stop taken at
/// that frame, with the reward the reward model gives it (the step's own penalty and the
/// success bonus; a stop ends the episode without moving), inserted after the step. Returns
/// its index, the end of the successful trajectory, or `None` when no frame got there.
fn hindsight_stop(e: &mut EpisodeData, reward: &crate::reward::RewardConfig) -> Option<usize> {
    let k =
        e.transitions.iter().position(|t| !t.stop && t.similarity >= reward.success_similarity)?;
    let t = &e.transitions[k];
    let at = t.step + 1;
    let stop = TransitionRow {
        transition_id: format!("{}:hindsight-stop", t.transition_id),
        step: at,
        obs_id: t.next_obs_id.clone(),
        action: alldaynav_schemas::Waypoints([0.0; 24]),
        stop: true,
        reward: t.reward_step + reward.success_bonus,
        reward_success: reward.success_bonus,
        reward_progress: 0.0,
        reward_collision: 0.0,
        done: true,
        success: true,
        collision: false,
        ..t.clone()
    };
    // A batch encodes every transition's next frame; the stop's is never used (done), and
    // after the episode's last frame there is none, so the stop frame stands in for it.
    if !e.frames.contains_key(&(at + 1)) {
        let frame = e.frames.get(&at)?.clone();
        e.frames.insert(at + 1, frame);
    }
    e.transitions.insert(k + 1, stop);
    Some(k + 1)
}

fn step_rng(seed: u64, step: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ 0xC0_1E ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// The data action: 24 waypoint floats and the stop as +-1.
fn data_action(t: &TransitionRow) -> [f32; ACTION_DIM] {
    let mut a = [0.0; ACTION_DIM];
    a[..24].copy_from_slice(&t.action.0);
    a[24] = if t.stop { 1.0 } else { -1.0 };
    a
}

impl CqlJob {
    pub async fn run(&self, lake: &Lake) -> Result<CqlSummary, JobError> {
        crate::allocator::keep_freed_memory();
        let cfg = &self.config;
        let dev = &self.device;
        if cfg.batch == 0
            || cfg.steps == 0
            || cfg.episodes_per_group == 0
            || cfg.steps_per_group == 0
        {
            return Err(JobError::Config(
                "cql: steps, batch, episodes_per_group and steps_per_group must be at least 1"
                    .into(),
            ));
        }
        let snap = lake.resolve(&AsOf::parse(&cfg.from)).await?;
        let trained_from: Vec<String> =
            ["runs", "episodes", "observations", "transitions", "memory", "gallery"]
                .iter()
                .map(|t| format!("{t}@{}", snap.versions[*t]))
                .collect();
        let transitions = self.transitions(lake, &snap).await?;
        let mut episodes: Vec<String> = transitions
            .iter()
            .map(|t| t.episode_id.clone())
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        episodes.sort();
        std::fs::create_dir_all(&self.files).map_err(|e| io_error(&self.files, e))?;

        // The policy, from the pretrained weights; the critic and its target from the seed.
        let (pc, weights) = self.start_weights(lake).await?;
        let (policy_vars, policy) = self.load_policy(&pc, &weights)?;
        let start_policy = match cfg.critic_state {
            CriticState::Policy => None,
            // Plain tensors, not variables: its forward builds no graph.
            CriticState::Start => {
                Some(alldaynav_models::policy::load_policy_weights(&pc, &weights, dev)?)
            }
        };
        if cfg.history > policy.config().history_window {
            // A policy trained without history (window 0, the shipped one since 2026-12-18)
            // gets none; the batches hold what the policy can attend to.
            warn!(
                history = cfg.history,
                window = policy.config().history_window,
                "cql: the policy's history window is shorter than `history`; batches carry its window"
            );
        }
        let d = policy.config().d_model;
        let critic_vars = VarMap::new();
        let new_critic = |vars: &VarMap, prefix: Option<&str>| {
            let vb = VarBuilder::from_varmap(vars, DType::F32, dev);
            let vb = match prefix {
                Some(p) => vb.pp(p),
                None => vb,
            };
            Critic::new(d + ACTION_DIM, cfg.critic_hidden, cfg.critic_layers, vb)
        };
        let critic = new_critic(&critic_vars, None)?;
        // SAC's second critic lives in the same maps under `q2` (after the first by name, so
        // the first's initial weights are CQL's).
        let sac_mode = cfg.learner == Learner::Sac;
        let critic2 = sac_mode.then(|| new_critic(&critic_vars, Some("q2"))).transpose()?;
        alldaynav_models::tiny::randomise(&critic_vars, cfg.seed, &[])?;
        let target_vars = VarMap::new();
        let target = new_critic(&target_vars, None)?;
        let target2 = sac_mode.then(|| new_critic(&target_vars, Some("q2"))).transpose()?;
        copy_vars(&critic_vars, &target_vars, 1.0)?;
        let mut critic_opt = AdamWState::new(&critic_vars, cfg.optimiser.clone())?;
        let mut policy_opt = AdamWState::new(&policy_vars, cfg.optimiser.clone())?;
        if !cfg.policy_train_only.is_empty() {
            let prefixes = &cfg.policy_train_only;
            policy_opt.retain(|name| prefixes.iter().any(|p| name.starts_with(p.as_str())));
            if policy_opt.variables() == 0 {
                return Err(JobError::Config(format!(
                    "cql: policy_train_only {prefixes:?}: no parameter of the policy starts with \
                     one of them (the action head's are `head.*`, the stop MLP's `stop.*`)"
                )));
            }
            let variables = policy_opt.variables();
            info!(prefixes = ?prefixes, variables, "policy: training only these");
        }
        let mut sac = sac_mode.then(|| SacActor::new(cfg, dev)).transpose()?;

        // A run with checkpoints resumes from its last one: weights, target critic and both
        // optimisers' moments, so it continues exactly as if never stopped.
        let (mut start, mut version, mut losses) = (0u64, 0i64, Vec::<CqlLoss>::new());
        if let Some((row, l)) = self.resume_point(lake).await? {
            let policy_file = self.resolve_path(&row.path);
            let critic_file =
                self.files.join(format!("{}.safetensors", critic_id(cfg, row.train_step as u64)));
            policy_vars.clone().load(&policy_file)?;
            critic_vars.clone().load(&critic_file)?;
            target_vars.clone().load(target_path(&critic_file))?;
            policy_opt.load(&optimiser_path(&policy_file))?;
            critic_opt.load(&optimiser_path(&critic_file))?;
            if let Some(a) = &mut sac {
                let file = sac_path(&critic_file);
                a.vars.load(&file)?;
                a.opt.load(&optimiser_path(&file))?;
            }
            (start, version, losses) = (row.train_step as u64, row.version, l);
            info!(run = %cfg.run_id, step = start, "resuming CQL");
        }
        let known: Vec<RunRow> = lake
            .read(
                None,
                &Scan::default()
                    .filter(format!("run_id = {}", alldaynav_lake::sql_string(&cfg.run_id))),
            )
            .await?;
        if known.is_empty() {
            lake.append(
                &[RunRow {
                    run_id: cfg.run_id.clone(),
                    kind: "train".into(),
                    started_at: alldaynav_lake::now_micros(),
                    seed: cfg.seed as i64,
                    config_json: serde_json::to_string(cfg)?,
                    code_version: env!("CARGO_PKG_VERSION").into(),
                    scene: None,
                    source: format!("lake:{}", cfg.from),
                }],
                &WriteContext::new("cql", &cfg.run_id).reading(&snap, &[]),
            )
            .await?;
        }

        // CQL's critic on the fast MLP (CPU), from the weights and moments as they now are.
        let mut fast = match cfg.learner == Learner::Cql && cfg.fast_critic && dev.is_cpu() {
            true => {
                let mut f = FastCqlCritic::new(cfg, d, &critic_vars, &target_vars)?;
                f.import_moments(&critic_opt)?;
                Some(f)
            }
            false => None,
        };

        let end = self.stop_after.map_or(cfg.steps, |s| s.clamp(start, cfg.steps));
        let bar = crate::progress::bar(cfg.steps, "CQL (gradient steps)");
        bar.set_position(start);
        let t0 = Instant::now();
        let mut group: Option<(u64, Vec<EpisodeData>)> = None;
        let mut last_ckpt = None;
        for step in start..end {
            let g = step / cfg.steps_per_group;
            if group.as_ref().map(|(k, _)| *k) != Some(g) {
                let ids = self.group_ids(&episodes, g);
                group = Some((g, self.load_group(lake, &snap, &transitions, &ids).await?));
            }
            let data = &group.as_ref().expect("loaded").1;
            let mut rng = step_rng(cfg.seed, step);
            let batch = self.batch(&policy, start_policy.as_ref(), data, &mut rng)?;

            let point = match (&mut sac, &critic2, &target2) {
                (Some(actor), Some(critic2), Some(target2)) => {
                    let twins = SacCritics { critic: &critic, critic2, target: &target, target2 };
                    let s = batch.state.detach();
                    let not_done = (1.0 - &batch.done)?;
                    actor.step(
                        cfg,
                        &twins,
                        &batch,
                        &s,
                        &not_done,
                        &mut rng,
                        (&mut critic_opt, &mut policy_opt),
                    )?
                }
                _ => match &mut fast {
                    Some(fast) => fast.step(cfg, &batch, &mut rng, &mut policy_opt)?,
                    None => self.cql_step_graph(
                        (&critic, &target),
                        &batch,
                        &mut rng,
                        (&mut critic_opt, &mut policy_opt),
                    )?,
                },
            };
            let point = CqlLoss { step: step + 1, ..point };
            // The fast critic moves its target itself.
            if fast.is_none() {
                copy_vars(&critic_vars, &target_vars, cfg.tau)?;
            }

            losses.push(point);
            bar.set_message(format!(
                "td {:.3} cql {:.3} Q {:.2}",
                point.td, point.conservative, point.q_data
            ));
            bar.inc(1);
            if (step + 1) % cfg.checkpoint_every == 0 || step + 1 == end {
                version += 1;
                if let Some(fast) = &fast {
                    fast.export(&critic_vars, &target_vars, &mut critic_opt)?;
                }
                let state = TrainState {
                    policy_config: policy.config(),
                    policy: &policy_vars,
                    critic: &critic_vars,
                    target: &target_vars,
                    policy_opt: &policy_opt,
                    critic_opt: &critic_opt,
                    sac: sac.as_ref().map(|a| (&a.vars, &a.opt)),
                };
                last_ckpt = Some(
                    self.checkpoint(lake, &snap, &state, &losses, step + 1, version, &trained_from)
                        .await?,
                );
            }
        }
        bar.finish_and_clear();
        let (policy_checkpoint, critic_checkpoint, policy_path) = match last_ckpt {
            Some(c) => c,
            // Nothing left to train: the run's last checkpoint.
            None => {
                let (row, _) = self
                    .resume_point(lake)
                    .await?
                    .ok_or_else(|| JobError::Config("cql: no checkpoint written".into()))?;
                let path = self.resolve_path(&row.path);
                (row.checkpoint_id, critic_id(cfg, row.train_step as u64), path)
            }
        };
        Ok(CqlSummary {
            run_id: cfg.run_id.clone(),
            resumed_from_step: start,
            steps: end,
            transitions: transitions.len(),
            seconds: t0.elapsed().as_secs_f64(),
            policy_checkpoint,
            critic_checkpoint,
            policy_path,
            trained_from,
            last: losses.last().copied(),
        })
    }

    /// The snapshot's transitions of the chosen runs, with a goal image; refused when none
    /// carries a reward (they were never scored).
    async fn transitions(
        &self,
        lake: &Lake,
        snap: &Snapshot,
    ) -> Result<Vec<TransitionRow>, JobError> {
        let cfg = &self.config;
        let mut filter = "goal_id <> ''".to_string();
        if let Some(r) = &self.round {
            filter = format!(
                "{filter} AND episode_id <= {}",
                alldaynav_lake::sql_string(&r.last_episode)
            );
        }
        if !cfg.runs.is_empty() {
            filter = format!("{filter} AND run_id IN ({})", alldaynav_lake::sql_strings(&cfg.runs));
        }
        let mut trs: Vec<TransitionRow> =
            lake.read(Some(snap.versions["transitions"]), &Scan::default().filter(filter)).await?;
        trs.sort_by(|a, b| a.transition_id.cmp(&b.transition_id));
        if trs.is_empty() {
            return Err(JobError::Config(format!(
                "the snapshot `{}` has no transitions with a goal image{}",
                cfg.from,
                if cfg.runs.is_empty() {
                    String::new()
                } else {
                    format!(" in runs {}", cfg.runs.join(", "))
                }
            )));
        }
        // A run is scored when any of its transitions has a reward; without --runs, only
        // scored runs are used (expert demonstrations and unscored data stay out).
        let scored: BTreeSet<String> =
            trs.iter().filter(|t| t.reward != 0.0).map(|t| t.run_id.clone()).collect();
        if scored.is_empty() {
            let runs: BTreeSet<&str> = trs.iter().map(|t| t.run_id.as_str()).collect();
            return Err(JobError::Config(format!(
                "the transitions of {} carry no rewards: score them with `alldaynav reward --run R`, tag the lake, and train from that tag",
                runs.into_iter().collect::<Vec<_>>().join(", ")
            )));
        }
        if cfg.runs.is_empty() {
            trs.retain(|t| scored.contains(&t.run_id));
        }
        Ok(trs)
    }

    /// Where the start policy comes from: weights and its config from the shipped folder, a
    /// checkpoint row of the lake (config from its `metrics_json`), or a safetensors file
    /// (config from a `config.json` beside it, else the tiny default).
    async fn start_weights(&self, lake: &Lake) -> Result<(PolicyConfig, PathBuf), JobError> {
        let from_file = |w: PathBuf| -> Result<(PolicyConfig, PathBuf), JobError> {
            let pc = match std::fs::read_to_string(w.with_file_name("config.json")) {
                Ok(s) => serde_json::from_str(&s)?,
                Err(_) => PolicyConfig::default(),
            };
            Ok((pc, w))
        };
        let (pc, weights) = match &self.config.init_from {
            None => from_file(self.shipped_policy.join("model.safetensors"))?,
            Some(id) => match crate::checkpoints::policy_checkpoint(lake, id).await? {
                Some(r) => (checkpoint_policy_config(&r.metrics_json)?, self.resolve_path(&r.path)),
                None => from_file(PathBuf::from(id))?,
            },
        };
        if !weights.is_file() {
            return Err(JobError::Config(format!(
                "cql: no policy weights at {} (init_from: a policy checkpoint id of the lake, a safetensors path, or the shipped folder)",
                weights.display()
            )));
        }
        Ok((pc, weights))
    }

    /// The start policy as variables to train.
    fn load_policy(
        &self,
        pc: &PolicyConfig,
        weights: &std::path::Path,
    ) -> Result<(VarMap, VlaPolicy), JobError> {
        let vars = VarMap::new();
        let policy = VlaPolicy::new(pc, VarBuilder::from_varmap(&vars, DType::F32, &self.device))?;
        vars.clone().load(weights)?;
        Ok((vars, policy))
    }

    fn resolve_path(&self, p: &str) -> PathBuf {
        crate::checkpoints::checkpoint_file(&self.files, &self.path_prefix, p)
    }

    /// Which episodes group `g` holds (the order reshuffled each pass).
    fn group_ids(&self, episodes: &[String], g: u64) -> Vec<String> {
        let (per, seed) = (self.config.episodes_per_group, self.config.seed);
        crate::pretrain::episode_group(episodes, per, seed, 24, g)
    }

    /// A group's frames and goal images from the snapshot.
    async fn load_group(
        &self,
        lake: &Lake,
        snap: &Snapshot,
        transitions: &[TransitionRow],
        ids: &[String],
    ) -> Result<Vec<EpisodeData>, JobError> {
        let wanted: BTreeSet<&String> = ids.iter().collect();
        let mut by_ep: BTreeMap<String, EpisodeData> = BTreeMap::new();
        for t in transitions.iter().filter(|t| wanted.contains(&t.episode_id)) {
            let e = by_ep.entry(t.episode_id.clone()).or_insert_with(|| EpisodeData {
                frames: BTreeMap::new(),
                transitions: Vec::new(),
                success_span: None,
            });
            e.transitions.push(t.clone());
        }
        let obs_filter = format!("episode_id IN ({})", alldaynav_lake::sql_strings(ids));
        let obs: Vec<alldaynav_schemas::ObservationRow> = lake
            .read(Some(snap.versions["observations"]), &Scan::default().filter(obs_filter))
            .await?;
        let goals: BTreeSet<String> =
            by_ep.values().flat_map(|e| e.transitions.iter().map(|t| t.goal_id.clone())).collect();
        let images = crate::reward::images_by_id(lake, snap, &obs, &goals).await?;
        for o in obs.into_iter().filter(|o| o.step >= 0) {
            let Some(ep) = o.episode_id.as_ref().and_then(|e| by_ep.get_mut(e)) else { continue };
            let img = image::load_from_memory(&o.image)
                .map_err(|e| JobError::Image(format!("observation {}: {e}", o.obs_id)))?
                .to_rgb8();
            ep.frames.insert(o.step, img);
        }
        let mut out = Vec::new();
        for (_, mut e) in by_ep {
            let succeeded = e.transitions.iter().any(|t| t.success);
            e.transitions
                .retain(|t| e.frames.contains_key(&t.step) && e.frames.contains_key(&(t.step + 1)));
            e.transitions.sort_by_key(|t| t.step);
            // Episodes may share a goal (a gallery image, a memory entry): each gets a copy.
            for t in &e.transitions {
                let key = goal_key(&t.goal_id);
                if let (false, Some(img)) = (e.frames.contains_key(&key), images.get(&t.goal_id)) {
                    e.frames.insert(key, img.clone());
                }
            }
            if e.transitions.is_empty() {
                continue;
            }
            let last = match succeeded {
                true => Some(e.transitions.len() - 1),
                false if self.config.hindsight_stops => hindsight_stop(&mut e, &self.config.reward),
                false => None,
            };
            e.success_span = last.map(|last| success_span(&e.transitions, last));
            out.push(e);
        }
        Ok(out)
    }

    /// Draws a batch and runs the policy on it: the states and actions of the losses.
    fn batch(
        &self,
        policy: &VlaPolicy,
        start_policy: Option<&VlaPolicy>,
        data: &[EpisodeData],
        rng: &mut ChaCha8Rng,
    ) -> Result<Batch, JobError> {
        let cfg = &self.config;
        let dev = &self.device;
        let pc = policy.config();
        let all: Vec<(usize, usize)> = data
            .iter()
            .enumerate()
            .flat_map(|(e, d)| (0..d.transitions.len()).map(move |i| (e, i)))
            .collect();
        if all.is_empty() {
            return Err(JobError::Config(
                "cql: a group of episodes has no usable transitions".into(),
            ));
        }
        // SERL's batches: a share from the agent's own successful trajectories (while it has
        // any), the rest uniform.
        let succeeded: Vec<(usize, usize)> =
            all.iter().copied().filter(|&(e, i)| data[e].in_success(i)).collect();
        let n_succeeded = if succeeded.is_empty() {
            0
        } else {
            ((cfg.batch as f64 * cfg.success_share).round() as usize).min(cfg.batch)
        };
        let picks: Vec<(usize, usize)> = (0..cfg.batch)
            .map(|k| {
                let from = if k < n_succeeded { &succeeded } else { &all };
                from[rng.random_range(0..from.len())]
            })
            .collect();
        // Frames to encode: each sample's goal, current and next frame, and the history of both.
        let mut slots = FrameSlots::default();
        let mut samples = Vec::with_capacity(picks.len());
        // (slot, age) of the history frames before `step` that the episode has.
        let hist = |e: usize, step: i64, slots: &mut FrameSlots| {
            let from = (step - cfg.history.min(pc.history_window) as i64).max(0);
            (from..step)
                .filter(|s| data[e].frames.contains_key(s))
                .map(|s| (slots.slot((e, s)), (step - s) as usize))
                .collect::<Vec<_>>()
        };
        // The goal and current frames, the only ones the policy's loss reaches, take the first
        // slots: only they are encoded in the graph the backward walks (the next and
        // history-only frames are read without gradient).
        let reached: Vec<(usize, usize)> = picks
            .iter()
            .map(|&(e, i)| {
                let t = &data[e].transitions[i];
                (slots.slot((e, goal_key(&t.goal_id))), slots.slot((e, t.step)))
            })
            .collect();
        let n_reached = slots.keys.len();
        for (&(e, i), (goal, current)) in picks.iter().zip(reached) {
            let t = &data[e].transitions[i];
            let next = slots.slot((e, t.step + 1));
            let history = hist(e, t.step, &mut slots);
            let next_history = hist(e, t.step + 1, &mut slots);
            samples.push(Sample { goal, current, next, history, next_history });
        }
        let keys = slots.keys;
        let imgs = {
            use rayon::prelude::*;
            keys.par_iter()
                .map(|(e, s)| image_tensor(&data[*e].frames[s], pc, dev))
                .collect::<candle_core::Result<Vec<_>>>()?
        };
        let frames = Tensor::cat(&imgs, 0)?;
        let pick = |ix: Vec<u32>, t: &Tensor| -> candle_core::Result<Tensor> {
            let n = ix.len();
            t.index_select(&Tensor::from_vec(ix, n, dev)?, 0)
        };

        // Shards of samples that share no goal or current frame: each encodes its own, runs
        // its forward and later its backward on one of rayon's threads (products on that
        // thread alone), as pretraining's `batch_grads` does. The next and history-only
        // frames, read without gradient, are encoded apart in chunks.
        let links: Vec<Vec<(u8, usize)>> =
            samples.iter().map(|s| vec![(0, s.goal), (0, s.current)]).collect();
        let shards = match cfg.shard_samples {
            0 => 1,
            k => samples.len().div_ceil(k),
        };
        let groups = crate::pretrain::shards_sharing_nothing(&links, shards);
        // Each shard's frames with gradient (its samples' goal and current slots, ascending).
        let shard_slots: Vec<Vec<usize>> = groups
            .iter()
            .map(|g| {
                let set: BTreeSet<usize> =
                    g.iter().flat_map(|&i| [samples[i].goal, samples[i].current]).collect();
                set.into_iter().collect()
            })
            .collect();
        let rest: Vec<usize> = (n_reached..keys.len()).collect();
        let jobs: Vec<(&[usize], bool)> = shard_slots
            .iter()
            .map(|s| (&s[..], true))
            .chain(rest.chunks(SHARD_SAMPLES).map(|c| (c, false)))
            .collect();
        let encoded = on_shards(&jobs, |&(slots, graph)| {
            let ix = slots.iter().map(|&s| s as u32).collect();
            let tokens = policy.encode_frames(&pick(ix, &frames)?)?;
            Ok(if graph { tokens } else { tokens.detach() })
        })?;
        // Every frame's tokens without gradient, by slot (a reached frame is in one shard).
        let mut row_of = vec![0u32; keys.len()];
        for (r, &slot) in jobs.iter().flat_map(|(slots, _)| slots.iter()).enumerate() {
            row_of[slot] = r as u32;
        }
        let detached: Vec<Tensor> = encoded.iter().map(|t| t.detach()).collect();
        let table = pick(row_of, &Tensor::cat(&detached, 0)?)?;
        let pooled = policy.pool_history(&table)?;
        let history = |hs: Vec<&Vec<(usize, usize)>>| history_tokens(policy, &pooled, &hs);
        let as_action =
            |o: &alldaynav_models::policy::PolicyOutput| -> candle_core::Result<Tensor> {
                let b = o.stop_logit.dim(0)?;
                Tensor::cat(&[o.waypoints.reshape((b, 24))?, o.stop_logit.tanh()?.unsqueeze(1)?], 1)
            };
        // Each shard's forward on its own samples (the next step's without gradient).
        let shard_jobs: Vec<(&Vec<usize>, &Vec<usize>, &Tensor)> =
            groups.iter().zip(&shard_slots).zip(&encoded).map(|((g, s), t)| (g, s, t)).collect();
        let outputs = on_shards(&shard_jobs, |&(members, slots, tokens)| {
            let local = |slot: usize| slots.binary_search(&slot).expect("the shard's slot") as u32;
            // A field of each of the shard's samples (a slot).
            let of = |f: fn(&Sample) -> usize| -> Vec<u32> {
                members.iter().map(|&i| f(&samples[i]) as u32).collect()
            };
            let in_shard = |slots: Vec<u32>| slots.into_iter().map(|s| local(s as usize)).collect();
            let goal = pick(in_shard(of(|s| s.goal)), tokens)?;
            let current = pick(in_shard(of(|s| s.current)), tokens)?;
            let next = pick(of(|s| s.next), &table)?;
            // An early-fusion policy also reads the goal and current frames themselves.
            let fused = |now: Vec<u32>| -> candle_core::Result<Option<Tensor>> {
                if !pc.early_fusion {
                    return Ok(None);
                }
                policy.fuse(&pick(of(|s| s.goal), &frames)?, &pick(now, &frames)?)
            };
            let h = history(members.iter().map(|&i| &samples[i].history).collect())?;
            let out = policy.forward_batch(
                &goal,
                &current,
                h.as_ref().map(|(a, b)| (a, b)),
                fused(of(|s| s.current))?.as_ref(),
            )?;
            let nh = history(members.iter().map(|&i| &samples[i].next_history).collect())?;
            let next_out = policy.forward_batch(
                &goal.detach(),
                &next,
                nh.as_ref().map(|(a, b)| (a, b)),
                fused(of(|s| s.next))?.map(|f| f.detach()).as_ref(),
            )?;
            Ok(BatchShard {
                rows: members.iter().map(|&i| i as u32).collect(),
                state: out.state.clone(),
                policy_action: as_action(&out)?,
                next_state: next_out.state.detach(),
                next_action: as_action(&next_out)?.detach(),
            })
        })?;
        // The whole batch in the samples' order (through the shards' graphs): sample i is row
        // at[i] of the shards' rows end to end.
        let mut at = vec![0u32; samples.len()];
        for (r, &i) in outputs.iter().flat_map(|o| o.rows.iter()).enumerate() {
            at[i as usize] = r as u32;
        }
        let whole = |part: fn(&BatchShard) -> &Tensor| -> candle_core::Result<Tensor> {
            if outputs.len() == 1 {
                return Ok(part(&outputs[0]).clone());
            }
            let parts: Vec<Tensor> = outputs.iter().map(|o| part(o).clone()).collect();
            pick(at.clone(), &Tensor::cat(&parts, 0)?)
        };
        let (mut state, policy_action) = (whole(|o| &o.state)?, whole(|o| &o.policy_action)?);
        let (mut next_state, next_action) = (whole(|o| &o.next_state)?, whole(|o| &o.next_action)?);
        if let Some(start) = start_policy {
            (state, next_state) = start_policy_states(start, &frames, &samples)?;
        }
        let b = samples.len();
        let rows: Vec<&TransitionRow> =
            picks.iter().map(|&(e, i)| &data[e].transitions[i]).collect();
        let action: Vec<f32> = rows.iter().flat_map(|t| data_action(t)).collect();
        let successful: Vec<f32> =
            picks.iter().map(|&(e, i)| if data[e].in_success(i) { 1.0 } else { 0.0 }).collect();
        let n_successful = successful.iter().sum::<f32>() as f64;
        Ok(Batch {
            state,
            policy_action,
            next_state,
            next_action,
            action: Tensor::from_vec(action, (b, ACTION_DIM), dev)?,
            reward: Tensor::from_vec(rows.iter().map(|t| t.reward).collect::<Vec<_>>(), b, dev)?,
            done: Tensor::from_vec(
                rows.iter().map(|t| if t.done { 1.0f32 } else { 0.0 }).collect::<Vec<_>>(),
                b,
                dev,
            )?,
            successful: Tensor::from_vec(successful, b, dev)?,
            n_successful,
            shards: if outputs.len() > 1 { outputs } else { Vec::new() },
        })
    }

    /// `logsumexp_j [Q(s, a_j) - log mu(a_j)] - log 2n` over `n` uniform and `n` Gaussian
    /// proposals around the policy's action: [B].
    fn logsumexp_proposals(
        &self,
        critic: &Critic,
        s: &Tensor,
        pi: &Tensor,
        rng: &mut ChaCha8Rng,
    ) -> Result<Tensor, JobError> {
        let cfg = &self.config;
        let (b, d) = s.dims2()?;
        let n = cfg.proposal_actions.max(1);
        let dev = s.device();
        let p = Proposals::draw(rng, b, n);
        let uniform = Tensor::from_vec(p.uniform, (b * n, ACTION_DIM), dev)?;
        let noise = Tensor::from_vec(p.noise, (b, n, ACTION_DIM), dev)?;
        let sigma = cfg.policy_noise;
        let around = pi
            .unsqueeze(1)?
            .broadcast_add(&(&noise * sigma)?)?
            .clamp(-1.0, 1.0)?
            .reshape((b * n, ACTION_DIM))?;
        let s_rep = s.unsqueeze(1)?.repeat((1, n, 1))?.reshape((b * n, d))?;
        let q_u = critic.q(&s_rep, &uniform)?.reshape((b, n))?;
        let q_p = critic.q(&s_rep, &around)?.reshape((b, n))?;
        // log densities: uniform 2^-25; the Gaussian's at the drawn noise (the clamp ignored).
        let log_u = -(ACTION_DIM as f64) * std::f64::consts::LN_2;
        let log_p = ((noise.sqr()?.sum(D::Minus1)? * -0.5)?
            - (ACTION_DIM as f64) * (sigma.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln()))?;
        let all = Tensor::cat(&[(q_u - log_u)?, (q_p - log_p)?], 1)?;
        let m = all.max_keepdim(1)?.detach();
        let lse = (all.broadcast_sub(&m)?.exp()?.sum(1)?.log()? + m.squeeze(1)?)?;
        Ok((lse - ((2 * n) as f64).ln())?)
    }

    /// One CQL step as a candle graph: the critic on TD to the EMA target plus the
    /// conservative term, then the policy up the updated critic's hill and held near the
    /// successful data (`cql_fast` is the same step on the fast MLP). The target's EMA is the
    /// caller's.
    pub(crate) fn cql_step_graph(
        &self,
        (critic, target): (&Critic, &Critic),
        batch: &Batch,
        rng: &mut ChaCha8Rng,
        (critic_opt, policy_opt): (&mut AdamWState, &mut AdamWState),
    ) -> Result<CqlLoss, JobError> {
        let cfg = &self.config;
        let s = batch.state.detach();
        let not_done = (1.0 - &batch.done)?;
        // Critic: TD error to the EMA target, plus the conservative term.
        let q_data = critic.q(&s, &batch.action)?;
        let q_next = target.q(&batch.next_state, &batch.next_action)?.detach();
        let y = (&batch.reward + ((&not_done * q_next)? * cfg.gamma)?)?;
        let td = (&q_data - &y)?.sqr()?.mean_all()?;
        let lse = self.logsumexp_proposals(critic, &s, &batch.policy_action.detach(), rng)?;
        let gap = match cfg.conservative_gap_floor {
            None => (&lse - &q_data)?,
            Some(f) => (&lse - &q_data)?.maximum(f)?,
        };
        let conservative = (gap.mean_all()? * cfg.alpha)?;
        let critic_loss = (&td + &conservative)?;
        critic_opt.update(&critic_loss.backward()?, cfg.critic_lr)?;

        // Policy: up the critic's hill, held near the successful data.
        let pi = &batch.policy_action;
        let pi = match cfg.stop_from_q {
            true => pi.clone(),
            false => Tensor::cat(&[pi.narrow(1, 0, 24)?, pi.narrow(1, 24, 1)?.detach()], 1)?,
        };
        let q_pi = critic.q(&s, &pi)?;
        let bc = batch.bc_loss()?;
        let policy_loss = ((q_pi.mean_all()?.neg()?) + (&bc * cfg.bc_weight)?)?;
        policy_opt.update(&policy_loss.backward()?, cfg.policy_lr)?;
        Ok(CqlLoss {
            step: 0,
            critic: critic_loss.to_scalar()?,
            td: td.to_scalar()?,
            conservative: conservative.to_scalar()?,
            policy: policy_loss.to_scalar()?,
            bc: bc.to_scalar()?,
            q_data: q_data.mean_all()?.to_scalar()?,
            temperature: 0.0,
        })
    }

    /// The run's latest policy checkpoint row and loss history; a run made with another
    /// config is refused.
    async fn resume_point(
        &self,
        lake: &Lake,
    ) -> Result<Option<(CheckpointRow, Vec<CqlLoss>)>, JobError> {
        // A lifelong round continues whatever the last round's total steps and snapshot.
        let round = self.round.is_some();
        let normalise = move |c: &mut CqlConfig| {
            if round {
                c.steps = 0;
                c.from.clear();
            }
        };
        crate::checkpoints::resume_point(
            lake,
            &self.config.run_id,
            &self.config,
            "CQL run",
            normalise,
        )
        .await
    }

    #[allow(clippy::too_many_arguments)]
    async fn checkpoint(
        &self,
        lake: &Lake,
        snap: &Snapshot,
        state: &TrainState<'_>,
        losses: &[CqlLoss],
        step: u64,
        version: i64,
        trained_from: &[String],
    ) -> Result<(String, String, PathBuf), JobError> {
        let cfg = &self.config;
        let metrics = serde_json::to_string(&serde_json::json!({
            "lake_version": snap.lake_version,
            "from": cfg.from,
            "config": cfg,
            // What a loader needs to rebuild the policy (see `checkpoint_policy_config`).
            "policy": state.policy_config,
            "losses": losses,
            "round": self.round,
        }))?;
        let mut rows = Vec::new();
        let mut out = Vec::new();
        for (kind, vars, opt) in
            [("policy", state.policy, state.policy_opt), ("critic", state.critic, state.critic_opt)]
        {
            let id = if kind == "policy" {
                format!("{}-s{step:06}", cfg.run_id)
            } else {
                critic_id(cfg, step)
            };
            let file = format!("{id}.safetensors");
            let path = self.files.join(&file);
            vars.save(&path)?;
            opt.save(&optimiser_path(&path))?;
            if kind == "critic" {
                state.target.save(target_path(&path))?;
                if let Some((vars, opt)) = state.sac {
                    let file = sac_path(&path);
                    vars.save(&file)?;
                    opt.save(&optimiser_path(&file))?;
                }
            }
            rows.push(CheckpointRow {
                checkpoint_id: id.clone(),
                run_id: cfg.run_id.clone(),
                kind: kind.into(),
                version,
                path: format!("{}{file}", self.path_prefix),
                trained_from: trained_from.to_vec(),
                train_step: step as i64,
                metrics_json: metrics.clone(),
                created_at: alldaynav_lake::now_micros(),
            });
            out.push((id, path));
        }
        lake.append(
            &rows,
            &WriteContext::new("cql", &cfg.run_id)
                .reading(
                    snap,
                    &["runs", "episodes", "observations", "transitions", "memory", "gallery"],
                )
                .with_params(cfg),
        )
        .await?;
        write_cql_curves(&self.files, &cfg.run_id, cfg.alpha, losses)?;
        info!(step, checkpoint = %out[0].0, "CQL checkpoints");
        let (critic_id, _) = out.pop().expect("two");
        let (policy_id, policy_path) = out.pop().expect("two");
        Ok((policy_id, critic_id, policy_path))
    }
}

/// What a checkpoint saves: both networks, the target critic and both optimisers.
struct TrainState<'a> {
    policy_config: &'a PolicyConfig,
    policy: &'a VarMap,
    critic: &'a VarMap,
    target: &'a VarMap,
    policy_opt: &'a AdamWState,
    critic_opt: &'a AdamWState,
    /// SAC's actor std and temperature, and their optimiser.
    sac: Option<(&'a VarMap, &'a AdamWState)>,
}

/// SAC's actor parameters beside a critic checkpoint: `<name>.sac.safetensors`.
fn sac_path(critic: &std::path::Path) -> PathBuf {
    critic.with_extension("sac.safetensors")
}

/// SAC's two critics and their targets.
struct SacCritics<'a> {
    critic: &'a Critic,
    critic2: &'a Critic,
    target: &'a Critic,
    target2: &'a Critic,
}

/// What SAC adds to the policy: a per-dimension log std of the Gaussian around its action
/// and the log temperature, with their own optimiser (no weight decay).
struct SacActor {
    vars: VarMap,
    log_std: Tensor,
    log_temperature: Tensor,
    opt: AdamWState,
}

/// `log N(mu + std * eps; mu, std)` summed over the action: [B] from `eps` [B, 25].
fn gaussian_log_prob(eps: &Tensor, log_std: &Tensor) -> candle_core::Result<Tensor> {
    let k = eps.dim(1)? as f64;
    let quad = (eps.sqr()?.sum(1)? * -0.5)?;
    quad.broadcast_sub(&log_std.sum_all()?)? - 0.5 * k * (2.0 * std::f64::consts::PI).ln()
}

impl SacActor {
    fn new(cfg: &CqlConfig, dev: &Device) -> Result<Self, JobError> {
        let vars = VarMap::new();
        let log_std = vars.get(
            ACTION_DIM,
            "log_std",
            candle_nn::Init::Const(cfg.sac_init_std.ln()),
            DType::F32,
            dev,
        )?;
        let log_temperature = vars.get(
            1,
            "log_temperature",
            candle_nn::Init::Const(cfg.sac_init_temperature.ln()),
            DType::F32,
            dev,
        )?;
        let opt =
            AdamWState::new(&vars, AdamWSettings { weight_decay: 0.0, ..cfg.optimiser.clone() })?;
        Ok(Self { vars, log_std, log_temperature, opt })
    }

    fn noise(rng: &mut ChaCha8Rng, b: usize, dev: &Device) -> candle_core::Result<Tensor> {
        let v: Vec<f32> = (0..b * ACTION_DIM).map(|_| standard_normal(rng)).collect();
        Tensor::from_vec(v, (b, ACTION_DIM), dev)
    }

    /// One SAC step: the twin critics on the soft TD target, then the actor (the policy and
    /// the log std) and the temperature on one backward pass. `s` is the detached state.
    #[allow(clippy::too_many_arguments)]
    fn step(
        &mut self,
        cfg: &CqlConfig,
        q: &SacCritics<'_>,
        batch: &Batch,
        s: &Tensor,
        not_done: &Tensor,
        rng: &mut ChaCha8Rng,
        (critic_opt, policy_opt): (&mut AdamWState, &mut AdamWState),
    ) -> Result<CqlLoss, JobError> {
        let dev = s.device();
        let b = s.dim(0)?;
        let log_std = self.log_std.clamp(-5f32, 1f32)?;
        let std = log_std.exp()?;
        let temperature = self.log_temperature.exp()?.detach();

        // Critics: soft TD target from the targets' minimum at a sampled next action.
        let eps_next = Self::noise(rng, b, dev)?;
        let a_next =
            (&batch.next_action + eps_next.broadcast_mul(&std.detach())?)?.clamp(-1f32, 1f32)?;
        let logp_next = gaussian_log_prob(&eps_next, &log_std.detach())?;
        let q_next = q
            .target
            .q(&batch.next_state, &a_next)?
            .minimum(&q.target2.q(&batch.next_state, &a_next)?)?;
        let soft = (q_next - logp_next.broadcast_mul(&temperature)?)?.detach();
        let y = (&batch.reward + ((not_done * soft)? * cfg.gamma)?)?;
        let q1 = q.critic.q(s, &batch.action)?;
        let q2 = q.critic2.q(s, &batch.action)?;
        let td = ((&q1 - &y)?.sqr()?.mean_all()? + (&q2 - &y)?.sqr()?.mean_all()?)?;
        critic_opt.update(&td.backward()?, cfg.critic_lr)?;

        // Actor and temperature (the critics' gradients from this pass are not applied).
        let eps = Self::noise(rng, b, dev)?;
        let a_pi = (&batch.policy_action + eps.broadcast_mul(&std)?)?.clamp(-1f32, 1f32)?;
        let logp = gaussian_log_prob(&eps, &log_std)?;
        let q_pi = q.critic.q(s, &a_pi)?.minimum(&q.critic2.q(s, &a_pi)?)?;
        let actor = (logp.broadcast_mul(&temperature)? - q_pi)?.mean_all()?;
        let target_entropy = -(ACTION_DIM as f64);
        let temperature_loss = self
            .log_temperature
            .broadcast_mul(&(logp.detach() + target_entropy)?)?
            .neg()?
            .mean_all()?;
        let grads = (&actor + &temperature_loss)?.backward()?;
        policy_opt.update(&grads, cfg.policy_lr)?;
        self.opt.update(&grads, cfg.sac_lr)?;
        Ok(CqlLoss {
            step: 0,
            critic: td.to_scalar()?,
            td: td.to_scalar()?,
            conservative: 0.0,
            policy: actor.to_scalar()?,
            bc: 0.0,
            q_data: q1.mean_all()?.to_scalar()?,
            temperature: temperature.squeeze(0)?.to_scalar()?,
        })
    }
}

fn critic_id(cfg: &CqlConfig, step: u64) -> String {
    format!("{}-critic-s{step:06}", cfg.run_id)
}

/// The target critic beside a critic checkpoint: `<name>.target.safetensors`.
fn target_path(critic: &std::path::Path) -> PathBuf {
    critic.with_extension("target.safetensors")
}

/// `<run>-loss.csv` and the curves of the TD error, the conservative term, the policy loss
/// and mean Q of the data as SVG and PNG.
fn write_cql_curves(
    dir: &std::path::Path,
    run: &str,
    alpha: f64,
    losses: &[CqlLoss],
) -> Result<(), JobError> {
    use alldaynav_queries::plot::Series;
    let mut csv = String::from("step,critic,td,conservative,policy,bc,q_data\n");
    for l in losses {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{}\n",
            l.step, l.critic, l.td, l.conservative, l.policy, l.bc, l.q_data
        ));
    }
    let series = |name: &str, f: &dyn Fn(&CqlLoss) -> f32| -> Series {
        Series {
            name: name.into(),
            points: losses.iter().map(|l| (l.step as f64, f(l) as f64)).collect(),
        }
    };
    crate::pretrain::write_curves(
        dir,
        run,
        &format!("{run}: CQL losses (25-step mean)"),
        &csv,
        vec![
            series("TD error", &|l| l.td),
            // Divided by alpha: the logsumexp gap itself, on the scale of the others.
            series("CQL gap (/ alpha)", &|l| l.conservative / alpha.max(1e-9) as f32),
            series("policy loss", &|l| l.policy),
            series("mean Q(data)", &|l| l.q_data),
        ],
    )
}

/// A standard normal draw (Box-Muller).
fn standard_normal(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// A sample of a batch: the frame slots of its goal, current and next frames, and its
/// history's and its next step's history's (slot, age).
struct Sample {
    goal: usize,
    current: usize,
    next: usize,
    history: Vec<(usize, usize)>,
    next_history: Vec<(usize, usize)>,
}

/// The pooled history tokens [B, 4 n, d] and their attention bias [B, 4 n] of the samples'
/// histories `hs` ((slot, age) each, the shorter ones masked at the front), from the pooled
/// tokens [frames, 4, d] by slot; `None` when no sample has history.
fn history_tokens(
    policy: &VlaPolicy,
    pooled: &Tensor,
    hs: &[&Vec<(usize, usize)>],
) -> candle_core::Result<Option<(Tensor, Tensor)>> {
    let hmax = hs.iter().map(|h| h.len()).max().unwrap_or(0);
    if hmax == 0 {
        return Ok(None);
    }
    let (b, d, dev) = (hs.len(), policy.config().d_model, pooled.device());
    let (mut hidx, mut hbias) =
        (Vec::with_capacity(b * hmax * 4), Vec::with_capacity(b * hmax * 4));
    for h in hs {
        for _ in 0..hmax - h.len() {
            hidx.extend([0u32; 4]);
            hbias.extend([MASKED; 4]);
        }
        for (f, age) in h.iter() {
            hidx.extend((0..4).map(|q| (f * 4 + q) as u32));
            hbias.extend([policy.decay(*age); 4]);
        }
    }
    let flat = pooled.reshape((pooled.dim(0)? * 4, d))?;
    let n = hidx.len();
    let h = flat.index_select(&Tensor::from_vec(hidx, n, dev)?, 0)?.reshape((b, hmax * 4, d))?;
    Ok(Some((h, Tensor::from_vec(hbias, (b, hmax * 4), dev)?)))
}

/// The readout states [B, d] of the samples and of their next steps by `start`, the start
/// policy kept fixed (`critic_state: start`), without gradient. `frames` are the batch's
/// images by slot.
fn start_policy_states(
    start: &VlaPolicy,
    frames: &Tensor,
    samples: &[Sample],
) -> Result<(Tensor, Tensor), JobError> {
    let dev = frames.device();
    let n = frames.dim(0)?;
    let chunks: Vec<(usize, usize)> =
        (0..n).step_by(SHARD_SAMPLES).map(|s| (s, SHARD_SAMPLES.min(n - s))).collect();
    let encoded = on_shards(&chunks, |&(s, len)| {
        Ok(start.encode_frames(&frames.narrow(0, s, len)?)?.detach())
    })?;
    let table = Tensor::cat(&encoded, 0)?;
    let pooled = start.pool_history(&table)?;
    let pick = |f: fn(&Sample) -> usize, t: &Tensor| -> candle_core::Result<Tensor> {
        let ix: Vec<u32> = samples.iter().map(|x| f(x) as u32).collect();
        let b = ix.len();
        t.index_select(&Tensor::from_vec(ix, b, dev)?, 0)
    };
    let goal = pick(|x| x.goal, &table)?;
    let state_at = |now: fn(&Sample) -> usize,
                    hist: fn(&Sample) -> &Vec<(usize, usize)>|
     -> candle_core::Result<Tensor> {
        let hs: Vec<&Vec<(usize, usize)>> = samples.iter().map(hist).collect();
        let h = history_tokens(start, &pooled, &hs)?;
        let fused = match start.config().early_fusion {
            true => start.fuse(&pick(|x| x.goal, frames)?, &pick(now, frames)?)?,
            false => None,
        };
        let out = start.forward_batch(
            &goal,
            &pick(now, &table)?,
            h.as_ref().map(|(a, b)| (a, b)),
            fused.as_ref(),
        )?;
        Ok(out.state.detach())
    };
    Ok((state_at(|x| x.current, |x| &x.history)?, state_at(|x| x.next, |x| &x.next_history)?))
}

/// Goal images live beside an episode's frames under negative keys (frames are steps >= 0).
fn goal_key(goal_id: &str) -> i64 {
    // A stable hash of the id, kept negative.
    let h = goal_id
        .bytes()
        .fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
    -1 - (h >> 2) as i64
}

/// The distinct frames of a batch, (episode, step key), each encoded once.
#[derive(Default)]
struct FrameSlots {
    keys: Vec<(usize, i64)>,
    index: BTreeMap<(usize, i64), usize>,
}

impl FrameSlots {
    fn slot(&mut self, k: (usize, i64)) -> usize {
        let keys = &mut self.keys;
        *self.index.entry(k).or_insert_with(|| {
            keys.push(k);
            keys.len() - 1
        })
    }
}

pub(crate) struct Batch {
    /// [B, d] with gradient (the policy's readout).
    pub(crate) state: Tensor,
    /// [B, 25] with gradient.
    pub(crate) policy_action: Tensor,
    pub(crate) next_state: Tensor,
    pub(crate) next_action: Tensor,
    pub(crate) action: Tensor,
    pub(crate) reward: Tensor,
    pub(crate) done: Tensor,
    pub(crate) successful: Tensor,
    pub(crate) n_successful: f64,
    /// The shards the batch was built in, each with its own graph (empty: one graph, the
    /// whole batch's).
    pub(crate) shards: Vec<BatchShard>,
}

/// Samples of a batch whose frames were encoded and run together (see `CqlJob::batch`).
pub(crate) struct BatchShard {
    /// The batch rows of the shard's samples, in the shard's order.
    pub(crate) rows: Vec<u32>,
    /// [n, d] and [n, 25] with gradient, through the shard's own graph.
    pub(crate) state: Tensor,
    pub(crate) policy_action: Tensor,
    next_state: Tensor,
    next_action: Tensor,
}

impl Batch {
    /// BC: the policy action's mean squared error to the data action over the transitions
    /// of successful episodes.
    pub(crate) fn bc_loss(&self) -> candle_core::Result<Tensor> {
        Self::bc_of(&self.policy_action, &self.action, &self.successful, self.n_successful)
    }

    fn bc_of(
        pi: &Tensor,
        action: &Tensor,
        successful: &Tensor,
        n: f64,
    ) -> candle_core::Result<Tensor> {
        let err = (pi - action)?.sqr()?.mean(1)?;
        (err * successful)?.sum_all()? / n.max(1.0)
    }

    /// The gradients of the policy's surrogate `sum(pi * dq_da) + bc_weight * BC` (`dq_da`:
    /// [B, 25] row-major), by the shards' graphs side by side where the batch has shards:
    /// each shard's part of the sum and of the BC (over the whole batch's successful count)
    /// on one of rayon's threads, the parts' gradients summed in the shards' order.
    pub(crate) fn surrogate_grads(
        &self,
        dq_da: Vec<f32>,
        bc_weight: f64,
    ) -> Result<candle_core::backprop::GradStore, JobError> {
        let dev = self.policy_action.device();
        let b = self.policy_action.dim(0)?;
        if self.shards.is_empty() {
            let da = Tensor::from_vec(dq_da, (b, ACTION_DIM), dev)?;
            let q_term = (&self.policy_action * &da)?.sum_all()?;
            return Ok((q_term + (self.bc_loss()? * bc_weight)?)?.backward()?);
        }
        let parts = on_shards(&self.shards, |shard| {
            let n = shard.rows.len();
            let rows = Tensor::from_vec(shard.rows.clone(), n, dev)?;
            let da: Vec<f32> = shard
                .rows
                .iter()
                .flat_map(|&r| {
                    dq_da[r as usize * ACTION_DIM..(r as usize + 1) * ACTION_DIM].to_vec()
                })
                .collect();
            let da = Tensor::from_vec(da, (n, ACTION_DIM), dev)?;
            let q_term = (&shard.policy_action * &da)?.sum_all()?;
            let bc = Self::bc_of(
                &shard.policy_action,
                &self.action.index_select(&rows, 0)?,
                &self.successful.index_select(&rows, 0)?,
                self.n_successful,
            )?;
            (q_term + (bc * bc_weight)?)?.backward()
        })?;
        let mut parts = parts.into_iter();
        let mut grads = parts.next().expect("a shard or more");
        for g in parts {
            grads.extend(g)?;
        }
        Ok(grads)
    }
}

/// `f` on each of `jobs`, on rayon's threads with each job's products on its thread alone;
/// the results in the jobs' order.
fn on_shards<J: Sync, R: Send>(
    jobs: &[J],
    f: impl Fn(&J) -> candle_core::Result<R> + Sync,
) -> Result<Vec<R>, JobError> {
    use rayon::prelude::*;
    Ok(jobs
        .par_iter()
        .map(|j| alldaynav_models::blas::with_product_threads(1, || f(j)))
        .collect::<candle_core::Result<Vec<R>>>()?)
}

/// The conservative term's random actions for `b` states: `n` uniform on [-1, 1]^25 per
/// state (`[b * n, 25]`), then the standard normal noise of `n` actions around the policy's
/// (`[b, n, 25]`), in that order from the step's RNG.
pub(crate) struct Proposals {
    pub(crate) uniform: Vec<f32>,
    pub(crate) noise: Vec<f32>,
}

impl Proposals {
    pub(crate) fn draw(rng: &mut ChaCha8Rng, b: usize, n: usize) -> Self {
        let uniform = (0..b * n * ACTION_DIM).map(|_| rng.random_range(-1.0f32..=1.0)).collect();
        let noise = (0..b * n * ACTION_DIM).map(|_| standard_normal(rng)).collect();
        Self { uniform, noise }
    }
}

/// `to = (1 - tau) to + tau from`, variable by variable (tau 1: a copy).
pub(crate) fn copy_vars(from: &VarMap, to: &VarMap, tau: f64) -> Result<(), JobError> {
    let src = from.data().lock().map_err(|_| JobError::Config("var map poisoned".into()))?;
    let dst = to.data().lock().map_err(|_| JobError::Config("var map poisoned".into()))?;
    for (name, v) in dst.iter() {
        let s = src
            .get(name)
            .ok_or_else(|| JobError::Config(format!("critic parameter {name} missing")))?;
        let next = if tau >= 1.0 {
            s.as_tensor().clone()
        } else {
            ((v.as_tensor() * (1.0 - tau))? + (s.as_tensor() * tau)?)?
        };
        v.set(&next.detach())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A CPU job of `config` for the parts that need no lake or files.
    fn lake_free_job(config: CqlConfig) -> CqlJob {
        CqlJob {
            config,
            files: PathBuf::new(),
            path_prefix: String::new(),
            shipped_policy: PathBuf::new(),
            device: Device::Cpu,
            stop_after: None,
            round: None,
        }
    }

    /// An unsuccessful episode of `sims.len()` steps (similarity after each step as given),
    /// frames 0..=len, one goal.
    fn episode_with_similarities(sims: &[f32]) -> EpisodeData {
        let frames = (0..=sims.len() as i64)
            .map(|s| (s, RgbImage::from_pixel(2, 2, image::Rgb([s as u8; 3]))))
            .collect();
        let transitions = sims
            .iter()
            .enumerate()
            .map(|(s, &similarity)| TransitionRow {
                transition_id: format!("t{s}"),
                run_id: "r".into(),
                episode_id: "e".into(),
                step: s as i64,
                obs_id: format!("o{s}"),
                next_obs_id: format!("o{}", s + 1),
                goal_id: "g".into(),
                action: alldaynav_schemas::Waypoints([0.5; 24]),
                stop: false,
                reward: -0.11,
                reward_success: 0.0,
                reward_progress: 0.0,
                reward_step: -0.01,
                reward_collision: -0.1,
                similarity,
                done: s + 1 == sims.len(),
                success: false,
                collision: true,
                policy_version: 3,
            })
            .collect();
        EpisodeData { frames, transitions, success_span: None }
    }

    /// The hindsight stop goes right after the first step whose next frame reached the
    /// success similarity: taken at that frame, rewarded as the reward model rewards such a
    /// stop, and the end of the successful trajectory; the real steps after it stay, outside
    /// it. No frame there: no stop. At the episode's last frame, the stop frame stands in for
    /// the next frame the batch reads.
    #[test]
    fn hindsight_stop_follows_the_first_frame_at_the_success_similarity() {
        let reward = crate::reward::RewardConfig::default();
        let mut e = episode_with_similarities(&[0.2, 0.5, 0.8, 0.9, 0.3]);
        assert_eq!(hindsight_stop(&mut e, &reward), Some(3));
        e.success_span = Some(success_span(&e.transitions, 3));
        assert_eq!(e.success_span, Some((0, 3)), "one goal: the whole prefix");
        let steps: Vec<(i64, bool)> = e.transitions.iter().map(|t| (t.step, t.stop)).collect();
        assert_eq!(steps, [(0, false), (1, false), (2, false), (3, true), (3, false), (4, false)]);
        let stop = &e.transitions[3];
        assert_eq!((stop.obs_id.as_str(), stop.next_obs_id.as_str()), ("o3", "o3"));
        assert_eq!(stop.reward, -0.01 + reward.success_bonus);
        assert_eq!((stop.reward_success, stop.reward_collision), (reward.success_bonus, 0.0));
        assert!(stop.done && stop.success && !stop.collision);
        assert_eq!(data_action(stop), {
            let mut a = [0.0; ACTION_DIM];
            a[24] = 1.0;
            a
        });
        let bc: Vec<bool> = (0..6).map(|i| e.in_success(i)).collect();
        assert_eq!(bc, [true, true, true, true, false, false]);
        assert_eq!(e.frames.len(), 6, "frames inside the episode need no stand-in");

        let mut never = episode_with_similarities(&[0.2, 0.74, 0.6]);
        assert_eq!(hindsight_stop(&mut never, &reward), None);
        assert_eq!(never.transitions.len(), 3);

        let mut last = episode_with_similarities(&[0.2, 0.3, 0.76]);
        assert_eq!(hindsight_stop(&mut last, &reward), Some(3));
        assert_eq!(last.transitions[3].step, 3);
        assert_eq!(last.frames[&4], last.frames[&3], "the stop frame stands in for the next");
    }

    /// An episode that switched goals succeeded for its last goal only: the successful
    /// trajectory (BC's data) starts where the episode took that goal up, for a hindsight stop
    /// and for a real success alike.
    #[test]
    fn a_successful_trajectory_starts_at_its_goal() {
        let reward = crate::reward::RewardConfig::default();
        let mut e = episode_with_similarities(&[0.2, 0.5, 0.3, 0.4, 0.8, 0.1]);
        for t in &mut e.transitions[3..] {
            t.goal_id = "g2".into();
        }
        let stop = hindsight_stop(&mut e, &reward).unwrap();
        assert_eq!((stop, e.transitions[stop].goal_id.as_str()), (5, "g2"));
        e.success_span = Some(success_span(&e.transitions, stop));
        let bc: Vec<bool> = (0..e.transitions.len()).map(|i| e.in_success(i)).collect();
        assert_eq!(bc, [false, false, false, true, true, true, false]);

        // A real success at the end, after a switch at step 2; and one goal throughout.
        let mut ts = episode_with_similarities(&[0.1; 5]).transitions;
        ts[2..].iter_mut().for_each(|t| t.goal_id = "g2".into());
        assert_eq!(success_span(&ts, 4), (2, 4));
        assert_eq!(success_span(&ts[..2], 1), (0, 1));
    }

    /// With a constant critic `Q = c`, the importance-sampled logsumexp is exactly
    /// `log(n e^(c + 25 ln 2) + sum_j e^(c - log p_j)) - log 2n`: at least
    /// `c + 25 ln 2 - ln 2` (the uniform half alone), finite at 25 dimensions, and the same for
    /// the same seed.
    #[test]
    fn logsumexp_proposals_is_finite_weighted_and_seeded() {
        let dev = Device::Cpu;
        let job = lake_free_job(CqlConfig { proposal_actions: 10, ..Default::default() });
        let vars = VarMap::new();
        let critic =
            Critic::new(4 + ACTION_DIM, 16, 3, VarBuilder::from_varmap(&vars, DType::F32, &dev))
                .unwrap();
        let c = 1.5f32;
        for (name, v) in vars.data().lock().unwrap().iter() {
            let z = v.as_tensor().zeros_like().unwrap();
            let z = if name == "l2.bias" { (z + c as f64).unwrap() } else { z };
            v.set(&z).unwrap();
        }
        let s = Tensor::zeros((2, 4), DType::F32, &dev).unwrap();
        let pi = Tensor::zeros((2, ACTION_DIM), DType::F32, &dev).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let v: Vec<f32> =
            job.logsumexp_proposals(&critic, &s, &pi, &mut rng).unwrap().to_vec1().unwrap();
        let floor = c + (ACTION_DIM as f32 - 1.0) * std::f32::consts::LN_2;
        assert!(v.iter().all(|x| x.is_finite() && *x >= floor - 1e-4), "{v:?} vs {floor}");
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let again: Vec<f32> =
            job.logsumexp_proposals(&critic, &s, &pi, &mut rng).unwrap().to_vec1().unwrap();
        assert_eq!(v, again);
    }

    /// A batch built in shards is the whole batch's: the same states and actions, and the
    /// same gradients of the policy's surrogate, up to float rounding (with and without the
    /// policy's early fusion). With `critic_state: start`, the start policy's states are the
    /// policy's when it has the policy's weights, and others beside the same actions when not.
    #[test]
    fn sharded_batch_is_the_whole_batch() {
        let dev = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for early_fusion in [false, true] {
            let pc = PolicyConfig { early_fusion, ..PolicyConfig::default() };
            let vars = VarMap::new();
            let policy =
                VlaPolicy::new(&pc, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
            // Six episodes of 10 steps, each with its own goal; half of them successful.
            let mut frame = || {
                RgbImage::from_fn(pc.image_width as u32, pc.image_height as u32, |_, _| {
                    image::Rgb([rng.random(), rng.random(), rng.random()])
                })
            };
            let data: Vec<EpisodeData> = (0..6)
                .map(|e| {
                    let goal_id = format!("goal-{e}");
                    let mut frames: BTreeMap<i64, RgbImage> =
                        (0..=10).map(|s| (s, frame())).collect();
                    frames.insert(goal_key(&goal_id), frame());
                    let transitions = (0..10)
                        .map(|s| TransitionRow {
                            transition_id: format!("t{e}-{s}"),
                            run_id: "r".into(),
                            episode_id: format!("e{e}"),
                            step: s,
                            obs_id: String::new(),
                            next_obs_id: String::new(),
                            goal_id: goal_id.clone(),
                            action: alldaynav_schemas::Waypoints([0.1 * s as f32; 24]),
                            stop: s == 9,
                            reward: 0.5,
                            reward_success: 0.0,
                            reward_progress: 0.0,
                            reward_step: 0.0,
                            reward_collision: 0.0,
                            similarity: 0.0,
                            done: s == 9,
                            success: e % 2 == 0,
                            collision: false,
                            policy_version: -1,
                        })
                        .collect();
                    EpisodeData {
                        frames,
                        transitions,
                        success_span: (e % 2 == 0).then_some((0, 9)),
                    }
                })
                .collect();
            let job = |shard_samples: usize| {
                lake_free_job(CqlConfig {
                    batch: 24,
                    history: 4,
                    shard_samples,
                    ..Default::default()
                })
            };
            let build = |k: usize| {
                job(k).batch(&policy, None, &data, &mut ChaCha8Rng::seed_from_u64(3)).unwrap()
            };
            let (whole, sharded) = (build(0), build(4));
            assert!(whole.shards.is_empty() && sharded.shards.len() > 2, "fusion {early_fusion}");
            let max_abs =
                |t: &Tensor| t.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            let close = |a: &Tensor, b: &Tensor, what: &str| {
                let (top, worst) = (max_abs(a), max_abs(&(a - b).unwrap()));
                assert!(worst <= 1e-5 * top.max(1.0), "{what} (fusion {early_fusion}): {worst}");
            };
            for (a, b, what) in [
                (&whole.state, &sharded.state, "state"),
                (&whole.policy_action, &sharded.policy_action, "policy action"),
                (&whole.next_state, &sharded.next_state, "next state"),
                (&whole.next_action, &sharded.next_action, "next action"),
                (&whole.action, &sharded.action, "data action"),
            ] {
                close(a, b, what);
            }
            // `critic_state: start`: the start policy's readout in place of the policy's. With
            // the policy's own weights it is the same state; with other weights another state
            // beside the same actions.
            let with_start = |start: &VlaPolicy| {
                job(4)
                    .batch(&policy, Some(start), &data, &mut ChaCha8Rng::seed_from_u64(3))
                    .unwrap()
            };
            let same = with_start(&policy);
            close(&whole.state, &same.state, "start policy's state");
            close(&whole.next_state, &same.next_state, "start policy's next state");
            let other_vars = VarMap::new();
            let other_policy =
                VlaPolicy::new(&pc, VarBuilder::from_varmap(&other_vars, DType::F32, &dev))
                    .unwrap();
            let other = with_start(&other_policy);
            close(&whole.policy_action, &other.policy_action, "policy action beside another start");
            close(&whole.next_action, &other.next_action, "next action beside another start");
            for (a, b, what) in [
                (&whole.state, &other.state, "state"),
                (&whole.next_state, &other.next_state, "next"),
            ] {
                let gap = max_abs(&(a - b).unwrap());
                assert!(
                    gap > 1e-3,
                    "{what} of another start policy (fusion {early_fusion}): {gap}"
                );
            }
            // The Q term alone, then the BC alone (each at its own scale).
            let da: Vec<f32> = (0..24 * ACTION_DIM).map(|_| rng.random_range(-1.0..1.0)).collect();
            for (da, bc_weight) in [(da, 0.0), (vec![0.0; 24 * ACTION_DIM], 1.0)] {
                let (gw, gs) = (
                    whole.surrogate_grads(da.clone(), bc_weight).unwrap(),
                    sharded.surrogate_grads(da, bc_weight).unwrap(),
                );
                let mut reached = 0;
                for (name, var) in vars.data().lock().unwrap().iter() {
                    match (gw.get(var.as_tensor()), gs.get(var.as_tensor())) {
                        (Some(a), Some(b)) => {
                            let (top, worst) = (max_abs(a), max_abs(&(a - b).unwrap()));
                            assert!(
                                worst <= 1e-5 * top,
                                "{name} (bc {bc_weight}): {worst} of {top}"
                            );
                            reached += 1;
                        }
                        (None, None) => {}
                        _ => panic!("{name}: a gradient on one path only"),
                    }
                }
                assert!(reached > 10, "{reached} parameters with gradients");
            }
        }
    }

    /// Issue 12's check for the CQL job: over 10 steps from the same seed, the fast critic
    /// (`cql_fast`, with candle's own matmul kernel) and the candle graph give the same
    /// losses (each within 1e-5, relative to its size when above 1) and the same critic,
    /// target, critic moments and policy parameters (within 1e-5), with candle's own matmul
    /// kernel and with the default one (BLIS where built with it), whose sums run in another
    /// order (measured: 1.2e-7 at most for the parameters on both).
    #[test]
    fn fast_critic_step_is_the_graph_step() {
        use crate::cql_fast::CqlStepProblem;
        use crate::fast_mlp::MatmulKernel;
        let worst = |a: &BTreeMap<String, Vec<f32>>, b: &BTreeMap<String, Vec<f32>>| {
            assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
            a.iter()
                .flat_map(|(k, x)| x.iter().zip(&b[k]).map(|(p, q)| (p - q).abs()))
                .fold(0.0f32, f32::max)
        };
        let cfg = CqlConfig { batch: 16, proposal_actions: 6, ..Default::default() };
        // The Q term kept off the stop, and a floor under the conservative gap that some of
        // the samples' gaps (about 17-20 at the start) fall below, too (on one kernel): the
        // same on both paths, and not the default's run.
        let no_stop = CqlConfig { stop_from_q: false, ..cfg.clone() };
        let floor = CqlConfig { conservative_gap_floor: Some(18.5), ..cfg.clone() };
        let (mut policies, mut critics) = (Vec::new(), Vec::new());
        for (cfg, kernel) in [
            (cfg.clone(), MatmulKernel::GemmCrate),
            (cfg.clone(), MatmulKernel::default()),
            (no_stop, MatmulKernel::default()),
            (floor, MatmulKernel::default()),
        ] {
            let mut graph = CqlStepProblem::new(cfg.clone(), 24, false).unwrap();
            let mut fast = CqlStepProblem::new(cfg.clone(), 24, true).unwrap().with_kernel(kernel);
            for k in 0..10 {
                let (g, f) = (graph.step(k).unwrap(), fast.step(k).unwrap());
                for (name, a, b) in [
                    ("critic", g.critic, f.critic),
                    ("td", g.td, f.td),
                    ("conservative", g.conservative, f.conservative),
                    ("policy", g.policy, f.policy),
                    ("bc", g.bc, f.bc),
                    ("q_data", g.q_data, f.q_data),
                ] {
                    let gap = (a - b).abs() / a.abs().max(1.0);
                    assert!(gap <= 1e-5, "{kernel:?} step {k}: {name} {a} against {b}");
                }
            }
            let (g, f) = (graph.state().unwrap(), fast.state().unwrap());
            assert_eq!(f.critic_step, 10);
            for (what, a, b) in [
                ("critic", &g.critic, &f.critic),
                ("target", &g.target, &f.target),
                ("policy", &g.policy, &f.policy),
                ("critic moments", &g.critic_moments, &f.critic_moments),
            ] {
                let gap = worst(a, b);
                assert!(gap <= 1e-5, "{kernel:?}: {what} differ by {gap}");
            }
            policies.push(f.policy);
            critics.push(f.critic);
        }
        let moved = worst(&policies[1], &policies[2]);
        assert!(moved > 1e-6, "stop_from_q = false changed nothing ({moved})");
        let moved = worst(&critics[1], &critics[3]);
        assert!(moved > 1e-6, "the gap floor changed nothing ({moved})");
    }

    #[test]
    fn ema_moves_the_target_by_tau() {
        let dev = Device::Cpu;
        let (a, b) = (VarMap::new(), VarMap::new());
        let _ = Critic::new(3, 4, 2, VarBuilder::from_varmap(&a, DType::F32, &dev)).unwrap();
        let _ = Critic::new(3, 4, 2, VarBuilder::from_varmap(&b, DType::F32, &dev)).unwrap();
        let get =
            |m: &VarMap| m.data().lock().unwrap()["l0.bias"].as_tensor().to_vec1::<f32>().unwrap();
        a.data().lock().unwrap()["l0.bias"]
            .set(&Tensor::ones(4, DType::F32, &dev).unwrap())
            .unwrap();
        b.data().lock().unwrap()["l0.bias"]
            .set(&Tensor::zeros(4, DType::F32, &dev).unwrap())
            .unwrap();
        copy_vars(&a, &b, 0.25).unwrap();
        assert!(get(&b).iter().all(|x| (x - 0.25).abs() < 1e-6));
        copy_vars(&a, &b, 1.0).unwrap();
        assert_eq!(get(&a), get(&b));
    }
}
