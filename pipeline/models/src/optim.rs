//! AdamW over a candle `VarMap` whose state can be saved and loaded, so a training run resumed
//! from a checkpoint continues exactly as if it had never stopped (candle's own `AdamW` keeps
//! its moments private). The update is PyTorch's and candle's:
//! `m = b1 m + (1 - b1) g`, `v = b2 v + (1 - b2) g^2`,
//! `theta = theta (1 - lr wd) - lr m_hat / (sqrt(v_hat) + eps)`, with global-norm gradient
//! clipping before it.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::ModelError;

/// AdamW's hyperparameters (PyTorch's defaults but the weight decay).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamWSettings {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Gradients are scaled so their global L2 norm is at most this (0: no clipping).
    pub grad_clip: f64,
}

impl Default for AdamWSettings {
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01, grad_clip: 1.0 }
    }
}

/// The optimiser: the variables by name (sorted, so every loop over them is in one order)
/// and their moments.
pub struct AdamWState {
    settings: AdamWSettings,
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Updates done so far (the bias correction's t).
    pub step: u64,
}

/// What one update saw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpdateStats {
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
}

impl AdamWState {
    pub fn new(varmap: &VarMap, settings: AdamWSettings) -> Result<Self, ModelError> {
        let data =
            varmap.data().lock().map_err(|_| ModelError::Input("var map poisoned".into()))?;
        let mut vars: Vec<(String, Var)> =
            data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        let m = vars.iter().map(|(_, v)| zeros(v)).collect::<candle_core::Result<Vec<_>>>()?;
        let v = vars.iter().map(|(_, v)| zeros(v)).collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { settings, vars, m, v, step: 0 })
    }

    /// One update at learning rate `lr`: on the CPU in f32 one pass per variable over its
    /// gradient, moments and values ([`Self::update_fused`]), elsewhere as tensor ops
    /// ([`Self::update_tensors`]); the two compute the same f32 arithmetic.
    pub fn update(&mut self, grads: &GradStore, lr: f64) -> Result<UpdateStats, ModelError> {
        let fusable = self.vars.iter().all(|(_, v)| v.device().is_cpu() && v.dtype() == DType::F32);
        if fusable { self.update_fused(grads, lr) } else { self.update_tensors(grads, lr) }
    }

    /// The global gradient norm's clipping factor.
    fn clip_scale(&self, grad_norm: f64) -> f64 {
        let clip = self.settings.grad_clip;
        if clip > 0.0 && grad_norm > clip { clip / (grad_norm + 1e-6) } else { 1.0 }
    }

    /// The update as candle tensor ops, a dozen small ops and temporaries per variable (the
    /// path for any device and dtype).
    pub fn update_tensors(
        &mut self,
        grads: &GradStore,
        lr: f64,
    ) -> Result<UpdateStats, ModelError> {
        let s = self.settings.clone();
        let mut sq = 0f64;
        let mut gs = Vec::with_capacity(self.vars.len());
        for (_, var) in &self.vars {
            let g = match grads.get(var.as_tensor()) {
                Some(g) => g.clone(),
                None => var.as_tensor().zeros_like()?,
            };
            sq += g.sqr()?.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            gs.push(g);
        }
        let grad_norm = sq.sqrt();
        let scale = self.clip_scale(grad_norm);
        self.step += 1;
        let t = self.step as i32;
        let (c1, c2) = (1.0 - s.beta1.powi(t), 1.0 - s.beta2.powi(t));
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let g = (&gs[i] * scale)?;
            let m = ((&self.m[i] * s.beta1)? + (&g * (1.0 - s.beta1))?)?;
            let v = ((&self.v[i] * s.beta2)? + (g.sqr()? * (1.0 - s.beta2))?)?;
            let step = ((&m / c1)? / ((&v / c2)?.sqrt()? + s.eps)?)?;
            let theta = ((var.as_tensor() * (1.0 - lr * s.weight_decay))? - (step * lr)?)?;
            var.set(&theta)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(UpdateStats { grad_norm })
    }

    /// The update on f32 CPU variables, each in one loop over its elements: the same f32
    /// operations in the same order as [`Self::update_tensors`] (candle's scalar ops are
    /// `x * mul + add` with the scalars cast to f32), without its temporaries.
    pub fn update_fused(&mut self, grads: &GradStore, lr: f64) -> Result<UpdateStats, ModelError> {
        let s = self.settings.clone();
        let host = |t: &Tensor| -> Result<Vec<f32>, ModelError> { Ok(t.flatten_all()?.to_vec1()?) };
        let mut gs = Vec::with_capacity(self.vars.len());
        let mut sq = 0f64;
        for (_, var) in &self.vars {
            let g = match grads.get(var.as_tensor()) {
                Some(g) => host(g)?,
                None => vec![0.0; var.elem_count()],
            };
            sq += f64::from(g.iter().map(|x| x * x).sum::<f32>());
            gs.push(g);
        }
        let grad_norm = sq.sqrt();
        let scale = self.clip_scale(grad_norm) as f32;
        self.step += 1;
        let t = self.step as i32;
        let (c1, c2) = (1.0 - s.beta1.powi(t), 1.0 - s.beta2.powi(t));
        let (b1, one_b1) = (s.beta1 as f32, (1.0 - s.beta1) as f32);
        let (b2, one_b2) = (s.beta2 as f32, (1.0 - s.beta2) as f32);
        let (inv_c1, inv_c2, eps) = ((1.0 / c1) as f32, (1.0 / c2) as f32, s.eps as f32);
        let (decay, lr32) = ((1.0 - lr * s.weight_decay) as f32, lr as f32);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let (mut m, mut v, mut theta) = (host(&self.m[i])?, host(&self.v[i])?, host(var)?);
            for (j, &g) in gs[i].iter().enumerate() {
                let g = g * scale;
                m[j] = m[j] * b1 + g * one_b1;
                v[j] = v[j] * b2 + (g * g) * one_b2;
                let step = (m[j] * inv_c1) / ((v[j] * inv_c2).sqrt() + eps);
                theta[j] = theta[j] * decay - step * lr32;
            }
            let shape = var.shape().clone();
            let dev = var.device().clone();
            var.set(&Tensor::from_vec(theta, shape.clone(), &dev)?)?;
            self.m[i] = Tensor::from_vec(m, shape.clone(), &dev)?;
            self.v[i] = Tensor::from_vec(v, shape, &dev)?;
        }
        Ok(UpdateStats { grad_norm })
    }

    /// Keeps only the variables whose names pass `keep`: the others are no longer updated,
    /// count in no gradient norm, and are not saved with the state.
    pub fn retain(&mut self, keep: impl Fn(&str) -> bool) {
        let kept: Vec<bool> = self.vars.iter().map(|(n, _)| keep(n)).collect();
        retain_flagged(&mut self.vars, &kept);
        retain_flagged(&mut self.m, &kept);
        retain_flagged(&mut self.v, &kept);
    }

    /// How many variables the optimiser updates.
    pub fn variables(&self) -> usize {
        self.vars.len()
    }

    /// The moments (m, v) of the variable `name`.
    pub fn moments(&self, name: &str) -> Option<(&Tensor, &Tensor)> {
        let i = self.vars.iter().position(|(n, _)| n == name)?;
        Some((&self.m[i], &self.v[i]))
    }

    /// Replaces the moments of the variable `name` (an optimiser kept elsewhere, such as the
    /// fast MLP's, saved through this one's [`Self::save`]); shapes must match.
    pub fn set_moments(&mut self, name: &str, m: Tensor, v: Tensor) -> Result<(), ModelError> {
        let i = self
            .vars
            .iter()
            .position(|(n, _)| n == name)
            .ok_or_else(|| ModelError::Input(format!("optimiser has no variable `{name}`")))?;
        if m.dims() != self.m[i].dims() || v.dims() != self.v[i].dims() {
            return Err(ModelError::Input(format!(
                "optimiser: moments of `{name}` are {:?}/{:?}, the variable is {:?}",
                m.dims(),
                v.dims(),
                self.m[i].dims()
            )));
        }
        (self.m[i], self.v[i]) = (m, v);
        Ok(())
    }

    /// Saves the moments and the step count as safetensors (`m.<name>`, `v.<name>`, `step`).
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let mut t: BTreeMap<String, Tensor> = BTreeMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            t.insert(format!("m.{name}"), self.m[i].clone());
            t.insert(format!("v.{name}"), self.v[i].clone());
        }
        let dev = self.m.first().map(|m| m.device().clone()).unwrap_or(candle_core::Device::Cpu);
        t.insert("step".into(), Tensor::new(&[self.step as f32], &dev)?);
        let map: std::collections::HashMap<String, Tensor> = t.into_iter().collect();
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    /// Loads what [`Self::save`] wrote; every variable must be there with its shape.
    pub fn load(&mut self, path: &Path) -> Result<(), ModelError> {
        let dev = self.m.first().map(|m| m.device().clone()).unwrap_or(candle_core::Device::Cpu);
        let t = candle_core::safetensors::load(path, &dev)?;
        let get = |k: &str, like: &Tensor| -> Result<Tensor, ModelError> {
            let x = t.get(k).ok_or_else(|| {
                ModelError::Input(format!("optimiser state {} has no `{k}`", path.display()))
            })?;
            if x.dims() != like.dims() {
                return Err(ModelError::Input(format!(
                    "optimiser state {}: `{k}` is {:?}, the model's is {:?}",
                    path.display(),
                    x.dims(),
                    like.dims()
                )));
            }
            Ok(x.clone())
        };
        for (i, (name, _)) in self.vars.iter().enumerate() {
            self.m[i] = get(&format!("m.{name}"), &self.m[i])?;
            self.v[i] = get(&format!("v.{name}"), &self.v[i])?;
        }
        let step = t.get("step").ok_or_else(|| {
            ModelError::Input(format!("optimiser state {} has no `step`", path.display()))
        })?;
        self.step = step.to_vec1::<f32>()?.first().copied().unwrap_or(0.0) as u64;
        Ok(())
    }
}

/// Keeps the items whose flag (one per item, in order) is set.
fn retain_flagged<T>(items: &mut Vec<T>, flags: &[bool]) {
    let mut flag = flags.iter();
    items.retain(|_| *flag.next().expect("one flag an item"));
}

/// The learning rate at `step` (0-based) of a run of `steps`: linear warm-up over
/// `warmup_steps`, then a cosine from `lr` to `lr * min_lr_ratio`.
pub fn warmup_cosine_lr(
    lr: f64,
    min_lr_ratio: f64,
    warmup_steps: u64,
    steps: u64,
    step: u64,
) -> f64 {
    if step < warmup_steps {
        return lr * (step + 1) as f64 / warmup_steps as f64;
    }
    let span = steps.saturating_sub(warmup_steps).max(1) as f64;
    let p = ((step - warmup_steps) as f64 / span).min(1.0);
    let min = lr * min_lr_ratio;
    min + (lr - min) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::{Optimizer, ParamsAdamW};

    fn problem(seed: u64) -> (VarMap, Tensor, Tensor) {
        let vm = VarMap::new();
        let dev = Device::Cpu;
        let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let _ = candle_nn::linear(6, 3, vb.pp("l")).unwrap();
        crate::tiny::randomise(&vm, seed, &[]).unwrap();
        let x = Tensor::randn(0f32, 1.0, (16, 6), &dev).unwrap();
        let y = Tensor::randn(0f32, 1.0, (16, 3), &dev).unwrap();
        (vm, x, y)
    }

    fn loss(vm: &VarMap, x: &Tensor, y: &Tensor) -> Tensor {
        let data = vm.data().lock().unwrap();
        let (w, b) = (data["l.weight"].as_tensor(), data["l.bias"].as_tensor());
        let p = x.matmul(&w.t().unwrap()).unwrap().broadcast_add(b).unwrap();
        (p - y).unwrap().sqr().unwrap().mean_all().unwrap()
    }

    #[test]
    fn matches_candles_adamw_without_clipping() {
        let (a, x, y) = problem(1);
        let (b, _, _) = problem(1);
        let settings = AdamWSettings { grad_clip: 0.0, weight_decay: 0.05, ..Default::default() };
        let mut ours = AdamWState::new(&a, settings).unwrap();
        let mut theirs = candle_nn::AdamW::new(
            b.all_vars(),
            ParamsAdamW { lr: 0.01, weight_decay: 0.05, ..Default::default() },
        )
        .unwrap();
        for _ in 0..10 {
            ours.update(&loss(&a, &x, &y).backward().unwrap(), 0.01).unwrap();
            theirs.backward_step(&loss(&b, &x, &y)).unwrap();
        }
        let (da, db) = (a.data().lock().unwrap(), b.data().lock().unwrap());
        for k in ["l.weight", "l.bias"] {
            let d = (da[k].as_tensor() - db[k].as_tensor()).unwrap().abs().unwrap();
            let d = d.flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(d < 1e-6, "{k} differs by {d}");
        }
    }

    /// The fused CPU update is the tensor-op update: same parameters and moments over ten
    /// steps with clipping on (the issue 12 check of the fast path against plain candle).
    #[test]
    fn fused_update_is_the_tensor_update() {
        let (a, x, y) = problem(3);
        let (b, _, _) = problem(3);
        let settings = AdamWSettings { grad_clip: 0.05, ..Default::default() };
        let mut fused = AdamWState::new(&a, settings.clone()).unwrap();
        let mut plain = AdamWState::new(&b, settings).unwrap();
        for _ in 0..10 {
            let fa = fused.update_fused(&loss(&a, &x, &y).backward().unwrap(), 0.02).unwrap();
            let pb = plain.update_tensors(&loss(&b, &x, &y).backward().unwrap(), 0.02).unwrap();
            assert!((fa.grad_norm - pb.grad_norm).abs() <= 1e-6 * pb.grad_norm.max(1.0));
            assert!(fa.grad_norm > 0.05, "clipping is exercised");
        }
        let max_diff = |p: &Tensor, q: &Tensor| {
            let d = (p - q).unwrap().abs().unwrap().flatten_all().unwrap();
            d.max(0).unwrap().to_scalar::<f32>().unwrap()
        };
        let (da, db) = (a.data().lock().unwrap(), b.data().lock().unwrap());
        for k in ["l.weight", "l.bias"] {
            let d = max_diff(da[k].as_tensor(), db[k].as_tensor());
            assert!(d < 1e-6, "{k} differs by {d}");
        }
        for i in 0..2 {
            assert!(max_diff(&fused.m[i], &plain.m[i]) < 1e-7);
            assert!(max_diff(&fused.v[i], &plain.v[i]) < 1e-8);
        }
    }

    #[test]
    fn saved_state_resumes_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let (a, x, y) = problem(2);
        let mut straight = AdamWState::new(&a, AdamWSettings::default()).unwrap();
        for _ in 0..6 {
            straight.update(&loss(&a, &x, &y).backward().unwrap(), 0.02).unwrap();
        }
        let (b, _, _) = problem(2);
        let mut first = AdamWState::new(&b, AdamWSettings::default()).unwrap();
        for _ in 0..3 {
            first.update(&loss(&b, &x, &y).backward().unwrap(), 0.02).unwrap();
        }
        b.save(dir.path().join("m.safetensors")).unwrap();
        first.save(&dir.path().join("o.safetensors")).unwrap();
        let (c, _, _) = problem(9);
        c.clone().load(dir.path().join("m.safetensors")).unwrap();
        let mut resumed = AdamWState::new(&c, AdamWSettings::default()).unwrap();
        resumed.load(&dir.path().join("o.safetensors")).unwrap();
        assert_eq!(resumed.step, 3);
        for _ in 0..3 {
            resumed.update(&loss(&c, &x, &y).backward().unwrap(), 0.02).unwrap();
        }
        let (da, dc) = (a.data().lock().unwrap(), c.data().lock().unwrap());
        for k in ["l.weight", "l.bias"] {
            let d = (da[k].as_tensor() - dc[k].as_tensor()).unwrap().abs().unwrap();
            let d = d.flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert_eq!(d, 0.0, "{k}");
        }
    }
}
