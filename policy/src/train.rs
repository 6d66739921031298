//! Training with candle: the same MLP as [`Policy`] as candle `Var`s, Adam, and the
//! family's loss (Gaussian negative log-likelihood, or MSE for the deterministic MLP).

use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use imitate_config::{Activation, PolicyKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::meta::{ActionScale, Normaliser, PolicyMeta};
use crate::mlp::{Dense, Policy};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("tensor backend: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("the dataset is empty: nothing to train on")]
    EmptyDataset,
    #[error("training diverged: loss became {loss} at step {step} (try a lower train.lr)")]
    Diverged { loss: f32, step: u32 },
}

/// Figures from one call to [`Trainer::train`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrainStats {
    /// Mean loss over the last 10% of steps.
    pub loss: f32,
    pub steps: u32,
    pub seconds: f64,
    pub samples_per_second: f64,
}

/// The learner's model: parameters as candle variables plus the optimiser state.
pub struct Trainer {
    meta: PolicyMeta,
    normaliser: Normaliser,
    scale: ActionScale,
    layers: Vec<(Var, Var)>,
    log_std: Option<Var>,
    opt: AdamW,
    lr: f64,
    init_log_std: f32,
    rng: ChaCha8Rng,
    device: Device,
}

impl Trainer {
    /// A freshly initialised model (PyTorch's default uniform init, seeded).
    pub fn new(
        meta: PolicyMeta,
        init_log_std: f32,
        lr: f64,
        seed: u64,
    ) -> Result<Self, TrainError> {
        let device = Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (layers, log_std) = init_params(&meta, init_log_std, &mut rng, &device)?;
        let opt = make_opt(&layers, &log_std, lr)?;
        Ok(Self {
            normaliser: Normaliser::identity(meta.obs_dim),
            scale: ActionScale::new(&meta.action_low, &meta.action_high),
            meta,
            layers,
            log_std,
            opt,
            lr,
            init_log_std,
            rng,
            device,
        })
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

    /// Fresh weights and optimiser state (DAgger with `warm_start = false`).
    pub fn reinitialise(&mut self) -> Result<(), TrainError> {
        let (layers, log_std) =
            init_params(&self.meta, self.init_log_std, &mut self.rng, &self.device)?;
        self.opt = make_opt(&layers, &log_std, self.lr)?;
        self.layers = layers;
        self.log_std = log_std;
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

    fn forward(&self, x: &Tensor) -> Result<Tensor, TrainError> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = h
                .matmul(&w.as_tensor().t()?)?
                .broadcast_add(b.as_tensor())?;
            if i != last {
                h = match self.meta.activation {
                    Activation::Tanh => h.tanh()?,
                    Activation::Relu => h.relu()?,
                };
            }
        }
        Ok(h)
    }

    fn loss(&self, x: &Tensor, y: &Tensor) -> Result<Tensor, TrainError> {
        let mu = self.forward(x)?;
        let loss = match (&self.meta.kind, &self.log_std) {
            (PolicyKind::Gaussian, Some(log_std)) => {
                let ls = log_std.as_tensor().clamp(self.meta.min_log_std, 4.0f32)?;
                let z = (y - &mu)?.broadcast_div(&ls.exp()?)?;
                let half_ln_2pi =
                    0.5 * (2.0 * std::f64::consts::PI).ln() * self.meta.act_dim as f64;
                let quad = (z.sqr()?.sum(1)?.mean(0)? * 0.5)?;
                (quad + ls.sum_all()?)?.affine(1.0, half_ln_2pi)?
            }
            _ => (y - &mu)?.sqr()?.sum(1)?.mean(0)?,
        };
        Ok(loss)
    }

    fn batch(
        &mut self,
        obs: &[f32],
        act: &[f32],
        size: usize,
    ) -> Result<(Tensor, Tensor), TrainError> {
        let (od, ad) = (self.meta.obs_dim, self.meta.act_dim);
        let n = obs.len() / od;
        let mut xb = Vec::with_capacity(size * od);
        let mut yb = Vec::with_capacity(size * ad);
        for _ in 0..size {
            let i = self.rng.random_range(0..n);
            xb.extend_from_slice(&obs[i * od..(i + 1) * od]);
            yb.extend_from_slice(&act[i * ad..(i + 1) * ad]);
        }
        Ok((
            Tensor::from_vec(xb, (size, od), &self.device)?,
            Tensor::from_vec(yb, (size, ad), &self.device)?,
        ))
    }

    /// `steps` Adam steps on minibatches drawn with replacement from prepared data.
    pub fn train(
        &mut self,
        obs: &[f32],
        act: &[f32],
        steps: u32,
        batch_size: usize,
    ) -> Result<TrainStats, TrainError> {
        if obs.is_empty() {
            return Err(TrainError::EmptyDataset);
        }
        let start = Instant::now();
        let tail_from = steps - steps.div_ceil(10);
        let (mut tail_sum, mut tail_n) = (0.0f64, 0u32);
        for step in 0..steps {
            let (x, y) = self.batch(obs, act, batch_size)?;
            let loss = self.loss(&x, &y)?;
            self.opt.backward_step(&loss)?;
            if step >= tail_from || step + 1 == steps {
                let l = loss.to_scalar::<f32>()?;
                if !l.is_finite() {
                    return Err(TrainError::Diverged { loss: l, step });
                }
                tail_sum += l as f64;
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

    /// Mean loss over prepared data (e.g. a validation split).
    pub fn evaluate_loss(&self, obs: &[f32], act: &[f32]) -> Result<f32, TrainError> {
        let (od, ad) = (self.meta.obs_dim, self.meta.act_dim);
        let n = obs.len() / od;
        if n == 0 {
            return Err(TrainError::EmptyDataset);
        }
        let x = Tensor::from_slice(obs, (n, od), &self.device)?;
        let y = Tensor::from_slice(act, (n, ad), &self.device)?;
        Ok(self.loss(&x, &y)?.to_scalar::<f32>()?)
    }

    /// The current weights as an inference [`Policy`] stamped with `version` and `round`.
    pub fn export(&self, version: u64, round: u32) -> Result<Policy, TrainError> {
        let mut layers = Vec::with_capacity(self.layers.len());
        for (w, b) in &self.layers {
            let (outputs, inputs) = w.as_tensor().dims2()?;
            layers.push(Dense {
                weight: w.as_tensor().flatten_all()?.to_vec1::<f32>()?,
                bias: b.as_tensor().to_vec1::<f32>()?,
                inputs,
                outputs,
            });
        }
        let log_std = match &self.log_std {
            Some(v) => v.as_tensor().to_vec1::<f32>()?,
            None => Vec::new(),
        };
        let mut meta = self.meta.clone();
        meta.weights_version = version;
        meta.round = round;
        Ok(Policy::from_parts(
            meta,
            self.normaliser.clone(),
            layers,
            log_std,
        ))
    }
}

type Params = (Vec<(Var, Var)>, Option<Var>);

fn init_params(
    meta: &PolicyMeta,
    init_log_std: f32,
    rng: &mut ChaCha8Rng,
    dev: &Device,
) -> Result<Params, TrainError> {
    let dims = meta.layer_dims();
    let mut layers = Vec::new();
    for w in dims.windows(2) {
        let bound = 1.0 / (w[0] as f32).sqrt();
        let mut uniform =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-bound..bound)).collect() };
        let weight = Var::from_tensor(&Tensor::from_vec(uniform(w[0] * w[1]), (w[1], w[0]), dev)?)?;
        let bias = Var::from_tensor(&Tensor::from_vec(uniform(w[1]), w[1], dev)?)?;
        layers.push((weight, bias));
    }
    let log_std = match meta.kind {
        PolicyKind::Gaussian => Some(Var::from_tensor(&Tensor::full(
            init_log_std.max(meta.min_log_std),
            meta.act_dim,
            dev,
        )?)?),
        PolicyKind::Deterministic => None,
    };
    Ok((layers, log_std))
}

fn make_opt(layers: &[(Var, Var)], log_std: &Option<Var>, lr: f64) -> Result<AdamW, TrainError> {
    let mut vars: Vec<Var> = layers
        .iter()
        .flat_map(|(w, b)| [w.clone(), b.clone()])
        .collect();
    vars.extend(log_std.iter().cloned());
    Ok(AdamW::new(
        vars,
        ParamsAdamW {
            lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?)
}
