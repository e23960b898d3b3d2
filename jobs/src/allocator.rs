//! Training loops allocate the same large tensors every step (the policy's attention logits
//! alone are 150 MB a pretraining step). glibc's malloc serves anything over 32 MiB from a
//! fresh `mmap` and unmaps it on free, so every step faults those pages in again and the
//! kernel zeroes them: measured on the tiny policy's pretraining step on 2 threads, 1,605 ms a
//! step with it and 1,132 ms without (BENCHMARKS.md, "Policy train step against JAX").
//! [`keep_freed_memory`] makes malloc keep freed memory for reuse instead.

/// Turns off glibc malloc's `mmap` for large blocks and its trimming of the heap, so memory a
/// training step frees is reused by the next one. Process-wide and idempotent; the training
/// jobs call it when they start. The resident size then stays at the run's peak, which is
/// why the long-running server and explorer do not. Returns whether the setting took (false
/// off glibc).
pub fn keep_freed_memory() -> bool {
    static APPLIED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *APPLIED.get_or_init(|| {
        let ok = apply();
        tracing::debug!(ok, "malloc keeps freed memory (no mmap, no trim)");
        ok
    })
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[allow(unsafe_code)]
fn apply() -> bool {
    use std::ffi::c_int;
    // glibc's <malloc.h>.
    const M_TRIM_THRESHOLD: c_int = -1;
    const M_MMAP_MAX: c_int = -4;
    unsafe extern "C" {
        fn mallopt(param: c_int, value: c_int) -> c_int;
    }
    // SAFETY: mallopt only changes malloc's tunables, under malloc's own lock; blocks already
    // mapped are still unmapped when freed.
    unsafe { mallopt(M_MMAP_MAX, 0) == 1 && mallopt(M_TRIM_THRESHOLD, c_int::MAX) == 1 }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn apply() -> bool {
    false
}
