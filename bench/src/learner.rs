//! The `learner` group: inference and plan latency, training rates on both backends against the GEMM probe, and the dataset's growth in memory.

use super::*;

/// Microseconds to take a ~100k-parameter checkpoint into a held policy (in place).
pub(crate) fn parse_latency_us(calls: usize) -> anyhow::Result<f64> {
    let bytes = Trainer::new(bench_meta(vec![256, 384]), -0.5, 1e-3, 1)?
        .export(1, 0)?
        .to_safetensors();
    let mut held = Policy::from_safetensors(&bytes, None)?;
    let mut times = Vec::with_capacity(calls);
    for _ in 0..calls {
        let t = Instant::now();
        held.update_from_safetensors(&bytes)?;
        times.push(t.elapsed().as_secs_f64() * 1e6);
    }
    std::hint::black_box(&held);
    Ok(median(times))
}

pub(crate) fn inference_latency_of(
    meta: PolicyMeta,
    calls: usize,
    mode: ActMode,
) -> anyhow::Result<f64> {
    batch_latency_of(meta, 1, calls, mode, imitate_policy::kernel::kernel())
}

/// Median microseconds of one inference call on `rows` observations at once, on `kernel`.
pub(crate) fn batch_latency_of(
    meta: PolicyMeta,
    rows: usize,
    calls: usize,
    mode: ActMode,
    kernel: imitate_policy::kernel::Kernel,
) -> anyhow::Result<f64> {
    let mut p = Trainer::new(meta, -0.5, 1e-3, 1)?.export(1, 0)?;
    p.set_kernel(kernel).map_err(anyhow::Error::msg)?;
    let obs: Vec<f32> = (0..rows * 11).map(|i| (i % 7) as f32 * 0.1).collect();
    let mut act = vec![0.0f32; rows * 2];
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut times = Vec::with_capacity(calls);
    for _ in 0..calls {
        let t = Instant::now();
        p.act(&obs, &mut act, mode, &mut rng);
        times.push(t.elapsed().as_secs_f64() * 1e6);
    }
    std::hint::black_box(act);
    Ok(median(times))
}

/// The benchmark net as an autoregressive policy (10 bins per dimension).
pub(crate) fn bench_ar_meta() -> PolicyMeta {
    PolicyMeta {
        kind: PolicyKind::Autoregressive,
        bins: 10,
        ..bench_meta(vec![256, 256])
    }
}

/// A diffusion policy on a reacher-sized problem (obs 11, act 2), 256-256 relu.
pub(crate) fn bench_diffusion_meta(sampler: imitate_config::Sampler) -> PolicyMeta {
    PolicyMeta {
        kind: PolicyKind::Diffusion,
        activation: Activation::Relu,
        diffusion: Some(imitate_policy::DiffusionMeta {
            obs_horizon: 2,
            pred_horizon: 16,
            action_horizon: 8,
            steps: 100,
            sampler,
            sampler_steps: 10,
            time_dim: 16,
        }),
        ..bench_meta(vec![256, 256])
    }
}

/// Median microseconds of one diffusion decision (a whole chunk) on this thread.
pub(crate) fn plan_latency_us(
    sampler: imitate_config::Sampler,
    calls: usize,
) -> anyhow::Result<f64> {
    let mut p = Trainer::new(bench_diffusion_meta(sampler), -0.5, 1e-3, 1)?.export(1, 0)?;
    let stack = [0.1f32; 22];
    let mut chunk = [0.0f32; 32];
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut times = Vec::with_capacity(calls);
    for _ in 0..calls {
        let t = Instant::now();
        p.plan(&stack, &mut chunk, &mut rng);
        times.push(t.elapsed().as_secs_f64() * 1e6);
    }
    std::hint::black_box(chunk);
    Ok(median(times))
}

/// Diffusion training samples/s: the learner's rows are (observation stack, chunk).
pub(crate) fn diffusion_train_rate(seconds: f64) -> anyhow::Result<f64> {
    let mut t = Trainer::new(
        bench_diffusion_meta(imitate_config::Sampler::Ddim),
        -0.5,
        1e-3,
        1,
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let n = 5_000;
    let cond: Vec<f32> = (0..n * 22).map(|_| rng.random_range(-1.0..1.0)).collect();
    let chunks: Vec<f32> = (0..n * 32).map(|_| rng.random_range(-1.0..1.0)).collect();
    train_rate(&mut t, &cond, &chunks, seconds, 256)
}

/// Learner BC samples per second on the benchmark MLP (batch 256, one thread).
pub(crate) fn learner_rate(
    seconds: f64,
    backend: imitate_policy::TrainBackend,
) -> anyhow::Result<f64> {
    learner_rate_of(bench_meta(vec![256, 256]), seconds, backend, 1, 256)
}

pub(crate) fn learner_rate_of(
    meta: PolicyMeta,
    seconds: f64,
    backend: imitate_policy::TrainBackend,
    threads: usize,
    batch: usize,
) -> anyhow::Result<f64> {
    let mut t = Trainer::with_backend(meta, -0.5, 1e-3, 1, backend)?;
    t.set_threads(threads)?;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let n = 10_000;
    let obs: Vec<f32> = (0..n * 11).map(|_| rng.random_range(-1.0..1.0)).collect();
    let act: Vec<f32> = (0..n * 2).map(|_| rng.random_range(-1.0..1.0)).collect();
    train_rate(&mut t, &obs, &act, seconds, batch)
}

/// Training samples/s of `t` on rows `(x, y)`, after a few warm-up steps.
pub(crate) fn train_rate(
    t: &mut Trainer,
    x: &[f32],
    y: &[f32],
    seconds: f64,
    batch: usize,
) -> anyhow::Result<f64> {
    t.train(x, y, 5, batch)?;
    let start = Instant::now();
    let mut steps = 0;
    while start.elapsed().as_secs_f64() < seconds {
        t.train(x, y, 10, batch)?;
        steps += 10;
    }
    Ok(steps as f64 * batch as f64 / start.elapsed().as_secs_f64())
}

/// Floating-point operations one training sample costs in the native step's matrix
/// products, for layer widths `dims`: the forward (2 in x out per layer), the weight
/// gradients (the same again) and the input gradients of every layer but the first (which
/// the step does not compute).
pub(crate) fn train_flops_per_sample(dims: &[usize]) -> f64 {
    let layers: Vec<f64> = dims.windows(2).map(|w| (w[0] * w[1]) as f64).collect();
    let all: f64 = layers.iter().sum();
    2.0 * all + 2.0 * all + 2.0 * (all - layers[0])
}

/// This core's f32 matrix-product rate: one 1024x256 by 256x256 product through the same
/// gemm the trainer uses, repeated for `seconds`, in GFLOP/s.
pub(crate) fn gemm_probe_gflops(seconds: f64) -> f64 {
    let (m, k, n) = (1024usize, 256usize, 256usize);
    let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
    let mut c = vec![0.0f32; m * n];
    let mut run = || {
        // SAFETY: row-major m x k, k x n and m x n buffers of exactly those sizes.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                1,
                n as isize,
                false,
                a.as_ptr(),
                1,
                k as isize,
                b.as_ptr(),
                1,
                n as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            )
        }
    };
    for _ in 0..5 {
        run();
    }
    let start = Instant::now();
    let mut calls = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        run();
        calls += 1;
    }
    calls as f64 * 2.0 * (m * k * n) as f64 / start.elapsed().as_secs_f64() / 1e9
}

/// What growing a learner's dataset round by round costs, measured in its own process.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub(crate) struct DatasetGrowth {
    /// `(rows stored after the round, seconds of learner work besides the gradient steps)`
    /// per round: aggregating the round (split, normalise, append) and its validation loss.
    pub(crate) overhead: Vec<(usize, f64)>,
    /// Seconds of the round's 50 gradient steps, for scale.
    pub(crate) train: Vec<f64>,
    /// Bytes of prepared rows held at the end.
    pub(crate) data_bytes: usize,
    /// The model's parameter bytes (parameters, gradients, two Adam moments).
    pub(crate) model_bytes: usize,
    /// Peak resident memory of the process (VmHWM) and its resident memory before the
    /// first round (the binary, its libraries, the model).
    pub(crate) peak_rss: usize,
    pub(crate) base_rss: usize,
}

pub(crate) fn proc_status_kb(key: &str) -> usize {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|t| {
            t.lines()
                .find_map(|l| l.strip_prefix(key))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}

/// Grows a reacher learner's dataset to `target` rows in rounds of `per_round` (episodes
/// of 50 steps, 10% held out), as the learner does: per round, aggregate, validation loss
/// and 50 Adam steps of batch 256 on the default 64x64 policy.
pub(crate) fn dataset_growth(target: usize, per_round: usize) -> anyhow::Result<DatasetGrowth> {
    use imitate_learner::{Dataset, RoundRows};
    let mut meta = bench_meta(vec![64, 64]);
    meta.obs_dim = imitate_envs::reacher::OBS_DIM;
    let (od, ad) = (meta.obs_dim, meta.act_dim);
    let params = meta.parameter_count();
    let mut trainer = Trainer::new(meta, -0.5, 1e-3, 1)?;
    let mut data = Dataset::new(&trainer, 0.1);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let base_rss = proc_status_kb("VmRSS:") * 1024;
    let (mut overhead, mut train) = (Vec::new(), Vec::new());
    let mut round = 0u32;
    while data.len() < target {
        let mut rows = RoundRows::default();
        let (mut obs, mut act) = (vec![0.0f32; od], vec![0.0f32; ad]);
        for i in 0..per_round {
            obs.iter_mut()
                .for_each(|v| *v = rng.random_range(-1.0..1.0));
            act.iter_mut()
                .for_each(|v| *v = rng.random_range(-1.0..1.0));
            rows.push((i / 50) as u32, (i % 50) as u32, &obs, &act);
        }
        let start = Instant::now();
        if round == 0 {
            trainer.set_normaliser(imitate_policy::Normaliser::fit(&rows.obs, od));
        }
        rows.sort();
        data.append_round(round, &rows, &trainer);
        drop(rows);
        let sample =
            imitate_policy::Strided::new(&data.validation, imitate_learner::VALIDATION_ROWS);
        trainer.evaluate_loss_on(&sample)?;
        overhead.push((data.len(), start.elapsed().as_secs_f64()));
        let t = Instant::now();
        trainer.train_on(&data.train, 50, 256)?;
        train.push(t.elapsed().as_secs_f64());
        round += 1;
    }
    Ok(DatasetGrowth {
        overhead,
        train,
        data_bytes: data.bytes(),
        model_bytes: params * 4 * 4,
        peak_rss: proc_status_kb("VmHWM:") * 1024,
        base_rss,
    })
}

/// Runs the dataset growth peer to `rows` rows in a process of its own.
pub(crate) fn dataset_growth_in_process_of_its_own(rows: usize) -> anyhow::Result<DatasetGrowth> {
    let out = SelfExe::current()?
        .command()
        .args(["bench-peer", "dataset", "--index"])
        .arg((rows / 1000).to_string())
        .stderr(Stdio::inherit())
        .output()?;
    anyhow::ensure!(out.status.success(), "dataset peer failed: {}", out.status);
    Ok(serde_json::from_slice(&out.stdout)?)
}

/// Training samples/s per family and backend (beside PyTorch), decision latencies.
pub(crate) fn learner_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (r, secs) = (settings.repeats(), settings.seconds());
    let ours = repeat(r, || {
        learner_rate(secs * 2.0, imitate_policy::TrainBackend::Native)
    })?;
    note!("learner: {ours:.0} samples/s");
    mlp_figures(settings, ours, figs)?;
    other_kind_figures(settings, figs)?;
    if !imitate_policy::HAS_CANDLE {
        note!(
            "learner: the candle backend's figure skipped: {}",
            imitate_policy::NO_CANDLE
        );
        return Ok(());
    }
    let candle = repeat(r, || {
        learner_rate(secs * 2.0, imitate_policy::TrainBackend::Candle)
    })?;
    figs.push(
        Figure::new(
            "learner",
            "BC samples/s, same net, candle backend (train.backend = candle)",
            "samples/s",
            candle,
        )
        .against(ours, "native backend above", candle / ours),
    );
    Ok(())
}

/// The MLP's training rate at 1 and 2 threads, batch 256 and 1024 (`ours`: 1 thread,
/// 256, measured already), against PyTorch's, and the arithmetic rate of a step.
fn mlp_figures(settings: &Settings, ours: f64, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (r, secs) = (settings.repeats(), settings.seconds());
    let peers = settings.peers();
    let probe = gemm_probe_gflops(settings.pick(0.05, 0.3, 1.0));
    for (threads, batch) in [(1, 256), (2, 256), (1, 1024), (2, 1024)] {
        let rate = if (threads, batch) == (1, 256) {
            ours
        } else {
            repeat(r, || {
                learner_rate_of(
                    bench_meta(vec![256, 256]),
                    secs * 2.0,
                    imitate_policy::TrainBackend::Native,
                    threads,
                    batch,
                )
            })?
        };
        note!("learner: {rate:.0} samples/s at {threads} thread(s), batch {batch}");
        let fig = Figure::new(
            "learner",
            format!("BC samples/s, 11-256-256-2 tanh, batch {batch}, {threads} thread(s)"),
            "samples/s",
            rate,
        );
        figs.push(
            match peers.and_then(|p| p.get(&format!("torch.train.t{threads}.b{batch}"))) {
                Some(t) => fig
                    .against(t, "PyTorch, same net and settings, measured now", rate / t)
                    .goal(">= 1.1x PyTorch", rate >= 1.1 * t),
                None => match (threads, batch) {
                    (1, 256) => fig.quoted(127_000.0, "PyTorch 2.15, one thread"),
                    (2, 256) => fig.quoted(152_000.0, "PyTorch 2.15, two threads"),
                    (1, 1024) => fig.quoted(190_000.0, "PyTorch 2.15, one thread"),
                    _ => fig.quoted(284_000.0, "PyTorch 2.15, two threads"),
                },
            },
        );
        if threads == 1 {
            let gflops = rate * train_flops_per_sample(&[11, 256, 256, 2]) / 1e9;
            figs.push(
                Figure::new(
                    "learner",
                    format!(
                        "  arithmetic of that step (matrix products it computes), batch {batch}"
                    ),
                    "GFLOP/s",
                    gflops,
                )
                .against(
                    probe,
                    "one gemm 1024x256x256 on this core, measured now",
                    gflops / probe,
                ),
            );
        }
    }
    Ok(())
}

/// The autoregressive and diffusion policies: training rates and decision latencies.
fn other_kind_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (r, secs) = (settings.repeats(), settings.seconds());
    let ar = repeat(r, || {
        learner_rate_of(
            bench_ar_meta(),
            secs * 2.0,
            imitate_policy::TrainBackend::Native,
            1,
            256,
        )
    })?;
    figs.push(Figure::new(
        "learner",
        "BC samples/s, autoregressive 2 heads x 256-256, 10 bins",
        "samples/s",
        ar,
    ));
    let dtrain = repeat(r, || diffusion_train_rate(secs * 2.0))?;
    figs.push(Figure::new(
        "learner",
        "BC samples/s, diffusion 256-256 relu, chunk 16 x 2, obs stack 2",
        "samples/s",
        dtrain,
    ));
    for (sampler, calls) in [
        (imitate_config::Sampler::Ddim, settings.pick(5, 50, 500)),
        (imitate_config::Sampler::Ddpm, settings.pick(2, 10, 100)),
    ] {
        let lat = repeat(r, || plan_latency_us(sampler, calls))?;
        figs.push(Figure::new(
            "learner",
            format!("diffusion decision latency (one 16-step chunk), {sampler:?}"),
            "us",
            lat,
        ));
    }
    let calls = settings.pick(300, 2000, 20_000);
    let ar_lat = repeat(r, || {
        inference_latency_of(bench_ar_meta(), calls, ActMode::Sample)
    })?;
    figs.push(Figure::new(
        "learner",
        "autoregressive inference latency, batch 1, sampled",
        "us",
        ar_lat,
    ));
    Ok(())
}
