//! The CQL step's critic on the fast MLP (`crate::fast_mlp`): the same losses, gradients and
//! AdamW as the candle graph of `CqlJob::cql_step_graph`, on pre-allocated buffers with the
//! matmuls as single kernel calls, the default on the CPU (`CqlConfig.fast_critic`).
//!
//! One step, for a batch of `B` transitions and `n` proposals of each kind:
//! 1. the target critic on `[s'; a']` (`B` rows) gives the TD target
//!    `y = r + gamma (1 - done) Q'(s', a')`;
//! 2. the critic runs once on `B (1 + 2n)` rows: the data actions, `n` uniform actions and
//!    `n` actions around the policy's, each beside its state. The loss
//!    `mean (Q(s, a) - y)^2 + alpha mean (lse - Q(s, a))` has, at the outputs, the gradient
//!    `(2 (Q - y) - alpha) / B` on a data row and `alpha / B` times the logsumexp's softmax
//!    weight on a proposal row; one backward from there, clipping and AdamW at `critic_lr`;
//! 3. the updated critic on `[s; pi(s)]` and a backward of `-mean Q` to its input give
//!    `dQ/da` per sample. The policy's loss is then the candle graph
//!    `sum(pi(s) * dQ/da) + bc_weight * BC`, whose gradient in the policy's parameters is the
//!    gradient of `-mean Q(s, pi(s)) + bc_weight * BC`;
//! 4. the target moves towards the critic by `tau`.
//!
//! The critic's parameters and moments live here during a run and go to the job's `VarMap`s
//! and `AdamWState` (whose files the checkpoints are) before each checkpoint, and come from
//! them after a resume, so checkpoints do not depend on the path.

use std::collections::BTreeMap;
use std::path::PathBuf;

use alldaynav_models::trainable::{Linear, linear};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::JobError;
use crate::cql::{ACTION_DIM, Batch, CqlConfig, CqlJob, CqlLoss, Critic, Proposals, copy_vars};
use crate::fast_mlp::{AdamWConfig, FastMlp, MatmulKernel};
use crate::optim::AdamWState;

/// Layer sizes of the critic (`crate::cql::Critic`'s) over states of `state_dim` values:
/// `[state_dim + 25, critic_hidden x (critic_layers - 1), 1]`.
pub fn critic_sizes(cfg: &CqlConfig, state_dim: usize) -> Vec<usize> {
    let mut sizes = vec![state_dim + ACTION_DIM];
    sizes.extend(std::iter::repeat_n(cfg.critic_hidden, cfg.critic_layers.max(2) - 1));
    sizes.push(1);
    sizes
}

/// The critic, its EMA target and the step's input rows.
pub(crate) struct FastCqlCritic {
    critic: FastMlp,
    target: FastMlp,
    sizes: Vec<usize>,
    /// Input rows `[s; a]`, refilled for each pass.
    rows: Vec<f32>,
}

/// A tensor's values on the host, flat.
fn host(t: &Tensor) -> Result<Vec<f32>, JobError> {
    Ok(t.detach().flatten_all()?.to_vec1::<f32>()?)
}

impl FastCqlCritic {
    /// The critic of `critic_layers` layers (`crate::cql::Critic`'s) over states of `state_dim`
    /// values, from the parameters in `critic` and `target` (names `l0.weight`, ...).
    pub(crate) fn new(
        cfg: &CqlConfig,
        state_dim: usize,
        critic: &VarMap,
        target: &VarMap,
    ) -> Result<Self, JobError> {
        let sizes = critic_sizes(cfg, state_dim);
        let o = &cfg.optimiser;
        // The learning rate is given per step (`critic_lr`).
        let adam = AdamWConfig {
            lr: cfg.critic_lr,
            beta1: o.beta1,
            beta2: o.beta2,
            eps: o.eps,
            weight_decay: o.weight_decay,
        };
        let threads = alldaynav_models::blas::threads();
        let rows = cfg.batch.max(1);
        Ok(Self {
            critic: FastMlp::from_varmap(critic, "l", &sizes, rows, adam, threads)?,
            target: FastMlp::from_varmap(target, "l", &sizes, rows, adam, threads)?,
            sizes,
            rows: Vec::new(),
        })
    }

    /// Chooses the matmul kernel of both networks (default: `MatmulKernel::default`).
    pub(crate) fn with_kernel(mut self, kernel: MatmulKernel) -> Self {
        self.critic = self.critic.with_kernel(kernel);
        self.target = self.target.with_kernel(kernel);
        self
    }

    /// Takes the critic's AdamW moments and step count from `opt` (after a resume).
    pub(crate) fn import_moments(&mut self, opt: &AdamWState) -> Result<(), JobError> {
        let mut moments = Vec::new();
        for l in 0..self.sizes.len() - 1 {
            let get = |kind: &str| -> Result<(Vec<f32>, Vec<f32>), JobError> {
                let name = format!("l{l}.{kind}");
                let (m, v) = opt
                    .moments(&name)
                    .ok_or_else(|| JobError::Config(format!("critic optimiser has no `{name}`")))?;
                Ok((host(m)?, host(v)?))
            };
            let ((mw, vw), (mb, vb)) = (get("weight")?, get("bias")?);
            moments.push([mw, vw, mb, vb]);
        }
        self.critic.set_adamw_moments(moments, opt.step)
    }

    /// Writes the critic, the target and the critic's moments into the job's maps and
    /// optimiser (before a checkpoint saves them).
    pub(crate) fn export(
        &self,
        critic: &VarMap,
        target: &VarMap,
        opt: &mut AdamWState,
    ) -> Result<(), JobError> {
        self.critic.to_varmap(critic, "l")?;
        self.target.to_varmap(target, "l")?;
        let (moments, step) = self.critic.adamw_moments();
        let dev = candle_core::Device::Cpu;
        for (l, [mw, vw, mb, vb]) in moments.into_iter().enumerate() {
            let (input, output) = (self.sizes[l], self.sizes[l + 1]);
            let t = |x: &[f32], shape: &[usize]| Tensor::from_slice(x, shape, &dev);
            opt.set_moments(
                &format!("l{l}.weight"),
                t(mw, &[output, input])?,
                t(vw, &[output, input])?,
            )?;
            opt.set_moments(&format!("l{l}.bias"), t(mb, &[output])?, t(vb, &[output])?)?;
        }
        opt.step = step;
        Ok(())
    }

    /// Fills the input rows: row `r` is `[states[of(r)]; actions[r]]`.
    fn fill_rows(&mut self, states: &[f32], of: impl Fn(usize) -> usize, actions: &[f32]) {
        let d = self.sizes[0] - ACTION_DIM;
        self.rows.clear();
        for (r, a) in actions.chunks_exact(ACTION_DIM).enumerate() {
            let i = of(r);
            self.rows.extend_from_slice(&states[i * d..(i + 1) * d]);
            self.rows.extend_from_slice(a);
        }
    }

    /// One CQL step on `batch` (see the module's comment): the critic's update, the policy's
    /// through `policy_opt`, and the target's EMA. Draws the proposals from `rng` as the
    /// graph path does.
    pub(crate) fn step(
        &mut self,
        cfg: &CqlConfig,
        batch: &Batch,
        rng: &mut ChaCha8Rng,
        policy_opt: &mut AdamWState,
    ) -> Result<CqlLoss, JobError> {
        let (b, d) = batch.state.dims2()?;
        if d + ACTION_DIM != self.sizes[0] {
            return Err(JobError::Config(format!(
                "cql: states of {d} values for a critic of {} inputs",
                self.sizes[0]
            )));
        }
        let s = host(&batch.state)?;
        let pi = host(&batch.policy_action)?;
        let reward = host(&batch.reward)?;
        let done = host(&batch.done)?;

        // 1. The TD target from the EMA target critic.
        let next_state = host(&batch.next_state)?;
        self.fill_rows(&next_state, |r| r, &host(&batch.next_action)?);
        let q_next = self.target.forward_rows(&self.rows)?;
        let gamma = cfg.gamma as f32;
        let y: Vec<f32> =
            (0..b).map(|i| reward[i] + ((1.0 - done[i]) * q_next[i]) * gamma).collect();

        // 2. The critic on the data and proposal actions, one pass.
        let n = cfg.proposal_actions.max(1);
        let p = Proposals::draw(rng, b, n);
        let sigma = cfg.policy_noise;
        let around: Vec<f32> = p
            .noise
            .iter()
            .enumerate()
            .map(|(j, e)| {
                let (i, c) = (j / (n * ACTION_DIM), j % ACTION_DIM);
                (pi[i * ACTION_DIM + c] + e * sigma as f32).clamp(-1.0, 1.0)
            })
            .collect();
        let mut actions = host(&batch.action)?;
        actions.extend_from_slice(&p.uniform);
        actions.extend_from_slice(&around);
        self.fill_rows(&s, |r| if r < b { r } else { (r - b) % (b * n) / n }, &actions);
        let q = self.critic.forward_rows(&self.rows)?.to_vec();
        let (q_data, q_u, q_p) = (&q[..b], &q[b..b + b * n], &q[b + b * n..]);
        let log_u = -(ACTION_DIM as f64) * std::f64::consts::LN_2;
        let log_norm = (ACTION_DIM as f64) * (sigma.ln() + 0.5 * (2.0 * std::f64::consts::PI).ln());
        let (alpha, inv_b) = (cfg.alpha as f32, 1.0 / b as f32);
        let mut d_out = vec![0f32; q.len()];
        let (mut td, mut lse_gap) = (0f32, 0f32);
        let mut all = vec![0f32; 2 * n];
        let floor = cfg.conservative_gap_floor.map_or(f32::NEG_INFINITY, |f| f as f32);
        for i in 0..b {
            for k in 0..n {
                let noise = &p.noise[(i * n + k) * ACTION_DIM..(i * n + k + 1) * ACTION_DIM];
                let log_p = noise.iter().map(|e| e * e).sum::<f32>() * -0.5 - log_norm as f32;
                all[k] = q_u[i * n + k] - log_u as f32;
                all[n + k] = q_p[i * n + k] - log_p;
            }
            let m = all.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let total: f32 = all.iter().map(|x| (x - m).exp()).sum();
            let lse = total.ln() + m - ((2 * n) as f64).ln() as f32;
            let e = q_data[i] - y[i];
            td += e * e;
            // A gap below the floor is clamped to it: a constant, with no gradient.
            let gap = lse - q_data[i];
            lse_gap += gap.max(floor);
            let a = if gap < floor { 0.0 } else { alpha };
            d_out[i] = (2.0 * e - a) * inv_b;
            for k in 0..n {
                let w = |x: f32| a * inv_b * (x - m).exp() / total;
                d_out[b + i * n + k] = w(all[k]);
                d_out[b + b * n + i * n + k] = w(all[n + k]);
            }
        }
        let (td, conservative) = (td * inv_b, lse_gap * inv_b * alpha);
        let q_data_mean = q_data.iter().sum::<f32>() * inv_b;
        self.critic.backward_from(&d_out, true, None)?;
        self.critic.adamw_step(cfg.critic_lr, cfg.optimiser.grad_clip);

        // 3. The policy: dQ/da at its actions from the updated critic, then its own graph.
        self.fill_rows(&s, |r| r, &pi);
        let q_pi = self.critic.forward_rows(&self.rows)?;
        let q_pi_mean = q_pi.iter().sum::<f32>() * inv_b;
        let mut dx = vec![0f32; b * self.sizes[0]];
        self.critic.backward_from(&vec![-inv_b; b], false, Some(&mut dx))?;
        let mut da: Vec<f32> =
            dx.chunks_exact(self.sizes[0]).flat_map(|r| r[d..].to_vec()).collect();
        if !cfg.stop_from_q {
            da.iter_mut().skip(ACTION_DIM - 1).step_by(ACTION_DIM).for_each(|g| *g = 0.0);
        }
        let grads = batch.surrogate_grads(da, cfg.bc_weight)?;
        policy_opt.update(&grads, cfg.policy_lr)?;
        let bc: f32 = batch.bc_loss()?.to_scalar()?;

        // 4. The target's EMA.
        self.target.ema_toward(&self.critic, cfg.tau)?;
        Ok(CqlLoss {
            step: 0,
            critic: td + conservative,
            td,
            conservative,
            policy: -q_pi_mean + bc * cfg.bc_weight as f32,
            bc,
            q_data: q_data_mean,
            temperature: 0.0,
        })
    }
}

/// A seeded CQL step without a lake (a test data generator, and the `bench train-step --net
/// cql` workload): a linear stand-in for the policy (the state and the action both from its
/// parameters, so the policy's update sees the critic's action gradient), the critic of
/// `config`, its target and both optimisers, and a batch per step from the step's seed. It
/// runs either the graph step (`cql_step_graph` and the target's EMA) or the fast one.
pub struct CqlStepProblem {
    job: CqlJob,
    policy: VarMap,
    policy_state: Linear,
    policy_head: Linear,
    critic_vars: VarMap,
    target_vars: VarMap,
    critic: Critic,
    target: Critic,
    critic_opt: AdamWState,
    policy_opt: AdamWState,
    fast: Option<FastCqlCritic>,
    state_dim: usize,
}

/// Input features of [`CqlStepProblem`]'s policy stand-in.
const FEATURES: usize = 12;

/// Every parameter and the critic's moments of a [`CqlStepProblem`], by name.
#[derive(Debug, Clone, PartialEq)]
pub struct CqlStepState {
    pub critic: BTreeMap<String, Vec<f32>>,
    pub target: BTreeMap<String, Vec<f32>>,
    pub policy: BTreeMap<String, Vec<f32>>,
    /// `m.<name>` and `v.<name>` of each critic parameter.
    pub critic_moments: BTreeMap<String, Vec<f32>>,
    pub critic_step: u64,
}

impl CqlStepProblem {
    /// The problem for `config` (its batch, proposals, critic and optimiser) over states of
    /// `state_dim` values, on the fast path or the graph.
    pub fn new(config: CqlConfig, state_dim: usize, fast: bool) -> Result<Self, JobError> {
        let dev = Device::Cpu;
        let policy = VarMap::new();
        let vb = VarBuilder::from_varmap(&policy, DType::F32, &dev);
        let policy_state = linear(FEATURES, state_dim, vb.pp("state"))?;
        let policy_head = linear(FEATURES, ACTION_DIM, vb.pp("head"))?;
        alldaynav_models::tiny::randomise(&policy, 3, &[])?;
        let (critic_vars, target_vars) = (VarMap::new(), VarMap::new());
        let new_critic = |vars: &VarMap| {
            let vb = VarBuilder::from_varmap(vars, DType::F32, &dev);
            Critic::new(state_dim + ACTION_DIM, config.critic_hidden, config.critic_layers, vb)
        };
        let (critic, target) = (new_critic(&critic_vars)?, new_critic(&target_vars)?);
        alldaynav_models::tiny::randomise(&critic_vars, 4, &[])?;
        copy_vars(&critic_vars, &target_vars, 1.0)?;
        let critic_opt = AdamWState::new(&critic_vars, config.optimiser.clone())?;
        let policy_opt = AdamWState::new(&policy, config.optimiser.clone())?;
        let fast = fast
            .then(|| FastCqlCritic::new(&config, state_dim, &critic_vars, &target_vars))
            .transpose()?;
        let job = CqlJob {
            config,
            files: PathBuf::new(),
            path_prefix: String::new(),
            shipped_policy: PathBuf::new(),
            device: dev,
            stop_after: None,
            round: None,
        };
        Ok(Self {
            job,
            policy,
            policy_state,
            policy_head,
            critic_vars,
            target_vars,
            critic,
            target,
            critic_opt,
            policy_opt,
            fast,
            state_dim,
        })
    }

    /// The fast path's matmul kernel.
    pub fn with_kernel(mut self, kernel: MatmulKernel) -> Self {
        self.fast = self.fast.take().map(|f| f.with_kernel(kernel));
        self
    }

    /// Step `k`'s batch: features, data actions, rewards, dones and successes from its seed.
    fn batch(&self, k: u64) -> Result<Batch, JobError> {
        let dev = Device::Cpu;
        let (b, d) = (self.job.config.batch, self.state_dim);
        let mut rng = ChaCha8Rng::seed_from_u64(100 + k);
        let mut draw = |n: usize, lo: f32, hi: f32| -> Vec<f32> {
            (0..n).map(|_| rng.random_range(lo..hi)).collect()
        };
        let t = |v: Vec<f32>, shape: &[usize]| Tensor::from_vec(v, shape, &dev);
        let features = t(draw(b * FEATURES, -1.0, 1.0), &[b, FEATURES])?;
        let done: Vec<f32> = draw(b, 0.0, 1.0).iter().map(|u| f32::from(*u < 0.2)).collect();
        let successful: Vec<f32> = draw(b, 0.0, 1.0).iter().map(|u| f32::from(*u < 0.5)).collect();
        Ok(Batch {
            state: self.policy_state.forward(&features)?,
            policy_action: self.policy_head.forward(&features)?.tanh()?,
            next_state: t(draw(b * d, -1.0, 1.0), &[b, d])?,
            next_action: t(draw(b * ACTION_DIM, -1.0, 1.0), &[b, ACTION_DIM])?,
            action: t(draw(b * ACTION_DIM, -1.0, 1.0), &[b, ACTION_DIM])?,
            reward: t(draw(b, -1.0, 10.0), &[b])?,
            done: t(done, &[b])?,
            n_successful: f64::from(successful.iter().sum::<f32>()),
            successful: t(successful, &[b])?,
            shards: Vec::new(),
        })
    }

    /// Step `k`: its batch, then the critic, policy and target updates on the chosen path,
    /// with the proposals drawn from `k`'s seed.
    pub fn step(&mut self, k: u64) -> Result<CqlLoss, JobError> {
        let batch = self.batch(k)?;
        let mut rng = ChaCha8Rng::seed_from_u64(k);
        let cfg = &self.job.config;
        match &mut self.fast {
            Some(fast) => fast.step(cfg, &batch, &mut rng, &mut self.policy_opt),
            None => {
                let loss = self.job.cql_step_graph(
                    (&self.critic, &self.target),
                    &batch,
                    &mut rng,
                    (&mut self.critic_opt, &mut self.policy_opt),
                )?;
                copy_vars(&self.critic_vars, &self.target_vars, cfg.tau)?;
                Ok(loss)
            }
        }
    }

    /// The parameters and critic moments as they are now (the fast path's written out first).
    pub fn state(&mut self) -> Result<CqlStepState, JobError> {
        if let Some(fast) = &self.fast {
            fast.export(&self.critic_vars, &self.target_vars, &mut self.critic_opt)?;
        }
        let values = |vars: &VarMap| -> Result<BTreeMap<String, Vec<f32>>, JobError> {
            let data =
                vars.data().lock().map_err(|_| JobError::Config("var map poisoned".into()))?;
            data.iter().map(|(k, v)| Ok((k.clone(), host(v.as_tensor())?))).collect()
        };
        let critic = values(&self.critic_vars)?;
        let mut critic_moments = BTreeMap::new();
        for name in critic.keys() {
            let (m, v) = self
                .critic_opt
                .moments(name)
                .ok_or_else(|| JobError::Config(format!("critic optimiser has no `{name}`")))?;
            critic_moments.insert(format!("m.{name}"), host(m)?);
            critic_moments.insert(format!("v.{name}"), host(v)?);
        }
        Ok(CqlStepState {
            critic,
            target: values(&self.target_vars)?,
            policy: values(&self.policy)?,
            critic_moments,
            critic_step: self.critic_opt.step,
        })
    }
}
