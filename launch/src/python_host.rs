//! A config that needs Python (a Gymnasium env, a Python expert) started from the plain
//! binary: the binary hands the whole command to the Python package's command
//! (`PYTHON -m imitate ARGS`, the same arguments), whose processes load the native module
//! and so make Python envs and experts. The interpreter is `--python`, `IMITATE_PYTHON` or
//! `python3` on `PATH`; one without the package is named with what to install.

use std::os::unix::process::CommandExt as _;
use std::path::PathBuf;
use std::process::{Command, Stdio};

use imitate_config::{Config, ExpertKind};

static INTERPRETER: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();

/// The interpreter to hand over to (`--python`), before `IMITATE_PYTHON` and `python3`.
pub fn use_interpreter(python: &std::path::Path) {
    let _ = INTERPRETER.set(python.to_path_buf());
}

/// Whether this process makes Python envs and experts (the package's native module is
/// loaded in it).
pub fn in_python() -> bool {
    imitate_envs::has_foreign_maker() && imitate_expert::has_python_experts()
}

/// What of `config` needs Python, if anything: its env or its expert.
pub fn needs_python(config: &Config) -> Option<String> {
    if config.env.is_python() {
        return Some(format!("its env `{}`", config.env.id));
    }
    match config.expert.kind {
        ExpertKind::Python => Some("its expert (expert.kind = \"python\")".into()),
        ExpertKind::Sb3 => Some("its expert (expert.kind = \"sb3\")".into()),
        _ => None,
    }
}

/// Nothing if `config` needs no Python or this process has it; otherwise replaces this
/// process with `PYTHON -m imitate` and this process's arguments, returning only with
/// the reason it cannot (no interpreter, or one without the package).
pub fn hand_over(config: &Config) -> anyhow::Result<()> {
    match needs_python(config) {
        Some(what) => hand_over_for(&format!("this run needs Python for {what}")),
        None => Ok(()),
    }
}

/// Nothing if this process has Python; otherwise replaces it with `PYTHON -m imitate`
/// and its arguments, or says why it cannot: `why` begins that sentence ("this run needs
/// Python for its env `gymnasium:Hopper-v5`").
pub fn hand_over_for(why: &str) -> anyhow::Result<()> {
    if in_python() {
        return Ok(());
    }
    let (python, named) = match (INTERPRETER.get(), std::env::var_os("IMITATE_PYTHON")) {
        (Some(p), _) => (p.clone(), "--python"),
        (None, Some(p)) => (PathBuf::from(p), "IMITATE_PYTHON"),
        (None, None) => (PathBuf::from("python3"), "python3 on PATH"),
    };
    let install = "install the Python package into an interpreter (pip install ./python) and \
                   give it as --python (or IMITATE_PYTHON), or run the Python command (python -m imitate and \
                   the same arguments)";
    let probe = Command::new(&python)
        .args(["-c", "import imitate"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output();
    match probe {
        Err(e) => anyhow::bail!(
            "{why}, and {} ({named}) cannot be run ({e}): {install}",
            python.display()
        ),
        Ok(out) if !out.status.success() => {
            let text = String::from_utf8_lossy(&out.stderr);
            let reason = text
                .lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("");
            anyhow::bail!(
                "{why}, and {} ({named}) has no imitate package \
                 ({reason}): {install}",
                python.display()
            )
        }
        Ok(_) => {}
    }
    crate::say!(
        "{why}: handing this command to {} -m imitate",
        python.display()
    );
    let error = Command::new(&python)
        .args(["-m", "imitate"])
        .args(std::env::args_os().skip(1))
        .exec();
    anyhow::bail!("cannot run {} -m imitate: {error}", python.display())
}

/// Runs `imitate.<module>.<function>(**kwargs)` in this process's interpreter (each
/// keyword argument a string or None); a Python exception becomes the error, its message
/// the text. Registered by the Python package's native module.
pub type PythonCall =
    fn(module: &str, function: &str, kwargs: &[(&str, Option<String>)]) -> anyhow::Result<()>;

static PYTHON_CALL: std::sync::OnceLock<PythonCall> = std::sync::OnceLock::new();

/// Lets this process call the Python package's functions (the first call wins).
pub fn register_python_call(call: PythonCall) {
    let _ = PYTHON_CALL.set(call);
}

/// A command the Python package carries out (`why` begins the sentence of a hand-over,
/// as for [`hand_over_for`]): hands this process over to Python if it has none, then
/// calls `imitate.<module>.<function>(**kwargs)`.
pub fn call_python(
    why: &str,
    module: &str,
    function: &str,
    kwargs: &[(&str, Option<String>)],
) -> anyhow::Result<()> {
    hand_over_for(why)?;
    let call = PYTHON_CALL.get().ok_or_else(|| {
        anyhow::anyhow!("{why}, and this build of the Python package cannot call its own Python")
    })?;
    call(module, function, kwargs)
}
