//! `imitate join ENDPOINT`: this host's actors (and labellers) in a run on another host.
//!
//! Asks the run's bridge for its config, prepares a local run directory (the run's
//! config, this host's namespace, `logs/`), asks to join with the schema this build
//! computes, starts the bridge's threads in this process and the roles as child
//! processes, and supervises them: a crashed role is replaced (three times at most), a
//! signal stops them all (each gives its blocks back) before the bridge leaves, and the
//! run's end or loss ends the join.

use imitate_protocol::exe::SelfExe;
use std::path::Path;
use std::process::{Child, ExitCode, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use imitate_bridge::{JoinOptions, JoinRequest, Joining};
use imitate_config::Config;
use imitate_protocol::{Role, Shutdown, ipc};
use tracing::{info, warn};

use crate::launcher::{exit_with_parent, sweep_abandoned};
use crate::roles::{EXIT_LEARNER_GONE, EXIT_SIGNALLED, host_build, init_logging};
use crate::rundir::{RunDir, schema};

pub struct JoinArgs<'a> {
    pub endpoint: &'a str,
    pub actors: u32,
    pub labellers: u32,
    pub secret_file: Option<&'a Path>,
    pub config: Option<&'a Path>,
    pub out: &'a Path,
    /// How long to keep trying to reach the run.
    pub wait: Duration,
    /// `actor.claim_ahead` of this host's actors.
    pub claim_ahead: usize,
}

/// Restarts each role may have.
const RESTARTS: u32 = 3;
/// How long roles get to exit after SIGTERM.
const GRACE: Duration = Duration::from_secs(10);

struct Proc {
    role: Role,
    child: Option<Child>,
    status: Option<ExitStatus>,
    restarts: u32,
    respawn_at: Option<Instant>,
}

pub fn join(args: &JoinArgs) -> anyhow::Result<ExitCode> {
    let started = Instant::now();
    anyhow::ensure!(
        (1..=imitate_protocol::MAX_ACTORS as u32).contains(&args.actors),
        "--actors {}: a joining host brings 1 to {} actors",
        args.actors,
        imitate_protocol::MAX_ACTORS
    );
    anyhow::ensure!(
        args.labellers <= 8,
        "--labellers {}: at most 8",
        args.labellers
    );
    sweep_abandoned();
    let secret = args
        .secret_file
        .map(imitate_bridge::read_secret)
        .transpose()?;
    let own_config = args.config.map(Config::load).transpose()?;
    // Signals from now on stop this host's part of the run, not this process outright.
    let shutdown = Shutdown::on_signals();
    say!("joining {} ...", args.endpoint);
    let opts = JoinOptions {
        endpoint: args.endpoint.to_owned(),
        secret,
    };
    let joining = loop {
        match Joining::connect(&opts) {
            Ok(j) => break j,
            Err(_) if started.elapsed() < args.wait && !shutdown.requested() => {
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(e) => return Err(e.into()),
        }
    };
    let info = joining.info().clone();
    let origin = Path::new("<the run's config.toml>");
    let mut config = Config::parse(&info.config_toml, origin).with_context(|| {
        format!(
            "this build (imitate {}) cannot read run {}'s config (imitate {})",
            env!("CARGO_PKG_VERSION"),
            info.name,
            info.build.version
        )
    })?;
    let theirs = schema(&config)?;
    let ours = match &own_config {
        Some(c) => schema(c)?,
        None => theirs.clone(),
    };
    config.run.actors = args.actors as usize;
    config.run.name = format!("{}-joined", info.name);
    config.actor.claim_ahead = args.claim_ahead;
    config
        .check(origin)
        .with_context(|| format!("--claim-ahead {}", args.claim_ahead))?;
    if args.labellers > 0 {
        // This host's labellers split its own blocks among themselves.
        config.expert.processes = args.labellers as usize;
    }
    // Only ours: this host's roles fail if the run's paths (a network expert's
    // checkpoint) are not here.
    crate::roles::actor_expert(&config).context(
        "this host cannot load the run's expert (a checkpoint must be at the same path here)",
    )?;
    let run = RunDir::create(args.out, config)?;
    init_logging(&run, "join")?;
    let request = JoinRequest {
        build: host_build(),
        schema: ours.describe(),
        host_name: host_name(),
        actors: args.actors,
        labellers: args.labellers,
    };
    let joined = match joining.join::<ipc::Service>(&run.namespace, &theirs, request) {
        Ok(j) => j,
        Err(e) => {
            // Nothing of this host ran: its run directory goes too.
            warn!("{e}");
            run.namespace.remove_residue();
            let _ = std::fs::remove_dir_all(&run.path);
            return Err(e.into());
        }
    };
    run.namespace.make_owner_only();
    let reply = joined.reply().clone();
    let exe = SelfExe::current().context("cannot find the imitate executable")?;
    let mut procs: Vec<Proc> = (0..args.actors)
        .map(|i| Role::Actor(reply.index_base + i))
        .chain((0..args.labellers).map(Role::Labeller))
        .map(|role| Proc {
            role,
            child: None,
            status: None,
            restarts: 0,
            respawn_at: Some(Instant::now()),
        })
        .collect();
    say!(
        "joined run {} as host {}: actor-{}..actor-{}{}, {}; logs in {}",
        info.name,
        reply.host,
        reply.index_base,
        reply.index_base + args.actors - 1,
        if args.labellers > 0 {
            format!(" and {} labeller(s)", args.labellers)
        } else {
            String::new()
        },
        clock_note(joined.same_clock(), joined.offset_ns(), joined.rtt_us()),
        run.path.join("logs").display()
    );
    info!(host = reply.host, run = %info.run_id, "joined");

    let mut stopping: Option<Instant> = None;
    let mut lost_said = false;
    let mut first_rows_said = false;
    let mut failure: Option<String> = None;
    loop {
        let now = Instant::now();
        if stopping.is_none() && shutdown.requested() {
            say!("stopping this host's roles (they give their blocks back) ...");
            stopping = Some(now);
            for p in &mut procs {
                p.respawn_at = None;
                signal(p, libc::SIGTERM);
            }
        }
        if let Some(t) = stopping
            && now.duration_since(t) > GRACE
        {
            for p in &mut procs {
                if p.child.is_some() {
                    eprintln!(
                        "{} did not exit within {GRACE:?}: killing it",
                        p.role.name()
                    );
                    signal(p, libc::SIGKILL);
                }
            }
        }
        if !lost_said && let Some(why) = joined.lost() {
            lost_said = true;
            eprintln!("{why}; this host's roles stop (their blocks go to the run's others)");
        }
        if !first_rows_said && let Some(t) = joined.first_rows() {
            first_rows_said = true;
            say!(
                "first rows sent to the run {:.2} s after `imitate join` started",
                t.duration_since(started).as_secs_f64()
            );
        }
        for p in &mut procs {
            if let Some(at) = p.respawn_at
                && at <= now
                && stopping.is_none()
            {
                p.respawn_at = None;
                match spawn(&exe, &run, p.role) {
                    Ok(c) => {
                        p.child = Some(c);
                        p.status = None;
                    }
                    Err(e) => {
                        failure.get_or_insert(format!("{e:#}"));
                    }
                }
            }
            let Some(child) = p.child.as_mut() else {
                continue;
            };
            let Ok(Some(status)) = child.try_wait() else {
                continue;
            };
            p.child = None;
            p.status = Some(status);
            let name = p.role.name();
            let expected = status.success()
                || stopping.is_some()
                || lost_said
                || status.code() == Some(i32::from(EXIT_LEARNER_GONE))
                || status.code() == Some(i32::from(EXIT_SIGNALLED));
            if expected {
                continue;
            }
            if p.restarts < RESTARTS {
                p.restarts += 1;
                let wait = Duration::from_millis(500 << p.restarts.min(4));
                say!(
                    "{name} died ({status}); replacing it in {wait:.1?} (restart {} of {RESTARTS})",
                    p.restarts
                );
                p.respawn_at = Some(now + wait);
            } else {
                let why = format!(
                    "{name} failed ({status}), its {RESTARTS} restarts spent; its log: {}",
                    run.log_path(&name).display()
                );
                eprintln!("{why}");
                failure.get_or_insert(why);
            }
        }
        if failure.is_some() && stopping.is_none() {
            stopping = Some(now);
            for p in &mut procs {
                p.respawn_at = None;
                signal(p, libc::SIGTERM);
            }
        }
        if procs
            .iter()
            .all(|p| p.child.is_none() && p.respawn_at.is_none())
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let finished = procs.iter().all(|p| p.status.is_some_and(|s| s.success()));
    let summary = joined.leave();
    run.namespace.remove_residue();
    let summary = summary?;
    let mut lat = summary.weights_us.clone();
    say!(
        "host {}: {} rows in {} batches sent to the run; weights broadcast to this host \
         p50 {:.2} ms, p99 {:.2} ms over {} version(s); {}",
        summary.host,
        summary.rows_up,
        summary.batches_up,
        f64::from(imitate_bridge::percentile(&mut lat, 50.0)) / 1000.0,
        f64::from(imitate_bridge::percentile(&mut lat, 99.0)) / 1000.0,
        lat.len(),
        clock_note(summary.same_clock, summary.offset_ns, summary.rtt_us)
    );
    info!(
        rows = summary.rows_up,
        batches = summary.batches_up,
        "left the run"
    );
    if let Some(f) = failure {
        eprintln!("join failed: {f}");
        return Ok(ExitCode::FAILURE);
    }
    if stopping.is_some() {
        say!("left the run");
        return Ok(ExitCode::from(EXIT_SIGNALLED));
    }
    if let Some(why) = summary.lost {
        eprintln!("{why}");
        return Ok(ExitCode::FAILURE);
    }
    if finished {
        say!("the run finished");
    }
    Ok(ExitCode::SUCCESS)
}

/// How this host's clock relates to the run's, for the user.
fn clock_note(same: bool, offset_ns: i64, rtt_us: u64) -> String {
    if same {
        "the run's clock (one machine)".into()
    } else {
        format!(
            "clock offset {:.3} ms (±{:.3} ms)",
            offset_ns as f64 / 1e6,
            rtt_us as f64 / 2000.0
        )
    }
}

fn signal(p: &mut Proc, sig: libc::c_int) {
    if let Some(c) = &p.child
        && let Ok(pid) = libc::pid_t::try_from(c.id())
    {
        // SAFETY: kill(2) on our own child, which is not reaped yet (try_wait said so).
        unsafe { libc::kill(pid, sig) };
    }
}

/// Starts a role of this host's run directory (it dies with this process).
fn spawn(exe: &SelfExe, run: &RunDir, role: Role) -> anyhow::Result<Child> {
    let name = role.name();
    let stderr_path = run.stderr_path(&name);
    let stderr = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&stderr_path)
        .with_context(|| format!("cannot create {}", stderr_path.display()))?;
    let mut cmd = exe.command();
    match role {
        Role::Actor(i) => cmd.args(["actor", "--index", &i.to_string()]),
        Role::Labeller(m) => cmd.args(["expert", "--index", &m.to_string()]),
        _ => anyhow::bail!("a joined host runs actors and labellers only"),
    };
    cmd.arg("--run")
        .arg(&run.path)
        .env("RAYON_NUM_THREADS", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(stderr);
    exit_with_parent(&mut cmd);
    cmd.spawn()
        .with_context(|| format!("cannot start the {name} process ({exe})"))
}

/// This machine's host name, for the run's messages.
fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_owned())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown-host".into())
}
