//! The role subcommands: each connects to its run, runs one library loop, and reports.

use std::path::Path;
use std::process::ExitCode;

use imitate_envs::{EnvSpec, EvalSummary};
use imitate_learner::{LearnerError, Progress, RunSummary};
use imitate_protocol::{Role, Shutdown, StopCause, Wire, ipc};
use tracing::{error, info};

use crate::role_host::{Ended, RoleSpec};
use crate::rundir::{RunDir, schema};

/// Exit code of a role stopped by SIGINT/SIGTERM (128 + SIGINT, as shells report it).
pub const EXIT_SIGNALLED: u8 = 130;
/// Exit code of an actor or labeller that stopped because the learner is gone: its
/// launcher waits for the learner's own exit (which resumes the run, or ends it) instead
/// of replacing it.
pub const EXIT_LEARNER_GONE: u8 = 3;

/// The file this process's tracing goes to. The subscriber is installed once per
/// process; a process that runs one run after another (`imitate.run` called twice from
/// Python, in-process) points it at each run's log in turn.
static LOG_FILE: std::sync::Mutex<Option<std::fs::File>> = std::sync::Mutex::new(None);

/// Writes to [`LOG_FILE`] (nothing while there is none).
struct CurrentLog;

impl std::io::Write for CurrentLog {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        match LOG_FILE.lock().as_deref_mut() {
            Ok(Some(f)) => f.write(bytes),
            _ => Ok(bytes.len()),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match LOG_FILE.lock().as_deref_mut() {
            Ok(Some(f)) => f.flush(),
            _ => Ok(()),
        }
    }
}

/// Sends the tracing of this process to `logs/<name>.log` of the run (appended to).
pub fn init_logging(run: &RunDir, name: &str) -> anyhow::Result<()> {
    let path = run.log_path(name);
    let file = RunDir::open_log(&path)?;
    if let Ok(mut current) = LOG_FILE.lock() {
        *current = Some(file);
    }
    static INSTALLED: std::sync::Once = std::sync::Once::new();
    INSTALLED.call_once(|| {
        let mut filter = tracing_subscriber::EnvFilter::try_from_default_env()
            .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
        if name == "bridge" {
            // zenoh says why it refused a host (a wrong or missing secret) only at debug.
            if let Ok(d) = "zenoh_transport::unicast::establishment::accept=debug".parse() {
                filter = filter.add_directive(d);
            }
        }
        // A host that installed a subscriber of its own keeps it.
        use tracing_subscriber::layer::{Layer, SubscriberExt};
        use tracing_subscriber::util::SubscriberInitExt;
        let layer = tracing_subscriber::fmt::layer()
            .with_writer(|| CurrentLog)
            .with_ansi(false)
            .with_filter(filter)
            .with_filter(tracing_subscriber::filter::filter_fn(|m| {
                secret_safe(m.target(), *m.level())
            }));
        let _ = tracing_subscriber::registry().with(layer).try_init();
    });
    Ok(())
}

/// Whether an event of `target` at `level` may be logged, whatever `RUST_LOG` asks: zenoh
/// logs its whole config (the run's secret with it) at debug, so zenoh's crates log at
/// info at most, but for why it refused a host (the handshake's debug lines).
fn secret_safe(target: &str, level: tracing::Level) -> bool {
    !target.starts_with("zenoh")
        || level <= tracing::Level::INFO
        || (level <= tracing::Level::DEBUG
            && target.starts_with("zenoh_transport::unicast::establishment::accept"))
}

/// Connects a role process to its run; it stops on SIGINT/SIGTERM. Logs and returns the
/// error if it cannot connect.
fn connect(run: &RunDir, role: Role) -> anyhow::Result<Wire<ipc::Service>> {
    let schema = schema(&run.config)?;
    let wire = Wire::connect(&run.namespace, schema, role, Shutdown::on_signals())
        .inspect_err(|e| error!("{e}"))?;
    info!(role = %role.name(), namespace = run.namespace.id(), "connected");
    Ok(wire)
}

/// Prints the learner's progress: status lines as they are, one line per round, peers
/// that come and go, and on a terminal a bar for the work within a round (blocks
/// collected or evaluated, steps trained), cleared when the round's line is printed.
/// Everything but the work also goes to the run's `events.jsonl` ([`Events`]).
pub fn print_progress<'a>(run: &RunDir, spec: &'a EnvSpec) -> impl FnMut(Progress) + Send + 'a {
    let mut bar = imitate_viz::Progress::on_terminal();
    let mut events = Events::open(&run.path);
    move |p| {
        events.record(&p);
        match p {
            Progress::Work {
                phase,
                done,
                total,
                unit,
            } => bar.update(phase, done, total, unit),
            Progress::Status(s) => bar.println(s),
            Progress::Peer { event, .. } => bar.println(&format!("learner: {event}")),
            Progress::Round(r) => {
                bar.clear();
                say!("{}", round_line(spec, r));
            }
        }
    }
}

/// `events.jsonl` in a run directory: what the learner reported, one JSON object a line,
/// each with `t` (seconds since the Unix epoch) and `event`: `status` (`text`), `round`
/// (`round` and every log.csv column by name, as log.csv writes it, NaN as null) or
/// `peer` (`round`, `name`, `change`: joined, left, died, replaced). Programs read it
/// instead of the printed lines (the benchmarks do); appended to by every learner of the
/// run (a resumed one too), a torn last line is what a crash can leave.
pub struct Events {
    file: Option<std::fs::File>,
}

impl Events {
    pub fn path(run_dir: &Path) -> std::path::PathBuf {
        run_dir.join("events.jsonl")
    }

    /// Appends one event of another kind (a joined host's: `first_rows`, `host_summary`)
    /// to `run_dir`'s file, with its time; a file that cannot be written costs nothing.
    pub fn append(run_dir: &Path, event: &str, fields: serde_json::Value) {
        let mut o = serde_json::Map::new();
        o.insert("t".into(), unix_seconds().into());
        o.insert("event".into(), event.into());
        if let serde_json::Value::Object(f) = fields {
            o.extend(f);
        }
        let mut events = Self::open(run_dir);
        events.write(&serde_json::Value::Object(o));
    }

    fn write(&mut self, line: &serde_json::Value) {
        if let Some(f) = &mut self.file {
            use std::io::Write;
            // One write per line, so a reader never sees half of one (but after a crash).
            if let Err(e) = f.write_all(format!("{line}\n").as_bytes()) {
                tracing::warn!("events.jsonl: {e}");
                self.file = None;
            }
        }
    }

    /// Opens the file for appending; without it (a read-only folder) nothing is
    /// recorded, and the run goes on (its log.csv holds every round).
    fn open(run_dir: &Path) -> Self {
        let path = Self::path(run_dir);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path);
        if let Err(e) = &file {
            tracing::warn!("cannot write {}: {e}", path.display());
        }
        Self { file: file.ok() }
    }

    fn record(&mut self, p: &Progress) {
        let t = unix_seconds();
        let line = match p {
            Progress::Work { .. } => return,
            Progress::Status(text) => {
                serde_json::json!({"t": t, "event": "status", "text": text})
            }
            Progress::Round(r) => {
                let mut o = serde_json::Map::new();
                o.insert("t".into(), t.into());
                o.insert("event".into(), "round".into());
                // Each column as log.csv writes it (integers stay integers); NaN is null.
                for (name, text) in r.fields() {
                    let v = serde_json::from_str(&text).unwrap_or(serde_json::Value::Null);
                    o.insert(name.into(), v);
                }
                serde_json::Value::Object(o)
            }
            Progress::Peer { round, event } => serde_json::json!({
                "t": t, "event": "peer", "round": round, "name": event.name, "change": event.change,
            }),
        };
        self.write(&line);
    }
}

/// Seconds since the Unix epoch, the time of an event.
fn unix_seconds() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The one line a finished round prints.
fn round_line(spec: &EnvSpec, r: &imitate_learner::RoundRecord) -> String {
    match r {
        // A PPO update, or PPO's round 0 (the initial policy evaluated, nothing trained).
        r if r.ppo.value_loss.is_finite() || (r.samples == 0 && r.train_loss.is_nan()) => {
            format!(
                "round {:>2}  steps {:>8}  return {:>7.2} ± {:.2} (rollout {:.2})  {}  kl {:.4}  clip {:.2}  ev {:.2}  [{:.1} s: rollout {:.3}, update {:.3}, eval {:.3}]",
                r.round,
                r.env_steps,
                r.eval.return_mean,
                r.eval.return_std,
                r.rollout_return,
                success_brief(spec, &r.eval),
                r.ppo.approx_kl,
                r.ppo.clip_fraction,
                r.ppo.explained_variance,
                r.wall_seconds,
                r.collect_seconds,
                r.train_seconds,
                r.eval_seconds
            )
        }
        r => format!(
            "round {:>2}  beta {:.2}  samples {:>6}  loss {:>8.4}  {}  return {:>7.2} ± {:.2}  [{:.1} s: collect {:.2}, train {:.2}, eval {:.2}]",
            r.round,
            r.beta,
            r.samples,
            r.train_loss,
            success_brief(spec, &r.eval),
            r.eval.return_mean,
            r.eval.return_std,
            r.wall_seconds,
            r.collect_seconds,
            r.train_seconds,
            r.eval_seconds
        ),
    }
}

/// A round line's success figures: the rates and mean final distance of a goal env, the
/// no-fall rate of a legged robot.
fn success_brief(spec: &EnvSpec, e: &EvalSummary) -> String {
    if spec.success.uses_distance() {
        format!(
            "success {:.2} (<{}: {:.2})  dist {:.4}",
            e.success_rate, spec.loose_success_radius, e.loose_success_rate, e.final_distance_mean
        )
    } else if spec.success == imitate_envs::SuccessRule::Reported {
        format!("success (env info) {:.2}", e.success_rate)
    } else if !spec.success.has_success() {
        "no success figure".to_owned()
    } else {
        format!("no fall {:.2}", e.success_rate)
    }
}

/// How the learner's run ended, for its user: the summary of a finished run, 130 for a
/// run stopped by a signal, or the error.
pub fn report_learner(
    run: &RunDir,
    spec: &EnvSpec,
    result: Result<RunSummary, LearnerError>,
) -> anyhow::Result<ExitCode> {
    let s = match result {
        Ok(s) => s,
        Err(LearnerError::Stopped {
            round,
            stage,
            cause: StopCause::Signal | StopCause::Requested,
        }) => {
            info!(round, stage, "learner stopped by signal");
            eprintln!("learner: stopped by signal in round {round} ({stage})");
            return Ok(ExitCode::from(EXIT_SIGNALLED));
        }
        Err(e) => {
            error!("{e}");
            return Err(e.into());
        }
    };
    let e = &s.final_eval;
    let rows = &s.rows;
    say!();
    say!(
        "run finished in {:.1} s: {}",
        s.wall_seconds,
        run.path.display()
    );
    if spec.success.uses_distance() {
        say!(
            "  evaluation ({} episodes): success {:.2} at {} m, {:.2} at {} m",
            e.episodes,
            e.success_rate,
            spec.success_radius,
            e.loose_success_rate,
            spec.loose_success_radius
        );
        say!(
            "  return {:.2} ± {:.2} (successful episodes {:.2}), final distance {:.4} ± {:.4}",
            e.return_mean,
            e.return_std,
            e.success_return_mean,
            e.final_distance_mean,
            e.final_distance_std
        );
    } else if !spec.success.has_success() {
        say!(
            "  evaluation ({} episodes): return {:.2} ± {:.2} (the env reports no success)",
            e.episodes,
            e.return_mean,
            e.return_std
        );
    } else {
        let what = match spec.success {
            imitate_envs::SuccessRule::Reported => "succeeded as the env's info reports it",
            _ => "ran to the step limit without falling",
        };
        say!(
            "  evaluation ({} episodes): return {:.2} ± {:.2}, {:.2} {what}",
            e.episodes,
            e.return_mean,
            e.return_std,
            e.success_rate
        );
    }
    say!(
        "  rows: produced {}, labelled {}, stored {}, dropped {} (expert {}, stale {})",
        rows.produced,
        rows.labelled,
        rows.stored,
        rows.dropped(),
        rows.dropped_by_expert,
        rows.dropped_stale
    );
    if rows.loaded > 0 {
        say!("  rows loaded from the dataset: {}", rows.loaded);
    }
    say!(
        "  files: config.toml, log.csv, events.jsonl, curve.png, curve.svg, policy.safetensors, checkpoints/, dataset/, logs/{}",
        if run.path.join("tensorboard").is_dir() {
            ", tensorboard/ (tensorboard --logdir DIR)"
        } else {
            ""
        }
    );
    info!(?rows, wall = s.wall_seconds, "learner finished");
    Ok(ExitCode::SUCCESS)
}

pub fn learner(dir: &Path, resume: bool) -> anyhow::Result<ExitCode> {
    host(RunDir::open(dir)?, RoleSpec::Learner { resume })
}

pub fn expert(dir: &Path, index: u32) -> anyhow::Result<ExitCode> {
    let run = RunDir::open(dir)?;
    let role = RoleSpec::labeller(&run.config, index, dir)?;
    host(run, role)
}

/// `imitate actor --run DIR [--index I]`: joins the run (started by the launcher, or by
/// hand to add an actor to a live run); without an index it takes the lowest one no live
/// actor of the run has.
pub fn actor(dir: &Path, index: Option<u32>) -> anyhow::Result<ExitCode> {
    let run = RunDir::open(dir)?;
    let max = imitate_protocol::MAX_ACTORS as u32;
    let index = match index {
        Some(i) => i,
        None => {
            let live = run.namespace.alive_node_names();
            (0..max)
                .find(|i| !live.contains(&Role::Actor(*i).name()))
                .ok_or_else(|| anyhow::anyhow!("the run already has {max} live actors"))?
        }
    };
    anyhow::ensure!(
        index < max,
        "actor index {index} is out of range: a run has at most {max} actors, 0 .. {}",
        max - 1
    );
    host(run, RoleSpec::Actor(index))
}

/// This process as `role` of `run`: its log, what it needs, its connection, its loop,
/// and the exit code of how that ended.
fn host(run: RunDir, role: RoleSpec) -> anyhow::Result<ExitCode> {
    let name = role.role().name();
    init_logging(&run, &name)?;
    let spec = imitate_envs::spec(&run.config.env.id)?;
    let loaded = role.load(&run.config)?;
    let wire = connect(&run, role.role())?;
    // Only the learner reports progress (printed, and written to events.jsonl).
    let ended = match role {
        RoleSpec::Learner { .. } => {
            let mut progress = print_progress(&run, &spec);
            loaded.run(&wire, &run.config, &spec, &run.path, &mut progress)
        }
        _ => loaded.run(&wire, &run.config, &spec, &run.path, &mut |_| {}),
    };
    match ended {
        Ended::Learner(result) => report_learner(&run, &spec, result),
        Ended::Labeller(result) => finish(&name, result.map(|s| s.stopped)),
        Ended::Actor(result) => finish(&name, result.map(|s| s.stopped)),
    }
}

/// `imitate bridge --run DIR --listen ENDPOINT`: the run's bridge to other hosts
/// (started by `imitate run --listen`); it ends after the run's `STOP` has gone down.
#[cfg(feature = "hosts")]
pub fn bridge(
    dir: &Path,
    listen: &str,
    secret_file: Option<&Path>,
    tls: &crate::TlsArgs,
) -> anyhow::Result<ExitCode> {
    let run = RunDir::open(dir)?;
    init_logging(&run, "bridge")?;
    let schema = schema(&run.config)?;
    let secret = secret_file.map(imitate_bridge::read_secret).transpose()?;
    let tls = tls.tls()?;
    let spec = imitate_envs::spec(&run.config.env.id)?;
    let stride = imitate_protocol::messages::TransitionLayout {
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
    }
    .stride();
    let info = imitate_bridge::RunInfo {
        run_id: run.namespace.id().to_owned(),
        name: run.config.run.name.clone(),
        build: host_build(),
        config_toml: run.config.to_toml(),
        schema: schema.describe(),
        on_policy: run.config.plan().on_policy(),
        epoch: random_u64(),
        boot_id: imitate_bridge::boot_id(),
    };
    let opts = imitate_bridge::ServeOptions {
        endpoint: listen.to_owned(),
        secret,
        dictionary: run.path.join("bridge.users"),
        tls,
        batch_floats: run.config.actor.batch_rows * stride,
        first_remote_index: (run.config.run.actors as u32).max(32),
        say: |line| say!("{line}"),
    };
    let shutdown = Shutdown::on_signals();
    let result =
        imitate_bridge::serve::<ipc::Service>(&run.namespace, schema, info, opts, shutdown);
    let _ = std::fs::remove_file(run.path.join("bridge.users"));
    match result {
        Ok(s) => {
            info!(
                joined = s.joined,
                refused = s.refused,
                lost = s.lost,
                batches = s.batches_in,
                rows = s.rows_in,
                refused_batches = s.refused_batches,
                "bridge finished"
            );
            finish("bridge", Ok::<_, imitate_bridge::BridgeError>(s.stopped))
        }
        Err(e) => finish("bridge", Err::<Option<StopCause>, _>(e)),
    }
}

/// The bridge role in a build without the `hosts` feature: refused.
#[cfg(not(feature = "hosts"))]
pub fn bridge(_: &Path, _: &str, _: Option<&Path>, _: &crate::TlsArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!(crate::NO_HOSTS)
}

/// This host's build as the bridge compares it.
#[cfg(feature = "hosts")]
pub fn host_build() -> imitate_bridge::Build {
    imitate_bridge::Build::here(
        env!("CARGO_PKG_VERSION"),
        &imitate_policy::inference_kernel(),
    )
}

/// A random number (the bridge's epoch): from the process's hasher keys and the clock.
pub fn random_u64() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(imitate_protocol::messages::monotonic_ns());
    h.write_u32(std::process::id());
    h.finish()
}

/// Turns how a role's loop ended into the process's exit code: 0 when the learner said
/// stop, 130 when a signal stopped it, an error when a peer it needs left or the loop
/// failed (logged to the role's file and reported by `main`).
pub fn finish<E: std::error::Error + Send + Sync + 'static>(
    role: &str,
    result: Result<Option<StopCause>, E>,
) -> anyhow::Result<ExitCode> {
    match result {
        Ok(None) => {
            info!("{role} finished");
            Ok(ExitCode::SUCCESS)
        }
        Ok(Some(StopCause::Signal | StopCause::Requested)) => {
            info!("{role} stopped by signal");
            Ok(ExitCode::from(EXIT_SIGNALLED))
        }
        Ok(Some(StopCause::PeerGone(peer))) => {
            error!("{peer} left the run");
            eprintln!("error: {role}: {peer} left the run (its process is gone); stopping");
            // Actors and labellers watch the learner only: that is who went.
            Ok(ExitCode::from(EXIT_LEARNER_GONE))
        }
        Err(e) => {
            error!("{e}");
            Err(e.into())
        }
    }
}
