//! `alldaynav bench train-step`: our train steps against the same steps in JAX/XLA,
//! alternating in one run: the critic MLP (plain candle and the fast path) and the tiny
//! policy's pretraining step; and the CQL job's critic half of a step, graph against fast
//! path (no JAX peer computes that loss).
#![allow(clippy::print_stdout)] // a benchmark prints its figures

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use alldaynav_jobs::fast_mlp::{
    AdamWConfig, CRITIC_SIZES, CandleMlp, FastMlp, ThreadSplit, seeded_parameters, train_step_flops,
};
use alldaynav_jobs::optim::AdamWState;
use alldaynav_jobs::pretrain::{FrameRef, PretrainConfig, SHARD_SAMPLES, SampleRef, batch_grads};
use alldaynav_models::policy::{PolicyConfig, random_policy};
use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Unless `RAYON_NUM_THREADS` is already `threads` and the two wait settings below are set,
/// runs this same command again with them set (candle reads its variables once per process,
/// the OpenMP runtime of BLIS its own when it loads). On Unix the process replaces itself (`exec`), so
/// its pid stays the one a supervisor started and a `kill -9` reaches the worker itself;
/// elsewhere it waits for a child and returns true once that has finished.
///
/// Two thread pools wait less: `OMP_WAIT_POLICY` defaults to `PASSIVE` (BLIS's OpenMP threads
/// otherwise spin after each product, on the cores candle's threads need for the element-wise
/// ops between them) and `CANDLE_BARRIER_POOL_SPIN_LIMIT` to 1,000 (candle's element-wise
/// workers spin 25,000 rounds before they sleep). On two threads the early-fusion policy's
/// train step took 437 ms with both spinning, 325-341 ms with OpenMP passive and 313-327 ms
/// with both set (BENCHMARKS.md, "Policy train step against JAX"). A value already set is
/// kept.
pub fn reexec_with_threads(threads: usize) -> Result<bool> {
    const WAITS: [(&str, &str); 2] =
        [("OMP_WAIT_POLICY", "PASSIVE"), ("CANDLE_BARRIER_POOL_SPIN_LIMIT", "1000")];
    let rayon = std::env::var("RAYON_NUM_THREADS").ok().and_then(|v| v.parse::<usize>().ok());
    let unset: Vec<_> = WAITS.iter().filter(|(name, _)| std::env::var_os(name).is_none()).collect();
    if rayon == Some(threads) && unset.is_empty() {
        return Ok(false);
    }
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.args(std::env::args_os().skip(1)).env("RAYON_NUM_THREADS", threads.to_string());
    for (name, value) in unset {
        cmd.env(name, value);
    }
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        // Returns only when the exec failed.
        let e = cmd.exec();
        Err(anyhow::Error::new(e).context("re-running the command with RAYON_NUM_THREADS set"))
    }
    #[cfg(not(unix))]
    {
        let status = cmd.status()?;
        if !status.success() {
            // The child has said why; this only carries its failure out.
            bail!("the command, re-run with RAYON_NUM_THREADS={threads}, failed ({status})");
        }
        Ok(true)
    }
}

/// The JAX peer process: started once, then asked for timed rounds on stdin.
struct Peer {
    child: std::process::Child,
    input: std::process::ChildStdin,
    output: BufReader<std::process::ChildStdout>,
    version: String,
}

impl Peer {
    /// Starts `scripts/bench/jax_train_step.py` with `args`, pinned to as many cores as we use,
    /// and waits for its first (compiled) step.
    fn start(threads: usize, args: &[String]) -> Result<Self> {
        Self::start_script("jax_train_step.py", threads, args)
    }

    /// As [`Self::start`], with another peer script of `scripts/bench/`.
    fn start_script(script: &str, threads: usize, args: &[String]) -> Result<Self> {
        let root = alldaynav_models::repo_root();
        let _ = Command::new("bash").arg(root.join("scripts/bench/setup.sh")).status();
        let cpus = (0..threads).map(|c| c.to_string()).collect::<Vec<_>>().join(",");
        // The project virtual environment that scripts/bench/setup.sh installs into.
        let venv = std::env::var_os("ALLDAYNAV_VENV")
            .map(PathBuf::from)
            .unwrap_or_else(|| root.join(".venv"));
        let mut child = Command::new("taskset")
            .args(["-c", &cpus])
            .arg(venv.join("bin/python"))
            .arg(root.join("scripts/bench").join(script))
            .args(["--threads", &threads.to_string()])
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context(
                "cannot start the JAX peer (the project venv's python with jax and optax; see \
                 scripts/bench/setup.sh)",
            )?;
        let input = child.stdin.take().context("peer stdin")?;
        let mut output = BufReader::new(child.stdout.take().context("peer stdout")?);
        let mut line = String::new();
        output.read_line(&mut line)?;
        let ready: serde_json::Value = serde_json::from_str(&line)
            .with_context(|| format!("JAX peer did not start: {line}"))?;
        let version = ready["jax"].as_str().unwrap_or("?").to_string();
        Ok(Self { child, input, output, version })
    }

    /// Milliseconds per step over `steps` steps.
    fn round(&mut self, steps: usize) -> Result<f64> {
        writeln!(self.input, "run {steps}")?;
        let mut line = String::new();
        self.output.read_line(&mut line)?;
        let v: serde_json::Value =
            serde_json::from_str(&line).with_context(|| format!("JAX peer: {line}"))?;
        v["ms_per_step"].as_f64().context("ms_per_step")
    }

    fn stop(mut self) {
        let _ = writeln!(self.input, "quit");
        let _ = self.child.wait();
    }
}

/// Runs the benchmark of `net` (`critic` or `policy`). With `threads` different from
/// `RAYON_NUM_THREADS`, re-runs itself with that variable set, since candle reads it once per
/// process. `batch` and `steps` default per net (critic: 256 and 200; policy: pretraining's
/// 8 segments x 8 steps and 4). `pretrain_config` (policy only) is the pretraining config to
/// time instead of the default's.
pub fn run(
    net: &str,
    batch: Option<usize>,
    threads: usize,
    steps: Option<usize>,
    rounds: usize,
    pretrain_config: Option<&Path>,
) -> Result<()> {
    if !matches!(net, "critic" | "policy" | "cql") {
        bail!("--net {net}: the nets are `critic`, `policy` and `cql`");
    }
    if net != "policy" && pretrain_config.is_some() {
        bail!("--pretrain-config is for `--net policy`; the {net} step has no such config");
    }
    // Read before the re-run, so a bad file is named once. Without a file, the default's step
    // without the goal-correlation readout (the JAX peer has none; the net of the first rows).
    let cfg = match pretrain_config {
        Some(path) => read_pretrain_config(path)?,
        None => {
            let mut cfg = PretrainConfig::default();
            cfg.policy.goal_correlation = false;
            cfg
        }
    };
    if cfg.policy.goal_correlation || cfg.policy.head_reads_current {
        bail!(
            "the JAX peer has no goal-correlation readout or head skip layer: time a config \
             with `goal_correlation` and `head_reads_current` off"
        );
    }
    if reexec_with_threads(threads)? {
        return Ok(());
    }
    // As the training jobs run (the peer is a separate process, with its own allocator).
    alldaynav_jobs::allocator::keep_freed_memory();
    match net {
        "critic" => run_critic(batch.unwrap_or(256), threads, steps.unwrap_or(200), rounds),
        "cql" => run_cql(batch, threads, steps.unwrap_or(50), rounds),
        _ => run_policy(&cfg, batch, threads, steps.unwrap_or(4), rounds),
    }
}

/// A pretraining config from `path`: a `pretrain --config` file, or a checkpoint's
/// `training.json` (the resolved config under `config`).
fn read_pretrain_config(path: &Path) -> Result<PretrainConfig> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the pretraining config {}", path.display()))?;
    let mut v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    if v.get("command").is_some()
        && let Some(c) = v.get_mut("config")
    {
        v = c.take();
    }
    serde_json::from_value(v).with_context(|| {
        format!(
            "{} is neither a pretraining config nor a checkpoint's training.json",
            path.display()
        )
    })
}

/// Untimed steps at the start of each contender's turn of a critic round. A step of about
/// 2 ms right after another contender's turn pays for that one's threads still spinning and
/// for caches it filled: with 200-step rounds and no lead-in, two-thread figures here moved
/// by 2x between 200-step and 2,000-step rounds.
const CRITIC_LEAD_IN: usize = 20;

/// Milliseconds per step of `steps` calls of `step`, after [`CRITIC_LEAD_IN`] untimed ones.
fn timed_turn(steps: usize, mut step: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..CRITIC_LEAD_IN {
        step()?;
    }
    let t0 = Instant::now();
    for _ in 0..steps {
        step()?;
    }
    Ok(t0.elapsed().as_secs_f64() * 1e3 / steps as f64)
}

fn run_critic(batch: usize, threads: usize, steps: usize, rounds: usize) -> Result<()> {
    let sizes = CRITIC_SIZES;
    let flops = train_step_flops(&sizes, batch);
    let init = seeded_parameters(&sizes, 0);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let x: Vec<f32> = (0..batch * sizes[0]).map(|_| rng.random_range(-1.0..1.0f32)).collect();
    let y: Vec<f32> = (0..batch).map(|_| rng.random_range(-1.0..1.0f32)).collect();
    let xt = Tensor::from_slice(&x, (batch, sizes[0]), &Device::Cpu)?;
    let yt = Tensor::from_slice(&y, (batch, 1), &Device::Cpu)?;
    let mut plain = CandleMlp::new(&sizes, &init, AdamWConfig::default(), "l")?;
    let mut fast = FastMlp::new(&sizes, batch, init.clone(), AdamWConfig::default(), threads)?;
    // On more than one thread, also the other splits (the products split, the default before
    // the batch split; the rows-summed split, the default before rows-then-units), in the
    // same rounds.
    let other = |split: ThreadSplit| {
        (threads > 1)
            .then(|| {
                FastMlp::new(&sizes, batch, init.clone(), AdamWConfig::default(), threads)
                    .map(|m| m.with_split(split))
            })
            .transpose()
    };
    let mut products = other(ThreadSplit::Products)?;
    let mut summed = other(ThreadSplit::RowsSummed)?;

    let sizes_arg = sizes.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(",");
    let mut peer =
        Peer::start(threads, &["--batch".into(), batch.to_string(), "--sizes".into(), sizes_arg])?;
    // Warm-up.
    for _ in 0..20 {
        plain.train_step(&xt, &yt)?;
        fast.train_step(&x, &y);
        for m in products.iter_mut().chain(summed.iter_mut()) {
            m.train_step(&x, &y);
        }
    }
    let (mut t_plain, mut t_fast, mut t_jax) = (Vec::new(), Vec::new(), Vec::new());
    let (mut t_products, mut t_summed) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        t_plain.push(timed_turn(steps, || Ok(plain.train_step(&xt, &yt).map(|_| ())?))?);
        t_fast.push(timed_turn(steps, || {
            std::hint::black_box(fast.train_step(&x, &y));
            Ok(())
        })?);
        for (m, times) in [(&mut products, &mut t_products), (&mut summed, &mut t_summed)] {
            if let Some(m) = m.as_mut() {
                times.push(timed_turn(steps, || {
                    std::hint::black_box(m.train_step(&x, &y));
                    Ok(())
                })?);
            }
        }
        peer.round(CRITIC_LEAD_IN)?;
        t_jax.push(peer.round(steps)?);
    }
    let version = peer.version.clone();
    peer.stop();
    let (p, f, j) = (median(t_plain), median(t_fast), median(t_jax));
    let gf = |ms: f64| flops / (ms * 1e-3) / 1e9;
    println!(
        "critic MLP {sizes:?}, batch {batch}, AdamW, {threads} thread(s), {:.1} MFLOP/step; median of {rounds} rounds of {steps} steps after {CRITIC_LEAD_IN} untimed, alternating",
        flops / 1e6
    );
    println!("JAX peer: {version}; our products: {}", alldaynav_models::blas::kernels_in_use());
    println!("{:<22} {:>9} {:>9}", "", "ms/step", "GFLOP/s");
    println!("{:<22} {:>9.3} {:>9.1}", "candle (plain)", p, gf(p));
    println!("{:<22} {:>9.3} {:>9.1}", "ours (fast path)", f, gf(f));
    for (name, times) in [("ours, products split", t_products), ("ours, rows summed", t_summed)] {
        if !times.is_empty() {
            let t = median(times);
            println!("{name:<22} {t:>9.3} {:>9.1}  (ratio JAX/this {:.2})", gf(t), j / t);
        }
    }
    println!("{:<22} {:>9.3} {:>9.1}", "JAX/XLA", j, gf(j));
    println!(
        "ratio JAX/ours {:.2} (>= 1 means ours is faster); plain candle/ours {:.2}",
        j / f,
        p / f
    );
    Ok(())
}

/// The CQL job's critic half of a step at the job's defaults (`CqlConfig`: batch 32, 10
/// proposals of each kind, a 4-layer critic of 256 over the tiny policy's state and the
/// action): the TD target, the critic's update over the data and proposal actions, the
/// action gradient the policy's update takes, and the target's EMA, as the candle graph and
/// on the fast path (`alldaynav_jobs::cql_fast`), alternating. The policy is a linear
/// stand-in (its update costs next to nothing), so this is the step minus the policy's own
/// forward and backward.
fn run_cql(batch: Option<usize>, threads: usize, steps: usize, rounds: usize) -> Result<()> {
    use alldaynav_jobs::cql::CqlConfig;
    use alldaynav_jobs::cql_fast::CqlStepProblem;
    let defaults = CqlConfig::default();
    let cfg = CqlConfig { batch: batch.unwrap_or(defaults.batch), ..defaults };
    let state_dim = PolicyConfig::default().d_model;
    let mut graph = CqlStepProblem::new(cfg.clone(), state_dim, false)?;
    let mut fast = CqlStepProblem::new(cfg.clone(), state_dim, true)?;
    let n = cfg.proposal_actions.max(1);
    let sizes = alldaynav_jobs::cql_fast::critic_sizes(&cfg, state_dim);
    let layer_flops =
        |rows: usize| -> f64 { sizes.windows(2).map(|w| 2.0 * (rows * w[0] * w[1]) as f64).sum() };
    // Forward and backward over the data and proposal rows, the target's forward, and the
    // actor's forward and backward to the input.
    let b = cfg.batch;
    let flops = 3.0 * layer_flops(b * (1 + 2 * n)) + layer_flops(b) + 3.0 * layer_flops(b);
    let mut k = 0u64;
    let (mut t_graph, mut t_fast) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        t_graph.push(timed_turn(steps, || {
            k += 1;
            std::hint::black_box(graph.step(k)?);
            Ok(())
        })?);
        t_fast.push(timed_turn(steps, || {
            k += 1;
            std::hint::black_box(fast.step(k)?);
            Ok(())
        })?);
    }
    let (g, f) = (median(t_graph), median(t_fast));
    let gf = |ms: f64| flops / (ms * 1e-3) / 1e9;
    println!(
        "CQL critic half-step: batch {b}, {n} + {n} proposals, critic {sizes:?}, {threads} thread(s), {:.1} MFLOP/step; median of {rounds} rounds of {steps} steps after {CRITIC_LEAD_IN} untimed, alternating",
        flops / 1e6
    );
    println!("our products: {}", alldaynav_models::blas::kernels_in_use());
    println!("{:<22} {:>9} {:>9}", "", "ms/step", "GFLOP/s");
    println!("{:<22} {:>9.3} {:>9.1}", "candle graph", g, gf(g));
    println!("{:<22} {:>9.3} {:>9.1}", "ours (fast path)", f, gf(f));
    println!("ratio graph/fast {:.2}", g / f);
    Ok(())
}

/// Matrix-product FLOPs of one frame through the encoders and the projector.
fn encode_flops(pc: &PolicyConfig) -> f64 {
    let patch = (3 * pc.patch_h() * pc.patch_w()) as f64;
    let (sd, st, d) = (pc.semantic_dim as f64, pc.structural_dim as f64, pc.d_model as f64);
    let per_token = patch * sd + sd * sd + 2.0 * patch * st + st * st + (sd + st) * d + d * d;
    2.0 * pc.tokens_per_frame() as f64 * per_token
}

/// Matrix-product FLOPs of one sample through the backbone (the last block for the readout
/// token alone, as ours computes it) and the head, with `keys` tokens in its sequence.
fn backbone_flops(pc: &PolicyConfig, keys: usize) -> f64 {
    let (n, d, r) = (keys as f64, pc.d_model as f64, pc.mlp_ratio as f64);
    let full = n * (3.0 * d * d + 2.0 * n * d + d * d + 2.0 * r * d * d);
    let last = n * 3.0 * d * d + 2.0 * n * d + d * d + 2.0 * r * d * d;
    let h = pc.head_hidden as f64;
    let head =
        d * h + (pc.head_layers.max(2) - 2) as f64 * h * h + h * (3 * pc.waypoints + 1) as f64;
    2.0 * ((pc.layers.saturating_sub(1)) as f64 * full + last + head)
}

/// Matrix-product FLOPs of one goal and current pair through the early-fusion CNN (its four
/// 3x3 convolutions of stride 2 on the half-resolution stack, and its output layer), as
/// (first convolution, the rest): the first one's input needs no gradient.
fn fusion_flops(pc: &PolicyConfig) -> (f64, f64) {
    let (mut h, mut w, mut cin) = (pc.image_height / 2, pc.image_width / 2, 6usize);
    let mut per = Vec::new();
    for c in alldaynav_models::policy::FUSION_CHANNELS {
        (h, w) = (h.div_ceil(2), w.div_ceil(2));
        per.push(2.0 * (h * w * c * cin * 9) as f64);
        cin = c;
    }
    let rest: f64 = per[1..].iter().sum::<f64>() + 2.0 * (cin * pc.d_model) as f64;
    (per[0], rest)
}

/// Matrix-product FLOPs of one sample through the stop MLP of its own (none for `shared`).
fn stop_flops(pc: &PolicyConfig) -> f64 {
    if pc.stop_head == alldaynav_models::policy::StopHead::Shared {
        return 0.0;
    }
    let input = pc.d_model * if pc.early_fusion { 2 } else { 1 };
    let h = pc.head_hidden;
    2.0 * (input * h + h * h + h) as f64
}

/// The tiny policy's pretraining step, `batch_grads` and AdamW exactly as `alldaynav pretrain`
/// runs them, on random frames in pretraining's batch layout: `batch / segment_len` segments of
/// `segment_len` consecutive samples of one episode, each sample seeing the `train_history`
/// frames before it (the segment's earlier current frames with gradient, the frames before the
/// segment without). Image decoding and augmentation, which the job does per step, are not
/// timed; the JAX peer runs the same net, batch layout, loss and optimiser.
fn run_policy(
    cfg: &PretrainConfig,
    batch: Option<usize>,
    threads: usize,
    steps: usize,
    rounds: usize,
) -> Result<()> {
    let pc = cfg.policy.clone();
    let (len, hist) = (cfg.segment_len, cfg.train_history);
    let batch = batch.unwrap_or(cfg.segments * len);
    if batch == 0 || !batch.is_multiple_of(len) {
        bail!("--batch {batch}: the policy's batch is whole segments of {len} samples");
    }
    let segments = batch / len;
    let dev = Device::Cpu;
    let (varmap, policy) = random_policy(&pc, 5, &dev)?;
    let mut opt = AdamWState::new(&varmap, cfg.optimiser.clone())?;
    let frames = |n: usize, seed: u64| -> Result<Tensor> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let px = n * 3 * pc.image_height * pc.image_width;
        let v: Vec<f32> = (0..px).map(|_| rng.random::<f32>()).collect();
        Ok(Tensor::from_vec(v, (n, 3, pc.image_height, pc.image_width), &dev)?)
    };
    let current = frames(segments * len, 1)?;
    let history_only = (hist > 0).then(|| frames(segments * hist, 2)).transpose()?;
    let goals = frames(segments, 3)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let mut samples = Vec::new();
    for s in 0..segments {
        for j in 0..len {
            // Frame f of the segment: f < hist before the segment, then its current frames.
            let frame = |f: usize| {
                if f < hist {
                    FrameRef::HistoryOnly(s * hist + f)
                } else {
                    FrameRef::Current(s * len + f - hist)
                }
            };
            samples.push(SampleRef {
                current: s * len + j,
                history: (j..hist + j).map(|f| (frame(f), hist + j - f)).collect(),
                goal: s,
                action: Some(
                    (0..3 * pc.waypoints).map(|_| rng.random_range(-1.0..1.0f32)).collect(),
                ),
                stop: j + 1 == len && s % 2 == 0,
            });
        }
    }
    // `split` as the job runs it, or `None`: the whole batch at once, products on every thread
    // (the step before the batch split, timed beside it).
    let step = |opt: &mut AdamWState, split: Option<usize>| -> Result<f32> {
        let g =
            batch_grads(&policy, cfg, &current, history_only.as_ref(), &goals, &samples, split)?;
        opt.update(&g.grads, cfg.lr)?;
        Ok(g.mse)
    };
    // Trained through: current frames and goals 3x a forward, history-only frames 1x; the
    // backbone and head 3x per sample.
    let keys = 2 * pc.tokens_per_frame() + 4 * hist + 1;
    // The fusion CNN 3x per sample (its first convolution 2x) and the stop MLP 3x (its
    // input's gradient, not needed when detached, counted too: it is small).
    let (fuse_first, fuse_rest) = if pc.early_fusion { fusion_flops(&pc) } else { (0.0, 0.0) };
    let flops = 3.0 * (segments * (len + 1)) as f64 * encode_flops(&pc)
        + (segments * hist) as f64 * encode_flops(&pc)
        + 3.0 * batch as f64 * backbone_flops(&pc, keys)
        + batch as f64 * (2.0 * fuse_first + 3.0 * fuse_rest + 3.0 * stop_flops(&pc));

    let mut peer = Peer::start(
        threads,
        &[
            "--net".into(),
            "policy".into(),
            "--segments".into(),
            segments.to_string(),
            "--segment-len".into(),
            len.to_string(),
            "--history".into(),
            hist.to_string(),
            "--policy-config".into(),
            serde_json::to_string(&pc)?,
            "--stop-pos-weight".into(),
            cfg.stop_pos_weight.to_string(),
            "--stop-weight".into(),
            cfg.stop_weight.to_string(),
        ],
    )?;
    let split = Some(SHARD_SAMPLES);
    for _ in 0..2 {
        step(&mut opt, split)?;
        step(&mut opt, None)?;
    }
    let (mut t_ours, mut t_whole, mut t_jax) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..rounds {
        t_ours.push(timed_turn(steps, || {
            std::hint::black_box(step(&mut opt, split)?);
            Ok(())
        })?);
        t_whole.push(timed_turn(steps, || {
            std::hint::black_box(step(&mut opt, None)?);
            Ok(())
        })?);
        t_jax.push(peer.round(steps)?);
    }
    let version = peer.version.clone();
    peer.stop();
    let (o, j) = (median(t_ours), median(t_jax));
    let gf = |ms: f64| flops / (ms * 1e-3) / 1e9;
    println!(
        "tiny policy pretraining step: {segments} segments x {len} samples, {hist} history frames each ({keys} tokens), {} frames encoded ({} without gradient), early fusion {}, stop head {:?}, {threads} thread(s), {:.2} GFLOP/step; median of {rounds} rounds of {steps} steps, alternating",
        segments * (len + hist + 1),
        segments * hist,
        pc.early_fusion,
        pc.stop_head,
        flops / 1e9
    );
    println!("JAX peer: {version}; our products: {}", alldaynav_models::blas::kernels_in_use());
    println!("{:<22} {:>9} {:>9} {:>10}", "", "ms/step", "GFLOP/s", "samples/s");
    let row = |name: &str, ms: f64| {
        println!("{name:<22} {ms:>9.1} {:>9.1} {:>10.1}", gf(ms), batch as f64 / (ms * 1e-3));
    };
    row(&format!("ours (shards of {SHARD_SAMPLES})"), o);
    let w = median(t_whole);
    row("ours, whole batch", w);
    println!("{:<22} (ratio JAX/this {:.2})", "", j / w);
    row("JAX/XLA", j);
    println!("ratio JAX/ours {:.2} (>= 1 means ours is faster)", j / o);
    Ok(())
}

/// `bench nav-train-step`: the feature policy's train step (NavNet forward, backward and AdamW
/// on one fixed batch with the trainer's layout) against the same step in JAX/XLA, in
/// alternating rounds of one run; prints ms/step and samples/s of both and their ratio.
#[allow(clippy::print_stdout)]
pub fn run_nav(threads: usize, steps: usize, rounds: usize) -> Result<()> {
    if reexec_with_threads(threads)? {
        return Ok(());
    }
    alldaynav_jobs::allocator::keep_freed_memory();
    let train = alldaynav_nav::train::NavTrainConfig::default();
    let net = alldaynav_models::nav::NavNetConfig::default();
    let mut ours = alldaynav_nav::train::StepBench::new(&net, &train, 1)?;
    let args = vec![
        "--segments".to_string(),
        train.segments.to_string(),
        "--segment-len".into(),
        train.segment_len.to_string(),
        "--pairs".into(),
        train.pair_samples.to_string(),
        "--config".into(),
        serde_json::json!({
            "cells": net.cells, "cell_dim": net.cell_dim, "d_model": net.d_model,
            "pool_queries": net.pool_queries, "history_window": net.history_window,
            "history_queries": net.history_queries, "trunk_hidden": net.trunk_hidden,
            "trunk_blocks": net.trunk_blocks, "actions": net.vocab.len(),
        })
        .to_string(),
    ];
    let mut peer = Peer::start_script("jax_nav_step.py", threads, &args)?;
    ours.run(2)?; // warm-up
    let (mut t_ours, mut t_jax) = (Vec::new(), Vec::new());
    for r in 0..rounds {
        let o = ours.run(steps)?;
        let j = peer.round(steps)?;
        println!("round {r}: ours {o:.2} ms/step, JAX {j:.2} ms/step");
        t_ours.push(o);
        t_jax.push(j);
    }
    let version = peer.version.clone();
    peer.stop();
    let (o, j) = (median(t_ours), median(t_jax));
    let b = ours.samples as f64;
    println!(
        "NavNet train step, {} samples a batch ({} runs of {} steps + {} pairs), {threads} thread(s), median of {rounds} rounds of {steps} steps:",
        ours.samples, train.segments, train.segment_len, train.pair_samples
    );
    println!("  ours (candle, BLAS products): {o:.2} ms/step, {:.0} samples/s", b / o * 1e3);
    println!("  JAX {version} (XLA, CPU):      {j:.2} ms/step, {:.0} samples/s", b / j * 1e3);
    println!("  ratio (JAX time / ours): {:.2}", j / o);
    Ok(())
}
