//! The commands that run in this process and print what users read: `eval`/`render`,
//! `clean` and `envs`.

use std::path::Path;
use std::process::ExitCode;

use anyhow::Context;
use imitate_launch::rundir::RunDir;
use imitate_launch::say;
use imitate_policy::Policy;

/// What `imitate eval` evaluates.
pub enum EvalTarget<'a> {
    Checkpoint(&'a Path),
    Expert(&'a str),
}

/// `imitate eval` and `imitate render`: the checkpoint, or else the env's expert.
pub fn eval_of(
    checkpoint: Option<&Path>,
    expert: Option<&str>,
    sample: bool,
    options: imitate_actor::EvalOptions,
    gif: Option<crate::render::GifArgs>,
) -> anyhow::Result<ExitCode> {
    let target = match (checkpoint, expert) {
        (Some(path), _) => EvalTarget::Checkpoint(path),
        (None, Some(env)) => EvalTarget::Expert(env),
        (None, None) => anyhow::bail!("give a checkpoint or --expert ENV"),
    };
    eval(target, sample, options, gif).map(|()| ExitCode::SUCCESS)
}

/// `imitate eval`: runs episodes in this process and prints what users read.
fn eval(
    target: EvalTarget,
    sample: bool,
    mut options: imitate_actor::EvalOptions,
    gif: Option<crate::render::GifArgs>,
) -> anyhow::Result<()> {
    if let Some(g) = &gif {
        g.check()?;
        options.watch = g.episodes.min(options.episodes);
    }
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
    // A bar over the episodes, on a terminal; cleared before the figures print.
    let bar = std::cell::RefCell::new(imitate_viz::Progress::on_terminal());
    let tick = |done: u32, total: u32| {
        bar.borrow_mut()
            .update("evaluating", done.into(), total.into(), "episodes");
    };
    let options = imitate_actor::EvalOptions {
        progress: Some(&tick),
        ..options
    };
    if let EvalTarget::Checkpoint(c) = &target {
        python_env_of(c, gif.is_some())?;
    }
    let (report, what, policy) = evaluate(target, sample, options)?;
    bar.borrow_mut().clear();
    print_report(&report, &what, policy.as_ref());
    if let Some(path) = options.trace {
        say!("  every step written to {}", path.display());
    }
    if let Some(g) = &gif {
        let spec = &report.spec;
        let title = match &policy {
            Some(p) => format!(
                "{}: {} policy, round {}",
                spec.id,
                p.meta.kind.as_str(),
                p.meta.round
            ),
            None => format!("{}: oracle expert", spec.id),
        };
        let frames = crate::render::write_gif(&report, &title, g)?;
        say!(
            "  the first {} episode(s) drawn in {} ({frames} frames)",
            report.frames.len(),
            g.path.display()
        );
    }
    Ok(())
}

/// Evaluates `target`: its report, what it was (for the first line) and the policy.
/// A checkpoint of a Python env: this process is handed to the Python package where it
/// has none, then the env is loaded from the checkpoint's run; a GIF of one is refused (a
/// Python env has no scene to draw).
fn python_env_of(checkpoint: &Path, drawing: bool) -> anyhow::Result<()> {
    let bytes = std::fs::read(checkpoint)
        .with_context(|| format!("cannot read {}", checkpoint.display()))?;
    let Ok(meta) = imitate_policy::checkpoint::read_meta(&bytes) else {
        return Ok(()); // Policy::load says what is wrong with it.
    };
    let env = &meta.env_id;
    if !imitate_envs::is_foreign_id(env) {
        return Ok(());
    }
    anyhow::ensure!(
        !drawing,
        "`{env}` is a Python env: imitate draws its own envs' scenes only (record a Python \
         env with its own render_mode and a Gymnasium RecordVideo wrapper)"
    );
    imitate_launch::python_host::hand_over_for(&format!(
        "evaluating a policy of `{env}` needs Python"
    ))?;
    imitate_launch::rundir::load_env_of_checkpoint(checkpoint, env)
}

fn evaluate(
    target: EvalTarget,
    sample: bool,
    options: imitate_actor::EvalOptions,
) -> anyhow::Result<(imitate_actor::EvalReport, String, Option<Policy>)> {
    Ok(match target {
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
    })
}

/// The evaluation's figures, as `imitate eval` prints them.
fn print_report(report: &imitate_actor::EvalReport, what: &str, policy: Option<&Policy>) {
    let (spec, s) = (&report.spec, &report.summary);
    say!("{what}");
    if let Some(p) = policy {
        say!(
            "  weights version {}, trained after round {}",
            p.meta.weights_version,
            p.meta.round
        );
    }
    say!("  episodes               {}", s.episodes);
    if spec.success.has_success() {
        say!(
            "  success rate           {:.2}  ({})",
            s.success_rate,
            spec.success.describe(spec.success_radius)
        );
    } else {
        say!(
            "  success rate           -  ({})",
            spec.success.describe(spec.success_radius)
        );
    }
    if spec.success.uses_distance() {
        say!(
            "  success rate (loose)   {:.2}  (final distance <= {})",
            s.loose_success_rate,
            spec.loose_success_radius
        );
    }
    say!(
        "  return, all episodes   {:.3} ± {:.3}",
        s.return_mean,
        s.return_std
    );
    if spec.success.has_success() {
        say!("  return, successful     {:.3}", s.success_return_mean);
    }
    if spec.success.uses_distance() {
        say!(
            "  final distance to goal {:.4} ± {:.4}",
            s.final_distance_mean,
            s.final_distance_std
        );
    }
    let blocked = &spec.blocked;
    if blocked.always || s.blocked_rate > 0.0 {
        say!(
            "  {:<23}{:.2}  ({})",
            blocked.label,
            s.blocked_rate,
            blocked.meaning
        );
    }
    if s.failed > 0 {
        say!(
            "  failed episodes        {} (non-finite action or state)",
            s.failed
        );
    }
    say!("  ({:.2} s)", report.seconds);
}

/// `imitate clean`: sweep a run's namespace once none of its processes is alive.
pub fn clean(dir: &Path) -> anyhow::Result<ExitCode> {
    imitate_launch::rundir::sweep_abandoned();
    let run = RunDir::open(dir)?;
    let alive = run.namespace.alive_nodes();
    anyhow::ensure!(
        alive == 0,
        "{alive} process(es) of run {} are still alive; stop them first",
        run.namespace.id()
    );
    let removed = run.namespace.remove_residue();
    say!("removed {removed} file(s) of run {}", run.namespace.id());
    Ok(ExitCode::SUCCESS)
}

pub fn list_envs() {
    for entry in imitate_envs::entries() {
        show_spec(&(entry.spec)());
    }
    say!();
    say!(
        "Any Gymnasium env runs too ([env] gymnasium = \"ID\", or a factory): `imitate envs \
         --gymnasium` lists what the Python package's interpreter can make. A robot arm from \
         a URDF file reaches targets ([env] urdf = \"robot.urdf\"): `imitate envs --urdf \
         FILE` shows its spec."
    );
}

/// `imitate envs --urdf FILE`: the reach env a config's `[env] urdf = FILE` gets, with
/// each actuated joint's range and effort.
pub fn show_urdf(path: &Path, end_effector: Option<String>) -> anyhow::Result<ExitCode> {
    // The id a config naming this file gets (canonical where the file exists).
    let path = std::fs::canonicalize(path).or_else(|_| std::path::absolute(path))?;
    let arm = imitate_envs::urdf::load(&imitate_envs::urdf::UrdfSource { path, end_effector })?;
    show_spec(&arm.spec);
    say!("  end effector {}", arm.end_effector);
    for j in &arm.joints {
        say!(
            "  joint        {} ({:?}) in [{}, {}], effort {}, damping {}",
            j.name,
            j.motion,
            j.range[0],
            j.range[1],
            j.effort,
            j.damping
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// One env's spec, as `imitate envs` prints it.
fn show_spec(s: &imitate_envs::EnvSpec) {
    say!("{}", s.id);
    say!("  observation  {} : {}", s.obs_dim, s.observation);
    say!(
        "  action       {} in [{:?}, {:?}] (clipped, counted)",
        s.act_dim,
        s.action_low,
        s.action_high
    );
    say!(
        "  time         {} s per step ({} physics steps), {} steps per episode",
        s.step_dt,
        s.frame_skip,
        s.max_episode_steps
    );
    say!("  reward       {}", s.reward);
    if s.success.uses_distance() {
        say!(
            "  success      {} (also reported: final distance <= {})",
            s.success.describe(s.success_radius),
            s.loose_success_radius
        );
    } else {
        say!("  success      {}", s.success.describe(s.success_radius));
    }
    say!("  modelled on  {}", s.reference);
    say!("  blocked      {}: {}", s.blocked.label, s.blocked.meaning);
}

/// `imitate envs --gymnasium [FILTER]`: every id of Gymnasium's registry (containing
/// `filter`), made once each with no keyword arguments: its spaces, step limit and
/// success figure as a config's `[env] gymnasium = "ID"` would get them, or why imitate
/// cannot run it (a Discrete or image space, a missing dependency).
pub fn list_gymnasium(filter: Option<&str>) -> anyhow::Result<ExitCode> {
    let ids = imitate_envs::gymnasium_ids()?;
    let chosen: Vec<&String> = ids
        .iter()
        .filter(|id| filter.is_none_or(|f| id.contains(f)))
        .collect();
    anyhow::ensure!(
        !chosen.is_empty(),
        "none of Gymnasium's {} ids contains `{}`",
        ids.len(),
        filter.unwrap_or("")
    );
    let mut usable = 0;
    for name in &chosen {
        let source = imitate_envs::gymnasium_source(name);
        match imitate_envs::load_foreign(&source) {
            Ok(s) => {
                usable += 1;
                say!("{name}");
                say!(
                    "  observation {}, action {} in {}, {} steps per episode",
                    s.obs_dim,
                    s.act_dim,
                    bounds(&s.action_low, &s.action_high),
                    s.max_episode_steps
                );
                say!("  success     {}", s.success.describe(s.success_radius));
            }
            Err(e) => {
                let text = e.to_string();
                let why = text
                    .strip_prefix(&format!("{}: ", source.id))
                    .unwrap_or(&text);
                say!("{name}");
                say!("  not usable  {why}");
            }
        }
    }
    say!(
        "{usable} of {} id(s) usable as [env] gymnasium = \"ID\"",
        chosen.len()
    );
    Ok(ExitCode::SUCCESS)
}

/// Action bounds as `[-1, 1]` when every dimension has the same, else both vectors.
fn bounds(low: &[f32], high: &[f32]) -> String {
    let same = |v: &[f32]| v.iter().all(|x| *x == v[0]);
    if !low.is_empty() && same(low) && same(high) {
        format!("[{}, {}]", low[0], high[0])
    } else {
        format!("[{low:?}, {high:?}]")
    }
}
