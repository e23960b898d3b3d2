//! Matrix products on row-major f32 buffers in a BLAS: what the fast MLP train step
//! (`alldaynav_jobs::fast_mlp`) and the trainable layers ([`crate::trainable::Linear`]) multiply
//! with. candle's own CPU kernel (the `gemm` crate) runs at 11-14 GFLOP/s on one core of this
//! machine's AVX2 EPYC, where BLIS runs at 35-42 (BENCHMARKS.md).
//!
//! Kernels by cargo feature (the jobs crate turns on `blis` by default): `blis`, BLIS's typed
//! API (Debian `libblis-openmp-dev`); `openblas`, OpenBLAS's cblas (`libopenblas-dev`); with
//! neither, the `gemm` crate.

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
        #[cfg(feature = "blis")]
        MatmulKernel::Blis => {
            blis::sgemm(m, n, k, dst, accumulate, a, a_strides, b, b_strides, threads)
        }
        #[cfg(feature = "openblas")]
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
    /// BLIS's sgemm (feature `blis`, the default): the fastest on both CPUs this machine has
    /// had; at 256x256x256 3.6x OpenBLAS 0.3.21's speed on one thread of the AVX2 EPYC, where
    /// OpenBLAS falls to 11 GFLOP/s below about 384 columns (BENCHMARKS.md).
    #[cfg(feature = "blis")]
    Blis,
    /// OpenBLAS sgemm (feature `openblas`, instead of `blis`).
    #[cfg(feature = "openblas")]
    OpenBlas,
    /// The `gemm` crate, candle's own kernel: bit-for-bit closest to plain candle.
    GemmCrate,
}

impl Default for MatmulKernel {
    fn default() -> Self {
        #[cfg(feature = "blis")]
        return MatmulKernel::Blis;
        #[cfg(all(feature = "openblas", not(feature = "blis")))]
        return MatmulKernel::OpenBlas;
        #[cfg(not(any(feature = "blis", feature = "openblas")))]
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

// Both libraries export `cblas_sgemm`, and which one a call binds to would depend on link order.
#[cfg(all(feature = "blis", feature = "openblas"))]
compile_error!("features `blis` and `openblas` both export cblas_sgemm: enable one of them");

/// BLIS through its typed API, which takes any row and column strides (no layout flags) and
/// does not clash with OpenBLAS's symbols.
#[cfg(feature = "blis")]
#[allow(unsafe_code)]
mod blis {
    /// BLIS's `dim_t` and `inc_t`: `signed long` in Debian's build (checked at run time).
    type Dim = i64;
    /// `trans_t`: BLIS_NO_TRANSPOSE.
    const NO_TRANSPOSE: u32 = 0;

    #[link(name = "blis")]
    unsafe extern "C" {
        #[allow(clippy::too_many_arguments)]
        fn bli_sgemm(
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
        );
        fn bli_thread_set_num_threads(n: Dim);
        fn bli_info_get_int_type_size() -> Dim;
    }

    fn check_integer_size() {
        static CHECKED: std::sync::Once = std::sync::Once::new();
        CHECKED.call_once(|| {
            // SAFETY: a query without arguments.
            let bits = unsafe { bli_info_get_int_type_size() };
            // 64, or 0 for C's `long`, which is 64 bits on the Unix targets we build for.
            assert!(
                bits == 64 || (bits == 0 && std::mem::size_of::<std::ffi::c_long>() == 8),
                "libblis uses {bits}-bit dimensions; the fast MLP needs a 64-bit build"
            );
        });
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
        check_integer_size();
        let (alpha, beta) = (1.0f32, if accumulate { 1.0f32 } else { 0.0 });
        let d = |x: usize| x as Dim;
        // SAFETY: the caller asserted that every element these strides reach lies inside the
        // slices; BLIS reads `a` and `b` and writes only the m x n view of `dst` (row stride n).
        unsafe {
            bli_thread_set_num_threads(d(threads));
            bli_sgemm(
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
            );
        }
    }
}

#[cfg(feature = "openblas")]
#[allow(unsafe_code)]
mod openblas {
    use std::os::raw::c_int;

    const ROW_MAJOR: c_int = 101;
    const NO_TRANS: c_int = 111;
    const TRANS: c_int = 112;

    #[link(name = "openblas")]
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

/// Threads for a product: what candle uses for its own CPU ops (`RAYON_NUM_THREADS`, else
/// every core).
pub fn threads() -> usize {
    candle_core::utils::get_num_threads()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every stride pattern the step uses, and an accumulating product, against a plain loop.
    #[test]
    fn every_kernel_multiplies_strided_views() {
        let (m, n, k) = (37, 29, 41);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 104729) % 97) as f32 / 48.0 - 1.0).collect();
        let kernels = [
            #[cfg(feature = "blis")]
            MatmulKernel::Blis,
            #[cfg(feature = "openblas")]
            MatmulKernel::OpenBlas,
            MatmulKernel::GemmCrate,
        ];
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
                                (got - want).abs() < 1e-4,
                                "{kernel:?} {a_s:?} {b_s:?} acc {accumulate} [{i},{j}]: {got} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }
}
