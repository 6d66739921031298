//! A hand-written MLP training step: forward, loss, backward and Adam on flat `f32`
//! buffers, with the matrix products done by `gemm` (the kernel crate candle itself uses).
//!
//! Why: candle's per-operation overhead (a tensor allocation per op, ~40 ops per step)
//! and its ~20 ns `tanh` cost more than the arithmetic for the small MLPs of imitation
//! learning; this path does the same mathematics with no allocation per step, and a test
//! checks that its losses match the candle path's step for step.

use std::sync::Arc;

use gemm::{Parallelism, gemm};
use imitate_config::{Activation, PolicyKind};

use crate::meta::{MAX_LOG_STD, PolicyMeta};
use crate::mlp::{Dense, activate};

/// Columns of a [`Loss::PpoClip`] target row after the action.
pub(crate) const PPO_TARGET_EXTRA: usize = 4;

/// What the network's output is trained against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Loss {
    /// Diagonal Gaussian NLL with the learned, state-independent log-std.
    Gaussian,
    /// Mean squared error (summed over output dimensions).
    Mse,
    /// Softmax cross-entropy; targets are class indices stored as `f32`, one per row.
    CrossEntropy,
    /// PPO's clipped surrogate for the Gaussian policy (learned, state-independent
    /// log-std), minus `entropy` times the policy's entropy, plus behaviour-cloning rows.
    /// Target rows are [`PPO_TARGET_EXTRA`] + act_dim wide:
    /// `[action (act_dim), old log-probability, advantage, weight, bc]`. A PPO row
    /// (`bc = 0`) adds `-weight min(r A, clip(r, 1 - clip, 1 + clip) A)` with
    /// `r = exp(log p(a) - old)`; a BC row (`bc = 1`) adds `-weight log p(a)`, its action
    /// being the demonstration's. The caller sets the weights (1 / PPO rows, lambda / BC
    /// rows), so the loss is the same however a batch is split over threads.
    PpoClip { clip: f32, entropy: f32 },
    /// PPO's clipped value loss for a one-output value network (CleanRL's): target rows
    /// `[return, old value]`, per row `coef 0.5 max((v - R)^2, (v_old + clip(v - v_old,
    /// -clip, clip) - R)^2)`, averaged over the batch; `clip <= 0` is the plain
    /// `coef 0.5 (v - R)^2`.
    ValueClip { clip: f32, coef: f32 },
}

impl Loss {
    /// Whether the loss trains the state-independent log-std after the layers.
    fn has_log_std(&self) -> bool {
        matches!(self, Loss::Gaussian | Loss::PpoClip { .. })
    }

    pub fn of(kind: PolicyKind) -> Self {
        match kind {
            PolicyKind::Gaussian => Loss::Gaussian,
            PolicyKind::Deterministic | PolicyKind::Diffusion => Loss::Mse,
            PolicyKind::Autoregressive => Loss::CrossEntropy,
        }
    }
}

/// What every part of a batch needs to know about the network's shape.
#[derive(Clone)]
pub(crate) struct Layout {
    dims: Vec<usize>,
    activation: Activation,
    kind: Loss,
    min_log_std: f32,
    /// `(weight offset, bias offset)` per layer inside the parameters.
    offsets: Vec<(usize, usize)>,
    pub(crate) log_std_at: usize,
}

impl Layout {
    /// The layer widths, input first.
    pub(crate) fn dims(&self) -> &[usize] {
        &self.dims
    }
}

/// One part of a batch's forward and backward buffers, and the gradient of that part.
#[derive(Clone, Default)]
struct Scratch {
    /// Layer outputs for the part: `acts[0]` is the input.
    acts: Vec<Vec<f32>>,
    delta: Vec<f32>,
    delta_prev: Vec<f32>,
    /// Per-dimension scratch of the Gaussian loss.
    stats: Vec<f32>,
    /// The part's gradient (part 0 writes the network's own `grads` instead).
    grads: Vec<f32>,
}

/// Parameters, gradients and Adam moments of one MLP, plus per-batch scratch.
///
/// With [`NativeMlp::set_threads`] above 1 a batch is cut into that many contiguous parts
/// of rows, each part's forward and backward run on its own thread (rayon's pool), and the
/// parts' gradients are summed in part order before Adam. Every term of the loss is
/// scaled by the whole batch, so the sum is the batch's gradient: the same mathematics as
/// one thread, with float sums grouped per part (deterministic for a thread count).
#[derive(Clone)]
pub(crate) struct NativeMlp {
    pub(crate) layout: Layout,
    pub params: Vec<f32>,
    grads: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
    /// One per part; `scratch[0]` is the calling thread's.
    scratch: Vec<Scratch>,
    threads: usize,
    /// The threads parts run on (their own pool: the process's global one may be sized
    /// for something else).
    pool: Option<Arc<rayon::ThreadPool>>,
    /// Adam's epsilon (1e-8, PyTorch's default; PPO uses 1e-5).
    adam_eps: f32,
    /// Rescale the gradient to this global L2 norm when it is longer (PPO: 0.5).
    max_grad_norm: Option<f32>,
}

/// Rows of a part below which a batch is not split further (a thread's start costs more
/// than the arithmetic of a few rows).
const MIN_ROWS_PER_PART: usize = 32;

impl NativeMlp {
    /// Its parameters, Adam moments and step count.
    pub(crate) fn state(&self) -> crate::state::NetState {
        crate::state::NetState {
            params: self.params.clone(),
            m: self.m.clone(),
            v: self.v.clone(),
            t: self.t,
        }
    }

    /// Takes `s` as its state; false (and nothing changed) if its sizes differ.
    pub(crate) fn restore(&mut self, s: &crate::state::NetState) -> bool {
        let n = self.params.len();
        if s.params.len() != n || s.m.len() != n || s.v.len() != n {
            return false;
        }
        self.params.copy_from_slice(&s.params);
        self.m.copy_from_slice(&s.m);
        self.v.copy_from_slice(&s.v);
        self.t = s.t;
        true
    }

    /// From initial parameters laid out as `Dense` layers plus the log-std (Gaussian only).
    pub fn new(meta: &PolicyMeta, loss: Loss, layers: &[Dense], log_std: &[f32]) -> Self {
        let mut dims = vec![layers[0].inputs];
        dims.extend(layers.iter().map(|l| l.outputs));
        let mut params = Vec::new();
        let mut offsets = Vec::new();
        for l in layers {
            let w = params.len();
            params.extend_from_slice(&l.weight);
            let b = params.len();
            params.extend_from_slice(&l.bias);
            offsets.push((w, b));
        }
        let log_std_at = params.len();
        params.extend_from_slice(log_std);
        let n = params.len();
        let scratch = Scratch {
            acts: vec![Vec::new(); dims.len()],
            ..Default::default()
        };
        Self {
            layout: Layout {
                dims,
                activation: meta.activation,
                kind: loss,
                min_log_std: meta.min_log_std,
                offsets,
                log_std_at,
            },
            params,
            grads: vec![0.0; n],
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
            scratch: vec![scratch],
            threads: 1,
            pool: None,
            adam_eps: 1e-8,
            max_grad_norm: None,
        }
    }

    /// Adam's epsilon and the global gradient-norm clip (PPO's 1e-5 and 0.5).
    pub fn set_optimiser(&mut self, adam_eps: f32, max_grad_norm: Option<f32>) {
        self.adam_eps = adam_eps;
        self.max_grad_norm = max_grad_norm;
    }

    /// Splits each batch over the threads of `pool` (see the type's documentation); `None`
    /// runs on the calling thread alone.
    pub fn set_pool(&mut self, pool: Option<Arc<rayon::ThreadPool>>) {
        self.threads = pool.as_ref().map_or(1, |p| p.current_num_threads().max(1));
        self.pool = pool;
        let template = Scratch {
            acts: vec![Vec::new(); self.layout.dims.len()],
            ..Default::default()
        };
        self.scratch.resize(self.threads, template);
    }

    /// The current weights as inference layers and log-std.
    pub fn export(&self) -> (Vec<Dense>, Vec<f32>) {
        self.export_with(&self.params)
    }

    /// Inference layers from another parameter vector of this layout (e.g. an EMA).
    pub fn export_with(&self, params: &[f32]) -> (Vec<Dense>, Vec<f32>) {
        let l = &self.layout;
        let layers = l
            .offsets
            .iter()
            .zip(l.dims.windows(2))
            .map(|(&(w, b), d)| Dense {
                weight: params[w..w + d[0] * d[1]].to_vec(),
                bias: params[b..b + d[1]].to_vec(),
                inputs: d[0],
                outputs: d[1],
            })
            .collect();
        (layers, params[l.log_std_at..].to_vec())
    }

    /// The network's outputs for a batch (what the loss is computed on).
    pub fn forward(&mut self, x: &[f32], batch: usize) -> &[f32] {
        let s = &mut self.scratch[0];
        self.layout.forward(&self.params, s, x, batch);
        &s.acts[self.layout.dims.len() - 1]
    }

    /// Mean loss on a batch without changing anything.
    pub fn loss(&mut self, x: &[f32], y: &[f32], batch: usize) -> f32 {
        let s = &mut self.scratch[0];
        self.layout.forward(&self.params, s, x, batch);
        let mut g = std::mem::take(&mut s.grads);
        g.resize(self.params.len(), 0.0);
        let loss = self
            .layout
            .loss_and_output_grad(&self.params, s, &mut g, y, batch, batch);
        s.grads = g;
        loss
    }

    /// One Adam step on a batch; returns the loss before the step.
    pub fn step(&mut self, x: &[f32], y: &[f32], batch: usize, lr: f32) -> f32 {
        let loss = self.backward(x, y, batch);
        self.adam(lr);
        loss
    }

    /// The loss of a batch and its gradient w.r.t. every parameter, into `self.grads`.
    fn backward(&mut self, x: &[f32], y: &[f32], batch: usize) -> f32 {
        let parts = self.threads.min(batch / MIN_ROWS_PER_PART).max(1);
        let (xw, yw) = (x.len() / batch.max(1), y.len() / batch.max(1));
        let pool = match &self.pool {
            Some(pool) if parts > 1 => pool.clone(),
            _ => {
                let grads = &mut self.grads;
                return self.layout.backward(
                    &self.params,
                    &mut self.scratch[0],
                    grads,
                    x,
                    y,
                    batch,
                    batch,
                );
            }
        };
        // Part p holds rows [p * batch / parts, (p + 1) * batch / parts): never empty, since
        // parts <= batch / MIN_ROWS_PER_PART.
        let bound = |p: usize| p * batch / parts;
        let (layout, params) = (&self.layout, &self.params);
        let n = params.len();
        let (first, rest) = self.scratch[..parts].split_at_mut(1);
        let grads = &mut self.grads;
        let mut losses = vec![0.0f32; parts];
        let (loss0, rest_losses) = losses.split_at_mut(1);
        pool.scope(|scope| {
            for (i, (s, loss)) in rest.iter_mut().zip(rest_losses.iter_mut()).enumerate() {
                let p = i + 1;
                let (lo, hi) = (bound(p), bound(p + 1));
                scope.spawn(move |_| {
                    let mut g = std::mem::take(&mut s.grads);
                    g.resize(n, 0.0);
                    *loss = layout.backward(
                        params,
                        s,
                        &mut g,
                        &x[lo * xw..hi * xw],
                        &y[lo * yw..hi * yw],
                        hi - lo,
                        batch,
                    );
                    s.grads = g;
                });
            }
            let hi = bound(1);
            loss0[0] = layout.backward(
                params,
                &mut first[0],
                grads,
                &x[..hi * xw],
                &y[..hi * yw],
                hi,
                batch,
            );
        });
        for s in &self.scratch[1..parts] {
            self.grads
                .iter_mut()
                .zip(&s.grads)
                .for_each(|(g, p)| *g += p);
        }
        losses.iter().sum()
    }

    fn adam(&mut self, lr: f32) {
        const B1: f32 = 0.9;
        const B2: f32 = 0.999;
        let eps = self.adam_eps;
        self.t += 1;
        let c1 = 1.0 / (1.0 - B1.powi(self.t));
        let c2 = 1.0 / (1.0 - B2.powi(self.t));
        self.clip_gradient();
        let l = &self.layout;
        let n = if l.kind.has_log_std() {
            self.params.len()
        } else {
            l.log_std_at
        };
        for i in 0..n {
            let g = self.grads[i];
            let m = B1 * self.m[i] + (1.0 - B1) * g;
            let v = B2 * self.v[i] + (1.0 - B2) * g * g;
            self.m[i] = m;
            self.v[i] = v;
            self.params[i] -= lr * (m * c1) / ((v * c2).sqrt() + eps);
        }
        if l.kind.has_log_std() {
            // Projected: the raw log-std never leaves [min, max], so it is never past its
            // clamp, where its gradient would be zero for good.
            for p in &mut self.params[l.log_std_at..] {
                *p = p.clamp(l.min_log_std, MAX_LOG_STD);
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    lhs: &[f32],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[f32],
    rhs_rs: usize,
    rhs_cs: usize,
    parallelism: Parallelism,
) {
    assert!(dst.len() >= m * n);
    assert!(m == 0 || k == 0 || lhs.len() > (m - 1) * lhs_rs + (k - 1) * lhs_cs);
    assert!(k == 0 || n == 0 || rhs.len() > (k - 1) * rhs_rs + (n - 1) * rhs_cs);
    // SAFETY: the asserts above keep every index gemm touches inside the three slices;
    // dst does not alias lhs or rhs (a &mut and two & borrows).
    unsafe {
        gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

impl NativeMlp {
    /// Rescales the trained gradient to `max_grad_norm` when its global L2 norm is longer.
    fn clip_gradient(&mut self) {
        let Some(max) = self.max_grad_norm else {
            return;
        };
        let n = if self.layout.kind.has_log_std() {
            self.grads.len()
        } else {
            self.layout.log_std_at
        };
        let norm = self.grads[..n]
            .iter()
            .map(|g| (g * g) as f64)
            .sum::<f64>()
            .sqrt() as f32;
        if norm > max {
            let scale = max / norm;
            self.grads[..n].iter_mut().for_each(|g| *g *= scale);
        }
    }
}

impl Layout {
    fn forward(&self, params: &[f32], s: &mut Scratch, x: &[f32], rows: usize) {
        let last = self.dims.len() - 2;
        s.acts[0].clear();
        s.acts[0].extend_from_slice(x);
        for l in 0..=last {
            let (din, dout) = (self.dims[l], self.dims[l + 1]);
            let (w, b) = self.offsets[l];
            let (done, rest) = s.acts.split_at_mut(l + 1);
            let out = &mut rest[0];
            out.resize(rows * dout, 0.0);
            // Z[B, out] = H[B, in] * W^T; W is [out, in] row-major.
            matmul(
                rows,
                dout,
                din,
                out,
                false,
                &done[l],
                din,
                1,
                &params[w..w + din * dout],
                1,
                din,
                Parallelism::None,
            );
            let bias = &params[b..b + dout];
            for row in out.chunks_exact_mut(dout) {
                row.iter_mut().zip(bias).for_each(|(o, b)| *o += b);
            }
            if l != last {
                activate(crate::kernel::kernel(), self.activation, out);
            }
        }
    }

    /// Loss of the current forward pass over a part of `rows` rows of a batch of `batch`,
    /// and its gradient w.r.t. the output into `s.delta` (and, for the Gaussian, w.r.t. the
    /// log-std into `grads`). Every term is scaled so that the parts of a batch sum to the
    /// batch's mean loss and its gradient.
    fn loss_and_output_grad(
        &self,
        params: &[f32],
        s: &mut Scratch,
        grads: &mut [f32],
        y: &[f32],
        rows: usize,
        batch: usize,
    ) -> f32 {
        let ad = *self.dims.last().unwrap_or(&0);
        let mu = &s.acts[self.dims.len() - 1];
        s.delta.resize(rows * ad, 0.0);
        let inv_b = 1.0 / batch as f32;
        // The share of the batch-level terms (the Gaussian's log-std) this part carries.
        let share = rows as f32 * inv_b;
        let delta = &mut s.delta;
        let log_std = || LogStd {
            raw: &params[self.log_std_at..self.log_std_at + ad],
            min: self.min_log_std,
        };
        let at = self.log_std_at;
        match self.kind {
            Loss::CrossEntropy => cross_entropy(delta, mu, y, ad, inv_b),
            Loss::Gaussian => gaussian_nll(
                delta,
                &mut s.stats,
                &mut grads[at..at + ad],
                (mu, y),
                log_std(),
                (inv_b, share),
            ),
            Loss::PpoClip { clip, entropy } => ppo_clip(
                delta,
                &mut s.stats,
                &mut grads[at..at + ad],
                (mu, y),
                log_std(),
                (clip, entropy),
                share,
            ),
            Loss::ValueClip { clip, coef } => value_clip(delta, mu, y, (clip, coef), inv_b),
            Loss::Mse => mse(delta, mu, y, ad, inv_b),
        }
    }

    /// The loss of a part of `rows` rows of a batch of `batch` and its gradient w.r.t.
    /// every parameter, into `grads`.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        params: &[f32],
        s: &mut Scratch,
        grads: &mut [f32],
        x: &[f32],
        y: &[f32],
        rows: usize,
        batch: usize,
    ) -> f32 {
        self.forward(params, s, x, rows);
        let loss = self.loss_and_output_grad(params, s, grads, y, rows, batch);
        let last = self.dims.len() - 2;
        for l in (0..=last).rev() {
            let (din, dout) = (self.dims[l], self.dims[l + 1]);
            let (w, b) = self.offsets[l];
            // dW[out, in] = delta^T[out, B] * H[B, in]
            matmul(
                dout,
                din,
                rows,
                &mut grads[w..w + din * dout],
                false,
                &s.delta,
                1,
                dout,
                &s.acts[l],
                din,
                1,
                Parallelism::None,
            );
            let db = &mut grads[b..b + dout];
            db.iter_mut().for_each(|g| *g = 0.0);
            for row in s.delta.chunks_exact(dout) {
                db.iter_mut().zip(row).for_each(|(g, d)| *g += d);
            }
            if l > 0 {
                // dH[B, in] = delta[B, out] * W[out, in], then through the activation.
                s.delta_prev.resize(rows * din, 0.0);
                matmul(
                    rows,
                    din,
                    dout,
                    &mut s.delta_prev,
                    false,
                    &s.delta,
                    dout,
                    1,
                    &params[w..w + din * dout],
                    din,
                    1,
                    Parallelism::None,
                );
                let h = &s.acts[l];
                match self.activation {
                    Activation::Tanh => s
                        .delta_prev
                        .iter_mut()
                        .zip(h)
                        .for_each(|(d, h)| *d *= 1.0 - h * h),
                    Activation::Relu => s
                        .delta_prev
                        .iter_mut()
                        .zip(h)
                        .for_each(|(d, h)| *d = if *h > 0.0 { *d } else { 0.0 }),
                }
                std::mem::swap(&mut s.delta, &mut s.delta_prev);
            }
        }
        loss
    }
}

/// The raw log-std parameters of a Gaussian head and their lower bound.
struct LogStd<'a> {
    raw: &'a [f32],
    min: f32,
}

impl LogStd<'_> {
    /// `stats` as three slices of one per action dimension: the clamped log-std, `exp(k *
    /// log-std)` (k = -2: the inverse variance, -1: the inverse std), and zeros to sum
    /// into.
    fn split<'s>(&self, stats: &'s mut Vec<f32>, k: f32) -> (&'s [f32], &'s [f32], &'s mut [f32]) {
        let ad = self.raw.len();
        stats.resize(3 * ad, 0.0);
        let (ls, rest) = stats.split_at_mut(ad);
        let (scaled, sums) = rest.split_at_mut(ad);
        for ((l, e), r) in ls.iter_mut().zip(scaled.iter_mut()).zip(self.raw) {
            *l = r.clamp(self.min, MAX_LOG_STD);
            *e = (k * *l).exp();
        }
        sums.iter_mut().for_each(|x| *x = 0.0);
        (ls, scaled, sums)
    }
}

/// Cross-entropy of the logits `mu` (`ad` per row) against the bins `y`; the gradient
/// into `delta`.
fn cross_entropy(delta: &mut [f32], mu: &[f32], y: &[f32], ad: usize, inv_b: f32) -> f32 {
    let mut nll = 0.0f64;
    for ((d, z), t) in delta.chunks_exact_mut(ad).zip(mu.chunks_exact(ad)).zip(y) {
        let target = *t as usize;
        let max = z.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
        let mut sum = 0.0f32;
        for (di, &zi) in d.iter_mut().zip(z) {
            *di = (zi - max).exp();
            sum += *di;
        }
        nll += (sum.ln() - (z[target] - max)) as f64;
        for di in d.iter_mut() {
            *di = *di / sum * inv_b;
        }
        d[target] -= inv_b;
    }
    nll as f32 * inv_b
}

/// The Gaussian negative log-likelihood of the targets `y` under means `mu` and the
/// log-std; the gradient w.r.t. the means into `delta`, w.r.t. the log-std into
/// `log_std_grads` (`stats`: scratch).
fn gaussian_nll(
    delta: &mut [f32],
    stats: &mut Vec<f32>,
    log_std_grads: &mut [f32],
    (mu, y): (&[f32], &[f32]),
    log_std: LogStd,
    (inv_b, share): (f32, f32),
) -> f32 {
    let ad = log_std.raw.len();
    // [clamped log-std | inverse variance | per-dimension sum of z^2], reused.
    let (ls, inv_var, per_dim) = log_std.split(stats, -2.0);
    let mut quad = 0.0f64;
    for ((d, m), t) in delta
        .chunks_exact_mut(ad)
        .zip(mu.chunks_exact(ad))
        .zip(y.chunks_exact(ad))
    {
        for j in 0..ad {
            let e = m[j] - t[j];
            let z2 = e * e * inv_var[j];
            quad += z2 as f64;
            per_dim[j] += z2;
            d[j] = e * inv_var[j] * inv_b;
        }
    }
    // The raw log-std is kept inside its bounds by projection after every step (`adam`),
    // so the clamp above is the identity in training and this is the true gradient even
    // at a bound: a log-std at its lower bound comes back up as soon as the data want a
    // wider policy.
    for (g, p) in log_std_grads.iter_mut().zip(per_dim.iter()) {
        *g = share - p * inv_b;
    }
    let half_ln_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln() * ad as f32;
    (0.5 * quad as f32 * inv_b) + (ls.iter().sum::<f32>() + half_ln_2pi) * share
}

/// PPO's clipped surrogate (rows with `bc != 0` the joint loss's weighted log-likelihood)
/// minus the entropy bonus; the gradients as [`gaussian_nll`]'s.
fn ppo_clip(
    delta: &mut [f32],
    stats: &mut Vec<f32>,
    log_std_grads: &mut [f32],
    (mu, y): (&[f32], &[f32]),
    log_std: LogStd,
    (clip, entropy): (f32, f32),
    share: f32,
) -> f32 {
    let ad = log_std.raw.len();
    // [clamped log-std | 1 / std | per-dimension log-std gradient], reused.
    let (ls, inv_std, g_ls) = log_std.split(stats, -1.0);
    let half_ln_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
    let ls_sum: f32 = ls.iter().sum();
    let mut surrogate = 0.0f64;
    for ((d, m), t) in delta
        .chunks_exact_mut(ad)
        .zip(mu.chunks_exact(ad))
        .zip(y.chunks_exact(ad + PPO_TARGET_EXTRA))
    {
        let (a, old, adv, w, bc) = (&t[..ad], t[ad], t[ad + 1], t[ad + 2], t[ad + 3]);
        // The actors' order of operations, so a ratio of the same numbers is 1.
        let logp = crate::meta::gaussian_log_prob(a.iter().copied(), m, ls.iter().copied());
        // The row's loss and its derivative by log p(a).
        let (loss, g) = if bc != 0.0 {
            (-w * logp, -w)
        } else {
            let ratio = (logp - old).exp();
            let unclipped = ratio * adv;
            let clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * adv;
            // d(-min)/d log p: the unclipped term's when it is the smaller one, else zero
            // (the clipped term does not depend on the parameters).
            if unclipped <= clipped {
                (-w * unclipped, -w * unclipped)
            } else {
                (-w * clipped, 0.0)
            }
        };
        surrogate += loss as f64;
        for j in 0..ad {
            let z = (a[j] - m[j]) * inv_std[j];
            // d log p / d mu = z / std; d log p / d log-std = z^2 - 1.
            d[j] = g * z * inv_std[j];
            g_ls[j] += g * (z * z - 1.0);
        }
    }
    // The entropy, sum(log-std) + const per dimension, is a batch-level term.
    for (gr, g) in log_std_grads.iter_mut().zip(g_ls.iter()) {
        *gr = g - entropy * share;
    }
    let ent = ls_sum + ad as f32 * (0.5 + half_ln_2pi);
    surrogate as f32 - entropy * ent * share
}

/// PPO's clipped value loss of the values `mu` against (return, old value) pairs `y`.
fn value_clip(
    delta: &mut [f32],
    mu: &[f32],
    y: &[f32],
    (clip, coef): (f32, f32),
    inv_b: f32,
) -> f32 {
    let mut total = 0.0f64;
    for ((d, v), t) in delta.iter_mut().zip(mu.iter()).zip(y.chunks_exact(2)) {
        let (ret, old) = (t[0], t[1]);
        let unclipped = v - ret;
        let moved = (v - old).clamp(-clip, clip);
        let clipped = old + moved - ret;
        // The larger of the two; the clipped one depends on v only inside the clip range.
        let (e, grad) = if clip <= 0.0 || unclipped * unclipped >= clipped * clipped {
            (unclipped, unclipped)
        } else if (v - old).abs() < clip {
            (clipped, clipped)
        } else {
            (clipped, 0.0)
        };
        total += 0.5 * (e * e) as f64;
        *d = coef * grad * inv_b;
    }
    coef * total as f32 * inv_b
}

/// Mean squared error of `mu` against `y`.
fn mse(delta: &mut [f32], mu: &[f32], y: &[f32], ad: usize, inv_b: f32) -> f32 {
    let mut sq = 0.0f64;
    for ((d, m), t) in delta
        .chunks_exact_mut(ad)
        .zip(mu.chunks_exact(ad))
        .zip(y.chunks_exact(ad))
    {
        for j in 0..ad {
            let e = m[j] - t[j];
            sq += (e * e) as f64;
            d[j] = 2.0 * e * inv_b;
        }
    }
    sq as f32 * inv_b
}

#[cfg(test)]
pub(crate) mod tests {
    //! Finite-difference checks of every loss's gradient.

    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn net(kind: Loss, dims: &[usize], log_std: &[f32]) -> NativeMlp {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let layers: Vec<Dense> = dims
            .windows(2)
            .map(|w| Dense {
                weight: (0..w[0] * w[1])
                    .map(|_| rng.random_range(-0.8..0.8))
                    .collect(),
                bias: (0..w[1]).map(|_| rng.random_range(-0.3..0.3)).collect(),
                inputs: w[0],
                outputs: w[1],
            })
            .collect();
        let meta = PolicyMeta {
            format_version: crate::FORMAT_VERSION,
            env_id: "test".into(),
            obs_dim: dims[0],
            act_dim: *dims.last().unwrap(),
            kind: PolicyKind::Gaussian,
            hidden: dims[1..dims.len() - 1].to_vec(),
            activation: Activation::Tanh,
            min_log_std: -2.0,
            action_low: vec![-1.0; *dims.last().unwrap()],
            action_high: vec![1.0; *dims.last().unwrap()],
            weights_version: 0,
            round: 0,
            bins: 0,
            diffusion: None,
        };
        NativeMlp::new(&meta, kind, &layers, log_std)
    }

    /// Central differences (in f64 around the f32 loss) against `backward`, on every
    /// parameter; `one_sided` lists parameters checked from above only (at a bound).
    pub(crate) fn check(mut n: NativeMlp, x: &[f32], y: &[f32], batch: usize, one_sided: &[usize]) {
        n.backward(x, y, batch);
        let analytic = n.grads.clone();
        let count = if n.layout.kind.has_log_std() {
            n.params.len()
        } else {
            n.layout.log_std_at
        };
        let h = 1e-2f32;
        let mut worst = 0.0f32;
        for (i, &grad) in analytic.iter().enumerate().take(count) {
            let p = n.params[i];
            n.params[i] = p + h;
            let up = n.loss(x, y, batch);
            let fd = if one_sided.contains(&i) {
                n.params[i] = p;
                (up - n.loss(x, y, batch)) / h
            } else {
                n.params[i] = p - h;
                (up - n.loss(x, y, batch)) / (2.0 * h)
            };
            n.params[i] = p;
            let err = (fd - grad).abs() / (1e-2 + fd.abs().max(grad.abs()));
            worst = worst.max(err);
            assert!(
                err < 3e-2,
                "{:?}: parameter {i}: finite difference {fd}, backward {grad}",
                n.layout.kind
            );
        }
        assert!(worst.is_finite());
    }

    fn batch(rows: usize, width: usize, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..rows * width)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect()
    }

    #[test]
    fn mse_gradient_matches_finite_differences() {
        let (x, y) = (batch(6, 3, 1), batch(6, 2, 2));
        check(net(Loss::Mse, &[3, 5, 4, 2], &[]), &x, &y, 6, &[]);
    }

    #[test]
    fn gaussian_nll_gradient_matches_finite_differences_inside_and_at_the_bound() {
        let (x, y) = (batch(6, 3, 3), batch(6, 2, 4));
        check(
            net(Loss::Gaussian, &[3, 5, 2], &[-0.3, 0.4]),
            &x,
            &y,
            6,
            &[],
        );
        // The first log-std at its lower bound (-2): the loss is smooth from above, and the
        // gradient there is the one-sided derivative, not zero.
        let at = net(Loss::Gaussian, &[3, 5, 2], &[-2.0, 0.4]);
        let first_log_std = at.layout.log_std_at;
        check(at, &x, &y, 6, &[first_log_std]);
    }

    #[test]
    fn cross_entropy_gradient_matches_finite_differences() {
        let x = batch(6, 4, 5);
        let y: Vec<f32> = [0, 3, 1, 2, 3, 0].iter().map(|&c| c as f32).collect();
        check(net(Loss::CrossEntropy, &[4, 6, 4], &[]), &x, &y, 6, &[]);
    }

    /// A log-std pushed to its lower bound by data with no spread rises again as soon as
    /// the data spread: the bound does not freeze it.
    #[test]
    fn a_log_std_at_its_bound_comes_back() {
        let mut n = net(Loss::Gaussian, &[3, 4, 2], &[0.0, 0.0]);
        let x = batch(32, 3, 6);
        // Targets the mean can match exactly: the NLL wants the smallest std.
        let exact = n.forward(&x, 32).to_vec();
        for _ in 0..3000 {
            n.step(&x, &exact, 32, 1e-2);
        }
        let at = n.layout.log_std_at;
        assert_eq!(n.params[at], -2.0, "the log-std reached its bound");
        // Now targets with a spread of about 1: the NLL wants log-std near 0.
        let wide: Vec<f32> = exact
            .iter()
            .zip(batch(32, 2, 7))
            .map(|(m, e)| m + 2.0 * e)
            .collect();
        for _ in 0..200 {
            n.step(&x, &wide, 32, 1e-2);
        }
        assert!(n.params[at] > -1.0, "log-std stuck at {}", n.params[at]);
    }

    /// A batch split over threads has the loss and gradient of the whole batch on one.
    #[test]
    fn a_batch_split_over_threads_has_the_whole_batch_gradient() {
        let x = batch(100, 3, 21);
        for (kind, out) in [(Loss::Gaussian, 2), (Loss::Mse, 2), (Loss::CrossEntropy, 4)] {
            let y: Vec<f32> = match kind {
                Loss::CrossEntropy => (0..100).map(|i| (i % 4) as f32).collect(),
                _ => batch(100, 2, 22),
            };
            let log_std: &[f32] = if kind == Loss::Gaussian {
                &[-0.3, 0.2]
            } else {
                &[]
            };
            let mut one = net(kind, &[3, 8, 8, out], log_std);
            let mut split = one.clone();
            split.set_pool(Some(Arc::new(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(3)
                    .build()
                    .unwrap(),
            )));
            let (l1, l3) = (one.backward(&x, &y, 100), split.backward(&x, &y, 100));
            assert!(
                (l1 - l3).abs() <= 1e-5 * l1.abs().max(1.0),
                "{kind:?}: {l1} vs {l3}"
            );
            for (a, b) in one.grads.iter().zip(&split.grads) {
                assert!(
                    (a - b).abs() <= 1e-5 * a.abs().max(1e-2),
                    "{kind:?}: {a} vs {b}"
                );
            }
        }
    }

    /// PPO's clipped surrogate has the gradient finite differences give, for rows inside
    /// the clip range, rows clipped above and below, and both signs of the advantage.
    #[test]
    fn ppo_clipped_surrogate_gradient_matches_finite_differences() {
        let x = batch(8, 3, 31);
        let mut n = net(
            Loss::PpoClip {
                clip: 0.2,
                entropy: 0.01,
            },
            &[3, 5, 2],
            &[-0.3, 0.2],
        );
        let actions = batch(8, 2, 32);
        // The current log-probabilities, then old ones that put each row's ratio well
        // inside or outside [0.8, 1.2] (away from the kinks, where differences would jump).
        let mu = n.forward(&x, 8).to_vec();
        let ls = [-0.3f32, 0.2];
        let shifts = [-0.5f32, -0.3, -0.05, 0.05, 0.3, 0.5, 0.6, -0.6];
        let advantages = [1.0f32, -0.7, 0.4, -1.2, 0.9, -0.3, -0.8, 1.1];
        let mut y = Vec::new();
        for r in 0..8 {
            let mut logp = 0.0f32;
            for j in 0..2 {
                let z = (actions[r * 2 + j] - mu[r * 2 + j]) / ls[j].exp();
                logp += -0.5 * z * z - ls[j] - 0.5 * (2.0 * std::f32::consts::PI).ln();
            }
            y.extend_from_slice(&actions[r * 2..r * 2 + 2]);
            // Rows 6 and 7 are demonstrations (the joint BC term, weight 0.1 / 2).
            let bc = r >= 6;
            y.extend_from_slice(&[
                logp - shifts[r],
                advantages[r],
                if bc { 0.05 } else { 1.0 / 6.0 },
                bc as u8 as f32,
            ]);
        }
        // At the start every ratio is exp(shift): clipped rows give no gradient.
        n.backward(&x, &y, 8);
        check(n, &x, &y, 8, &[]);
    }

    /// A behaviour-cloning row of the joint loss pulls the mean towards its action by
    /// `weight` times the NLL's gradient, whatever its advantage column holds; a PPO row
    /// with zero advantage contributes nothing.
    #[test]
    fn bc_rows_of_the_joint_loss_are_weighted_nll() {
        let x = batch(2, 3, 51);
        let mut ppo = net(
            Loss::PpoClip {
                clip: 0.2,
                entropy: 0.0,
            },
            &[3, 5, 2],
            &[-0.3, 0.2],
        );
        let mut nll = net(Loss::Gaussian, &[3, 5, 2], &[-0.3, 0.2]);
        let actions = batch(2, 2, 52);
        // Row 0: BC with weight 0.3 (its old log-prob and advantage are junk); row 1: a PPO
        // row with zero advantage.
        let mut y = actions[..2].to_vec();
        y.extend_from_slice(&[123.0, -9.0, 0.3, 1.0]);
        y.extend_from_slice(&actions[2..]);
        y.extend_from_slice(&[0.0, 0.0, 0.5, 0.0]);
        ppo.backward(&x, &y, 2);
        // The Gaussian NLL of row 0 alone (its batch of one averages nothing away).
        nll.backward(&x[..3], &actions[..2], 1);
        for (a, b) in ppo.grads.iter().zip(&nll.grads) {
            assert!(
                (a - 0.3 * b).abs() <= 1e-5 * b.abs().max(1e-3),
                "{a} vs 0.3 x {b}"
            );
        }
    }

    /// The clipped value loss has the gradient finite differences give, with rows whose
    /// value moved inside and outside the clip range from the old one.
    #[test]
    fn clipped_value_loss_gradient_matches_finite_differences() {
        let x = batch(8, 3, 41);
        let mut n = net(
            Loss::ValueClip {
                clip: 0.2,
                coef: 0.5,
            },
            &[3, 5, 1],
            &[],
        );
        let v = n.forward(&x, 8).to_vec();
        let moves = [-0.5f32, -0.1, 0.05, 0.4, 0.6, -0.35, 0.1, -0.6];
        let returns = [1.0f32, -0.5, 0.3, -1.0, 2.0, 0.0, -0.2, 0.8];
        let mut y = Vec::new();
        for r in 0..8 {
            y.push(returns[r] + v[r]);
            y.push(v[r] - moves[r]);
        }
        check(n, &x, &y, 8, &[]);
    }

    /// Gradient-norm clipping rescales a long gradient to the bound and leaves a short
    /// one alone.
    #[test]
    fn a_gradient_longer_than_the_bound_is_rescaled_to_it() {
        let (x, y) = (batch(6, 3, 1), batch(6, 2, 2));
        let mut n = net(Loss::Mse, &[3, 5, 2], &[]);
        n.backward(&x, &y, 6);
        let norm = |g: &[f32]| g.iter().map(|v| v * v).sum::<f32>().sqrt();
        let full = norm(&n.grads[..n.layout.log_std_at]);
        n.set_optimiser(1e-5, Some(full / 2.0));
        n.clip_gradient();
        assert!((norm(&n.grads[..n.layout.log_std_at]) - full / 2.0).abs() < 1e-4 * full);
        let before = n.grads.clone();
        n.set_optimiser(1e-5, Some(full * 10.0));
        n.clip_gradient();
        assert_eq!(n.grads, before);
    }
}
