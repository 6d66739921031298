//! Inference: an MLP on plain `f32` buffers, no autograd and no allocation per call.

use imitate_config::{Activation, PolicyKind};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::meta::{ActionScale, Normaliser, PolicyMeta};

/// How a policy turns its distribution into an action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActMode {
    /// The most likely action (the Gaussian mean): evaluation.
    Deterministic,
    /// A sample from the policy's distribution: exploration in DAgger rollouts.
    Sample,
}

/// One dense layer, weights `[out, in]` row-major (the PyTorch / candle layout).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Dense {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub inputs: usize,
    pub outputs: usize,
}

impl Dense {
    fn forward(&self, x: &[f32], n: usize, out: &mut [f32]) {
        for r in 0..n {
            let xr = &x[r * self.inputs..(r + 1) * self.inputs];
            let or = &mut out[r * self.outputs..(r + 1) * self.outputs];
            for (o, (w, b)) in or
                .iter_mut()
                .zip(self.weight.chunks_exact(self.inputs).zip(&self.bias))
            {
                *o = b + dot(w, xr);
            }
        }
    }
}

/// A dot product written so the compiler vectorises it (8 independent accumulators).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// A policy ready to act: metadata, normaliser, layers, and scratch space.
#[derive(Debug, Clone)]
pub struct Policy {
    pub meta: PolicyMeta,
    pub normaliser: Normaliser,
    pub(crate) layers: Vec<Dense>,
    /// Learned log standard deviation (Gaussian only), in network units.
    pub(crate) log_std: Vec<f32>,
    pub(crate) scale: ActionScale,
    scratch: [Vec<f32>; 2],
}

impl Policy {
    pub(crate) fn from_parts(
        meta: PolicyMeta,
        normaliser: Normaliser,
        layers: Vec<Dense>,
        log_std: Vec<f32>,
    ) -> Self {
        let scale = ActionScale::new(&meta.action_low, &meta.action_high);
        Self {
            meta,
            normaliser,
            layers,
            log_std,
            scale,
            scratch: [Vec::new(), Vec::new()],
        }
    }

    /// Standard deviation per action dimension in env units (zero for deterministic).
    pub fn action_std(&self) -> Vec<f32> {
        match self.meta.kind {
            PolicyKind::Gaussian => self
                .log_std
                .iter()
                .zip(&self.scale.half)
                .map(|(l, h)| l.max(self.meta.min_log_std).exp() * h)
                .collect(),
            PolicyKind::Deterministic => vec![0.0; self.meta.act_dim],
        }
    }

    /// Acts on `n = obs.len() / obs_dim` observations, writing `[n * act_dim]` env actions.
    pub fn act(&mut self, obs: &[f32], actions: &mut [f32], mode: ActMode, rng: &mut impl Rng) {
        let n = obs.len() / self.meta.obs_dim;
        self.mean_unit(obs, n, actions);
        if mode == ActMode::Sample && self.meta.kind == PolicyKind::Gaussian {
            let ad = self.meta.act_dim;
            for row in actions[..n * ad].chunks_exact_mut(ad) {
                for (a, l) in row.iter_mut().zip(&self.log_std) {
                    let z: f32 = rng.sample(StandardNormal);
                    *a += l.max(self.meta.min_log_std).exp() * z;
                }
            }
        }
        self.scale.from_unit(&mut actions[..n * self.meta.act_dim]);
    }

    /// Adds the Gaussian's exploration noise to one row of deterministic env actions, so
    /// each env slot can draw from its own seeded RNG. No-op for deterministic policies.
    pub fn add_noise(&self, action: &mut [f32], rng: &mut impl Rng) {
        if self.meta.kind != PolicyKind::Gaussian {
            return;
        }
        for ((a, l), h) in action.iter_mut().zip(&self.log_std).zip(&self.scale.half) {
            let z: f32 = rng.sample(StandardNormal);
            *a += h * l.max(self.meta.min_log_std).exp() * z;
        }
    }

    /// Network output (the mean, in [-1, 1] units) for `n` observations.
    fn mean_unit(&mut self, obs: &[f32], n: usize, out: &mut [f32]) {
        let widest = self.layers.iter().map(|l| l.outputs).max().unwrap_or(0);
        let need = n * widest.max(self.meta.obs_dim);
        let [a, b] = &mut self.scratch;
        if a.len() < need {
            a.resize(need, 0.0);
            b.resize(need, 0.0);
        }
        self.normaliser.apply(
            &obs[..n * self.meta.obs_dim],
            &mut a[..n * self.meta.obs_dim],
        );
        let last = self.layers.len() - 1;
        let (mut src, mut dst) = (a, b);
        for (i, layer) in self.layers.iter().enumerate() {
            if i == last {
                layer.forward(src, n, &mut out[..n * layer.outputs]);
            } else {
                layer.forward(src, n, dst);
                activate(self.meta.activation, &mut dst[..n * layer.outputs]);
                std::mem::swap(&mut src, &mut dst);
            }
        }
    }
}

pub(crate) fn activate(act: Activation, xs: &mut [f32]) {
    match act {
        Activation::Tanh => xs.iter_mut().for_each(|x| *x = fast_tanh(*x)),
        Activation::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
    }
}

/// tanh as a rational function (odd degree-13 over even degree-6 polynomial, the
/// classic minimax fit used by Eigen and XLA), clamped where tanh rounds to +-1 in f32.
/// Branch-free, so loops over it vectorise; within 5e-7 of `f32::tanh` (tested), about
/// ten times cheaper than the libm call that dominated small-MLP steps.
#[inline]
pub fn fast_tanh(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_672e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525e-3;
    const B2: f32 = 2.268_434_6e-3;
    const B4: f32 = 1.185_347e-4;
    const B6: f32 = 1.198_258_4e-6;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let p = x2 * (x2 * (x2 * (x2 * (x2 * (x2 * A13 + A11) + A9) + A7) + A5) + A3) + A1;
    let q = x2 * (x2 * (x2 * B6 + B4) + B2) + B0;
    x * p / q
}
