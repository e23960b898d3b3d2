//! Chooses the kernel of `blas::matmul` at build time, so that the binary always builds:
//! - feature `blis` or `openblas` (from the CLI: `cargo build --features blis`): that library,
//!   and a clear build error if it cannot be found;
//! - otherwise `ALLDAYNAV_BLAS` = `blis`, `openblas` or `gemm`, where set;
//! - otherwise BLIS where a `libblis` is found, else the pure-Rust `gemm` crate.
//!
//! It sets `cfg(matmul_blis)` or `cfg(matmul_openblas)` (none for `gemm`), links the library,
//! and passes what it chose to the crate as `ALLDAYNAV_MATMUL_BUILD` (`alldaynav --version`
//! prints it).

// A build script speaks to cargo through stdout and reports a failure on stderr.
#![allow(clippy::print_stdout, clippy::print_stderr)]

use std::path::{Path, PathBuf};

fn main() {
    println!("cargo::rustc-check-cfg=cfg(matmul_blis, matmul_openblas)");
    println!("cargo::rerun-if-changed=build.rs");
    for var in ["ALLDAYNAV_BLAS", "BLIS_LIB_DIR", "OPENBLAS_LIB_DIR", "LIBRARY_PATH"] {
        println!("cargo::rerun-if-env-changed={var}");
    }
    let blis_feature = std::env::var_os("CARGO_FEATURE_BLIS").is_some();
    let openblas_feature = std::env::var_os("CARGO_FEATURE_OPENBLAS").is_some();
    if blis_feature && openblas_feature {
        fail("features `blis` and `openblas` both export cblas_sgemm: enable one of them");
    }
    let asked = if blis_feature {
        "blis".to_string()
    } else if openblas_feature {
        "openblas".to_string()
    } else {
        std::env::var("ALLDAYNAV_BLAS").unwrap_or_else(|_| "auto".into()).to_ascii_lowercase()
    };
    let chosen = match asked.as_str() {
        "blis" => Some(("blis", require("blis", "BLIS_LIB_DIR", "libblis-openmp-dev"))),
        "openblas" => {
            Some(("openblas", require("openblas", "OPENBLAS_LIB_DIR", "libopenblas-dev")))
        }
        "gemm" => None,
        "auto" | "" => find_library("blis", "BLIS_LIB_DIR").map(|dir| ("blis", dir)),
        other => fail(&format!(
            "ALLDAYNAV_BLAS={other}: expected blis, openblas, gemm or auto (unset: BLIS where found)"
        )),
    };
    let description = match &chosen {
        Some((name, dir)) => {
            println!("cargo::rustc-cfg=matmul_{name}");
            println!("cargo::rustc-link-search=native={}", dir.display());
            println!("cargo::rustc-link-lib=dylib={name}");
            format!("{name} from {}", dir.display())
        }
        None => {
            if asked != "gemm" {
                println!(
                    "cargo::warning=no libblis found: matrix products use the pure-Rust gemm \
                     crate (about 3x slower training). Install BLIS (Debian: libblis-openmp-dev) \
                     or set BLIS_LIB_DIR, then rebuild; ALLDAYNAV_BLAS=gemm silences this"
                );
            }
            "gemm crate (pure Rust)".to_string()
        }
    };
    println!("cargo::rustc-env=ALLDAYNAV_MATMUL_BUILD={description}");
}

/// The folder holding `lib<name>` (shared), or a build error naming the package and variable.
fn require(name: &str, dir_var: &str, debian_package: &str) -> PathBuf {
    find_library(name, dir_var).unwrap_or_else(|| {
        fail(&format!(
            "lib{name} not found (asked for by feature `{name}` or ALLDAYNAV_BLAS): install it \
             (Debian: {debian_package}) or set {dir_var} to the folder holding lib{name}.so, \
             or build without it (ALLDAYNAV_BLAS=gemm)"
        ))
    })
}

/// Where the linker would find `lib<name>.so` / `.dylib`: `$<dir_var>`, `LIBRARY_PATH`,
/// pkg-config's libdir, then the usual system folders.
fn find_library(name: &str, dir_var: &str) -> Option<PathBuf> {
    let mut dirs: Vec<PathBuf> = Vec::new();
    if let Some(dir) = std::env::var_os(dir_var) {
        dirs.push(dir.into());
    }
    if let Some(paths) = std::env::var_os("LIBRARY_PATH") {
        dirs.extend(std::env::split_paths(&paths));
    }
    if let Ok(out) =
        std::process::Command::new("pkg-config").args(["--variable=libdir", name]).output()
        && out.status.success()
    {
        let dir = String::from_utf8_lossy(&out.stdout).trim().to_string();
        if !dir.is_empty() {
            dirs.push(dir.into());
        }
    }
    let arch = std::env::var("CARGO_CFG_TARGET_ARCH").unwrap_or_default();
    for dir in [
        format!("/usr/lib/{arch}-linux-gnu"),
        "/usr/lib64".into(),
        "/usr/lib".into(),
        "/usr/local/lib".into(),
        "/opt/homebrew/lib".into(),
        format!("/usr/local/opt/{name}/lib"),
    ] {
        dirs.push(dir.into());
    }
    dirs.into_iter().find(|dir| has_library(dir, name))
}

fn has_library(dir: &Path, name: &str) -> bool {
    ["so", "dylib"].iter().any(|ext| dir.join(format!("lib{name}.{ext}")).exists())
}

fn fail(message: &str) -> ! {
    eprintln!("error: {message}");
    std::process::exit(1);
}
