//! The `wire` and `weights` groups: rows through the wire alone, weight broadcast latency, and the `bench-peer` processes they run.

use super::*;

/// Rows/s through one `transitions` publisher and subscriber in this process
/// (256-row batches): the wire alone, without envs or labelling.
pub(crate) fn wire_alone_rate(seconds: f64) -> anyhow::Result<f64> {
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

/// p50 and p99 (microseconds) from publishing weights of a ~100k-parameter policy until
/// all `n` actor processes hold (have parsed) the new version.
pub(crate) fn weights_latency(n: usize, versions: usize) -> anyhow::Result<Broadcast> {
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
pub(crate) const WARM_UP_VERSIONS: usize = 4;

/// Weight-broadcast latency, publish to every actor's report that it holds the version.
pub(crate) struct Broadcast {
    pub(crate) p50: f64,
    pub(crate) p99: f64,
    /// The first version's (the actors' first parse, cold shared-memory pages).
    pub(crate) cold: f64,
    pub(crate) params: usize,
}

/// The schema of a benchmark's own namespace (only its own peers meet there).
pub(crate) fn bench_schema(obs_dim: usize) -> Schema {
    Schema {
        env_id: "reacher".into(),
        obs_dim,
        act_dim: 2,
        policy: "bench".into(),
    }
}

pub(crate) fn wait_reports(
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

/// Rows/s through the real processes, the wire alone, oracle labels/s.
pub(crate) fn wire_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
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
    // This process's kernel, then every other this CPU runs (forced, as IMITATE_KERNEL
    // would: the slower paths measured on the faster machine).
    for (i, k) in imitate_policy::kernel::Kernel::this_then_others().enumerate() {
        let network = repeat(r, || policy_label_rate(secs, k))?;
        let which = if i == 0 { "this process's" } else { "forced" };
        figs.push(
            Figure::new(
                "wire",
                format!(
                    "policy-expert labels/s, 11-64-64-2 Gaussian, 256-row batches, one core \
                     ({} kernel, {which})",
                    k.name()
                ),
                "rows/s",
                network,
            )
            .goal(">= 1M rows/s", network >= 1e6),
        );
    }
    Ok(())
}

/// Checkpoint update in place and weight-broadcast latency to 8 actor processes.
pub(crate) fn weights_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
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

/// Rows/s through the wire with 2 actors and the oracle, from a real run's round 0.
pub(crate) fn wire_rows(settings: &Settings) -> anyhow::Result<(f64, f64)> {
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
