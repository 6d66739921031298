//! The `bridge` group: rows through the loopback bridge, and a real run across two hosts against the same run on one.

use super::*;

/// Host A's bridge for the capacity benchmark, serving `a_ns` on `endpoint` until `stop`.
fn serve_a(
    a_ns: &Namespace,
    schema: &Schema,
    (endpoint, secret, tls): (&str, &str, Option<imitate_bridge::Tls>),
    build: &imitate_bridge::Build,
    stride: usize,
    stop: &Shutdown,
) -> std::thread::JoinHandle<Result<imitate_bridge::ServeSummary, imitate_bridge::BridgeError>> {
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
        endpoint: endpoint.to_owned(),
        secret: Some(secret.to_owned()),
        dictionary: std::env::temp_dir()
            .join(format!("imitate-bench-bridge-{}.users", std::process::id())),
        tls,
        batch_floats: 256 * stride,
        first_remote_index: 32,
        say: |_| {},
    };
    let (ns, schema, stop) = (a_ns.clone(), schema.clone(), stop.clone());
    std::thread::spawn(move || imitate_bridge::serve::<ipc::Service>(&ns, schema, info, opts, stop))
}

/// Host B joins A's bridge at `endpoint` (retrying for 10 s while A starts listening).
fn join_b(
    b_ns: &Namespace,
    schema: &Schema,
    (endpoint, secret, tls): (&str, &str, Option<imitate_bridge::Tls>),
    build: imitate_bridge::Build,
) -> anyhow::Result<imitate_bridge::Joined> {
    let asked = Instant::now();
    let joining = loop {
        match imitate_bridge::Joining::connect(&imitate_bridge::JoinOptions {
            endpoint: endpoint.to_owned(),
            secret: Some(secret.to_owned()),
            tls: tls.clone(),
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
    Ok(joining.join::<ipc::Service>(b_ns, schema, request)?)
}

/// Rows per second one sender pushes through the bridge over loopback, and MB/s: a
/// source on "host B" (a namespace of its own) publishing 256-row batches on
/// `transitions` as fast as it can, B's bridge, zenoh over TCP, host A's bridge, and a
/// sink reading A's `transitions`; all in this process, on this machine's two cores.
/// With `certs` (a folder of [`imitate_bridge::make_certs`] for `127.0.0.1` and `b`),
/// over TLS.
/// Whether the link broke meanwhile (the host was dropped) comes third.
pub(crate) fn bridge_capacity(
    seconds: f64,
    certs: Option<&Path>,
) -> anyhow::Result<(f64, f64, bool)> {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let (a_ns, b_ns) = (Namespace::scratch(), Namespace::scratch());
    let schema = bench_schema(imitate_envs::reacher::OBS_DIM);
    // The run's transition rows (a bridge forwards only rows of its run's layout).
    let stride = imitate_protocol::messages::TransitionLayout {
        obs_dim: schema.obs_dim,
        act_dim: schema.act_dim,
    }
    .stride();
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let proto = if certs.is_some() { "tls" } else { "tcp" };
    let endpoint = format!("{proto}/127.0.0.1:{port}");
    let tls = |host: &str| {
        certs
            .map(|d| imitate_bridge::Tls::of_host(d, host))
            .transpose()
    };
    let build = imitate_bridge::Build::here("bench", &imitate_policy::inference_kernel());
    let stop = Shutdown::manual();
    // A secret, as every run across hosts has (zenoh's authentication is part of the cost).
    let secret = imitate_bridge::random_secret();
    let host_a = serve_a(
        &a_ns,
        &schema,
        (&endpoint, &secret, tls("127.0.0.1")?),
        &build,
        stride,
        &stop,
    );
    let sink = connect(&a_ns, schema.clone(), Role::Labeller(0))?;
    let rx = sink.transitions_receiver()?;
    let asked = Instant::now();
    let joined = join_b(&b_ns, &schema, (&endpoint, &secret, tls("b")?), build)?;
    let done = Arc::new(AtomicBool::new(false));
    let source = {
        let (ns, schema, done) = ((*b_ns).clone(), schema.clone(), done.clone());
        // One of the actors host A admitted host B with (it vouches for no other).
        let me = Role::Actor(joined.reply().index_base);
        std::thread::spawn(move || -> anyhow::Result<()> {
            let wire = Wire::<ipc::Service>::connect(&ns, schema, me, Shutdown::manual())?;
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
    let lost = joined.leave()?.lost;
    stop.trigger();
    let served = host_a
        .join()
        .map_err(|_| anyhow::anyhow!("host A's bridge thread panicked"))??;
    let rate = rows as f64 / elapsed;
    // A link that broke took frames with it: host A dropped the sender's host, and the
    // rows stopped; the figure then says so.
    let broke = lost.is_some() || served.dropped > 0;
    Ok((rate, rate * (stride * 4) as f64 / 1e6, broke))
}

/// Collection rows per second over the rounds after `after` (rows collected / collection
/// seconds, both summed).
pub(crate) fn collect_rate_after(records: &[RoundRecord], after: u32) -> f64 {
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

/// `imitate bench bridge`: the bridge's capacity over TCP and TLS, then the same DAgger
/// run (reacher, 400 episodes a round) with two actors on one host, and with one actor on
/// the run's host and one on a second "host" (`imitate join`, its own namespace) through
/// the zenoh bridge: over loopback TCP and TLS, and (with root) between two network
/// namespaces at 0 and 10 ms added round trip; all on this machine, so the two hosts
/// share its cores.
pub(crate) fn bridge_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let out = settings.out.join("bridge");
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out)?;
    // No fewer episodes with --smoke: the run must still be going when `join` comes in
    // (it joins in round 1, 0.24 s after the run's round 0 on the AMD EPYC).
    // Rounds 2.. are measured (the joined actor's): 5 rounds with --smoke leave it 3 even
    // when a slow machine's join comes in round 2.
    let (rounds, episodes) = settings.pick((5, 400), (12, 400), (40, 400));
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
    let secs = settings.seconds();
    // The run's certificates, as `imitate certs` makes them: host A is 127.0.0.1.
    let certs = out.join("certs");
    imitate_bridge::make_certs(&certs, &["127.0.0.1".into(), "b".into()])?;
    note!("bridge: capacity, one sender through the loopback bridge");
    let (capacity, mb, broke_tcp) = bridge_capacity(secs, None)?;
    anyhow::ensure!(
        !broke_tcp,
        "the loopback TCP link broke during the capacity benchmark (the host was dropped)"
    );
    let (capacity_tls, mb_tls, broke) = bridge_capacity(secs, Some(&certs))?;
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
    figs.push(
        Figure::new(
            "bridge",
            format!(
                "  the same over TLS (mutual authentication; {mb_tls:.0} MB/s){}",
                if broke {
                    "; zenoh's TLS link broke during it and the sender's host was dropped"
                } else {
                    ""
                }
            ),
            "rows/s",
            capacity_tls,
        )
        .against(capacity, "over TCP (measured now)", capacity_tls / capacity),
    );
    let runs = PairRuns {
        exe: SelfExe::current()?,
        config: config.to_string_lossy().into_owned(),
        out_text: out.to_string_lossy().into_owned(),
        out,
        rounds,
        certs,
    };
    // Sets of runs, one host then two over TCP then two over TLS, so a change in the
    // machine's load hits each.
    let pairs = if settings.quick { 1 } else { 5 };
    let (mut m, mut m_tls) = (Vec::new(), Vec::new());
    let mut from = 0;
    for pair in 0..pairs {
        let (tcp, tls, joined) = runs.pair(pair, pairs)?;
        m.push(tcp);
        m_tls.push(tls);
        from = from.max(joined + 1);
    }
    push_pair_figures(&m, figs);
    push_tls_figures(&m, &m_tls, figs);
    netns_figures(&runs, settings, figs)?;
    note!(
        "bridge: rounds {from}..{rounds} measured (the joined actor's); every pair's datasets \
         byte-identical"
    );
    Ok(())
}

/// The runs of the bridge benchmark's pairs: the run on one host, then the same run with
/// one actor joined from a second "host".
struct PairRuns {
    exe: SelfExe,
    config: String,
    out: std::path::PathBuf,
    /// `out` as the command lines give it.
    out_text: String,
    rounds: u32,
    /// The runs' TLS files ([`imitate_bridge::make_certs`] for `127.0.0.1` and `b`).
    certs: std::path::PathBuf,
}

impl PairRuns {
    /// Starts `imitate ARGS`, inside host `i`'s namespace of `net` if given; its stderr
    /// goes to OUT/NAME.err (a failure quotes it).
    fn start_in(
        &self,
        ns: Option<(&crate::netns::Net, usize)>,
        name: &str,
        args: &[&str],
    ) -> anyhow::Result<std::process::Child> {
        let mut cmd = match ns {
            Some((net, i)) => {
                let mut c = net.command(i, &self.exe.program);
                c.args(&self.exe.prefix);
                c
            }
            None => self.exe.command(),
        };
        Ok(cmd
            .args(args)
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(self.out.join(format!("{name}.err")))?)
            .spawn()?)
    }

    /// The last lines `name` wrote on stderr.
    fn said(&self, name: &str) -> String {
        let path = self.out.join(format!("{name}.err"));
        let text = std::fs::read_to_string(path).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(12)..].join("\n")
    }

    /// Run `name`'s dataset files, sorted by name.
    fn files(&self, run: &str) -> anyhow::Result<Vec<(std::ffi::OsString, Vec<u8>)>> {
        let mut v: Vec<_> = std::fs::read_dir(self.out.join(run).join("dataset"))?
            .map(|e| {
                let e = e?;
                Ok((e.file_name(), std::fs::read(e.path())?))
            })
            .collect::<anyhow::Result<_>>()?;
        v.sort();
        Ok(v)
    }

    /// `imitate run` of the benchmark's config as `name` with `args` added.
    fn run_args<'a>(&'a self, name: &'a str, args: &[&'a str]) -> Vec<&'a str> {
        let mut v = vec!["run", &self.config, "--name", name, "--out", &self.out_text];
        v.extend_from_slice(args);
        v
    }

    /// One set: the run on one host, then bridged over TCP and over TLS; the bridged
    /// runs' figures ([`pair_figures`]) and the latest round the joined actor reached
    /// the learner in.
    fn pair(&self, pair: usize, pairs: usize) -> anyhow::Result<([f64; 9], [f64; 9], u32)> {
        let (local_name, one) = self.one_host(None, &format!("local-{pair}"), pair, pairs)?;
        let key = self.key(&format!("key-{pair}"))?;
        let loopback = |tls: bool| {
            let proto = if tls { "tls" } else { "tcp" };
            let endpoint = format!("{proto}/127.0.0.1:{}", free_port()?);
            anyhow::Ok(Placement {
                label: proto.into(),
                tls,
                net: None,
                listen: endpoint.clone(),
                join: endpoint,
                join_extra: Vec::new(),
                proxy: None,
            })
        };
        let (tcp, j1) = self.bridged(pair, pairs, &key, &loopback(false)?, &local_name, &one)?;
        let (tls, j2) = self.bridged(pair, pairs, &key, &loopback(true)?, &local_name, &one)?;
        Ok((tcp, tls, j1.max(j2)))
    }

    /// The run on one host (2 actors) as `name`, in host A's namespace of `net` if given:
    /// its name and rounds.
    fn one_host(
        &self,
        net: Option<&crate::netns::Net>,
        name: &str,
        pair: usize,
        pairs: usize,
    ) -> anyhow::Result<(String, Vec<RoundRecord>)> {
        note!(
            "bridge: pair {}/{pairs}: the run on one host (2 actors)",
            pair + 1
        );
        let ns = net.map(|n| (n, 0));
        let mut local = self.start_in(ns, name, &self.run_args(name, &["--actors", "2"]))?;
        anyhow::ensure!(local.wait()?.success(), "the one-host benchmark run failed");
        let one = imitate_learner::log::read(&self.out.join(name).join("log.csv"))?;
        Ok((name.to_owned(), one))
    }

    /// A fresh secret's file in the output folder.
    fn key(&self, name: &str) -> anyhow::Result<String> {
        let key = self.out.join(name);
        let _ = std::fs::remove_file(&key);
        imitate_bridge::write_secret(&key)?;
        Ok(key.to_string_lossy().into_owned())
    }

    /// The run with one actor on host A and one joined from host B as `at` places them,
    /// checked byte for byte against the one-host run `local_name`: its figures and the
    /// round the joined actor came in.
    fn bridged(
        &self,
        pair: usize,
        pairs: usize,
        key: &str,
        at: &Placement,
        local_name: &str,
        one: &[RoundRecord],
    ) -> anyhow::Result<([f64; 9], u32)> {
        let slug: String = at
            .label
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
            .collect();
        let bridged_name = format!("bridged-{slug}-{pair}");
        note!(
            "bridge: pair {}/{pairs}: 1 actor here and 1 joined over {} ({})",
            pair + 1,
            at.join,
            at.label
        );
        let files = |host: &str| imitate_bridge::Tls::of_host(&self.certs, host).map(|t| t.flags());
        let mut args: Vec<String> = [
            "--actors",
            "1",
            "--listen",
            &at.listen,
            "--secret-file",
            key,
        ]
        .map(String::from)
        .to_vec();
        if at.tls {
            args.extend(files("127.0.0.1")?);
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let (a_ns, b_ns) = (at.net.map(|n| (n, 0)), at.net.map(|n| (n, 1)));
        let mut a = self.start_in(a_ns, &bridged_name, &self.run_args(&bridged_name, &args))?;
        let _rx_a = child_lines(&mut a)?;
        wait_for_round(
            &self.out.join(&bridged_name),
            0,
            &mut a,
            Duration::from_secs(120),
        )?;
        let proxy = match &at.proxy {
            Some((listen, to, ms)) => {
                let ms = ms.to_string();
                let args = [
                    "bench-proxy",
                    "--listen",
                    listen,
                    "--to",
                    to,
                    "--delay-ms",
                    &ms,
                ];
                Some(Killed(self.start_in(
                    b_ns,
                    &format!("proxy-{slug}-{pair}"),
                    &args,
                )?))
            }
            None => None,
        };
        let join_name = format!("joined-{slug}-{pair}");
        let b_out = self.out.join(&join_name);
        let b_out_s = b_out.to_string_lossy().into_owned();
        let mut join: Vec<String> = [
            "join",
            &at.join,
            "--actors",
            "1",
            "--wait",
            "30",
            // A link that breaks takes frames with it: the host is dropped, and joins
            // again (counted: each pair's rejoins are a figure).
            "--rejoin",
            "--secret-file",
            key,
            "--out",
            &b_out_s,
        ]
        .map(String::from)
        .to_vec();
        if at.tls {
            join.extend(files("b")?);
        }
        join.extend(at.join_extra.iter().cloned());
        let join: Vec<&str> = join.iter().map(String::as_str).collect();
        let mut b = self.start_in(b_ns, &join_name, &join)?;
        // Read, so neither blocks on a full pipe; their figures come from their files.
        let rx_b = child_lines(&mut b)?;
        let (sa, sb) = (a.wait()?, b.wait()?);
        drop(proxy);
        let joins = rx_b
            .try_iter()
            .filter(|l| l.starts_with("joined run"))
            .count();
        anyhow::ensure!(
            sa.success() && sb.success(),
            "the bridged run failed ({sa}, {sb}):\n{}\n{}",
            self.said(&bridged_name),
            self.said(&join_name)
        );
        let two = imitate_learner::log::read(&self.out.join(&bridged_name).join("log.csv"))?;
        anyhow::ensure!(
            self.files(local_name)? == self.files(&bridged_name)?,
            "the run bridged over {} has another dataset than the one-host run's",
            at.label
        );
        // The rounds the joined actor was there for from their start.
        let events = run_events(&self.out.join(&bridged_name))?;
        let (_, joined) = peer_event(&events, "actor-32", "joined", 0.0)
            .context("the joined actor never reached the learner")?;
        anyhow::ensure!(
            joined + 1 < self.rounds,
            "the joined actor came in round {joined} of {}: no round to measure",
            self.rounds
        );
        // The joined host's own events (its run directory is the run's name + `-joined`).
        let host = run_events(&b_out.join(format!("{bridged_name}-joined")))?;
        let mut f = pair_figures(one, &two, joined, &host);
        f[8] = joins.saturating_sub(1) as f64;
        Ok((f, joined))
    }
}

/// Where a bridged run's two hosts are and how B reaches A.
struct Placement<'a> {
    /// What the figures call it (`tcp`, `tls`, `netns 10 ms`, ...).
    label: String,
    tls: bool,
    /// Host A in namespace 0, host B in namespace 1; or both on this host's loopback.
    net: Option<&'a crate::netns::Net>,
    /// Host A's `--listen`, and the endpoint host B joins.
    listen: String,
    join: String,
    join_extra: Vec<String>,
    /// A delaying proxy in host B's namespace: listen, forward to, delay each way (ms).
    proxy: Option<(String, String, f64)>,
}

/// A child killed when dropped (a proxy runs until killed).
struct Killed(std::process::Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// DAgger collection with one actor on each of two network namespaces (hosts A and B on
/// a veth link of their own), at 0 ms and 10 ms added round trip (a proxy in B's
/// namespace delays each way by 5 ms), the latter with the default claim-ahead (4 waves)
/// and with 16; against the same run on one host, in host A's namespace, in each set.
fn netns_figures(
    runs: &PairRuns,
    settings: &Settings,
    figs: &mut Vec<Figure>,
) -> anyhow::Result<()> {
    let net = match crate::netns::Net::new(15, 2) {
        Ok(n) => n,
        Err(why) => {
            note!("bridge: across network namespaces: skipped ({why}; it needs root and `ip`)");
            return Ok(());
        }
    };
    let sets = if settings.quick { 1 } else { 3 };
    let port = 7447;
    let a = net.a_addr(1);
    let all = [
        ("netns 0 ms", 0.0, 4),
        ("netns 10 ms", 5.0, 4),
        ("netns 10 ms", 5.0, 16),
    ];
    // --smoke runs the placement that takes every path (namespaces, the delaying proxy,
    // a claim-ahead flag); its figures measure nothing either way.
    let placements = if settings.smoke { &all[2..] } else { &all[..] };
    let mut m: Vec<Vec<[f64; 9]>> = vec![Vec::new(); placements.len()];
    for set in 0..sets {
        let (local_name, one) =
            runs.one_host(Some(&net), &format!("netns-local-{set}"), set, sets)?;
        let key = runs.key(&format!("netns-key-{set}"))?;
        for (k, (label, delay, ahead)) in placements.iter().enumerate() {
            let proxy_port = 7448 + k as u16;
            let (join, proxy) = if *delay > 0.0 {
                let listen = format!("127.0.0.1:{proxy_port}");
                (
                    format!("tcp/{listen}"),
                    Some((listen, format!("{a}:{port}"), *delay)),
                )
            } else {
                (format!("tcp/{a}:{port}"), None)
            };
            let at = Placement {
                label: format!("{label}, claim-ahead {ahead}"),
                tls: false,
                net: Some(&net),
                listen: format!("tcp/0.0.0.0:{port}"),
                join,
                join_extra: vec!["--claim-ahead".into(), ahead.to_string()],
                proxy,
            };
            let (f, _) = runs.bridged(set, sets, &key, &at, &local_name, &one)?;
            m[k].push(f);
        }
    }
    let med = |m: &[[f64; 9]], i: usize| median(m.iter().map(|r| r[i]).collect());
    for (k, (label, delay, ahead)) in placements.iter().enumerate() {
        let (r1, r2) = (med(&m[k], 0), med(&m[k], 1));
        let mut f = Figure::new(
            "bridge",
            format!(
                "DAgger collection, 1 actor on each of 2 network namespaces, {label} added round \
                 trip, claim-ahead {ahead} (median of {sets})"
            ),
            "rows/s",
            r2,
        )
        .against(r1, "the same run, 2 actors on one host (measured)", r2 / r1);
        if *delay == 0.0 {
            f = f.goal(">= 0.9x the one-host run", r2 >= 0.9 * r1);
        }
        figs.push(f);
        figs.push(Figure::new(
            "bridge",
            format!("  weights broadcast across, {label}, claim-ahead {ahead}, p50"),
            "ms",
            med(&m[k], 2),
        ));
        figs.push(Figure::new(
            "bridge",
            format!("  weights broadcast across, {label}, claim-ahead {ahead}, p99"),
            "ms",
            med(&m[k], 3),
        ));
    }
    Ok(())
}

/// A pair's figures (see [`push_pair_figures`]): its runs' rounds on one host and two, the
/// round the joined actor came in, and the joined host's events.
fn pair_figures(
    one: &[RoundRecord],
    two: &[RoundRecord],
    joined: u32,
    host: &[serde_json::Value],
) -> [f64; 9] {
    let stored = two.last().map_or(f64::NAN, |r| r.rows.stored as f64);
    let of = |event: &str, key: &str| {
        host.iter()
            .find(|e| e["event"] == event)
            .and_then(|e| e[key].as_f64())
            .unwrap_or(f64::NAN)
    };
    [
        collect_rate_after(one, joined),
        collect_rate_after(two, joined),
        of("host_summary", "weights_p50_ms"),
        of("host_summary", "weights_p99_ms"),
        of("first_rows", "seconds"),
        100.0 * of("host_summary", "rows_up") / stored,
        median(
            one.iter()
                .skip(1)
                .map(|r| r.broadcast_us / 1000.0)
                .collect(),
        ),
        of("host_summary", "versions"),
        // Times the joined host joined again (its caller counts them).
        0.0,
    ]
}

/// The bridge benchmark's figures from each pair's: collection rates one host and two,
/// the weights broadcast across the bridge (p50, p99) and on one host, the first rows'
/// time, the share of rows that crossed and the versions broadcast.
fn push_pair_figures(m: &[[f64; 9]], figs: &mut Vec<Figure>) {
    let med = |i: usize| median(m.iter().map(|r| r[i]).collect());
    let pairs = m.len();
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
}

/// What TLS costs the bridged run: its collection rate and weights broadcast over TLS
/// against over TCP, each set's runs back to back.
fn push_tls_figures(tcp: &[[f64; 9]], tls: &[[f64; 9]], figs: &mut Vec<Figure>) {
    let med = |m: &[[f64; 9]], i: usize| median(m.iter().map(|r| r[i]).collect());
    let pairs = tls.len();
    figs.push(
        Figure::new(
            "bridge",
            format!("  the same over TLS (mutual authentication; median of {pairs})"),
            "rows/s",
            med(tls, 1),
        )
        .against(
            med(tcp, 1),
            "over TCP (measured)",
            med(tls, 1) / med(tcp, 1),
        )
        .goal(">= 0.9x the one-host run", med(tls, 1) >= 0.9 * med(tls, 0)),
    );
    figs.push(
        Figure::new(
            "bridge",
            "  weights broadcast over TLS, p50",
            "ms",
            med(tls, 2),
        )
        .against(
            med(tcp, 2),
            "over TCP (measured)",
            med(tcp, 2) / med(tls, 2),
        ),
    );
    figs.push(Figure::new(
        "bridge",
        "  weights broadcast over TLS, p99",
        "ms",
        med(tls, 3),
    ));
    // zenoh 1.10's TLS link breaks under two-way load and takes frames with it: the
    // bridge sees the gap, drops the host, and it joins again.
    for (m, over) in [(tls, "TLS"), (tcp, "TCP")] {
        let total: f64 = m.iter().map(|r| r[8]).sum();
        figs.push(Figure::new(
            "bridge",
            format!("  link breaks over {over}: times the joined host joined again, {pairs} runs"),
            "joins",
            total,
        ));
    }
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

/// Waits until the run in `run_dir` reports `round` (a `round` event in its
/// `events.jsonl`), while `child` (its launcher) runs; an error if the child ends first or
/// `limit` passes.
fn wait_for_round(
    run_dir: &Path,
    round: u64,
    child: &mut std::process::Child,
    limit: Duration,
) -> anyhow::Result<()> {
    let deadline = Instant::now() + limit;
    while Instant::now() < deadline {
        let done = run_events(run_dir).is_ok_and(|events| {
            events
                .iter()
                .any(|e| e["event"] == "round" && e["round"].as_u64() == Some(round))
        });
        if done {
            return Ok(());
        }
        if let Some(status) = child.try_wait()? {
            anyhow::bail!("the run ended ({status}) before it reported round {round}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    anyhow::bail!("the run reported no round {round} within {limit:?}")
}
