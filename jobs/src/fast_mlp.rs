//! A fast train step for ReLU MLPs (the CQL critic, 280-256-256-256-1): forward, backward
//! and AdamW on pre-allocated buffers, with every matmul a single `gemm` call (the kernel
//! library candle itself uses) and bias, ReLU, loss and optimiser fused into single passes.
//!
//! It computes exactly what the plain candle path computes (`candle_nn::Linear` layers with
//! ReLU, `candle_nn::loss::mse`, `candle_nn::AdamW`): a test checks loss and parameters agree
//! within 1e-5 over 10 steps. Weights use candle's layout ([out, in] row-major) and move to
//! and from a `VarMap` under candle's parameter names (`l0.weight`, `l0.bias`, ...), so the
//! model stays an ordinary candle module for inference and checkpoints.
//!
//! Why it is faster: candle builds a graph of ~40 tensors per step, allocates each, and runs
//! the optimiser as ~10 separate element-wise kernels per parameter; here the temporaries
//! are allocated once, backward writes gradients in place, and AdamW is one loop.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

use crate::JobError;
pub use alldaynav_models::blas::MatmulKernel;
use alldaynav_models::blas::matmul;

/// AdamW hyper-parameters (candle's `ParamsAdamW` defaults).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        let p = candle_nn::ParamsAdamW::default();
        Self { lr: p.lr, beta1: p.beta1, beta2: p.beta2, eps: p.eps, weight_decay: p.weight_decay }
    }
}

impl From<AdamWConfig> for candle_nn::ParamsAdamW {
    fn from(c: AdamWConfig) -> Self {
        Self { lr: c.lr, beta1: c.beta1, beta2: c.beta2, eps: c.eps, weight_decay: c.weight_decay }
    }
}

/// One dense layer's parameters and optimiser state, flat.
#[derive(Debug, Clone)]
struct Layer {
    input: usize,
    output: usize,
    /// [output, input] row-major, as `candle_nn::Linear`.
    w: Vec<f32>,
    b: Vec<f32>,
    gw: Vec<f32>,
    gb: Vec<f32>,
    mw: Vec<f32>,
    vw: Vec<f32>,
    mb: Vec<f32>,
    vb: Vec<f32>,
}

/// The fast MLP trainer. Hidden layers use ReLU, the last layer is linear.
#[derive(Debug, Clone)]
pub struct FastMlp {
    layers: Vec<Layer>,
    batch: usize,
    /// acts[0] = input copy; acts[l + 1] = output of layer l (after ReLU for hidden layers).
    acts: Vec<Vec<f32>>,
    /// Gradient w.r.t. each layer's output (pre-activation after masking).
    deltas: Vec<Vec<f32>>,
    adam: AdamWConfig,
    step_t: i32,
    threads: usize,
    kernel: MatmulKernel,
    split: ThreadSplit,
    /// Shards of the batch's rows the step runs on (1: the whole batch on one task).
    shards: usize,
    /// With [`ThreadSplit::RowsSummed`], the weight and bias gradients of batch shards 1..
    /// (shard 0 writes the layers' own), per shard and layer; otherwise empty.
    shard_grads: Vec<Vec<(Vec<f32>, Vec<f32>)>>,
}

/// The step's element-wise passes, compiled a second time for AVX2 and chosen at run time
/// (the build targets baseline x86-64, whose SSE2 does 4 lanes where AVX2 does 8). Both
/// versions run the same scalar code: no sum is reordered and nothing is contracted into an
/// FMA, so they give bit-identical results.
mod elementwise {
    /// AdamW constants of one step.
    #[derive(Clone, Copy)]
    pub(super) struct AdamStep {
        pub b1: f32,
        pub b2: f32,
        pub one_b1: f32,
        pub one_b2: f32,
        pub scale_m: f32,
        pub scale_v: f32,
        pub decay: f32,
        pub lr: f32,
        pub eps: f32,
        /// The gradients' clipping factor (1: none; `g * 1.0` is `g` exactly).
        pub grad_scale: f32,
    }

    #[inline(always)]
    fn adamw_body(theta: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: AdamStep) {
        for (((t, g), m), v) in theta.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            let g = g * c.grad_scale;
            *m = *m * c.b1 + g * c.one_b1;
            *v = *v * c.b2 + (g * g) * c.one_b2;
            let adjusted = (*m * c.scale_m) / ((*v * c.scale_v).sqrt() + c.eps);
            *t = *t * c.decay - adjusted * c.lr;
        }
    }

    #[inline(always)]
    fn relu_body(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = v.max(0.0);
        }
    }

    /// Zeroes `delta` where the activation is not positive (the ReLU's backward).
    #[inline(always)]
    fn relu_mask_body(delta: &mut [f32], act: &[f32]) {
        for (d, a) in delta.iter_mut().zip(act) {
            *d = if *a <= 0.0 { 0.0 } else { *d };
        }
    }

    /// Sums of the columns `offset..offset + gb.len()` of `delta` [rows, width] into `gb`,
    /// row by row (the same order as the plain loop, for any range of columns).
    #[inline(always)]
    fn column_sums_body(gb: &mut [f32], delta: &[f32], width: usize, offset: usize) {
        gb.fill(0.0);
        let cols = gb.len();
        for row in delta.chunks_exact(width) {
            for (g, d) in gb.iter_mut().zip(&row[offset..offset + cols]) {
                *g += d;
            }
        }
    }

    /// `out[r] += row_r . w` for the rows of `inp` ([out.len(), w.len()]), each dot in 16
    /// partial sums (a one-unit layer's forward).
    #[inline(always)]
    fn row_dots_body(out: &mut [f32], inp: &[f32], w: &[f32]) {
        let n = w.len();
        let whole = n - n % 16;
        for (o, row) in out.iter_mut().zip(inp.chunks_exact(n)) {
            let mut acc = [0.0f32; 16];
            for (x, y) in row[..whole].chunks_exact(16).zip(w[..whole].chunks_exact(16)) {
                for j in 0..16 {
                    acc[j] += x[j] * y[j];
                }
            }
            let mut sum = acc.iter().sum::<f32>();
            for (x, y) in row[whole..].iter().zip(&w[whole..]) {
                sum += x * y;
            }
            *o += sum;
        }
    }

    /// `dst[i] = sum_r scale[r] rows[r, i]`, row by row (a one-unit layer's weight gradient).
    #[inline(always)]
    fn weighted_row_sum_body(dst: &mut [f32], rows: &[f32], scale: &[f32]) {
        dst.fill(0.0);
        for (row, s) in rows.chunks_exact(dst.len()).zip(scale) {
            for (d, x) in dst.iter_mut().zip(row) {
                *d += s * x;
            }
        }
    }

    /// `dst[r, :] = scale[r] w` (a one-unit layer's gradient at its input).
    #[inline(always)]
    fn scaled_rows_body(dst: &mut [f32], scale: &[f32], w: &[f32]) {
        for (row, s) in dst.chunks_exact_mut(w.len()).zip(scale) {
            for (d, x) in row.iter_mut().zip(w) {
                *d = s * x;
            }
        }
    }

    #[inline(always)]
    fn add_into_body(dst: &mut [f32], src: &[f32]) {
        for (d, s) in dst.iter_mut().zip(src) {
            *d += s;
        }
    }

    fn have_avx2() -> bool {
        #[cfg(target_arch = "x86_64")]
        return std::arch::is_x86_feature_detected!("avx2");
        #[cfg(not(target_arch = "x86_64"))]
        return false;
    }

    /// Each `name(args) => body` as `pub(super) fn name`, which runs `body` compiled for AVX2
    /// where the CPU has it and as built otherwise.
    macro_rules! dispatched {
        ($(fn $name:ident($($arg:ident: $ty:ty),* $(,)?) => $body:ident;)*) => {
            #[cfg(target_arch = "x86_64")]
            mod avx2 {
                use super::*;
                $(
                    #[target_feature(enable = "avx2")]
                    pub(super) fn $name($($arg: $ty),*) {
                        $body($($arg),*)
                    }
                )*
            }
            $(
                // SAFETY: the AVX2 version runs only after the CPU said it has AVX2; the
                // functions touch nothing but their arguments.
                #[allow(unsafe_code)]
                pub(super) fn $name($($arg: $ty),*) {
                    #[cfg(target_arch = "x86_64")]
                    if have_avx2() {
                        return unsafe { avx2::$name($($arg),*) };
                    }
                    $body($($arg),*)
                }
            )*
        };
    }

    dispatched! {
        fn add_into(dst: &mut [f32], src: &[f32]) => add_into_body;
        fn adamw(t: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: AdamStep) => adamw_body;
        fn relu(x: &mut [f32]) => relu_body;
        fn relu_mask(delta: &mut [f32], act: &[f32]) => relu_mask_body;
        fn column_sums(gb: &mut [f32], delta: &[f32], width: usize, offset: usize) => column_sums_body;
        fn row_dots(out: &mut [f32], inp: &[f32], w: &[f32]) => row_dots_body;
        fn weighted_row_sum(dst: &mut [f32], rows: &[f32], scale: &[f32]) => weighted_row_sum_body;
        fn scaled_rows(dst: &mut [f32], scale: &[f32], w: &[f32]) => scaled_rows_body;
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        /// The dispatched (AVX2 where the CPU has it) and the plain passes agree bit for bit.
        #[test]
        fn dispatched_passes_equal_the_plain_ones() {
            let n = 1031; // not a multiple of any vector width
            let data = |seed: u32| -> Vec<f32> {
                (0..n as u32)
                    .map(|i| ((i.wrapping_mul(2654435761) ^ seed) % 2001) as f32 / 1000.0 - 1.0)
                    .collect()
            };
            let c = AdamStep {
                b1: 0.9,
                b2: 0.999,
                one_b1: 0.1,
                one_b2: 0.001,
                scale_m: 1.7,
                scale_v: 2.3,
                decay: 0.9999,
                lr: 3e-4,
                eps: 1e-8,
                grad_scale: 0.7,
            };
            let (g, act) = (data(1), data(2));
            let (mut t1, mut m1, mut v1) =
                (data(3), data(4), data(5).iter().map(|x| x.abs()).collect::<Vec<_>>());
            let (mut t2, mut m2, mut v2) = (t1.clone(), m1.clone(), v1.clone());
            adamw(&mut t1, &g, &mut m1, &mut v1, c);
            adamw_body(&mut t2, &g, &mut m2, &mut v2, c);
            assert_eq!((t1, m1, v1), (t2, m2, v2));
            let (mut x1, mut x2) = (data(6), data(6));
            relu(&mut x1);
            relu_body(&mut x2);
            assert_eq!(x1, x2);
            let (mut d1, mut d2) = (data(7), data(7));
            relu_mask(&mut d1, &act);
            relu_mask_body(&mut d2, &act);
            assert_eq!(d1, d2);
            let delta = data(8)[..1000].to_vec();
            let (mut s1, mut s2) = (vec![0.0; 40], vec![0.0; 40]);
            column_sums(&mut s1, &delta, 40, 0);
            column_sums_body(&mut s2, &delta, 40, 0);
            assert_eq!(s1, s2);
            // A range of columns sums each as the whole does.
            let mut part = vec![0.0; 13];
            column_sums(&mut part, &delta, 40, 21);
            assert_eq!(part, s1[21..34]);
            // The one-unit layer's passes (37 columns: 16-wide blocks and a tail).
            let (rows, scale, w) = (&data(9)[..37 * 20], &data(10)[..20], &data(11)[..37]);
            let (mut o1, mut o2) = (data(12)[..20].to_vec(), data(12)[..20].to_vec());
            row_dots(&mut o1, rows, w);
            row_dots_body(&mut o2, rows, w);
            assert_eq!(o1, o2);
            let (mut g1, mut g2) = (vec![1.0; 37], vec![2.0; 37]);
            weighted_row_sum(&mut g1, rows, scale);
            weighted_row_sum_body(&mut g2, rows, scale);
            assert_eq!(g1, g2);
            let (mut r1, mut r2) = (vec![0.0; 37 * 20], vec![0.0; 37 * 20]);
            scaled_rows(&mut r1, scale, w);
            scaled_rows_body(&mut r2, scale, w);
            assert_eq!(r1, r2);
        }
    }
}

impl FastMlp {
    /// A trainer for layer sizes `sizes` (input first) at a fixed batch size, with the given
    /// initial weights ([out, in] row-major) and biases per layer.
    pub fn new(
        sizes: &[usize],
        batch: usize,
        weights: Vec<(Vec<f32>, Vec<f32>)>,
        adam: AdamWConfig,
        threads: usize,
    ) -> Result<Self, JobError> {
        if sizes.len() < 2 || weights.len() != sizes.len() - 1 {
            return Err(JobError::Config(format!(
                "{} layer sizes need {} weight pairs, got {}",
                sizes.len(),
                sizes.len().saturating_sub(1),
                weights.len()
            )));
        }
        let mut layers = Vec::new();
        for (l, (w, b)) in weights.into_iter().enumerate() {
            let (input, output) = (sizes[l], sizes[l + 1]);
            if w.len() != input * output || b.len() != output {
                return Err(JobError::Config(format!(
                    "layer {l}: weight {} / bias {} do not fit {input} -> {output}",
                    w.len(),
                    b.len()
                )));
            }
            layers.push(Layer {
                input,
                output,
                w,
                b,
                gw: vec![0.0; input * output],
                gb: vec![0.0; output],
                mw: vec![0.0; input * output],
                vw: vec![0.0; input * output],
                mb: vec![0.0; output],
                vb: vec![0.0; output],
            });
        }
        let acts = sizes.iter().map(|s| vec![0.0; batch * s]).collect();
        let deltas = sizes[1..].iter().map(|s| vec![0.0; batch * s]).collect();
        let split = ThreadSplit::default();
        let shards = row_shards(threads, batch, split);
        let shard_grads = shard_gradients(&layers, shards, split);
        Ok(Self {
            layers,
            batch,
            acts,
            deltas,
            adam,
            step_t: 0,
            threads: threads.max(1),
            kernel: MatmulKernel::default(),
            split,
            shards,
            shard_grads,
        })
    }

    /// Chooses the matmul kernel (default: [`MatmulKernel::default`]).
    pub fn with_kernel(mut self, kernel: MatmulKernel) -> Self {
        self.kernel = kernel;
        self
    }

    /// Chooses how the step uses its threads (default: [`ThreadSplit::RowsThenUnits`]).
    pub fn with_split(mut self, split: ThreadSplit) -> Self {
        self.split = split;
        self.shards = row_shards(self.threads, self.batch, split);
        self.shard_grads = shard_gradients(&self.layers, self.shards, split);
        self
    }

    /// Reads initial parameters from a `VarMap` with candle's names `{prefix}{l}.weight/bias`.
    pub fn from_varmap(
        varmap: &VarMap,
        prefix: &str,
        sizes: &[usize],
        batch: usize,
        adam: AdamWConfig,
        threads: usize,
    ) -> Result<Self, JobError> {
        let data =
            varmap.data().lock().map_err(|_| JobError::Config("varmap lock poisoned".into()))?;
        let mut weights = Vec::new();
        for l in 0..sizes.len() - 1 {
            let get = |n: &str| -> Result<Vec<f32>, JobError> {
                let v = data
                    .get(&format!("{prefix}{l}.{n}"))
                    .ok_or_else(|| JobError::Config(format!("varmap has no `{prefix}{l}.{n}`")))?;
                Ok(v.as_tensor().flatten_all()?.to_vec1::<f32>()?)
            };
            weights.push((get("weight")?, get("bias")?));
        }
        drop(data);
        Self::new(sizes, batch, weights, adam, threads)
    }

    /// Writes the current parameters into `varmap` (for checkpoints and inference).
    pub fn to_varmap(&self, varmap: &VarMap, prefix: &str) -> Result<(), JobError> {
        let data =
            varmap.data().lock().map_err(|_| JobError::Config("varmap lock poisoned".into()))?;
        for (l, layer) in self.layers.iter().enumerate() {
            if let Some(v) = data.get(&format!("{prefix}{l}.weight")) {
                v.set(&Tensor::from_slice(&layer.w, (layer.output, layer.input), &Device::Cpu)?)?;
            }
            if let Some(v) = data.get(&format!("{prefix}{l}.bias")) {
                v.set(&Tensor::from_slice(&layer.b, layer.output, &Device::Cpu)?)?;
            }
        }
        Ok(())
    }

    /// Parameters as (weight, bias) per layer.
    pub fn parameters(&self) -> Vec<(&[f32], &[f32])> {
        self.layers.iter().map(|l| (l.w.as_slice(), l.b.as_slice())).collect()
    }

    /// Forward pass on `x` ([batch, input] row-major); returns the output buffer.
    pub fn forward(&mut self, x: &[f32]) -> &[f32] {
        let (kernel, threads, batch) = (self.kernel, self.threads, self.batch);
        let (mut views, weights) = self.shard_views(&[0, batch], threads);
        views[0].forward(x, &weights, kernel);
        self.outputs()
    }

    /// Forward pass on `x` with any number of rows (`[rows, input]`): `rows` becomes the
    /// batch of the calls after it (the buffers grow where they must). Returns the output
    /// rows. With [`Self::backward_from`] and [`Self::adamw_step`] this trains on any loss of
    /// the outputs (the CQL critic's TD and conservative terms, `crate::cql_fast`).
    pub fn forward_rows(&mut self, x: &[f32]) -> Result<&[f32], JobError> {
        let input = self.layers[0].input;
        if x.is_empty() || !x.len().is_multiple_of(input) {
            return Err(JobError::Config(format!(
                "fast MLP: {} input values are not whole rows of {input}",
                x.len()
            )));
        }
        self.set_rows(x.len() / input);
        let (kernel, threads, batch) = (self.kernel, self.threads, self.batch);
        let (mut views, weights) = self.shard_views(&[0, batch], threads);
        views[0].forward(x, &weights, kernel);
        Ok(self.outputs())
    }

    /// After [`Self::forward_rows`]: the backward from `d_out`, the loss's gradient at the
    /// outputs (`[rows, outputs]`). With `param_grads` it writes the layers' weight and bias
    /// gradients (for [`Self::adamw_step`]); with `input_grad` it also writes the gradient at
    /// the input (`[rows, input]`), as an actor's loss through a critic needs.
    pub fn backward_from(
        &mut self,
        d_out: &[f32],
        param_grads: bool,
        input_grad: Option<&mut [f32]>,
    ) -> Result<(), JobError> {
        let (kernel, threads, batch) = (self.kernel, self.threads, self.batch);
        let (input, outputs) = (self.layers[0].input, self.layers.last().map_or(1, |l| l.output));
        if d_out.len() != batch * outputs
            || input_grad.as_ref().is_some_and(|g| g.len() != batch * input)
        {
            return Err(JobError::Config(format!(
                "fast MLP backward: {} output gradients for {batch} rows of {outputs}",
                d_out.len()
            )));
        }
        let (mut views, weights) = self.shard_views(&[0, batch], threads);
        let whole = &mut views[0];
        whole.deltas[weights.len() - 1].copy_from_slice(d_out);
        whole.backward_deltas(&weights, kernel, param_grads, input_grad);
        Ok(())
    }

    /// AdamW on the gradients [`Self::backward_from`] wrote, at learning rate `lr`, after
    /// scaling them so their global L2 norm is at most `grad_clip` (0: no clipping). This is
    /// `crate::optim::AdamWState::update`'s arithmetic (the norm as a sum over the variables
    /// in name order of each one's f32 sum of squares); returns the norm before clipping.
    pub fn adamw_step(&mut self, lr: f64, grad_clip: f64) -> f64 {
        let sum_sq = |g: &[f32]| f64::from(g.iter().map(|x| x * x).sum::<f32>());
        // `l0.bias` sorts before `l0.weight`; added one variable at a time, as there.
        let sq = self.layers.iter().fold(0.0, |acc, l| acc + sum_sq(&l.gb) + sum_sq(&l.gw));
        let norm = sq.sqrt();
        let scale =
            if grad_clip > 0.0 && norm > grad_clip { grad_clip / (norm + 1e-6) } else { 1.0 };
        let mut k = self.next_adam_step();
        k.lr = lr as f32;
        k.decay = (1.0 - lr * self.adam.weight_decay) as f32;
        k.grad_scale = scale as f32;
        for layer in &mut self.layers {
            layer.adamw(k);
        }
        norm
    }

    /// `self = (1 - tau) self + tau source`, parameter by parameter (a target network's EMA;
    /// `candle`'s `(a * (1 - tau)) + (b * tau)` in f32).
    pub fn ema_toward(&mut self, source: &FastMlp, tau: f64) -> Result<(), JobError> {
        if self.layers.len() != source.layers.len() {
            return Err(JobError::Config("fast MLP EMA: the networks differ in depth".into()));
        }
        let (keep, take) = ((1.0 - tau) as f32, tau as f32);
        for (dst, src) in self.layers.iter_mut().zip(&source.layers) {
            if (dst.input, dst.output) != (src.input, src.output) {
                return Err(JobError::Config("fast MLP EMA: the layers differ in shape".into()));
            }
            for (t, s) in dst.w.iter_mut().zip(&src.w).chain(dst.b.iter_mut().zip(&src.b)) {
                *t = *t * keep + *s * take;
            }
        }
        Ok(())
    }

    /// AdamW's moments per layer as (weight m, weight v, bias m, bias v), and the step count.
    pub fn adamw_moments(&self) -> (Vec<[&[f32]; 4]>, u64) {
        let m = self.layers.iter().map(|l| [&l.mw[..], &l.vw[..], &l.mb[..], &l.vb[..]]).collect();
        (m, self.step_t as u64)
    }

    /// Sets what [`Self::adamw_moments`] returns (a resumed run's optimiser state).
    pub fn set_adamw_moments(
        &mut self,
        moments: Vec<[Vec<f32>; 4]>,
        step: u64,
    ) -> Result<(), JobError> {
        if moments.len() != self.layers.len() {
            return Err(JobError::Config(format!(
                "fast MLP: moments for {} layers, the net has {}",
                moments.len(),
                self.layers.len()
            )));
        }
        for (l, (layer, [mw, vw, mb, vb])) in self.layers.iter_mut().zip(moments).enumerate() {
            if mw.len() != layer.w.len()
                || vw.len() != layer.w.len()
                || mb.len() != layer.b.len()
                || vb.len() != layer.b.len()
            {
                return Err(JobError::Config(format!("fast MLP: layer {l}'s moments misfit")));
            }
            (layer.mw, layer.vw, layer.mb, layer.vb) = (mw, vw, mb, vb);
        }
        self.step_t = i32::try_from(step)
            .map_err(|_| JobError::Config(format!("fast MLP: AdamW step {step} is too large")))?;
        Ok(())
    }

    /// Makes `rows` the batch. The activation and delta buffers only grow (the views of the
    /// step cover their first `rows` rows), so alternating row counts, as the CQL step's 32
    /// and 672, zero and reallocate nothing after the first step.
    fn set_rows(&mut self, rows: usize) {
        let widths: Vec<usize> = std::iter::once(self.layers[0].input)
            .chain(self.layers.iter().map(|l| l.output))
            .collect();
        let bufs =
            self.acts.iter_mut().zip(&widths).chain(self.deltas.iter_mut().zip(&widths[1..]));
        for (buf, w) in bufs {
            if buf.len() < rows * w {
                buf.resize(rows * w, 0.0);
            }
        }
        self.batch = rows;
    }

    /// The last forward pass's output rows.
    fn outputs(&self) -> &[f32] {
        let out = self.layers.last().map_or(1, |l| l.output);
        &self.acts[self.layers.len()][..self.batch * out]
    }

    /// One training step on MSE to `target` ([batch, output]): forward, backward, AdamW.
    /// Returns the loss before the update.
    ///
    /// On more than one thread it runs as [`ThreadSplit`] says, by default
    /// [`ThreadSplit::RowsThenUnits`]: the forward and the deltas on one shard of rows per
    /// thread, then the weight gradients and AdamW on one share of every layer's units per
    /// thread. A 256 x 256 x 256 product is too small to split well over threads
    /// (BENCHMARKS.md, "Critic train step against JAX"), and this way no thread sums another's
    /// gradients.
    pub fn train_step(&mut self, x: &[f32], target: &[f32]) -> f32 {
        match (self.shards, self.split) {
            (1, _) | (_, ThreadSplit::Products) => self.train_step_whole(x, target),
            (_, ThreadSplit::RowsSummed) => self.train_step_sharded(x, target),
            (_, ThreadSplit::RowsThenUnits) => self.train_step_rows_then_units(x, target),
        }
    }

    /// [`Self::train_step`] on one shard: products on `self.threads` threads, then AdamW.
    fn train_step_whole(&mut self, x: &[f32], target: &[f32]) -> f32 {
        let (kernel, threads, batch) = (self.kernel, self.threads, self.batch);
        let outputs = batch * self.layers.last().map_or(1, |l| l.output);
        let sse = {
            let (mut views, weights) = self.shard_views(&[0, batch], threads);
            let whole = &mut views[0];
            whole.forward(x, &weights, kernel);
            whole.backward(target, &weights, 2.0 / outputs as f32, kernel)
        };
        let k = self.next_adam_step();
        for layer in &mut self.layers {
            layer.adamw(k);
        }
        (sse / outputs as f64) as f32
    }

    /// [`Self::train_step`] as [`ThreadSplit::RowsThenUnits`] (see there).
    fn train_step_rows_then_units(&mut self, x: &[f32], target: &[f32]) -> f32 {
        use rayon::prelude::*;
        let (shards, batch, kernel) = (self.shards, self.batch, self.kernel);
        let k = self.next_adam_step();
        // Rows: each shard's forward, output gradient and deltas, no parameter gradient.
        let loss = self.rows_phase(x, target, false);

        // Units: each share's weight and bias gradients over the whole batch, then its AdamW.
        let Self { layers, acts, deltas, .. } = self;
        let mut by_thread: Vec<Vec<UnitShare<'_>>> = (0..shards).map(|_| Vec::new()).collect();
        for (share, thread) in unit_shares(layers, shards).into_iter().zip((0..shards).cycle()) {
            by_thread[thread].push(share);
        }
        let (acts, deltas) = (&*acts, &*deltas);
        by_thread.into_par_iter().for_each(|shares| {
            for share in shares {
                share.gradients_and_update(acts, deltas, batch, kernel, k);
            }
        });
        loss
    }

    /// The rows of a split step: one shard of rows a task (as even as the batch allows, in
    /// order), each with the forward, the MSE output gradient and the backward, into its own
    /// parameter gradients with `param_grads`. Returns the batch's mean loss.
    fn rows_phase(&mut self, x: &[f32], target: &[f32], param_grads: bool) -> f32 {
        use rayon::prelude::*;
        let (shards, batch, kernel) = (self.shards, self.batch, self.kernel);
        let bounds: Vec<usize> = (0..=shards).map(|s| s * batch / shards).collect();
        let outputs = batch * self.layers.last().map_or(1, |l| l.output);
        let (views, weights) = self.shard_views(&bounds, 1);
        let losses: Vec<f64> = views
            .into_par_iter()
            .map(|mut v| {
                v.forward(x, &weights, kernel);
                let sse = v.output_delta(target, &weights, 2.0 / outputs as f32);
                v.backward_deltas(&weights, kernel, param_grads, None);
                sse
            })
            .collect();
        (losses.iter().sum::<f64>() / outputs as f64) as f32
    }

    /// [`Self::train_step`] as [`ThreadSplit::RowsSummed`] (see there).
    fn train_step_sharded(&mut self, x: &[f32], target: &[f32]) -> f32 {
        let shards = self.shards;
        let k = self.next_adam_step();
        let loss = self.rows_phase(x, target, true);

        // Sum the shards' gradients into the layers' own and update, one parameter range of
        // every layer per thread.
        let others = &self.shard_grads;
        let mut chunks = Vec::new();
        for (l, layer) in self.layers.iter_mut().enumerate() {
            let Layer { w, b, gw, gb, mw, vw, mb, vb, .. } = layer;
            let per = w.len().div_ceil(shards);
            for (s, ((((w, gw), mw), vw), offset)) in w
                .chunks_mut(per)
                .zip(gw.chunks_mut(per))
                .zip(mw.chunks_mut(per))
                .zip(vw.chunks_mut(per))
                .zip((0..).step_by(per))
                .enumerate()
            {
                chunks.push((s, l, offset, w, gw, mw, vw));
            }
            // The biases are small: shard 0's task takes them whole.
            chunks.push((0, l, usize::MAX, b, gb, mb, vb));
        }
        {
            use rayon::prelude::*;
            let mut by_thread: Vec<Vec<_>> = (0..shards).map(|_| Vec::new()).collect();
            for c in chunks {
                by_thread[c.0].push(c);
            }
            by_thread.into_par_iter().for_each(|tasks| {
                for (_, l, offset, theta, g, m, v) in tasks {
                    for grads in others {
                        let other = if offset == usize::MAX {
                            &grads[l].1[..]
                        } else {
                            &grads[l].0[offset..offset + g.len()]
                        };
                        elementwise::add_into(g, other);
                    }
                    elementwise::adamw(theta, g, m, v, k);
                }
            });
        }
        loss
    }

    /// The step's buffers split at the row `bounds`, one view per shard, each with products
    /// on `threads` threads: shard 0 writes the layers' own gradients, shard s > 0
    /// `shard_grads[s - 1]`. With them every layer's weights, which all shards read.
    fn shard_views(
        &mut self,
        bounds: &[usize],
        threads: usize,
    ) -> (Vec<ShardView<'_>>, Vec<LayerWeights<'_>>) {
        let Self { layers, acts, deltas, shard_grads, .. } = self;
        let widths: Vec<usize> =
            std::iter::once(layers[0].input).chain(layers.iter().map(|l| l.output)).collect();
        let mut views: Vec<ShardView<'_>> = bounds
            .windows(2)
            .map(|r| ShardView {
                rows: r[0]..r[1],
                threads,
                acts: Vec::new(),
                deltas: Vec::new(),
                grads: Vec::new(),
            })
            .collect();
        for (buf, &w) in acts.iter_mut().zip(&widths) {
            for (view, part) in views.iter_mut().zip(split_rows(buf, w, bounds)) {
                view.acts.push(part);
            }
        }
        for (buf, &w) in deltas.iter_mut().zip(&widths[1..]) {
            for (view, part) in views.iter_mut().zip(split_rows(buf, w, bounds)) {
                view.deltas.push(part);
            }
        }
        let mut weights = Vec::new();
        for layer in layers.iter_mut() {
            let Layer { w, b, gw, gb, input, output, .. } = layer;
            weights.push((&w[..], &b[..], *input, *output));
            views[0].grads.push((&mut gw[..], &mut gb[..]));
        }
        for (view, grads) in views[1..].iter_mut().zip(shard_grads.iter_mut()) {
            view.grads = grads.iter_mut().map(|(gw, gb)| (&mut gw[..], &mut gb[..])).collect();
        }
        (views, weights)
    }

    /// Advances the step count and returns that step's AdamW constants.
    fn next_adam_step(&mut self) -> elementwise::AdamStep {
        self.step_t += 1;
        let c = self.adam;
        let (b1, b2) = (c.beta1 as f32, c.beta2 as f32);
        // candle computes 1 - beta in f64 and multiplies by it as an f32 constant.
        let (one_b1, one_b2) = ((1.0 - c.beta1) as f32, (1.0 - c.beta2) as f32);
        let scale_m = (1.0 / (1.0 - c.beta1.powi(self.step_t))) as f32;
        let scale_v = (1.0 / (1.0 - c.beta2.powi(self.step_t))) as f32;
        let decay = (1.0 - c.lr * c.weight_decay) as f32;
        elementwise::AdamStep {
            b1,
            b2,
            one_b1,
            one_b2,
            scale_m,
            scale_v,
            decay,
            lr: c.lr as f32,
            eps: c.eps as f32,
            grad_scale: 1.0,
        }
    }
}

/// How [`FastMlp::train_step`] uses more than one thread. Every product runs on one thread
/// except with [`ThreadSplit::Products`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum ThreadSplit {
    /// Two phases. First one shard of the batch's rows per thread: the forward, the output
    /// gradient and the deltas down the layers (rows do not mix until the weight gradients).
    /// Then one share of every layer's output units per thread: those units' weight and bias
    /// gradients over the whole batch, and AdamW on those parameters. Every gradient is one
    /// product over the whole batch in the one-thread step's order, and no thread sums
    /// another's gradients. So the step is that step bit for bit wherever the kernel treats
    /// a share's product as it treats the whole one's: candle's kernel on any number of
    /// threads, and BLIS on two (on Zen 3, BLIS's products of a 96- or 64-unit share round
    /// differently, so three threads agree only to a BLAS's bounds).
    #[default]
    RowsThenUnits,
    /// One shard of the batch's rows per thread for the whole forward and backward, each
    /// shard's gradients into buffers of its own, summed before AdamW (the same sum over the
    /// batch in another order). The default before `RowsThenUnits`: the sum reads the other
    /// shards' gradients from the other cores' caches.
    RowsSummed,
    /// The whole batch on one task, each product split over the threads by the kernel: with
    /// the `gemm`-crate kernel, bit for bit candle's own order.
    Products,
}

/// Shards of rows for `threads` threads: one a thread, none smaller than [`MIN_SHARD_ROWS`]
/// rows (one with [`ThreadSplit::Products`]).
fn row_shards(threads: usize, batch: usize, split: ThreadSplit) -> usize {
    match split {
        ThreadSplit::RowsThenUnits | ThreadSplit::RowsSummed => {
            threads.max(1).min((batch / MIN_SHARD_ROWS).max(1))
        }
        ThreadSplit::Products => 1,
    }
}

/// Gradient buffers of row shards 1.. (only [`ThreadSplit::RowsSummed`] has them).
fn shard_gradients(
    layers: &[Layer],
    shards: usize,
    split: ThreadSplit,
) -> Vec<Vec<(Vec<f32>, Vec<f32>)>> {
    if split != ThreadSplit::RowsSummed {
        return Vec::new();
    }
    (1..shards)
        .map(|_| {
            layers.iter().map(|l| (vec![0.0; l.input * l.output], vec![0.0; l.output])).collect()
        })
        .collect()
}

/// Output units of a layer that one task of [`ThreadSplit::RowsThenUnits`] takes, with their
/// rows of the layer's parameters, gradients and moments.
struct UnitShare<'a> {
    layer: usize,
    /// The first unit; the share covers `bias.len()` units from it.
    first: usize,
    input: usize,
    output: usize,
    w: &'a mut [f32],
    gw: &'a mut [f32],
    mw: &'a mut [f32],
    vw: &'a mut [f32],
    b: &'a mut [f32],
    gb: &'a mut [f32],
    mb: &'a mut [f32],
    vb: &'a mut [f32],
}

/// Every layer's units in `shares` shares of whole 16-unit blocks (a layer narrower than
/// that is one share), in layer order; the step deals them to its tasks in turn.
fn unit_shares(layers: &mut [Layer], shares: usize) -> Vec<UnitShare<'_>> {
    let mut out = Vec::new();
    for (l, layer) in layers.iter_mut().enumerate() {
        let Layer { input, output, w, b, gw, gb, mw, vw, mb, vb } = layer;
        let (input, output) = (*input, *output);
        let per = output.div_ceil(shares).next_multiple_of(16).min(output);
        let n = per * input;
        let weights =
            w.chunks_mut(n).zip(gw.chunks_mut(n)).zip(mw.chunks_mut(n)).zip(vw.chunks_mut(n));
        let biases = b
            .chunks_mut(per)
            .zip(gb.chunks_mut(per))
            .zip(mb.chunks_mut(per))
            .zip(vb.chunks_mut(per));
        for (j, ((((w, gw), mw), vw), (((b, gb), mb), vb))) in weights.zip(biases).enumerate() {
            out.push(UnitShare {
                layer: l,
                first: j * per,
                input,
                output,
                w,
                gw,
                mw,
                vw,
                b,
                gb,
                mb,
                vb,
            });
        }
    }
    out
}

impl UnitShare<'_> {
    /// This share's weight gradient `delta[:, units]^T act` and bias gradient (column sums
    /// of `delta[:, units]`) over the whole batch, each the same sum in the same order as
    /// the one-thread step's product, then AdamW on its parameters.
    fn gradients_and_update(
        self,
        acts: &[Vec<f32>],
        deltas: &[Vec<f32>],
        batch: usize,
        kernel: MatmulKernel,
        k: elementwise::AdamStep,
    ) {
        let Self { layer, first, input, output, w, gw, mw, vw, b, gb, mb, vb } = self;
        let delta = &deltas[layer][..batch * output];
        let act = &acts[layer][..batch * input];
        weight_gradient(kernel, (first, b.len()), input, output, batch, gw, delta, act, 1);
        elementwise::column_sums(gb, delta, output, first);
        elementwise::adamw(w, gw, mw, vw, k);
        elementwise::adamw(b, gb, mb, vb, k);
    }
}

/// Shards of the batch smaller than this run on fewer threads (a product of fewer rows is
/// too small to pay for a thread).
const MIN_SHARD_ROWS: usize = 32;

/// A layer's (weight, bias, inputs, outputs).
type LayerWeights<'a> = (&'a [f32], &'a [f32], usize, usize);

/// One shard's rows of the step's buffers, and the threads its products run on.
struct ShardView<'a> {
    /// The batch rows this shard covers.
    rows: std::ops::Range<usize>,
    threads: usize,
    /// acts[0] = input rows; acts[l + 1] = layer l's output rows.
    acts: Vec<&'a mut [f32]>,
    deltas: Vec<&'a mut [f32]>,
    /// (weight, bias) gradient of each layer from this shard's rows.
    grads: Vec<(&'a mut [f32], &'a mut [f32])>,
}

impl ShardView<'_> {
    /// This shard's rows of the forward pass of the whole batch `x`.
    fn forward(&mut self, x: &[f32], weights: &[LayerWeights<'_>], kernel: MatmulKernel) {
        let (n_layers, rows, threads) = (weights.len(), self.rows.len(), self.threads);
        let width = weights[0].2;
        self.acts[0].copy_from_slice(&x[self.rows.start * width..self.rows.end * width]);
        for (l, &(w, b, input, output)) in weights.iter().enumerate() {
            let (lower, upper) = self.acts.split_at_mut(l + 1);
            let (inp, out) = (&*lower[l], &mut *upper[0]);
            for row in out.chunks_exact_mut(output) {
                row.copy_from_slice(b);
            }
            layer_product(kernel, rows, input, output, out, inp, w, threads);
            if l + 1 < n_layers {
                elementwise::relu(out);
            }
        }
    }

    /// After [`Self::forward`]: the MSE gradient at the output for this shard's rows of the
    /// whole batch's `target`, then the backward into the shard's gradients. `scale` is
    /// 2 / (whole batch x outputs), d(mean (q - y)^2)/dq = 2 (q - y) / N. Returns the shard's
    /// sum of squared errors.
    fn backward(
        &mut self,
        target: &[f32],
        weights: &[LayerWeights<'_>],
        scale: f32,
        kernel: MatmulKernel,
    ) -> f64 {
        let loss = self.output_delta(target, weights, scale);
        self.backward_deltas(weights, kernel, true, None);
        loss
    }

    /// After [`Self::forward`]: the MSE gradient at the output for this shard's rows (see
    /// [`Self::backward`]) into the last layer's deltas; returns the shard's sum of squared
    /// errors.
    fn output_delta(&mut self, target: &[f32], weights: &[LayerWeights<'_>], scale: f32) -> f64 {
        let n_layers = weights.len();
        let width = weights[n_layers - 1].3;
        let target = &target[self.rows.start * width..self.rows.end * width];
        let mut loss = 0.0f64;
        for ((d, q), y) in
            self.deltas[n_layers - 1].iter_mut().zip(&*self.acts[n_layers]).zip(target)
        {
            let e = q - y;
            loss += (e * e) as f64;
            *d = e * scale;
        }
        loss
    }

    /// The backward from the output gradient already in the last layer's deltas: with
    /// `param_grads` into the shard's weight and bias gradients, with `input_grad` also to
    /// the input rows (`[rows, input]`, overwritten).
    fn backward_deltas(
        &mut self,
        weights: &[LayerWeights<'_>],
        kernel: MatmulKernel,
        param_grads: bool,
        input_grad: Option<&mut [f32]>,
    ) {
        let (n_layers, rows, threads) = (weights.len(), self.rows.len(), self.threads);
        for l in (0..n_layers).rev() {
            let (w, _, input, output) = weights[l];
            if param_grads {
                let (gw, gb) = &mut self.grads[l];
                let (delta, act) = (&*self.deltas[l], &*self.acts[l]);
                weight_gradient(kernel, (0, output), input, output, rows, gw, delta, act, threads);
                elementwise::column_sums(gb, delta, output, 0);
            }
            if l > 0 {
                // delta_prev[B, i] = delta[B, o] * W[o, i], masked by the ReLU of layer l-1.
                let (lower, upper) = self.deltas.split_at_mut(l);
                let prev = &mut *lower[l - 1];
                input_product(kernel, rows, input, output, prev, &*upper[0], w, threads);
                elementwise::relu_mask(prev, self.acts[l]);
            }
        }
        if let Some(dx) = input_grad {
            // dx[B, i] = delta_0[B, o] * W_0[o, i]: the input has no ReLU.
            let (w, _, input, output) = weights[0];
            input_product(kernel, rows, input, output, dx, &*self.deltas[0], w, threads);
        }
    }
}

/// `out[rows, o] += inp[rows, i] W^T` for a layer's weights `W` ([o, i] row-major, read
/// through transposed strides). A one-unit layer (the critic's last) is a dot product per
/// row instead: BLIS runs an `n = 1` product at 3-14 GFLOP/s (`profile_matmuls`).
#[allow(clippy::too_many_arguments)]
fn layer_product(
    kernel: MatmulKernel,
    rows: usize,
    input: usize,
    output: usize,
    out: &mut [f32],
    inp: &[f32],
    w: &[f32],
    threads: usize,
) {
    if output == 1 {
        elementwise::row_dots(&mut out[..rows], &inp[..rows * input], w);
    } else {
        matmul(kernel, rows, output, input, out, true, inp, (input, 1), w, (1, input), threads);
    }
}

/// `gW[units, i] = delta[rows, units]^T act[rows, i]` for the units `first..first + n` of a
/// layer of `output` units (`units = (first, n)`), written to `gw` ([n, input]).
#[allow(clippy::too_many_arguments)]
fn weight_gradient(
    kernel: MatmulKernel,
    (first, n): (usize, usize),
    input: usize,
    output: usize,
    rows: usize,
    gw: &mut [f32],
    delta: &[f32],
    act: &[f32],
    threads: usize,
) {
    if output == 1 {
        elementwise::weighted_row_sum(&mut gw[..input], &act[..rows * input], &delta[..rows]);
    } else {
        let a = &delta[first..];
        matmul(kernel, n, input, rows, gw, false, a, (1, output), act, (input, 1), threads);
    }
}

/// `dx[rows, i] = delta[rows, o] W[o, i]`, the gradient at a layer's input.
#[allow(clippy::too_many_arguments)]
fn input_product(
    kernel: MatmulKernel,
    rows: usize,
    input: usize,
    output: usize,
    dx: &mut [f32],
    delta: &[f32],
    w: &[f32],
    threads: usize,
) {
    if output == 1 {
        elementwise::scaled_rows(&mut dx[..rows * input], &delta[..rows], w);
    } else {
        matmul(kernel, rows, input, output, dx, false, delta, (output, 1), w, (input, 1), threads);
    }
}

/// Splits `buf` ([batch, width] row-major) at the row `bounds`, one part per shard.
fn split_rows<'a>(buf: &'a mut [f32], width: usize, bounds: &[usize]) -> Vec<&'a mut [f32]> {
    let mut parts = Vec::with_capacity(bounds.len() - 1);
    let mut rest = buf;
    for pair in bounds.windows(2) {
        let (part, tail) = rest.split_at_mut((pair[1] - pair[0]) * width);
        parts.push(part);
        rest = tail;
    }
    parts
}

impl Layer {
    /// Fused AdamW, the same arithmetic as `candle_nn::AdamW::step`.
    fn adamw(&mut self, k: elementwise::AdamStep) {
        elementwise::adamw(&mut self.w, &self.gw, &mut self.mw, &mut self.vw, k);
        elementwise::adamw(&mut self.b, &self.gb, &mut self.mb, &mut self.vb, k);
    }
}

/// The same MLP and step in plain candle, the reference the fast path must match.
pub struct CandleMlp {
    pub varmap: VarMap,
    layers: Vec<candle_nn::Linear>,
    opt: candle_nn::AdamW,
}

impl std::fmt::Debug for CandleMlp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CandleMlp").field("layers", &self.layers.len()).finish()
    }
}

impl CandleMlp {
    /// Builds the MLP with the given initial parameters under names `{prefix}{l}.weight/bias`.
    pub fn new(
        sizes: &[usize],
        weights: &[(Vec<f32>, Vec<f32>)],
        adam: AdamWConfig,
        prefix: &str,
    ) -> Result<Self, JobError> {
        use candle_nn::Optimizer;
        let varmap = VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let mut layers = Vec::new();
        for l in 0..sizes.len() - 1 {
            layers.push(candle_nn::linear(sizes[l], sizes[l + 1], vb.pp(format!("{prefix}{l}")))?);
        }
        {
            let data = varmap
                .data()
                .lock()
                .map_err(|_| JobError::Config("varmap lock poisoned".into()))?;
            for (l, (w, b)) in weights.iter().enumerate() {
                data[&format!("{prefix}{l}.weight")].set(&Tensor::from_slice(
                    w,
                    (sizes[l + 1], sizes[l]),
                    &Device::Cpu,
                )?)?;
                data[&format!("{prefix}{l}.bias")].set(&Tensor::from_slice(
                    b,
                    sizes[l + 1],
                    &Device::Cpu,
                )?)?;
            }
        }
        // A stable order of variables: AdamW's result does not depend on it, but sorted names
        // keep any debugging output reproducible.
        let mut vars: Vec<(String, candle_core::Var)> = varmap
            .data()
            .lock()
            .map_err(|_| JobError::Config("varmap lock poisoned".into()))?
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let opt = candle_nn::AdamW::new(vars.into_iter().map(|(_, v)| v).collect(), adam.into())?;
        Ok(Self { varmap, layers, opt })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor, JobError> {
        use candle_core::Module;
        let mut h = x.clone();
        for (l, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if l + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    /// One step on MSE to `target`; returns the loss before the update.
    pub fn train_step(&mut self, x: &Tensor, target: &Tensor) -> Result<f32, JobError> {
        use candle_nn::Optimizer;
        let q = self.forward(x)?;
        let loss = candle_nn::loss::mse(&q, target)?;
        self.opt.backward_step(&loss)?;
        Ok(loss.to_scalar::<f32>()?)
    }
}

/// Seeded initial parameters, uniform in +-1/sqrt(fan_in) (candle's default Linear range).
pub fn seeded_parameters(sizes: &[usize], seed: u64) -> Vec<(Vec<f32>, Vec<f32>)> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..sizes.len() - 1)
        .map(|l| {
            let bound = 1.0 / (sizes[l] as f32).sqrt();
            let w = (0..sizes[l] * sizes[l + 1]).map(|_| rng.random_range(-bound..bound)).collect();
            let b = (0..sizes[l + 1]).map(|_| rng.random_range(-bound..bound)).collect();
            (w, b)
        })
        .collect()
}

/// The critic of DESIGN.md's CQL: [state features; action] = 280 inputs, three hidden layers
/// of 256, one Q value.
pub const CRITIC_SIZES: [usize; 5] = [280, 256, 256, 256, 1];

/// Nominal FLOPs of one train step of an MLP at batch `b`: forward 2*b*in*out per layer and
/// backward twice that (the convention behind the 312 MFLOP for the critic).
pub fn train_step_flops(sizes: &[usize], b: usize) -> f64 {
    sizes.windows(2).map(|w| 6.0 * (b * w[0] * w[1]) as f64).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(sizes: &[usize], b: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let x = (0..b * sizes[0]).map(|_| rng.random_range(-1.0..1.0f32)).collect();
        let y = (0..b * sizes[sizes.len() - 1]).map(|_| rng.random_range(-1.0..1.0f32)).collect();
        (x, y)
    }

    /// Runs 10 steps on both paths from the same seed; returns (max relative loss difference,
    /// max parameter difference).
    fn compare(kernel: MatmulKernel, threads: usize, split: ThreadSplit) -> (f32, f32) {
        let sizes = CRITIC_SIZES;
        let b = 256;
        let init = seeded_parameters(&sizes, 42);
        let mut fast = FastMlp::new(&sizes, b, init.clone(), AdamWConfig::default(), threads)
            .unwrap()
            .with_kernel(kernel)
            .with_split(split);
        let mut plain = CandleMlp::new(&sizes, &init, AdamWConfig::default(), "l").unwrap();
        let mut worst = (0.0f32, 0.0f32);
        for step in 0..10 {
            let (x, y) = batch(&sizes, b, 100 + step);
            let xt = Tensor::from_slice(&x, (b, sizes[0]), &Device::Cpu).unwrap();
            let yt = Tensor::from_slice(&y, (b, 1), &Device::Cpu).unwrap();
            let lp = plain.train_step(&xt, &yt).unwrap();
            let lf = fast.train_step(&x, &y);
            worst.0 = worst.0.max((lp - lf).abs() / lp.abs().max(1.0));
        }
        let data = plain.varmap.data().lock().unwrap();
        for (l, (w, bias)) in fast.parameters().iter().enumerate() {
            let pw = data[&format!("l{l}.weight")]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let pb = data[&format!("l{l}.bias")].as_tensor().to_vec1::<f32>().unwrap();
            let dw = pw.iter().zip(w.iter()).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            let db = pb.iter().zip(bias.iter()).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            worst.1 = worst.1.max(dw).max(db);
        }
        worst
    }

    /// With candle's own kernel the fused path computes the same step: loss and every
    /// parameter within 1e-5 after 10 AdamW steps, on one thread and on two (products split).
    #[test]
    fn fast_path_matches_plain_candle_over_ten_steps() {
        for threads in [1, 2] {
            let (dl, dp) = compare(MatmulKernel::GemmCrate, threads, ThreadSplit::Products);
            assert!(dl <= 1e-5 && dp <= 1e-5, "threads {threads}: loss {dl}, params {dp}");
        }
    }

    /// Rows then units gives the one-thread step bit for bit: every loss, parameter and
    /// moment over 10 steps from one seed, on 2 and 3 threads (3 shards on the test's pool)
    /// on candle's kernel, and on 2 on the default one. The default kernel on 3 threads
    /// (shares of 96 and 64 units) stays within a BLAS's bounds of the one-thread step, not
    /// bit for bit: BLIS on Zen 3 rounds those shares' products differently.
    #[test]
    fn rows_then_units_is_the_one_thread_step() {
        let sizes = CRITIC_SIZES;
        let b = 256;
        let init = seeded_parameters(&sizes, 42);
        let run = |kernel: MatmulKernel, threads: usize, split: ThreadSplit| {
            let mut m = FastMlp::new(&sizes, b, init.clone(), AdamWConfig::default(), threads)
                .unwrap()
                .with_kernel(kernel)
                .with_split(split);
            let losses: Vec<f32> = (0..10)
                .map(|step| {
                    let (x, y) = batch(&sizes, b, 100 + step);
                    m.train_step(&x, &y)
                })
                .collect();
            let state: Vec<Vec<f32>> = m
                .layers
                .iter()
                .flat_map(|l| [&l.w, &l.b, &l.mw, &l.vw, &l.mb, &l.vb].map(|v| v.clone()))
                .collect();
            (losses, state)
        };
        for kernel in [MatmulKernel::GemmCrate, MatmulKernel::default()] {
            let (one_loss, one) = run(kernel, 1, ThreadSplit::RowsThenUnits);
            for threads in [2, 3] {
                let (loss, state) = run(kernel, threads, ThreadSplit::RowsThenUnits);
                if threads == 3 && kernel != MatmulKernel::GemmCrate {
                    let dl = loss.iter().zip(&one_loss).map(|(a, b)| (a - b).abs() / b.abs());
                    let dl = dl.fold(0.0f32, f32::max);
                    // Parameters only (the first two of each layer's six vectors), as the
                    // BLAS tests below bound them.
                    let dp = state
                        .iter()
                        .zip(&one)
                        .enumerate()
                        .filter(|(i, _)| i % 6 < 2)
                        .flat_map(|(_, (a, b))| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
                        .fold(0.0f32, f32::max);
                    assert!(
                        dl <= 1e-5 && dp <= 5e-4,
                        "{kernel:?}, 3 threads: loss {dl}, params {dp}"
                    );
                    continue;
                }
                assert_eq!(loss, one_loss, "{kernel:?}, {threads} threads: losses");
                assert!(state == one, "{kernel:?}, {threads} threads: parameters or moments");
            }
        }
    }

    /// The rows-summed split sums each weight gradient as two halves: after one step from
    /// the same parameters every gradient is within 1e-6 of the whole batch's (relative to
    /// the largest), and over 10 AdamW steps the loss agrees with plain candle to 1e-5 and
    /// the parameters to half a learning rate, as for a BLAS's own order (below).
    #[test]
    fn rows_summed_sums_the_same_gradients() {
        let sizes = CRITIC_SIZES;
        let b = 256;
        let init = seeded_parameters(&sizes, 42);
        let (x, y) = batch(&sizes, b, 100);
        let step = |threads: usize, split: ThreadSplit| {
            let mut m = FastMlp::new(&sizes, b, init.clone(), AdamWConfig::default(), threads)
                .unwrap()
                .with_kernel(MatmulKernel::GemmCrate)
                .with_split(split);
            let loss = m.train_step(&x, &y);
            (loss, m.layers.iter().map(|l| (l.gw.clone(), l.gb.clone())).collect::<Vec<_>>())
        };
        let (whole_loss, whole) = step(1, ThreadSplit::Products);
        for threads in [2, 3] {
            let (loss, split) = step(threads, ThreadSplit::RowsSummed);
            assert!((loss - whole_loss).abs() <= 1e-6 * whole_loss.abs(), "{loss} vs {whole_loss}");
            for (l, ((gw, gb), (ww, wb))) in split.iter().zip(&whole).enumerate() {
                for (got, want) in [(gw, ww), (gb, wb)] {
                    let top = want.iter().fold(0.0f32, |a, v| a.max(v.abs()));
                    let worst =
                        got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
                    assert!(worst <= 1e-6 * top, "threads {threads} layer {l}: {worst} of {top}");
                }
            }
        }
        let (dl, dp) = compare(MatmulKernel::GemmCrate, 2, ThreadSplit::RowsSummed);
        assert!(dl <= 1e-5 && dp <= 5e-4, "loss {dl}, params {dp}");
    }

    /// BLIS and OpenBLAS sum in their own order, and AdamW divides by sqrt(v), so a parameter
    /// whose gradient is near zero can move by a fraction of the learning rate differently.
    /// Losses still agree to 1e-5 and parameters to half a learning rate (5e-4). A build on
    /// the `gemm` crate alone links no library, and has nothing to compare here.
    #[test]
    fn blas_kernels_agree_with_plain_candle() {
        for &kernel in MatmulKernel::LIBRARIES {
            for threads in [1, 2] {
                let (dl, dp) = compare(kernel, threads, ThreadSplit::default());
                assert!(
                    dl <= 1e-5 && dp <= 5e-4,
                    "{kernel:?}, threads {threads}: loss {dl}, params {dp}"
                );
            }
        }
    }

    #[test]
    fn round_trips_through_a_varmap() {
        let sizes = [4, 3, 1];
        let init = seeded_parameters(&sizes, 1);
        let plain = CandleMlp::new(&sizes, &init, AdamWConfig::default(), "l").unwrap();
        let fast =
            FastMlp::from_varmap(&plain.varmap, "l", &sizes, 2, AdamWConfig::default(), 1).unwrap();
        assert_eq!(fast.parameters()[0].0, init[0].0.as_slice());
        let mut fast2 = fast.clone();
        fast2.train_step(&[0.1; 8], &[1.0, -1.0]);
        fast2.to_varmap(&plain.varmap, "l").unwrap();
        let w = plain.varmap.data().lock().unwrap()["l0.weight"]
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(w.as_slice(), fast2.parameters()[0].0);
        assert!((train_step_flops(&CRITIC_SIZES, 256) / 1e6 - 311.8).abs() < 0.1);
    }
}

#[cfg(test)]
mod profile {
    use super::*;

    /// `cargo test --profile tuned -p alldaynav-jobs profile_matmuls -- --ignored --nocapture`
    #[test]
    #[ignore = "a profiling aid that prints timings; run it with --ignored --nocapture"]
    #[allow(clippy::print_stdout)]
    fn profile_matmuls() {
        // FAST_MLP_THREADS=2 for two threads.
        let threads: usize =
            std::env::var("FAST_MLP_THREADS").ok().and_then(|t| t.parse().ok()).unwrap_or(1);
        println!("kernel {:?}, {threads} thread(s)", MatmulKernel::default());
        let time = |name: &str,
                    m: usize,
                    n: usize,
                    k: usize,
                    a_s: (usize, usize),
                    b_s: (usize, usize)| {
            let a = vec![0.5f32; m * k + 8];
            let b = vec![0.25f32; k * n + 8];
            let mut d = vec![0.0f32; m * n];
            for _ in 0..20 {
                matmul(MatmulKernel::default(), m, n, k, &mut d, false, &a, a_s, &b, b_s, threads);
            }
            let t = std::time::Instant::now();
            let reps = 200;
            for _ in 0..reps {
                matmul(MatmulKernel::default(), m, n, k, &mut d, false, &a, a_s, &b, b_s, threads);
            }
            let dt = t.elapsed().as_secs_f64() / reps as f64;
            println!(
                "{name:<28} {m}x{n}x{k}: {:.3} ms, {:.1} GFLOP/s",
                dt * 1e3,
                2.0 * (m * n * k) as f64 / dt / 1e9
            );
        };
        time("fwd x*W^T (W row-major)", 256, 256, 256, (256, 1), (1, 256));
        time("fwd x*W (W col-major)", 256, 256, 256, (256, 1), (256, 1));
        time("gW = d^T * a", 256, 256, 256, (1, 256), (256, 1));
        time("dprev = d * W", 256, 256, 256, (256, 1), (256, 1));
        time("fwd l0 280", 256, 256, 280, (280, 1), (1, 280));
        time("gW l0", 256, 280, 256, (1, 256), (280, 1));
        time("fwd l3 (256 -> 1)", 256, 1, 256, (256, 1), (1, 256));
        time("gW l3", 1, 256, 256, (1, 1), (256, 1));
        time("dprev l3", 256, 256, 1, (1, 1), (256, 1));
        // The whole step, for the share the products leave to the element-wise passes.
        let sizes = CRITIC_SIZES;
        let mut fast = FastMlp::new(
            &sizes,
            256,
            seeded_parameters(&sizes, 0),
            AdamWConfig::default(),
            threads,
        )
        .unwrap();
        // The bench's data (`bench train-step --net critic`): uniform in [-1, 1).
        let (x, y) = {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
            let x: Vec<f32> = (0..256 * sizes[0]).map(|_| rng.random_range(-1.0..1.0f32)).collect();
            (x, (0..256).map(|_| rng.random_range(-1.0..1.0f32)).collect::<Vec<f32>>())
        };
        for _ in 0..20 {
            fast.train_step(&x, &y);
        }
        let t = std::time::Instant::now();
        for _ in 0..200 {
            fast.train_step(&x, &y);
        }
        println!("whole train step: {:.3} ms", t.elapsed().as_secs_f64() / 200.0 * 1e3);
        let t = std::time::Instant::now();
        for _ in 0..200 {
            let k = fast.next_adam_step();
            for layer in &mut fast.layers {
                layer.adamw(k);
            }
        }
        println!("AdamW alone: {:.3} ms", t.elapsed().as_secs_f64() / 200.0 * 1e3);
    }
}
