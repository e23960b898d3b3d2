//! `alldaynav`: the command line of AllDayNav-rs. A thin edge over the library crates: it
//! parses arguments, runs one command and turns any error into a one-line message and a
//! non-zero exit code.

mod bench_train;
mod bridge_cmd;
mod commands;
mod goal_cmd;
mod ingest_cmd;
mod models_cmd;
mod nav_cmd;
mod paper_cmd;
mod policy_cmd;
mod rl_cmd;
mod run_cmd;
mod sim_cmd;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    choose_blas_kernels();
    let cli = commands::Cli::parse();
    init_tracing(cli.verbose);
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            report(&anyhow::anyhow!("cannot start the async runtime: {e}"));
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(commands::run(cli)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            report(&e);
            ExitCode::FAILURE
        }
    }
}

/// BLIS reads `BLIS_ARCH_TYPE` once, when it first runs; on a CPU its detection does not know
/// it would run reference kernels (`alldaynav_models::blas::blis_arch_override`).
#[allow(unsafe_code)]
fn choose_blas_kernels() {
    if let Some(arch) = alldaynav_models::blas::blis_arch_override() {
        // SAFETY: the first thing `main` does: no other thread exists yet to read the
        // environment while it changes.
        unsafe { std::env::set_var("BLIS_ARCH_TYPE", arch) };
    }
}

#[allow(clippy::print_stderr)] // the binary edge: the one place errors reach the user
fn report(e: &anyhow::Error) {
    eprintln!("error: {e:#}");
}

fn init_tracing(verbose: u8) {
    let default = match verbose {
        0 => "warn,alldaynav=info",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_env("ALLDAYNAV_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .init();
}
