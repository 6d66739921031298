//! `imitate bench`: the figures users feel, each beside its reference and goal.
//!
//! Every figure is the median of repeated measurements. Ratios compare with a reference
//! measured in the same run (PyTorch, when importable); a peer that did not run here is
//! printed as "quoted: source", with no ratio and no verdict relative to it.
//! Benchmarks print and write files; they never fail on a time.
//!
//! This library runs inside the `imitate` binary (`imitate bench`): multi-process figures
//! re-execute it, as `imitate bench-peer` processes and as real `imitate run`s. It uses the
//! product's own pieces: the actor's [`imitate_actor::Rollout`] and weight swap
//! ([`imitate_actor::HeldPolicy`]), the learner's `log.csv` reader, and
//! [`Namespace::scratch`] for every namespace of its own.

use imitate_protocol::exe::SelfExe;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use imitate_config::{Activation, PolicyKind};
use imitate_learner::RoundRecord;
use imitate_policy::{ActMode, Policy, PolicyMeta, Trainer};
use imitate_protocol::messages::{BatchHeader, WeightsHeader, batch_kind, report_kind};
use imitate_protocol::{Namespace, Role, Schema, Shutdown, WaitOutcome, Wire, ipc};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// A benchmark's progress note (a figure as it is measured) on stderr, above the
/// progress bar when one is drawn.
macro_rules! note {
    ($($t:tt)*) => {
        crate::note_line(&format!($($t)*))
    };
}

/// The bar over the groups of a `bench` run (drawn only on a terminal).
static BAR: std::sync::Mutex<Option<imitate_viz::Progress>> = std::sync::Mutex::new(None);

fn note_line(line: &str) {
    match BAR.lock().ok().as_deref() {
        Some(Some(bar)) => bar.eprintln(line),
        _ => eprintln!("{line}"),
    }
}

/// A benchmark's connection to its own namespace, as a process of it (stops on Ctrl-C).
fn connect(ns: &Namespace, schema: Schema, role: Role) -> anyhow::Result<Wire<ipc::Service>> {
    Ok(Wire::connect(ns, schema, role, Shutdown::on_signals())?)
}

/// One line of the table.
#[derive(Debug, Clone, Serialize)]
pub struct Figure {
    pub group: &'static str,
    pub figure: String,
    pub unit: &'static str,
    pub measured: f64,
    /// The figure it is compared with, and where that comes from.
    pub reference: Option<f64>,
    pub reference_note: String,
    pub goal: String,
    /// measured / reference (or reference / measured for latencies, so > 1 is better).
    pub ratio: Option<f64>,
    pub goal_met: Option<bool>,
    /// The budget it was measured on: "full", "quick", or "smoke" (a figure of a smoke
    /// run measures nothing and has no verdict).
    pub budget: &'static str,
}

pub struct Settings {
    pub quick: bool,
    /// The smallest budgets (implies `quick`): proves every benchmark runs end to end (the
    /// test suite's check); its figures measure nothing and the outputs say so.
    pub smoke: bool,
    pub out: PathBuf,
    /// The Python that runs `bench/python/peers.py` (a venv made by
    /// `bench/python/setup.sh`, or its `bin/python`); `None`: peers are quoted.
    pub python: Option<PathBuf>,
    /// The peers' figures, measured once per bench run when first needed.
    peers: std::cell::OnceCell<Option<PythonPeers>>,
}

impl Settings {
    pub fn new(quick: bool, out: PathBuf, python: Option<PathBuf>) -> Self {
        Self {
            quick,
            smoke: false,
            out,
            python,
            peers: std::cell::OnceCell::new(),
        }
    }

    /// The Python peers' figures, measured in this bench run (once), if a Python was given
    /// and the script ran.
    fn peers(&self) -> Option<&PythonPeers> {
        self.peers
            .get_or_init(|| {
                let python = self.python.as_ref()?;
                match PythonPeers::measure(python, self.quick) {
                    Ok(p) => Some(p),
                    Err(e) => {
                        note!("python peers: {e:#}; their figures are quoted");
                        None
                    }
                }
            })
            .as_ref()
    }
}

/// What `bench/python/peers.py` measured: `key value` lines, `skip.KEY reason` for a peer
/// that could not run, `version.PKG V` and `python V`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PythonPeers {
    pub values: std::collections::BTreeMap<String, f64>,
    pub skipped: std::collections::BTreeMap<String, String>,
    pub versions: std::collections::BTreeMap<String, String>,
}

impl PythonPeers {
    /// Runs the peers script with `python` (a venv folder or an interpreter).
    fn measure(python: &Path, quick: bool) -> anyhow::Result<Self> {
        Self::run_script(python, "peers.py", quick, &[])
    }

    /// Runs `bench/python/SCRIPT [--quick] ARGS...` with `python` and reads its lines.
    fn run_script(
        python: &Path,
        script: &str,
        quick: bool,
        args: &[String],
    ) -> anyhow::Result<Self> {
        let exe = python_exe(python);
        let script = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("python")
            .join(script);
        anyhow::ensure!(
            script.is_file(),
            "{} is missing (the benchmarks run from a checkout)",
            script.display()
        );
        note!(
            "python peers: running {} {}",
            exe.display(),
            script.display()
        );
        let mut cmd = Command::new(&exe);
        cmd.arg(&script).args(args).stderr(Stdio::inherit());
        if quick {
            cmd.arg("--quick");
        }
        let out = cmd
            .output()
            .with_context(|| format!("cannot run {}", exe.display()))?;
        anyhow::ensure!(
            out.status.success(),
            "{} failed ({})",
            script.display(),
            out.status
        );
        Ok(Self::parse(&String::from_utf8_lossy(&out.stdout)))
    }

    fn parse(text: &str) -> Self {
        let mut p = Self::default();
        for line in text.lines() {
            let Some((key, value)) = line.trim().split_once(char::is_whitespace) else {
                continue;
            };
            let value = value.trim();
            if let Some(k) = key.strip_prefix("skip.") {
                p.skipped.insert(k.to_owned(), value.to_owned());
            } else if let Some(k) = key.strip_prefix("version.") {
                p.versions.insert(k.to_owned(), value.to_owned());
            } else if key == "python" {
                p.versions.insert("python".into(), value.to_owned());
            } else if let Ok(v) = value.parse::<f64>() {
                p.values.insert(key.to_owned(), v);
            }
        }
        p
    }

    fn get(&self, key: &str) -> Option<f64> {
        self.values.get(key).copied().filter(|v| v.is_finite())
    }

    /// `torch 2.15.0, gymnasium 1.4.0, ...`
    pub fn describe(&self) -> String {
        self.versions
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// The interpreter of `python`: a venv folder's `bin/python`, or `python` itself.
fn python_exe(python: &Path) -> PathBuf {
    if python.is_dir() {
        python.join("bin").join("python")
    } else {
        python.to_owned()
    }
}

impl Settings {
    /// The smallest budgets (see [`Settings::smoke`]).
    pub fn smoke(mut self) -> Self {
        self.smoke = true;
        self.quick = true;
        self
    }

    /// `smoke`, `quick` or `full`, by the run's budget.
    fn pick<T>(&self, smoke: T, quick: T, full: T) -> T {
        if self.smoke {
            smoke
        } else if self.quick {
            quick
        } else {
            full
        }
    }

    fn repeats(&self) -> usize {
        self.pick(1, 3, 5)
    }

    fn seconds(&self) -> f64 {
        self.pick(0.05, 0.2, 1.0)
    }

    /// The budget's name, as [`Figure::budget`] records it.
    fn budget(&self) -> &'static str {
        self.pick("smoke", "quick", "full")
    }

    /// What `bench` was run with, as its command line says it.
    fn flags(&self) -> &'static str {
        self.pick(" --smoke", " --quick", "")
    }
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(|a, b| a.total_cmp(b));
    xs[xs.len() / 2]
}

fn percentile(xs: &[f64], p: f64) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Runs `f` (which returns a rate) `n` times; the median.
fn repeat(n: usize, mut f: impl FnMut() -> anyhow::Result<f64>) -> anyhow::Result<f64> {
    let mut xs = Vec::with_capacity(n);
    for _ in 0..n {
        xs.push(f()?);
    }
    Ok(median(xs))
}

/// The benchmark MLP of the issue: obs 11 -> 256 -> 256 -> 2, tanh, Gaussian.
fn bench_meta(hidden: Vec<usize>) -> PolicyMeta {
    PolicyMeta {
        format_version: imitate_policy::FORMAT_VERSION,
        env_id: "reacher".into(),
        obs_dim: 11,
        act_dim: 2,
        kind: PolicyKind::Gaussian,
        hidden,
        activation: Activation::Tanh,
        min_log_std: -5.0,
        action_low: vec![-1.0; 2],
        action_high: vec![1.0; 2],
        weights_version: 0,
        round: 0,
        bins: 0,
        diffusion: None,
    }
}

/// A reacher-sized policy as the default config trains it.
fn reacher_policy() -> anyhow::Result<Policy> {
    let mut meta = bench_meta(vec![64, 64]);
    meta.obs_dim = imitate_envs::reacher::OBS_DIM;
    Ok(Trainer::new(meta, -0.5, 1e-3, 1)?.export(1, 0)?)
}

/// Raw env steps per second on this thread, random actions.
fn env_rate(id: &str, seconds: f64) -> anyhow::Result<f64> {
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
fn actor_rate(seconds: f64, k: usize, beta: f32) -> anyhow::Result<f64> {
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

/// Rows/s through one `transitions` publisher and subscriber in this process
/// (256-row batches): the wire alone, without envs or labelling.
fn wire_alone_rate(seconds: f64) -> anyhow::Result<f64> {
    // The guard is declared first, so every port is gone before it sweeps.
    let ns = Namespace::scratch();
    let wire = connect(
        &ns,
        bench_schema(imitate_envs::reacher::OBS_DIM),
        Role::Actor(0),
    )?;
    let stride = 16;
    let tx = wire.transitions_sender(256 * stride)?;
    let rx = wire.transitions_receiver()?;
    let batch = vec![0.5f32; 256 * stride];
    let header = BatchHeader {
        kind: batch_kind::ROWS,
        rows: 256,
        ..Default::default()
    };
    let mut rows = 0u64;
    let mut sink = 0.0f32;
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        for _ in 0..32 {
            tx.send(header, &batch)?;
        }
        rx.drain(|h, data| {
            rows += h.rows as u64;
            sink += data[0];
        })?;
    }
    std::hint::black_box(sink);
    Ok(rows as f64 / start.elapsed().as_secs_f64())
}

/// Rows per second one sender pushes through the bridge over loopback, and MB/s: a
/// source on "host B" (a namespace of its own) publishing 256-row batches on
/// `transitions` as fast as it can, B's bridge, zenoh over TCP, host A's bridge, and a
/// sink reading A's `transitions`; all in this process, on this machine's two cores.
fn bridge_capacity(seconds: f64) -> anyhow::Result<(f64, f64)> {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let (a_ns, b_ns) = (Namespace::scratch(), Namespace::scratch());
    let schema = bench_schema(imitate_envs::reacher::OBS_DIM);
    let stride = 16;
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let build = imitate_bridge::Build::here("bench", &imitate_policy::inference_kernel());
    let info = imitate_bridge::RunInfo {
        run_id: a_ns.id().to_owned(),
        name: "bench".into(),
        build: build.clone(),
        config_toml: String::new(),
        schema: schema.describe(),
        on_policy: false,
        epoch: 1,
        boot_id: imitate_bridge::boot_id(),
    };
    let opts = imitate_bridge::ServeOptions {
        endpoint: endpoint.clone(),
        secret: None,
        dictionary: std::env::temp_dir().join("imitate-bench-bridge.users"),
        batch_floats: 256 * stride,
        first_remote_index: 32,
        say: |_| {},
    };
    let stop = Shutdown::manual();
    let host_a = {
        let (ns, schema, stop) = ((*a_ns).clone(), schema.clone(), stop.clone());
        std::thread::spawn(move || {
            imitate_bridge::serve::<ipc::Service>(&ns, schema, info, opts, stop)
        })
    };
    let sink = connect(&a_ns, schema.clone(), Role::Labeller(0))?;
    let rx = sink.transitions_receiver()?;
    let asked = Instant::now();
    let joining = loop {
        match imitate_bridge::Joining::connect(&imitate_bridge::JoinOptions {
            endpoint: endpoint.clone(),
            secret: None,
        }) {
            Ok(j) => break j,
            Err(_) if asked.elapsed() < Duration::from_secs(10) => {
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => return Err(e.into()),
        }
    };
    let request = imitate_bridge::JoinRequest {
        build,
        schema: schema.describe(),
        host_name: "bench".into(),
        actors: 1,
        labellers: 0,
    };
    let joined = joining.join::<ipc::Service>(&b_ns, &schema, request)?;
    let done = Arc::new(AtomicBool::new(false));
    let source = {
        let (ns, schema, done) = ((*b_ns).clone(), schema.clone(), done.clone());
        std::thread::spawn(move || -> anyhow::Result<()> {
            let wire =
                Wire::<ipc::Service>::connect(&ns, schema, Role::Actor(0), Shutdown::manual())?;
            let tx = wire.transitions_sender(256 * stride)?;
            let batch = vec![0.5f32; 256 * stride];
            let header = BatchHeader {
                kind: batch_kind::ROWS,
                rows: 256,
                incarnation: wire.incarnation(),
                ..Default::default()
            };
            while !done.load(Ordering::Relaxed) {
                tx.send(header, &batch)?;
            }
            Ok(())
        })
    };
    // From the first rows on: the join and the source's start are not the bridge's rate.
    let mut rows = 0u64;
    let mut started: Option<Instant> = None;
    while started.is_none_or(|t| t.elapsed().as_secs_f64() < seconds) {
        if asked.elapsed() > Duration::from_secs(30) && started.is_none() {
            anyhow::bail!("no rows came through the bridge within 30 s");
        }
        sink.wait(Duration::from_millis(10));
        rx.drain(|h, _| {
            if started.is_some() {
                rows += u64::from(h.rows);
            }
            started.get_or_insert_with(Instant::now);
        })?;
    }
    let elapsed = started.map_or(1.0, |t| t.elapsed().as_secs_f64());
    done.store(true, Ordering::Relaxed);
    // Keep draining until the source has stopped (it may block on a full buffer).
    while !source.is_finished() {
        sink.wait(Duration::from_millis(10));
        rx.drain(|_, _| {})?;
    }
    source
        .join()
        .map_err(|_| anyhow::anyhow!("the source thread panicked"))??;
    joined.leave()?;
    stop.trigger();
    host_a
        .join()
        .map_err(|_| anyhow::anyhow!("host A's bridge thread panicked"))??;
    let rate = rows as f64 / elapsed;
    Ok((rate, rate * (stride * 4) as f64 / 1e6))
}

/// Oracle labels per second on this thread (reacher observations from real episodes).
fn label_rate(seconds: f64) -> anyhow::Result<f64> {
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
fn policy_label_rate(seconds: f64) -> anyhow::Result<f64> {
    use imitate_expert::Oracle as _;
    let policy = Trainer::new(bench_meta(vec![64, 64]), -0.5, 1e-3, 1)?.export(1, 0)?;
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

/// Microseconds to take a ~100k-parameter checkpoint into a held policy (in place).
fn parse_latency_us(calls: usize) -> anyhow::Result<f64> {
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

/// Median latency in microseconds of one batch-1 inference.
fn inference_latency_us(calls: usize, hidden: Vec<usize>) -> anyhow::Result<f64> {
    inference_latency_of(bench_meta(hidden), calls, ActMode::Deterministic)
}

fn inference_latency_of(meta: PolicyMeta, calls: usize, mode: ActMode) -> anyhow::Result<f64> {
    batch_latency_of(meta, 1, calls, mode)
}

/// Median microseconds of one inference call on `rows` observations at once.
fn batch_latency_of(
    meta: PolicyMeta,
    rows: usize,
    calls: usize,
    mode: ActMode,
) -> anyhow::Result<f64> {
    let mut p = Trainer::new(meta, -0.5, 1e-3, 1)?.export(1, 0)?;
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
fn bench_ar_meta() -> PolicyMeta {
    PolicyMeta {
        kind: PolicyKind::Autoregressive,
        bins: 10,
        ..bench_meta(vec![256, 256])
    }
}

/// A diffusion policy on a reacher-sized problem (obs 11, act 2), 256-256 relu.
fn bench_diffusion_meta(sampler: imitate_config::Sampler) -> PolicyMeta {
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
fn plan_latency_us(sampler: imitate_config::Sampler, calls: usize) -> anyhow::Result<f64> {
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
fn diffusion_train_rate(seconds: f64) -> anyhow::Result<f64> {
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
fn learner_rate(seconds: f64, backend: imitate_policy::TrainBackend) -> anyhow::Result<f64> {
    learner_rate_of(bench_meta(vec![256, 256]), seconds, backend, 1, 256)
}

fn learner_rate_of(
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
fn train_rate(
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
fn train_flops_per_sample(dims: &[usize]) -> f64 {
    let layers: Vec<f64> = dims.windows(2).map(|w| (w[0] * w[1]) as f64).collect();
    let all: f64 = layers.iter().sum();
    2.0 * all + 2.0 * all + 2.0 * (all - layers[0])
}

/// This core's f32 matrix-product rate: one 1024x256 by 256x256 product through the same
/// gemm the trainer uses, repeated for `seconds`, in GFLOP/s.
fn gemm_probe_gflops(seconds: f64) -> f64 {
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

/// Spawns `imitate bench-peer` processes and waits for them.
/// Child processes that are killed and reaped when this goes out of scope.
struct KillOnDrop(Vec<std::process::Child>);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn peers(kind: &str, n: usize, extra: &[String]) -> anyhow::Result<Vec<std::process::Child>> {
    let exe = SelfExe::current()?;
    (0..n)
        .map(|i| {
            exe.command()
                .args(["bench-peer", kind, "--index", &i.to_string()])
                .args(extra)
                .env("RAYON_NUM_THREADS", "1")
                .stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(Stdio::inherit())
                .spawn()
                .context("cannot start a bench peer")
        })
        .collect()
}

/// p50 and p99 (microseconds) from publishing weights of a ~100k-parameter policy until
/// all `n` actor processes hold (have parsed) the new version.
fn weights_latency(n: usize, versions: usize) -> anyhow::Result<Broadcast> {
    // The guard is declared first, so every port is gone before it sweeps.
    let ns = Namespace::scratch();
    let meta = bench_meta(vec![256, 384]);
    let params = meta.parameter_count();
    let mut policy = Trainer::new(meta, -0.5, 1e-3, 1)?.export(1, 0)?;
    let wire = connect(&ns, bench_schema(11), Role::Learner)?;
    let reports = wire.reports_receiver()?;
    let weights = wire.weights_sender(policy.to_safetensors().len())?;
    // Killed and reaped on every path out of here, errors included, so the namespace
    // sweep below never races a live peer.
    let _peers = KillOnDrop(peers(
        "weights",
        n,
        &["--namespace".into(), ns.id().into()],
    )?);
    // Hello from every peer first.
    wait_reports(&wire, &reports, n, |r| r.kind == report_kind::HELLO)?;
    // The first versions are cold: each actor parses its first checkpoint (a real actor
    // does that once, at connect) and faults in the pages of the few shared-memory chunks
    // the publisher rotates through. They are timed apart: `cold` is the first one's.
    let mut lat = Vec::with_capacity(versions);
    let mut cold = f64::NAN;
    for v in 1..=(WARM_UP_VERSIONS + versions) as u64 {
        // As the learner sends them: the checkpoint names the version its header does.
        policy.meta.weights_version = v;
        let bytes = policy.to_safetensors();
        let start = Instant::now();
        weights.send(
            WeightsHeader {
                version: v,
                round: 0,
                bytes: bytes.len() as u32,
                published_ns: imitate_protocol::messages::monotonic_ns(),
            },
            &bytes,
        )?;
        wait_reports(&wire, &reports, n, |r| r.seq == v)?;
        let us = start.elapsed().as_secs_f64() * 1e6;
        match v as usize {
            1 => cold = us,
            w if w <= WARM_UP_VERSIONS => {}
            _ => lat.push(us),
        }
    }
    Ok(Broadcast {
        p50: percentile(&lat, 0.5),
        p99: percentile(&lat, 0.99),
        cold,
        params,
    })
}

/// Versions sent before [`weights_latency`] starts timing: more than the chunks the
/// weights publisher rotates through (its history holds one while the next is written).
const WARM_UP_VERSIONS: usize = 4;

/// Weight-broadcast latency, publish to every actor's report that it holds the version.
struct Broadcast {
    p50: f64,
    p99: f64,
    /// The first version's (the actors' first parse, cold shared-memory pages).
    cold: f64,
    params: usize,
}

/// The schema of a benchmark's own namespace (only its own peers meet there).
fn bench_schema(obs_dim: usize) -> Schema {
    Schema {
        env_id: "reacher".into(),
        obs_dim,
        act_dim: 2,
        policy: "bench".into(),
    }
}

fn wait_reports(
    wire: &Wire<ipc::Service>,
    reports: &imitate_protocol::Receiver<ipc::Service, imitate_protocol::messages::ActorReport, ()>,
    n: usize,
    pred: impl Fn(&imitate_protocol::messages::ActorReport) -> bool,
) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut seen = std::collections::BTreeSet::new();
    while seen.len() < n {
        reports.drain(|r| {
            if pred(&r) {
                seen.insert(r.actor);
            }
        })?;
        if seen.len() >= n {
            break;
        }
        anyhow::ensure!(
            Instant::now() < deadline,
            "bench peers did not answer in 30 s"
        );
        if wire.wait(Duration::from_millis(100)) == WaitOutcome::Stop {
            anyhow::bail!("interrupted");
        }
    }
    Ok(())
}

/// The hidden `bench-peer` subcommand: one process of a multi-process benchmark.
pub fn peer(kind: &str, index: u32, namespace: Option<&str>) -> anyhow::Result<()> {
    match kind {
        "weights" => {
            let ns = Namespace::parse(namespace.context("--namespace is required")?)
                .context("bad namespace")?;
            let wire = connect(&ns, bench_schema(11), Role::Actor(index))?;
            let weights = wire.weights_receiver()?;
            let reports = wire.reports_sender()?;
            let report = |seq: u64, kind: u32| {
                reports.send(imitate_protocol::messages::ActorReport {
                    seq,
                    kind,
                    actor: index,
                    ..Default::default()
                })
            };
            report(0, report_kind::HELLO)?;
            // The actor role's own weight swap: parse the first, update in place after.
            let mut held = imitate_actor::HeldPolicy::new(None);
            loop {
                if let Some(v) = held.take_newest(&weights)? {
                    report(v, report_kind::DONE)?;
                }
                if wire.wait(Duration::from_millis(500)) == WaitOutcome::Stop {
                    return Ok(());
                }
            }
        }
        "dataset" => {
            // `index`: the rows to grow the dataset to, in thousands.
            let report = dataset_growth(index as usize * 1000, 100_000)?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        other => anyhow::bail!("unknown bench peer `{other}`"),
    }
}

/// What growing a learner's dataset round by round costs, measured in its own process.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
struct DatasetGrowth {
    /// `(rows stored after the round, seconds of learner work besides the gradient steps)`
    /// per round: aggregating the round (split, normalise, append) and its validation loss.
    overhead: Vec<(usize, f64)>,
    /// Seconds of the round's 50 gradient steps, for scale.
    train: Vec<f64>,
    /// Bytes of prepared rows held at the end.
    data_bytes: usize,
    /// The model's parameter bytes (parameters, gradients, two Adam moments).
    model_bytes: usize,
    /// Peak resident memory of the process (VmHWM) and its resident memory before the
    /// first round (the binary, its libraries, the model).
    peak_rss: usize,
    base_rss: usize,
}

fn proc_status_kb(key: &str) -> usize {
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
fn dataset_growth(target: usize, per_round: usize) -> anyhow::Result<DatasetGrowth> {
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
fn dataset_growth_in_process_of_its_own(rows: usize) -> anyhow::Result<DatasetGrowth> {
    let out = SelfExe::current()?
        .command()
        .args(["bench-peer", "dataset", "--index"])
        .arg((rows / 1000).to_string())
        .stderr(Stdio::inherit())
        .output()?;
    anyhow::ensure!(out.status.success(), "dataset peer failed: {}", out.status);
    Ok(serde_json::from_slice(&out.stdout)?)
}

/// The default DAgger run timed from outside: `(seconds from starting the command until
/// the round whose evaluation first reached success >= 0.9 was reported, the learner's own
/// clock at that round, the whole command, the final success)`.
fn e2e_wall(settings: &Settings) -> anyhow::Result<(f64, f64, f64, f64)> {
    let out = settings.out.join("e2e-runs");
    std::fs::create_dir_all(&out)?;
    // The shipped default, embedded so the benchmark runs from any folder.
    let config = out.join("reacher-dagger.toml");
    std::fs::write(&config, include_str!("../../configs/reacher-dagger.toml"))?;
    let (rounds, total, _) = run_and_watch(&config, &out, false)?;
    let first = rounds.iter().find(|r| r.eval.success_rate >= 0.9);
    let outside = first.map_or(f64::NAN, |r| r.arrived);
    let last = rounds.last().map_or(0.0, |r| r.eval.success_rate);
    Ok((
        outside,
        first.map_or(f64::NAN, |r| r.wall_seconds),
        total,
        last,
    ))
}

/// A round as a watched run reported it: its log.csv record, and when (seconds since the
/// command started) the launcher printed it.
struct Watched {
    record: RoundRecord,
    arrived: f64,
}

impl std::ops::Deref for Watched {
    type Target = RoundRecord;
    fn deref(&self) -> &RoundRecord {
        &self.record
    }
}

/// Runs `imitate run CONFIG` as the run `bench` in a fresh `out` folder, reading its
/// output as it comes: each round with the moment it was reported, the whole command's
/// wall time, and with `sample_cpu` the CPU seconds of each role process (sampled every
/// 20 ms from /proc: the sampling takes CPU of its own, so only the runs whose figure is
/// the CPU split pay for it).
fn run_and_watch(
    config: &Path,
    out: &Path,
    sample_cpu: bool,
) -> anyhow::Result<(Vec<Watched>, f64, std::collections::BTreeMap<String, f64>)> {
    use std::io::BufRead;
    let _ = std::fs::remove_dir_all(out.join("bench"));
    std::fs::create_dir_all(out)?;
    let start = Instant::now();
    let mut child = SelfExe::current()?
        .command()
        .arg("run")
        .arg(config)
        .args(["--name", "bench", "--out"])
        .arg(out)
        .stdout(Stdio::piped())
        .spawn()?;
    let pid = child.id();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sampler = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut cpu = std::collections::BTreeMap::new();
            while sample_cpu && !stop.load(std::sync::atomic::Ordering::Relaxed) {
                for (role, seconds) in role_cpu(pid) {
                    cpu.insert(role, seconds);
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            cpu
        })
    };
    let log = out.join("bench").join("log.csv");
    let mut arrivals = Vec::new();
    let stdout = child.stdout.take().context("no stdout")?;
    for line in std::io::BufReader::new(stdout).lines() {
        if line?.starts_with("round ") {
            arrivals.push(start.elapsed().as_secs_f64());
        }
    }
    let status = child.wait()?;
    let seconds = start.elapsed().as_secs_f64();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let cpu = sampler.join().unwrap_or_default();
    anyhow::ensure!(
        status.success(),
        "the benchmark run of {} failed ({status})",
        config.display()
    );
    let records = imitate_learner::log::read(&log)
        .with_context(|| format!("cannot read {}", log.display()))?;
    anyhow::ensure!(!records.is_empty(), "{} holds no round", log.display());
    anyhow::ensure!(
        records.len() == arrivals.len(),
        "{} rounds logged, {} reported",
        records.len(),
        arrivals.len()
    );
    let rounds = records
        .into_iter()
        .zip(arrivals)
        .map(|(record, arrived)| Watched { record, arrived })
        .collect();
    Ok((rounds, seconds, cpu))
}

/// CPU seconds (user + system) of each child process of `parent`, named by its role
/// (`learner`, `expert`, `actor-1`, ...), from /proc.
fn role_cpu(parent: u32) -> Vec<(String, f64)> {
    roles_of(parent)
        .into_iter()
        .map(|(_, role, cpu)| (role, cpu))
        .collect()
}

/// Each child process of `parent`: its pid, its role, its CPU seconds (from /proc).
fn roles_of(parent: u32) -> Vec<(u32, String, f64)> {
    let tick = 100.0; // USER_HZ on Linux
    let mut out = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return out;
    };
    for e in dir.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // Fields after the command name, which is in parentheses and may hold spaces.
        let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) else {
            continue;
        };
        let f: Vec<&str> = rest.split_whitespace().collect();
        if f.len() < 13 || f[1].parse::<u32>().ok() != Some(parent) {
            continue;
        }
        let ticks: f64 = f[11].parse::<f64>().unwrap_or(0.0) + f[12].parse::<f64>().unwrap_or(0.0);
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        let index = args
            .iter()
            .position(|a| a == "--index")
            .and_then(|i| args.get(i + 1))
            .and_then(|i| i.parse::<u32>().ok())
            .unwrap_or_default();
        // Named as the roles name their nodes (actor-1, expert, expert-1).
        let role = match args.get(1).map(String::as_str) {
            Some("actor") => imitate_protocol::Role::Actor(index).name(),
            Some("expert") => imitate_protocol::Role::Labeller(index).name(),
            Some(r) => r.to_owned(),
            None => continue,
        };
        out.push((pid, role, ticks / tick));
    }
    out
}

impl Figure {
    fn new(
        group: &'static str,
        figure: impl Into<String>,
        unit: &'static str,
        measured: f64,
    ) -> Self {
        Self {
            group,
            figure: figure.into(),
            unit,
            measured,
            reference: None,
            reference_note: String::new(),
            goal: String::new(),
            ratio: None,
            goal_met: None,
            budget: "full",
        }
    }

    /// A peer's figure that was not measured in this run: printed as "quoted: source",
    /// with no ratio (nor any goal relative to it).
    fn quoted(mut self, reference: f64, source: &str) -> Self {
        self.reference = Some(reference);
        self.reference_note = format!("quoted: {source}");
        self
    }

    /// The reference and the ratio to it (> 1 is better).
    fn against(mut self, reference: f64, note: impl Into<String>, ratio: f64) -> Self {
        self.reference = Some(reference);
        self.reference_note = note.into();
        self.ratio = Some(ratio);
        self
    }

    fn goal(mut self, goal: impl Into<String>, met: bool) -> Self {
        self.goal = goal.into();
        self.goal_met = Some(met);
        self
    }
}

/// The benchmark groups, in the order `all` runs them.
const GROUPS: [(&str, Group); 11] = [
    ("env", env_figures),
    ("learner", learner_figures),
    ("wire", wire_figures),
    ("weights", weights_figures),
    ("scaling", scaling_figures),
    ("faults", fault_figures),
    ("labellers", labeller_figures),
    ("e2e", e2e_figures),
    ("ppo", ppo_figures),
    ("bridge", bridge_figures),
    ("python", python_figures),
];

type Group = fn(&Settings, &mut Vec<Figure>) -> anyhow::Result<()>;

/// Runs the selected groups (`all`, or one name of [`GROUPS`]) and writes `bench.json`
/// and `bench.md` under `settings.out`.
pub fn run(which: &str, settings: &Settings) -> anyhow::Result<Vec<Figure>> {
    let names: Vec<&str> = GROUPS.iter().map(|(n, _)| *n).collect();
    anyhow::ensure!(
        which == "all" || names.contains(&which),
        "unknown benchmark group `{which}`: all, {}",
        names.join(", ")
    );
    let mut figs = Vec::new();
    let chosen: Vec<_> = GROUPS
        .iter()
        .filter(|(name, _)| which == "all" || which == *name)
        .collect();
    /// Takes the bar down however the groups end (a failed benchmark included).
    struct Clear;
    impl Drop for Clear {
        fn drop(&mut self) {
            if let Ok(mut bar) = BAR.lock() {
                *bar = None;
            }
        }
    }
    let _clear = Clear;
    if let Ok(mut bar) = BAR.lock() {
        *bar = Some(imitate_viz::Progress::on_terminal());
    }
    let progress = |done: usize, name: &str| {
        if let Ok(mut bar) = BAR.lock()
            && let Some(b) = bar.as_mut()
        {
            b.update("bench", done as u64, chosen.len() as u64, name);
        }
    };
    for (k, (name, group)) in chosen.iter().enumerate() {
        progress(k, name);
        group(settings, &mut figs)?;
    }
    drop(_clear);
    for f in &mut figs {
        f.budget = settings.budget();
        if settings.smoke {
            // Budgets this small time nothing: no goal is met or missed by them.
            f.goal_met = None;
        }
    }
    write_outputs(&figs, settings)?;
    Ok(figs)
}

/// The Python package (`python/`) against MuJoCo through Gymnasium's API, measured by
/// `bench/python/package.py` in the `--python` venv after installing this checkout's
/// package into it (`pip install --no-deps ./python`): one env in one Python loop beside
/// MuJoCo's Reacher-v5 and a no-op env, 64 envs against SyncVectorEnv, and (full runs,
/// where torch is installed) Stable-Baselines3's PPO on `imitate/reacher` unmodified.
fn python_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let Some(python) = settings.python.as_ref() else {
        note!(
            "python: skipped: it measures the Python package in a venv (--python VENV, \
             made by bench/python/setup.sh)"
        );
        return Ok(());
    };
    let exe = python_exe(python);
    let package = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("bench/ is in the workspace")
        .join("python");
    note!(
        "python: installing {} into {} (a release build of the native module)",
        package.display(),
        python.display()
    );
    let status = Command::new(&exe)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
        ])
        .args(["--no-deps", "--force-reinstall"])
        .arg(&package)
        .stdout(Stdio::null())
        .status()
        .with_context(|| format!("cannot run {}", exe.display()))?;
    anyhow::ensure!(
        status.success(),
        "pip install {} failed ({status})",
        package.display()
    );
    let sb3_steps = if settings.quick { 0 } else { 20_480 };
    let args: Vec<String> = if sb3_steps > 0 {
        vec!["--sb3".into(), sb3_steps.to_string()]
    } else {
        Vec::new()
    };
    let p = PythonPeers::run_script(python, "package.py", settings.quick, &args)?;
    note!("python: {}", p.describe());
    for (k, why) in &p.skipped {
        note!("python: {k} skipped: {why}");
    }
    let value = |k: &str| {
        p.get(k)
            .with_context(|| format!("bench/python/package.py printed no {k}"))
    };
    let ours = value("loop.imitate_reacher.steps_per_s")?;
    let noop = value("loop.noop.steps_per_s")?;
    let loop_label = "gym.make(...) env.step calls/s in one Python loop (random actions, \
                      Gymnasium's default wrappers)";
    let fig = Figure::new(
        "python",
        format!("imitate/reacher: {loop_label}"),
        "steps/s",
        ours,
    );
    let mujoco = p.get("loop.mujoco_reacher.steps_per_s");
    figs.push(match mujoco {
        Some(m) => fig
            .against(
                m,
                "MuJoCo Reacher-v5, the same loop, measured now",
                ours / m,
            )
            .goal(">= MuJoCo's Reacher-v5", ours >= m),
        None => fig,
    });
    figs.push(Figure::new(
        "python",
        format!("a no-op env (Reacher-v5's spaces): {loop_label}"),
        "steps/s",
        noop,
    ));
    // Where a step's time goes: the loop and Gymnasium's wrappers (the no-op's time), the
    // env's own Python code, and the simulator's native step alone (called from Python in a
    // tight loop, so the call's own cost is in it).
    let noop_us = 1e6 / noop;
    let mut breakdown = |name: &str, rate: f64, sim_key: &str| -> anyhow::Result<()> {
        let (total, sim) = (1e6 / rate, value(sim_key)?);
        let python = (total - noop_us - sim).max(0.0);
        figs.push(Figure::new(
            "python",
            format!(
                "{name}: us per step in that loop: {noop_us:.2} loop and wrappers ({:.0}%), \
                 {python:.2} the env's Python code ({:.0}%), {sim:.2} the simulator's native step called alone ({:.0}%)",
                100.0 * noop_us / total,
                100.0 * python / total,
                100.0 * sim / total,
            ),
            "us",
            total,
        ));
        Ok(())
    };
    breakdown("imitate/reacher", ours, "sim.imitate_reacher.us_per_step")?;
    if let Some(m) = mujoco {
        breakdown("MuJoCo Reacher-v5", m, "sim.mujoco_reacher.us_per_step")?;
    }
    let vec = value("vec64.imitate_reacher.steps_per_s")?;
    let fig = Figure::new(
        "python",
        "imitate.make_vec(\"reacher\", 64): env steps/s, one step call for 64 envs",
        "steps/s",
        vec,
    );
    figs.push(match p.get("vec64.mujoco_reacher.steps_per_s") {
        Some(m) => fig
            .against(
                m,
                "gymnasium.vector.SyncVectorEnv over 64 MuJoCo Reacher-v5, measured now",
                vec / m,
            )
            .goal(">= 10x SyncVectorEnv", vec >= 10.0 * m),
        None => fig,
    });
    if let Some(two) = p.get("vec64.imitate_reacher_2threads.steps_per_s") {
        let fig = Figure::new(
            "python",
            "imitate.make_vec(\"reacher\", 64, threads=2): env steps/s (two threads; \
             SyncVectorEnv has one)",
            "steps/s",
            two,
        );
        figs.push(match p.get("vec64.mujoco_reacher.steps_per_s") {
            Some(m) => fig.against(
                m,
                "gymnasium.vector.SyncVectorEnv over 64 MuJoCo Reacher-v5, measured now",
                two / m,
            ),
            None => fig,
        });
    }
    if let Some(rate) = p.get("sb3.ppo.imitate_reacher.steps_per_s") {
        let (before, after) = (
            value("sb3.ppo.imitate_reacher.return_before")?,
            value("sb3.ppo.imitate_reacher.return_after")?,
        );
        figs.push(Figure::new(
            "python",
            format!(
                "Stable-Baselines3 PPO (defaults) on imitate/reacher, unmodified: env steps/s \
                 over {sb3_steps} steps (return of 20 episodes {before:.2} before, {after:.2} after)"
            ),
            "steps/s",
            rate,
        ));
    }
    Ok(())
}

/// Env steps/s per core, actor steps/s, batch-1 and batch-8 inference.
fn env_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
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
    let calls = settings.pick(300, 2000, 20_000);
    let lat = repeat(r, || inference_latency_us(calls, vec![256, 256]))?;
    let fig = Figure::new(
        "env",
        "policy inference latency, batch 1, 11-256-256-2",
        "us",
        lat,
    );
    figs.push(
        match peers.and_then(|p| p.get("torch.infer.b1_us")) {
            Some(t) => fig.against(t, "PyTorch, one thread, no_grad, measured now", t / lat),
            None => fig.quoted(26.4, "PyTorch 2.15, one thread, no_grad"),
        }
        .goal("<= 4 us", lat <= 4.0),
    );
    let batch = repeat(r, || {
        batch_latency_of(
            bench_meta(vec![256, 256]),
            8,
            calls / 4,
            ActMode::Deterministic,
        )
    })?;
    figs.push(
        Figure::new(
            "env",
            "policy inference per row, batch 8 (an actor's K), 11-256-256-2",
            "us",
            batch / 8.0,
        )
        .against(lat, "batch 1 above", lat / (batch / 8.0)),
    );
    Ok(())
}

/// Training samples/s per family and backend (beside PyTorch), decision latencies.
fn learner_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (r, secs) = (settings.repeats(), settings.seconds());
    let ours = repeat(r, || {
        learner_rate(secs * 2.0, imitate_policy::TrainBackend::Native)
    })?;
    let candle = repeat(r, || {
        learner_rate(secs * 2.0, imitate_policy::TrainBackend::Candle)
    })?;
    note!("learner: {ours:.0} samples/s");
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

/// Rows/s through the real processes, the wire alone, oracle labels/s.
fn wire_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (r, secs) = (settings.repeats(), settings.seconds());
    let (rows_per_s, actor_bound) = wire_rows(settings)?;
    figs.push(
        Figure::new(
            "wire",
            "rows/s actors -> expert -> learner dataset (2 actors, oracle)",
            "rows/s",
            rows_per_s,
        )
        .against(
            actor_bound,
            "2 x one actor's expert-acting rate, measured now",
            rows_per_s / actor_bound,
        )
        .goal(
            "actor-bound (ratio >= 0.8)",
            rows_per_s >= 0.8 * actor_bound,
        ),
    );
    let wire = repeat(r, || wire_alone_rate(secs))?;
    figs.push(Figure::new(
        "wire",
        "wire alone: rows/s publish + receive, 256-row batches, one core",
        "rows/s",
        wire,
    ));
    let labels = repeat(r, || label_rate(secs))?;
    figs.push(Figure::new(
        "wire",
        "oracle labels/s, one core",
        "rows/s",
        labels,
    ));
    let network = repeat(r, || policy_label_rate(secs))?;
    figs.push(
        Figure::new(
            "wire",
            "policy-expert labels/s, 11-64-64-2 Gaussian, 256-row batches, one core",
            "rows/s",
            network,
        )
        .goal(">= 1M rows/s", network >= 1e6),
    );
    Ok(())
}

/// Checkpoint update in place and weight-broadcast latency to 8 actor processes.
fn weights_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let parse = parse_latency_us(settings.pick(10, 50, 300))?;
    figs.push(Figure::new(
        "weights",
        "checkpoint update in place, ~100k parameters (each actor, each version)",
        "us",
        parse,
    ));
    let versions = settings.pick(20, 100, 1000);
    // One actor first: the cost of one wake-up, update and report, for scale.
    let one = weights_latency(1, versions)?;
    figs.push(Figure::new(
        "weights",
        format!(
            "weight broadcast to 1 actor, p50 / p99 {:.0} us ({versions} versions after {WARM_UP_VERSIONS} warm-up)",
            one.p99
        ),
        "us",
        one.p50,
    ));
    let eight = weights_latency(8, versions)?;
    let params = eight.params;
    figs.push(Figure::new(
        "weights",
        format!("weight broadcast to 8 actors, {params} parameters, first version (cold)"),
        "us",
        eight.cold,
    ));
    figs.push(Figure::new(
        "weights",
        format!("weight broadcast to 8 actors, {params} parameters, p50"),
        "us",
        eight.p50,
    ));
    figs.push(Figure::new(
        "weights",
        format!("weight broadcast to 8 actors, {params} parameters, p99"),
        "us",
        eight.p99,
    ));
    // The same through one actor: the floor, one process woken on an idle core.
    let (rounds, p50, p99) = run_broadcast(settings, 1)?;
    figs.push(Figure::new(
        "weights",
        format!(
            "real run, 1 actor: broadcast publish -> actor holds it, p50 / p99 {p99:.0} us ({rounds} rounds)"
        ),
        "us",
        p50,
    ));
    let (rounds, p50, p99) = run_broadcast(settings, 8)?;
    figs.push(Figure::new(
        "weights",
        format!(
            "real run, 8 actors: broadcast publish -> slowest actor holds it, p50 / p99 {p99:.0} us ({rounds} rounds)"
        ),
        "us",
        p50,
    ));
    figs.push(
        Figure::new(
            "weights",
            format!("real run, 8 actors: broadcast p99 over {rounds} rounds"),
            "us",
            p99,
        )
        .goal("p99 < 1000 us", p99 < 1000.0),
    );
    Ok(())
}

/// Weight-broadcast latency inside a real `imitate run` (reacher DAgger, `actors` actor
/// processes, the real expert and learner, short rounds so there are many broadcasts):
/// each round's `broadcast_us` (the learner's publish to the slowest actor holding the
/// weights, on the host's monotonic clock) from log.csv. Returns the rounds measured and
/// their p50 and p99.
fn run_broadcast(settings: &Settings, actors: usize) -> anyhow::Result<(usize, f64, f64)> {
    let rounds = settings.pick(10, 40, 400);
    let cfg = format!(
        "[run]\nname = \"bench-broadcast\"\nactors = {actors}\n[env]\nid = \"reacher\"\n\
         [algorithm]\nkind = \"dagger\"\nrounds = {rounds}\nexpert_episodes = 16\n\
         episodes_per_round = 16\n[train]\nsteps_per_round = 100\nkeep_checkpoints = 2\n\
         [eval]\nepisodes = 8\n"
    );
    let dir = settings.out.join(format!("broadcast-{actors}"));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("bench-broadcast.toml");
    std::fs::write(&path, cfg)?;
    let (records, _, _) = run_and_watch(&path, &dir, false)?;
    let lat: Vec<f64> = records.iter().map(|w| w.record.broadcast_us).collect();
    anyhow::ensure!(
        lat.iter().all(|us| us.is_finite()),
        "a round of the broadcast run has no broadcast latency from every actor"
    );
    Ok((lat.len(), percentile(&lat, 0.5), percentile(&lat, 0.99)))
}

/// Collect-phase rows/s of a real `imitate run` (reacher DAgger, the real expert and
/// learner, rounds of `episodes` episodes) with `actors` actors: the median over its
/// DAgger rounds of rows stored in the round / the round's collect time (log.csv), and the
/// CPU seconds each role process used (sampled from /proc while it ran).
fn run_scaling(
    settings: &Settings,
    actors: usize,
    episodes: u32,
    rounds: u32,
) -> anyhow::Result<(f64, std::collections::BTreeMap<String, f64>)> {
    let cfg = format!(
        "[run]\nname = \"bench-scaling\"\nactors = {actors}\n[env]\nid = \"reacher\"\n\
         [algorithm]\nkind = \"dagger\"\nrounds = {rounds}\nexpert_episodes = 200\n\
         episodes_per_round = {episodes}\n[train]\nsteps_per_round = 50\n[eval]\nepisodes = 10\n"
    );
    let dir = settings.out.join(format!("scaling-{actors}"));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("bench-scaling.toml");
    std::fs::write(&path, cfg)?;
    let (records, _, cpu) = run_and_watch(&path, &dir, true)?;
    Ok((median_collect_rate(&records)?, cpu))
}

/// The median over a watched run's DAgger rounds of the rows each added over its
/// collection time.
fn median_collect_rate(records: &[Watched]) -> anyhow::Result<f64> {
    let rates: Vec<f64> = records
        .windows(2)
        .map(|w| (w[1].samples - w[0].samples) as f64 / w[1].collect_seconds.max(1e-9))
        .collect();
    anyhow::ensure!(
        !rates.is_empty(),
        "the benchmark run logged no DAgger round"
    );
    Ok(median(rates))
}

/// `role seconds` for each role's CPU seconds.
fn cpu_list(cpu: &std::collections::BTreeMap<String, f64>) -> Vec<String> {
    cpu.iter().map(|(k, v)| format!("{k} {v:.2}")).collect()
}

/// Actor scaling through the real system: N = 1, 2, 4, 8 actors in real runs.
fn scaling_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (episodes, rounds) = settings.pick((100, 2), (400, 2), (3000, 6));
    let mut rates = Vec::new();
    for n in [1usize, 2, 4, 8] {
        let (rate, cpu) = run_scaling(settings, n, episodes, rounds)?;
        let roles = cpu_list(&cpu);
        note!(
            "scaling: N = {n}: {rate:.0} rows/s; CPU seconds per role: {}",
            roles.join(", ")
        );
        rates.push((n, rate, roles));
    }
    let one = rates[0].1;
    let two = rates[1].1;
    for (n, rate, roles) in &rates {
        let fig = Figure::new(
            "scaling",
            format!(
                "real run, N = {n} actor(s): collect rows/s (reacher DAgger, {episodes} episodes a round, real expert and learner; median round)"
            ),
            "rows/s",
            *rate,
        );
        figs.push(match n {
            1 => fig,
            2 => fig
                .against(one, "N = 1, same run settings", rate / one)
                .goal(">= 1.8x N = 1", *rate >= 1.8 * one),
            _ => fig
                .against(two, "N = 2", rate / two)
                .goal("no worse than N = 2 (>= 0.95x)", *rate >= 0.95 * two),
        });
        if *n == 2 {
            figs.push(Figure::new(
                "scaling",
                format!("  CPU seconds per role at N = 2: {}", roles.join(", ")),
                "",
                f64::NAN,
            ));
        }
    }
    Ok(())
}

/// The pid of the child of `parent` that plays `role` (`actor-1`, `expert`, `learner`).
fn role_pid(parent: u32, role: &str) -> Option<u32> {
    roles_of(parent)
        .into_iter()
        .find(|(_, r, _)| r == role)
        .map(|(pid, _, _)| pid)
}

/// A reacher DAgger run of `actors` actors and `episodes` episodes a round (1M rows at
/// 20000), with `fault` run on a thread of its own while it goes (given the launcher's
/// pid and the run directory); its rounds.
fn fault_run(
    settings: &Settings,
    name: &str,
    actors: usize,
    episodes: u32,
    rounds: u32,
    fault: impl FnOnce(u32, &Path, &std::sync::atomic::AtomicBool) + Send,
) -> anyhow::Result<Vec<RoundRecord>> {
    let cfg = format!(
        "[run]\nname = \"{name}\"\nactors = {actors}\n[env]\nid = \"reacher\"\n\
         [algorithm]\nkind = \"dagger\"\nrounds = {rounds}\nexpert_episodes = {episodes}\n\
         episodes_per_round = {episodes}\n[train]\nsteps_per_round = 50\n[eval]\nepisodes = 10\n"
    );
    let dir = settings.out.join(format!("faults-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, cfg)?;
    let mut child = SelfExe::current()?
        .command()
        .arg("run")
        .arg(&path)
        .args(["--name", "bench", "--out"])
        .arg(&dir)
        .stdout(Stdio::null())
        .spawn()?;
    let (pid, run_dir) = (child.id(), dir.join("bench"));
    let done = std::sync::atomic::AtomicBool::new(false);
    let status = std::thread::scope(|s| {
        s.spawn(|| fault(pid, &run_dir, &done));
        let status = child.wait();
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        status
    })?;
    anyhow::ensure!(status.success(), "the fault run {name} failed ({status})");
    imitate_learner::log::read(&run_dir.join("log.csv"))
        .with_context(|| format!("cannot read {}", run_dir.join("log.csv").display()))
}

/// Seconds of the day (UTC) of a tracing log line's timestamp, `2026-12-15T18:52:19.98Z`.
fn log_time(line: &str) -> Option<f64> {
    let t = line.split_whitespace().next()?.split_once('T')?.1;
    let t = t.trim_end_matches('Z');
    let mut parts = t.split(':');
    let (h, m, s) = (parts.next()?, parts.next()?, parts.next()?);
    Some(h.parse::<f64>().ok()? * 3600.0 + m.parse::<f64>().ok()? * 60.0 + s.parse::<f64>().ok()?)
}

fn now_of_day() -> f64 {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());
    t % 86400.0
}

/// Straggler tolerance and replacement time through real runs (issue 14's figures): a
/// round with one of three actors stopped for 1 s every 3 s, against two healthy actors
/// alone (the healthy share of the work); and an actor killed outright, timed to its
/// replacement's first claim (the launcher's back-off of 0.5 s included).
fn fault_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    use std::sync::atomic::{AtomicBool, Ordering};
    let (episodes, rounds) = settings.pick((600, 2), (4000, 2), (20000, 5));
    let median_collect =
        |rs: &[RoundRecord]| median(rs.iter().map(|r| r.collect_seconds).collect());
    let healthy = fault_run(settings, "healthy", 2, episodes, rounds, |_, _, _| {})?;
    let three = fault_run(settings, "healthy-3", 3, episodes, rounds, |_, _, _| {})?;
    let stops = std::sync::Mutex::new(0u32);
    let straggler = fault_run(
        settings,
        "straggler",
        3,
        episodes,
        rounds,
        |pid, _, done| {
            let wait = |d: Duration, done: &AtomicBool| {
                let until = Instant::now() + d;
                while Instant::now() < until && !done.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(10));
                }
            };
            wait(Duration::from_millis(500), done);
            while !done.load(Ordering::Relaxed) {
                if let Some(p) = role_pid(pid, "actor-2") {
                    // SAFETY: kill(2) on a child of the run we started.
                    unsafe { libc::kill(p as libc::pid_t, libc::SIGSTOP) };
                    *stops.lock().unwrap_or_else(|e| e.into_inner()) += 1;
                    wait(Duration::from_secs(1), done);
                    unsafe { libc::kill(p as libc::pid_t, libc::SIGCONT) };
                }
                wait(Duration::from_secs(2), done);
            }
        },
    )?;
    let stops = *stops.lock().unwrap_or_else(|e| e.into_inner());
    let (h, st) = (median_collect(&healthy), median_collect(&straggler));
    let worst = straggler
        .iter()
        .map(|r| r.collect_seconds)
        .fold(0.0, f64::max);
    // One block: its episodes run as one wave of an actor's slots (50 steps each).
    let block = h * 2.0 * imitate_config::ActorSection::default().block(episodes, 3) as f64
        / (episodes as f64 / imitate_config::ActorSection::default().envs_per_actor as f64)
            .max(1.0);
    figs.push(Figure::new(
        "faults",
        format!("real run, 2 healthy actors: collect seconds a round (reacher DAgger, {episodes} episodes; median round)"),
        "s",
        h,
    ));
    let t3 = median_collect(&three);
    figs.push(Figure::new(
        "faults",
        "real run, 3 healthy actors: collect seconds a round (the same work; on 2 cores a third actor adds contention, not speed)",
        "s",
        t3,
    ));
    figs.push(
        Figure::new(
            "faults",
            format!("real run, 3 actors, actor-2 stopped 1 s every 3 s ({stops} stops): collect seconds a round (median; worst {worst:.2} s; {:.2}x the 3 healthy actors' median)", worst / t3),
            "s",
            st,
        )
        .against(h, "2 healthy actors (their share of the work)", h / st)
        .goal(format!("<= healthy share + one block ({:.2} s)", h + block), worst <= h + block),
    );
    let killed = std::sync::Mutex::new(None::<f64>);
    let replaced = fault_run(settings, "replaced", 2, episodes, 1, |pid, _, done| {
        std::thread::sleep(Duration::from_millis(1500));
        if let (Some(p), false) = (role_pid(pid, "actor-1"), done.load(Ordering::Relaxed)) {
            *killed.lock().unwrap_or_else(|e| e.into_inner()) = Some(now_of_day());
            // SAFETY: kill(2) on a child of the run we started.
            unsafe { libc::kill(p as libc::pid_t, libc::SIGKILL) };
        }
    })?;
    let left = replaced.last().map_or(0, |r| r.peers_left);
    let log = std::fs::read_to_string(settings.out.join("faults-replaced/bench/logs/learner.log"))
        .unwrap_or_default();
    let at = |needle: &str, after: f64| {
        log.lines()
            .filter(|l| l.contains(needle))
            .filter_map(log_time)
            .find(|t| *t >= after)
    };
    let killed = killed.into_inner().unwrap_or_else(|e| e.into_inner());
    let (noticed, joined) = match killed {
        Some(k) => (
            at("actor-1 died", k).map(|t| t - k),
            at("actor-1 joined", k).map(|t| t - k),
        ),
        None => (None, None),
    };
    figs.push(Figure::new(
        "faults",
        format!(
            "real run: actor killed (kill -9) to the learner noticing its node gone ({left} peer(s) left)"
        ),
        "s",
        noticed.unwrap_or(f64::NAN),
    ));
    figs.push(Figure::new(
        "faults",
        "real run: actor killed to its replacement's first claim (0.5 s back-off, process start, connect)",
        "s",
        joined.unwrap_or(f64::NAN),
    ));
    Ok(())
}

/// Several labellers (`expert.processes`) where the expert is a network: hopper DAgger
/// labelled by the shipped PPO expert (embedded), 2 actors, M = 1 and 2 labellers, real
/// runs; collect rows/s of the DAgger rounds (median) and each role's CPU seconds, which
/// say whether labelling was the bottleneck.
fn labeller_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (episodes, rounds) = settings.pick((16, 2), (32, 2), (256, 4));
    let mut rates = Vec::new();
    for m in [1usize, 2] {
        let dir = settings.out.join(format!("labellers-{m}"));
        std::fs::create_dir_all(&dir)?;
        let expert = dir.join("hopper.safetensors");
        std::fs::write(&expert, include_bytes!("../../experts/hopper.safetensors"))?;
        let cfg = format!(
            "[run]\nname = \"bench-labellers\"\nactors = 2\n[env]\nid = \"hopper\"\n\
             [expert]\nkind = \"policy\"\ncheckpoint = \"{}\"\nprocesses = {m}\n\
             [algorithm]\nkind = \"dagger\"\nrounds = {rounds}\nexpert_episodes = 16\n\
             episodes_per_round = {episodes}\n[train]\nsteps_per_round = 50\n[eval]\nepisodes = 4\n",
            expert.display()
        );
        let path = dir.join("bench-labellers.toml");
        std::fs::write(&path, cfg)?;
        let (records, _, cpu) = run_and_watch(&path, &dir, true)?;
        let rate = median_collect_rate(&records)?;
        let roles = cpu_list(&cpu);
        note!(
            "labellers: M = {m}: {rate:.0} rows/s; CPU seconds: {}",
            roles.join(", ")
        );
        rates.push((m, rate, roles));
    }
    let one = rates[0].1;
    for (m, rate, roles) in rates {
        let fig = Figure::new(
            "labellers",
            format!(
                "real run, M = {m} labeller(s): collect rows/s (hopper DAgger labelled by the PPO expert network, 2 actors, {episodes} episodes a round; median round)"
            ),
            "rows/s",
            rate,
        );
        figs.push(if m == 1 {
            fig
        } else {
            fig.against(one, "M = 1, same run settings", rate / one)
        });
        figs.push(Figure::new(
            "labellers",
            format!("  CPU seconds per role at M = {m}: {}", roles.join(", ")),
            "",
            f64::NAN,
        ));
    }
    Ok(())
}

/// The default DAgger run timed from outside, and what the learner's dataset costs as
/// it grows.
/// PPO from scratch on reacher (the shipped `configs/reacher-ppo.toml`, embedded; fewer
/// updates with `--quick`) through real `imitate run`s with N = 1 and 2 actors: env steps
/// over the whole command's wall time (launcher, process start, every rollout, update,
/// broadcast and evaluation, teardown), and the rollout phase alone (median round).
/// Returns `(end-to-end steps/s, rollout-phase steps/s, last eval return)`.
fn ppo_run(settings: &Settings, actors: usize) -> anyhow::Result<(f64, f64, f64)> {
    let out = settings.out.join(format!("ppo-{actors}"));
    std::fs::create_dir_all(&out)?;
    let rounds = settings.pick(6, 20, 150);
    let text = include_str!("../../configs/reacher-ppo.toml")
        .replace("actors = 2 ", &format!("actors = {actors} "))
        .replace("rounds = 150 ", &format!("rounds = {rounds} "));
    anyhow::ensure!(
        text.contains(&format!("rounds = {rounds} ")),
        "configs/reacher-ppo.toml changed shape"
    );
    let config = out.join("reacher-ppo.toml");
    std::fs::write(&config, text)?;
    let (rounds, total, _) = run_and_watch(&config, &out, false)?;
    let last = rounds.last().context("no round logged")?;
    anyhow::ensure!(
        last.env_steps > 0,
        "the PPO benchmark run took no env steps"
    );
    let rollout = median(
        rounds
            .iter()
            .skip(1)
            .map(|r| r.samples as f64 / r.collect_seconds.max(1e-9))
            .collect(),
    );
    Ok((
        last.env_steps as f64 / total,
        rollout,
        last.eval.return_mean,
    ))
}

fn ppo_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (one, one_rollout, _) = ppo_run(settings, 1)?;
    let (two, two_rollout, ret) = ppo_run(settings, 2)?;
    let peers = settings.peers();
    let fig = Figure::new(
        "ppo",
        format!(
            "PPO reacher from scratch, N = 2: env steps/s of the whole `imitate run` (2000-step rollouts, 10 x 32 minibatches, eval every update; final return {ret:.2})"
        ),
        "steps/s",
        two,
    );
    figs.push(
        match peers.and_then(|p| p.get("sb3.ppo.reacher_v5.steps_per_s")) {
            Some(sb3) => fig
                .against(
                    sb3,
                    "Stable-Baselines3 PPO defaults, Reacher-v5, one env, CPU, measured now",
                    two / sb3,
                )
                .goal(">= 20x SB3", two >= 20.0 * sb3),
            None => fig.quoted(
                1_400.0,
                "Stable-Baselines3 PPO defaults on Reacher-v5, one env, CPU, this machine",
            ),
        },
    );
    figs.push(Figure::new(
        "ppo",
        "PPO reacher from scratch, N = 1: env steps/s of the whole `imitate run`",
        "steps/s",
        one,
    ));
    figs.push(
        Figure::new(
            "ppo",
            "PPO end to end, N = 2 over N = 1 (the update runs in the learner between rollouts)",
            "x",
            two / one,
        )
        .goal(">= 1.7x", two >= 1.7 * one),
    );
    figs.push(
        Figure::new(
            "ppo",
            "PPO rollout phase alone, N = 2: env steps/s (median round)",
            "steps/s",
            two_rollout,
        )
        .against(
            one_rollout,
            "N = 1, rollout phase",
            two_rollout / one_rollout,
        ),
    );
    Ok(())
}

/// Lines a child prints, read on a thread (so a wait for one has a deadline).
fn child_lines(
    child: &mut std::process::Child,
) -> anyhow::Result<std::sync::mpsc::Receiver<String>> {
    use std::io::BufRead;
    let stdout = child.stdout.take().context("no stdout")?;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
        {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    Ok(rx)
}

/// The first line holding `needle` within `limit`.
fn line_with(
    rx: &std::sync::mpsc::Receiver<String>,
    needle: &str,
    limit: Duration,
) -> anyhow::Result<String> {
    let deadline = Instant::now() + limit;
    while let Some(left) = deadline.checked_duration_since(Instant::now()) {
        match rx.recv_timeout(left) {
            Ok(line) if line.contains(needle) => return Ok(line),
            Ok(_) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => break,
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                anyhow::bail!("the process ended without printing {needle:?}")
            }
        }
    }
    anyhow::bail!("no line with {needle:?} within {limit:?}")
}

/// The number after `before` in `line` (up to the next space).
fn number_after(line: &str, before: &str) -> Option<f64> {
    let rest = line.split_once(before)?.1.trim_start();
    rest.split(|c: char| c.is_whitespace() || c == ',')
        .next()?
        .parse()
        .ok()
}

/// Collection rows per second over the rounds after `after` (rows collected / collection
/// seconds, both summed).
fn collect_rate_after(records: &[RoundRecord], after: u32) -> f64 {
    let mut rows = 0.0;
    let mut seconds = 0.0;
    for w in records.windows(2) {
        if w[1].round > after {
            rows += (w[1].samples - w[0].samples) as f64;
            seconds += w[1].collect_seconds;
        }
    }
    rows / seconds.max(1e-9)
}

/// `imitate bench bridge`: the same DAgger run (reacher, 400 episodes a round) with two
/// actors on one host, and with one actor on the run's host and one on a second "host"
/// (`imitate join`, its own namespace) through the zenoh bridge over loopback; both on
/// this machine, so the two hosts share its cores.
fn bridge_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let out = settings.out.join("bridge");
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out)?;
    // No fewer episodes with --smoke: the run must still be going when `join` comes in
    // (it joins in round 1, 0.24 s after the run's round 0 on the AMD EPYC).
    let (rounds, episodes) = settings.pick((6, 400), (12, 400), (40, 400));
    let text = include_str!("../../configs/reacher-dagger.toml")
        .replace("rounds = 5 ", &format!("rounds = {rounds} "))
        .replace(
            "episodes_per_round = 20 ",
            &format!("episodes_per_round = {episodes} "),
        );
    anyhow::ensure!(
        text.contains(&format!("episodes_per_round = {episodes} ")),
        "configs/reacher-dagger.toml changed shape"
    );
    let config = out.join("bridge.toml");
    std::fs::write(&config, text)?;
    let exe = SelfExe::current()?;
    // Each process's stderr goes to OUT/NAME.err: a failure below quotes it.
    let start = |name: &str, args: &[&str]| -> anyhow::Result<std::process::Child> {
        Ok(exe
            .command()
            .args(args)
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(out.join(format!("{name}.err")))?)
            .spawn()?)
    };
    let said = |name: &str| {
        let text = std::fs::read_to_string(out.join(format!("{name}.err"))).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(12)..].join("\n")
    };
    let secs = settings.seconds();
    note!("bridge: capacity, one sender through the loopback bridge");
    let (capacity, mb) = bridge_capacity(secs)?;
    let local = wire_alone_rate(secs)?;
    figs.push(
        Figure::new(
            "bridge",
            format!(
                "bridge capacity: rows/s of one sender, 256-row batches of 16 floats, over loopback ({mb:.0} MB/s)"
            ),
            "rows/s",
            capacity,
        )
        .against(local, "iceoryx2 alone on one host, one core (measured now)", capacity / local),
    );
    let (config_s, out_s) = (config.to_string_lossy(), out.to_string_lossy());
    let read = |name: &str| imitate_learner::log::read(&out.join(name).join("log.csv"));
    let files = |run: &str| -> anyhow::Result<Vec<(std::ffi::OsString, Vec<u8>)>> {
        let mut v: Vec<_> = std::fs::read_dir(out.join(run).join("dataset"))?
            .map(|e| {
                let e = e?;
                Ok((e.file_name(), std::fs::read(e.path())?))
            })
            .collect::<anyhow::Result<_>>()?;
        v.sort();
        Ok(v)
    };
    // Pairs of runs, one host then two, so a change in the machine's load hits both.
    let pairs = if settings.quick { 1 } else { 5 };
    let mut m = Vec::new();
    let mut from = 0;
    for pair in 0..pairs {
        let (local_name, bridged_name) = (format!("local-{pair}"), format!("bridged-{pair}"));
        note!(
            "bridge: pair {}/{pairs}: the run on one host (2 actors)",
            pair + 1
        );
        let mut local = start(
            &local_name,
            &[
                "run",
                &config_s,
                "--name",
                &local_name,
                "--actors",
                "2",
                "--out",
                &out_s,
            ],
        )?;
        anyhow::ensure!(local.wait()?.success(), "the one-host benchmark run failed");
        let port = std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        note!(
            "bridge: pair {}/{pairs}: 1 actor here and 1 joined over {endpoint}",
            pair + 1
        );
        let mut a = start(
            &bridged_name,
            &[
                "run",
                &config_s,
                "--name",
                &bridged_name,
                "--actors",
                "1",
                "--listen",
                &endpoint,
                "--out",
                &out_s,
            ],
        )?;
        let rx_a = child_lines(&mut a)?;
        line_with(&rx_a, "round  0", Duration::from_secs(120))?;
        let b_out = out.join(format!("joined-{pair}"));
        let b_out_s = b_out.to_string_lossy();
        let join_name = format!("joined-{pair}");
        let mut b = start(
            &join_name,
            &["join", &endpoint, "--actors", "1", "--out", &b_out_s],
        )?;
        let rx_b = child_lines(&mut b)?;
        let first = line_with(&rx_b, "first rows sent", Duration::from_secs(60))
            .with_context(|| format!("imitate join said:\n{}", said(&join_name)))?;
        let summary = line_with(&rx_b, "weights broadcast", Duration::from_secs(600))
            .with_context(|| format!("imitate join said:\n{}", said(&join_name)))?;
        let (sa, sb) = (a.wait()?, b.wait()?);
        anyhow::ensure!(
            sa.success() && sb.success(),
            "the bridged run failed ({sa}, {sb}):\n{}\n{}",
            said(&bridged_name),
            said(&join_name)
        );
        let (one, two) = (read(&local_name)?, read(&bridged_name)?);
        anyhow::ensure!(
            files(&local_name)? == files(&bridged_name)?,
            "the bridged run's dataset differs from the one-host run's"
        );
        // The rounds the joined actor was there for from their start.
        let log = std::fs::read_to_string(out.join(&bridged_name).join("logs/learner.log"))?;
        let joined = log
            .lines()
            .find(|l| l.contains("actor-32 joined"))
            .and_then(|l| number_after(l, "round="))
            .context("the joined actor never reached the learner")? as u32;
        anyhow::ensure!(
            joined + 1 < rounds,
            "the joined actor came in round {joined} of {rounds}: no round to measure"
        );
        from = from.max(joined + 1);
        let stored = two.last().map_or(f64::NAN, |r| r.rows.stored as f64);
        m.push([
            collect_rate_after(&one, joined),
            collect_rate_after(&two, joined),
            number_after(&summary, "p50").unwrap_or(f64::NAN),
            number_after(&summary, "p99").unwrap_or(f64::NAN),
            number_after(&first, "the run").unwrap_or(f64::NAN),
            100.0 * number_after(&summary, ":").unwrap_or(f64::NAN) / stored,
            median(
                one.iter()
                    .skip(1)
                    .map(|r| r.broadcast_us / 1000.0)
                    .collect(),
            ),
            number_after(&summary, "over").unwrap_or(0.0),
        ]);
    }
    let med = |i: usize| median(m.iter().map(|r| r[i]).collect());
    let (r1, r2) = (med(0), med(1));
    let each: Vec<String> = m.iter().map(|r| format!("{:.2}", r[1] / r[0])).collect();
    note!(
        "bridge: each pair's collection ratio (bridged / one host): {}",
        each.join(", ")
    );
    figs.push(
        Figure::new(
            "bridge",
            format!(
                "DAgger collection, 1 actor here + 1 joined over the loopback bridge (median of {pairs})"
            ),
            "rows/s",
            r2,
        )
        .against(r1, "the same run, 2 actors on one host (measured)", r2 / r1)
        .goal(">= 0.9x the one-host run", r2 >= 0.9 * r1),
    );
    figs.push(
        Figure::new(
            "bridge",
            format!(
                "weights broadcast across the bridge, p50 ({:.0} versions a run)",
                med(7)
            ),
            "ms",
            med(2),
        )
        .against(
            med(6),
            "one host: median slowest actor (measured)",
            med(6) / med(2),
        ),
    );
    figs.push(Figure::new(
        "bridge",
        "weights broadcast across the bridge, p99",
        "ms",
        med(3),
    ));
    figs.push(Figure::new(
        "bridge",
        "  share of the run's rows that crossed the bridge (the joined host's)",
        "%",
        med(5),
    ));
    figs.push(Figure::new(
        "bridge",
        "`imitate join` started -> its first rows sent to the run",
        "s",
        med(4),
    ));
    note!(
        "bridge: rounds {from}..{rounds} measured (the joined actor's); every pair's datasets \
         byte-identical"
    );
    Ok(())
}

fn e2e_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let mut runs = Vec::new();
    for _ in 0..if settings.quick { 1 } else { 3 } {
        runs.push(e2e_wall(settings)?);
    }
    let med = |f: fn(&(f64, f64, f64, f64)) -> f64| median(runs.iter().map(f).collect());
    let (outside, learner, total) = (med(|r| r.0), med(|r| r.1), med(|r| r.2));
    let last = runs.last().map_or(f64::NAN, |r| r.3);
    figs.push(
        Figure::new(
            "e2e",
            format!(
                "reacher-dagger: `imitate run` started -> success >= 0.9 at 0.02 reported (from outside; final {last:.2})"
            ),
            "s",
            outside,
        )
        .quoted(
            16.0,
            "Python imitation library DAgger on MuJoCo: 16 s for 0.73",
        )
        .goal("<= 1 s", outside <= 1.0),
    );
    figs.push(Figure::new(
        "e2e",
        "  the same, the learner's own clock",
        "s",
        learner,
    ));
    figs.push(
        Figure::new(
            "e2e",
            "reacher-dagger whole `imitate run` command (launcher, processes, teardown)",
            "s",
            total,
        )
        .goal("<= 1 s", total <= 1.0),
    );
    let target = settings.pick(200_000, 1_000_000, 6_000_000);
    let g = dataset_growth_in_process_of_its_own(target)?;
    let at = |rows: usize| -> f64 {
        // The median of the rounds nearest `rows` (within 3 of it), so one slow round
        // does not decide the figure.
        let i = g
            .overhead
            .iter()
            .position(|&(n, _)| n >= rows)
            .unwrap_or(g.overhead.len() - 1);
        let lo = i.saturating_sub(1);
        let hi = (i + 2).min(g.overhead.len());
        median(g.overhead[lo..hi].iter().map(|&(_, s)| s).collect())
    };
    let small = at(100_000);
    for rows in [100_000, 1_000_000, 6_000_000] {
        if rows > target {
            continue;
        }
        let o = at(rows);
        let fig = Figure::new(
            "learner",
            format!(
                "learner round overhead besides gradient steps at {}M rows stored (aggregate 100k new rows + validation; in a process of its own)",
                rows as f64 / 1e6
            ),
            "ms",
            o * 1e3,
        );
        figs.push(if rows == 100_000 {
            fig
        } else {
            fig.against(small * 1e3, "at 0.1M rows", o / small)
                .goal("<= 2x the overhead at 0.1M", o <= 2.0 * small)
        });
    }
    let limit = 1.5 * g.data_bytes as f64 + g.model_bytes as f64 + g.base_rss as f64;
    figs.push(
        Figure::new(
            "learner",
            format!(
                "learner peak RSS with {:.1}M rows ({} MB of prepared rows, {} MB at start)",
                g.overhead.last().map_or(0.0, |o| o.0 as f64 / 1e6),
                g.data_bytes >> 20,
                g.base_rss >> 20
            ),
            "MB",
            g.peak_rss as f64 / 1e6,
        )
        .against(
            (g.data_bytes as f64) / 1e6,
            "the prepared rows' bytes",
            g.peak_rss as f64 / g.data_bytes as f64,
        )
        .goal(
            "<= 1.5x the data + the model (+ the process at start)",
            (g.peak_rss as f64) <= limit,
        ),
    );
    Ok(())
}

/// Rows/s through the wire with 2 actors and the oracle, from a real run's round 0.
fn wire_rows(settings: &Settings) -> anyhow::Result<(f64, f64)> {
    let episodes = settings.pick(50, 200, 2000);
    let cfg = format!(
        "[run]\nname = \"bench-wire\"\nactors = 2\n[env]\nid = \"reacher\"\n\
         [algorithm]\nkind = \"bc\"\nexpert_episodes = {episodes}\n\
         [train]\nsteps_per_round = 1\n[eval]\nepisodes = 2\n"
    );
    let dir = settings.out.join("wire");
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("bench-wire.toml");
    std::fs::write(&path, cfg)?;
    let (rounds, _, _) = run_and_watch(&path, &dir, false)?;
    let (rows, secs) = (rounds[0].rows.stored as f64, rounds[0].collect_seconds);
    let one = repeat(settings.repeats(), || {
        actor_rate(settings.seconds(), 8, 1.0)
    })?;
    Ok((rows / secs, 2.0 * one))
}

/// The line that heads a smoke run's tables.
const SMOKE_NOTE: &str = "**A --smoke run: these figures measure nothing.**\n\n";

fn write_outputs(figs: &[Figure], settings: &Settings) -> anyhow::Result<()> {
    std::fs::create_dir_all(&settings.out)?;
    std::fs::write(
        settings.out.join("bench.json"),
        serde_json::to_string_pretty(figs)?,
    )?;
    let smoke = if settings.smoke { SMOKE_NOTE } else { "" };
    std::fs::write(
        settings.out.join("bench.md"),
        format!("{smoke}{}", markdown_table(figs)),
    )?;
    Ok(())
}

fn num(x: f64) -> String {
    if !x.is_finite() {
        "n/a".into()
    } else if x.abs() >= 1000.0 {
        format!("{x:.0}")
    } else if x.abs() >= 10.0 {
        format!("{x:.1}")
    } else {
        format!("{x:.3}")
    }
}

pub fn markdown_table(figs: &[Figure]) -> String {
    let mut s = String::from(
        "| figure | unit | measured | reference | goal | ratio | goal met |\n|---|---|---|---|---|---|---|\n",
    );
    for f in figs {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            f.figure,
            f.unit,
            num(f.measured),
            f.reference
                .map(|r| format!("{} ({})", num(r), f.reference_note))
                .unwrap_or_default(),
            f.goal,
            f.ratio.map(|r| format!("{r:.2}")).unwrap_or_default(),
            match f.goal_met {
                Some(true) => "yes",
                Some(false) => "no",
                None => "",
            }
        ));
    }
    s
}

pub fn print(figs: &[Figure]) {
    println!(
        "{:<72} {:>10} {:>12} {:>12} {:>7}  goal",
        "figure", "unit", "measured", "reference", "ratio"
    );
    for f in figs {
        println!(
            "{:<72} {:>10} {:>12} {:>12} {:>7}  {}{}",
            f.figure,
            f.unit,
            num(f.measured),
            f.reference.map(num).unwrap_or_default(),
            f.ratio.map(|r| format!("{r:.2}")).unwrap_or_default(),
            f.goal,
            match f.goal_met {
                Some(true) => " [met]",
                Some(false) => " [not met]",
                None => "",
            }
        );
    }
}

/// `imitate bench WHICH`: runs the groups, prints the table, writes `bench.json` and
/// `bench.md` under `out` and, with `markdown`, the table with the machine's load there.
pub fn run_and_report(
    which: &str,
    settings: Settings,
    markdown: Option<PathBuf>,
) -> anyhow::Result<()> {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: called before any thread exists (the benchmarks start none before this),
        // so nothing can read the environment concurrently. One thread is what the roles
        // use; candle's pool must see it before it starts.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let figs = run(which, &settings)?;
    let out = &settings.out;
    print(&figs);
    if settings.smoke {
        println!(
            "\n--smoke: every benchmark ran, on the smallest budgets; these figures measure \
             nothing (use --quick or no flag for figures)"
        );
    }
    let peers = match (settings.peers.get(), &settings.python) {
        (Some(Some(p)), _) => format!(
            "Python peers measured in this run: {}.{}",
            p.describe(),
            if p.skipped.is_empty() {
                String::new()
            } else {
                format!(
                    " Skipped: {}.",
                    p.skipped
                        .iter()
                        .map(|(k, v)| format!("{k} ({v})"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            }
        ),
        (None, Some(_)) => "No group of this run needed peers.py; the python group measures \
                            its peers (MuJoCo through Gymnasium) beside the package in \
                            bench/python/package.py, in this run."
            .into(),
        _ => "No Python peers in this run: their figures are quoted (no ratio, no verdict); \
              `bench/python/setup.sh VENV` then `--python VENV` measures them."
            .into(),
    };
    println!("\n{peers}");
    println!("written: {0}/bench.json, {0}/bench.md", out.display());
    if let Some(path) = markdown {
        let smoke = if settings.smoke { SMOKE_NOTE } else { "" };
        let text = format!(
            "# Benchmarks\n\n{smoke}Generated by `imitate bench {which}{}{}` on {} cores ({}); load average before the run: {}.\n{peers}\n\n{}",
            settings.flags(),
            if settings.python.is_some() {
                " --python VENV"
            } else {
                ""
            },
            std::thread::available_parallelism().map_or(0, |n| n.get()),
            cpu_model(),
            load.split_whitespace()
                .take(3)
                .collect::<Vec<_>>()
                .join(" "),
            markdown_table(&figs)
        );
        std::fs::write(&path, text)?;
        println!("written: {}", path.display());
    }
    Ok(())
}

/// The CPU's model name, as /proc/cpuinfo gives it.
fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find_map(|l| l.strip_prefix("model name"))
                .map(|v| v.trim_start_matches([' ', '\t', ':']).trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}
