//! Training: the same MLP as [`Policy`], Adam, and the family's loss (Gaussian negative
//! log-likelihood, or MSE for the deterministic MLP), on one of two backends: candle
//! autograd (the reference) or the hand-written native step (the default; `native.rs`).

use std::sync::Arc;
use std::time::Instant;

use imitate_config::PolicyKind;
pub use imitate_config::TrainBackend;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::diffusion::{self, Schedule};
use crate::meta::{ActionScale, Normaliser, PolicyMeta};
use crate::mlp::{Dense, Policy};
use crate::native::{Loss, NativeMlp};
use crate::rows::{Flat, RowSource};
use crate::state::TrainerState;

/// Why `train.backend = "candle"` fails in a build without the `candle` feature.
pub const NO_CANDLE: &str = "train.backend = \"candle\" (the reference backend) is not in this \
     build of imitate: rebuild with `--features candle`, or use train.backend = \"native\"";

/// Whether this build has the candle backend (cargo feature `candle`).
pub const HAS_CANDLE: bool = cfg!(feature = "candle");

/// Rows per batch when a loss is evaluated over a whole set.
pub const EVAL_BATCH: usize = 4096;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("candle backend: {0}")]
    Candle(String),
    #[error("the dataset is empty: nothing to train on")]
    EmptyDataset,
    #[error("training diverged: loss became {loss} at step {step} (try a lower train.lr)")]
    Diverged { loss: f32, step: u32 },
    #[error("unsupported: {0}")]
    Unsupported(&'static str),
    #[error("the checkpoint does not fit this run's policy: {0}")]
    Incompatible(String),
    #[error("cannot start the training threads: {0}")]
    Threads(String),
}

/// Where a backend's first parameters come from.
enum Init<'a> {
    /// PyTorch's default uniform init, from this RNG.
    Random(&'a mut ChaCha8Rng),
    /// A trained policy's weights (for a diffusion policy: its EMA weights).
    From(&'a Policy),
}

/// Figures from one call to [`Trainer::train`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrainStats {
    /// Mean loss over the last 10% of this call's steps.
    pub loss: f32,
    pub steps: u32,
    pub seconds: f64,
    pub samples_per_second: f64,
}

enum Backend {
    /// candle tensors and autograd, AdamW without weight decay (feature `candle`).
    #[cfg(feature = "candle")]
    Candle(crate::candle::CandleMlp),
    /// The same mathematics by hand on flat buffers.
    Native(NativeMlp),
    /// One native categorical head per action dimension.
    Autoregressive(Vec<NativeMlp>),
    /// A native noise predictor, the EMA of its parameters (what acts), the schedule.
    Diffusion {
        net: NativeMlp,
        ema: Vec<f32>,
        schedule: Schedule,
    },
}

/// Per-head inputs `[obs, earlier dims as bin centres]` and bin targets for a batch of
/// normalised observations `x` and unit actions `y` (teacher forcing).
fn head_batch(
    meta: &PolicyMeta,
    i: usize,
    x: &[f32],
    y: &[f32],
    input: &mut Vec<f32>,
    target: &mut Vec<f32>,
) {
    let (od, ad) = (meta.obs_dim, meta.act_dim);
    input.clear();
    target.clear();
    for (xr, yr) in x.chunks_exact(od).zip(y.chunks_exact(ad)) {
        input.extend_from_slice(xr);
        input.extend(yr[..i].iter().map(|&v| meta.bin_centre(meta.bin_of(v))));
        target.push(meta.bin_of(yr[i]) as f32);
    }
}

/// The learner's model: parameters and optimiser state on one backend.
pub struct Trainer {
    meta: PolicyMeta,
    normaliser: Normaliser,
    scale: ActionScale,
    backend: Backend,
    kind: TrainBackend,
    lr: f64,
    init_log_std: f32,
    rng: ChaCha8Rng,
    ema_decay: f32,
    /// Diffusion: one noisy chunk, reused.
    noisy: Vec<f32>,
    xb: Vec<f32>,
    yb: Vec<f32>,
    /// Autoregressive head inputs and targets; diffusion inputs and noise targets.
    hb: Vec<f32>,
    tb: Vec<f32>,
    /// The checkpoint this model started from (`--init-from`), which `reinitialise`
    /// returns to.
    init: Option<Policy>,
    /// [`Trainer::set_threads`].
    pool: Option<Arc<rayon::ThreadPool>>,
    /// Batches of [`Trainer::evaluate_loss_on`], reused.
    eval_x: Vec<f32>,
    eval_y: Vec<f32>,
}

impl Trainer {
    /// A freshly initialised model (PyTorch's default uniform init, seeded) on the native
    /// backend.
    pub fn new(
        meta: PolicyMeta,
        init_log_std: f32,
        lr: f64,
        seed: u64,
    ) -> Result<Self, TrainError> {
        Self::with_backend(meta, init_log_std, lr, seed, TrainBackend::Native)
    }

    /// The same on a chosen backend; both start from identical parameters for a seed.
    pub fn with_backend(
        meta: PolicyMeta,
        init_log_std: f32,
        lr: f64,
        seed: u64,
        kind: TrainBackend,
    ) -> Result<Self, TrainError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let backend = make_backend(&meta, init_log_std, lr, kind, Init::Random(&mut rng))?;
        Ok(Self {
            normaliser: Normaliser::identity(meta.obs_dim),
            scale: ActionScale::new(&meta.action_low, &meta.action_high),
            meta,
            backend,
            kind,
            lr,
            init_log_std,
            rng,
            ema_decay: 0.995,
            noisy: Vec::new(),
            xb: Vec::new(),
            yb: Vec::new(),
            hb: Vec::new(),
            tb: Vec::new(),
            init: None,
            pool: None,
            eval_x: Vec::new(),
            eval_y: Vec::new(),
        })
    }

    /// A model that starts from a trained policy's weights and normaliser (fresh optimiser
    /// state). The policy must have this run's architecture: env, kind, dims, layers,
    /// activation, bins and diffusion horizons; acting settings (the sampler) and the
    /// log-std bounds come from `meta` (`init_log_std` does not apply: the checkpoint's
    /// log-std is kept, within this run's bounds).
    pub fn from_policy(
        meta: PolicyMeta,
        policy: Policy,
        lr: f64,
        seed: u64,
        kind: TrainBackend,
    ) -> Result<Self, TrainError> {
        let mut t = Self::with_backend(meta, -0.5, lr, seed, kind)?;
        t.set_weights_from(&policy)?;
        t.init = Some(policy);
        Ok(t)
    }

    /// Takes a checkpoint's weights and normaliser (fresh optimiser state) without making
    /// it the model's starting point: resuming an interrupted run from its last round.
    /// (A diffusion checkpoint holds the EMA weights; training goes on from those.)
    pub fn set_weights_from(&mut self, policy: &Policy) -> Result<(), TrainError> {
        let differences = self.meta.architecture_differences(&policy.meta);
        if !differences.is_empty() {
            return Err(TrainError::Incompatible(differences.join("; ")));
        }
        self.backend = make_backend(
            &self.meta,
            self.init_log_std,
            self.lr,
            self.kind,
            Init::From(policy),
        )?;
        self.apply_threads();
        self.normaliser = policy.normaliser.clone();
        Ok(())
    }

    /// The whole training state after round `round` ([`TrainerState`]): `None` on the
    /// candle backend, whose optimiser state stays inside candle.
    pub fn state(&self, round: u32) -> Option<TrainerState> {
        let (nets, ema) = match &self.backend {
            #[cfg(feature = "candle")]
            Backend::Candle(_) => return None,
            Backend::Native(net) => (vec![net.state()], None),
            Backend::Autoregressive(heads) => (heads.iter().map(|h| h.state()).collect(), None),
            Backend::Diffusion { net, ema, .. } => (vec![net.state()], Some(ema.clone())),
        };
        let (rng_seed, rng_stream, rng_word_pos) = TrainerState::rng_of(&self.rng);
        Some(TrainerState {
            round,
            architecture: self.meta.architecture(),
            nets,
            ema,
            rng_seed,
            rng_stream,
            rng_word_pos,
            extras: Default::default(),
        })
    }

    /// Goes on from `state` (after [`Trainer::set_weights_from`] with the same round's
    /// checkpoint): parameters, Adam moments and steps, EMA and the minibatch RNG, so
    /// training continues exactly as before the stop.
    pub fn restore(&mut self, state: &TrainerState) -> Result<(), TrainError> {
        let ours = self.meta.architecture();
        if state.architecture != ours {
            return Err(TrainError::Incompatible(format!(
                "trainer state is for {}, this trainer is {ours}",
                state.architecture
            )));
        }
        let fits = match &mut self.backend {
            #[cfg(feature = "candle")]
            Backend::Candle(_) => false,
            Backend::Native(net) => state.nets.len() == 1 && net.restore(&state.nets[0]),
            Backend::Autoregressive(heads) => {
                heads.len() == state.nets.len()
                    && heads.iter_mut().zip(&state.nets).all(|(h, s)| h.restore(s))
            }
            Backend::Diffusion { net, ema, .. } => match &state.ema {
                Some(e) if e.len() == ema.len() && state.nets.len() == 1 => {
                    ema.copy_from_slice(e);
                    net.restore(&state.nets[0])
                }
                _ => false,
            },
        };
        if !fits {
            return Err(TrainError::Incompatible(
                "trainer state does not fit this trainer's backend or sizes".into(),
            ));
        }
        self.rng = state.rng();
        Ok(())
    }

    /// Whether this model started from a checkpoint (its normaliser is then fixed).
    pub fn initialised_from_checkpoint(&self) -> bool {
        self.init.is_some()
    }

    pub fn meta(&self) -> &PolicyMeta {
        &self.meta
    }

    pub fn normaliser(&self) -> &Normaliser {
        &self.normaliser
    }

    pub fn set_normaliser(&mut self, n: Normaliser) {
        self.normaliser = n;
    }

    /// Fresh weights and optimiser state (DAgger with `warm_start = false`): new random
    /// weights, or the checkpoint's again for a model made by [`Trainer::from_policy`].
    pub fn reinitialise(&mut self) -> Result<(), TrainError> {
        let init = match &self.init {
            Some(p) => Init::From(p),
            None => Init::Random(&mut self.rng),
        };
        self.backend = make_backend(&self.meta, self.init_log_std, self.lr, self.kind, init)?;
        self.apply_threads();
        Ok(())
    }

    /// Normalised observations and unit-scaled actions, ready for [`Trainer::train`].
    pub fn prepare(&self, obs: &[f32], actions: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let mut o = vec![0.0; obs.len()];
        self.normaliser.apply(obs, &mut o);
        let mut a = actions.to_vec();
        self.scale.to_unit(&mut a);
        (o, a)
    }

    /// Trains on `threads` threads: the native backend splits each minibatch into that
    /// many parts, each on a thread of a pool of its own (candle's kernels take their
    /// threads from `RAYON_NUM_THREADS`). Fails only if the threads cannot be started.
    pub fn set_threads(&mut self, threads: usize) -> Result<(), TrainError> {
        self.pool = match threads {
            0 | 1 => None,
            n => Some(Arc::new(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .thread_name(|i| format!("imitate-train-{i}"))
                    .build()
                    .map_err(|e| TrainError::Threads(e.to_string()))?,
            )),
        };
        self.apply_threads();
        Ok(())
    }

    fn apply_threads(&mut self) {
        let pool = self.pool.clone();
        match &mut self.backend {
            Backend::Native(mlp) | Backend::Diffusion { net: mlp, .. } => mlp.set_pool(pool),
            Backend::Autoregressive(heads) => {
                heads.iter_mut().for_each(|h| h.set_pool(pool.clone()))
            }
            #[cfg(feature = "candle")]
            Backend::Candle(_) => {}
        }
    }

    /// Decay of the weight average a diffusion policy acts with (default 0.995).
    pub fn set_ema_decay(&mut self, decay: f32) {
        self.ema_decay = decay;
    }

    /// Widths of one prepared input row and one prepared target row.
    pub fn prepared_widths(&self) -> (usize, usize) {
        match self.meta.diffusion {
            Some(d) if self.meta.kind == PolicyKind::Diffusion => (
                d.obs_horizon * self.meta.obs_dim,
                d.pred_horizon * self.meta.act_dim,
            ),
            _ => (self.meta.obs_dim, self.meta.act_dim),
        }
    }

    /// Prepared training data from dataset rows in episode order: consecutive rows with
    /// the same key form one episode. Diffusion rows become (observation stack, action
    /// chunk) pairs, padded at episode ends by repeating the first observation and the last
    /// action; other kinds use [`Trainer::prepare`].
    pub fn prepare_dataset(
        &self,
        obs: &[f32],
        actions: &[f32],
        keys: &[(u32, u32)],
    ) -> (Vec<f32>, Vec<f32>) {
        let (o, a) = self.prepare(obs, actions);
        let Some(d) = self
            .meta
            .diffusion
            .filter(|_| self.meta.kind == PolicyKind::Diffusion)
        else {
            return (o, a);
        };
        let (od, ad) = (self.meta.obs_dim, self.meta.act_dim);
        let mut cond = Vec::with_capacity(keys.len() * d.obs_horizon * od);
        let mut chunks = Vec::with_capacity(keys.len() * d.pred_horizon * ad);
        let mut start = 0;
        while start < keys.len() {
            let mut end = start + 1;
            while end < keys.len() && keys[end] == keys[start] {
                end += 1;
            }
            for i in start..end {
                for j in (0..d.obs_horizon).rev() {
                    let r = i.saturating_sub(j).max(start);
                    cond.extend_from_slice(&o[r * od..(r + 1) * od]);
                }
                for j in 0..d.pred_horizon {
                    let r = (i + j).min(end - 1);
                    chunks.extend_from_slice(&a[r * ad..(r + 1) * ad]);
                }
            }
            start = end;
        }
        (cond, chunks)
    }

    /// Diffusion training inputs and noise targets for the rows of `cond` / `chunks`.
    fn diffusion_rows(&mut self, cond: &[f32], chunks: &[f32], fixed: Option<&mut ChaCha8Rng>) {
        let Some(d) = self.meta.diffusion else { return };
        let (cw, aw) = self.prepared_widths();
        let Backend::Diffusion { schedule, .. } = &self.backend else {
            return;
        };
        let width = aw + d.time_dim + cw;
        let n = cond.len() / cw;
        self.hb.resize(n * width, 0.0);
        self.tb.resize(n * aw, 0.0);
        let mut noisy = std::mem::take(&mut self.noisy);
        noisy.resize(aw, 0.0);
        let mut fixed = fixed;
        for r in 0..n {
            let rng: &mut ChaCha8Rng = match fixed.as_deref_mut() {
                Some(r) => r,
                None => &mut self.rng,
            };
            diffusion::training_row(
                &d,
                schedule,
                &chunks[r * aw..(r + 1) * aw],
                &cond[r * cw..(r + 1) * cw],
                rng,
                diffusion::Work {
                    x: &mut noisy,
                    input: &mut self.hb[r * width..(r + 1) * width],
                    eps: &mut self.tb[r * aw..(r + 1) * aw],
                },
            );
        }
        self.noisy = noisy;
    }

    /// Gathers a minibatch (with replacement) into the reusable buffers.
    fn gather<R: RowSource + ?Sized>(&mut self, data: &R, size: usize) {
        let n = data.rows();
        self.xb.clear();
        self.yb.clear();
        for _ in 0..size {
            let (x, y) = data.row(self.rng.random_range(0..n));
            self.xb.extend_from_slice(x);
            self.yb.extend_from_slice(y);
        }
    }

    /// `steps` Adam steps on minibatches drawn with replacement from prepared data in
    /// flat buffers.
    pub fn train(
        &mut self,
        obs: &[f32],
        act: &[f32],
        steps: u32,
        batch_size: usize,
    ) -> Result<TrainStats, TrainError> {
        let flat = self.flat(obs, act);
        self.train_on(&flat, steps, batch_size)
    }

    /// Prepared flat buffers as a [`RowSource`].
    fn flat<'d>(&self, x: &'d [f32], y: &'d [f32]) -> Flat<'d> {
        let (x_width, y_width) = self.prepared_widths();
        Flat {
            x,
            y,
            x_width,
            y_width,
        }
    }

    /// One step on the gathered batch (`xb`, `yb`; the diffusion's and the heads' rows
    /// made from them): its loss (the candle backend reads it only `in_tail`).
    fn step_batch(&mut self, batch_size: usize, in_tail: bool) -> Result<f32, TrainError> {
        #[cfg(not(feature = "candle"))]
        let _ = in_tail;
        Ok(match &mut self.backend {
            Backend::Native(mlp) => mlp.step(&self.xb, &self.yb, batch_size, self.lr as f32),
            Backend::Diffusion { net, ema, .. } => {
                let l = net.step(&self.hb, &self.tb, batch_size, self.lr as f32);
                let d = self.ema_decay;
                for (e, p) in ema.iter_mut().zip(&net.params) {
                    *e = d * *e + (1.0 - d) * p;
                }
                l
            }
            Backend::Autoregressive(heads) => {
                let mut total = 0.0;
                for (i, head) in heads.iter_mut().enumerate() {
                    head_batch(
                        &self.meta,
                        i,
                        &self.xb,
                        &self.yb,
                        &mut self.hb,
                        &mut self.tb,
                    );
                    total += head.step(&self.hb, &self.tb, batch_size, self.lr as f32);
                }
                total
            }
            // Reading the loss synchronises; only the tail is reported.
            #[cfg(feature = "candle")]
            Backend::Candle(mlp) => {
                mlp.step(&self.meta, &self.xb, &self.yb, batch_size, in_tail)?
            }
        })
    }

    /// `steps` Adam steps on minibatches drawn with replacement from prepared rows.
    pub fn train_on<R: RowSource + ?Sized>(
        &mut self,
        data: &R,
        steps: u32,
        batch_size: usize,
    ) -> Result<TrainStats, TrainError> {
        if data.rows() == 0 {
            return Err(TrainError::EmptyDataset);
        }
        let start = Instant::now();
        let tail_from = steps - steps.div_ceil(10);
        let (mut tail_sum, mut tail_n) = (0.0f64, 0u32);
        for step in 0..steps {
            self.gather(data, batch_size);
            if self.meta.kind == PolicyKind::Diffusion {
                let (xb, yb) = (std::mem::take(&mut self.xb), std::mem::take(&mut self.yb));
                self.diffusion_rows(&xb, &yb, None);
                (self.xb, self.yb) = (xb, yb);
            }
            let in_tail = step >= tail_from;
            let loss = self.step_batch(batch_size, in_tail)?;
            if in_tail {
                if !loss.is_finite() {
                    return Err(TrainError::Diverged { loss, step });
                }
                tail_sum += loss as f64;
                tail_n += 1;
            }
        }
        let seconds = start.elapsed().as_secs_f64();
        Ok(TrainStats {
            loss: (tail_sum / tail_n.max(1) as f64) as f32,
            steps,
            seconds,
            samples_per_second: (steps as f64 * batch_size as f64) / seconds.max(1e-9),
        })
    }

    /// Mean loss over prepared data in flat buffers (e.g. a validation split). For
    /// diffusion: of the trained weights on fixed noise (acting uses their moving average).
    pub fn evaluate_loss(&mut self, obs: &[f32], act: &[f32]) -> Result<f32, TrainError> {
        let flat = self.flat(obs, act);
        self.evaluate_loss_on(&flat)
    }

    /// Mean loss over prepared rows, in batches of at most [`EVAL_BATCH`] rows gathered
    /// into reused buffers, so the memory it needs does not grow with the rows.
    pub fn evaluate_loss_on<R: RowSource + ?Sized>(&mut self, data: &R) -> Result<f32, TrainError> {
        let total = data.rows();
        if total == 0 {
            return Err(TrainError::EmptyDataset);
        }
        // The same noise every call, so diffusion validation losses are comparable.
        let mut noise = ChaCha8Rng::seed_from_u64(0x5EED);
        let (mut xs, mut ys) = (
            std::mem::take(&mut self.eval_x),
            std::mem::take(&mut self.eval_y),
        );
        let mut sum = 0.0f64;
        let mut start = 0;
        while start < total {
            let n = EVAL_BATCH.min(total - start);
            xs.clear();
            ys.clear();
            for i in start..start + n {
                let (x, y) = data.row(i);
                xs.extend_from_slice(x);
                ys.extend_from_slice(y);
            }
            let loss = self.batch_loss(&xs, &ys, n, &mut noise);
            match loss {
                Ok(l) => sum += l as f64 * n as f64,
                Err(e) => {
                    (self.eval_x, self.eval_y) = (xs, ys);
                    return Err(e);
                }
            }
            start += n;
        }
        (self.eval_x, self.eval_y) = (xs, ys);
        Ok((sum / total as f64) as f32)
    }

    /// Mean loss over `n` prepared rows.
    fn batch_loss(
        &mut self,
        obs: &[f32],
        act: &[f32],
        n: usize,
        noise: &mut ChaCha8Rng,
    ) -> Result<f32, TrainError> {
        if self.meta.kind == PolicyKind::Diffusion {
            self.diffusion_rows(obs, act, Some(noise));
        }
        match &mut self.backend {
            Backend::Native(mlp) => Ok(mlp.loss(obs, act, n)),
            Backend::Diffusion { net, .. } => Ok(net.loss(&self.hb, &self.tb, n)),
            Backend::Autoregressive(heads) => {
                let mut total = 0.0;
                for (i, head) in heads.iter_mut().enumerate() {
                    head_batch(&self.meta, i, obs, act, &mut self.hb, &mut self.tb);
                    total += head.loss(&self.hb, &self.tb, n);
                }
                Ok(total)
            }
            #[cfg(feature = "candle")]
            Backend::Candle(mlp) => mlp.loss(&self.meta, obs, act, n),
        }
    }

    /// The current weights as an inference [`Policy`] stamped with `version` and `round`.
    pub fn export(&self, version: u64, round: u32) -> Result<Policy, TrainError> {
        let mut heads = Vec::new();
        let (layers, log_std) = match &self.backend {
            Backend::Native(mlp) => mlp.export(),
            Backend::Autoregressive(h) => {
                heads = h.iter().map(|m| m.export().0).collect();
                (Vec::new(), Vec::new())
            }
            Backend::Diffusion { net, ema, .. } => net.export_with(ema),
            #[cfg(feature = "candle")]
            Backend::Candle(mlp) => mlp.export()?,
        };
        let mut meta = self.meta.clone();
        meta.weights_version = version;
        meta.round = round;
        Ok(Policy::from_parts(
            meta,
            self.normaliser.clone(),
            layers,
            heads,
            log_std,
        ))
    }
}

/// Seeded initial parameters (uniform in +-1/sqrt(fan_in)), the same for both backends.
fn init_layers(
    meta: &PolicyMeta,
    init_log_std: f32,
    rng: &mut ChaCha8Rng,
) -> (Vec<Dense>, Vec<f32>) {
    let log_std = match meta.kind {
        PolicyKind::Gaussian => vec![init_log_std.max(meta.min_log_std); meta.act_dim],
        PolicyKind::Deterministic | PolicyKind::Autoregressive | PolicyKind::Diffusion => {
            Vec::new()
        }
    };
    let dims = match meta.kind {
        PolicyKind::Diffusion => meta.diffusion_dims(),
        _ => meta.layer_dims(),
    };
    (init_dense(&dims, rng), log_std)
}

fn init_dense(dims: &[usize], rng: &mut ChaCha8Rng) -> Vec<Dense> {
    let mut layers = Vec::new();
    for w in dims.windows(2) {
        let bound = 1.0 / (w[0] as f32).sqrt();
        let mut uniform =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-bound..bound)).collect() };
        layers.push(Dense {
            weight: uniform(w[0] * w[1]),
            bias: uniform(w[1]),
            inputs: w[0],
            outputs: w[1],
        });
    }
    layers
}

fn make_backend(
    meta: &PolicyMeta,
    init_log_std: f32,
    lr: f64,
    kind: TrainBackend,
    init: Init<'_>,
) -> Result<Backend, TrainError> {
    if meta.kind == PolicyKind::Autoregressive {
        if kind == TrainBackend::Candle {
            return Err(TrainError::Unsupported(
                "autoregressive policies train on the native backend",
            ));
        }
        let heads = match init {
            Init::Random(rng) => (0..meta.act_dim)
                .map(|i| {
                    let dense = init_dense(&meta.head_dims(i), rng);
                    NativeMlp::new(meta, Loss::CrossEntropy, &dense, &[])
                })
                .collect(),
            Init::From(p) => p
                .heads
                .iter()
                .map(|h| NativeMlp::new(meta, Loss::CrossEntropy, h, &[]))
                .collect(),
        };
        return Ok(Backend::Autoregressive(heads));
    }
    if meta.kind == PolicyKind::Diffusion {
        let Some(d) = meta.diffusion else {
            return Err(TrainError::Unsupported(
                "a diffusion policy needs its horizons",
            ));
        };
        if kind == TrainBackend::Candle {
            return Err(TrainError::Unsupported(
                "diffusion policies train on the native backend",
            ));
        }
        let (dense, _) = match init {
            Init::Random(rng) => init_layers(meta, init_log_std, rng),
            Init::From(p) => (p.layers.clone(), Vec::new()),
        };
        let net = NativeMlp::new(meta, Loss::Mse, &dense, &[]);
        let ema = net.params.clone();
        return Ok(Backend::Diffusion {
            net,
            ema,
            schedule: Schedule::cosine(d.steps, d.sampler_steps),
        });
    }
    let (dense, log_std) = match init {
        Init::Random(rng) => init_layers(meta, init_log_std, rng),
        // Inside this run's bounds, where training keeps it.
        Init::From(p) => (
            p.layers.clone(),
            p.log_std
                .iter()
                .map(|&v| v.clamp(meta.min_log_std, crate::meta::MAX_LOG_STD))
                .collect(),
        ),
    };
    Ok(match kind {
        TrainBackend::Native => {
            Backend::Native(NativeMlp::new(meta, Loss::of(meta.kind), &dense, &log_std))
        }
        #[cfg(feature = "candle")]
        TrainBackend::Candle => {
            Backend::Candle(crate::candle::CandleMlp::new(meta, &dense, &log_std, lr)?)
        }
        #[cfg(not(feature = "candle"))]
        TrainBackend::Candle => {
            let _ = lr;
            return Err(TrainError::Unsupported(NO_CANDLE));
        }
    })
}

#[cfg(test)]
pub(crate) mod tests {
    //! The trainer's own forward pass against the exported policy, and the two backends'
    //! parameters against each other.

    use imitate_config::{Activation, Sampler};

    use super::*;
    use crate::ActMode;
    use crate::meta::DiffusionMeta;

    /// A small meta of `kind` (3 -> [16, 8] -> 2), its bins and horizons set when the
    /// kind has them; the other test modules build on it.
    pub(crate) fn meta(kind: PolicyKind) -> PolicyMeta {
        PolicyMeta {
            format_version: crate::FORMAT_VERSION,
            env_id: "reacher".into(),
            obs_dim: 3,
            act_dim: 2,
            kind,
            hidden: vec![16, 8],
            activation: Activation::Tanh,
            min_log_std: -5.0,
            action_low: vec![-1.0, -2.0],
            action_high: vec![1.0, 2.0],
            weights_version: 0,
            round: 0,
            bins: if kind == PolicyKind::Autoregressive {
                6
            } else {
                0
            },
            diffusion: (kind == PolicyKind::Diffusion).then_some(DiffusionMeta {
                obs_horizon: 2,
                pred_horizon: 4,
                action_horizon: 2,
                steps: 20,
                sampler: Sampler::Ddim,
                sampler_steps: 5,
                time_dim: 8,
            }),
        }
    }

    fn data(n: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let obs: Vec<f32> = (0..n * 3).map(|_| rng.random_range(-2.0..2.0)).collect();
        let act: Vec<f32> = obs
            .chunks_exact(3)
            .flat_map(|o| [(o[0] + o[1]).tanh(), (o[2] * 0.8).clamp(-2.0, 2.0)])
            .collect();
        (obs, act)
    }

    fn trained(kind: PolicyKind, backend: TrainBackend) -> Trainer {
        let (obs, act) = data(200, 1);
        let mut t = Trainer::with_backend(meta(kind), -0.5, 3e-3, 5, backend).unwrap();
        t.set_normaliser(Normaliser::fit(&obs, 3));
        let keys: Vec<(u32, u32)> = (0..200).map(|i| (0, i / 20)).collect();
        let (o, a) = t.prepare_dataset(&obs, &act, &keys);
        t.train(&o, &a, 50, 32).unwrap();
        t
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    /// For every family and backend, the exported policy's deterministic action is what
    /// the trainer's own network computes for the same observations.
    #[test]
    fn the_exported_policy_acts_exactly_like_the_trainer() {
        let (obs, _) = data(40, 9);
        let n = 40;
        let cases = [
            (PolicyKind::Gaussian, TrainBackend::Native),
            #[cfg(feature = "candle")]
            (PolicyKind::Gaussian, TrainBackend::Candle),
            (PolicyKind::Deterministic, TrainBackend::Native),
            #[cfg(feature = "candle")]
            (PolicyKind::Deterministic, TrainBackend::Candle),
            (PolicyKind::Autoregressive, TrainBackend::Native),
            (PolicyKind::Diffusion, TrainBackend::Native),
        ];
        for (kind, backend) in cases {
            let mut t = trained(kind, backend);
            let mut p = t.export(1, 0).unwrap();
            let mut x = vec![0.0; obs.len()];
            t.normaliser.apply(&obs, &mut x);
            let rng = &mut ChaCha8Rng::seed_from_u64(0);
            let (theirs, ours) = match &mut t.backend {
                Backend::Native(mlp) => {
                    let mut mean = mlp.forward(&x, n).to_vec();
                    t.scale.from_unit(&mut mean);
                    let mut act = vec![0.0; n * 2];
                    p.act(&obs, &mut act, ActMode::Deterministic, rng);
                    (mean, act)
                }
                #[cfg(feature = "candle")]
                Backend::Candle(mlp) => {
                    let mut mean = mlp.forward(&t.meta, &x, n).unwrap();
                    t.scale.from_unit(&mut mean);
                    let mut act = vec![0.0; n * 2];
                    p.act(&obs, &mut act, ActMode::Deterministic, rng);
                    (mean, act)
                }
                Backend::Autoregressive(heads) => {
                    // Each dimension's most likely bin given the bins chosen before it.
                    let mut chosen = vec![0.0f32; n * 2];
                    for (i, head) in heads.iter_mut().enumerate() {
                        let input: Vec<f32> = (0..n)
                            .flat_map(|r| {
                                let mut row = x[r * 3..(r + 1) * 3].to_vec();
                                row.extend_from_slice(&chosen[r * 2..r * 2 + i]);
                                row
                            })
                            .collect();
                        let logits = head.forward(&input, n).to_vec();
                        for r in 0..n {
                            let z = &logits[r * 6..(r + 1) * 6];
                            let best = (0..6).fold(0, |b, j| if z[j] > z[b] { j } else { b });
                            chosen[r * 2 + i] = t.meta.bin_centre(best);
                        }
                    }
                    t.scale.from_unit(&mut chosen);
                    let mut act = vec![0.0; n * 2];
                    p.act(&obs, &mut act, ActMode::Deterministic, rng);
                    (chosen, act)
                }
                Backend::Diffusion { net, ema, schedule } => {
                    // The sampler driven by the trainer's EMA network, against the policy's
                    // deterministic plan, for each observation stack.
                    let d = t.meta.diffusion.unwrap();
                    let mut acting = net.clone();
                    acting.params.copy_from_slice(ema);
                    let (mut theirs, mut ours) = (Vec::new(), Vec::new());
                    for r in 0..n - 1 {
                        let stack = &obs[r * 3..(r + 2) * 3];
                        let cond = &x[r * 3..(r + 2) * 3];
                        let mut chunk = vec![0.0; 8];
                        let (mut input, mut eps) = (vec![0.0; 8 + 8 + 6], vec![0.0; 8]);
                        // The same noise on both sides.
                        let mut noise = ChaCha8Rng::seed_from_u64(r as u64);
                        diffusion::sample(
                            &d,
                            schedule,
                            cond,
                            &mut noise,
                            diffusion::Work {
                                x: &mut chunk,
                                input: &mut input,
                                eps: &mut eps,
                            },
                            |inp, out| out.copy_from_slice(acting.forward(inp, 1)),
                        );
                        t.scale.from_unit(&mut chunk);
                        theirs.extend_from_slice(&chunk);
                        let mut plan = vec![0.0; 8];
                        p.plan(stack, &mut plan, &mut ChaCha8Rng::seed_from_u64(r as u64));
                        ours.extend_from_slice(&plan);
                    }
                    (theirs, ours)
                }
            };
            let err = max_diff(&theirs, &ours);
            assert!(
                err <= 1e-5,
                "{kind:?} on {backend:?}: export differs by {err}"
            );
        }
    }

    /// The diffusion loss (noise-prediction MSE on rows of random steps and noise) has the
    /// gradient finite differences give, on the rows training draws.
    #[test]
    fn the_diffusion_loss_gradient_matches_finite_differences() {
        let mut t = trained(PolicyKind::Diffusion, TrainBackend::Native);
        let (obs, act) = data(60, 4);
        let keys: Vec<(u32, u32)> = (0..60).map(|i| (0, i / 20)).collect();
        let (cond, chunks) = t.prepare_dataset(&obs, &act, &keys);
        let rows = cond.len() / 6;
        t.diffusion_rows(
            &cond[..8 * 6],
            &chunks[..8 * 8],
            Some(&mut ChaCha8Rng::seed_from_u64(3)),
        );
        assert!(rows >= 8);
        let Backend::Diffusion { net, .. } = &t.backend else {
            unreachable!()
        };
        crate::native::tests::check(net.clone(), &t.hb, &t.tb, 8, &[]);
    }

    /// The native step and candle autograd + AdamW end with the same parameters, not only
    /// the same losses, after 100 steps on the same minibatches.
    #[cfg(feature = "candle")]
    #[test]
    fn native_and_candle_parameters_agree_after_training() {
        for kind in [PolicyKind::Gaussian, PolicyKind::Deterministic] {
            let mut exported = Vec::new();
            for backend in [TrainBackend::Native, TrainBackend::Candle] {
                let (obs, act) = data(300, 3);
                let mut t = Trainer::with_backend(meta(kind), -0.5, 3e-3, 7, backend).unwrap();
                t.set_normaliser(Normaliser::fit(&obs, 3));
                let (o, a) = t.prepare(&obs, &act);
                t.train(&o, &a, 100, 32).unwrap();
                exported.push(t.export(1, 0).unwrap());
            }
            let (native, candle) = (&exported[0], &exported[1]);
            for (l, (a, b)) in native.layers.iter().zip(&candle.layers).enumerate() {
                let (w, bias) = (max_diff(&a.weight, &b.weight), max_diff(&a.bias, &b.bias));
                assert!(
                    w < 1e-4 && bias < 1e-4,
                    "{kind:?} layer {l}: weights differ by {w}, biases by {bias}"
                );
            }
            let ls = max_diff(&native.log_std, &candle.log_std);
            assert!(ls < 1e-4, "{kind:?}: log-std differs by {ls}");
            // And training moved them: the comparison is not of two initial states.
            let fresh = Trainer::new(meta(kind), -0.5, 3e-3, 7)
                .unwrap()
                .export(0, 0)
                .unwrap();
            assert!(max_diff(&fresh.layers[0].weight, &native.layers[0].weight) > 1e-2);
        }
    }
}
