//! `imitate run`: prepare the run directory, start every role as a child process,
//! supervise them, shut down on completion, failure, Ctrl-C or SIGTERM, and sweep the
//! run's shared-memory namespace.
//!
//! Shutdown is one path: a reason to stop (the learner finished, a role failed, a
//! signal) sends SIGTERM to every child still running, waits a grace period, then
//! SIGKILLs stragglers; every child is reaped before the namespace is swept.

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{ExitCode, ExitStatus, Stdio};
use std::time::Duration;

use anyhow::Context;
use imitate_config::Config;
use tokio::process::Command;
use tokio::signal::unix::{SignalKind, signal};
use tokio::sync::mpsc;
use tokio::time::{Instant, sleep_until};

use crate::RunArgs;
use crate::roles::EXIT_SIGNALLED;
use crate::rundir::RunDir;

/// How long children get to exit after the learner finished or after SIGTERM.
const GRACE: Duration = Duration::from_secs(10);

/// Loads a config, applies the command-line overrides and creates its run directory.
pub fn prepare(args: &RunArgs) -> anyhow::Result<RunDir> {
    let config_path = &args.config;
    let mut config = Config::load(config_path)?;
    if let Some(a) = args.actors {
        config.run.actors = a;
    }
    if let Some(n) = &args.name {
        config.run.name = n.clone();
    }
    if let Some(s) = args.seed {
        config.run.seed = s;
    }
    if let Some(d) = &args.dataset {
        config.algorithm.dataset = Some(d.clone());
    }
    if let Some(c) = &args.init_from {
        config.train.init_from = Some(c.clone());
    }
    config.check(config_path)?;
    let spec = imitate_envs::spec(&config.env.id)
        .with_context(|| format!("in {}", config_path.display()))?;
    if let Some(d) = &config.algorithm.dataset {
        // Checked before any process starts, and stored absolute so every role finds it.
        let (_, manifest) = imitate_learner::shards::open(d, spec.id, spec.obs_dim, spec.act_dim)?;
        if manifest.shards.iter().all(|s| s.rows == 0) {
            anyhow::bail!(
                "the dataset in {} holds no rows (its run stopped before round 0 finished)",
                d.display()
            );
        }
        let abs = d
            .canonicalize()
            .with_context(|| format!("cannot resolve the dataset folder {}", d.display()))?;
        config.algorithm.dataset = Some(abs);
    }
    if let Some(c) = &config.train.init_from {
        let p = imitate_policy::Policy::load(c, Some(spec.id))
            .with_context(|| format!("cannot start from {}", c.display()))?;
        let differences =
            imitate_learner::role::policy_meta(&config, &spec).architecture_differences(&p.meta);
        if !differences.is_empty() {
            anyhow::bail!(
                "cannot start from {}: it does not fit this run's policy: {}",
                c.display(),
                differences.join("; ")
            );
        }
    }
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

pub fn run(args: &RunArgs) -> anyhow::Result<ExitCode> {
    let run = prepare(args)?;
    let config_path = &args.config;
    println!(
        "run {} -> {} (namespace {}, {} actor(s))",
        config_path.display(),
        run.path.display(),
        run.namespace.id(),
        run.config.run.actors
    );
    let lock = run.lock()?;
    launch(&run, false, lock)
}

/// `imitate resume DIR`: starts every role again on an interrupted run directory, under a
/// fresh namespace; the learner goes on after the last round in log.csv.
pub fn resume(dir: &Path, actors: Option<usize>) -> anyhow::Result<ExitCode> {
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
    let log = run.path.join("log.csv");
    let done = imitate_learner::log::read(&log)
        .with_context(|| format!("cannot read {}", log.display()))?;
    let rounds = run.config.algorithm.dagger_rounds();
    if let Some(last) = done.last()
        && last.round >= rounds
    {
        anyhow::bail!(
            "nothing to resume: {} finished all its rounds (0 to {rounds}); start a new run",
            run.path.display()
        );
    }
    if let Some(n) = actors {
        run.config.run.actors = n;
        run.config.check(&run.path.join("config.toml"))?;
        run.write_config()?;
    }
    run.namespace.remove_residue();
    run.renew_namespace()?;
    println!(
        "resume {} (namespace {}, {} actor(s))",
        run.path.display(),
        run.namespace.id(),
        run.config.run.actors
    );
    launch(&run, true, lock)
}

/// Supervises every role of a prepared run directory (the learner told to `resume` or
/// not), then sweeps its namespace. Holds the directory's lock throughout, so two
/// launchers never drive one run.
fn launch(run: &RunDir, resume: bool, _lock: std::fs::File) -> anyhow::Result<ExitCode> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let outcome = rt.block_on(supervise(run, resume));
    // Every child is reaped by now: nothing of the run can be using the namespace.
    let removed = run.namespace.remove_residue();
    let left = run.namespace.residue();
    if !left.is_empty() {
        eprintln!("warning: shared-memory files of this run remain: {left:?}");
    }
    if removed > 1 {
        // More than iceoryx2's one management segment: some process did not exit cleanly.
        println!("cleaned {removed} shared-memory files left by stopped processes");
    }
    outcome
}

struct ChildInfo {
    name: String,
    /// Length of its stderr file when it started (the file is appended to by resumes).
    stderr_from: u64,
    pid: Option<u32>,
    status: Option<ExitStatus>,
}

fn spawn_role(
    exe: &Path,
    run: &RunDir,
    name: &str,
    args: &[String],
    threads: usize,
    inherit_stdout: bool,
) -> anyhow::Result<tokio::process::Child> {
    let stderr_path = run.stderr_path(name);
    // Appended to, so a resumed run keeps what its first processes said.
    let stderr = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&stderr_path)
        .with_context(|| format!("cannot create {}", stderr_path.display()))?;
    let mut cmd = Command::new(exe);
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
    cmd.spawn()
        .with_context(|| format!("cannot start the {name} process ({})", exe.display()))
}

fn signal_child(pid: Option<u32>, sig: libc::c_int) {
    if let Some(pid) = pid {
        // SAFETY: kill(2) only. The pid is one we spawned whose exit the loop has not yet
        // seen; exits are handled before signals (`biased`), so the only window for reuse
        // is between the reaper task's wait and its message, which a new process would have
        // to fill with the same pid.
        unsafe {
            libc::kill(pid as libc::pid_t, sig);
        }
    }
}

/// The last `lines` lines written to `path` after byte `from`.
fn tail(path: &PathBuf, from: u64, lines: usize) -> String {
    let bytes = std::fs::read(path).unwrap_or_default();
    let text = String::from_utf8_lossy(bytes.get(from as usize..).unwrap_or_default());
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n    ")
}

async fn supervise(run: &RunDir, resume: bool) -> anyhow::Result<ExitCode> {
    let exe = std::env::current_exe().context("cannot find the imitate executable")?;
    let threads = run.config.train.threads;
    let mut learner = vec!["learner".to_owned()];
    if resume {
        learner.push("--resume".into());
    }
    let mut roles: Vec<(String, Vec<String>, usize, bool)> = vec![
        ("learner".into(), learner, threads, true),
        ("expert".into(), vec!["expert".into()], 1, false),
    ];
    for i in 0..run.config.run.actors {
        roles.push((
            format!("actor-{i}"),
            vec!["actor".into(), "--index".into(), i.to_string()],
            1,
            false,
        ));
    }
    // Signal streams first: a Ctrl-C while children start must still reach the stop path.
    let mut sigint = signal(SignalKind::interrupt()).context("cannot handle SIGINT")?;
    let mut sigterm = signal(SignalKind::terminate()).context("cannot handle SIGTERM")?;
    let (tx, mut rx) = mpsc::unbounded_channel::<(usize, std::io::Result<ExitStatus>)>();
    let mut children: Vec<ChildInfo> = Vec::new();
    for (i, (name, args, threads, stdout)) in roles.iter().enumerate() {
        let stderr_from = std::fs::metadata(run.stderr_path(name)).map_or(0, |m| m.len());
        let mut child = match spawn_role(&exe, run, name, args, *threads, *stdout) {
            Ok(c) => c,
            Err(e) => {
                for c in &children {
                    signal_child(c.pid, libc::SIGKILL);
                }
                return Err(e);
            }
        };
        children.push(ChildInfo {
            name: name.clone(),
            stderr_from,
            pid: child.id(),
            status: None,
        });
        let tx = tx.clone();
        tokio::spawn(async move {
            let status = child.wait().await;
            let _ = tx.send((i, status));
        });
    }
    drop(tx);

    let mut deadline: Option<Instant> = None;
    let mut killed = false;
    let mut failure: Option<String> = None;
    let mut interrupted = false;
    // SIGINTs this process received itself (a child exiting on the terminal's SIGINT
    // first does not count as the first Ctrl-C).
    let mut ctrl_c = 0u32;
    let mut learner_done = false;

    let stop_all = |children: &[ChildInfo]| {
        for c in children.iter().filter(|c| c.status.is_none()) {
            signal_child(c.pid, libc::SIGTERM);
        }
    };

    let kill_all = |children: &[ChildInfo]| {
        for c in children.iter().filter(|c| c.status.is_none()) {
            signal_child(c.pid, libc::SIGKILL);
        }
    };

    while children.iter().any(|c| c.status.is_none()) {
        tokio::select! {
            // Exits first, so a child that has just been reaped is marked before any
            // signal branch could address its pid.
            biased;
            msg = rx.recv() => {
                let Some((i, status)) = msg else { break };
                children[i].pid = None;
                let status = match status {
                    Ok(s) => s,
                    Err(e) => {
                        // Cannot happen for a child we spawned; count it as failed.
                        failure.get_or_insert(format!("cannot wait for {}: {e}", children[i].name));
                        stop_all(&children);
                        deadline.get_or_insert(Instant::now() + GRACE);
                        children[i].status = Some(ExitStatus::from_raw(1 << 8));
                        continue;
                    }
                };
                children[i].status = Some(status);
                if i == 0 && status.success() {
                    // The learner sent STOP; the others exit by themselves.
                    learner_done = true;
                    deadline.get_or_insert(Instant::now() + GRACE);
                } else if !interrupted
                    && failure.is_none()
                    && status.code() == Some(EXIT_SIGNALLED as i32)
                {
                    // A role stopped on SIGINT/SIGTERM before this process saw its own
                    // (the terminal signals the whole group): the run is being stopped.
                    interrupted = true;
                    eprintln!("{} stopped by a signal: stopping every role ...", children[i].name);
                    stop_all(&children);
                    deadline.get_or_insert(Instant::now() + GRACE);
                } else if interrupted || status.success() {
                    // Expected: stopping on a signal, or leaving after the learner's STOP
                    // (roles exit 0 only then; the learner may still be writing its files).
                } else if failure.is_none() {
                    let name = &children[i].name;
                    let why = format!("failed ({status})");
                    let stderr = run.stderr_path(name);
                    failure = Some(format!(
                        "{name} {why}; its log: {}\n    {}",
                        run.log_path(name).display(),
                        tail(&stderr, children[i].stderr_from, 6)
                    ));
                    stop_all(&children);
                    deadline.get_or_insert(Instant::now() + GRACE);
                }
            }
            _ = sigint.recv() => {
                ctrl_c += 1;
                if ctrl_c > 1 {
                    eprintln!("interrupted again: killing every role");
                    kill_all(&children);
                    killed = true;
                } else {
                    // The terminal sent SIGINT to the children too; make sure of it.
                    interrupted = true;
                    eprintln!("interrupted: stopping every role (Ctrl-C again to kill) ...");
                    stop_all(&children);
                    deadline.get_or_insert(Instant::now() + GRACE);
                }
            }
            _ = sigterm.recv() => {
                interrupted = true;
                eprintln!("terminated: stopping every role ...");
                stop_all(&children);
                deadline.get_or_insert(Instant::now() + GRACE);
            }
            _ = async { sleep_until(deadline.unwrap_or_else(Instant::now)).await }, if deadline.is_some() && !killed => {
                for c in children.iter().filter(|c| c.status.is_none()) {
                    eprintln!("{} did not exit within {:?}: killing it", c.name, GRACE);
                    signal_child(c.pid, libc::SIGKILL);
                }
                killed = true;
            }
        }
    }

    if let Some(f) = failure {
        eprintln!("run failed: {f}");
        return Ok(ExitCode::FAILURE);
    }
    if interrupted {
        eprintln!("run stopped; partial results in {}", run.path.display());
        return Ok(ExitCode::from(EXIT_SIGNALLED));
    }
    if !learner_done {
        anyhow::bail!("the learner ended without finishing the run");
    }
    Ok(ExitCode::SUCCESS)
}
