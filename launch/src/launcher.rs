//! `imitate run`: prepare the run directory, start every role as a child process (or,
//! with `--in-process`, as a thread of this one), supervise them, shut down on
//! completion, failure, Ctrl-C or SIGTERM, and sweep the run's shared-memory namespace.
//!
//! The roles are supervised by [`crate::supervisor`], whose one stop path sends SIGTERM
//! to every child still running (unless the learner finished: they exit on its `STOP`),
//! waits a grace period, then SIGKILLs stragglers; `Roles` says what each role's exit
//! means (a dead actor or labeller is replaced, a crashed learner resumes the run, an
//! actor scaled away leaves). Every child is reaped before the namespace is swept.

use imitate_protocol::exe::SelfExe;
use std::collections::BTreeMap;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{ExitCode, ExitStatus, Stdio};
use std::time::Duration;

use anyhow::Context;
use imitate_config::Config;
use tokio::process::Command;

use imitate_protocol::Shutdown;

use crate::role_host::RoleSpec;
use crate::roles::{EXIT_LEARNER_GONE, EXIT_SIGNALLED};
use crate::rundir::{RunDir, sweep_abandoned};
use crate::supervisor::exit_with_parent;
use crate::supervisor::{Action, Exit, GRACE, Host, Phase, Rules, Stop, Supervisor};
use crate::{BridgeArgs, RunArgs};

/// Loads a config, applies the command-line overrides and creates its run directory.
pub fn prepare(args: &RunArgs) -> anyhow::Result<RunDir> {
    let config_path = &args.config;
    let config = Config::load(config_path)?;
    if let Some(s) = args.seed {
        anyhow::ensure!(
            i64::try_from(s).is_ok(),
            "--seed {s}: at most {} (what a config file's integer holds)",
            i64::MAX
        );
    }
    // Every override is a field set by its path, checked once with the others.
    // A config's paths are TOML strings: UTF-8.
    for p in [
        &args.dataset,
        &args.init_from,
        &args.bc_dataset,
        &args.expert,
    ]
    .into_iter()
    .flatten()
    {
        anyhow::ensure!(
            p.to_str().is_some(),
            "{}: a path in a config must be UTF-8",
            p.display()
        );
    }
    let path = |p: &Path| toml::Value::String(p.to_string_lossy().into_owned());
    let mut fields: Vec<(&str, toml::Value)> = args
        .set
        .iter()
        .map(|(f, v)| (f.as_str(), v.clone()))
        .collect();
    let typed = [
        (
            "run.actors",
            args.actors.map(|a| toml::Value::Integer(a as i64)),
        ),
        ("run.name", args.name.clone().map(toml::Value::String)),
        (
            "run.seed",
            args.seed.map(|s| toml::Value::Integer(s as i64)),
        ),
        ("algorithm.dataset", args.dataset.as_deref().map(path)),
        ("train.init_from", args.init_from.as_deref().map(path)),
        ("algorithm.bc_dataset", args.bc_dataset.as_deref().map(path)),
        (
            "expert.kind",
            args.expert
                .as_ref()
                .map(|_| toml::Value::String("policy".into())),
        ),
        ("expert.checkpoint", args.expert.as_deref().map(path)),
    ];
    fields.extend(typed.into_iter().filter_map(|(f, v)| Some((f, v?))));
    let mut config = config.with_fields(&fields, config_path).map_err(|e| {
        let given: Vec<String> = fields.iter().map(|(f, v)| format!("{f}={v}")).collect();
        anyhow::anyhow!("{}: {}", given.join(" "), e.reason())
    })?;
    config.check(config_path)?;
    python_paths(&mut config, config_path)?;
    crate::rundir::load_env(&config).with_context(|| format!("in {}", config_path.display()))?;
    let spec = imitate_envs::spec(&config.env.id)
        .with_context(|| format!("in {}", config_path.display()))?;
    // Checked before any process starts.
    imitate_learner::check_inputs(&config, &spec)?;
    absolute_inputs(&mut config)?;
    let mut run = RunDir::create(&args.out, config)?;
    if let Some(src) = run.config.train.init_from.clone() {
        // A copy in the run directory: the source may be overwritten (a live run's
        // policy.safetensors) or moved, and a resume must start from the same weights.
        let dst = run.path.join("init.safetensors");
        std::fs::copy(&src, &dst)
            .with_context(|| format!("cannot copy {} into the run", src.display()))?;
        run.config.train.init_from = Some(dst.canonicalize()?);
        run.write_config()?;
    }
    Ok(run)
}

/// Where a Python env's factory and a Python expert's module are found first: the given
/// folder, or the config file's; absolute, so every role finds them.
fn python_paths(config: &mut Config, config_path: &Path) -> anyhow::Result<()> {
    let beside = config_path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let expert = config.expert.kind == imitate_config::ExpertKind::Python;
    let env = config.env.factory.is_some();
    for (wanted, field, name) in [
        (expert, &mut config.expert.python_path, "expert.python_path"),
        (env, &mut config.env.python_path, "env.python_path"),
    ] {
        if wanted && field.is_none() {
            *field = Some(beside.to_path_buf());
        }
        if let Some(d) = field.as_deref() {
            let abs = d
                .canonicalize()
                .with_context(|| format!("cannot resolve {name} {}", d.display()))?;
            *field = Some(abs);
        }
    }
    Ok(())
}

/// The config's input paths made absolute (every role finds them wherever it starts),
/// the expert loaded and checked on the way.
fn absolute_inputs(config: &mut Config) -> anyhow::Result<()> {
    if let Some(d) = &config.algorithm.dataset {
        // Stored absolute, so every role finds it.
        let abs = d
            .canonicalize()
            .with_context(|| format!("cannot resolve the dataset folder {}", d.display()))?;
        config.algorithm.dataset = Some(abs);
    }
    // The expert is loaded and checked before any process starts.
    crate::role_host::actor_expert(config)?;
    for (field, what) in [
        (&mut config.expert.checkpoint, "the expert checkpoint"),
        (
            &mut config.expert.vecnormalize,
            "the expert's VecNormalize statistics",
        ),
    ] {
        if let Some(c) = field.as_deref() {
            let abs = c
                .canonicalize()
                .with_context(|| format!("cannot resolve {what} {}", c.display()))?;
            *field = Some(abs);
        }
    }
    if let Some(d) = &config.algorithm.bc_dataset {
        let abs = d
            .canonicalize()
            .with_context(|| format!("cannot resolve the demonstrations folder {}", d.display()))?;
        config.algorithm.bc_dataset = Some(abs);
    }
    Ok(())
}

/// Where a run's bridge to other hosts listens (`--listen`), checked.
#[derive(Debug, Clone)]
pub struct Listen {
    pub endpoint: String,
    pub secret_file: Option<PathBuf>,
    /// TLS files, absolute.
    pub tls: crate::TlsArgs,
}

impl BridgeArgs {
    /// Checks `--listen` and `--secret-file` before anything starts.
    pub fn check(&self, mode: Mode) -> anyhow::Result<Option<Listen>> {
        let Some(endpoint) = &self.listen else {
            anyhow::ensure!(
                self.secret_file.is_none() && !self.tls.given(),
                "--secret-file and --tls-* are for --listen: give --listen too"
            );
            return Ok(None);
        };
        anyhow::ensure!(
            mode == Mode::Processes,
            "--listen bridges the run's shared-memory services to other hosts; with \
             --in-process they are threads' local services: drop one of the two"
        );
        anyhow::ensure!(crate::HAS_HOSTS, crate::NO_HOSTS);
        let secret_file = match &self.secret_file {
            Some(f) => {
                #[cfg(feature = "hosts")]
                imitate_bridge::read_secret(f)?;
                Some(
                    f.canonicalize()
                        .with_context(|| format!("cannot resolve {}", f.display()))?,
                )
            }
            None => None,
        };
        #[cfg(feature = "hosts")]
        let tls = match self.tls.tls()? {
            Some(t) => crate::TlsArgs {
                tls_ca: Some(t.ca),
                tls_cert: Some(t.cert),
                tls_key: Some(t.key),
            },
            None => crate::TlsArgs::default(),
        };
        #[cfg(not(feature = "hosts"))]
        let tls = crate::TlsArgs::default();
        #[cfg(feature = "hosts")]
        imitate_bridge::check_listen(endpoint, secret_file.is_some(), tls.given())?;
        Ok(Some(Listen {
            endpoint: endpoint.clone(),
            secret_file,
            tls,
        }))
    }
}

/// How the roles of a run are started: one process each (`ipc` services), or one
/// thread each in this process (`local` services).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Processes,
    InProcess,
}

pub fn run(args: &RunArgs, mode: Mode, bridge: &BridgeArgs) -> anyhow::Result<ExitCode> {
    run_reporting(args, mode, bridge, &mut None)
}

/// [`run`], setting `dir` to the run directory once it is made.
pub fn run_reporting(
    args: &RunArgs,
    mode: Mode,
    bridge: &BridgeArgs,
    dir: &mut Option<PathBuf>,
) -> anyhow::Result<ExitCode> {
    sweep_abandoned();
    let bridge = bridge.check(mode)?;
    // A config that needs Python runs as the Python package's command (errors in the
    // file are prepare's to report).
    if let Ok(config) = Config::load(&args.config) {
        crate::python_host::hand_over(&config)?;
    }
    let run = prepare(args)?;
    *dir = Some(run.path.clone());
    let config_path = &args.config;
    say!(
        "run {} -> {} (namespace {}, {} actor(s){})",
        config_path.display(),
        run.path.display(),
        run.namespace.id(),
        run.config.run.actors,
        if mode == Mode::InProcess {
            ", in this process"
        } else {
            ""
        }
    );
    if let Some(b) = &bridge {
        say!(
            "listening for hosts on {} (join with: imitate join {}{})",
            b.endpoint,
            b.endpoint,
            if b.secret_file.is_some() {
                " --secret-file FILE"
            } else {
                ""
            }
        );
    }
    let lock = run.lock()?;
    let mut run = run;
    launch(&mut run, false, mode, lock, bridge)
}

/// `imitate resume DIR`: starts every role again on an interrupted run directory, under a
/// fresh namespace; the learner goes on after the last round in log.csv.
pub fn resume(
    dir: &Path,
    actors: Option<usize>,
    mode: Mode,
    bridge: &BridgeArgs,
) -> anyhow::Result<ExitCode> {
    sweep_abandoned();
    let bridge = bridge.check(mode)?;
    if let Ok(config) = Config::load(&dir.join("config.toml")) {
        crate::python_host::hand_over(&config)?;
    }
    let mut run = RunDir::open(dir)?;
    // Taken before the liveness check, so a second `resume` of the same run waits for
    // nothing and is refused at once.
    let lock = run.lock()?;
    let alive = run.namespace.alive_nodes();
    anyhow::ensure!(
        alive == 0,
        "{alive} process(es) of run {} are still alive; stop them before resuming",
        run.namespace.id()
    );
    // The learner's own check, before anything starts: a finished run, a torn dataset or
    // a checkpoint that does not match its log is reported now.
    let spec = imitate_envs::spec(&run.config.env.id)?;
    imitate_learner::ResumePoint::load(&run.path, &run.config, &spec)?;
    if let Some(n) = actors {
        run.config.run.actors = n;
        run.config.check(&run.path.join("config.toml"))?;
        run.write_config()?;
    }
    run.namespace.remove_residue();
    run.renew_namespace()?;
    say!(
        "resume {} (namespace {}, {} actor(s))",
        run.path.display(),
        run.namespace.id(),
        run.config.run.actors
    );
    launch(&mut run, true, mode, lock, bridge)
}

/// Runs every role of a prepared run directory (the learner told to `resume` or not),
/// then sweeps its namespace. Holds the directory's lock throughout, so two launchers
/// never drive one run.
fn launch(
    run: &mut RunDir,
    resume: bool,
    mode: Mode,
    _lock: std::fs::File,
    bridge: Option<Listen>,
) -> anyhow::Result<ExitCode> {
    let outcome = match mode {
        Mode::Processes => {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .context("cannot start the async runtime")?;
            rt.block_on(supervise(run, resume, bridge))
        }
        Mode::InProcess => run_in_process(run, resume),
    };
    // Every child is reaped by now: nothing of the run can be using the namespace.
    let removed = run.namespace.remove_residue();
    let left = run.namespace.residue();
    if !left.is_empty() {
        eprintln!("warning: shared-memory files of this run remain: {left:?}");
    }
    if removed > 1 {
        // More than iceoryx2's one management segment: some process did not exit cleanly.
        say!("cleaned {removed} shared-memory files left by stopped processes");
    }
    outcome
}

/// Every role on a thread of this process; Ctrl-C or SIGTERM stops them all. Reports the
/// learner's result, or the first role that failed.
fn run_in_process(run: &RunDir, resume: bool) -> anyhow::Result<ExitCode> {
    crate::roles::init_logging(run, "in-process")?;
    let spec = imitate_envs::spec(&run.config.env.id)?;
    let handles = crate::in_process::Handles::shared(Shutdown::on_signals(), run.config.run.actors);
    let mut progress = crate::roles::print_progress(run, &spec);
    let outcome = crate::in_process::run(run, resume, &handles, &mut progress)?;
    let failures: Vec<String> = std::iter::once(
        outcome
            .expert
            .as_ref()
            .err()
            .map(|e| format!("expert: {e}")),
    )
    .chain(
        outcome
            .actors
            .iter()
            .enumerate()
            .map(|(i, a)| a.as_ref().err().map(|e| format!("actor-{i}: {e}"))),
    )
    .flatten()
    .collect();
    if !failures.is_empty() {
        anyhow::bail!("run failed: {}", failures.join("; "));
    }
    crate::roles::report_learner(run, &spec, outcome.learner)
}

fn spawn_role(
    exe: &SelfExe,
    run: &RunDir,
    name: &str,
    args: &[String],
    threads: usize,
    inherit_stdout: bool,
) -> anyhow::Result<tokio::process::Child> {
    let stderr_path = run.stderr_path(name);
    // Appended to, so a resumed run keeps what its first processes said.
    let stderr = RunDir::open_log(&stderr_path)?;
    let mut cmd = Command::from(exe.command());
    cmd.args(args)
        .arg("--run")
        .arg(&run.path)
        .env("RAYON_NUM_THREADS", threads.to_string())
        .stdin(Stdio::null())
        .stdout(if inherit_stdout {
            Stdio::inherit()
        } else {
            Stdio::null()
        })
        .stderr(stderr)
        .kill_on_drop(true);
    exit_with_parent(cmd.as_std_mut());
    cmd.spawn()
        .with_context(|| format!("cannot start the {name} process ({exe})"))
}

/// The last `lines` lines written to `path` after byte `from`.
fn tail(path: &PathBuf, from: u64, lines: usize) -> String {
    let bytes = std::fs::read(path).unwrap_or_default();
    let text = String::from_utf8_lossy(bytes.get(from as usize..).unwrap_or_default());
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n    ")
}

/// What a child process is: a role of the run, or the bridge to other hosts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Role(RoleSpec),
    /// The bridge to other hosts (`--listen`).
    Bridge,
}

impl Kind {
    fn name(&self) -> String {
        match self {
            Kind::Role(r) => r.role().name(),
            Kind::Bridge => imitate_protocol::Role::Bridge.name(),
        }
    }

    fn is_learner(&self) -> bool {
        matches!(self, Kind::Role(RoleSpec::Learner { .. }))
    }

    fn actor(&self) -> Option<u32> {
        match self {
            Kind::Role(RoleSpec::Actor(i)) => Some(*i),
            _ => None,
        }
    }

    /// The process's command line (before `--run DIR`: what `imitate` parses back into
    /// the role), its training threads, and whether its stdout is the launcher's (the
    /// learner's progress and the bridge's notes are what users read).
    fn command(&self, config: &Config, listen: Option<&Listen>) -> (Vec<String>, usize, bool) {
        match self {
            Kind::Role(r) => {
                let args = match *r {
                    RoleSpec::Learner { resume } => {
                        let mut a = vec!["learner".to_owned()];
                        a.extend(resume.then(|| "--resume".to_owned()));
                        a
                    }
                    RoleSpec::Labeller(p) => {
                        vec!["expert".into(), "--index".into(), p.index.to_string()]
                    }
                    RoleSpec::Actor(i) => vec!["actor".into(), "--index".into(), i.to_string()],
                };
                let learner = self.is_learner();
                let threads = if learner { config.train.threads } else { 1 };
                (args, threads, learner)
            }
            Kind::Bridge => {
                let mut args = vec!["bridge".to_owned()];
                if let Some(l) = listen {
                    args.extend(["--listen".into(), l.endpoint.clone()]);
                    if let Some(f) = &l.secret_file {
                        args.extend(["--secret-file".into(), f.display().to_string()]);
                    }
                    args.extend(l.tls.to_args());
                }
                (args, 1, true)
            }
        }
    }
}

/// The processes of a run: the learner first (resuming or not), then the bridge, the
/// labellers (none where the learner reads the rows itself) and the actors.
fn role_kinds(config: &Config, resume: bool, bridge: bool) -> Vec<Kind> {
    let mut roles: Vec<Kind> = RoleSpec::all(config, resume)
        .into_iter()
        .map(Kind::Role)
        .collect();
    if bridge {
        // Before the others: a joined host's actors find it listening once the run is.
        roles.insert(1, Kind::Bridge);
    }
    roles
}

/// The file `imitate scale` writes: the number of actors the launcher should keep.
pub fn scale_file(run_dir: &Path) -> PathBuf {
    run_dir.join("scale")
}

/// After the learner died and every role is gone: sweeps the namespace and checks the
/// run can resume (a learner that finished its last round but died before exiting leaves
/// nothing to resume: the run is finished).
fn prepare_relaunch(run: &mut RunDir) -> anyhow::Result<bool> {
    run.namespace.remove_residue();
    let spec = imitate_envs::spec(&run.config.env.id)?;
    match imitate_learner::ResumePoint::load(&run.path, &run.config, &spec) {
        Err(imitate_learner::LearnerError::AlreadyFinished { .. }) => return Ok(false),
        Err(e) => return Err(e.into()),
        Ok(_) => {}
    }
    run.renew_namespace()?;
    Ok(true)
}

/// The launcher's children: the run's roles.
struct Roles<'a> {
    exe: SelfExe,
    run: &'a mut RunDir,
    listen: Option<Listen>,
    /// Actors the launcher keeps alive (`imitate scale` changes it).
    target_actors: usize,
    /// A role left after the learner's `STOP`: the run is ending, nothing is replaced.
    finishing: bool,
    /// Length of each role's stderr file when it last started (the file is appended to
    /// by restarts and resumes).
    stderr_from: BTreeMap<String, u64>,
}

impl Host for Roles<'_> {
    type Kind = Kind;

    fn name(&self, kind: Kind) -> String {
        kind.name()
    }

    fn spawn(&mut self, kind: Kind) -> anyhow::Result<tokio::process::Child> {
        let name = kind.name();
        let (args, threads, stdout) = kind.command(&self.run.config, self.listen.as_ref());
        let from = std::fs::metadata(self.run.stderr_path(&name)).map_or(0, |m| m.len());
        self.stderr_from.insert(name.clone(), from);
        spawn_role(&self.exe, self.run, &name, &args, threads, stdout)
    }

    fn judge(&mut self, kind: Kind, status: ExitStatus, phase: Phase) -> Exit {
        let name = kind.name();
        if kind.is_learner() && status.success() {
            return Exit::Stop(Stop::Finished);
        }
        if phase.stopping || phase.relaunching || phase.leaving {
            // Expected: stopping, restarting the learner, or an actor asked to leave.
            return Exit::Expected;
        }
        if status.success() {
            // A role leaves with 0 only after the learner's STOP; the learner may still
            // be writing its files.
            self.finishing = true;
            return Exit::Expected;
        }
        let signalled = status.code() == Some(EXIT_SIGNALLED as i32);
        if signalled && kind.actor().is_none() {
            // A role stopped on SIGINT/SIGTERM before this process saw its own.
            return Exit::Stop(Stop::Interrupted(format!(
                "{name} stopped by a signal: stopping every role ..."
            )));
        }
        if signalled {
            // An actor asked to leave by someone (kill -TERM): it gave its blocks back.
            say!("{name} left the run (stopped by a signal); not replaced");
            self.target_actors = self.target_actors.saturating_sub(1);
            return Exit::Expected;
        }
        if !kind.is_learner() && status.code() == Some(EXIT_LEARNER_GONE as i32) {
            // The learner died: its exit, which follows, restarts every role.
            return Exit::Expected;
        }
        // A learner that reported an error of its own would meet it again: only a crash
        // (killed, or a panic) is restarted, by resuming the run. Actors and labellers
        // are replaced either way.
        let crashed = status.signal().is_some() || status.code() == Some(101);
        match kind.is_learner() {
            true if !crashed || self.finishing => Exit::Fail,
            true => Exit::Relaunch("resuming the run from its last finished round"),
            false if self.finishing => {
                // The learner's STOP came: a replacement would wait for a learner that is
                // about to go. Said, not hidden.
                say!("{name} failed ({status}) as the run was finishing; not replaced");
                Exit::Expected
            }
            false => Exit::Replace,
        }
    }

    fn failure_note(&self, kind: Kind) -> String {
        let name = kind.name();
        let from = self.stderr_from.get(&name).copied().unwrap_or(0);
        let tail = tail(&self.run.stderr_path(&name), from, 6);
        format!(
            "its log: {}\n    {tail}",
            self.run.log_path(&name).display()
        )
    }

    /// `imitate scale`: starts or asks to leave actors until `target_actors` are kept
    /// alive: new ones take the lowest free indices, the highest indices leave first
    /// (SIGTERM: each gives its blocks back and exits).
    fn tick(&mut self, kept: &[Kind]) -> Vec<Action<Kind>> {
        if let Some(n) = read_scale(&self.run.path)
            && n != self.target_actors
        {
            say!("scaling to {n} actor(s) (from {})", self.target_actors);
            self.target_actors = n;
            self.run.config.run.actors = n;
            if let Err(e) = self.run.write_config() {
                eprintln!("warning: {e:#}");
            }
        }
        let have: Vec<u32> = kept.iter().filter_map(Kind::actor).collect();
        scale_actions(have, self.target_actors, self.finishing)
    }

    /// The learner died and every role is gone: the run resumes under a fresh namespace
    /// with the actors it had.
    fn relaunch(&mut self) -> anyhow::Result<Option<Vec<Kind>>> {
        self.finishing = false;
        if !prepare_relaunch(self.run).context("cannot resume after the learner died")? {
            return Ok(None);
        }
        let mut kinds = role_kinds(&self.run.config, true, self.listen.is_some());
        kinds.retain(|k| k.actor().is_none());
        kinds.extend((0..self.target_actors as u32).map(|i| Kind::Role(RoleSpec::Actor(i))));
        say!(
            "resume {} (namespace {})",
            self.run.path.display(),
            self.run.namespace.id()
        );
        Ok(Some(kinds))
    }
}

async fn supervise(
    run: &mut RunDir,
    resume: bool,
    listen: Option<Listen>,
) -> anyhow::Result<ExitCode> {
    let exe = SelfExe::current().context("cannot find the imitate executable")?;
    let sup = Supervisor::new(Rules {
        restarts: run.config.run.restarts,
        grace: GRACE,
        tick: Duration::from_millis(500),
        children: "every role",
    })?;
    // A scale request left by an earlier launcher of this directory is stale.
    let _ = std::fs::remove_file(scale_file(&run.path));
    let kinds = role_kinds(&run.config, resume, listen.is_some());
    let mut roles = Roles {
        exe,
        target_actors: run.config.run.actors,
        run,
        listen,
        finishing: false,
        stderr_from: BTreeMap::new(),
    };
    let mut sup = sup;
    sup.start_all(&mut roles, &kinds)?;
    let report = sup.run(&mut roles).await?;
    if let Some(line) = report.restarts_line() {
        say!("{line}");
    }
    let run = roles.run;
    if let Some(f) = report.failure {
        // An error, not only a line: `imitate.run` raises it with this message.
        anyhow::bail!("run failed: {f}");
    }
    if report.interrupted {
        eprintln!("run stopped; partial results in {}", run.path.display());
        return Ok(ExitCode::from(EXIT_SIGNALLED));
    }
    if !report.finished {
        anyhow::bail!("the learner ended without finishing the run");
    }
    Ok(ExitCode::SUCCESS)
}

/// The actor count `imitate scale` asked for, if it asked.
fn read_scale(run_dir: &Path) -> Option<usize> {
    let text = std::fs::read_to_string(scale_file(run_dir)).ok()?;
    text.trim()
        .parse()
        .ok()
        .filter(|n| (1..=imitate_protocol::MAX_ACTORS).contains(n))
}

/// `imitate scale DIR --actors N`: asks the launcher running DIR to keep N actors (it
/// starts new ones, or asks the highest-numbered to leave, within half a second).
pub fn scale(dir: &Path, actors: usize) -> anyhow::Result<()> {
    let run = RunDir::open(dir)?;
    anyhow::ensure!(
        (1..=imitate_protocol::MAX_ACTORS).contains(&actors),
        "--actors must be between 1 and {}",
        imitate_protocol::MAX_ACTORS
    );
    // The launcher holds the directory's lock while it runs: if it can be taken, no
    // launcher would read the request.
    if run.lock().is_ok() {
        anyhow::bail!(
            "no launcher is running {} (start it with `imitate run` or `imitate resume`)",
            dir.display()
        );
    }
    let path = scale_file(dir);
    imitate_durable::write_atomically(&path, format!("{actors}\n").as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))?;
    say!(
        "asked the launcher of {} for {actors} actor(s); it prints when it scales",
        dir.display()
    );
    Ok(())
}

/// What keeps `target` actors alive, given the actors `have` (live or about to restart):
/// new ones take the lowest free indices, the highest indices leave first. Once
/// `finishing` (an actor left with 0, after the learner's STOP) nothing new starts: the
/// run is ending, and an actor started then would wait for a learner that is writing its
/// last files and then gone, until the grace period killed it.
fn scale_actions(mut have: Vec<u32>, target: usize, finishing: bool) -> Vec<Action<Kind>> {
    have.sort_unstable();
    let mut actions = Vec::new();
    while !finishing && have.len() < target {
        let i = (0..).find(|i| !have.contains(i)).unwrap_or_default();
        have.push(i);
        actions.push(Action::Start(Kind::Role(RoleSpec::Actor(i))));
    }
    while have.len() > target {
        let Some(i) = have.pop() else { break };
        actions.push(Action::Leave(Kind::Role(RoleSpec::Actor(i))));
    }
    actions
}

#[cfg(test)]
mod tests {
    use super::*;

    fn actors(actions: &[Action<Kind>]) -> Vec<(bool, u32)> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Start(k) => k.actor().map(|i| (true, i)),
                Action::Leave(k) => k.actor().map(|i| (false, i)),
                Action::Stop(_) => None,
            })
            .collect()
    }

    /// Scaling starts the lowest free indices and lets the highest leave; once the run is
    /// finishing (its actors leave with 0 after the learner's STOP, the learner still
    /// writing), none is started in their place: a hosted HalfCheetah run started two
    /// new actors there, which waited 10 s for a learner that had gone and were killed.
    #[test]
    fn actors_are_started_to_the_target_but_not_once_the_run_is_finishing() {
        assert_eq!(
            actors(&scale_actions(vec![2, 0], 4, false)),
            [(true, 1), (true, 3)]
        );
        assert_eq!(
            actors(&scale_actions(vec![0, 3, 1], 1, false)),
            [(false, 3), (false, 1)]
        );
        assert_eq!(actors(&scale_actions(vec![], 2, true)), []);
        assert_eq!(actors(&scale_actions(vec![0, 1], 1, true)), [(false, 1)]);
    }
}
