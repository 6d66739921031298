//! The example binary as a user runs it: the env is listed, its oracle evaluates, and a
//! short DAgger run of separate actor, labeller and learner processes learns it.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn binary() -> Command {
    Command::new(env!("CARGO_BIN_EXE_double-integrator"))
}

fn stdout(out: &Output) -> String {
    assert!(
        out.status.success(),
        "failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A fresh folder under the target directory.
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn the_registered_env_is_listed_and_its_oracle_evaluates() {
    let text = stdout(&binary().arg("envs").output().unwrap());
    assert!(text.contains("double-integrator"), "{text}");
    assert!(
        text.contains("reacher"),
        "the built-in envs are still there: {text}"
    );
    let out = binary()
        .args(["eval", "--expert", "double-integrator", "--episodes", "20"])
        .output()
        .unwrap();
    let text = stdout(&out);
    assert!(text.contains("success rate           1.00"), "{text}");
}

#[test]
fn an_unknown_env_names_the_registered_one() {
    let out = binary()
        .args(["eval", "--expert", "no-such-env"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("double-integrator"), "{err}");
}

#[test]
fn a_dagger_run_of_role_processes_learns_the_registered_env() {
    let out_dir = scratch("dagger");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/dagger.toml");
    let out = binary()
        .arg("run")
        .arg(&config)
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    let text = stdout(&out);
    let run = out_dir.join("double-integrator-dagger");
    let log = imitate_learner::log::read(&run.join("log.csv")).unwrap();
    assert_eq!(log.len(), 4, "round 0 and 3 DAgger rounds:\n{text}");
    // Every round's rows labelled by the PD oracle in the expert process and stored.
    let last = log.last().unwrap();
    assert!(last.rows.stored >= 80 * 100, "{:?}\n{text}", last.rows);
    assert_eq!(last.rows.labelled, last.rows.stored, "{:?}", last.rows);
    let loose = last.eval.loose_success_rate;
    assert!(loose >= 0.8, "final success within 0.1 m {loose}:\n{text}");
    assert!(run.join("policy.safetensors").is_file());
    // The policy it wrote is the registered env's, evaluated by the same binary.
    let text = stdout(
        &binary()
            .arg("eval")
            .arg(run.join("policy.safetensors"))
            .args(["--episodes", "20"])
            .output()
            .unwrap(),
    );
    assert!(text.contains("double-integrator"), "{text}");
}
