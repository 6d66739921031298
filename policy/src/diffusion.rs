//! Diffusion policy pieces: the cosine noise schedule, the step embedding, training rows
//! and the DDPM / DDIM samplers, all on plain buffers around the MLP noise predictor.
//!
//! Chunks live in [-1, 1] network units, `pred_horizon * act_dim` values, step-major.
//! The predictor's input is `[x_k, embed(k), observation stack]`; its output is the noise.

use imitate_config::Sampler;
use rand::Rng;
use rand_distr::StandardNormal;

use crate::meta::DiffusionMeta;

/// The cosine schedule of Nichol & Dhariwal: `alpha_bar(t) = cos^2(((t/T + s)/(1 + s)) pi/2)`.
#[derive(Debug, Clone)]
pub struct Schedule {
    /// Cumulative signal fraction after step `k` (k = 0 is the least noisy).
    pub alpha_bar: Vec<f32>,
    pub beta: Vec<f32>,
    /// The DDIM steps, from the noisiest down, distinct.
    pub ddim: Vec<usize>,
}

impl Schedule {
    /// The cosine schedule with `steps` training steps and `ddim_steps` sampling steps.
    pub fn cosine(steps: usize, ddim_steps: usize) -> Self {
        const S: f64 = 0.008;
        let f = |t: f64| {
            (((t / steps as f64 + S) / (1.0 + S)) * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let mut alpha_bar = Vec::with_capacity(steps);
        let mut beta = Vec::with_capacity(steps);
        let mut prev = 1.0f64;
        for k in 0..steps {
            let b = (1.0 - f((k + 1) as f64) / f(k as f64)).min(0.999);
            prev *= 1.0 - b;
            beta.push(b as f32);
            alpha_bar.push(prev as f32);
        }
        let n = ddim_steps.clamp(1, steps);
        // Evenly spaced from the noisiest step down to step 0 (distinct while n <= steps).
        let mut ddim: Vec<usize> = (0..n)
            .map(|i| {
                let frac = if n == 1 {
                    1.0
                } else {
                    (n - 1 - i) as f64 / (n - 1) as f64
                };
                ((steps - 1) as f64 * frac).round() as usize
            })
            .collect();
        ddim.dedup();
        Self {
            alpha_bar,
            beta,
            ddim,
        }
    }
}

/// Sinusoidal embedding of noise step `k` into `out` (`out.len()` even).
pub fn embed_step(k: usize, out: &mut [f32]) {
    let half = out.len() / 2;
    for i in 0..half {
        let freq = (-(10_000f32.ln()) * i as f32 / half as f32).exp();
        out[i] = (k as f32 * freq).sin();
        out[half + i] = (k as f32 * freq).cos();
    }
}

/// Writes the predictor input `[x_k, embed(k), cond]` into `row`.
pub fn write_input(row: &mut [f32], x: &[f32], k: usize, cond: &[f32], time_dim: usize) {
    let n = x.len();
    row[..n].copy_from_slice(x);
    embed_step(k, &mut row[n..n + time_dim]);
    row[n + time_dim..].copy_from_slice(cond);
}

/// Buffers of one chunk: the noisy chunk `x`, the predictor input and the noise.
pub struct Work<'a> {
    pub x: &'a mut [f32],
    pub input: &'a mut [f32],
    pub eps: &'a mut [f32],
}

/// One training row: a random step `k` and noise; writes the predictor input into
/// `work.input` and the target noise into `work.eps` (`work.x` gets the noisy chunk).
pub fn training_row(
    meta: &DiffusionMeta,
    schedule: &Schedule,
    chunk: &[f32],
    cond: &[f32],
    rng: &mut impl Rng,
    work: Work<'_>,
) {
    let Work {
        x: noisy,
        input,
        eps: target,
    } = work;
    let k = rng.random_range(0..meta.steps);
    let (a, s) = (
        schedule.alpha_bar[k].sqrt(),
        (1.0 - schedule.alpha_bar[k]).sqrt(),
    );
    for ((t, x), c) in target.iter_mut().zip(noisy.iter_mut()).zip(chunk) {
        let e: f32 = rng.sample(StandardNormal);
        *t = e;
        *x = a * c + s * e;
    }
    write_input(input, noisy, k, cond, meta.time_dim);
}

/// Samples one chunk given a noise predictor `eps(input) -> noise`, into `x`: the start
/// `x_T` is drawn from `rng`, and DDPM's steps add their noise from it too, so a seeded
/// RNG gives the same chunk. (Starting from `x_T = 0` instead, the prior's mean, makes the
/// chunk a function of the observation alone, but for a multimodal policy that start sits
/// between the modes: on pointmaze-fork, seed 1, it ended between the routes in 63% of
/// episodes where sampling succeeded in all.)
pub fn sample(
    meta: &DiffusionMeta,
    schedule: &Schedule,
    cond: &[f32],
    rng: &mut impl Rng,
    work: Work<'_>,
    mut predict: impl FnMut(&[f32], &mut [f32]),
) {
    let Work { x, input, eps } = work;
    for v in x.iter_mut() {
        *v = rng.sample(StandardNormal);
    }
    let clip = |v: f32| v.clamp(-1.0, 1.0);
    match meta.sampler {
        Sampler::Ddpm => {
            for k in (0..meta.steps).rev() {
                write_input(input, x, k, cond, meta.time_dim);
                predict(input, eps);
                let ab = schedule.alpha_bar[k];
                let ab_prev = if k == 0 {
                    1.0
                } else {
                    schedule.alpha_bar[k - 1]
                };
                let b = schedule.beta[k];
                let c0 = ab_prev.sqrt() * b / (1.0 - ab);
                let ct = (1.0 - b).sqrt() * (1.0 - ab_prev) / (1.0 - ab);
                let var = b * (1.0 - ab_prev) / (1.0 - ab);
                for (v, e) in x.iter_mut().zip(eps.iter()) {
                    let x0 = clip((*v - (1.0 - ab).sqrt() * e) / ab.sqrt());
                    let mean = c0 * x0 + ct * *v;
                    let z: f32 = if k > 0 {
                        rng.sample(StandardNormal)
                    } else {
                        0.0
                    };
                    *v = mean + var.sqrt() * z;
                }
            }
        }
        Sampler::Ddim => {
            let steps = &schedule.ddim;
            for (i, &k) in steps.iter().enumerate() {
                write_input(input, x, k, cond, meta.time_dim);
                predict(input, eps);
                let ab = schedule.alpha_bar[k];
                let ab_next = steps.get(i + 1).map_or(1.0, |&kn| schedule.alpha_bar[kn]);
                for (v, e) in x.iter_mut().zip(eps.iter()) {
                    let x0 = clip((*v - (1.0 - ab).sqrt() * e) / ab.sqrt());
                    *v = ab_next.sqrt() * x0 + (1.0 - ab_next).sqrt() * e;
                }
            }
        }
    }
    for v in x.iter_mut() {
        *v = clip(*v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_schedule_goes_from_signal_to_noise() {
        let s = Schedule::cosine(100, 100);
        assert_eq!(s.ddim.len(), 100, "{:?}", s.ddim);
        let ten = Schedule::cosine(100, 10).ddim;
        assert_eq!((ten.len(), ten[0], ten[9]), (10, 99, 0), "{ten:?}");
        assert!(s.alpha_bar[0] > 0.99 && s.alpha_bar[99] < 1e-3);
        assert!(s.alpha_bar.windows(2).all(|w| w[1] < w[0]));
        assert!(s.beta.iter().all(|&b| b > 0.0 && b <= 0.999));
    }

    /// For data that is one point x0, the exact noise predictor is
    /// eps(x_k, k) = (x_k - sqrt(alpha_bar_k) x0) / sqrt(1 - alpha_bar_k); given it, both
    /// samplers must return x0, whatever noise they start from.
    #[test]
    fn both_samplers_return_the_data_point_given_the_exact_noise_predictor() {
        use rand::SeedableRng;
        let x0 = [0.3f32, -0.7, 0.1, 0.9, -0.2, 0.5];
        for sampler in [Sampler::Ddpm, Sampler::Ddim] {
            for seed in [4, 5] {
                let meta = DiffusionMeta {
                    obs_horizon: 1,
                    pred_horizon: 3,
                    action_horizon: 1,
                    steps: 50,
                    sampler,
                    sampler_steps: 10,
                    time_dim: 4,
                };
                let schedule = Schedule::cosine(meta.steps, meta.sampler_steps);
                // The steps in the order the sampler visits them.
                let order: Vec<usize> = match sampler {
                    Sampler::Ddpm => (0..meta.steps).rev().collect(),
                    Sampler::Ddim => schedule.ddim.clone(),
                };
                let mut calls = 0;
                let (mut x, mut input, mut eps) = ([0.0; 6], [0.0; 6 + 4 + 2], [0.0; 6]);
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
                sample(
                    &meta,
                    &schedule,
                    &[0.0, 0.0],
                    &mut rng,
                    Work {
                        x: &mut x,
                        input: &mut input,
                        eps: &mut eps,
                    },
                    |inp, out| {
                        let k = order[calls];
                        calls += 1;
                        let ab = schedule.alpha_bar[k];
                        for ((o, xk), c) in out.iter_mut().zip(&inp[..6]).zip(&x0) {
                            *o = (xk - ab.sqrt() * c) / (1.0 - ab).sqrt();
                        }
                    },
                );
                assert_eq!(calls, order.len());
                for (got, want) in x.iter().zip(&x0) {
                    assert!(
                        (got - want).abs() < 1e-4,
                        "{sampler:?}, noise seed {seed}: {x:?} instead of {x0:?}"
                    );
                }
            }
        }
    }
}
