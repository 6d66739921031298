//! `imitate join ENDPOINT`: this host's actors (and labellers) in a run on another host.
//!
//! Asks the run's bridge for its config, prepares a local run directory (the run's
//! config, this host's namespace, `logs/`), asks to join with the schema this build
//! computes, starts the bridge's threads in this process and the roles as child
//! processes, and supervises them ([`crate::supervisor`]): a crashed role is replaced
//! (`run.restarts` times at most), a signal stops them all (each gives its blocks back)
//! before the bridge leaves, and the run's end or loss ends the join (a lost run stops
//! this host's roles: their blocks go to the run's others).

use imitate_protocol::exe::SelfExe;
use std::path::Path;
use std::process::{ExitCode, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use imitate_bridge::{JoinOptions, JoinRequest, Joining};
use imitate_config::Config;
use imitate_protocol::{Role, Shutdown, ipc};
use tracing::{info, warn};

use crate::roles::{EXIT_LEARNER_GONE, EXIT_SIGNALLED, host_build, init_logging};
use crate::rundir::sweep_abandoned;
use crate::rundir::{RunDir, schema};
use crate::supervisor::exit_with_parent;
use crate::supervisor::{Action, Exit, GRACE, Host, Phase, Report, Rules, Stop, Supervisor};

pub struct JoinArgs<'a> {
    pub endpoint: &'a str,
    pub actors: u32,
    pub labellers: u32,
    pub secret_file: Option<&'a Path>,
    pub tls: &'a crate::TlsArgs,
    pub config: Option<&'a Path>,
    pub out: &'a Path,
    /// How long to keep trying to reach the run.
    pub wait: Duration,
    /// `actor.claim_ahead` of this host's actors.
    pub claim_ahead: usize,
    /// Join again (trying for `wait`) when the run is lost (a partition, host A's
    /// bridge restarted), instead of exiting.
    pub rejoin: bool,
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
    let own_config = args.config.map(Config::load).transpose()?;
    let mut started = started;
    let mut lost: Option<String> = None;
    loop {
        let end = join_once(args, own_config.as_ref(), started);
        // A rejoin that fails is the lost run's end: say so (the run may have finished
        // while this host was cut off from it; only host A knows).
        let end = match lost.take() {
            Some(why) => end.with_context(|| {
                format!(
                    "{why}; joining again failed for {:?} (the run may have finished \
                     meanwhile: host A's output says)",
                    args.wait
                )
            })?,
            None => end?,
        };
        match end {
            JoinEnd::Ended(code) => return Ok(code),
            JoinEnd::Lost(why) => {
                say!("{why}; joining again (for up to {:?})", args.wait);
                started = Instant::now();
                lost = Some(why);
            }
        }
    }
}

/// How one join ended: the join's exit, or (with `--rejoin`) the run lost.
enum JoinEnd {
    Ended(ExitCode),
    Lost(String),
}

/// Reaches the run, joins it and supervises this host's roles until the run ends for
/// them.
fn join_once(
    args: &JoinArgs,
    own_config: Option<&Config>,
    started: Instant,
) -> anyhow::Result<JoinEnd> {
    let joining = reach(args, started)?;
    let info = joining.info().clone();
    let (config, theirs) = local_config(args, &info)?;
    let ours = match own_config {
        Some(c) => schema(c)?,
        None => theirs.clone(),
    };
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
    let reply = joined.reply().clone();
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
    let roles: Vec<Role> = (0..args.actors)
        .map(|i| Role::Actor(reply.index_base + i))
        .chain((0..args.labellers).map(Role::Labeller))
        .collect();
    let mut host = JoinedRoles {
        exe: SelfExe::current().context("cannot find the imitate executable")?,
        run: &run,
        joined: &joined,
        started,
        first_rows_said: false,
        lost: None,
    };
    let report = host.supervise(&roles);
    let lost = host.lost.take();
    let summary = joined.leave();
    run.namespace.remove_residue();
    let summary = summary?;
    say_summary(&run, &summary);
    let report = report?;
    let lost = lost.or(summary.lost);
    // Lost (its roles were stopped for it), not stopped by a signal nor failed.
    if let Some(why) = &lost
        && args.rejoin
        && imitate_protocol::signals::received().is_none()
        && report.failure.is_none()
    {
        return Ok(JoinEnd::Lost(why.clone()));
    }
    outcome(report, lost).map(JoinEnd::Ended)
}

/// `imitate certs DIR --host NAME...`: a run's TLS certificates; the files made.
pub fn make_certs(dir: &Path, hosts: &[String]) -> anyhow::Result<Vec<std::path::PathBuf>> {
    Ok(imitate_bridge::make_certs(dir, hosts)?)
}

/// `imitate secret FILE`: a fresh secret for runs across hosts, owner-only.
pub fn write_secret(file: &Path) -> anyhow::Result<()> {
    Ok(imitate_bridge::write_secret(file)?)
}

/// Connects to the run's bridge, trying again until `--wait` is over; a signal meanwhile
/// gives up.
fn reach(args: &JoinArgs, started: Instant) -> anyhow::Result<Joining> {
    let Some(secret_file) = args.secret_file else {
        anyhow::bail!(
            "joining needs the run's secret: --secret-file FILE, the file the run's \
             --secret-file names (copied here, owner-only)"
        );
    };
    let secret = Some(imitate_bridge::read_secret(secret_file)?);
    // Signals from now on stop this host's part of the run, not this process outright.
    let shutdown = Shutdown::on_signals();
    say!("joining {} ...", args.endpoint);
    let tls = args.tls.tls()?;
    anyhow::ensure!(
        args.endpoint.starts_with("tls/") == tls.is_some(),
        "{}: tls/HOST:PORT goes with --tls-ca, --tls-cert and --tls-key, tcp/HOST:PORT \
         without them",
        args.endpoint
    );
    let opts = JoinOptions {
        endpoint: args.endpoint.to_owned(),
        secret,
        tls,
    };
    loop {
        match Joining::connect(&opts) {
            Ok(j) => return Ok(j),
            Err(_) if started.elapsed() < args.wait && !shutdown.requested() => {
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(e) => return Err(e.into()),
        }
    }
}

/// This host's config of the run (the run's, with this host's actors, labellers, name
/// and claim-ahead), checked, and the run's schema.
fn local_config(
    args: &JoinArgs,
    info: &imitate_bridge::RunInfo,
) -> anyhow::Result<(Config, imitate_protocol::Schema)> {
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
    crate::role_host::actor_expert(&config).context(
        "this host cannot load the run's expert (a checkpoint must be at the same path here)",
    )?;
    Ok((config, theirs))
}

/// What this host gave the run and how the weights reached it.
/// (Printed, and written to this host's `events.jsonl` as `host_summary`.)
fn say_summary(run: &RunDir, summary: &imitate_bridge::JoinSummary) {
    let mut lat = summary.weights_us.clone();
    let p50 = f64::from(imitate_bridge::percentile(&mut lat, 50.0)) / 1000.0;
    let p99 = f64::from(imitate_bridge::percentile(&mut lat, 99.0)) / 1000.0;
    say!(
        "host {}: {} rows in {} batches sent to the run; weights broadcast to this host \
         p50 {p50:.2} ms, p99 {p99:.2} ms over {} version(s); {}",
        summary.host,
        summary.rows_up,
        summary.batches_up,
        lat.len(),
        clock_note(summary.same_clock, summary.offset_ns, summary.rtt_us)
    );
    let fields = serde_json::json!({
        "host": summary.host,
        "rows_up": summary.rows_up,
        "batches_up": summary.batches_up,
        "weights_p50_ms": p50,
        "weights_p99_ms": p99,
        "versions": lat.len(),
    });
    crate::roles::Events::append(&run.path, "host_summary", fields);
    info!(
        rows = summary.rows_up,
        batches = summary.batches_up,
        "left the run"
    );
}

/// The join's exit: a role that failed, the run lost, a signal, or the run's end.
fn outcome(report: Report, lost: Option<String>) -> anyhow::Result<ExitCode> {
    if let Some(line) = report.restarts_line() {
        say!("{line}");
    }
    if let Some(f) = report.failure {
        eprintln!("join failed: {f}");
        return Ok(ExitCode::FAILURE);
    }
    if let Some(why) = lost {
        eprintln!("{why}");
        return Ok(ExitCode::FAILURE);
    }
    if report.interrupted {
        say!("left the run");
        return Ok(ExitCode::from(EXIT_SIGNALLED));
    }
    say!("the run finished");
    Ok(ExitCode::SUCCESS)
}

/// A joined host's children: its actors and labellers, supervised until the run ends
/// for them (each exits on the run's `STOP`), the host loses the run, or a signal.
struct JoinedRoles<'a> {
    exe: SelfExe,
    run: &'a RunDir,
    joined: &'a imitate_bridge::Joined,
    started: Instant,
    first_rows_said: bool,
    /// The run was lost (nothing heard from it): why.
    lost: Option<String>,
}

impl JoinedRoles<'_> {
    /// Starts `roles` and supervises them until each has ended.
    fn supervise(&mut self, roles: &[Role]) -> anyhow::Result<Report> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .context("cannot start the async runtime")?;
        rt.block_on(async {
            let mut sup = Supervisor::new(Rules {
                restarts: self.run.config.run.restarts,
                grace: GRACE,
                tick: Duration::from_millis(200),
                children: "this host's roles (they give their blocks back)",
            })?;
            sup.start_all(self, roles)?;
            sup.run(self).await
        })
    }
}

impl Host for JoinedRoles<'_> {
    type Kind = Role;

    fn name(&self, role: Role) -> String {
        role.name()
    }

    fn spawn(&mut self, role: Role) -> anyhow::Result<tokio::process::Child> {
        spawn(&self.exe, self.run, role)
    }

    fn judge(&mut self, _role: Role, status: ExitStatus, phase: Phase) -> Exit {
        let expected = status.success()
            || phase.stopping
            || self.lost.is_some()
            || status.code() == Some(i32::from(EXIT_LEARNER_GONE))
            || status.code() == Some(i32::from(EXIT_SIGNALLED));
        if expected {
            Exit::Expected
        } else {
            Exit::Replace
        }
    }

    fn failure_note(&self, role: Role) -> String {
        format!("its log: {}", self.run.log_path(&role.name()).display())
    }

    /// The bridge's news: the first rows sent, or the run lost (this host's roles then
    /// stop: their blocks go to the run's others).
    fn tick(&mut self, _kept: &[Role]) -> Vec<Action<Role>> {
        if !self.first_rows_said
            && let Some(t) = self.joined.first_rows()
        {
            self.first_rows_said = true;
            let seconds = t.duration_since(self.started).as_secs_f64();
            say!("first rows sent to the run {seconds:.2} s after `imitate join` started");
            let fields = serde_json::json!({ "seconds": seconds });
            crate::roles::Events::append(&self.run.path, "first_rows", fields);
        }
        if self.lost.is_none()
            && let Some(why) = self.joined.lost()
        {
            let note =
                format!("{why}; this host's roles stop (their blocks go to the run's others)");
            self.lost = Some(why);
            return vec![Action::Stop(Stop::Interrupted(note))];
        }
        Vec::new()
    }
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

/// Starts a role of this host's run directory (it dies with this process).
fn spawn(exe: &SelfExe, run: &RunDir, role: Role) -> anyhow::Result<tokio::process::Child> {
    let name = role.name();
    let stderr_path = run.stderr_path(&name);
    let stderr = RunDir::open_log(&stderr_path)?;
    let mut cmd = tokio::process::Command::from(exe.command());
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
    exit_with_parent(cmd.as_std_mut());
    cmd.kill_on_drop(true)
        .spawn()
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
