//! The learning-rate schedule (mmcv's linear warm-up, then constant or cosine), the global-norm
//! gradient clipping and the MEGVII EMA (spec §3.5).
use bdc_nn::burn::module::{Module, ModuleVisitor, Param};
use bdc_nn::burn::optim::GradientsParams;
use bdc_nn::burn::tensor::Tensor;
use bdc_nn::state_dict::StateDict;

use super::*;

/// mmcv's linear warm-up: `lr · (1 − (1 − it/warmup)(1 − ratio))` for `it < warmup`.
pub fn learning_rate(base: f64, it: usize, warmup: usize, ratio: f64) -> f64 {
    if it >= warmup || warmup == 0 {
        base
    } else {
        base * (1.0 - (1.0 - it as f64 / warmup as f64) * (1.0 - ratio))
    }
}

/// The rate at iteration `it` of a schedule `total` iterations long: mmcv's linear warm-up
/// applied to the regular rate, which is constant (`Step`) or `CosineAnnealing`'s
/// `min + (base − min)·(1 + cos(π·it/total))/2`, `min = 10⁻³·base`.
pub fn scheduled_learning_rate(schedule: LrSchedule, base: f64, it: usize, total: usize, warmup: usize, ratio: f64) -> f64 {
    let regular = match schedule {
        LrSchedule::Step => base,
        LrSchedule::Cosine => {
            let min = 1e-3 * base;
            let progress = (it as f64 / total.max(1) as f64).min(1.0);
            min + (base - min) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
        }
    };
    learning_rate(regular, it, warmup, ratio)
}

/// MEGVII EMA decay after `updates` updates.
pub fn ema_decay(updates: usize) -> f64 {
    0.999 * (1.0 - (-(updates as f64) / 2000.0).exp())
}

/// Clips gradients to a global L2 norm (PyTorch `clip_grad_norm_`); returns the norm before.
pub fn clip_global_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    struct Norm<'a> {
        grads: &'a GradientsParams,
        sq: f64,
    }
    impl ModuleVisitor for Norm<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(p.id) {
                self.sq += g.powi_scalar(2).sum().into_scalar::<f32>() as f64;
            }
        }
    }
    struct Scale<'a> {
        grads: &'a mut GradientsParams,
        factor: f64,
    }
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.remove::<D>(p.id) {
                self.grads.register::<D>(p.id, g * self.factor);
            }
        }
    }
    let mut n = Norm { grads, sq: 0.0 };
    module.visit(&mut n);
    let norm = n.sq.sqrt();
    if norm > max_norm {
        let mut s = Scale { grads, factor: max_norm / (norm + 1e-6) };
        module.visit(&mut s);
    }
    norm
}

pub(crate) fn ema_update(ema: &mut StateDict, current: &StateDict, decay: f64) {
    for (k, cur) in &current.entries {
        match ema.entries.get_mut(k) {
            Some(e) if e.values.len() == cur.values.len() && !cur.integer => {
                for (a, b) in e.values.iter_mut().zip(&cur.values) {
                    *a = (decay * *a as f64 + (1.0 - decay) * *b as f64) as f32;
                }
            }
            _ => {
                ema.entries.insert(k.clone(), cur.clone());
            }
        }
    }
}
