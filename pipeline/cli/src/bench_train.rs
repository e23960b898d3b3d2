//! `alldaynav bench train-step`: our MLP train step (plain candle and the fast path) against
//! the same step in JAX/XLA, alternating in one run.
#![allow(clippy::print_stdout)] // a benchmark prints its figures

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::Instant;

use alldaynav_jobs::fast_mlp::{
    AdamWConfig, CRITIC_SIZES, CandleMlp, FastMlp, seeded_parameters, train_step_flops,
};
use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Unless `RAYON_NUM_THREADS` is already `threads`, runs this same command again with it set
/// (candle reads it once per process). On Unix the process replaces itself (`exec`), so its
/// pid stays the one a supervisor started and a `kill -9` reaches the worker itself; elsewhere
/// it waits for a child and returns true once that has finished.
pub fn reexec_with_threads(threads: usize) -> Result<bool> {
    if std::env::var("RAYON_NUM_THREADS").ok().and_then(|v| v.parse::<usize>().ok())
        == Some(threads)
    {
        return Ok(false);
    }
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.args(std::env::args_os().skip(1)).env("RAYON_NUM_THREADS", threads.to_string());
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

/// Runs the benchmark. With `threads` different from `RAYON_NUM_THREADS`, re-runs itself with
/// that variable set, since candle reads it once per process.
pub fn run(net: &str, batch: usize, threads: usize, steps: usize, rounds: usize) -> Result<()> {
    if net != "critic" {
        bail!(
            "--net {net}: only `critic` exists yet (the tiny policy lands with the policy issue)"
        );
    }
    if reexec_with_threads(threads)? {
        return Ok(());
    }
    let sizes = CRITIC_SIZES;
    let flops = train_step_flops(&sizes, batch);
    let init = seeded_parameters(&sizes, 0);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let x: Vec<f32> = (0..batch * sizes[0]).map(|_| rng.random_range(-1.0..1.0f32)).collect();
    let y: Vec<f32> = (0..batch).map(|_| rng.random_range(-1.0..1.0f32)).collect();
    let xt = Tensor::from_slice(&x, (batch, sizes[0]), &Device::Cpu)?;
    let yt = Tensor::from_slice(&y, (batch, 1), &Device::Cpu)?;
    let mut plain = CandleMlp::new(&sizes, &init, AdamWConfig::default(), "l")?;
    let mut fast = FastMlp::new(&sizes, batch, init, AdamWConfig::default(), threads)?;

    // The JAX peer, pinned to as many cores as we use.
    let root = alldaynav_models::repo_root();
    let setup = root.join("scripts/bench/setup.sh");
    let _ = Command::new("bash").arg(&setup).status();
    let cpus = (0..threads).map(|c| c.to_string()).collect::<Vec<_>>().join(",");
    let sizes_arg = sizes.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(",");
    let mut peer = Command::new("taskset")
        .args(["-c", &cpus, "python3"])
        .arg(root.join("scripts/bench/jax_train_step.py"))
        .args([
            "--threads",
            &threads.to_string(),
            "--batch",
            &batch.to_string(),
            "--sizes",
            &sizes_arg,
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .context(
            "cannot start the JAX peer (python3 with jax and optax; see scripts/bench/setup.sh)",
        )?;
    let mut peer_in = peer.stdin.take().context("peer stdin")?;
    let mut peer_out = BufReader::new(peer.stdout.take().context("peer stdout")?);
    let mut line = String::new();
    peer_out.read_line(&mut line)?;
    let ready: serde_json::Value =
        serde_json::from_str(&line).with_context(|| format!("JAX peer did not start: {line}"))?;

    // Warm-up.
    for _ in 0..20 {
        plain.train_step(&xt, &yt)?;
        fast.train_step(&x, &y);
    }
    let (mut t_plain, mut t_fast, mut t_jax) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..rounds {
        let t0 = Instant::now();
        for _ in 0..steps {
            plain.train_step(&xt, &yt)?;
        }
        t_plain.push(t0.elapsed().as_secs_f64() * 1e3 / steps as f64);
        let t0 = Instant::now();
        for _ in 0..steps {
            std::hint::black_box(fast.train_step(&x, &y));
        }
        t_fast.push(t0.elapsed().as_secs_f64() * 1e3 / steps as f64);
        writeln!(peer_in, "run {steps}")?;
        line.clear();
        peer_out.read_line(&mut line)?;
        let v: serde_json::Value =
            serde_json::from_str(&line).with_context(|| format!("JAX peer: {line}"))?;
        t_jax.push(v["ms_per_step"].as_f64().context("ms_per_step")?);
    }
    let _ = writeln!(peer_in, "quit");
    let _ = peer.wait();
    let (p, f, j) = (median(t_plain), median(t_fast), median(t_jax));
    let gf = |ms: f64| flops / (ms * 1e-3) / 1e9;
    println!(
        "critic MLP {sizes:?}, batch {batch}, AdamW, {threads} thread(s), {:.1} MFLOP/step; median of {rounds} rounds of {steps} steps, alternating",
        flops / 1e6
    );
    println!("JAX peer: {}", ready["jax"].as_str().unwrap_or("?"));
    println!("{:<22} {:>9} {:>9}", "", "ms/step", "GFLOP/s");
    println!("{:<22} {:>9.3} {:>9.1}", "candle (plain)", p, gf(p));
    println!("{:<22} {:>9.3} {:>9.1}", "ours (fast path)", f, gf(f));
    println!("{:<22} {:>9.3} {:>9.1}", "JAX/XLA", j, gf(j));
    println!(
        "ratio JAX/ours {:.2} (>= 1 means ours is faster); plain candle/ours {:.2}",
        j / f,
        p / f
    );
    Ok(())
}
