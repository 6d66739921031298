//! The `env` group: env steps per second, an actor's rows per second, labelling rates.

use super::*;

/// Raw env steps per second on this thread, random actions.
pub(crate) fn env_rate(id: &str, seconds: f64) -> anyhow::Result<f64> {
    let mut env = imitate_envs::make(id)?;
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut action = vec![0.0f32; env.spec().act_dim];
    let (mut steps, mut seed) = (0u64, 0u64);
    env.reset(seed, &mut obs);
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        for _ in 0..50 {
            for a in action.iter_mut() {
                *a = rng.random_range(-1.0..1.0);
            }
            if env.step(&action, &mut obs)?.done() {
                seed += 1;
                env.reset(seed, &mut obs);
            }
            steps += 1;
        }
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

/// Actor steps per second with K envs, batched policy inference (or the expert, with
/// `beta = 1`), row writing and publishing into shared memory (drained in-process).
pub(crate) fn actor_rate(seconds: f64, k: usize, beta: f32) -> anyhow::Result<f64> {
    // The guard is declared first, so every port is gone before it sweeps.
    let ns = Namespace::scratch();
    let wire = connect(
        &ns,
        bench_schema(imitate_envs::reacher::OBS_DIM),
        Role::Actor(0),
    )?;
    let mut rollout = imitate_actor::Rollout::new("reacher", k)?;
    let stride = rollout.layout().stride();
    let tx = wire.transitions_sender(256 * stride)?;
    let rx = wire.transitions_receiver()?;
    let mut policy = reacher_policy()?;
    let expert = imitate_expert::oracle_for("reacher")?;
    let episodes: Vec<u32> = (0..100_000).collect();
    let start = Instant::now();
    let mut steps = 0u64;
    let mut error = None;
    rollout.run(
        &episodes,
        imitate_actor::RolloutSettings {
            seed: 1,
            beta,
            mode: ActMode::Sample,
            record_rows: true,
            round: 0,
            on_policy: false,
            final_obs: false,
        },
        Some(&mut policy),
        Some(expert.as_ref()),
        |buf| {
            if buf.len() >= 256 * stride {
                let n = buf.len() / stride;
                let header = BatchHeader {
                    kind: batch_kind::ROWS,
                    rows: n as u32,
                    ..Default::default()
                };
                if let Err(e) = tx.send(header, buf) {
                    error = Some(e);
                    return false;
                }
                steps += n as u64;
                buf.clear();
                let _ = rx.drain(|_, _| {});
            }
            start.elapsed().as_secs_f64() < seconds
        },
        |_| {},
    )?;
    if let Some(e) = error {
        return Err(e.into());
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

/// Oracle labels per second on this thread (reacher observations from real episodes).
pub(crate) fn label_rate(seconds: f64) -> anyhow::Result<f64> {
    let oracle = imitate_expert::oracle_for("reacher")?;
    let mut env = imitate_envs::make("reacher")?;
    let mut obs = vec![0.0; 10 * 50];
    for (seed, o) in obs.chunks_exact_mut(10).enumerate() {
        env.reset(seed as u64, o);
    }
    let mut labels = vec![0.0f32; 2 * 50];
    let mut n = 0u64;
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        for _ in 0..100 {
            for (i, (o, a)) in obs
                .chunks_exact(10)
                .zip(labels.chunks_exact_mut(2))
                .enumerate()
            {
                oracle.act(o, i as u64, a);
            }
            n += 50;
        }
    }
    std::hint::black_box(&labels);
    Ok(n as f64 / start.elapsed().as_secs_f64())
}

/// Labels/s of a 64x64 Gaussian policy as the expert (`expert.kind = "policy"`), as the
/// labeller calls it: one `act_batch` per 256-row batch of reacher observations.
pub(crate) fn policy_label_rate(
    seconds: f64,
    kernel: imitate_policy::kernel::Kernel,
) -> anyhow::Result<f64> {
    use imitate_expert::Oracle as _;
    let mut policy = Trainer::new(bench_meta(vec![64, 64]), -0.5, 1e-3, 1)?.export(1, 0)?;
    policy.set_kernel(kernel).map_err(anyhow::Error::msg)?;
    let (od, ad) = (policy.meta.obs_dim, policy.meta.act_dim);
    let expert = imitate_expert::PolicyExpert::new(policy);
    let rows = 256;
    let obs: Vec<f32> = (0..rows * od)
        .map(|i| ((i * 37) % 19) as f32 * 0.1 - 0.9)
        .collect();
    let keys = vec![0u64; rows];
    let mut labels = vec![0.0f32; rows * ad];
    let mut n = 0u64;
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        for _ in 0..20 {
            expert.act_batch(&obs, &keys, &mut labels);
            n += rows as u64;
        }
    }
    std::hint::black_box(&labels);
    Ok(n as f64 / start.elapsed().as_secs_f64())
}

/// Env steps/s per core, actor steps/s, batch-1 and batch-8 inference.
pub(crate) fn env_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let env = planar_figures(settings, figs)?;
    legged_figures(settings, figs)?;
    let (r, secs) = (settings.repeats(), settings.seconds());
    let actor = repeat(r, || actor_rate(secs, 8, 0.0))?;
    note!("actor: {actor:.0} steps/s");
    figs.push(
        Figure::new(
            "env",
            "actor steps/s, one core, K = 8, policy 64x64 + publishing",
            "steps/s",
            actor,
        )
        .against(env, "raw env rate measured above", actor / env)
        .goal(">= 50% of raw env rate", actor >= 0.5 * env),
    );
    inference_figures(settings, figs)
}

/// The reacher, point-maze and pusher envs' steps/s (against Gymnasium's where the peers
/// ran); the reacher's rate.
fn planar_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<f64> {
    let (r, secs) = (settings.repeats(), settings.seconds());
    let env = repeat(r, || env_rate("reacher", secs))?;
    note!("env: {env:.0} steps/s");
    let peers = settings.peers();
    let reacher = Figure::new(
        "env",
        "reacher env steps/s, one core, random actions",
        "steps/s",
        env,
    );
    figs.push(
        match peers.and_then(|p| p.get("gym.reacher_v5.steps_per_s")) {
            Some(gym) => reacher.against(
                gym,
                "Gymnasium Reacher-v5 on MuJoCo, Python loop, measured now",
                env / gym,
            ),
            None => reacher.quoted(32_000.0, "Gymnasium Reacher-v5 on MuJoCo, Python loop"),
        },
    );
    for id in [
        "pointmaze-umaze",
        "pointmaze-medium",
        "pointmaze-fork",
        "pusher",
    ] {
        let rate = repeat(r, || env_rate(id, secs))?;
        let fig = Figure::new(
            "env",
            format!("{id} env steps/s, one core, random actions"),
            "steps/s",
            rate,
        );
        let gym = (id == "pointmaze-umaze")
            .then(|| peers.and_then(|p| p.get("gym.pointmaze_umaze.steps_per_s")))
            .flatten();
        figs.push(match gym {
            Some(g) => fig.against(
                g,
                "Gymnasium-Robotics PointMaze_UMaze-v3 on MuJoCo, Python loop, measured now",
                rate / g,
            ),
            None => fig,
        });
    }
    Ok(env)
}

/// The legged robots' steps/s against Gymnasium's MuJoCo models.
fn legged_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (r, secs) = (settings.repeats(), settings.seconds());
    let peers = settings.peers();
    // The legged robots against Gymnasium's MuJoCo models, random actions (hopper and
    // walker fall within ~20 steps, so resets are in both figures).
    for (id, key, peer) in [
        ("hopper", "gym.hopper_v5.steps_per_s", "Hopper-v5"),
        ("walker", "gym.walker2d_v5.steps_per_s", "Walker2d-v5"),
        (
            "cheetah",
            "gym.halfcheetah_v5.steps_per_s",
            "HalfCheetah-v5",
        ),
    ] {
        let rate = repeat(r, || env_rate(id, secs))?;
        note!("{id}: {rate:.0} steps/s");
        let fig = Figure::new(
            "env",
            format!("{id} env steps/s, one core, random actions"),
            "steps/s",
            rate,
        );
        figs.push(match peers.and_then(|p| p.get(key)) {
            Some(g) => fig
                .against(
                    g,
                    format!("Gymnasium {peer} on MuJoCo, Python loop, measured now"),
                    rate / g,
                )
                .goal(format!(">= 1x Gymnasium {peer}"), rate >= g),
            None => fig,
        });
    }
    Ok(())
}

/// This core's rate of reading a buffer of `bytes` over and over (its floats summed into
/// 64 accumulators, 8 vectors of AVX2: enough independent adds that the loads, not the
/// adds' latency, set the pace), in GB/s: the limit of a product that reads each weight
/// once, as batch-1 inference does, when the weights do not fit in L1.
pub(crate) fn cache_read_gbs(bytes: usize, seconds: f64) -> f64 {
    #[inline(always)]
    fn sum(xs: &[f32]) -> f32 {
        let mut acc = [0.0f32; 64];
        for c in xs.chunks_exact(64) {
            for i in 0..64 {
                acc[i] += c[i];
            }
        }
        acc.iter().sum()
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn sum_avx2(xs: &[f32]) -> f32 {
        sum(xs)
    }
    let xs: Vec<f32> = (0..bytes / 4).map(|i| (i % 7) as f32).collect();
    #[cfg(target_arch = "x86_64")]
    let avx2 = std::arch::is_x86_feature_detected!("avx2");
    #[cfg(not(target_arch = "x86_64"))]
    let avx2 = false;
    let pass = |xs: &[f32]| {
        if avx2 {
            // SAFETY: the CPU has AVX2 (checked above).
            #[cfg(target_arch = "x86_64")]
            return unsafe { sum_avx2(xs) };
        }
        sum(xs)
    };
    let mut total = pass(&xs); // warm: the buffer in the caches
    let (mut n, start) = (0usize, Instant::now());
    while start.elapsed().as_secs_f64() < seconds {
        for _ in 0..50 {
            total += pass(std::hint::black_box(&xs));
        }
        n += 50;
    }
    std::hint::black_box(total);
    (n * xs.len() * 4) as f64 / start.elapsed().as_secs_f64() / 1e9
}

/// Policy inference latency, batch 1 (against PyTorch's) and per row of a batch of 8, on
/// every kernel this CPU runs (the others forced, as `IMITATE_KERNEL` would), each against
/// the FLOP-limit time: the net's multiply-adds at the rate this core's gemm reaches on a
/// large product, measured beside them.
fn inference_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    use imitate_policy::kernel::Kernel;
    let r = settings.repeats();
    let peers = settings.peers();
    let calls = settings.pick(300, 2000, 20_000);
    let dims = [11usize, 256, 256, 2];
    let flop: f64 = dims.windows(2).map(|w| 2.0 * (w[0] * w[1]) as f64).sum();
    // The limit before and after, as this machine's speed wanders: their mean.
    let probe_s = settings.pick(0.05, 0.3, 1.0);
    let before = crate::learner::gemm_probe_gflops(probe_s);
    // This process's kernel first (IMITATE_KERNEL's or the best), then the others.
    let mut measured = Vec::new();
    for k in Kernel::this_then_others() {
        let lat = repeat(r, || {
            batch_latency_of(
                bench_meta(vec![256, 256]),
                1,
                calls,
                ActMode::Deterministic,
                k,
            )
        })?;
        let batch = repeat(r, || {
            batch_latency_of(
                bench_meta(vec![256, 256]),
                8,
                calls / 4,
                ActMode::Deterministic,
                k,
            )
        })?;
        measured.push((k, lat, batch / 8.0));
    }
    let gflops = (before + crate::learner::gemm_probe_gflops(probe_s)) / 2.0;
    let limit = flop / (gflops * 1e3);
    // Batch 1 reads each weight once: its other limit is the weights' bytes at the rate
    // this core reads a buffer of their size (it does not fit in L1).
    let weights_bytes = 4.0
        * dims
            .windows(2)
            .map(|w| (w[0] * w[1] + w[1]) as f64)
            .sum::<f64>();
    let gbs = cache_read_gbs(weights_bytes as usize, probe_s);
    let read_limit = weights_bytes / (gbs * 1e3);
    let limit_label = format!(
        "{:.0} kFLOP at this core's gemm rate, {gflops:.0} GFLOP/s (measured now): {limit:.2} us",
        flop / 1e3
    );
    for (i, (k, lat, per_row)) in measured.into_iter().enumerate() {
        let which = if i == 0 {
            format!("{} kernel, this process's", k.name())
        } else {
            format!("{} kernel, forced", k.name())
        };
        let fig = Figure::new(
            "env",
            format!("policy inference latency, batch 1, 11-256-256-2 ({which})"),
            "us",
            lat,
        );
        let fig = match (i, peers.and_then(|p| p.get("torch.infer.b1_us"))) {
            (0, Some(t)) => fig.against(t, "PyTorch, one thread, no_grad, measured now", t / lat),
            (0, None) => fig.quoted(26.4, "PyTorch 2.15, one thread, no_grad"),
            _ => fig.against(limit, limit_label.clone(), lat / limit),
        };
        figs.push(fig.goal(
            format!("<= 2.5x the FLOP limit ({limit:.2} us)"),
            lat <= 2.5 * limit,
        ));
        figs.push(
            Figure::new(
                "env",
                format!(
                    "  the same against reading its weights once, {} kernel",
                    k.name()
                ),
                "us",
                lat,
            )
            .against(
                read_limit,
                format!(
                    "{:.0} KB at this core's read rate for a buffer that size, {gbs:.0} GB/s \
                     (measured now): {read_limit:.2} us",
                    weights_bytes / 1024.0
                ),
                lat / read_limit,
            ),
        );
        figs.push(
            Figure::new(
                "env",
                format!("  per row at batch 8 (an actor's K), {} kernel", k.name()),
                "us",
                per_row,
            )
            .against(limit, limit_label.clone(), per_row / limit)
            .goal(
                format!("<= 2.5x the FLOP limit ({limit:.2} us)"),
                per_row <= 2.5 * limit,
            ),
        );
    }
    Ok(())
}
