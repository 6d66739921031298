//! Checkpoint metadata and the fixed input/output transforms of a policy.

use imitate_config::{Activation, PolicyKind};
use serde::{Deserialize, Serialize};

/// Upper clamp of a Gaussian's log-std, in training and in inference alike.
pub const MAX_LOG_STD: f32 = 4.0;

/// Version of the checkpoint layout; bumped on any incompatible change.
pub const FORMAT_VERSION: u32 = 1;

/// Everything needed to rebuild a policy from its tensors, and to refuse a wrong one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyMeta {
    pub format_version: u32,
    pub env_id: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub kind: PolicyKind,
    pub hidden: Vec<usize>,
    pub activation: Activation,
    pub min_log_std: f32,
    /// Lower and upper action bounds of the env.
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    /// Monotone version of these weights within a run (0 = untrained).
    pub weights_version: u64,
    /// DAgger round after which these weights were trained.
    pub round: u32,
    /// Bins per action dimension (`autoregressive` only; 0 otherwise).
    #[serde(default)]
    pub bins: usize,
    /// Horizons and sampler (`diffusion` only).
    #[serde(default)]
    pub diffusion: Option<DiffusionMeta>,
}

/// The hyperparameters a diffusion policy needs to act.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DiffusionMeta {
    pub obs_horizon: usize,
    pub pred_horizon: usize,
    pub action_horizon: usize,
    /// Training noise steps of the cosine schedule.
    pub steps: usize,
    pub sampler: imitate_config::Sampler,
    pub sampler_steps: usize,
    /// Width of the sinusoidal noise-step embedding.
    pub time_dim: usize,
}

impl PolicyMeta {
    /// What makes `other`'s weights unusable as this policy's: env, kind, dimensions,
    /// layers, activation, action bounds, bins, diffusion horizons. Empty when they fit.
    pub fn architecture_differences(&self, other: &PolicyMeta) -> Vec<String> {
        let mut out = Vec::new();
        let mut check = |what: &str, here: String, there: String| {
            if here != there {
                out.push(format!("{what} {there} in the checkpoint, {here} here"));
            }
        };
        check("env", self.env_id.clone(), other.env_id.clone());
        check(
            "policy.kind",
            self.kind.as_str().into(),
            other.kind.as_str().into(),
        );
        check(
            "observation/action dims",
            format!("{}/{}", self.obs_dim, self.act_dim),
            format!("{}/{}", other.obs_dim, other.act_dim),
        );
        check(
            "policy.hidden",
            format!("{:?}", self.hidden),
            format!("{:?}", other.hidden),
        );
        check(
            "policy.activation",
            self.activation.as_str().into(),
            other.activation.as_str().into(),
        );
        check(
            "action bounds",
            format!("{:?}..{:?}", self.action_low, self.action_high),
            format!("{:?}..{:?}", other.action_low, other.action_high),
        );
        check("policy.bins", self.bins.to_string(), other.bins.to_string());
        let horizons = |m: &PolicyMeta| {
            m.diffusion.map_or("none".to_owned(), |d| {
                format!(
                    "obs_horizon {}, pred_horizon {}, diffusion_steps {}, time embedding {}",
                    d.obs_horizon, d.pred_horizon, d.steps, d.time_dim
                )
            })
        };
        check("diffusion", horizons(self), horizons(other));
        out
    }

    /// Checks what a checkpoint's metadata claims before anything is built from it.
    pub fn validate(&self) -> Result<(), String> {
        let fail = |m: String| Err(m);
        if self.obs_dim == 0 || self.act_dim == 0 {
            return fail(format!("dims obs {} / act {}", self.obs_dim, self.act_dim));
        }
        if self.action_low.len() != self.act_dim || self.action_high.len() != self.act_dim {
            return fail("action bounds do not match act_dim".into());
        }
        if self
            .action_low
            .iter()
            .zip(&self.action_high)
            .any(|(l, h)| !(l.is_finite() && h.is_finite() && l < h))
        {
            return fail("action bounds are not finite, increasing pairs".into());
        }
        if self.hidden.contains(&0) || !(self.min_log_std.is_finite()) {
            return fail("hidden widths or min_log_std are invalid".into());
        }
        match self.kind {
            PolicyKind::Autoregressive if !(2..=256).contains(&self.bins) => {
                fail(format!("autoregressive checkpoint with {} bins", self.bins))
            }
            PolicyKind::Diffusion => match self.diffusion {
                None => fail("diffusion checkpoint without its horizons".into()),
                Some(d)
                    if d.obs_horizon == 0
                        || d.pred_horizon == 0
                        || d.action_horizon == 0
                        || d.action_horizon > d.pred_horizon
                        || d.steps < 2
                        || d.sampler_steps == 0
                        || d.sampler_steps > d.steps
                        || d.time_dim == 0
                        || !d.time_dim.is_multiple_of(2) =>
                {
                    fail(format!("inconsistent diffusion horizons {d:?}"))
                }
                Some(_) => Ok(()),
            },
            _ => Ok(()),
        }
    }

    /// Layer widths from input to output of the MLP (gaussian, deterministic).
    pub fn layer_dims(&self) -> Vec<usize> {
        let mut dims = vec![self.obs_dim];
        dims.extend_from_slice(&self.hidden);
        dims.push(self.act_dim);
        dims
    }

    /// Layer widths of autoregressive head `i`: the observation and the `i` earlier action
    /// dimensions in, `bins` logits out.
    pub fn head_dims(&self, i: usize) -> Vec<usize> {
        let mut dims = vec![self.obs_dim + i];
        dims.extend_from_slice(&self.hidden);
        dims.push(self.bins);
        dims
    }

    /// Layer widths of the diffusion noise predictor: noisy chunk, step embedding and
    /// observation stack in; predicted noise out. (Zero-sized without diffusion metadata.)
    pub fn diffusion_dims(&self) -> Vec<usize> {
        let (ho, hp, td) = self
            .diffusion
            .map_or((0, 0, 0), |d| (d.obs_horizon, d.pred_horizon, d.time_dim));
        let mut dims = vec![hp * self.act_dim + td + ho * self.obs_dim];
        dims.extend_from_slice(&self.hidden);
        dims.push(hp * self.act_dim);
        dims
    }

    /// Number of trainable parameters.
    pub fn parameter_count(&self) -> usize {
        let count =
            |dims: Vec<usize>| -> usize { dims.windows(2).map(|w| w[0] * w[1] + w[1]).sum() };
        match self.kind {
            PolicyKind::Gaussian => count(self.layer_dims()) + self.act_dim,
            PolicyKind::Deterministic => count(self.layer_dims()),
            PolicyKind::Autoregressive => (0..self.act_dim).map(|i| count(self.head_dims(i))).sum(),
            PolicyKind::Diffusion => count(self.diffusion_dims()),
        }
    }

    /// Centre of bin `b` in [-1, 1] network units.
    pub fn bin_centre(&self, b: usize) -> f32 {
        -1.0 + (2 * b + 1) as f32 / self.bins as f32
    }

    /// The bin of a value in [-1, 1] network units (values outside go to the end bins).
    pub fn bin_of(&self, x: f32) -> usize {
        (((x + 1.0) * 0.5 * self.bins as f32).floor().max(0.0) as usize).min(self.bins - 1)
    }

    /// The architecture in one short line, e.g. `gaussian 64x64 tanh`, `autoregressive
    /// 256x256 relu 10 bins`, `diffusion 256x256 relu obs2 pred16 exec8 T100`: what every
    /// service of a run carries as its policy schema, so a peer that would act with
    /// another policy is refused.
    pub fn architecture(&self) -> String {
        let hidden: Vec<String> = self.hidden.iter().map(|h| h.to_string()).collect();
        let extra = match (self.kind, &self.diffusion) {
            (PolicyKind::Autoregressive, _) => format!(" {} bins", self.bins),
            (PolicyKind::Diffusion, Some(d)) => format!(
                " obs{} pred{} exec{} T{}",
                d.obs_horizon, d.pred_horizon, d.action_horizon, d.steps
            ),
            _ => String::new(),
        };
        format!(
            "{} {} {}{extra}",
            self.kind.as_str(),
            hidden.join("x"),
            self.activation.as_str()
        )
    }

    /// One line describing the architecture, for logs and error messages.
    pub fn describe(&self) -> String {
        let bins = match (self.kind, &self.diffusion) {
            (PolicyKind::Autoregressive, _) => format!(", {} bins per dimension", self.bins),
            (PolicyKind::Diffusion, Some(d)) => format!(
                ", obs {} / predict {} / execute {}, {:?} {} of {} steps",
                d.obs_horizon,
                d.pred_horizon,
                d.action_horizon,
                d.sampler,
                d.sampler_steps,
                d.steps
            ),
            _ => String::new(),
        };
        format!(
            "{} policy for {} ({} -> {:?} -> {}, {}{bins})",
            self.kind.as_str(),
            self.env_id,
            self.obs_dim,
            self.hidden,
            self.act_dim,
            self.activation.as_str()
        )
    }
}

/// `log N(a; mu, diag(exp(log_std))^2)` of one action in the policy's unit action space,
/// the log-std already clamped to its bounds. One order of operations for every caller
/// (the actor that draws an action, the learner's ratios and its loss), so the same
/// numbers give the same bits wherever they are scored: an update's first ratio is 1.
pub fn gaussian_log_prob(
    a: impl IntoIterator<Item = f32>,
    mu: &[f32],
    log_std: impl IntoIterator<Item = f32>,
) -> f32 {
    let half_ln_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
    let mut logp = 0.0f32;
    for ((a, m), l) in a.into_iter().zip(mu).zip(log_std) {
        let z = (a - m) * (-l).exp();
        logp -= 0.5 * z * z + l + half_ln_2pi;
    }
    logp
}

/// Observation whitening: `(obs - mean) / std`, with std floored so constant features
/// stay finite, and optionally clipped to `[-clip, clip]` (PPO's running normalisation,
/// as CleanRL clips it to 10; a fitted BC normaliser has none).
#[derive(Debug, Clone, PartialEq)]
pub struct Normaliser {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// Whitened values beyond `±clip` are clipped (saved as the `obs_clip` tensor only
    /// when set, so a checkpoint without it is byte for byte what it was before).
    pub clip: Option<f32>,
}

impl Normaliser {
    pub const MIN_STD: f32 = 1e-3;

    pub fn identity(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
            clip: None,
        }
    }

    /// This normaliser with its outputs clipped to `±clip` (`None` or 0: not clipped).
    pub fn with_clip(mut self, clip: Option<f32>) -> Self {
        self.clip = clip.filter(|&c| c > 0.0);
        self
    }

    /// Statistics of rows of `data` (`[n * dim]`); identity when there are no rows.
    pub fn fit(data: &[f32], dim: usize) -> Self {
        let n = data.len() / dim;
        if n == 0 {
            return Self::identity(dim);
        }
        let mut mean = vec![0.0f64; dim];
        for row in data.chunks_exact(dim) {
            for (m, &x) in mean.iter_mut().zip(row) {
                *m += x as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut var = vec![0.0f64; dim];
        for row in data.chunks_exact(dim) {
            for ((v, &x), m) in var.iter_mut().zip(row).zip(&mean) {
                *v += (x as f64 - m).powi(2);
            }
        }
        Self {
            mean: mean.iter().map(|&m| m as f32).collect(),
            std: var
                .iter()
                .map(|&v| ((v / n as f64).sqrt() as f32).max(Self::MIN_STD))
                .collect(),
            clip: None,
        }
    }

    pub fn apply(&self, obs: &[f32], out: &mut [f32]) {
        let d = self.mean.len();
        for (o, x) in out.chunks_exact_mut(d).zip(obs.chunks_exact(d)) {
            for (((o, x), m), s) in o.iter_mut().zip(x).zip(&self.mean).zip(&self.std) {
                *o = (x - m) / s;
            }
        }
        if let Some(c) = self.clip {
            // NaN stays NaN (clamp keeps it), so a broken observation is still refused.
            out[..obs.len()]
                .iter_mut()
                .for_each(|o| *o = o.clamp(-c, c));
        }
    }
}

/// Maps network outputs in [-1, 1] units to env actions: `centre + half * y`.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionScale {
    pub centre: Vec<f32>,
    pub half: Vec<f32>,
}

impl ActionScale {
    pub fn new(low: &[f32], high: &[f32]) -> Self {
        Self {
            centre: low.iter().zip(high).map(|(l, h)| (h + l) / 2.0).collect(),
            half: low.iter().zip(high).map(|(l, h)| (h - l) / 2.0).collect(),
        }
    }

    /// Env action rows to network units, in place.
    pub fn to_unit(&self, actions: &mut [f32]) {
        let d = self.centre.len();
        for row in actions.chunks_exact_mut(d) {
            for ((a, c), h) in row.iter_mut().zip(&self.centre).zip(&self.half) {
                *a = (*a - c) / h;
            }
        }
    }

    /// Network-unit rows to env actions, in place.
    pub fn from_unit(&self, actions: &mut [f32]) {
        let d = self.centre.len();
        for row in actions.chunks_exact_mut(d) {
            for ((a, c), h) in row.iter_mut().zip(&self.centre).zip(&self.half) {
                *a = c + h * *a;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normaliser_whitens() {
        let data = [1.0, 10.0, 3.0, 10.0];
        let n = Normaliser::fit(&data, 2);
        assert_eq!(n.mean, vec![2.0, 10.0]);
        assert_eq!(n.std, vec![1.0, Normaliser::MIN_STD]);
        let mut out = [0.0; 4];
        n.apply(&data, &mut out);
        assert_eq!(out, [-1.0, 0.0, 1.0, 0.0]);
    }

    #[test]
    fn action_scale_round_trip() {
        let s = ActionScale::new(&[-2.0, 0.0], &[2.0, 1.0]);
        let mut a = [1.0, 0.25];
        s.to_unit(&mut a);
        assert_eq!(a, [0.5, -0.5]);
        s.from_unit(&mut a);
        assert_eq!(a, [1.0, 0.25]);
    }
}
