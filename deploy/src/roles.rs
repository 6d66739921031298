//! The role subcommands: each connects to its run, runs one library loop, and reports.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use imitate_envs::EnvSpec;
use imitate_learner::{LearnerError, Progress, RunSummary};
use imitate_policy::Policy;
use imitate_protocol::{Role, Shutdown, StopCause, Wire, ipc};
use tracing::{error, info};

use crate::rundir::{RunDir, schema};

/// Exit code of a role stopped by SIGINT/SIGTERM (128 + SIGINT, as shells report it).
pub const EXIT_SIGNALLED: u8 = 130;

/// Sends the tracing of this process to `logs/<name>.log` of the run (appended to).
pub fn init_logging(run: &RunDir, name: &str) -> anyhow::Result<()> {
    let path = run.log_path(name);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("cannot open log file {}", path.display()))?;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::sync::Mutex::new(file))
        .with_ansi(false)
        .init();
    Ok(())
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

/// Prints the learner's progress: status lines as they are, one line per round.
pub fn print_progress(spec: &EnvSpec) -> impl FnMut(Progress) + Send + '_ {
    move |p| match p {
        Progress::Status(s) => println!("{s}"),
        // A PPO update, or PPO's round 0 (the initial policy evaluated, nothing trained).
        Progress::Round(r)
            if r.ppo.value_loss.is_finite() || (r.samples == 0 && r.train_loss.is_nan()) =>
        {
            println!(
                "round {:>2}  steps {:>8}  return {:>7.2} ± {:.2} (rollout {:.2})  success {:.2} (<{}: {:.2})  dist {:.4}  kl {:.4}  clip {:.2}  ev {:.2}  [{:.1} s: rollout {:.3}, update {:.3}, eval {:.3}]",
                r.round,
                r.env_steps,
                r.eval.return_mean,
                r.eval.return_std,
                r.rollout_return,
                r.eval.success_rate,
                spec.loose_success_radius,
                r.eval.loose_success_rate,
                r.eval.final_distance_mean,
                r.ppo.approx_kl,
                r.ppo.clip_fraction,
                r.ppo.explained_variance,
                r.wall_seconds,
                r.collect_seconds,
                r.train_seconds,
                r.eval_seconds
            )
        }
        Progress::Round(r) => println!(
            "round {:>2}  beta {:.2}  samples {:>6}  loss {:>8.4}  success {:.2} (<{}: {:.2})  return {:>7.2} ± {:.2}  dist {:.4}  [{:.1} s: collect {:.2}, train {:.2}, eval {:.2}]",
            r.round,
            r.beta,
            r.samples,
            r.train_loss,
            r.eval.success_rate,
            spec.loose_success_radius,
            r.eval.loose_success_rate,
            r.eval.return_mean,
            r.eval.return_std,
            r.eval.final_distance_mean,
            r.wall_seconds,
            r.collect_seconds,
            r.train_seconds,
            r.eval_seconds
        ),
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
    println!();
    println!(
        "run finished in {:.1} s: {}",
        s.wall_seconds,
        run.path.display()
    );
    println!(
        "  evaluation ({} episodes): success {:.2} at {} m, {:.2} at {} m",
        e.episodes,
        e.success_rate,
        spec.success_radius,
        e.loose_success_rate,
        spec.loose_success_radius
    );
    println!(
        "  return {:.2} ± {:.2} (successful episodes {:.2}), final distance {:.4} ± {:.4}",
        e.return_mean,
        e.return_std,
        e.success_return_mean,
        e.final_distance_mean,
        e.final_distance_std
    );
    println!(
        "  rows: produced {}, labelled {}, stored {}, dropped {} (expert {}, stale {})",
        rows.produced,
        rows.labelled,
        rows.stored,
        rows.dropped(),
        rows.dropped_by_expert,
        rows.dropped_stale
    );
    if rows.loaded > 0 {
        println!("  rows loaded from the dataset: {}", rows.loaded);
    }
    println!(
        "  files: config.toml, log.csv, curve.svg, policy.safetensors, checkpoints/, dataset/, logs/"
    );
    info!(?rows, wall = s.wall_seconds, "learner finished");
    Ok(ExitCode::SUCCESS)
}

pub fn learner(dir: &Path, resume: bool) -> anyhow::Result<ExitCode> {
    let run = RunDir::open(dir)?;
    init_logging(&run, "learner")?;
    let spec = imitate_envs::spec(&run.config.env.id)?;
    let wire = connect(&run, Role::Learner)?;
    let mut progress = print_progress(&spec);
    let result =
        imitate_learner::role::run(&wire, &run.config, &spec, &run.path, resume, &mut progress);
    report_learner(&run, &spec, result)
}

pub fn expert(dir: &Path) -> anyhow::Result<ExitCode> {
    let run = RunDir::open(dir)?;
    anyhow::ensure!(
        run.config.algorithm.kind != imitate_config::AlgorithmKind::Ppo,
        "{} is a PPO run: its actors' rows go to the learner and no expert labels them",
        dir.display()
    );
    init_logging(&run, "expert")?;
    let spec = imitate_envs::spec(&run.config.env.id)?;
    let oracle = imitate_expert::expert_for(&run.config)?;
    let wire = connect(&run, Role::Labeller)?;
    let batch = run.config.actor.batch_rows;
    let result =
        imitate_expert::labeller::run(&wire, oracle.as_ref(), spec.obs_dim, spec.act_dim, batch);
    finish("expert", result.map(|s| s.stopped))
}

pub fn actor(dir: &Path, index: u32) -> anyhow::Result<ExitCode> {
    let run = RunDir::open(dir)?;
    let name = format!("actor-{index}");
    init_logging(&run, &name)?;
    anyhow::ensure!(
        (index as usize) < run.config.run.actors,
        "actor index {index} is out of range: the run has {} actor(s)",
        run.config.run.actors
    );
    let oracle = actor_expert(&run.config)?;
    let wire = connect(&run, Role::Actor(index))?;
    let result = imitate_actor::role::run(&wire, &run.config, index, oracle.as_deref());
    finish(&name, result.map(|s| s.stopped))
}

/// The expert an actor executes where beta says so: none for PPO (its actors only act
/// with the policy, so an env without an oracle can still be trained).
pub fn actor_expert(
    config: &imitate_config::Config,
) -> Result<Option<Box<dyn imitate_expert::Oracle>>, imitate_expert::ExpertError> {
    if config.algorithm.kind == imitate_config::AlgorithmKind::Ppo {
        return Ok(None);
    }
    imitate_expert::expert_for(config).map(Some)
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
            anyhow::bail!("{role}: {peer} left the run (its process is gone); stopping")
        }
        Err(e) => {
            error!("{e}");
            Err(e.into())
        }
    }
}

/// What `imitate eval` evaluates.
pub enum EvalTarget<'a> {
    Checkpoint(&'a Path),
    Expert(&'a str),
}

/// `imitate eval`: runs episodes in this process and prints what users read.
pub fn eval(
    target: EvalTarget,
    sample: bool,
    options: imitate_actor::EvalOptions,
) -> anyhow::Result<()> {
    if let (Some(t), EvalTarget::Checkpoint(c)) = (options.trace, &target)
        && (t == *c
            || t.canonicalize()
                .ok()
                .is_some_and(|t| Some(t) == c.canonicalize().ok()))
    {
        anyhow::bail!(
            "--trace {} is the checkpoint itself; give another file",
            t.display()
        );
    }
    let (report, what, policy) = match target {
        EvalTarget::Checkpoint(path) => {
            let mut p = Policy::load(path, None)
                .with_context(|| format!("cannot load {}", path.display()))?;
            anyhow::ensure!(
                !(sample && p.meta.kind == imitate_config::PolicyKind::Diffusion),
                "--sample changes nothing for a diffusion policy: it always samples, its noise \
                 drawn from each episode's seeded RNG (so its evaluation is reproducible)"
            );
            let env = p.meta.env_id.clone();
            let subject = imitate_actor::Subject::Policy {
                policy: &mut p,
                sample,
            };
            let report = imitate_actor::evaluate(&env, subject, options)?;
            let what = format!("{}: {}", path.display(), p.meta.describe());
            (report, what, Some(p))
        }
        EvalTarget::Expert(env) => {
            let oracle = imitate_expert::oracle_for(env)?;
            let subject = imitate_actor::Subject::Expert(oracle.as_ref());
            let report = imitate_actor::evaluate(env, subject, options)?;
            (report, format!("oracle expert of {env}"), None)
        }
    };
    let (spec, s) = (&report.spec, &report.summary);
    println!("{what}");
    if let Some(p) = &policy {
        println!(
            "  weights version {}, trained after round {}",
            p.meta.weights_version, p.meta.round
        );
    }
    println!("  episodes               {}", s.episodes);
    println!(
        "  success rate           {:.2}  ({})",
        s.success_rate,
        spec.success.describe(spec.success_radius)
    );
    println!(
        "  success rate (loose)   {:.2}  (final distance <= {})",
        s.loose_success_rate, spec.loose_success_radius
    );
    println!(
        "  return, all episodes   {:.3} ± {:.3}",
        s.return_mean, s.return_std
    );
    println!("  return, successful     {:.3}", s.success_return_mean);
    println!(
        "  final distance to goal {:.4} ± {:.4}",
        s.final_distance_mean, s.final_distance_std
    );
    let blocked = &spec.blocked;
    if blocked.always || s.blocked_rate > 0.0 {
        println!(
            "  {:<23}{:.2}  ({})",
            blocked.label, s.blocked_rate, blocked.meaning
        );
    }
    if s.failed > 0 {
        println!(
            "  failed episodes        {} (non-finite action or state)",
            s.failed
        );
    }
    println!("  ({:.2} s)", report.seconds);
    if let Some(path) = options.trace {
        println!("  every step written to {}", path.display());
    }
    Ok(())
}

/// `imitate clean`: sweep a run's namespace once none of its processes is alive.
pub fn clean(dir: &Path) -> anyhow::Result<ExitCode> {
    let run = RunDir::open(dir)?;
    let alive = run.namespace.alive_nodes();
    anyhow::ensure!(
        alive == 0,
        "{alive} process(es) of run {} are still alive; stop them first",
        run.namespace.id()
    );
    let removed = run.namespace.remove_residue();
    println!("removed {removed} file(s) of run {}", run.namespace.id());
    Ok(ExitCode::SUCCESS)
}

pub fn list_envs() {
    for entry in imitate_envs::REGISTRY {
        let s = (entry.spec)();
        println!("{}", s.id);
        println!("  observation  {} : {}", s.obs_dim, s.observation);
        println!(
            "  action       {} in [{:?}, {:?}] (clipped, counted)",
            s.act_dim, s.action_low, s.action_high
        );
        println!(
            "  time         {} s per step ({} physics steps), {} steps per episode",
            s.step_dt, s.frame_skip, s.max_episode_steps
        );
        println!("  reward       {}", s.reward);
        println!(
            "  success      {} (also reported: final distance <= {})",
            s.success.describe(s.success_radius),
            s.loose_success_radius
        );
        println!("  modelled on  {}", s.reference);
        println!("  blocked      {}: {}", s.blocked.label, s.blocked.meaning);
    }
}

/// `imitate compare`: one log.csv column of several runs against their env steps.
pub fn compare(runs: &[String], metric: &str, out: &Path, title: &str) -> anyhow::Result<ExitCode> {
    let mut series = Vec::new();
    for arg in runs {
        let (name, dir) = match arg.split_once('=') {
            Some((n, d)) => (n.to_owned(), PathBuf::from(d)),
            None => {
                let d = PathBuf::from(arg);
                let n = d
                    .file_name()
                    .map_or(arg.clone(), |f| f.to_string_lossy().into_owned());
                (n, d)
            }
        };
        let log = dir.join("log.csv");
        let text = std::fs::read_to_string(&log)
            .with_context(|| format!("cannot read {}", log.display()))?;
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
        let column = |c: &str| header.iter().position(|h| *h == c);
        let Some(y) = column(metric) else {
            anyhow::bail!(
                "{} has no column `{metric}`; it has: {}",
                log.display(),
                header.join(", ")
            );
        };
        let x = column("env_steps").or_else(|| column("round"));
        let mut points = Vec::new();
        for line in lines {
            let v: Vec<&str> = line.split(',').collect();
            let get = |i: usize| v.get(i).and_then(|s| s.parse::<f64>().ok());
            if let (Some(px), Some(py)) = (x.and_then(get), get(y)) {
                points.push((px, py));
            }
        }
        series.push((name, points));
    }
    let svg = imitate_learner::curve::compare(title, metric, &series);
    std::fs::write(out, svg.as_bytes())
        .with_context(|| format!("cannot write {}", out.display()))?;
    println!("wrote {} ({} runs)", out.display(), series.len());
    Ok(ExitCode::SUCCESS)
}
