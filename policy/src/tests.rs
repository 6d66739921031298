//! Round trips and agreement between the trainer and the inference path.

use imitate_config::{Activation, PolicyKind};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::{ActMode, CheckpointError, Normaliser, Policy, PolicyMeta, Trainer};

use crate::train::tests::meta;

/// A target function the nets can learn: a = (tanh(x0 + x1), 2 * x2 * 0.5).
fn dataset(n: usize) -> (Vec<f32>, Vec<f32>) {
    let mut obs = Vec::new();
    let mut act = Vec::new();
    for i in 0..n {
        let x = [
            (i % 7) as f32 * 0.3 - 1.0,
            (i % 5) as f32 * 0.2,
            (i % 3) as f32 - 1.0,
        ];
        obs.extend_from_slice(&x);
        act.extend_from_slice(&[(x[0] + x[1]).tanh(), x[2]]);
    }
    (obs, act)
}

fn trained(kind: PolicyKind) -> Trainer {
    let (obs, act) = dataset(500);
    let mut t = Trainer::new(meta(kind), -0.5, 3e-3, 1).unwrap();
    t.set_normaliser(Normaliser::fit(&obs, 3));
    let (o, a) = t.prepare(&obs, &act);
    let first = t.evaluate_loss(&o, &a).unwrap();
    let stats = t.train(&o, &a, 300, 64).unwrap();
    assert!(
        stats.loss < first,
        "{kind:?}: loss {first} -> {}",
        stats.loss
    );
    t
}

#[test]
fn training_lowers_the_loss_and_export_acts_like_the_trainer() {
    for kind in [PolicyKind::Gaussian, PolicyKind::Deterministic] {
        let t = trained(kind);
        let mut p = t.export(3, 1).unwrap();
        let (obs, act) = dataset(50);
        let mut out = vec![0.0; 100];
        p.act(
            &obs,
            &mut out,
            ActMode::Deterministic,
            &mut ChaCha8Rng::seed_from_u64(0),
        );
        let err: f32 = out
            .iter()
            .zip(&act)
            .map(|(a, b)| (a - b).abs())
            .sum::<f32>()
            / 100.0;
        assert!(err < 0.15, "{kind:?}: mean abs error {err}");
        assert_eq!(p.meta.weights_version, 3);
    }
}

#[test]
fn checkpoint_round_trip_gives_identical_actions() {
    let p = trained(PolicyKind::Gaussian).export(1, 0).unwrap();
    let dir = std::env::temp_dir().join(format!("imitate-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("p.safetensors");
    p.save(&path).unwrap();
    let mut q = Policy::load(&path, Some("reacher")).unwrap();
    let mut p = p;
    let (obs, _) = dataset(20);
    for mode in [ActMode::Deterministic, ActMode::Sample] {
        let (mut a, mut b) = (vec![0.0; 40], vec![0.0; 40]);
        p.act(&obs, &mut a, mode, &mut ChaCha8Rng::seed_from_u64(9));
        q.act(&obs, &mut b, mode, &mut ChaCha8Rng::seed_from_u64(9));
        assert_eq!(a, b);
    }
    assert_eq!(p.meta, q.meta);
    // A finite float flipped in the weights is caught by the recorded CRC-32.
    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    bytes[n - 6] ^= 0x01;
    std::fs::write(&path, &bytes).unwrap();
    let err = Policy::load(&path, Some("reacher")).unwrap_err();
    assert!(matches!(err, CheckpointError::Checksum { .. }), "{err}");
    assert!(err.to_string().contains("CRC-32"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_checkpoints_are_clear_errors() {
    let bytes = trained(PolicyKind::Deterministic)
        .export(1, 0)
        .unwrap()
        .to_safetensors();
    // Truncated.
    let err = Policy::from_safetensors(&bytes[..bytes.len() / 2], None).unwrap_err();
    assert!(matches!(err, CheckpointError::Corrupt(_)), "{err}");
    // Garbage.
    let err = Policy::from_safetensors(b"not a checkpoint at all", None).unwrap_err();
    assert!(matches!(err, CheckpointError::Corrupt(_)), "{err}");
    // Made for another env.
    let err = Policy::from_safetensors(&bytes, Some("pusher")).unwrap_err();
    assert!(
        err.to_string().contains("reacher") && err.to_string().contains("pusher"),
        "{err}"
    );
    // Corrupt weights: flip the last float to NaN.
    let mut nan = bytes.clone();
    let n = nan.len();
    nan[n - 4..].copy_from_slice(&f32::NAN.to_le_bytes());
    let err = Policy::from_safetensors(&nan, None).unwrap_err();
    assert!(matches!(err, CheckpointError::NonFinite { .. }), "{err}");
}

#[test]
fn sampling_spreads_around_the_mean() {
    let mut p = Trainer::new(meta(PolicyKind::Gaussian), 0.0, 1e-3, 5)
        .unwrap()
        .export(0, 0)
        .unwrap();
    let obs = vec![0.1; 3 * 2000];
    let mut mean = vec![0.0; 4000];
    let mut sample = vec![0.0; 4000];
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    p.act(&obs, &mut mean, ActMode::Deterministic, &mut rng);
    p.act(&obs, &mut sample, ActMode::Sample, &mut rng);
    // log_std 0 -> std 1 in unit space -> 2 for the second dimension (half-range 2).
    let var: f32 = sample
        .chunks(2)
        .zip(mean.chunks(2))
        .map(|(s, m)| (s[1] - m[1]).powi(2))
        .sum::<f32>()
        / 2000.0;
    assert!((var.sqrt() - 2.0).abs() < 0.15, "std {}", var.sqrt());
    assert_eq!(p.action_std(), vec![1.0, 2.0]);
}

#[test]
fn fast_tanh_matches_libm() {
    let mut worst = 0.0f32;
    let mut x = -12.0f32;
    while x < 12.0 {
        worst = worst.max((crate::mlp::fast_tanh(x) - x.tanh()).abs());
        x += 1e-3;
    }
    assert!(worst < 5e-7, "max error {worst}");
    assert_eq!(crate::mlp::fast_tanh(0.0), 0.0);
    assert!(crate::mlp::fast_tanh(f32::INFINITY) <= 1.0);
}

#[cfg(feature = "candle")]
#[test]
fn native_and_candle_backends_agree_step_for_step() {
    use crate::TrainBackend;
    let (obs, act) = dataset(300);
    for kind in [PolicyKind::Gaussian, PolicyKind::Deterministic] {
        let mut losses = Vec::new();
        for backend in [TrainBackend::Native, TrainBackend::Candle] {
            let mut t = Trainer::with_backend(meta(kind), -0.5, 3e-3, 7, backend).unwrap();
            t.set_normaliser(Normaliser::fit(&obs, 3));
            let (o, a) = t.prepare(&obs, &act);
            let mut l = vec![t.evaluate_loss(&o, &a).unwrap()];
            for _ in 0..5 {
                t.train(&o, &a, 20, 32).unwrap();
                l.push(t.evaluate_loss(&o, &a).unwrap());
            }
            losses.push(l);
        }
        for (n, c) in losses[0].iter().zip(&losses[1]) {
            assert!(
                (n - c).abs() < 2e-3 * (1.0 + c.abs()),
                "{kind:?}: native {:?} candle {:?}",
                losses[0],
                losses[1]
            );
        }
    }
}

fn ar_meta(bins: usize) -> PolicyMeta {
    PolicyMeta {
        kind: PolicyKind::Autoregressive,
        bins,
        action_low: vec![-1.0; 2],
        action_high: vec![1.0; 2],
        ..meta(PolicyKind::Autoregressive)
    }
}

/// The chain rule is exact: on an enumerable case (3 bins x 2 dims) the joint from the
/// per-dimension log-probs sums to one and matches what sequential sampling produces.
#[test]
fn autoregressive_factorisation_is_exact() {
    let mut p = Trainer::new(ar_meta(3), -0.5, 1e-3, 4)
        .unwrap()
        .export(1, 0)
        .unwrap();
    let obs = [0.3, -0.2, 0.9];
    let mut joint = [[0.0f32; 3]; 3];
    let mut total = 0.0;
    for (b0, row) in joint.iter_mut().enumerate() {
        for (b1, cell) in row.iter_mut().enumerate() {
            *cell = p.log_prob_bins(&obs, &[b0, b1]).exp();
            total += *cell;
        }
    }
    assert!((total - 1.0).abs() < 1e-5, "joint sums to {total}");
    let mut counts = [[0u32; 3]; 3];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let n = 30_000;
    let mut a = [0.0f32; 2];
    for _ in 0..n {
        p.act(&obs, &mut a, ActMode::Sample, &mut rng);
        let (b0, b1) = (p.meta.bin_of(a[0]), p.meta.bin_of(a[1]));
        counts[b0][b1] += 1;
    }
    for b0 in 0..3 {
        for b1 in 0..3 {
            let f = counts[b0][b1] as f32 / n as f32;
            assert!(
                (f - joint[b0][b1]).abs() < 0.015,
                "({b0},{b1}): sampled {f}, p {}",
                joint[b0][b1]
            );
        }
    }
}

/// Sampling order matters: with demonstrations whose two action dimensions are equal and
/// bimodal (both +0.8 or both -0.8), sampling the second dimension conditioned on the first
/// keeps them together; independent per-dimension sampling would mix them half the time.
#[test]
fn autoregressive_sampling_keeps_modes_together() {
    let mut obs = Vec::new();
    let mut act = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for _ in 0..2000 {
        let s: f32 = if rand::Rng::random::<bool>(&mut rng) {
            0.8
        } else {
            -0.8
        };
        obs.extend_from_slice(&[rand::Rng::random_range(&mut rng, -1.0..1.0f32), 0.5, -0.5]);
        act.extend_from_slice(&[s, s]);
    }
    let mut t = Trainer::new(ar_meta(10), -0.5, 3e-3, 2).unwrap();
    t.set_normaliser(Normaliser::fit(&obs, 3));
    let (o, a) = t.prepare(&obs, &act);
    t.train(&o, &a, 600, 128).unwrap();
    let mut p = t.export(1, 0).unwrap();
    let (mut together, mut positive) = (0, 0);
    let mut out = [0.0f32; 2];
    for i in 0..1000 {
        p.act(&obs[3 * i..3 * i + 3], &mut out, ActMode::Sample, &mut rng);
        together += (out[0].signum() == out[1].signum()) as u32;
        positive += (out[0] > 0.0) as u32;
    }
    assert!(together >= 950, "dims agree in {together}/1000 samples");
    assert!(
        (300..=700).contains(&positive),
        "first dim positive in {positive}/1000"
    );
    // The mean of the two modes (0) is never produced.
    p.act(&obs[..3], &mut out, ActMode::Deterministic, &mut rng);
    assert!(
        out[0].abs() > 0.5 && out[0].signum() == out[1].signum(),
        "{out:?}"
    );
}

#[test]
fn autoregressive_checkpoint_round_trip() {
    let p = Trainer::new(ar_meta(7), -0.5, 1e-3, 9)
        .unwrap()
        .export(2, 1)
        .unwrap();
    let bytes = p.to_safetensors();
    let mut q = Policy::from_safetensors(&bytes, Some("reacher")).unwrap();
    let mut p = p;
    let (obs, _) = dataset(30);
    let (mut a, mut b) = (vec![0.0; 60], vec![0.0; 60]);
    p.act(
        &obs,
        &mut a,
        ActMode::Sample,
        &mut ChaCha8Rng::seed_from_u64(5),
    );
    q.act(
        &obs,
        &mut b,
        ActMode::Sample,
        &mut ChaCha8Rng::seed_from_u64(5),
    );
    assert_eq!(a, b);
    assert_eq!(q.meta.bins, 7);
}

fn diffusion_meta(sampler: imitate_config::Sampler) -> PolicyMeta {
    PolicyMeta {
        kind: PolicyKind::Diffusion,
        hidden: vec![128, 128],
        activation: Activation::Relu,
        action_low: vec![-1.0; 2],
        action_high: vec![1.0; 2],
        diffusion: Some(crate::DiffusionMeta {
            obs_horizon: 2,
            pred_horizon: 4,
            action_horizon: 2,
            steps: 50,
            sampler,
            sampler_steps: 10,
            time_dim: 16,
        }),
        ..meta(PolicyKind::Diffusion)
    }
}

/// Trained on demonstrations whose actions are +0.8 or -0.8 at random (the same state
/// distribution for both), the diffusion policy produces both modes and not their mean,
/// with either sampler; a checkpoint plans the same chunk for the same seed.
#[test]
fn diffusion_learns_both_modes_and_round_trips() {
    use imitate_config::Sampler;
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut obs = Vec::new();
    let mut act = Vec::new();
    let mut keys = Vec::new();
    for e in 0..300u32 {
        let s: f32 = if rand::Rng::random::<bool>(&mut rng) {
            0.8
        } else {
            -0.8
        };
        for _ in 0..4 {
            obs.extend_from_slice(&[rand::Rng::random_range(&mut rng, -1.0..1.0f32), 0.2, -0.3]);
            act.extend_from_slice(&[s, -s]);
            keys.push((0, e));
        }
    }
    for sampler in [Sampler::Ddim, Sampler::Ddpm] {
        let mut t = Trainer::new(diffusion_meta(sampler), -0.5, 2e-3, 3).unwrap();
        t.set_normaliser(Normaliser::fit(&obs, 3));
        let (c, a) = t.prepare_dataset(&obs, &act, &keys);
        assert_eq!(c.len(), keys.len() * 2 * 3);
        assert_eq!(a.len(), keys.len() * 4 * 2);
        let before = t.evaluate_loss(&c, &a).unwrap();
        t.train(&c, &a, 1500, 128).unwrap();
        let after = t.evaluate_loss(&c, &a).unwrap();
        assert!(after < before, "{sampler:?}: loss {before} -> {after}");
        let mut p = t.export(1, 0).unwrap();
        let stack = [0.1, 0.2, -0.3, 0.1, 0.2, -0.3];
        let mut chunk = [0.0f32; 8];
        let (mut pos, mut neg, mut mid) = (0, 0, 0);
        for _ in 0..200 {
            p.plan(&stack, &mut chunk, &mut rng);
            match chunk[0] {
                x if x > 0.5 => pos += 1,
                x if x < -0.5 => neg += 1,
                _ => mid += 1,
            }
        }
        assert!(
            pos >= 40 && neg >= 40 && mid <= 30,
            "{sampler:?}: +{pos} -{neg} mid {mid}"
        );
        let mut q = Policy::from_safetensors(&p.to_safetensors(), None).unwrap();
        let (mut c1, mut c2) = ([0.0f32; 8], [0.0f32; 8]);
        p.plan(&stack, &mut c1, &mut ChaCha8Rng::seed_from_u64(1));
        q.plan(&stack, &mut c2, &mut ChaCha8Rng::seed_from_u64(1));
        assert_eq!(c1, c2);
        assert_eq!(q.meta.diffusion, p.meta.diffusion);
    }
}

#[test]
fn in_place_update_takes_new_weights_and_refuses_other_architectures() {
    let a = trained(PolicyKind::Gaussian).export(1, 0).unwrap();
    let mut t = trained(PolicyKind::Gaussian);
    let (obs, act) = dataset(100);
    let (o, y) = t.prepare(&obs, &act);
    t.train(&o, &y, 50, 32).unwrap();
    let mut b = t.export(2, 1).unwrap();
    let mut held = a.clone();
    held.update_from_safetensors(&b.to_safetensors()).unwrap();
    let (mut x1, mut x2) = (vec![0.0; 200], vec![0.0; 200]);
    held.act(
        &obs,
        &mut x1,
        ActMode::Deterministic,
        &mut ChaCha8Rng::seed_from_u64(0),
    );
    b.act(
        &obs,
        &mut x2,
        ActMode::Deterministic,
        &mut ChaCha8Rng::seed_from_u64(0),
    );
    assert_eq!(x1, x2);
    assert_eq!(held.meta.weights_version, 2);
    // Another architecture, or a corrupt tensor, changes nothing.
    let other = trained(PolicyKind::Deterministic)
        .export(3, 2)
        .unwrap()
        .to_safetensors();
    assert!(matches!(
        held.update_from_safetensors(&other),
        Err(CheckpointError::Architecture { .. })
    ));
    let mut nan = b.to_safetensors();
    let n = nan.len();
    nan[n - 4..].copy_from_slice(&f32::NAN.to_le_bytes());
    assert!(held.update_from_safetensors(&nan).is_err());
    held.act(
        &obs,
        &mut x1,
        ActMode::Deterministic,
        &mut ChaCha8Rng::seed_from_u64(0),
    );
    assert_eq!(x1, x2);
    assert_eq!(held.meta.weights_version, 2);
}

/// A trainer started from a checkpoint exports that checkpoint again (weights and
/// normaliser, every family), keeps learning from there, returns to it on
/// `reinitialise`, and refuses a checkpoint of another architecture, naming the fields.
#[test]
fn a_trainer_starts_from_a_checkpoint() {
    use imitate_config::Sampler;
    let (obs, act) = dataset(200);
    for m in [
        meta(PolicyKind::Gaussian),
        ar_meta(5),
        diffusion_meta(Sampler::Ddim),
    ] {
        let mut src = Trainer::new(m.clone(), -0.5, 3e-3, 1).unwrap();
        src.set_normaliser(Normaliser::fit(&obs, 3));
        let (o, a) = src.prepare_dataset(&obs, &act, &vec![(0, 0); 200]);
        src.train(&o, &a, 50, 32).unwrap();
        let saved = src.export(3, 1).unwrap();
        let bytes = saved.to_safetensors();
        let mut t = Trainer::from_policy(
            m.clone(),
            Policy::from_safetensors(&bytes, None).unwrap(),
            3e-3,
            9,
            crate::TrainBackend::Native,
        )
        .unwrap();
        assert!(t.initialised_from_checkpoint());
        let again = |t: &Trainer| {
            let mut p = t.export(3, 1).unwrap();
            // The trainer writes its own (the run's) metadata; what is compared is the
            // weights and normaliser. A diffusion trainer's EMA starts at the checkpoint's.
            p.meta = saved.meta.clone();
            p.to_safetensors()
        };
        assert_eq!(again(&t), bytes, "{:?}: not the checkpoint", m.kind);
        let (o, a) = t.prepare_dataset(&obs, &act, &vec![(0, 0); 200]);
        let before = t.evaluate_loss(&o, &a).unwrap();
        t.train(&o, &a, 50, 32).unwrap();
        assert_ne!(again(&t), bytes, "{:?}: training changed nothing", m.kind);
        assert!(before.is_finite());
        t.reinitialise().unwrap();
        assert_eq!(again(&t), bytes, "{:?}: reinitialise", m.kind);
    }
    let gaussian = trained(PolicyKind::Gaussian).export(1, 0).unwrap();
    let other = PolicyMeta {
        hidden: vec![16, 16],
        ..meta(PolicyKind::Deterministic)
    };
    let e = Trainer::from_policy(other, gaussian, 1e-3, 1, crate::TrainBackend::Native)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("policy.kind gaussian in the checkpoint, deterministic here")
            && e.contains("policy.hidden [16, 8] in the checkpoint, [16, 16] here"),
        "{e}"
    );
}

/// Resuming: `set_weights_from` takes a checkpoint's weights and normaliser but keeps the
/// model's own starting point, so `reinitialise` does not return to the checkpoint.
#[test]
fn set_weights_from_takes_a_checkpoint_without_making_it_the_start() {
    let saved = trained(PolicyKind::Gaussian).export(4, 2).unwrap();
    let mut t = Trainer::new(meta(PolicyKind::Gaussian), -0.5, 1e-3, 5).unwrap();
    t.set_weights_from(&saved).unwrap();
    assert!(!t.initialised_from_checkpoint());
    assert_eq!(t.normaliser(), &saved.normaliser);
    let bytes = |t: &Trainer| {
        let mut p = t.export(4, 2).unwrap();
        p.meta = saved.meta.clone();
        p.to_safetensors()
    };
    assert_eq!(bytes(&t), saved.to_safetensors());
    t.reinitialise().unwrap();
    assert_ne!(bytes(&t), saved.to_safetensors());
    let other = Policy::from_parts(
        PolicyMeta {
            hidden: vec![4],
            ..meta(PolicyKind::Gaussian)
        },
        saved.normaliser.clone(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
    );
    assert!(t.set_weights_from(&other).is_err());
}

/// A row's action does not depend on the batch it is computed in (what keeps runs
/// identical for any actor count and envs per actor): the same bits alone and in batches
/// of every size, for layer widths below, at and off multiples of 8. (A kernel that reads
/// each weight row once for four rows was tried, summing each row in the same order; on
/// this machine it was 2x slower per row, so inference stays one row at a time.)
#[test]
fn batched_inference_is_bit_identical_to_one_row_at_a_time() {
    let m = PolicyMeta {
        hidden: vec![13, 16, 9],
        ..meta(PolicyKind::Gaussian)
    };
    let (obs, act) = dataset(64);
    let mut t = Trainer::new(m, -0.5, 3e-3, 2).unwrap();
    t.set_normaliser(Normaliser::fit(&obs, 3));
    let (o, a) = t.prepare(&obs, &act);
    t.train(&o, &a, 20, 16).unwrap();
    let mut p = t.export(1, 0).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut alone = vec![0.0f32; 2 * 11];
    for r in 0..11 {
        p.act(
            &obs[r * 3..(r + 1) * 3],
            &mut alone[r * 2..(r + 1) * 2],
            ActMode::Deterministic,
            &mut rng,
        );
    }
    for n in 1..=11 {
        let mut batch = vec![0.0f32; 2 * n];
        p.act(&obs[..n * 3], &mut batch, ActMode::Deterministic, &mut rng);
        let same = batch
            .iter()
            .zip(&alone)
            .all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "batch of {n}: {batch:?} vs {:?}", &alone[..2 * n]);
    }
}

/// A trainer rebuilt from a checkpoint and its saved state trains on exactly as the one
/// that never stopped: the same parameters after more steps, bit for bit.
#[test]
fn a_restored_trainer_state_goes_on_exactly() {
    for kind in [PolicyKind::Gaussian, PolicyKind::Deterministic] {
        let (obs, act) = dataset(400);
        let mut a = Trainer::new(meta(kind), -0.5, 3e-3, 1).unwrap();
        a.set_normaliser(Normaliser::fit(&obs, 3));
        let (o, y) = a.prepare(&obs, &act);
        a.train(&o, &y, 40, 32).unwrap();
        let checkpoint = a.export(1, 0).unwrap();
        let state = a.state(0).expect("native trainers have a state");
        let state = crate::TrainerState::from_safetensors(&state.to_safetensors()).unwrap();
        // Another seed: everything that matters must come from the checkpoint and state.
        let mut b = Trainer::new(meta(kind), -0.5, 3e-3, 99).unwrap();
        b.set_weights_from(&checkpoint).unwrap();
        b.restore(&state).unwrap();
        a.train(&o, &y, 40, 32).unwrap();
        b.train(&o, &y, 40, 32).unwrap();
        let bits = |t: &Trainer| {
            t.export(2, 1)
                .unwrap()
                .parameters()
                .iter()
                .map(|x| x.to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(&a), bits(&b), "{kind:?}");
    }
}

/// Every inference kernel this CPU runs acts as the portable one to a tolerance, for
/// every policy family, at batch 1 and at a batch (the kernels sum in other orders, so
/// bit-identity is not asked; a sampled action draws the same noise on each).
#[test]
fn every_kernel_acts_as_the_portable_one() {
    use crate::kernel::Kernel;
    let wide = PolicyMeta {
        hidden: vec![70, 33, 9],
        ..meta(PolicyKind::Gaussian)
    };
    let nets = [
        Trainer::new(wide, -0.5, 3e-3, 1).unwrap(),
        trained(PolicyKind::Deterministic),
        Trainer::new(ar_meta(7), -0.5, 3e-3, 1).unwrap(),
        Trainer::new(diffusion_meta(imitate_config::Sampler::Ddim), -0.5, 3e-3, 1).unwrap(),
    ];
    let (obs, _) = dataset(16);
    for t in nets {
        let mut p = t.export(1, 0).unwrap();
        let kind = p.meta.kind;
        let ad = p.meta.act_dim;
        let acts = |p: &mut Policy, n: usize, mode: ActMode| {
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let mut a = vec![0.0f32; n * ad];
            p.act(&obs[..n * 3], &mut a, mode, &mut rng);
            a
        };
        assert_eq!(p.kernel(), crate::kernel::kernel());
        p.set_kernel(Kernel::Portable).unwrap();
        let want: Vec<_> = [1, 16]
            .map(|n| [ActMode::Deterministic, ActMode::Sample].map(|m| acts(&mut p, n, m)))
            .into();
        for k in Kernel::ALL {
            if p.set_kernel(k).is_err() {
                assert!(!k.available());
                continue;
            }
            for (i, n) in [1, 16].into_iter().enumerate() {
                for (j, m) in [ActMode::Deterministic, ActMode::Sample]
                    .into_iter()
                    .enumerate()
                {
                    let got = acts(&mut p, n, m);
                    for (w, g) in want[i][j].iter().zip(&got) {
                        assert!(
                            (w - g).abs() <= 1e-4 * w.abs().max(1.0),
                            "{kind:?} on {k:?}, batch {n}, {m:?}: {:?} vs {got:?}",
                            want[i][j]
                        );
                    }
                }
            }
        }
    }
}
