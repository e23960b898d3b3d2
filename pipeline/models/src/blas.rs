//! Matrix products on row-major f32 buffers in a BLAS: what the fast MLP train step
//! (`alldaynav_jobs::fast_mlp`) and the trainable layers ([`crate::trainable::Linear`]) multiply
//! with. candle's own CPU kernel (the `gemm` crate) runs at 11-14 GFLOP/s on one core of this
//! machine's AVX2 EPYC, where BLIS runs at 35-42 (BENCHMARKS.md).
//!
//! The kernel is chosen when the crate is built (`build.rs`): BLIS's typed API where a
//! `libblis` is found (Debian `libblis-openmp-dev`) or feature `blis` asks for it; OpenBLAS's
//! cblas with feature `openblas` (`libopenblas-dev`); otherwise, or with `ALLDAYNAV_BLAS=gemm`,
//! the pure-Rust `gemm` crate, which always builds. [`kernels_in_use`] says which one runs.

/// A raw matmul on row-major buffers: dst[m x n] = (accumulate ? dst : 0) + A * B, where A is
/// m x k and B is k x n, each given with (row stride, column stride), in the chosen
/// [`MatmulKernel`].
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    kernel: MatmulKernel,
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: &[f32],
    a_strides: (usize, usize),
    b: &[f32],
    b_strides: (usize, usize),
    threads: usize,
) {
    // The slices must cover every element the strides reach.
    let last =
        |rows: usize, cols: usize, (rs, cs): (usize, usize)| (rows - 1) * rs + (cols - 1) * cs;
    assert!(
        dst.len() >= m * n && a.len() > last(m, k, a_strides) && b.len() > last(k, n, b_strides)
    );
    match kernel {
        #[cfg(matmul_blis)]
        MatmulKernel::Blis => {
            blis::sgemm(m, n, k, dst, accumulate, a, a_strides, b, b_strides, threads)
        }
        #[cfg(matmul_openblas)]
        MatmulKernel::OpenBlas => {
            openblas::sgemm(m, n, k, dst, accumulate, a, a_strides, b, b_strides, threads)
        }
        MatmulKernel::GemmCrate => {
            gemm_crate(m, n, k, dst, accumulate, a, a_strides, b, b_strides, threads)
        }
    }
}

/// Which matmul kernel [`matmul`] uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatmulKernel {
    /// BLIS's sgemm (chosen where a `libblis` is found at build time): the fastest on both CPUs this machine has
    /// had; at 256x256x256 3.6x OpenBLAS 0.3.21's speed on one thread of the AVX2 EPYC, where
    /// OpenBLAS falls to 11 GFLOP/s below about 384 columns (BENCHMARKS.md).
    #[cfg(matmul_blis)]
    Blis,
    /// OpenBLAS sgemm (feature `openblas` or `ALLDAYNAV_BLAS=openblas`, instead of BLIS).
    #[cfg(matmul_openblas)]
    OpenBlas,
    /// The `gemm` crate, candle's own kernel: bit-for-bit closest to plain candle.
    GemmCrate,
}

impl Default for MatmulKernel {
    fn default() -> Self {
        #[cfg(matmul_blis)]
        return MatmulKernel::Blis;
        #[cfg(all(matmul_openblas, not(matmul_blis)))]
        return MatmulKernel::OpenBlas;
        #[cfg(not(any(matmul_blis, matmul_openblas)))]
        return MatmulKernel::GemmCrate;
    }
}

#[allow(unsafe_code)]
#[allow(clippy::too_many_arguments)]
fn gemm_crate(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: &[f32],
    a_strides: (usize, usize),
    b: &[f32],
    b_strides: (usize, usize),
    threads: usize,
) {
    let par = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: `matmul` asserted that every index these strides reach lies inside the three
    // slices; `dst` is borrowed mutably, so it does not alias `a` or `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_strides.1 as isize,
            a_strides.0 as isize,
            b.as_ptr(),
            b_strides.1 as isize,
            b_strides.0 as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// BLIS through its typed API, which takes any row and column strides (no layout flags) and
/// does not clash with OpenBLAS's symbols.
///
/// Each product goes through the expert call `bli_sgemm_ex` with a runtime object of its own:
/// - the thread count is the call's, not a global that a product on another thread may set
///   between our setting it and our call reading it;
/// - BLIS 0.9's small-matrix ("sup") path is off whenever k is not a multiple of 8. Its
///   `bli_sgemmsup_rd_haswell_asm_1x16n` millikernel (the haswell, zen, zen2 and zen3
///   configurations) reads one element of a second row of A that a one-row problem does not
///   have, in the loop over the last k % 8 columns (flame/blis#821, fixed upstream by #824,
///   after 0.9). Where A ends at a page boundary that is a SIGSEGV: the models' unit tests
///   died of it twice on a Zen 1 machine. A test below puts A against a guard page;
/// - the sup path is also off for a product whose A is column-stored (A^T of a row-major
///   matrix, as in a weight gradient `delta^T x`) and whose three sizes are all 128 or more.
///   There the sup kernels took 1.3-1.8x the time of BLIS's packed path on the Zen 3 EPYC
///   (256x256x256: 0.66-0.83 ms against 0.51-0.54 ms), and the critic's train step went from
///   4.2-4.4 ms to 3.5-3.7 ms; below 128, or with A row-stored, the two were level or sup was
///   faster (BENCHMARKS.md, "The small-matrix path off for column-stored A").
#[cfg(matmul_blis)]
#[allow(unsafe_code)]
pub(crate) mod blis {
    use std::ffi::{CStr, c_char, c_void};

    /// BLIS's `dim_t` and `inc_t`: `signed long` in Debian's build (checked at run time).
    type Dim = i64;
    /// `trans_t`: BLIS_NO_TRANSPOSE.
    const NO_TRANSPOSE: u32 = 0;
    /// `arch_t`'s value for the reference kernels (`BLIS_ARCH_GENERIC` in 0.9's blis.h).
    const ARCH_GENERIC: u32 = 25;

    /// BLIS 0.9's `rntm_t` (blis.h; 88 bytes, `l3_sup` at offset 66, checked against the
    /// header with a C program). Used only on a 0.9 library ([`runtime_object_fits`]).
    #[repr(C)]
    struct Runtime {
        auto_factor: bool,
        num_threads: Dim,
        thrloop: [Dim; 6],
        pack_a: bool,
        pack_b: bool,
        l3_sup: bool,
        sba_pool: *mut c_void,
        pba: *mut c_void,
    }

    impl Runtime {
        /// `BLIS_RNTM_INITIALIZER` followed by `bli_rntm_set_num_threads(threads)`.
        fn new(threads: usize, small_matrix_path: bool) -> Self {
            Self {
                auto_factor: true,
                num_threads: threads.max(1) as Dim,
                thrloop: [-1; 6],
                pack_a: false,
                pack_b: false,
                l3_sup: small_matrix_path,
                sba_pool: std::ptr::null_mut(),
                pba: std::ptr::null_mut(),
            }
        }
    }

    // Linked by the build script, which found the library.
    unsafe extern "C" {
        #[allow(clippy::too_many_arguments)]
        fn bli_sgemm_ex(
            transa: u32,
            transb: u32,
            m: Dim,
            n: Dim,
            k: Dim,
            alpha: *const f32,
            a: *const f32,
            rsa: Dim,
            csa: Dim,
            b: *const f32,
            rsb: Dim,
            csb: Dim,
            beta: *const f32,
            c: *mut f32,
            rsc: Dim,
            csc: Dim,
            cntx: *const c_void,
            rntm: *mut Runtime,
        );
        fn bli_init();
        fn bli_thread_set_num_threads(n: Dim);
        fn bli_info_get_int_type_size() -> Dim;
        fn bli_info_get_version_str() -> *const c_char;
        fn bli_arch_query_id() -> u32;
        fn bli_arch_string(id: u32) -> *const c_char;
    }

    /// The library's version, e.g. "0.9.0".
    fn version() -> String {
        // SAFETY: BLIS returns a pointer to a static NUL-terminated string.
        unsafe { CStr::from_ptr(bli_info_get_version_str()) }.to_string_lossy().into_owned()
    }

    /// Whether our [`Runtime`] mirrors the loaded library's `rntm_t` (0.9's layout; 1.0
    /// changed the runtime object and has the millikernel fixed, so it gets a null runtime,
    /// BLIS's global one).
    fn runtime_object_fits() -> bool {
        static FITS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *FITS.get_or_init(|| {
            let v = version();
            let fits = v.starts_with("0.9");
            if !fits {
                tracing::debug!(version = %v, "BLIS is not 0.9: products use its global runtime");
            }
            fits
        })
    }

    /// The kernels BLIS runs in this process (its sub-configuration: "skx", "zen", "haswell",
    /// "generic", ...); chosen once, when BLIS first runs, from `BLIS_ARCH_TYPE` or the CPU.
    pub fn arch() -> String {
        // SAFETY: `bli_init` is idempotent and thread-safe (BLIS's own init-once); the query
        // then returns a static string. Without the init, a query before the first product
        // aborts the process ("uninitialized context in gks").
        let (id, name) = unsafe {
            bli_init();
            let id = bli_arch_query_id();
            (id, CStr::from_ptr(bli_arch_string(id)).to_string_lossy().into_owned())
        };
        if id == ARCH_GENERIC && super::cpu_has_avx512() {
            tracing::warn!(
                "BLIS runs its generic (reference) kernels on a CPU with AVX-512: products run \
                 at a tenth of their speed; set BLIS_ARCH_TYPE={} (skx) before the process \
                 starts",
                super::BLIS_ARCH_SKX
            );
        }
        name
    }

    fn check_library() {
        static CHECKED: std::sync::Once = std::sync::Once::new();
        CHECKED.call_once(|| {
            // SAFETY: a query without arguments.
            let bits = unsafe { bli_info_get_int_type_size() };
            // 64, or 0 for C's `long`, which is 64 bits on the Unix targets we build for.
            assert!(
                bits == 64 || (bits == 0 && std::mem::size_of::<std::ffi::c_long>() == 8),
                "libblis uses {bits}-bit dimensions; the fast MLP needs a 64-bit build"
            );
            tracing::debug!(version = %version(), kernels = %arch(), "BLIS");
        });
    }

    /// Whether a product may take BLIS 0.9's small-matrix path (the module's doc says why not).
    pub(super) fn small_matrix_path(
        m: usize,
        n: usize,
        k: usize,
        (a_row_stride, _): (usize, usize),
    ) -> bool {
        let a_column_stored = a_row_stride == 1 && k > 1;
        k.is_multiple_of(8) && !(a_column_stored && m.min(n).min(k) >= 128)
    }

    #[allow(clippy::too_many_arguments)]
    pub(super) fn sgemm(
        m: usize,
        n: usize,
        k: usize,
        dst: &mut [f32],
        accumulate: bool,
        a: &[f32],
        a_strides: (usize, usize),
        b: &[f32],
        b_strides: (usize, usize),
        threads: usize,
    ) {
        check_library();
        let (alpha, beta) = (1.0f32, if accumulate { 1.0f32 } else { 0.0 });
        let d = |x: usize| x as Dim;
        // SAFETY: the caller asserted that every element these strides reach lies inside the
        // slices; BLIS reads `a` and `b` and writes only the m x n view of `dst` (row stride n).
        // Our runtime object, where used, lives across the call and matches the library's layout.
        unsafe {
            // Without our runtime object, BLIS's global one (a null runtime), with the
            // process-wide thread count set first.
            let mut runtime = runtime_object_fits()
                .then(|| Runtime::new(threads, small_matrix_path(m, n, k, a_strides)));
            let runtime_ptr = match runtime.as_mut() {
                Some(r) => r as *mut Runtime,
                None => {
                    bli_thread_set_num_threads(d(threads));
                    std::ptr::null_mut()
                }
            };
            bli_sgemm_ex(
                NO_TRANSPOSE,
                NO_TRANSPOSE,
                d(m),
                d(n),
                d(k),
                &alpha,
                a.as_ptr(),
                d(a_strides.0),
                d(a_strides.1),
                b.as_ptr(),
                d(b_strides.0),
                d(b_strides.1),
                &beta,
                dst.as_mut_ptr(),
                d(n),
                1,
                std::ptr::null(),
                runtime_ptr,
            );
        }
    }
}

#[cfg(matmul_openblas)]
#[allow(unsafe_code)]
mod openblas {
    use std::os::raw::c_int;

    const ROW_MAJOR: c_int = 101;
    const NO_TRANS: c_int = 111;
    const TRANS: c_int = 112;

    // Linked by the build script, which found the library.
    unsafe extern "C" {
        fn cblas_sgemm(
            order: c_int,
            trans_a: c_int,
            trans_b: c_int,
            m: c_int,
            n: c_int,
            k: c_int,
            alpha: f32,
            a: *const f32,
            lda: c_int,
            b: *const f32,
            ldb: c_int,
            beta: f32,
            c: *mut f32,
            ldc: c_int,
        );
        fn openblas_set_num_threads(n: c_int);
    }

    /// (transpose flag, leading dimension) of a `rows x cols` view with the given strides.
    /// BLAS wants ld >= cols (no transpose) or >= rows (transposed), also for one-row or
    /// one-column views whose other stride is irrelevant.
    fn layout(rows: usize, cols: usize, (rs, cs): (usize, usize)) -> (c_int, c_int) {
        if cs == 1 && (rows == 1 || rs >= cols) {
            (NO_TRANS, rs.max(cols) as c_int)
        } else {
            (TRANS, cs.max(rows) as c_int)
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub(super) fn sgemm(
        m: usize,
        n: usize,
        k: usize,
        dst: &mut [f32],
        accumulate: bool,
        a: &[f32],
        a_strides: (usize, usize),
        b: &[f32],
        b_strides: (usize, usize),
        threads: usize,
    ) {
        assert!(a_strides.0 == 1 || a_strides.1 == 1, "A must be row- or column-major");
        assert!(b_strides.0 == 1 || b_strides.1 == 1, "B must be row- or column-major");
        let (ta, lda) = layout(m, k, a_strides);
        let (tb, ldb) = layout(k, n, b_strides);
        // SAFETY: the caller asserted the slices cover every element reached with these leading
        // dimensions; OpenBLAS reads `a`, `b` and writes only `dst` (m x n, ldc = n).
        unsafe {
            openblas_set_num_threads(threads as c_int);
            cblas_sgemm(
                ROW_MAJOR,
                ta,
                tb,
                m as c_int,
                n as c_int,
                k as c_int,
                1.0,
                a.as_ptr(),
                lda,
                b.as_ptr(),
                ldb,
                if accumulate { 1.0 } else { 0.0 },
                dst.as_mut_ptr(),
                n as c_int,
            );
        }
    }
}

/// `BLIS_ARCH_TYPE` of BLIS's AVX-512 kernels (`BLIS_ARCH_SKX` in 0.9's `arch_t`).
pub const BLIS_ARCH_SKX: u32 = 0;

/// Whether this CPU runs AVX-512 with the extensions BLIS's `skx` kernels use.
pub fn cpu_has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512dq")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// The `BLIS_ARCH_TYPE` a process should start with, if any: the AVX-512 (`skx`) kernels on a
/// CPU that has AVX-512, unless the variable is set already. BLIS 0.9 knows AMD's CPUs up to
/// family 0x19: on a Zen 5 (family 0x1a) it falls back to its reference kernels, which ran a
/// 256^3 product at 11.6 GFLOP/s on one core where `skx` ran it at 74-160 (BENCHMARKS.md).
/// On Intel's AVX-512 parts BLIS picks `skx` itself. BLIS reads the variable once, when it
/// first runs, so the binary sets it first thing in `main` and `scripts/test.sh` exports the
/// same choice for the tests.
pub fn blis_arch_override() -> Option<String> {
    if std::env::var_os("BLIS_ARCH_TYPE").is_some() || !cpu_has_avx512() {
        return None;
    }
    Some(BLIS_ARCH_SKX.to_string())
}

impl MatmulKernel {
    /// The BLAS libraries this build links (none in a `gemm`-only build), for tests that
    /// compare each against the `gemm` crate.
    pub const LIBRARIES: &'static [MatmulKernel] = &[
        #[cfg(matmul_blis)]
        MatmulKernel::Blis,
        #[cfg(matmul_openblas)]
        MatmulKernel::OpenBlas,
    ];
}

/// What the build script chose, and from where ("blis from /usr/lib/x86_64-linux-gnu",
/// "gemm crate (pure Rust)").
pub const BUILD_CHOICE: &str = env!("ALLDAYNAV_MATMUL_BUILD");

/// The kernels [`MatmulKernel::default`] runs: BLIS's sub-configuration ("skx", "zen",
/// "generic", ...), OpenBLAS or the `gemm` crate. For benchmarks to print beside their figures.
pub fn kernels_in_use() -> String {
    match MatmulKernel::default() {
        #[cfg(matmul_blis)]
        MatmulKernel::Blis => format!("BLIS {}", blis::arch()),
        #[cfg(matmul_openblas)]
        MatmulKernel::OpenBlas => "OpenBLAS".to_string(),
        MatmulKernel::GemmCrate => "gemm crate".to_string(),
    }
}

thread_local! {
    /// This thread's product threads, where [`with_product_threads`] set them (0: unset).
    static PRODUCT_THREADS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// Threads for a product: those [`with_product_threads`] set on this thread, else what candle
/// uses for its own CPU ops (`RAYON_NUM_THREADS`, else every core).
pub fn threads() -> usize {
    match PRODUCT_THREADS.with(|t| t.get()) {
        0 => candle_core::utils::get_num_threads(),
        n => n,
    }
}

/// Runs `f` with this thread's products on `n` threads (a batch split runs each shard's graph
/// on a thread of its own with single-threaded products), then restores the earlier setting,
/// also where `f` panics.
pub fn with_product_threads<R>(n: usize, f: impl FnOnce() -> R) -> R {
    struct Restore(usize);
    impl Drop for Restore {
        fn drop(&mut self) {
            PRODUCT_THREADS.with(|t| t.set(self.0));
        }
    }
    let _restore = Restore(PRODUCT_THREADS.with(|t| t.replace(n.max(1))));
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every stride pattern the step uses, and an accumulating product, against a plain loop;
    /// small, and large enough (all sizes 128 or more) that BLIS takes its packed path where A
    /// is column-stored.
    #[test]
    fn every_kernel_multiplies_strided_views() {
        for (m, n, k) in [(37, 29, 41), (130, 136, 144)] {
            multiplies_strided_views(m, n, k);
        }
    }

    fn multiplies_strided_views(m: usize, n: usize, k: usize) {
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 104729) % 97) as f32 / 48.0 - 1.0).collect();
        let kernels = [
            #[cfg(matmul_blis)]
            MatmulKernel::Blis,
            #[cfg(matmul_openblas)]
            MatmulKernel::OpenBlas,
            MatmulKernel::GemmCrate,
        ];
        #[cfg(matmul_blis)]
        if m >= 128 {
            // The case of interest: column-stored A on the packed path.
            assert!(!blis::small_matrix_path(m, n, k, (1, m)));
            assert!(blis::small_matrix_path(m, n, k, (k, 1)));
        }
        for kernel in kernels {
            for (a_s, b_s) in
                [((k, 1), (n, 1)), ((1, m), (n, 1)), ((k, 1), (1, k)), ((1, m), (1, k))]
            {
                let at = |i: usize, p: usize| a[i * a_s.0 + p * a_s.1];
                let bt = |p: usize, j: usize| b[p * b_s.0 + j * b_s.1];
                for accumulate in [false, true] {
                    let mut d = vec![0.5f32; m * n];
                    matmul(kernel, m, n, k, &mut d, accumulate, &a, a_s, &b, b_s, 2);
                    for i in 0..m {
                        for j in 0..n {
                            let want = (0..k).map(|p| at(i, p) * bt(p, j)).sum::<f32>()
                                + if accumulate { 0.5 } else { 0.0 };
                            let got = d[i * n + j];
                            assert!(
                                (got - want).abs() < 1e-4 * (1.0 + want.abs()),
                                "{kernel:?} {a_s:?} {b_s:?} acc {accumulate} [{i},{j}]: {got} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }

    /// f32 buffers that end at a page boundary followed by a page that cannot be read, so a
    /// kernel that reads one element past an operand faults at once instead of now and then.
    #[cfg(all(matmul_blis, target_os = "linux", target_arch = "x86_64"))]
    #[allow(unsafe_code)]
    mod guarded {
        use std::ffi::{c_int, c_long, c_void};

        unsafe extern "C" {
            fn mmap(
                a: *mut c_void,
                len: usize,
                prot: c_int,
                f: c_int,
                fd: c_int,
                o: c_long,
            ) -> *mut c_void;
            fn mprotect(a: *mut c_void, len: usize, prot: c_int) -> c_int;
            fn munmap(a: *mut c_void, len: usize) -> c_int;
        }
        const PAGE: usize = 4096;

        pub struct Guarded {
            base: *mut c_void,
            span: usize,
            len: usize,
        }

        impl Guarded {
            pub fn new(values: impl Iterator<Item = f32>, len: usize) -> Self {
                let span = (len * 4).div_ceil(PAGE) * PAGE + PAGE;
                // SAFETY: an anonymous private mapping, then its last page made unreadable;
                // both calls are checked.
                let base = unsafe { mmap(std::ptr::null_mut(), span, 1 | 2, 0x02 | 0x20, -1, 0) };
                assert!(base as isize != -1, "mmap failed");
                let guard = unsafe { base.cast::<u8>().add(span - PAGE) };
                assert_eq!(unsafe { mprotect(guard.cast(), PAGE, 0) }, 0, "mprotect failed");
                let mut g = Self { base, span, len };
                for (d, v) in g.slice_mut().iter_mut().zip(values) {
                    *d = v;
                }
                g
            }

            fn start(&self) -> *mut f32 {
                // SAFETY: inside the mapping; the `len` floats end where the guard page starts.
                unsafe { self.base.cast::<u8>().add(self.span - PAGE - self.len * 4).cast() }
            }

            pub fn slice(&self) -> &[f32] {
                // SAFETY: `len` initialised, readable floats owned by self.
                unsafe { std::slice::from_raw_parts(self.start(), self.len) }
            }

            fn slice_mut(&mut self) -> &mut [f32] {
                // SAFETY: as `slice`, borrowed mutably.
                unsafe { std::slice::from_raw_parts_mut(self.start(), self.len) }
            }
        }

        impl Drop for Guarded {
            fn drop(&mut self) {
                // SAFETY: the mapping made in `new`, unmapped once.
                unsafe { munmap(self.base, self.span) };
            }
        }
    }

    /// Small products in every stride pattern, each operand against a guard page, checked
    /// against a plain loop.
    #[cfg(all(matmul_blis, target_os = "linux", target_arch = "x86_64"))]
    fn guarded_products() {
        use guarded::Guarded;
        for m in 1..=8 {
            for n in [1, 8, 16, 17, 33] {
                for k in 1..=17 {
                    let a = Guarded::new((0..m * k).map(|i| (i % 7) as f32 - 3.0), m * k);
                    let b = Guarded::new((0..k * n).map(|i| (i % 5) as f32 - 2.0), k * n);
                    for (a_s, b_s) in
                        [((k, 1), (n, 1)), ((1, m), (n, 1)), ((k, 1), (1, k)), ((1, m), (1, k))]
                    {
                        let (a, b) = (a.slice(), b.slice());
                        let mut d = vec![0.0f32; m * n];
                        matmul(MatmulKernel::Blis, m, n, k, &mut d, false, a, a_s, b, b_s, 1);
                        for i in 0..m {
                            for j in 0..n {
                                let want: f32 = (0..k)
                                    .map(|p| a[i * a_s.0 + p * a_s.1] * b[p * b_s.0 + j * b_s.1])
                                    .sum();
                                assert_eq!(d[i * n + j], want, "{m}x{n}x{k} {a_s:?} {b_s:?}");
                            }
                        }
                    }
                }
            }
        }
    }

    /// BLIS 0.9's `rd_haswell_asm_1x16n` millikernel read past A (module `blis`): the grid
    /// of small products runs here on whatever kernels BLIS chose, then in a child process on
    /// the haswell ones (`BLIS_ARCH_TYPE=3`, where the faulty millikernel lives; with the
    /// small-matrix path on, the child died at 1 x 16 x 2, A row-major, B column-major).
    #[cfg(all(matmul_blis, target_os = "linux", target_arch = "x86_64"))]
    #[test]
    fn blis_products_stay_inside_their_operands() {
        const CHILD: &str = "ALLDAYNAV_GUARDED_PRODUCTS_CHILD";
        guarded_products();
        if std::env::var_os(CHILD).is_some()
            || !(std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma"))
        {
            return;
        }
        let status = std::process::Command::new(std::env::current_exe().expect("test binary"))
            .args(["--exact", "blas::tests::blis_products_stay_inside_their_operands"])
            .args(["--test-threads", "1", "--quiet"])
            .env(CHILD, "1")
            .env("BLIS_ARCH_TYPE", "3")
            .stdout(std::process::Stdio::null())
            .status()
            .expect("re-run the test binary");
        assert!(status.success(), "the products on BLIS's haswell kernels failed: {status}");
    }
}
