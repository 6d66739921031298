//! The candle backend (`train.backend = "candle"`, cargo feature `candle`): the Gaussian
//! and deterministic MLPs in candle tensors with autograd and AdamW (no weight decay), the
//! reference the native step is tested against. Not in the default build: candle and the
//! crates it pulls in are a third of a release build's compile time, and no run needs
//! them (the native backend trains every family, faster).

use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use imitate_config::{Activation, PolicyKind};

use crate::meta::{MAX_LOG_STD, PolicyMeta};
use crate::mlp::Dense;
use crate::train::TrainError;

impl From<candle_core::Error> for TrainError {
    fn from(e: candle_core::Error) -> Self {
        TrainError::Candle(e.to_string())
    }
}

/// An MLP's parameters as candle variables, and their optimiser.
pub(crate) struct CandleMlp {
    layers: Vec<(Var, Var)>,
    log_std: Option<Var>,
    opt: AdamW,
}

impl CandleMlp {
    /// These layers and log-std (a Gaussian's) as variables, AdamW at `lr`.
    pub(crate) fn new(
        meta: &PolicyMeta,
        dense: &[Dense],
        log_std: &[f32],
        lr: f64,
    ) -> Result<Self, TrainError> {
        let dev = &Device::Cpu;
        let mut layers = Vec::new();
        for d in dense {
            let w = Tensor::from_slice(&d.weight, (d.outputs, d.inputs), dev)?;
            let b = Tensor::from_slice(&d.bias, d.outputs, dev)?;
            layers.push((Var::from_tensor(&w)?, Var::from_tensor(&b)?));
        }
        let log_std = match meta.kind {
            PolicyKind::Gaussian => Some(Var::from_tensor(&Tensor::from_slice(
                log_std,
                meta.act_dim,
                dev,
            )?)?),
            PolicyKind::Deterministic | PolicyKind::Autoregressive | PolicyKind::Diffusion => None,
        };
        let mut vars: Vec<Var> = layers
            .iter()
            .flat_map(|(w, b)| [w.clone(), b.clone()])
            .collect();
        vars.extend(log_std.iter().cloned());
        let opt = AdamW::new(
            vars,
            ParamsAdamW {
                lr,
                weight_decay: 0.0,
                ..Default::default()
            },
        )?;
        Ok(Self {
            layers,
            log_std,
            opt,
        })
    }

    /// One AdamW step on `n` rows `x` (normalised observations) and `y` (unit actions);
    /// the loss is read (which synchronises) only when `read_loss`, else 0.
    pub(crate) fn step(
        &mut self,
        meta: &PolicyMeta,
        x: &[f32],
        y: &[f32],
        n: usize,
        read_loss: bool,
    ) -> Result<f32, TrainError> {
        let loss = self.loss_tensor(meta, x, y, n)?;
        self.opt.backward_step(&loss)?;
        if let Some(ls) = &self.log_std {
            // Projected, as the native step does: never past its clamp.
            let min = meta.min_log_std as f64;
            ls.set(&ls.as_tensor().clamp(min, MAX_LOG_STD as f64)?)?;
        }
        Ok(if read_loss {
            loss.to_scalar::<f32>()?
        } else {
            0.0
        })
    }

    /// The family's mean loss over `n` rows.
    pub(crate) fn loss(
        &self,
        meta: &PolicyMeta,
        x: &[f32],
        y: &[f32],
        n: usize,
    ) -> Result<f32, TrainError> {
        Ok(self.loss_tensor(meta, x, y, n)?.to_scalar::<f32>()?)
    }

    /// The layers and log-std as plain buffers.
    pub(crate) fn export(&self) -> Result<(Vec<Dense>, Vec<f32>), TrainError> {
        let mut dense = Vec::with_capacity(self.layers.len());
        for (w, b) in &self.layers {
            let (outputs, inputs) = w.as_tensor().dims2()?;
            dense.push(Dense {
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
        Ok((dense, log_std))
    }

    /// The network's output (unit-scaled means) for `n` rows, flat.
    #[cfg(test)]
    pub(crate) fn forward(
        &self,
        meta: &PolicyMeta,
        x: &[f32],
        n: usize,
    ) -> Result<Vec<f32>, TrainError> {
        let x = Tensor::from_slice(x, (n, meta.obs_dim), &Device::Cpu)?;
        Ok(self
            .forward_tensor(meta.activation, &x)?
            .flatten_all()?
            .to_vec1()?)
    }

    fn forward_tensor(&self, activation: Activation, x: &Tensor) -> Result<Tensor, TrainError> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = h
                .matmul(&w.as_tensor().t()?)?
                .broadcast_add(b.as_tensor())?;
            if i != last {
                h = match activation {
                    Activation::Tanh => h.tanh()?,
                    Activation::Relu => h.relu()?,
                };
            }
        }
        Ok(h)
    }

    fn loss_tensor(
        &self,
        meta: &PolicyMeta,
        x: &[f32],
        y: &[f32],
        n: usize,
    ) -> Result<Tensor, TrainError> {
        let x = Tensor::from_slice(x, (n, meta.obs_dim), &Device::Cpu)?;
        let y = Tensor::from_slice(y, (n, meta.act_dim), &Device::Cpu)?;
        let mu = self.forward_tensor(meta.activation, &x)?;
        let loss = match (meta.kind, &self.log_std) {
            (PolicyKind::Gaussian, Some(log_std)) => {
                let ls = log_std.as_tensor().clamp(meta.min_log_std, MAX_LOG_STD)?;
                let z = (&y - &mu)?.broadcast_div(&ls.exp()?)?;
                let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln() * meta.act_dim as f64;
                let quad = (z.sqr()?.sum(1)?.mean(0)? * 0.5)?;
                (quad + ls.sum_all()?)?.affine(1.0, half_ln_2pi)?
            }
            _ => (&y - &mu)?.sqr()?.sum(1)?.mean(0)?,
        };
        Ok(loss)
    }
}
