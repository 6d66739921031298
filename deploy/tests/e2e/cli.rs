//! The CLI's own surface: help, errors, `envs`, `eval --trace`, every benchmark group.

use std::process::Command;

fn imitate(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_imitate"))
        .args(args)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

#[test]
fn help_explains_every_command() {
    let (ok, text) = imitate(&["--help"]);
    assert!(ok, "{text}");
    for cmd in [
        "run",
        "resume",
        "eval",
        "envs",
        "bench",
        "prepare",
        "clean",
        "learner",
        "expert",
        "actor",
        "--dataset",
        "--init-from",
        "--trace",
        "--in-process",
    ] {
        assert!(text.contains(cmd), "--help does not mention {cmd}:\n{text}");
    }
    assert!(
        !text.contains("bench-peer"),
        "internal commands stay hidden"
    );
}

#[test]
fn envs_lists_reacher_with_its_spec() {
    let (ok, text) = imitate(&["envs"]);
    assert!(ok, "{text}");
    assert!(
        text.contains("reacher") && text.contains("0.02") && text.contains("50 steps"),
        "{text}"
    );
    assert!(text.contains("imitate envs --gymnasium"), "{text}");
}

/// `envs --gymnasium` from the plain binary needs the Python package: with no usable
/// interpreter it says which it tried and what to install (the listing itself is
/// tested from the Python suite, through this binary and the package); so do `import
/// minari`, `export minari` and `export lerobot` (tested there too).
#[test]
fn envs_gymnasium_without_python_names_what_to_install() {
    let out = Command::new(env!("CARGO_BIN_EXE_imitate"))
        .args(["envs", "--gymnasium", "v5"])
        .env("IMITATE_PYTHON", "/nonexistent/python3")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("listing Gymnasium's envs needs Python")
            && err.contains("/nonexistent/python3")
            && err.contains("pip install ./python"),
        "{err}"
    );
    let (ok, text) = imitate(&["envs", "v5"]);
    assert!(!ok && text.contains("--gymnasium"), "{text}");
    // The same for the formats the Python package reads and writes, with --python.
    for (args, why) in [
        (
            &["import", "minari", "a/b-v0", "--out", "x"][..],
            "reading a Minari dataset needs Python (minari)",
        ),
        (
            &["export", "minari", "runs/r", "--name", "a/b-v0"][..],
            "writing a Minari dataset needs Python (minari)",
        ),
        (
            &["export", "lerobot", "runs/r", "--out", "x"][..],
            "writing a LeRobot dataset needs Python (lerobot)",
        ),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_imitate"))
            .args(args)
            .args(["--python", "/nonexistent/python3"])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?}");
        assert!(
            err.contains(why) && err.contains("/nonexistent/python3 (--python)"),
            "{args:?}: {err}"
        );
    }
}

#[test]
fn a_missing_config_is_a_clear_error() {
    let (ok, text) = imitate(&["run", "no/such/config.toml"]);
    assert!(!ok);
    assert!(text.contains("no/such/config.toml"), "{text}");
}

/// `eval --trace` writes one CSV line per step, consistent with the summary it prints.
#[test]
fn eval_trace_has_every_step() {
    let dir = std::env::temp_dir().join(format!("imitate-trace-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("trace.csv");
    let (ok, text) = imitate(&[
        "eval",
        "--expert",
        "pointmaze-fork",
        "--episodes",
        "3",
        "--trace",
        path.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("success rate           1.00"), "{text}");
    let csv = std::fs::read_to_string(&path).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("episode,step,obs0,obs1,obs2,obs3,obs4,obs5,act0,act1,reward,terminated,truncated")
    );
    let rows: Vec<Vec<f32>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    for episode in 0..3 {
        let steps: Vec<&Vec<f32>> = rows.iter().filter(|r| r[0] == episode as f32).collect();
        assert!(!steps.is_empty(), "episode {episode} is missing");
        for (t, r) in steps.iter().enumerate() {
            assert_eq!(r[1], t as f32, "episode {episode}: steps in order");
        }
        // The fork's sparse reward: 1 on the last step (success, terminated), 0 before.
        let (last, before) = steps.split_last().unwrap();
        assert_eq!((last[10], last[11], last[12]), (1.0, 1.0, 0.0));
        assert!(
            before
                .iter()
                .all(|r| r[10] == 0.0 && r[11] == 0.0 && r[12] == 0.0)
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The benchmarks run (tiny budgets) and write their table; no figure is judged here.
#[test]
fn every_benchmark_group_runs() {
    let out = std::env::temp_dir().join(format!("imitate-bench-{}", std::process::id()));
    let (ok, text) = imitate(&["bench", "all", "--smoke", "--out", out.to_str().unwrap()]);
    assert!(ok, "{text}");
    let json = std::fs::read_to_string(out.join("bench.json")).unwrap();
    for group in [
        "env",
        "learner",
        "wire",
        "weights",
        "scaling",
        "faults",
        "labellers",
        "e2e",
        "ppo",
        "bridge",
    ] {
        let group = format!("\"group\": \"{group}\"");
        assert!(json.contains(&group), "no {group} figures in {json}");
    }
    assert!(text.contains("these figures measure nothing"), "{text}");
    assert!(
        !json.contains("\"goal_met\": true") && !json.contains("\"goal_met\": false"),
        "a smoke run judged a goal: {json}"
    );
    assert!(json.contains("\"budget\": \"smoke\""), "{json}");
    assert!(
        std::fs::read_to_string(out.join("bench.md"))
            .unwrap()
            .contains("| figure |")
    );
    let _ = std::fs::remove_dir_all(&out);
}
