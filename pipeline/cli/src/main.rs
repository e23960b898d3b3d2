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
    quiet_broken_pipe();
    choose_blas_kernels();
    let cli = commands::Cli::parse();
    init_tracing(cli.verbose);
    // Deep SQL expressions (`SELECT 1+1+...+1`, thousands of terms) recurse in the parser
    // and planner, and DataFusion may plan on any worker: every thread that runs a command
    // gets a large stack (reserved address space; only what is touched is memory).
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_stack_size(COMMAND_STACK_BYTES)
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            report(&anyhow::anyhow!("cannot start the async runtime: {e}"));
            return ExitCode::FAILURE;
        }
    };
    let command = std::thread::Builder::new()
        .name("command".into())
        .stack_size(COMMAND_STACK_BYTES)
        .spawn(move || runtime.block_on(commands::run(cli)));
    let outcome = match command.map(|t| t.join()) {
        Ok(Ok(outcome)) => outcome,
        Ok(Err(panic)) => std::panic::resume_unwind(panic),
        Err(e) => Err(anyhow::anyhow!("cannot start the command thread: {e}")),
    };
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            report(&e);
            ExitCode::FAILURE
        }
    }
}

/// Stack of the threads that run a command.
const COMMAND_STACK_BYTES: usize = 256 << 20;

/// Rust ignores SIGPIPE, so printing into a closed pipe (`alldaynav lake info | head -3`)
/// panics; the default action ends the process quietly, as other command-line tools do.
#[allow(unsafe_code)]
fn quiet_broken_pipe() {
    // SAFETY: the first thing `main` does, before any thread or handler exists.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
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
    eprintln!("error: {}", one_line(e));
}

/// The error and its causes on one line, leaving out a cause whose text the line already
/// holds (library errors such as `lance: {0}` print their source themselves, so `{:#}`
/// would say it twice).
fn one_line(e: &anyhow::Error) -> String {
    let mut line = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !line.contains(&c) {
            line.push_str(": ");
            line.push_str(&c);
        }
    }
    line
}

/// The log filter without -v or `ALLDAYNAV_LOG`.
pub(crate) const DEFAULT_LOG: &str = "error,alldaynav=info";

fn init_tracing(verbose: u8) {
    let default = match verbose {
        // Our crates (every `alldaynav*` target) at info; the stack only at error, so a
        // failing object store is our one-line error, not pages of AWS SDK retries (-v shows
        // them).
        0 => DEFAULT_LOG,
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

#[cfg(test)]
mod tests {
    /// An error that prints its source in its own message, as `#[error("lance: {0}")]`
    /// with `#[from]` does.
    #[derive(Debug)]
    struct Wrapping(std::io::Error);

    impl std::fmt::Display for Wrapping {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "lance: {}", self.0)
        }
    }

    impl std::error::Error for Wrapping {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            Some(&self.0)
        }
    }

    #[test]
    fn a_cause_already_in_the_message_is_said_once() {
        let io = std::io::Error::other("manifest truncated");
        let e = anyhow::Error::new(Wrapping(io)).context("reading table `memory`");
        assert_eq!(super::one_line(&e), "reading table `memory`: lance: manifest truncated");
    }
}
