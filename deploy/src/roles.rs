//! The role subcommands: each connects to its run, runs one library loop, and reports.

use std::path::Path;
use std::process::ExitCode;

use anyhow::Context;
use imitate_learner::role::Progress;
use imitate_policy::{ActMode, Policy};
use imitate_protocol::messages::row_flags;
use imitate_protocol::{Role, Wire};
use tracing::{error, info};

use crate::rundir::{RunDir, schema};

/// Exit code of a role stopped by SIGINT/SIGTERM (128 + SIGINT, as shells report it).
pub const EXIT_SIGNALLED: u8 = 130;

fn init_logging(run: &RunDir, role: &str) -> anyhow::Result<()> {
    let path = run.log_path(role);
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

/// Connects a role; logs and returns the error if it cannot.
fn connect(run: &RunDir, role: Role) -> anyhow::Result<Wire> {
    let schema = schema(&run.config)?;
    let wire = Wire::connect(&run.namespace, schema, role).inspect_err(|e| error!("{e}"))?;
    info!(role = %role.name(), namespace = run.namespace.id(), "connected");
    Ok(wire)
}

pub fn learner(dir: &Path, resume: bool) -> anyhow::Result<ExitCode> {
    let run = RunDir::open(dir)?;
    init_logging(&run, "learner")?;
    let spec = imitate_envs::spec(&run.config.env.id)?;
    let wire = connect(&run, Role::Learner)?;
    let mut progress = |p: Progress| match p {
        Progress::Status(s) => println!("{s}"),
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
    };
    match imitate_learner::role::run(&wire, &run.config, &spec, &run.path, resume, &mut progress) {
        Ok(s) => {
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
        Err(imitate_learner::LearnerError::Stopped { round, stage }) => {
            info!(round, stage, "learner stopped by signal");
            eprintln!("learner: stopped by signal in round {round} ({stage})");
            Ok(ExitCode::from(EXIT_SIGNALLED))
        }
        Err(e) => {
            error!("{e}");
            Err(e.into())
        }
    }
}

pub fn expert(dir: &Path) -> anyhow::Result<ExitCode> {
    let run = RunDir::open(dir)?;
    init_logging(&run, "expert")?;
    let spec = imitate_envs::spec(&run.config.env.id)?;
    let wire = connect(&run, Role::Labeller)?;
    let batch = run.config.actor.batch_rows;
    let result = imitate_expert::labeller::run(&wire, spec.id, spec.obs_dim, spec.act_dim, batch);
    finish("expert", result, |s| s.stopped_by_signal)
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
    let wire = connect(&run, Role::Actor(index))?;
    let result = imitate_actor::role::run(&wire, &run.config, index);
    finish(&name, result, |s| s.stopped_by_signal)
}

/// Logs how a role's loop ended and turns it into the process's exit code (130 when a
/// signal stopped it); an error is logged to the role's file and reported by `main`.
fn finish<S: std::fmt::Debug, E: std::error::Error + Send + Sync + 'static>(
    role: &str,
    result: Result<S, E>,
    stopped_by_signal: impl Fn(&S) -> bool,
) -> anyhow::Result<ExitCode> {
    match result {
        Ok(s) => {
            info!(?s, "{role} finished");
            Ok(if stopped_by_signal(&s) {
                ExitCode::from(EXIT_SIGNALLED)
            } else {
                ExitCode::SUCCESS
            })
        }
        Err(e) => {
            error!("{e}");
            Err(e.into())
        }
    }
}

/// What `imitate eval` runs and writes besides the checkpoint or expert.
pub struct EvalOptions<'a> {
    pub episodes: u32,
    pub seed: u64,
    pub envs: usize,
    pub sample: bool,
    /// A CSV of every step, for plotting trajectories.
    pub trace: Option<&'a Path>,
}

/// `imitate eval`: runs episodes in this process with the deterministic policy.
pub fn eval(
    checkpoint: Option<&Path>,
    expert: Option<&str>,
    options: EvalOptions,
) -> anyhow::Result<()> {
    let EvalOptions {
        episodes,
        seed,
        envs,
        sample,
        trace,
    } = options;
    let (mut policy, oracle, env_id, what) = match (checkpoint, expert) {
        (Some(path), _) => {
            let p = Policy::load(path, None)
                .with_context(|| format!("cannot load {}", path.display()))?;
            let env = p.meta.env_id.clone();
            let what = format!("{}: {}", path.display(), p.meta.describe());
            (Some(p), None, env, what)
        }
        (None, Some(env)) => {
            let oracle = imitate_expert::oracle_for(env)?;
            (
                None,
                Some(oracle),
                env.to_owned(),
                format!("oracle expert of {env}"),
            )
        }
        (None, None) => anyhow::bail!("give a checkpoint or --expert ENV"),
    };
    let mut rollout = imitate_actor::Rollout::new(&env_id, envs.clamp(1, 1024))?;
    let spec = rollout.spec().clone();
    let ids: Vec<u32> = (0..episodes).collect();
    let mut results = Vec::new();
    let mut failed = 0;
    if let (Some(t), Some(c)) = (trace, checkpoint)
        && (t == c
            || t.canonicalize()
                .ok()
                .is_some_and(|t| Some(t) == c.canonicalize().ok()))
    {
        anyhow::bail!(
            "--trace {} is the checkpoint itself; give another file",
            t.display()
        );
    }
    let mut trace = match trace {
        Some(path) => Some((
            Trace::create(path, spec.obs_dim, spec.act_dim)
                .with_context(|| format!("cannot write the trace {}", path.display()))?,
            path,
        )),
        None => None,
    };
    let layout = rollout.layout();
    let mut trace_error = None;
    let start = std::time::Instant::now();
    rollout.run(
        &ids,
        imitate_actor::RolloutSettings {
            seed: imitate_protocol::seeds::eval_seed(seed),
            beta: if oracle.is_some() { 1.0 } else { 0.0 },
            mode: if sample {
                ActMode::Sample
            } else {
                ActMode::Deterministic
            },
            record_rows: trace.is_some(),
            round: 0,
        },
        policy.as_mut(),
        oracle.as_deref(),
        |rows| {
            if let Some((t, _)) = &mut trace {
                if let Err(e) = t.write(&layout, rows) {
                    trace_error = Some(e);
                    return false;
                }
                rows.clear();
            }
            true
        },
        |rec| match rec.error {
            None => results.push((
                rec.end.episode_return,
                rec.end.final_distance,
                rec.end.blocked,
            )),
            Some(_) => failed += 1,
        },
    )?;
    if let (Some(e), Some((_, path))) = (trace_error, &trace) {
        return Err(
            anyhow::Error::new(e).context(format!("cannot write the trace {}", path.display()))
        );
    }
    let s = imitate_envs::EvalSummary::new(&spec, &results, failed);
    println!("{what}");
    if let Some(p) = &policy {
        println!(
            "  weights version {}, trained after round {}",
            p.meta.weights_version, p.meta.round
        );
    }
    println!("  episodes               {}", s.episodes);
    println!(
        "  success rate           {:.2}  (final distance < {})",
        s.success_rate, spec.success_radius
    );
    println!(
        "  success rate (loose)   {:.2}  (final distance < {})",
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
    if spec.id.starts_with("pointmaze-fork") {
        println!(
            "  ended between routes   {:.2}  (above the block, in neither route)",
            s.blocked_rate
        );
    } else if s.blocked_rate > 0.0 {
        println!("  ended blocked against a wall  {:.2}", s.blocked_rate);
    }
    if s.failed > 0 {
        println!(
            "  failed episodes        {} (non-finite action or state)",
            s.failed
        );
    }
    println!("  ({:.2} s)", start.elapsed().as_secs_f64());
    if let Some((t, path)) = trace {
        t.finish()
            .with_context(|| format!("cannot write the trace {}", path.display()))?;
        println!("  every step written to {}", path.display());
    }
    Ok(())
}

/// The CSV behind `imitate eval --trace`: one line per step, with the observation the
/// action was taken in, the action as the policy (or expert) gave it, the reward and
/// whether the episode ended there. Envs step together, so episodes interleave: sort by
/// (episode, step) to read one.
struct Trace {
    out: std::io::BufWriter<std::fs::File>,
}

impl Trace {
    fn create(path: &Path, obs_dim: usize, act_dim: usize) -> std::io::Result<Self> {
        use std::io::Write;
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        let obs = (0..obs_dim).map(|i| format!(",obs{i}"));
        let act = (0..act_dim).map(|i| format!(",act{i}"));
        let header: String = obs.chain(act).collect();
        writeln!(out, "episode,step{header},reward,terminated,truncated")?;
        Ok(Self { out })
    }

    fn write(
        &mut self,
        layout: &imitate_protocol::messages::TransitionLayout,
        rows: &[f32],
    ) -> std::io::Result<()> {
        use std::io::Write;
        for row in rows.chunks_exact(layout.stride()) {
            write!(self.out, "{},{}", layout.episode(row), layout.step(row))?;
            for v in layout.obs(row).iter().chain(layout.action(row)) {
                write!(self.out, ",{v}")?;
            }
            let flags = layout.flags(row);
            writeln!(
                self.out,
                ",{},{},{}",
                layout.reward(row),
                (flags & row_flags::TERMINATED != 0) as u8,
                (flags & row_flags::TRUNCATED != 0) as u8
            )?;
        }
        Ok(())
    }

    fn finish(mut self) -> std::io::Result<()> {
        use std::io::Write;
        self.out.flush()
    }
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
            "  success      final distance < {} (also reported: < {})",
            s.success_radius, s.loose_success_radius
        );
    }
}
