//! Inference: an MLP on plain `f32` buffers, no autograd and no allocation per call.

use imitate_config::{Activation, PolicyKind};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::diffusion::{self, Schedule};
use crate::kernel::{self, Kernel};
use crate::meta::MAX_LOG_STD;
use crate::meta::{ActionScale, Normaliser, PolicyMeta, gaussian_log_prob};

/// How a policy turns its distribution into an action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActMode {
    /// Evaluation's mode: the Gaussian's mean, each autoregressive dimension's most likely
    /// bin in turn. (A diffusion policy samples in either mode, from the RNG it is given:
    /// seeded per episode, so its evaluation is reproducible.)
    Deterministic,
    /// A sample from the policy's distribution: exploration in DAgger rollouts,
    /// `imitate eval --sample`.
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
    fn forward(&self, k: Kernel, x: &[f32], n: usize, out: &mut [f32]) {
        for r in 0..n {
            let xr = &x[r * self.inputs..(r + 1) * self.inputs];
            let or = &mut out[r * self.outputs..(r + 1) * self.outputs];
            for (o, (w, b)) in or
                .iter_mut()
                .zip(self.weight.chunks_exact(self.inputs).zip(&self.bias))
            {
                *o = b + kernel::dot(k, w, xr);
            }
        }
    }
}

/// The kernel this process's inference takes, as one line (`x86_64 avx2`, its name as
/// `IMITATE_KERNEL` takes it): kernels sum in other orders, so hosts that act for one run
/// must print the same line (the bridge checks it).
pub fn inference_kernel() -> String {
    format!("{} {}", std::env::consts::ARCH, kernel::kernel().name())
}

impl Dense {
    /// The same as [`Dense::forward`] with the weights also given packed for kernel `k`
    /// (`wt`, see [`Packed`]): on AVX2 or AVX-512, for a layer wide enough, each row is a
    /// sum of scaled weight rows with the outputs in registers, which needs no horizontal
    /// sums.
    fn forward_t(&self, k: Kernel, wt: &[f32], x: &[f32], n: usize, out: &mut [f32]) {
        if kernel::has_packed(k, self.outputs) && wt.len() == self.weight.len() {
            kernel::product_packed(k, wt, &self.bias, x, n, out);
            return;
        }
        self.forward(k, x, n, out)
    }
}

/// Each layer's weights packed for a kernel's product ([`kernel::pack`]), built on first
/// use after the weights change (an actor's update in place only marks them stale, so a
/// weight broadcast does not pay for it) or the kernel does.
#[derive(Debug, Clone, Default)]
struct Packed {
    /// The kernel they are packed for; `None`: stale.
    built: Option<Kernel>,
    layers: Vec<Vec<f32>>,
}

impl Packed {
    /// The packed weights of `layers` for kernel `k`; none (nothing built, nothing
    /// copied) for a kernel without a packed product.
    fn of<'a>(&'a mut self, k: Kernel, layers: &[Dense]) -> &'a [Vec<f32>] {
        if k == Kernel::Portable {
            return &[];
        }
        if self.built != Some(k) {
            self.layers.resize(layers.len(), Vec::new());
            for (t, l) in self.layers.iter_mut().zip(layers) {
                kernel::pack(k, &l.weight, l.inputs, l.outputs, t);
            }
            self.built = Some(k);
        }
        &self.layers
    }
}

/// Reusable buffers, so acting never allocates once warm.
#[derive(Debug, Clone, Default)]
struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
    norm: Vec<f32>,
    input: Vec<f32>,
    logits: Vec<f32>,
    /// Diffusion: the chunk being denoised, the predicted noise, the condition.
    x: Vec<f32>,
    eps: Vec<f32>,
    cond: Vec<f32>,
    /// Diffusion `act`: one repeated observation stack and one plan.
    stack: Vec<f32>,
    chunk: Vec<f32>,
    /// Gaussian: the last `act`'s means in unit space, the network's own output, which
    /// [`Policy::add_noise_logp`] scores its draw against.
    mu: Vec<f32>,
}

fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

/// A network to run: its layers, their packed weights (empty: not used), the
/// activation between layers, the kernel.
#[derive(Clone, Copy)]
struct Net<'a> {
    layers: &'a [Dense],
    transposed: &'a [Vec<f32>],
    activation: Activation,
    kernel: Kernel,
}

/// Runs `net` on `n` rows of `input`, writing the last layer's outputs into `out`.
fn forward_layers(
    net: Net<'_>,
    input: &[f32],
    n: usize,
    out: &mut [f32],
    a: &mut Vec<f32>,
    b: &mut Vec<f32>,
) {
    let Net {
        layers,
        transposed,
        activation,
        kernel,
    } = net;
    let widest = layers.iter().map(|l| l.outputs).max().unwrap_or(0);
    grow(a, n * widest.max(layers[0].inputs));
    grow(b, n * widest);
    a[..n * layers[0].inputs].copy_from_slice(&input[..n * layers[0].inputs]);
    let last = layers.len() - 1;
    let (mut src, mut dst) = (a, b);
    for (i, layer) in layers.iter().enumerate() {
        let wt = transposed.get(i).map_or(&[][..], Vec::as_slice);
        if i == last {
            layer.forward_t(kernel, wt, src, n, &mut out[..n * layer.outputs]);
        } else {
            layer.forward_t(kernel, wt, src, n, dst);
            activate(kernel, activation, &mut dst[..n * layer.outputs]);
            std::mem::swap(&mut src, &mut dst);
        }
    }
}

/// A policy ready to act: metadata, normaliser, layers, and scratch space.
#[derive(Debug, Clone)]
pub struct Policy {
    pub meta: PolicyMeta,
    pub normaliser: Normaliser,
    /// The MLP (gaussian, deterministic).
    pub(crate) layers: Vec<Dense>,
    /// One categorical head per action dimension (autoregressive).
    pub(crate) heads: Vec<Vec<Dense>>,
    /// Learned log standard deviation (Gaussian only), in network units.
    pub(crate) log_std: Vec<f32>,
    pub(crate) scale: ActionScale,
    /// The noise schedule (diffusion only).
    schedule: Option<Schedule>,
    scratch: Scratch,
    /// `layers` packed, for the vector kernels' products; each head's likewise.
    transposed: Packed,
    heads_packed: Vec<Packed>,
    /// The inference kernel ([`crate::kernel::kernel`] unless set).
    kernel: Kernel,
}

impl Policy {
    pub(crate) fn from_parts(
        meta: PolicyMeta,
        normaliser: Normaliser,
        layers: Vec<Dense>,
        heads: Vec<Vec<Dense>>,
        log_std: Vec<f32>,
    ) -> Self {
        let scale = ActionScale::new(&meta.action_low, &meta.action_high);
        let schedule = meta
            .diffusion
            .map(|d| Schedule::cosine(d.steps, d.sampler_steps));
        Self {
            schedule,
            meta,
            normaliser,
            layers,
            heads,
            log_std,
            scale,
            scratch: Scratch::default(),
            transposed: Packed::default(),
            heads_packed: Vec::new(),
            kernel: kernel::kernel(),
        }
    }

    /// The inference kernel this policy takes.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Makes this policy act on kernel `k` (tests and benchmarks compare the paths in one
    /// process; runs take `IMITATE_KERNEL`'s): an error if this CPU cannot run it.
    pub fn set_kernel(&mut self, k: Kernel) -> Result<(), String> {
        if !k.available() {
            return Err(format!("this CPU cannot run the {} kernel", k.name()));
        }
        self.kernel = k;
        Ok(())
    }

    /// Marks the transposed weights stale (the layers' weights changed in place).
    pub(crate) fn weights_changed(&mut self) {
        self.transposed.built = None;
        self.heads_packed.iter_mut().for_each(|p| p.built = None);
    }

    /// Every trainable parameter in checkpoint order (layers, heads, log-std), to compare
    /// checkpoints: how far training moved the weights from one round to the next.
    pub fn parameters(&self) -> Vec<f32> {
        let dense = |l: &Dense| l.weight.iter().chain(&l.bias).copied().collect::<Vec<_>>();
        self.layers
            .iter()
            .chain(self.heads.iter().flatten())
            .flat_map(dense)
            .chain(self.log_std.iter().copied())
            .collect()
    }

    /// Standard deviation per action dimension in env units (zero for deterministic; for
    /// autoregressive policies, the spread of one bin).
    pub fn action_std(&self) -> Vec<f32> {
        match self.meta.kind {
            PolicyKind::Gaussian => self
                .log_std
                .iter()
                .zip(&self.scale.half)
                .map(|(l, h)| l.clamp(self.meta.min_log_std, MAX_LOG_STD).exp() * h)
                .collect(),
            PolicyKind::Deterministic => vec![0.0; self.meta.act_dim],
            PolicyKind::Autoregressive => self
                .scale
                .half
                .iter()
                .map(|h| 2.0 * h / self.meta.bins as f32)
                .collect(),
            PolicyKind::Diffusion => vec![0.0; self.meta.act_dim],
        }
    }

    /// Diffusion: plans an action chunk from the last `obs_horizon` raw observations
    /// (oldest first), writing `pred_horizon * act_dim` env actions. A diffusion policy
    /// always samples: the sampler's noise comes from `rng`, so a seeded RNG gives the same
    /// plan (evaluation seeds it per episode). Other kinds (or a policy without diffusion
    /// metadata) write NaN, which envs refuse.
    pub fn plan(&mut self, obs_stack: &[f32], chunk: &mut [f32], rng: &mut impl Rng) {
        let (Some(d), Some(schedule)) = (self.meta.diffusion, self.schedule.as_ref()) else {
            chunk.iter_mut().for_each(|v| *v = f32::NAN);
            return;
        };
        let (od, ad) = (self.meta.obs_dim, self.meta.act_dim);
        let n = d.pred_horizon * ad;
        let Scratch {
            a,
            b,
            input,
            x,
            eps,
            cond,
            ..
        } = &mut self.scratch;
        grow(cond, d.obs_horizon * od);
        self.normaliser.apply(
            &obs_stack[..d.obs_horizon * od],
            &mut cond[..d.obs_horizon * od],
        );
        grow(x, n);
        grow(eps, n);
        let width = n + d.time_dim + d.obs_horizon * od;
        grow(input, width);
        let (layers, act, k) = (&self.layers, self.meta.activation, self.kernel);
        let wt = self.transposed.of(k, layers);
        diffusion::sample(
            &d,
            schedule,
            &cond[..d.obs_horizon * od],
            rng,
            diffusion::Work {
                x: &mut x[..n],
                input: &mut input[..width],
                eps: &mut eps[..n],
            },
            |inp, out| {
                let net = Net {
                    layers,
                    transposed: wt,
                    activation: act,
                    kernel: k,
                };
                forward_layers(net, inp, 1, out, a, b)
            },
        );
        chunk[..n].copy_from_slice(&x[..n]);
        self.scale.from_unit(&mut chunk[..n]);
    }

    /// Acts on `n = obs.len() / obs_dim` observations, writing `[n * act_dim]` env actions.
    /// With [`ActMode::Sample`], the rows draw from `rng` in order.
    pub fn act(&mut self, obs: &[f32], actions: &mut [f32], mode: ActMode, rng: &mut impl Rng) {
        let n = obs.len() / self.meta.obs_dim;
        let ad = self.meta.act_dim;
        match self.meta.kind {
            PolicyKind::Autoregressive => self.act_autoregressive(obs, n, actions, mode, rng),
            PolicyKind::Diffusion => {
                // Without a history, each observation stands for its whole stack; the
                // first action of the plan is the action. (Actors use `plan` with the real
                // history and execute several actions per plan.)
                let (od, hp) = (
                    self.meta.obs_dim,
                    self.meta.diffusion.map_or(1, |d| d.pred_horizon),
                );
                let ho = self.meta.diffusion.map_or(1, |d| d.obs_horizon);
                // Buffers taken out of the scratch for the call, and put back.
                let (mut stack, mut chunk) = (
                    std::mem::take(&mut self.scratch.stack),
                    std::mem::take(&mut self.scratch.chunk),
                );
                stack.resize(ho * od, 0.0);
                chunk.resize(hp * ad, 0.0);
                for r in 0..n {
                    for s in stack.chunks_exact_mut(od) {
                        s.copy_from_slice(&obs[r * od..(r + 1) * od]);
                    }
                    self.plan(&stack, &mut chunk, rng);
                    actions[r * ad..(r + 1) * ad].copy_from_slice(&chunk[..ad]);
                }
                (self.scratch.stack, self.scratch.chunk) = (stack, chunk);
                return;
            }
            _ => {
                self.mean_unit(obs, n, actions);
                if self.meta.kind == PolicyKind::Gaussian {
                    grow(&mut self.scratch.mu, n * ad);
                    self.scratch.mu[..n * ad].copy_from_slice(&actions[..n * ad]);
                }
                if mode == ActMode::Sample && self.meta.kind == PolicyKind::Gaussian {
                    for row in actions[..n * ad].chunks_exact_mut(ad) {
                        for (a, l) in row.iter_mut().zip(&self.log_std) {
                            let z: f32 = rng.sample(StandardNormal);
                            *a += l.clamp(self.meta.min_log_std, MAX_LOG_STD).exp() * z;
                        }
                    }
                }
            }
        }
        self.scale.from_unit(&mut actions[..n * ad]);
    }

    /// Whether sampling needs the policy itself per row (autoregressive), rather than noise
    /// added to the deterministic action ([`Policy::add_noise`]).
    pub fn samples_per_row(&self) -> bool {
        self.meta.kind == PolicyKind::Autoregressive
    }

    /// Adds the Gaussian's exploration noise to one row of deterministic env actions, so
    /// each env slot can draw from its own seeded RNG. No-op for other kinds.
    pub fn add_noise(&self, action: &mut [f32], rng: &mut impl Rng) {
        if self.meta.kind != PolicyKind::Gaussian {
            return;
        }
        for ((a, l), h) in action.iter_mut().zip(&self.log_std).zip(&self.scale.half) {
            let z: f32 = rng.sample(StandardNormal);
            *a += h * l.clamp(self.meta.min_log_std, MAX_LOG_STD).exp() * z;
        }
    }

    /// The Gaussian's learned log-std per action dimension (empty for other kinds), as
    /// stored (acting clamps it to `[min_log_std, MAX_LOG_STD]`).
    pub fn log_std(&self) -> &[f32] {
        &self.log_std
    }

    /// How env actions map to the network's `[-1, 1]` units.
    pub fn action_scale(&self) -> &ActionScale {
        &self.scale
    }

    /// [`Policy::add_noise`] on row `row` of the last [`Policy::act`] call's actions
    /// (`action`, its deterministic env actions), returning the log-probability of the
    /// action drawn in the unit action space (the network's, where PPO computes its
    /// ratios): the drawn env action taken back to unit space, scored against the network's
    /// own mean by [`gaussian_log_prob`], exactly as the learner scores the row, so an
    /// update's first ratio is exactly 1. NaN for kinds other than Gaussian (nothing is
    /// drawn).
    pub fn add_noise_logp(&self, row: usize, action: &mut [f32], rng: &mut impl Rng) -> f32 {
        if self.meta.kind != PolicyKind::Gaussian {
            return f32::NAN;
        }
        let ad = self.meta.act_dim;
        let Some(mu) = self.scratch.mu.get(row * ad..(row + 1) * ad) else {
            return f32::NAN;
        };
        let (lo, hi) = (self.meta.min_log_std, MAX_LOG_STD);
        for ((a, l), h) in action.iter_mut().zip(&self.log_std).zip(&self.scale.half) {
            let z: f32 = rng.sample(StandardNormal);
            *a += h * l.clamp(lo, hi).exp() * z;
        }
        let unit = action
            .iter()
            .zip(&self.scale.centre)
            .zip(&self.scale.half)
            .map(|((a, c), h)| (a - c) / h);
        let ls = self.log_std.iter().map(|l| l.clamp(lo, hi));
        gaussian_log_prob(unit, mu, ls)
    }

    /// Network output (the mean, in [-1, 1] units) for `n` observations.
    fn mean_unit(&mut self, obs: &[f32], n: usize, out: &mut [f32]) {
        let od = self.meta.obs_dim;
        let sc = &mut self.scratch;
        grow(&mut sc.norm, n * od);
        self.normaliser
            .apply(&obs[..n * od], &mut sc.norm[..n * od]);
        let wt = self.transposed.of(self.kernel, &self.layers);
        let net = Net {
            layers: &self.layers,
            transposed: wt,
            activation: self.meta.activation,
            kernel: self.kernel,
        };
        forward_layers(net, &sc.norm, n, out, &mut sc.a, &mut sc.b);
    }

    /// Logits of head `i` for `n` rows whose earlier dimensions are `chosen` (`[n * ad]`
    /// unit values; only the first `i` of each row are read) into `scratch.logits`.
    fn head_logits(&mut self, i: usize, n: usize, chosen: &[f32]) {
        let (od, ad, bins) = (self.meta.obs_dim, self.meta.act_dim, self.meta.bins);
        let sc = &mut self.scratch;
        let w = od + i;
        grow(&mut sc.input, n * w);
        grow(&mut sc.logits, n * bins);
        for r in 0..n {
            let row = &mut sc.input[r * w..(r + 1) * w];
            row[..od].copy_from_slice(&sc.norm[r * od..(r + 1) * od]);
            row[od..].copy_from_slice(&chosen[r * ad..r * ad + i]);
        }
        self.heads_packed
            .resize_with(self.heads.len(), Packed::default);
        let wt = self.heads_packed[i].of(self.kernel, &self.heads[i]);
        let net = Net {
            layers: &self.heads[i],
            transposed: wt,
            activation: self.meta.activation,
            kernel: self.kernel,
        };
        forward_layers(net, &sc.input, n, &mut sc.logits, &mut sc.a, &mut sc.b);
    }

    fn act_autoregressive(
        &mut self,
        obs: &[f32],
        n: usize,
        out: &mut [f32],
        mode: ActMode,
        rng: &mut impl Rng,
    ) {
        let (od, ad, bins) = (self.meta.obs_dim, self.meta.act_dim, self.meta.bins);
        {
            let sc = &mut self.scratch;
            grow(&mut sc.norm, n * od);
            self.normaliser
                .apply(&obs[..n * od], &mut sc.norm[..n * od]);
        }
        // One dimension at a time for the whole batch; each conditions on those chosen.
        for i in 0..ad {
            self.head_logits(i, n, out);
            for r in 0..n {
                let z = &self.scratch.logits[r * bins..(r + 1) * bins];
                // A broken network must not turn into a valid-looking bin: NaN goes on,
                // and the env refuses it.
                out[r * ad + i] = if !z.iter().all(|v| v.is_finite()) {
                    f32::NAN
                } else {
                    self.meta.bin_centre(match mode {
                        ActMode::Deterministic => argmax(z),
                        ActMode::Sample => sample_softmax(z, rng),
                    })
                };
            }
        }
    }

    /// log p(bins | obs) of one observation and one bin per dimension, by the chain rule:
    /// the sum over dimensions of log p(b_i | b_<i, obs).
    pub fn log_prob_bins(&mut self, obs: &[f32], bins_chosen: &[usize]) -> f32 {
        let (od, ad, bins) = (self.meta.obs_dim, self.meta.act_dim, self.meta.bins);
        {
            let sc = &mut self.scratch;
            grow(&mut sc.norm, od);
            self.normaliser.apply(&obs[..od], &mut sc.norm[..od]);
        }
        let chosen: Vec<f32> = bins_chosen
            .iter()
            .map(|&b| self.meta.bin_centre(b))
            .collect();
        let mut total = 0.0;
        for (i, &b) in bins_chosen.iter().enumerate().take(ad) {
            self.head_logits(i, 1, &chosen);
            total += log_softmax_at(&self.scratch.logits[..bins], b);
        }
        total
    }
}

fn argmax(z: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in z.iter().enumerate() {
        if v > z[best] {
            best = i;
        }
    }
    best
}

fn log_softmax_at(z: &[f32], i: usize) -> f32 {
    let max = z.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let sum: f32 = z.iter().map(|v| (v - max).exp()).sum();
    z[i] - max - sum.ln()
}

fn sample_softmax(z: &[f32], rng: &mut impl Rng) -> usize {
    let max = z.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let sum: f32 = z.iter().map(|v| (v - max).exp()).sum();
    let mut u = rng.random::<f32>() * sum;
    for (i, v) in z.iter().enumerate() {
        u -= (v - max).exp();
        if u <= 0.0 {
            return i;
        }
    }
    z.len() - 1
}

/// The activation on kernel `k`: every path is bit-identical (the same loop compiled for
/// wider vectors; each element's arithmetic is unchanged: no reassociation, no fused
/// multiply-add).
pub(crate) fn activate(k: Kernel, act: Activation, xs: &mut [f32]) {
    match k {
        // SAFETY (both): a kernel is only ever one its CPU can run.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { activate_avx512(act, xs) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => unsafe { activate_avx2(act, xs) },
        _ => activate_portable(act, xs),
    }
}

/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn activate_avx512(act: Activation, xs: &mut [f32]) {
    activate_portable(act, xs)
}

/// # Safety
/// The CPU must have AVX2 (FMA is not enabled: the compiler would not fuse anyway).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn activate_avx2(act: Activation, xs: &mut [f32]) {
    activate_portable(act, xs)
}

#[inline(always)]
fn activate_portable(act: Activation, xs: &mut [f32]) {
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

#[cfg(test)]
mod kernel_tests {
    use crate::kernel::Kernel;

    /// Every kernel's activation is bit-identical to the portable loop.
    #[test]
    fn every_kernels_activation_is_bit_identical() {
        use imitate_config::Activation;
        let xs: Vec<f32> = (0..1000).map(|i| (i as f32 - 500.0) * 0.021).collect();
        for k in Kernel::ALL.into_iter().filter(|k| k.available()) {
            for act in [Activation::Tanh, Activation::Relu] {
                let (mut a, mut b) = (xs.clone(), xs.clone());
                super::activate(k, act, &mut a);
                super::activate_portable(act, &mut b);
                assert_eq!(a, b, "{k:?}");
            }
        }
    }
}
