//! The layers and ops the policies train through: normalisations, softmax and GELU with
//! backward passes, and dense and batched products and convolutions in a BLAS
//! ([`crate::blas`]).
//!
//! candle-nn 0.11's `LayerNorm` and `RmsNorm` take a fused kernel on contiguous input, and
//! `ops::softmax_last_dim` is one too; all three apply it with `apply_op*_no_bwd`, which records
//! no backward op. Gradients then stop there without an error: whatever lies before such a
//! layer never trains. The tiny policy was pretrained that way until 2026-12-15 (only its
//! action head learned; issue 7). These compose the same arithmetic from differentiable tensor
//! ops, with the same parameter names (`weight`, `bias`), so checkpoints load unchanged.
//!
//! On the CPU in f32 the large ones are fused candle custom ops (LayerNorm, softmax with the
//! attention's key bias, GELU, the products with their biases, convolutions as patch
//! matrices), each tested against candle's own or the composed op, forward and backward; on
//! other devices they fall back to candle's composed ops. A backward computes no gradient for
//! an operand that none reaches (frames, constants).

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, D, DType, Layout, Module, Result, Shape, Tensor,
};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;

/// LayerNorm over the last dimension: `(x - mean) / sqrt(var + eps) * weight + bias`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

/// A LayerNorm of width `size` under `vb` (`weight` starts at 1, `bias` at 0, as candle-nn's).
pub fn layer_norm(size: usize, eps: f64, vb: VarBuilder<'_>) -> Result<LayerNorm> {
    Ok(LayerNorm {
        weight: vb.get_with_hints(size, "weight", Init::Const(1.0))?,
        bias: vb.get_with_hints(size, "bias", Init::Const(0.0))?,
        eps,
    })
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if cpu_f32(&[x, &self.weight, &self.bias]) {
            let op = FusedLayerNorm { eps: self.eps as f32 };
            return x.contiguous()?.apply_op3(&self.weight, &self.bias, op);
        }
        let d = x.dim(D::Minus1)? as f64;
        let centred = x.broadcast_sub(&(x.sum_keepdim(D::Minus1)? / d)?)?;
        let var = (centred.sqr()?.sum_keepdim(D::Minus1)? / d)?;
        centred
            .broadcast_div(&(var + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

/// [`LayerNorm`] on the CPU in f32: one pass over each row forward, one for the input's
/// gradient and one for the weight's and the bias's, where the composed form takes about ten
/// tensor passes forward and twenty back (the policy has five of them on every sample).
#[derive(Debug, Clone, Copy)]
struct FusedLayerNorm {
    eps: f32,
}

impl FusedLayerNorm {
    /// The row's mean and 1 / sqrt(var + eps), as the composed form computes them.
    fn moments(&self, row: &[f32]) -> (f32, f32) {
        let d = row.len() as f32;
        let mean = row.iter().sum::<f32>() / d;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d;
        (mean, 1.0 / (var + self.eps).sqrt())
    }
}

impl CustomOp3 for FusedLayerNorm {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        w: &CpuStorage,
        w_layout: &Layout,
        b: &CpuStorage,
        b_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp3::name(self);
        let (x, d) = rows(f32_storage(x, op)?, x_layout, op)?;
        let (w, _) = rows(f32_storage(w, op)?, w_layout, op)?;
        let (b, _) = rows(f32_storage(b, op)?, b_layout, op)?;
        if w.len() != d || b.len() != d {
            candle_core::bail!("{op}: rows of {d} against {} weights, {} biases", w.len(), b.len())
        }
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(d).zip(x.par_chunks(d)).for_each(|(y, x)| {
            let (mean, rstd) = self.moments(x);
            for (((y, &x), &w), &b) in y.iter_mut().zip(x).zip(w).zip(b) {
                *y = (x - mean) * rstd * w + b;
            }
        });
        Ok((CpuStorage::F32(y), x_layout.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dx = grad_for(x, || x.apply_op3_no_bwd(w, &grad, &LayerNormInputGrad(*self)))?;
        let (dw, db) = if w.track_op() || b.track_op() {
            let both = x.apply_op2_no_bwd(&grad, &LayerNormParamGrad(*self))?;
            (Some(both.get(0)?), Some(both.get(1)?))
        } else {
            (None, None)
        };
        Ok((dx, dw, db))
    }
}

/// The input's gradient of [`FusedLayerNorm`]: with `xhat = (x - mean) rstd` and
/// `h = g * weight`, `dx = rstd (h - mean(h) - xhat mean(h xhat))`.
struct LayerNormInputGrad(FusedLayerNorm);

impl CustomOp3 for LayerNormInputGrad {
    fn name(&self) -> &'static str {
        "fused-layer-norm-input-grad"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        w: &CpuStorage,
        w_layout: &Layout,
        g: &CpuStorage,
        g_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp3::name(self);
        let (x, d) = rows(f32_storage(x, op)?, x_layout, op)?;
        let (w, _) = rows(f32_storage(w, op)?, w_layout, op)?;
        let (g, _) = rows(f32_storage(g, op)?, g_layout, op)?;
        if g.len() != x.len() || w.len() != d {
            candle_core::bail!(
                "{op}: {} inputs, {} gradients, {} weights",
                x.len(),
                g.len(),
                w.len()
            )
        }
        let n = d as f32;
        let mut dx = vec![0f32; x.len()];
        dx.par_chunks_mut(d).zip(x.par_chunks(d).zip(g.par_chunks(d))).for_each(|(dx, (x, g))| {
            let (mean, rstd) = self.0.moments(x);
            let (mut sum_h, mut sum_hx) = (0f32, 0f32);
            for ((&x, &g), &w) in x.iter().zip(g).zip(w) {
                let h = g * w;
                sum_h += h;
                sum_hx += h * (x - mean) * rstd;
            }
            let (mh, mhx) = (sum_h / n, sum_hx / n);
            for (((dx, &x), &g), &w) in dx.iter_mut().zip(x).zip(g).zip(w) {
                *dx = rstd * (g * w - mh - (x - mean) * rstd * mhx);
            }
        });
        Ok((CpuStorage::F32(dx), x_layout.shape().clone()))
    }
}

/// The weight's and the bias's gradients of [`FusedLayerNorm`], as rows of one [2, d]
/// tensor: `sum(g xhat)` and `sum(g)` over the rows.
struct LayerNormParamGrad(FusedLayerNorm);

impl CustomOp2 for LayerNormParamGrad {
    fn name(&self) -> &'static str {
        "fused-layer-norm-param-grad"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        g: &CpuStorage,
        g_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp2::name(self);
        let (x, d) = rows(f32_storage(x, op)?, x_layout, op)?;
        let (g, _) = rows(f32_storage(g, op)?, g_layout, op)?;
        if g.len() != x.len() {
            candle_core::bail!("{op}: {} inputs against {} gradients", x.len(), g.len())
        }
        // Per chunk of rows, then the chunks in order: the same sums on any thread count.
        let partial: Vec<Vec<f32>> = x
            .par_chunks(d * 256)
            .zip(g.par_chunks(d * 256))
            .map(|(x, g)| {
                let mut acc = vec![0f32; 2 * d];
                for (x, g) in x.chunks(d).zip(g.chunks(d)) {
                    let (mean, rstd) = self.0.moments(x);
                    for (i, (&x, &g)) in x.iter().zip(g).enumerate() {
                        acc[i] += g * (x - mean) * rstd;
                        acc[d + i] += g;
                    }
                }
                acc
            })
            .collect();
        let mut out = vec![0f32; 2 * d];
        for p in partial {
            for (o, v) in out.iter_mut().zip(p) {
                *o += v;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((2, d))))
    }
}

/// RMSNorm over the last dimension: `x / sqrt(mean(x^2) + eps) * weight` (Qwen2's).
#[derive(Debug, Clone)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

/// An RMSNorm of width `size` under `vb` (`weight` starts at 1).
pub fn rms_norm(size: usize, eps: f64, vb: VarBuilder<'_>) -> Result<RmsNorm> {
    Ok(RmsNorm { weight: vb.get_with_hints(size, "weight", Init::Const(1.0))?, eps })
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let d = x.dim(D::Minus1)? as f64;
        let ms = (x.sqr()?.sum_keepdim(D::Minus1)? / d)?;
        x.broadcast_div(&(ms + self.eps)?.sqrt()?)?.broadcast_mul(&self.weight)
    }
}

/// Softmax over the last dimension (the max subtracted first), differentiable. On the CPU in
/// f32 it is one fused pass forward and one backward (`dx = y (g - sum(g y))`), where the
/// composed form takes five tensor passes forward and about ten back: the tiny policy's
/// attention is its largest tensor (150 MB a pretraining step). Elsewhere, the composed form.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if cpu_f32(&[x]) && x.rank() > 0 {
        x.contiguous()?.apply_op1(FusedSoftmax)
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

/// `ln(sum(exp(x)))` over the last dimension (the max subtracted first), differentiable: `x`
/// [..., n] gives [...]. On the CPU in f32 it is one pass forward and one backward
/// (`dx = exp(x - lse) g`), where the composed form takes five tensor passes over `x` forward
/// and as many back; NavNet's correlation volume is its largest tensor. Elsewhere, composed.
pub fn log_sum_exp_last_dim(x: &Tensor) -> Result<Tensor> {
    if cpu_f32(&[x]) && x.rank() > 0 {
        x.contiguous()?.apply_op1(LogSumExp)
    } else {
        let last = x.rank().saturating_sub(1);
        let peak = x.max_keepdim(D::Minus1)?.detach();
        x.broadcast_sub(&peak)?.exp()?.sum(D::Minus1)?.log()? + peak.squeeze(last)?
    }
}

struct LogSumExp;

impl CustomOp1 for LogSumExp {
    fn name(&self) -> &'static str {
        "fused-log-sum-exp-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp1::name(self);
        let (src, d) = rows(f32_storage(storage, op)?, layout, op)?;
        let mut dst = vec![0f32; src.len() / d];
        dst.par_iter_mut().zip(src.par_chunks(d)).for_each(|(y, x)| {
            let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let sum: f32 = x.iter().map(|v| (v - max).exp()).sum();
            *y = max + sum.ln();
        });
        let dims = layout.dims();
        Ok((CpuStorage::F32(dst), Shape::from(&dims[..dims.len() - 1])))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op3_no_bwd(res, &grad_res.contiguous()?, &LogSumExpBackward)?))
    }
}

/// `dx = exp(x - lse) g` per row, from the input `x`, its log-sum-exp and that one's gradient.
struct LogSumExpBackward;

impl CustomOp3 for LogSumExpBackward {
    fn name(&self) -> &'static str {
        "fused-log-sum-exp-last-dim-backward"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        lse: &CpuStorage,
        lse_layout: &Layout,
        g: &CpuStorage,
        g_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (x, d) = rows(f32_storage(x, op)?, x_layout, op)?;
        let (lse, _) = rows(f32_storage(lse, op)?, lse_layout, op)?;
        let (g, _) = rows(f32_storage(g, op)?, g_layout, op)?;
        if x.len() != lse.len() * d || lse.len() != g.len() {
            candle_core::bail!(
                "{op}: {} values against {} rows and {} gradients",
                x.len(),
                lse.len(),
                g.len()
            )
        }
        let mut dx = vec![0f32; x.len()];
        dx.par_chunks_mut(d).zip(x.par_chunks(d)).zip(lse.par_iter().zip(g.par_iter())).for_each(
            |((dx, x), (l, g))| {
                for (dx, v) in dx.iter_mut().zip(x) {
                    *dx = (v - l).exp() * g;
                }
            },
        );
        Ok((CpuStorage::F32(dx), x_layout.shape().clone()))
    }
}

/// GELU, tanh approximation (candle's `gelu`), whose backward on the CPU in f32 is one pass
/// computing the tanh once, where candle's composes about twelve tensor ops with a `powf` and a
/// second `tanh`. The forward is candle's own formula.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if cpu_f32(&[x]) { x.contiguous()?.apply_op1(Gelu) } else { x.gelu() }
}

const SQRT_TWO_OVER_PI: f32 = 0.797_884_6;

/// `tanh(u) = 1 - 2 / (e^(2u) + 1)` through `exp`, about six times libm's `tanhf` here; within
/// 1e-7 of it in absolute terms, which is all GELU's `0.5 x (1 + tanh)` can see.
fn tanh(u: f32) -> f32 {
    1.0 - 2.0 / ((2.0 * u).exp() + 1.0)
}

struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "fused-gelu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp1::name(self);
        let (x, _) = rows(f32_storage(storage, op)?, layout, op)?;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(4096).zip(x.par_chunks(4096)).for_each(|(y, x)| {
            for (y, &v) in y.iter_mut().zip(x) {
                *y = 0.5 * v * (1.0 + tanh(SQRT_TWO_OVER_PI * v * (1.0 + 0.044715 * v * v)));
            }
        });
        Ok((CpuStorage::F32(y), layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.apply_op2_no_bwd(&grad_res.contiguous()?, &GeluBackward)?))
    }
}

/// `g * gelu'(x)`: with `u = sqrt(2/pi) (x + 0.044715 x^3)` and `t = tanh(u)`,
/// `gelu'(x) = 0.5 (1 + t) + 0.5 x (1 - t^2) sqrt(2/pi) (1 + 3 * 0.044715 x^2)`.
struct GeluBackward;

impl CustomOp2 for GeluBackward {
    fn name(&self) -> &'static str {
        "fused-gelu-backward"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        g: &CpuStorage,
        g_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp2::name(self);
        let (x, _) = rows(f32_storage(x, op)?, x_layout, op)?;
        let (g, _) = rows(f32_storage(g, op)?, g_layout, op)?;
        if x.len() != g.len() {
            candle_core::bail!("{op}: {} inputs against {} gradients", x.len(), g.len())
        }
        let mut dx = vec![0f32; x.len()];
        dx.par_chunks_mut(4096).zip(x.par_chunks(4096).zip(g.par_chunks(4096))).for_each(
            |(dx, (x, g))| {
                for ((dx, &v), &g) in dx.iter_mut().zip(x).zip(g) {
                    let t = tanh(SQRT_TWO_OVER_PI * v * (1.0 + 0.044715 * v * v));
                    let du = SQRT_TWO_OVER_PI * (1.0 + 3.0 * 0.044715 * v * v);
                    *dx = g * (0.5 * (1.0 + t) + 0.5 * v * (1.0 - t * t) * du);
                }
            },
        );
        Ok((CpuStorage::F32(dx), x_layout.shape().clone()))
    }
}

/// A dense layer `y = x W^T + b` on `x` [..., in], with candle-nn's layout ([out, in]), names
/// (`weight`, `bias`) and initialisation, whose products (forward, and both gradients in the
/// backward) run in [`crate::blas::matmul`] on the CPU in f32; elsewhere, candle's matmul.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

/// A [`Linear`] from `in_dim` to `out_dim` under `vb`, initialised as `candle_nn::linear`.
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder<'_>) -> Result<Linear> {
    let weight =
        vb.get_with_hints((out_dim, in_dim), "weight", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
    let bound = 1.0 / (in_dim as f64).sqrt();
    let bias = vb.get_with_hints(out_dim, "bias", Init::Uniform { lo: -bound, up: bound })?;
    Ok(Linear { weight, bias: Some(bias) })
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let Some((&in_dim, lead)) = dims.split_last() else {
            candle_core::bail!("linear: a scalar input")
        };
        let x2 = x.reshape((x.elem_count() / in_dim.max(1), in_dim))?;
        let fused = cpu_f32(&[x, &self.weight]);
        let y = match (&self.bias, fused) {
            (Some(b), true) => x2.contiguous()?.apply_op3(&self.weight, b, BiasedProduct)?,
            (None, true) => {
                x2.contiguous()?.apply_op2(&self.weight, Product { ta: false, tb: true })?
            }
            (Some(b), false) => x2.matmul(&self.weight.t()?)?.broadcast_add(b)?,
            (None, false) => x2.matmul(&self.weight.t()?)?,
        };
        let mut out = lead.to_vec();
        out.push(self.weight.dim(0)?);
        y.reshape(out)
    }
}

/// `op(a) op(b)` of two row-major matrices, `op` a transpose where the flag says so. Only the
/// layer's own product (`x W^T`) has a backward; its gradients are products without one.
#[derive(Debug, Clone, Copy)]
struct Product {
    ta: bool,
    tb: bool,
}

impl CustomOp2 for Product {
    fn name(&self) -> &'static str {
        "blas-product"
    }

    fn cpu_fwd(
        &self,
        a: &CpuStorage,
        a_layout: &Layout,
        b: &CpuStorage,
        b_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp2::name(self);
        let (a, _) = rows(f32_storage(a, op)?, a_layout, op)?;
        let (b, _) = rows(f32_storage(b, op)?, b_layout, op)?;
        let ((ra, ca), (rb, cb)) = (a_layout.shape().dims2()?, b_layout.shape().dims2()?);
        // op(a) is m x k and op(b) k x n, as row-major views of the stored matrices.
        let (m, k, a_strides) = if self.ta { (ca, ra, (1, ca)) } else { (ra, ca, (ca, 1)) };
        let (k2, n, b_strides) = if self.tb { (cb, rb, (1, cb)) } else { (rb, cb, (cb, 1)) };
        if k != k2 {
            candle_core::bail!("{op}: inner sizes {k} and {k2} differ")
        }
        let mut dst = vec![0f32; m * n];
        if m > 0 && n > 0 && k > 0 {
            crate::blas::matmul(
                crate::blas::MatmulKernel::default(),
                m,
                n,
                k,
                &mut dst,
                false,
                a,
                a_strides,
                b,
                b_strides,
                crate::blas::threads(),
            );
        }
        Ok((CpuStorage::F32(dst), Shape::from((m, n))))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        if self.ta || !self.tb {
            candle_core::bail!("blas-product: only x W^T has a backward")
        }
        let grad = grad.contiguous()?;
        // y = x W^T: dx = g W, dW = g^T x; neither for an operand no gradient reaches (the
        // fusion CNN's first patch matrix is made of frames).
        let dx = grad_for(a, || {
            grad.apply_op2_no_bwd(&b.contiguous()?, &Product { ta: false, tb: false })
        })?;
        let dw = grad_for(b, || {
            grad.apply_op2_no_bwd(&a.contiguous()?, &Product { ta: true, tb: false })
        })?;
        Ok((dx, dw))
    }
}

/// `x W^T + b` in one op: the bias is written into the output before the product accumulates
/// onto it, and its gradient (the column sums of the output's) is taken in the backward, so
/// neither the broadcast add nor its reduction passes over the output again.
struct BiasedProduct;

impl CustomOp3 for BiasedProduct {
    fn name(&self) -> &'static str {
        "blas-biased-product"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        w: &CpuStorage,
        w_layout: &Layout,
        b: &CpuStorage,
        b_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp3::name(self);
        let (x, _) = rows(f32_storage(x, op)?, x_layout, op)?;
        let (w, _) = rows(f32_storage(w, op)?, w_layout, op)?;
        let (b, _) = rows(f32_storage(b, op)?, b_layout, op)?;
        let ((m, k), (n, k2)) = (x_layout.shape().dims2()?, w_layout.shape().dims2()?);
        if k != k2 || b.len() != n {
            candle_core::bail!("{op}: input {m}x{k}, weights {n}x{k2}, bias {}", b.len())
        }
        let mut dst = vec![0f32; m * n];
        if n > 0 {
            dst.par_chunks_mut(n).for_each(|row| row.copy_from_slice(b));
        }
        if m > 0 && n > 0 && k > 0 {
            crate::blas::matmul(
                crate::blas::MatmulKernel::default(),
                m,
                n,
                k,
                &mut dst,
                true,
                x,
                (k, 1),
                w,
                (1, k),
                crate::blas::threads(),
            );
        }
        Ok((CpuStorage::F32(dst), Shape::from((m, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // The product's gradients are the unbiased layer's.
        let (dx, dw) = CustomOp2::bwd(&Product { ta: false, tb: true }, x, w, res, grad)?;
        let db = grad_for(b, || grad.contiguous()?.apply_op1_no_bwd(&ColumnSums))?;
        Ok((dx, dw, db))
    }
}

/// `x + b` for `b` the shape of `x`'s trailing dimensions, broadcast over the leading ones
/// (NavNet's per-cell position embedding). On the CPU in f32 the backward's sum over the
/// leading dimensions is [`ColumnSums`], one contiguous pass, where candle's broadcast
/// backward is a strided reduction several times slower. Elsewhere, candle's broadcast add.
pub fn add_trailing(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (xd, bd) = (x.dims(), b.dims());
    if bd.len() > xd.len() || xd[xd.len() - bd.len()..] != *bd {
        candle_core::bail!("add_trailing: {bd:?} is not the trailing shape of {xd:?}")
    }
    if cpu_f32(&[x, b]) && b.elem_count() > 0 {
        x.contiguous()?.apply_op2(&b.contiguous()?, AddTrailing)
    } else {
        x.broadcast_add(b)
    }
}

struct AddTrailing;

impl CustomOp2 for AddTrailing {
    fn name(&self) -> &'static str {
        "add-trailing"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        b: &CpuStorage,
        b_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp2::name(self);
        let (x, _) = rows(f32_storage(x, op)?, x_layout, op)?;
        let Some((o1, o2)) = b_layout.contiguous_offsets() else {
            candle_core::bail!("{op}: the bias must be contiguous")
        };
        let b = &f32_storage(b, op)?[o1..o2];
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(b.len()).zip(x.par_chunks(b.len())).for_each(|(y, x)| {
            for ((y, x), b) in y.iter_mut().zip(x).zip(b) {
                *y = x + b;
            }
        });
        Ok((CpuStorage::F32(y), x_layout.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let k = b.elem_count();
        let db = grad_for(b, || {
            grad.contiguous()?
                .reshape((x.elem_count() / k, k))?
                .apply_op1_no_bwd(&ColumnSums)?
                .reshape(b.shape())
        })?;
        Ok((Some(grad.clone()), db))
    }
}

/// The sums of a matrix's columns, [m, n] to [n], in row order within each column (the
/// bias gradient of [`BiasedProduct`]).
struct ColumnSums;

impl CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "column-sums"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp1::name(self);
        let (g, n) = rows(f32_storage(storage, op)?, layout, op)?;
        let mut sums = vec![0f32; n];
        for row in g.chunks(n) {
            for (s, v) in sums.iter_mut().zip(row) {
                *s += v;
            }
        }
        Ok((CpuStorage::F32(sums), Shape::from(n)))
    }
}

/// `a.matmul(b)` for [..., m, k] x [..., k, n] with the same batch dimensions (the attention's
/// products), each matrix of the batch in [`crate::blas::matmul`] on one thread, the batch
/// spread over candle's threads; the backward's two products likewise. Elsewhere (another
/// device or dtype, rank 2, broadcast batches), candle's matmul.
pub fn batched_matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (ad, bd) = (a.dims(), b.dims());
    let fused = cpu_f32(&[a, b])
        && ad.len() >= 3
        && ad.len() == bd.len()
        && ad[..ad.len() - 2] == bd[..bd.len() - 2];
    if !fused {
        return a.matmul(b);
    }
    a.apply_op2(b, BatchedProduct)
}

/// The strides of a [..., r, c] layout as (batch stride, row stride, column stride), where the
/// batch dimensions flatten into one; `None` where they do not.
fn batch_strides(layout: &Layout) -> Option<(usize, usize, usize)> {
    let (dims, strides) = (layout.dims(), layout.stride());
    let r = dims.len();
    let batch = &dims[..r - 2];
    for i in 0..batch.len().saturating_sub(1) {
        if batch[i + 1] > 1 && strides[i] != strides[i + 1] * batch[i + 1] {
            return None;
        }
    }
    let bs = if batch.is_empty() { 0 } else { strides[batch.len() - 1] };
    Some((bs, strides[r - 2], strides[r - 1]))
}

struct BatchedProduct;

impl CustomOp2 for BatchedProduct {
    fn name(&self) -> &'static str {
        "blas-batched-product"
    }

    fn cpu_fwd(
        &self,
        a: &CpuStorage,
        a_layout: &Layout,
        b: &CpuStorage,
        b_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp2::name(self);
        let (a, b) = (f32_storage(a, op)?, f32_storage(b, op)?);
        let (ad, bd) = (a_layout.dims(), b_layout.dims());
        let r = ad.len();
        let (m, k, k2, n) = (ad[r - 2], ad[r - 1], bd[r - 2], bd[r - 1]);
        if k != k2 {
            candle_core::bail!("{op}: inner sizes {k} and {k2} differ")
        }
        let (Some((abs, ars, acs)), Some((bbs, brs, bcs))) =
            (batch_strides(a_layout), batch_strides(b_layout))
        else {
            candle_core::bail!("{op}: batch dimensions that do not flatten")
        };
        let batch: usize = ad[..r - 2].iter().product();
        let (ao, bo) = (a_layout.start_offset(), b_layout.start_offset());
        let mut dst = vec![0f32; batch * m * n];
        if m * n > 0 && k > 0 {
            dst.par_chunks_mut(m * n).enumerate().for_each(|(i, c)| {
                crate::blas::matmul(
                    crate::blas::MatmulKernel::default(),
                    m,
                    n,
                    k,
                    c,
                    false,
                    &a[ao + i * abs..],
                    (ars, acs),
                    &b[bo + i * bbs..],
                    (brs, bcs),
                    1,
                );
            });
        }
        let mut shape = ad[..r - 2].to_vec();
        shape.extend([m, n]);
        Ok((CpuStorage::F32(dst), Shape::from(shape)))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let r = a.rank();
        // c = a b: da = g b^T, db = a^T g.
        let da = grad.apply_op2_no_bwd(&b.transpose(r - 2, r - 1)?, &BatchedProduct)?;
        let db = a.transpose(r - 2, r - 1)?.apply_op2_no_bwd(grad, &BatchedProduct)?;
        Ok((Some(da), Some(db)))
    }
}

/// `softmax(x + bias)` over the last dimension of attention logits `x` [B, H, Q, N], with an
/// additive per-key `bias` of [N] or [B, N] that takes no gradient (the policy's history decay
/// and padding mask). On the CPU in f32 the add is fused into the softmax, so the 150 MB
/// logits pass through one graph node instead of two; elsewhere, the composed form.
pub fn softmax_with_key_bias(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let (b, _, _, n) = x.dims4()?;
    let rows = if bias.rank() == 1 { 1 } else { bias.dim(0)? };
    if bias.elem_count() != rows * n || (rows != 1 && rows != b) {
        candle_core::bail!("key bias {:?} does not fit logits {:?}", bias.dims(), x.dims())
    }
    if cpu_f32(&[x, bias]) {
        x.contiguous()?.apply_op2(&bias.detach().contiguous()?, FusedSoftmax)
    } else {
        softmax_last_dim(&x.broadcast_add(&bias.reshape((rows, 1, 1, n))?)?)
    }
}

/// A 2-D convolution of `x` [B, H, W, C] (channels last) with `weight` [out, C * k * k] (each
/// row one of candle's [C, k, k] kernels, flattened) and `bias` [out], `stride` and `padding`
/// as candle's `conv2d`; returns [B, OH, OW, out]. On the CPU in f32 it is the patch matrix
/// (im2col, whose backward folds the gradient back onto the input) times the weights in
/// [`crate::blas::matmul`], forward and backward; candle's own CPU backward of `conv2d` is a
/// direct `conv_transpose2d` loop, which took most of the early-fusion policy's train step.
/// Elsewhere, candle's `conv2d` on the channels-first view; its backward (candle 0.11) takes
/// the output padding of both dimensions from the height, so there a map whose height and
/// width differ in parity fails with a shape error (not the tiny policy's 96 x 128 frames).
pub fn conv2d_channels_last(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    k: usize,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    let (out, fan_in) = weight.dims2()?;
    if fan_in != c * k * k {
        candle_core::bail!(
            "conv2d: {c} channels with {k}x{k} kernels against weights {:?}",
            weight.dims()
        )
    }
    if !cpu_f32(&[x, weight, bias]) {
        let y = x.permute((0, 3, 1, 2))?.conv2d(
            &weight.reshape((out, c, k, k))?,
            padding,
            stride,
            1,
            1,
        )?;
        return y.broadcast_add(&bias.reshape((1, out, 1, 1))?)?.permute((0, 2, 3, 1));
    }
    let patches = Im2Col { k, stride, padding };
    let (oh, ow) = patches.output_size(h, w);
    let cols = x.contiguous()?.apply_op1(patches)?;
    let y = cols.apply_op3(weight, bias, BiasedProduct)?;
    y.reshape((b, oh, ow, out))
}

/// The patch matrix of a channels-last image batch: one row per output pixel (b, oy, ox), its
/// columns (c, ky, kx) in that order, zero outside the image.
#[derive(Debug, Clone, Copy)]
struct Im2Col {
    k: usize,
    stride: usize,
    padding: usize,
}

impl Im2Col {
    fn output_size(&self, h: usize, w: usize) -> (usize, usize) {
        let o = |n: usize| (n + 2 * self.padding - self.k) / self.stride + 1;
        (o(h), o(w))
    }

    /// The input pixel (iy, ix) that output (oy, ox) reads through kernel tap (ky, kx), if any.
    fn source(&self, o: (usize, usize), tap: (usize, usize), hw: (usize, usize)) -> Option<usize> {
        let iy = (o.0 * self.stride + tap.0).checked_sub(self.padding)?;
        let ix = (o.1 * self.stride + tap.1).checked_sub(self.padding)?;
        (iy < hw.0 && ix < hw.1).then_some(iy * hw.1 + ix)
    }
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp1::name(self);
        let (x, _) = rows(f32_storage(storage, op)?, layout, op)?;
        let (b, h, w, c) = layout.shape().dims4()?;
        let (oh, ow) = self.output_size(h, w);
        let (k, cols) = (self.k, c * self.k * self.k);
        let mut dst = vec![0f32; b * oh * ow * cols];
        dst.par_chunks_mut(ow * cols).enumerate().for_each(|(row, dst)| {
            let (bi, oy) = (row / oh, row % oh);
            let image = &x[bi * h * w * c..(bi + 1) * h * w * c];
            for ox in 0..ow {
                let out = &mut dst[ox * cols..(ox + 1) * cols];
                for ky in 0..k {
                    for kx in 0..k {
                        if let Some(p) = self.source((oy, ox), (ky, kx), (h, w)) {
                            for (ci, v) in image[p * c..(p + 1) * c].iter().enumerate() {
                                out[ci * k * k + ky * k + kx] = *v;
                            }
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(dst), Shape::from((b * oh * ow, cols))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (b, h, w, c) = arg.dims4()?;
        let fold = Col2Im { patches: *self, b, h, w, c };
        Ok(Some(grad_res.contiguous()?.apply_op1_no_bwd(&fold)?))
    }
}

/// The adjoint of [`Im2Col`]: each patch-matrix entry added back onto the input pixel it was
/// read from (overlapping patches sum).
struct Col2Im {
    patches: Im2Col,
    b: usize,
    h: usize,
    w: usize,
    c: usize,
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "col2im"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp1::name(self);
        let (g, _) = rows(f32_storage(storage, op)?, layout, op)?;
        let Self { patches, b, h, w, c } = *self;
        let (oh, ow) = patches.output_size(h, w);
        let (k, cols) = (patches.k, c * patches.k * patches.k);
        if g.len() != b * oh * ow * cols {
            candle_core::bail!("{op}: {} gradients for {b}x{oh}x{ow} patches of {cols}", g.len())
        }
        let mut dx = vec![0f32; b * h * w * c];
        // One image per task: its pixels are written by its own patches only.
        dx.par_chunks_mut(h * w * c).enumerate().for_each(|(bi, image)| {
            for oy in 0..oh {
                for ox in 0..ow {
                    let row = (bi * oh + oy) * ow + ox;
                    let src = &g[row * cols..(row + 1) * cols];
                    for ky in 0..k {
                        for kx in 0..k {
                            if let Some(p) = patches.source((oy, ox), (ky, kx), (h, w)) {
                                for (ci, d) in image[p * c..(p + 1) * c].iter_mut().enumerate() {
                                    *d += src[ci * k * k + ky * k + kx];
                                }
                            }
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(dx), Shape::from((b, h, w, c))))
    }
}

/// `f()` when a gradient reaches `t` (a variable, or made from one), else `None`: an op's
/// backward computes no gradient that nothing would receive.
fn grad_for(t: &Tensor, f: impl FnOnce() -> Result<Tensor>) -> Result<Option<Tensor>> {
    t.track_op().then(f).transpose()
}

thread_local! {
    static PLAIN_OPS: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether the fused CPU ops of this module apply to `tensors`: all on the CPU in f32, and
/// this thread not inside [`with_plain_ops`].
pub fn cpu_f32(tensors: &[&Tensor]) -> bool {
    !PLAIN_OPS.with(std::cell::Cell::get)
        && tensors.iter().all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

/// Runs `f` with candle's own composed ops in place of this module's fused ones (on this
/// thread; the ops a tensor op builds are chosen on the thread that calls it): the plain
/// candle path that tests hold the fused one against.
pub fn with_plain_ops<R>(f: impl FnOnce() -> R) -> R {
    let before = PLAIN_OPS.with(|p| p.replace(true));
    let out = f();
    PLAIN_OPS.with(|p| p.set(before));
    out
}

/// Rows of the last dimension of a contiguous layout, or an error naming the op.
pub(crate) fn rows<'a>(s: &'a [f32], layout: &Layout, op: &str) -> Result<(&'a [f32], usize)> {
    let Some((o1, o2)) = layout.contiguous_offsets() else {
        candle_core::bail!("{op}: the input must be contiguous")
    };
    Ok((&s[o1..o2], layout.dims().last().copied().unwrap_or(1).max(1)))
}

pub(crate) fn f32_storage<'a>(s: &'a CpuStorage, op: &str) -> Result<&'a [f32]> {
    match s {
        CpuStorage::F32(v) => Ok(v),
        _ => candle_core::bail!("{op}: f32 only"),
    }
}

/// The fused softmax: of `x` as a `CustomOp1`, of `x + bias` (one bias row per batch
/// element) as a `CustomOp2`.
struct FusedSoftmax;

impl FusedSoftmax {
    /// Softmax of every row of `src` (width `d`), plus `bias` row `r / rows_per_bias` if any.
    fn rows(src: &[f32], d: usize, bias: Option<(&[f32], usize)>) -> Vec<f32> {
        let mut dst = vec![0f32; src.len()];
        dst.par_chunks_mut(d).zip(src.par_chunks(d)).enumerate().for_each(|(r, (y, x))| {
            let b = bias.map(|(b, per)| &b[(r / per) * d..(r / per + 1) * d]);
            for (i, y) in y.iter_mut().enumerate() {
                *y = x[i] + b.map_or(0.0, |b| b[i]);
            }
            let max = y.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0f32;
            for y in y.iter_mut() {
                *y = (*y - max).exp();
                sum += *y;
            }
            for y in y.iter_mut() {
                *y /= sum;
            }
        });
        dst
    }
}

impl CustomOp1 for FusedSoftmax {
    fn name(&self) -> &'static str {
        "fused-softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp1::name(self);
        let (src, d) = rows(f32_storage(storage, op)?, layout, op)?;
        Ok((CpuStorage::F32(Self::rows(src, d, None)), layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(res.apply_op2_no_bwd(&grad_res.contiguous()?, &FusedSoftmaxBackward)?))
    }
}

impl CustomOp2 for FusedSoftmax {
    fn name(&self) -> &'static str {
        "fused-softmax-with-key-bias"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        bias: &CpuStorage,
        bias_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = CustomOp2::name(self);
        let (src, d) = rows(f32_storage(x, op)?, x_layout, op)?;
        let (bias, _) = rows(f32_storage(bias, op)?, bias_layout, op)?;
        // One bias row for every batch element: rows of x per bias row.
        let per = src.len() / d / (bias.len() / d).max(1);
        Ok((CpuStorage::F32(Self::rows(src, d, Some((bias, per)))), x_layout.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _bias: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dx = res.apply_op2_no_bwd(&grad_res.contiguous()?, &FusedSoftmaxBackward)?;
        Ok((Some(dx), None))
    }
}

/// `dx = y (g - sum(g y))` per row, from the softmax's output `y` and its gradient `g`.
struct FusedSoftmaxBackward;

impl CustomOp2 for FusedSoftmaxBackward {
    fn name(&self) -> &'static str {
        "fused-softmax-last-dim-backward"
    }

    fn cpu_fwd(
        &self,
        y: &CpuStorage,
        y_layout: &Layout,
        g: &CpuStorage,
        g_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (y, d) = rows(f32_storage(y, self.name())?, y_layout, self.name())?;
        let (g, _) = rows(f32_storage(g, self.name())?, g_layout, self.name())?;
        if y.len() != g.len() {
            candle_core::bail!("{}: {} values against {} gradients", self.name(), y.len(), g.len())
        }
        let mut dx = vec![0f32; y.len()];
        dx.par_chunks_mut(d).zip(y.par_chunks(d).zip(g.par_chunks(d))).for_each(|(dx, (y, g))| {
            let dot: f32 = y.iter().zip(g).map(|(y, g)| y * g).sum();
            for ((dx, y), g) in dx.iter_mut().zip(y).zip(g) {
                *dx = y * (g - dot);
            }
        });
        Ok((CpuStorage::F32(dx), y_layout.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    fn input() -> Var {
        let v: Vec<f32> = (0..2 * 3 * 8).map(|i| ((i * 37) % 23) as f32 / 7.0 - 1.5).collect();
        Var::from_vec(v, (2, 3, 8), &Device::Cpu).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
    }

    /// The patch-matrix convolution equals candle's `conv2d` (on the channels-first view) in
    /// its output and in the gradients of the input, the weights and the bias, for the fusion
    /// encoder's 3x3 stride-2 layers and a stride-1 layer, on odd and even image sizes.
    #[test]
    fn patch_matrix_convolution_matches_candles_conv2d() {
        let dev = Device::Cpu;
        let values = |n: usize, seed: usize| -> Vec<f32> {
            (0..n).map(|i| (((i + seed) * 7919) % 211) as f32 / 105.0 - 1.0).collect()
        };
        for (h, w, c, out, stride) in [(7, 9, 3, 4, 2), (8, 6, 5, 3, 2), (5, 5, 2, 6, 1)] {
            let x = Var::from_vec(values(2 * h * w * c, 1), (2, h, w, c), &dev).unwrap();
            let wt = Var::from_vec(values(out * c * 9, 2), (out, c * 9), &dev).unwrap();
            let b = Var::from_vec(values(out, 3), out, &dev).unwrap();
            let fast = conv2d_channels_last(&x, &wt, &b, 3, stride, 1).unwrap();
            let plain = x
                .permute((0, 3, 1, 2))
                .unwrap()
                .conv2d(&wt.reshape((out, c, 3, 3)).unwrap(), 1, stride, 1, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, out, 1, 1)).unwrap())
                .unwrap()
                .permute((0, 2, 3, 1))
                .unwrap();
            assert_eq!(fast.dims(), plain.dims());
            assert!(max_diff(&fast, &plain) < 1e-5, "output {}", max_diff(&fast, &plain));
            let probe = Tensor::from_vec(values(fast.elem_count(), 4), fast.dims(), &dev).unwrap();
            let loss = |y: &Tensor| (y * &probe).unwrap().sqr().unwrap().sum_all().unwrap();
            let (gf, gp) = (loss(&fast).backward().unwrap(), loss(&plain).backward().unwrap());
            for (name, v) in [("input", &x), ("weight", &wt), ("bias", &b)] {
                let (a, e) = (gf.get(v.as_tensor()).unwrap(), gp.get(v.as_tensor()).unwrap());
                let scale = e.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
                let scale: f32 = scale.to_scalar::<f32>().unwrap().max(1.0);
                assert!(max_diff(a, e) / scale < 1e-5, "{name} {h}x{w}: {}", max_diff(a, e));
            }
        }
    }

    /// The fused LayerNorm's output and its gradients of the input, the weight and the bias
    /// are the composed form's (written out here as the fallback computes it).
    #[test]
    fn fused_layer_norm_matches_the_composed_one() {
        let dev = Device::Cpu;
        let x = input();
        let w = Var::from_vec((0..8).map(|i| 0.5 + i as f32 / 8.0).collect(), 8, &dev).unwrap();
        let b = Var::from_vec((0..8).map(|i| i as f32 / 4.0 - 1.0).collect(), 8, &dev).unwrap();
        let ln =
            LayerNorm { weight: w.as_tensor().clone(), bias: b.as_tensor().clone(), eps: 1e-5 };
        let fused = ln.forward(&x).unwrap();
        let centred = x.broadcast_sub(&(x.sum_keepdim(D::Minus1).unwrap() / 8.0).unwrap()).unwrap();
        let var = (centred.sqr().unwrap().sum_keepdim(D::Minus1).unwrap() / 8.0).unwrap();
        let composed = centred
            .broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
            .unwrap()
            .broadcast_mul(&w)
            .unwrap()
            .broadcast_add(&b)
            .unwrap();
        assert!(max_diff(&fused, &composed) < 1e-5, "{}", max_diff(&fused, &composed));
        let probe = Tensor::arange(0f32, 48.0, &dev).unwrap().reshape((2, 3, 8)).unwrap();
        let loss = |y: &Tensor| (y * &probe).unwrap().sqr().unwrap().sum_all().unwrap();
        let (gf, gc) = (loss(&fused).backward().unwrap(), loss(&composed).backward().unwrap());
        for (name, v) in [("input", &x), ("weight", &w), ("bias", &b)] {
            let (a, e) = (gf.get(v.as_tensor()).unwrap(), gc.get(v.as_tensor()).unwrap());
            let scale: f32 =
                e.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
            assert!(max_diff(a, e) <= 1e-5 * scale.max(1.0), "{name}: {}", max_diff(a, e));
        }
    }

    /// The fused softmax's gradient is the composed softmax's.
    #[test]
    fn fused_softmax_backward_matches_the_composed_one() {
        let x = input();
        let w = Tensor::arange(0f32, 48.0, &Device::Cpu).unwrap().reshape((2, 3, 8)).unwrap();
        let loss = |y: Tensor| (y * &w).unwrap().sqr().unwrap().sum_all().unwrap();
        let g_fused = loss(softmax_last_dim(&x).unwrap()).backward().unwrap();
        let g_plain = loss(candle_nn::ops::softmax(&x, D::Minus1).unwrap()).backward().unwrap();
        let (a, b) = (g_fused.get(x.as_tensor()).unwrap(), g_plain.get(x.as_tensor()).unwrap());
        assert!(max_diff(a, b) < 1e-4, "{}", max_diff(a, b));
        // A non-contiguous input goes through a copy first.
        let t = x.as_tensor().transpose(1, 2).unwrap();
        let d = max_diff(
            &softmax_last_dim(&t).unwrap(),
            &candle_nn::ops::softmax(&t, D::Minus1).unwrap(),
        );
        assert!(d < 1e-6, "{d}");
    }

    #[test]
    fn fused_log_sum_exp_matches_the_composed_one() {
        let x = input();
        let w = Tensor::arange(0f32, 6.0, &Device::Cpu).unwrap().reshape((2, 3)).unwrap();
        let loss = |y: Tensor| (y * &w).unwrap().sqr().unwrap().sum_all().unwrap();
        let fused = log_sum_exp_last_dim(&x).unwrap();
        let plain = with_plain_ops(|| log_sum_exp_last_dim(&x)).unwrap();
        assert_eq!(fused.dims(), &[2, 3]);
        assert!(max_diff(&fused, &plain) < 1e-5, "{}", max_diff(&fused, &plain));
        let g_fused = loss(fused).backward().unwrap();
        let g_plain = loss(plain).backward().unwrap();
        let (a, b) = (g_fused.get(x.as_tensor()).unwrap(), g_plain.get(x.as_tensor()).unwrap());
        assert!(max_diff(a, b) < 1e-4, "{}", max_diff(a, b));
    }

    #[test]
    fn add_trailing_matches_the_broadcast_add() {
        let x = input();
        let b = Var::from_vec((0..24).map(|i| i as f32 / 10.0).collect(), (3, 8), &Device::Cpu)
            .unwrap();
        let w = Tensor::arange(0f32, 48.0, &Device::Cpu).unwrap().reshape((2, 3, 8)).unwrap();
        let loss = |y: Tensor| (y * &w).unwrap().sqr().unwrap().sum_all().unwrap();
        let fused = add_trailing(&x, &b).unwrap();
        let plain = x.as_tensor().broadcast_add(b.as_tensor()).unwrap();
        assert!(max_diff(&fused, &plain) < 1e-6);
        let (gf, gp) = (loss(fused).backward().unwrap(), loss(plain).backward().unwrap());
        for v in [x.as_tensor(), b.as_tensor()] {
            let d = max_diff(gf.get(v).unwrap(), gp.get(v).unwrap());
            assert!(d < 1e-3, "{d}");
        }
        assert!(add_trailing(&x, &Tensor::zeros(5, DType::F32, &Device::Cpu).unwrap()).is_err());
    }

    /// The fused bias add equals the composed one, forward and backward, for one bias row and
    /// for one per batch element.
    #[test]
    fn fused_key_bias_matches_the_composed_softmax() {
        let v: Vec<f32> = (0..2 * 2 * 3 * 5).map(|i| ((i * 13) % 17) as f32 / 5.0 - 1.5).collect();
        let x = Var::from_vec(v, (2, 2, 3, 5), &Device::Cpu).unwrap();
        let w = Tensor::arange(0f32, 60.0, &Device::Cpu).unwrap().reshape((2, 2, 3, 5)).unwrap();
        let loss = |y: Tensor| (y * &w).unwrap().sqr().unwrap().sum_all().unwrap();
        let one = Tensor::new(&[0.5f32, -1.0, 2.0, 0.0, -1e9], &Device::Cpu).unwrap();
        let per = Tensor::new(
            &[[0.5f32, -1.0, 2.0, 0.0, -1e9], [1.0, 1.0, -3.0, 0.2, 0.1]],
            &Device::Cpu,
        )
        .unwrap();
        for bias in [one, per] {
            let rows = if bias.rank() == 1 { 1 } else { 2 };
            let fused = softmax_with_key_bias(&x, &bias).unwrap();
            let plain = candle_nn::ops::softmax(
                &x.broadcast_add(&bias.reshape((rows, 1, 1, 5)).unwrap()).unwrap(),
                D::Minus1,
            )
            .unwrap();
            assert!(max_diff(&fused, &plain) < 1e-6);
            let (gf, gp) = (loss(fused).backward().unwrap(), loss(plain).backward().unwrap());
            let d = max_diff(gf.get(x.as_tensor()).unwrap(), gp.get(x.as_tensor()).unwrap());
            assert!(d < 1e-3, "{d}");
        }
    }

    /// The batched BLAS product is candle's matmul, forward and both gradients, also on a
    /// transposed view.
    #[test]
    fn batched_product_matches_candle() {
        let av: Vec<f32> = (0..2 * 3 * 4 * 5).map(|i| ((i * 7) % 11) as f32 / 3.0 - 1.0).collect();
        let bv: Vec<f32> = (0..2 * 3 * 6 * 5).map(|i| ((i * 5) % 13) as f32 / 4.0 - 1.0).collect();
        let a = Var::from_vec(av, (2, 3, 4, 5), &Device::Cpu).unwrap();
        let b = Var::from_vec(bv, (2, 3, 6, 5), &Device::Cpu).unwrap();
        let bt = b.as_tensor().t().unwrap(); // [2, 3, 5, 6], strided
        let w = Tensor::arange(0f32, 144.0, &Device::Cpu).unwrap().reshape((2, 3, 4, 6)).unwrap();
        let (ya, yb) = (batched_matmul(&a, &bt).unwrap(), a.as_tensor().matmul(&bt).unwrap());
        assert!(max_diff(&ya, &yb) < 1e-5);
        let ga = (ya * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (yb * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for t in [a.as_tensor(), b.as_tensor()] {
            let d = max_diff(ga.get(t).unwrap(), gb.get(t).unwrap());
            assert!(d < 1e-3, "{d}");
        }
    }

    /// The fused GELU is candle's, forward and backward.
    #[test]
    fn fused_gelu_matches_candle() {
        let x = input();
        let w = Tensor::arange(0f32, 48.0, &Device::Cpu).unwrap().reshape((2, 3, 8)).unwrap();
        let (a, b) = (gelu(&x).unwrap(), x.as_tensor().gelu().unwrap());
        assert!(max_diff(&a, &b) < 1e-6, "{}", max_diff(&a, &b));
        let ga = (a * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (b * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let d = max_diff(ga.get(x.as_tensor()).unwrap(), gb.get(x.as_tensor()).unwrap());
        assert!(d < 1e-4, "{d}");
    }

    /// The BLAS layer computes candle-nn's Linear, forward and both gradients.
    #[test]
    fn blas_linear_matches_candle_nn() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let ours = linear(8, 5, vb.pp("fc")).unwrap();
        let theirs = candle_nn::Linear::new(ours.weight.clone(), ours.bias.clone());
        let x = input();
        let w = Tensor::arange(0f32, 30.0, &Device::Cpu).unwrap().reshape((2, 3, 5)).unwrap();
        let (ya, yb) = (ours.forward(&x).unwrap(), theirs.forward(&x).unwrap());
        assert_eq!(ya.dims(), &[2, 3, 5]);
        assert!(max_diff(&ya, &yb) < 1e-5);
        let ga = (ya * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (yb * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for t in [x.as_tensor(), &ours.weight, ours.bias.as_ref().unwrap()] {
            let d = max_diff(ga.get(t).unwrap(), gb.get(t).unwrap());
            assert!(d < 1e-4, "{d}");
        }
    }

    /// The same numbers as candle-nn's fused kernels, and a gradient where those give none.
    #[test]
    fn match_candle_nn_and_carry_gradients() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let ours = layer_norm(8, 1e-5, vb.pp("ln")).unwrap();
        let theirs = candle_nn::layer_norm(8, 1e-5, vb.pp("ln")).unwrap();
        let ours_rms = rms_norm(8, 1e-6, vb.pp("rms")).unwrap();
        let theirs_rms = candle_nn::rms_norm(8, 1e-6, vb.pp("rms")).unwrap();
        let x = input();
        let pairs = [
            (ours.forward(&x).unwrap(), theirs.forward(&x).unwrap()),
            (ours_rms.forward(&x).unwrap(), theirs_rms.forward(&x).unwrap()),
            (softmax_last_dim(&x).unwrap(), candle_nn::ops::softmax_last_dim(&x).unwrap()),
        ];
        let weights = Tensor::arange(0f32, 48.0, &Device::Cpu).unwrap().reshape((2, 3, 8)).unwrap();
        for (i, (a, b)) in pairs.iter().enumerate() {
            assert!(max_diff(a, b) < 1e-5, "op {i}: {}", max_diff(a, b));
            // A weighted sum, so the gradient of a normalised row is not identically zero.
            let ga = (a * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            let g = ga.get(x.as_tensor()).expect("ours passes a gradient to its input");
            assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 1e-3);
            let gb = (b * &weights).unwrap().sum_all().unwrap().backward().unwrap();
            assert!(gb.get(x.as_tensor()).is_none(), "candle-nn's fused op {i} now has a backward");
        }
    }
}
