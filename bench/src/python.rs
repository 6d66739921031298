//! The `python` group: the Python package against MuJoCo and Gymnasium, and the peers (PyTorch, Gymnasium, SB3) measured by `bench/python/`.

use super::*;

/// What `bench/python/peers.py` measured: `key value` lines, `skip.KEY reason` for a peer
/// that could not run, `version.PKG V` and `python V`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PythonPeers {
    pub values: std::collections::BTreeMap<String, f64>,
    pub skipped: std::collections::BTreeMap<String, String>,
    pub versions: std::collections::BTreeMap<String, String>,
    /// The script that printed them (`bench/python/SCRIPT`).
    pub script: String,
}

impl PythonPeers {
    /// Runs the peers script with `python` (a venv folder or an interpreter).
    pub(crate) fn measure(python: &Path, quick: bool) -> anyhow::Result<Self> {
        Self::run_script(python, "peers.py", quick, &[])
    }

    /// Runs `bench/python/SCRIPT [--quick] ARGS...` with `python` and reads its lines.
    pub(crate) fn run_script(
        python: &Path,
        script: &str,
        quick: bool,
        args: &[String],
    ) -> anyhow::Result<Self> {
        let exe = python_exe(python);
        let script = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("python")
            .join(script);
        anyhow::ensure!(
            script.is_file(),
            "{} is missing (the benchmarks run from a checkout)",
            script.display()
        );
        note!(
            "python peers: running {} {}",
            exe.display(),
            script.display()
        );
        let mut cmd = Command::new(&exe);
        cmd.arg(&script).args(args).stderr(Stdio::inherit());
        if quick {
            cmd.arg("--quick");
        }
        let out = cmd
            .output()
            .with_context(|| format!("cannot run {}", exe.display()))?;
        anyhow::ensure!(
            out.status.success(),
            "{} failed ({})",
            script.display(),
            out.status
        );
        Ok(Self {
            script: script.display().to_string(),
            ..Self::parse(&String::from_utf8_lossy(&out.stdout))
        })
    }

    fn parse(text: &str) -> Self {
        let mut p = Self::default();
        for line in text.lines() {
            let Some((key, value)) = line.trim().split_once(char::is_whitespace) else {
                continue;
            };
            let value = value.trim();
            if let Some(k) = key.strip_prefix("skip.") {
                p.skipped.insert(k.to_owned(), value.to_owned());
            } else if let Some(k) = key.strip_prefix("version.") {
                p.versions.insert(k.to_owned(), value.to_owned());
            } else if key == "python" {
                p.versions.insert("python".into(), value.to_owned());
            } else if let Ok(v) = value.parse::<f64>() {
                p.values.insert(key.to_owned(), v);
            }
        }
        p
    }

    pub(crate) fn get(&self, key: &str) -> Option<f64> {
        self.values.get(key).copied().filter(|v| v.is_finite())
    }

    /// [`get`](Self::get), or an error naming the script that did not print `key`.
    pub(crate) fn value(&self, key: &str) -> anyhow::Result<f64> {
        self.get(key)
            .with_context(|| format!("{} printed no {key}", self.script))
    }

    /// `torch 2.15.0, gymnasium 1.4.0, ...`
    pub fn describe(&self) -> String {
        self.versions
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// The interpreter of `python`: a venv folder's `bin/python`, or `python` itself.
pub(crate) fn python_exe(python: &Path) -> PathBuf {
    if python.is_dir() {
        python.join("bin").join("python")
    } else {
        python.to_owned()
    }
}

/// The Python package (`python/`) against MuJoCo through Gymnasium's API, measured by
/// `bench/python/package.py` in the `--python` venv after installing this checkout's
/// package into it (`pip install --no-deps ./python`): one env in one Python loop beside
/// MuJoCo's Reacher-v5 and a no-op env, 64 envs against SyncVectorEnv, and (full runs,
/// where torch is installed) Stable-Baselines3's PPO on `imitate/reacher` unmodified.
pub(crate) fn python_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let Some(python) = settings.python.as_ref() else {
        note!(
            "python: skipped: it measures the Python package in a venv (--python VENV, \
             made by bench/python/setup.sh)"
        );
        return Ok(());
    };
    install_package(python)?;
    let sb3_steps = if settings.quick { 0 } else { 20_480 };
    let args: Vec<String> = if sb3_steps > 0 {
        vec!["--sb3".into(), sb3_steps.to_string()]
    } else {
        Vec::new()
    };
    let p = PythonPeers::run_script(python, "package.py", settings.quick, &args)?;
    note!("python: {}", p.describe());
    for (k, why) in &p.skipped {
        note!("python: {k} skipped: {why}");
    }
    loop_figures(&p, figs)?;
    vec_figures(&p, figs)?;
    hosted_figures(&p, figs);
    if let Some(rate) = p.get("sb3.ppo.imitate_reacher.steps_per_s") {
        let (before, after) = (
            p.value("sb3.ppo.imitate_reacher.return_before")?,
            p.value("sb3.ppo.imitate_reacher.return_after")?,
        );
        figs.push(Figure::new(
            "python",
            format!(
                "Stable-Baselines3 PPO (defaults) on imitate/reacher, unmodified: env steps/s \
                 over {sb3_steps} steps (return of 20 episodes {before:.2} before, {after:.2} after)"
            ),
            "steps/s",
            rate,
        ));
    }
    Ok(())
}

/// Installs the Python package (a release build of its native module) into `python`.
fn install_package(python: &Path) -> anyhow::Result<()> {
    let exe = python_exe(python);
    let package = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("bench/ is in the workspace")
        .join("python");
    note!(
        "python: installing {} into {} (a release build of the native module)",
        package.display(),
        python.display()
    );
    let status = Command::new(&exe)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
        ])
        .args(["--no-deps", "--force-reinstall"])
        .arg(&package)
        .stdout(Stdio::null())
        .status()
        .with_context(|| format!("cannot run {}", exe.display()))?;
    anyhow::ensure!(
        status.success(),
        "pip install {} failed ({status})",
        package.display()
    );
    Ok(())
}

/// One Python loop of `env.step` calls: ours, MuJoCo's Reacher-v5 and a no-op env, and
/// where a step's time goes.
fn loop_figures(p: &PythonPeers, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let value = |k: &str| p.value(k);
    let ours = value("loop.imitate_reacher.steps_per_s")?;
    let noop = value("loop.noop.steps_per_s")?;
    let loop_label = "gym.make(...) env.step calls/s in one Python loop (random actions, \
                      Gymnasium's default wrappers)";
    let fig = Figure::new(
        "python",
        format!("imitate/reacher: {loop_label}"),
        "steps/s",
        ours,
    );
    let mujoco = p.get("loop.mujoco_reacher.steps_per_s");
    figs.push(match mujoco {
        Some(m) => fig
            .against(
                m,
                "MuJoCo Reacher-v5, the same loop, measured now",
                ours / m,
            )
            .goal(">= MuJoCo's Reacher-v5", ours >= m),
        None => fig,
    });
    figs.push(Figure::new(
        "python",
        format!("a no-op env (Reacher-v5's spaces): {loop_label}"),
        "steps/s",
        noop,
    ));
    // Where a step's time goes: the loop and Gymnasium's wrappers (the no-op's time), the
    // env's own Python code, and the simulator's native step alone (called from Python in a
    // tight loop, so the call's own cost is in it).
    let noop_us = 1e6 / noop;
    let mut breakdown = |name: &str, rate: f64, sim_key: &str| -> anyhow::Result<()> {
        let (total, sim) = (1e6 / rate, value(sim_key)?);
        let python = (total - noop_us - sim).max(0.0);
        figs.push(Figure::new(
            "python",
            format!(
                "{name}: us per step in that loop: {noop_us:.2} loop and wrappers ({:.0}%), \
                 {python:.2} the env's Python code ({:.0}%), {sim:.2} the simulator's native step called alone ({:.0}%)",
                100.0 * noop_us / total,
                100.0 * python / total,
                100.0 * sim / total,
            ),
            "us",
            total,
        ));
        Ok(())
    };
    breakdown("imitate/reacher", ours, "sim.imitate_reacher.us_per_step")?;
    if let Some(m) = mujoco {
        breakdown("MuJoCo Reacher-v5", m, "sim.mujoco_reacher.us_per_step")?;
    }
    Ok(())
}

/// `imitate.make_vec` against Gymnasium's SyncVectorEnv over MuJoCo, one and two threads.
fn vec_figures(p: &PythonPeers, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let vec = p.value("vec64.imitate_reacher.steps_per_s")?;
    let fig = Figure::new(
        "python",
        "imitate.make_vec(\"reacher\", 64): env steps/s, one step call for 64 envs",
        "steps/s",
        vec,
    );
    figs.push(match p.get("vec64.mujoco_reacher.steps_per_s") {
        Some(m) => fig
            .against(
                m,
                "gymnasium.vector.SyncVectorEnv over 64 MuJoCo Reacher-v5, measured now",
                vec / m,
            )
            .goal(">= 10x SyncVectorEnv", vec >= 10.0 * m),
        None => fig,
    });
    if let Some(two) = p.get("vec64.imitate_reacher_2threads.steps_per_s") {
        let fig = Figure::new(
            "python",
            "imitate.make_vec(\"reacher\", 64, threads=2): env steps/s (two threads; \
             SyncVectorEnv has one)",
            "steps/s",
            two,
        );
        figs.push(match p.get("vec64.mujoco_reacher.steps_per_s") {
            Some(m) => fig.against(
                m,
                "gymnasium.vector.SyncVectorEnv over 64 MuJoCo Reacher-v5, measured now",
                two / m,
            ),
            None => fig,
        });
    }
    Ok(())
}

/// Gymnasium's HalfCheetah-v5 in a real run's actors (PPO: no labeller shares the cores)
/// against the same env in a plain Python loop, and 2 actors against 1.
fn hosted_figures(p: &PythonPeers, figs: &mut Vec<Figure>) {
    let (Some(one), Some(two), Some(plain)) = (
        p.get("hosted.halfcheetah.actors1.steps_per_s"),
        p.get("hosted.halfcheetah.actors2.steps_per_s"),
        p.get("hosted.halfcheetah.loop.steps_per_s"),
    ) else {
        return;
    };
    let range = |key: &str| match (
        p.get(&format!("hosted.halfcheetah.{key}.lo")),
        p.get(&format!("hosted.halfcheetah.{key}.hi")),
    ) {
        (Some(lo), Some(hi)) => format!("; {lo:.0}-{hi:.0} over the three"),
        _ => String::new(),
    };
    let run = "a PPO run on [env] gymnasium = \"HalfCheetah-v5\" (imitate.run, one env per \
               actor, 48 episodes a round, rows / collect seconds, median round; the loop \
               and the runs interleaved three times, medians)";
    figs.push(
        Figure::new(
            "python",
            format!("{run}, 1 actor: env steps/s{}", range("actors1")),
            "steps/s",
            one,
        )
        .against(
            plain,
            format!(
                "gym.make(\"HalfCheetah-v5\") in a plain Python loop (random actions), \
                 measured now{}",
                range("loop")
            ),
            one / plain,
        )
        .goal(">= 0.8x the plain loop", one >= 0.8 * plain),
    );
    figs.push(
        Figure::new(
            "python",
            format!("{run}, 2 actors: env steps/s{}", range("actors2")),
            "steps/s",
            two,
        )
        .against(one, "the same run with 1 actor, measured now", two / one)
        .goal(">= 1.7x one actor", two >= 1.7 * one),
    );
}
