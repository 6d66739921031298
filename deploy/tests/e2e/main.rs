//! End-to-end tests: the real `imitate` binary, real processes, small budgets. They test
//! the binary and the launcher; the round protocol itself is tested in-process, with the
//! role loops on threads (`deploy/src/in_process.rs`).
//!
//! Every test synchronises on process exits and on lines the processes print, with
//! deadlines; none sleeps to wait for something to happen.
//!
//! One test binary (fewer link steps, and its long tests overlap): these end-to-end runs
//! and the command line's own surface (`cli.rs`).

mod cli;
mod hosts;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use imitate_learner::RoundRecord;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_owned()
}

/// The imitate binary cargo built for this test (an integration test of the package that
/// owns it: `cargo test -p imitate` rebuilds it first).
fn imitate_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_imitate"))
}

fn imitate() -> Command {
    let mut cmd = Command::new(imitate_bin());
    cmd.current_dir(repo());
    cmd
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("imitate-e2e-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn text(out: &Output) -> String {
    format!(
        "status {}\n--- stdout\n{}\n--- stderr\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// The last round of a run's log.csv, read as the learner writes it.
fn last_round(run_dir: &Path) -> RoundRecord {
    let rounds = imitate_learner::log::read(&run_dir.join("log.csv")).unwrap();
    *rounds.last().expect("log.csv has no rounds")
}

/// Every round logged in a run's log.csv.
fn rounds_logged(run_dir: &Path) -> Vec<u32> {
    imitate_learner::log::read(&run_dir.join("log.csv"))
        .unwrap()
        .iter()
        .map(|r| r.round)
        .collect()
}

/// Files of a run's namespace left in /dev/shm or /tmp/iceoryx2.
fn residue(run_dir: &Path) -> Vec<PathBuf> {
    let id = std::fs::read_to_string(run_dir.join("namespace")).unwrap();
    let prefix = format!("imx_{}_", id.trim());
    let mut found = Vec::new();
    let mut stack = vec![PathBuf::from("/dev/shm"), PathBuf::from("/tmp/iceoryx2")];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            if e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
                stack.push(e.path());
            } else if e.file_name().to_string_lossy().starts_with(&prefix) {
                found.push(e.path());
            }
        }
    }
    found
}

/// A PNG's size and RGB pixels.
fn png_pixels(path: &Path) -> (u32, u32, Vec<[u8; 3]>) {
    let bytes = std::fs::read(path).unwrap();
    let (w, h, px, channels) = imitate_viz::chart::decode_png(&bytes).unwrap();
    let pixels = px.chunks(channels).map(|p| [p[0], p[1], p[2]]).collect();
    (w, h, pixels)
}

/// Pixels of exactly this colour.
fn colour_count(pixels: &[[u8; 3]], (r, g, b): (u8, u8, u8)) -> usize {
    pixels.iter().filter(|p| **p == [r, g, b]).count()
}

/// A GIF's frames: (width, height) of each.
fn gif_frames(path: &Path) -> Vec<(u16, u16)> {
    let file = std::fs::File::open(path).unwrap();
    let mut d = gif::DecodeOptions::new().read_info(file).unwrap();
    let mut frames = Vec::new();
    while let Some(f) = d.read_next_frame().unwrap() {
        frames.push((f.width, f.height));
    }
    frames
}

/// Runs `imitate run` and returns its output.
fn run(config: &str, out: &Path, extra: &[&str]) -> Child {
    imitate()
        .args(["run", config, "--out"])
        .arg(out)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// DAgger beats BC given the same demonstrations and gradient steps, and two runs at
/// once do not see each other (each one's row counts are exactly its own budget).
#[test]
fn dagger_beats_bc_and_concurrent_runs_stay_apart() {
    let out = scratch("dagger-bc");
    let dagger = run("tests/configs/e2e-dagger.toml", &out, &["--actors", "2"]);
    let bc = run("tests/configs/e2e-bc.toml", &out, &["--actors", "2"]);
    let dagger = dagger.wait_with_output().unwrap();
    let bc = bc.wait_with_output().unwrap();
    assert!(dagger.status.success(), "{}", text(&dagger));
    assert!(bc.status.success(), "{}", text(&bc));
    let d = last_round(&out.join("e2e-dagger"));
    let b = last_round(&out.join("e2e-bc"));
    // 10 demonstrations + 4 rounds x 10 rollouts, 50 steps each; BC has only the 10.
    assert_eq!(d.rows.produced, 2500, "{d:?}");
    assert_eq!(d.rows.stored, 2500, "{d:?}");
    assert_eq!(d.rows.dropped(), 0, "{d:?}");
    assert_eq!(b.rows.produced, 500, "{b:?}");
    assert_eq!(b.rows.stored, 500, "{b:?}");
    // Every round's weights reached both actors, timed on the host's monotonic clock.
    for r in imitate_learner::log::read(&out.join("e2e-dagger").join("log.csv")).unwrap() {
        let us = r.broadcast_us;
        assert!(
            us.is_finite() && us > 0.0 && us < 10e6,
            "round {}: {us} us",
            r.round
        );
    }
    let (ds, bs) = (d.eval.success_rate, b.eval.success_rate);
    // Measured with seeds 0-5: DAgger 0.78-0.98, BC 0.16-0.38 (50 episodes each).
    assert!(ds >= 0.6, "DAgger success {ds} (BC {bs})");
    assert!(
        ds >= bs + 0.3,
        "DAgger success {ds} does not clearly beat BC {bs}"
    );
    for name in ["e2e-dagger", "e2e-bc"] {
        let dir = out.join(name);
        for f in [
            "config.toml",
            "log.csv",
            "curve.png",
            "curve.svg",
            "policy.safetensors",
            "logs/learner.log",
            "logs/actor-1.log",
            "config/iceoryx2.toml",
        ] {
            assert!(dir.join(f).exists(), "{name}/{f} missing");
        }
        // events.jsonl: a `round` event per log.csv round with its columns by name, in
        // order, and the learner's status lines; every line a JSON object with its time.
        let records = imitate_learner::log::read(&dir.join("log.csv")).unwrap();
        let events: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("events.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert!(
            events
                .iter()
                .all(|e| e["t"].as_f64().is_some_and(|t| t > 1e9))
        );
        let rounds: Vec<&serde_json::Value> =
            events.iter().filter(|e| e["event"] == "round").collect();
        assert_eq!(rounds.len(), records.len(), "{name}/events.jsonl");
        for (e, r) in rounds.iter().zip(&records) {
            assert_eq!(e["round"].as_u64(), Some(u64::from(r.round)));
            assert_eq!(e["rows_stored"].as_u64(), Some(r.rows.stored));
            assert_eq!(e["success_rate"].as_f64(), r.column("success_rate"));
        }
        assert!(
            events.iter().any(|e| e["event"] == "status"
                && e["text"].as_str().is_some_and(|t| t.contains("connected"))),
            "{name}/events.jsonl has no status line"
        );
        // iceoryx2's tools started in the run directory read the run's prefix there.
        let id = std::fs::read_to_string(dir.join("namespace")).unwrap();
        let iox2 = std::fs::read_to_string(dir.join("config/iceoryx2.toml")).unwrap();
        assert!(
            iox2.contains(&format!("prefix = \"imx_{}_\"", id.trim())),
            "{iox2}"
        );
        // The learning curve has one dot per round of log.csv in its success panel.
        let rounds = std::fs::read_to_string(dir.join("log.csv"))
            .unwrap()
            .lines()
            .count()
            - 1;
        let svg = std::fs::read_to_string(dir.join("curve.svg")).unwrap();
        assert!(
            svg.matches("<circle").count() >= rounds,
            "{name}/curve.svg: {rounds} rounds"
        );
        // curve.png: the size the learner draws, and the success line's colour in it (a
        // line over DAgger's rounds; BC's one round is a dot and its legend entry).
        let (w, h, pixels) = png_pixels(&dir.join("curve.png"));
        assert_eq!((w, h), (800, 900), "{name}/curve.png");
        let least = if rounds > 1 { 200 } else { 20 };
        assert!(
            colour_count(&pixels, imitate_viz::chart::colour(0)) > least,
            "{name}/curve.png has no success line"
        );
        assert_eq!(
            residue(&dir),
            Vec::<PathBuf>::new(),
            "{name} left shared memory behind"
        );
    }
    // Both runs on one chart, a line of its own colour each; a column no log.csv has is
    // refused with the columns there are.
    let chart = out.join("compare.png");
    let o = imitate()
        .arg("plot")
        .arg(out.join("e2e-dagger"))
        .arg(out.join("e2e-bc"))
        .args(["--y", "success_rate", "--size", "640x400", "--out"])
        .arg(&chart)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let (w, h, pixels) = png_pixels(&chart);
    assert_eq!((w, h), (640, 400));
    // DAgger's six rounds are a line; BC's one round a dot (and each a legend entry).
    for (line, least) in [(0, 100), (1, 20)] {
        let c = imitate_viz::chart::colour(line);
        assert!(
            colour_count(&pixels, c) > least,
            "no pixels of line {line}'s colour {c:?}"
        );
    }
    let dagger = out.join("e2e-dagger");
    fails_with(
        &["plot", dagger.to_str().unwrap(), "--y", "sucess_rate"],
        "has no column `sucess_rate`; it has: round, beta,",
    );
    fails_with(
        &["plot", dagger.to_str().unwrap(), "--out", "/tmp/x.jpg"],
        "a chart is written as .png or .svg",
    );
    // The trained checkpoint evaluates in-process to the same kind of figure.
    let eval = imitate()
        .arg("eval")
        .arg(out.join("e2e-dagger/policy.safetensors"))
        .args(["--episodes", "20"])
        .output()
        .unwrap();
    assert!(eval.status.success(), "{}", text(&eval));
    assert!(
        String::from_utf8_lossy(&eval.stdout).contains("success rate"),
        "{}",
        text(&eval)
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// Reads a child's stdout lines on a thread so the test can wait for one with a deadline.
fn lines(child: &mut Child) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    let stdout = child.stdout.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

fn wait_for_line(rx: &mpsc::Receiver<String>, needle: &str, limit: Duration) -> String {
    let start = Instant::now();
    let deadline = start + limit;
    let mut seen = String::new();
    while let Some(left) = deadline.checked_duration_since(Instant::now()) {
        match rx.recv_timeout(left) {
            Ok(line) if line.contains(needle) => {
                // Shown with the test's output when it fails: how long each step took.
                eprintln!("{needle:?} after {:.1?}", start.elapsed());
                return line;
            }
            Ok(line) => {
                seen.push_str(&line);
                seen.push('\n');
            }
            Err(mpsc::RecvTimeoutError::Timeout) => break,
            Err(mpsc::RecvTimeoutError::Disconnected) => panic!(
                "the process closed its stdout after {:.1?} without a line containing \
                 {needle:?}; saw:\n{seen}",
                start.elapsed()
            ),
        }
    }
    panic!("no line containing {needle:?} within {limit:?}; saw:\n{seen}");
}

fn wait_with_deadline(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("process did not exit within {limit:?}");
        }
        // Polling a child's exit status has no event to wait on in std; keep it short.
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Pids of the processes whose command line has every one of `parts`.
fn pids_with(parts: &[&str]) -> Vec<i32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if parts.iter().all(|p| cmd.contains(p)) {
            pids.push(pid);
        }
    }
    pids
}

/// A DAgger config with many rounds, so the run is still going when a test interrupts it.
fn long_config(dir: &Path) -> String {
    let text = std::fs::read_to_string(repo().join("configs/reacher-dagger.toml"))
        .unwrap()
        .replace("rounds = 5 ", "rounds = 200 ");
    assert!(
        text.contains("rounds = 200"),
        "configs/reacher-dagger.toml changed shape"
    );
    let path = dir.join("long.toml");
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

/// Runs `config` as run `name` in its own process group and sends the whole group `sig`
/// (e.g. `-INT`, as a terminal's Ctrl-C) once a line containing `after` is printed.
fn signal_run_group(config: &str, name: &str, out: &Path, after: &str, sig: &str) -> Child {
    use std::os::unix::process::CommandExt;
    let mut child = imitate()
        .args(["run", config, "--name", name, "--out"])
        .arg(out)
        .process_group(0)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let rx = lines(&mut child);
    wait_for_line(&rx, after, Duration::from_secs(120));
    kill(-(child.id() as i32), sig);
    child
}

/// Ctrl-C of run `name` once `after` is printed: it exits with 130.
fn interrupt_run(config: &str, name: &str, out: &Path, after: &str) {
    let mut child = signal_run_group(config, name, out, after, "-INT");
    let status = wait_with_deadline(&mut child, Duration::from_secs(30));
    assert_eq!(status.code(), Some(130), "{status}");
}

/// `imitate run CONFIG --out OUT EXTRA...` to the end; it must succeed.
fn run_ok(config: &str, out: &Path, extra: &[&str]) -> Output {
    let o = run(config, out, extra).wait_with_output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    o
}

/// `imitate clean --run DIR` succeeds and leaves none of the run's shared memory.
fn clean_ok(dir: &Path) {
    let o = imitate()
        .args(["clean", "--run"])
        .arg(dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(residue(dir), Vec::<PathBuf>::new());
}

/// `imitate ARGS` fails, and says `needle`.
fn fails_with(args: &[&str], needle: &str) {
    let out = imitate().args(args).output().unwrap();
    assert!(!out.status.success(), "{args:?} succeeded");
    assert!(text(&out).contains(needle), "{args:?}: {}", text(&out));
}

fn kill(pid: i32, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, "--", &pid.to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
}

/// reacher DAgger with rounds long enough (2000 gradient steps) for a fault to land in
/// one, and a restart budget for three faults.
fn fault_config(dir: &Path) -> String {
    rounds_config(dir, RUN_ROUNDS)
}

/// The rounds of the runs the fault, scaling and host tests make and compare with one
/// shared unfaulted run ([`clean_run`]): 12 rounds of 2000 steps, about 10 s alone on the
/// AMD EPYC, slower under the suite's load. Every event those tests cause is over by about
/// 9 s of a run alone (the hostile host's 8 s attack; the netns partition's rejoin at
/// about 7 s; the others' by 4 s), and the event timers (the 3 s loss timeout, the 5 s
/// partition) do not stretch with load as rounds do. (They were 24 rounds: twice the
/// CPU, and a second reference run, for rounds in which nothing happened.)
const RUN_ROUNDS: u32 = 12;

/// reacher DAgger with `rounds` rounds of 2000 gradient steps.
fn rounds_config(dir: &Path, rounds: u32) -> String {
    let text = std::fs::read_to_string(repo().join("configs/reacher-dagger.toml"))
        .unwrap()
        .replace("rounds = 5 ", &format!("rounds = {rounds} "))
        .replace("steps_per_round = 1000 ", "steps_per_round = 2000 ");
    assert!(
        text.contains(&format!("rounds = {rounds} ")) && text.contains("steps_per_round = 2000"),
        "configs/reacher-dagger.toml changed shape"
    );
    let path = dir.join(format!("rounds-{rounds}.toml"));
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

/// The unfaulted run of `rounds_config(rounds)` (its 2 actors), run once for every test of
/// this binary that compares a faulted run with it (a run's data do not depend on its
/// actor count, hosts or faults: that is what they test). It lives in its own folder,
/// never a test's scratch; a later test binary removes those of binaries that are gone.
fn clean_run(rounds: u32) -> PathBuf {
    use std::collections::HashMap;
    use std::sync::{Arc, Mutex, OnceLock};
    static RUNS: OnceLock<Mutex<HashMap<u32, Arc<OnceLock<PathBuf>>>>> = OnceLock::new();
    let cell = RUNS
        .get_or_init(|| {
            // Reference runs of test binaries that are no longer running.
            if let Ok(rd) = std::fs::read_dir(std::env::temp_dir()) {
                for e in rd.filter_map(|e| e.ok()) {
                    let name = e.file_name().to_string_lossy().into_owned();
                    if let Some(pid) = name
                        .strip_prefix("imitate-e2e-clean-")
                        .and_then(|r| r.split('-').next())
                        .and_then(|p| p.parse::<u32>().ok())
                        && !Path::new(&format!("/proc/{pid}")).exists()
                    {
                        let _ = std::fs::remove_dir_all(e.path());
                    }
                }
            }
            Mutex::new(HashMap::new())
        })
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .entry(rounds)
        .or_default()
        .clone();
    cell.get_or_init(|| {
        let out =
            std::env::temp_dir().join(format!("imitate-e2e-clean-{}-{rounds}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        std::fs::create_dir_all(&out).unwrap();
        let config = rounds_config(&out, rounds);
        run_ok(&config, &out, &["--name", "clean"]);
        out.join("clean")
    })
    .clone()
}

/// Every file of a run's dataset/ folder, by name.
fn dataset_files(run_dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(run_dir.join("dataset"))
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect()
}

/// The one live process whose command line holds `role` and the run directory.
fn role_pid(role: &str, dir: &Path) -> i32 {
    let pids = pids_with(&[role, dir.to_str().unwrap()]);
    assert_eq!(pids.len(), 1, "{role}: {pids:?}");
    pids[0]
}

/// An actor and the labeller killed outright, and an actor stopped for 1.5 s, in one
/// run: each dead role is replaced, the stopped actor's blocks are backed up by the
/// other, the run finishes on its own with exact row accounting, and its dataset is byte
/// for byte an unfaulted run's with the same seed.
#[test]
fn killed_and_stopped_roles_are_replaced_and_the_data_do_not_change() {
    let out = scratch("faults");
    let config = fault_config(&out);
    let mut child = run(&config, &out, &["--name", "faulted"]);
    let rx = lines(&mut child);
    let dir = out.join("faulted");
    wait_for_line(&rx, "round  1", Duration::from_secs(60));
    kill(role_pid("actor --index 1 --run", &dir), "-KILL");
    wait_for_line(&rx, "replacing it", Duration::from_secs(30));
    wait_for_line(&rx, "round  4", Duration::from_secs(60));
    kill(role_pid("expert --index 0 --run", &dir), "-KILL");
    wait_for_line(&rx, "round  7", Duration::from_secs(60));
    let actor_0 = role_pid("actor --index 0 --run", &dir);
    kill(actor_0, "-STOP");
    std::thread::sleep(Duration::from_millis(1500));
    kill(actor_0, "-CONT");
    let status = wait_with_deadline(&mut child, Duration::from_secs(120));
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{status}: {stderr}");
    let clean_dir = clean_run(RUN_ROUNDS);
    let (clean, faulted) = (last_round(&clean_dir), last_round(&dir));
    assert_eq!(faulted.rows.produced, clean.rows.produced, "{faulted:?}");
    assert_eq!(faulted.rows.stored, faulted.rows.produced, "{faulted:?}");
    assert_eq!(faulted.rows.unaccounted(), 0, "{faulted:?}");
    assert!(faulted.peers_left >= 2, "{faulted:?}");
    assert!(
        dataset_files(&clean_dir) == dataset_files(&dir),
        "the faulted run's dataset differs from the clean run's"
    );
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    assert!(pids_with(&[dir.to_str().unwrap()]).is_empty());
    let _ = std::fs::remove_dir_all(&out);
}

/// Kills the learner of `dir`'s run (launched as `child`) outright once the run prints
/// `after`, then waits for the launcher to resume the run and for it to finish by itself.
fn kill_learner_mid_run(mut child: Child, dir: &Path, after: &str) {
    let rx = lines(&mut child);
    wait_for_line(&rx, after, Duration::from_secs(60));
    kill(role_pid("learner --run", dir), "-KILL");
    wait_for_line(&rx, "resuming the run", Duration::from_secs(30));
    let status = wait_with_deadline(&mut child, Duration::from_secs(120));
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{status}: {stderr}");
}

/// A learner killed outright is restarted by its launcher, which resumes the run from
/// its last finished round with the trainer's saved state: every round is logged once,
/// the interrupted one done again, and the dataset and final policy are byte for byte an
/// unfaulted run's.
#[test]
fn a_killed_learner_is_resumed_by_its_launcher() {
    let out = scratch("learner-killed");
    let config = fault_config(&out);
    let dir = out.join("lk");
    kill_learner_mid_run(run(&config, &out, &["--name", "lk"]), &dir, "round  2");
    assert_eq!(rounds_logged(&dir), (0..=12).collect::<Vec<_>>());
    let last = last_round(&dir);
    assert_eq!(last.resumes, 1, "{last:?}");
    // 20 demonstrations and 12 x 20 rollouts of 50 steps.
    assert_eq!(
        (last.rows.produced, last.rows.stored),
        (13_000, 13_000),
        "{last:?}"
    );
    let clean = clean_run(RUN_ROUNDS);
    assert!(
        dataset_files(&clean) == dataset_files(&dir),
        "the resumed run's dataset differs from the clean run's"
    );
    assert_eq!(
        std::fs::read(clean.join("policy.safetensors")).unwrap(),
        std::fs::read(dir.join("policy.safetensors")).unwrap(),
        "the resumed run's policy differs from the clean run's"
    );
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    let _ = std::fs::remove_dir_all(&out);
}

/// `imitate scale` changes a live run's actor count both ways, an actor started by hand
/// joins it, and none of it changes the data: the dataset is a clean run's byte for byte.
#[test]
fn actors_join_and_leave_a_live_run_without_changing_its_data() {
    let out = scratch("scale");
    let config = rounds_config(&out, RUN_ROUNDS);
    let mut child = run(&config, &out, &["--name", "scaled"]);
    let rx = lines(&mut child);
    let dir = out.join("scaled");
    wait_for_line(&rx, "round  0", Duration::from_secs(60));
    let scale = |n: &str| {
        let o = imitate()
            .args(["scale"])
            .arg(&dir)
            .args(["--actors", n])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o));
    };
    scale("3");
    wait_for_line(&rx, "scaling to 3 actor(s)", Duration::from_secs(10));
    wait_for_line(&rx, "actor-2 joined", Duration::from_secs(30));
    // One more by hand: it takes the lowest free index, 3.
    let mut hand = imitate()
        .args(["actor", "--run"])
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_line(&rx, "actor-3 joined", Duration::from_secs(30));
    scale("1");
    wait_for_line(&rx, "scaling to 1 actor(s)", Duration::from_secs(10));
    wait_for_line(&rx, "left", Duration::from_secs(30));
    let status = wait_with_deadline(&mut child, Duration::from_secs(120));
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{status}: {stderr}");
    // The hand-started actor leaves on the learner's STOP.
    assert!(wait_with_deadline(&mut hand, Duration::from_secs(30)).success());
    let last = last_round(&dir);
    let clean = clean_run(RUN_ROUNDS);
    assert_eq!(last.rows.stored, last_round(&clean).rows.stored);
    assert!(last.peers_left >= 2, "{last:?}");
    assert!(
        dataset_files(&clean) == dataset_files(&dir),
        "scaling changed the dataset"
    );
    let config_toml = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    assert!(config_toml.contains("actors = 1"), "{config_toml}");
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    let _ = std::fs::remove_dir_all(&out);
}

/// A closed stdout (`imitate run ... | head -1`) does not stop the run: it finishes,
/// writes its files and leaves no shared memory behind.
#[test]
fn a_closed_stdout_does_not_stop_the_run() {
    let out = scratch("closed-stdout");
    let mut child = run("tests/configs/e2e-bc.toml", &out, &["--name", "closed"]);
    {
        let mut first = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut first)
            .unwrap();
        assert!(!first.is_empty());
    } // The reader goes: every later write to the launcher's stdout fails.
    let status = wait_with_deadline(&mut child, Duration::from_secs(120));
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{status}: {stderr}");
    let dir = out.join("closed");
    let row = last_round(&dir);
    assert_eq!(row.rows.produced, row.rows.stored, "{row:?}");
    assert!(dir.join("policy.safetensors").exists());
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    let _ = std::fs::remove_dir_all(&out);
}

/// A launcher killed with SIGKILL takes its roles with it: each gets SIGTERM (the parent-
/// death signal) and stops cleanly instead of running on alone; `imitate clean` then
/// sweeps what the dead launcher would have.
#[test]
fn roles_stop_when_their_launcher_is_killed() {
    let out = scratch("orphans");
    let config = long_config(&out);
    let mut child = run(&config, &out, &["--name", "orphans"]);
    let rx = lines(&mut child);
    wait_for_line(&rx, "round  0", Duration::from_secs(60));
    let dir = out.join("orphans");
    assert!(pids_with(&["learner --run", dir.to_str().unwrap()]).len() == 1);
    kill(child.id() as i32, "-KILL");
    let _ = child.wait();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !pids_with(&[dir.to_str().unwrap()]).is_empty() {
        assert!(
            Instant::now() < deadline,
            "roles outlived their launcher by 30 s"
        );
        // /proc has no event to wait on; poll briefly.
        std::thread::sleep(Duration::from_millis(50));
    }
    let learner = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    assert!(learner.contains("learner stopped by signal"), "{learner}");
    clean_ok(&dir);
    let _ = std::fs::remove_dir_all(&out);
}

/// A run killed outright (SIGKILL to the launcher and every role at once) leaves its
/// shared memory behind; the next `imitate run`, anywhere, sweeps it once it has been left
/// alone for a minute (here its files are aged instead of waited for), and never touches a
/// live run's.
#[test]
fn the_next_run_sweeps_a_dead_runs_shared_memory() {
    let out = scratch("dead-run");
    let config = long_config(&out);
    let mut child = signal_run_group(&config, "dead", &out, "round  0", "-KILL");
    let _ = child.wait();
    let dir = out.join("dead");
    let deadline = Instant::now() + Duration::from_secs(10);
    while !pids_with(&[dir.to_str().unwrap()]).is_empty() {
        assert!(Instant::now() < deadline, "killed roles still listed");
        std::thread::sleep(Duration::from_millis(20));
    }
    let left = residue(&dir);
    assert!(!left.is_empty(), "SIGKILL left nothing to sweep");
    // touch(1) sets the time by path: event services are sockets, which open(2) refuses.
    let aged = Command::new("touch")
        .args(["-d", "2 hours ago"])
        .args(&left)
        .status()
        .unwrap();
    assert!(aged.success());
    let o = run_ok("tests/configs/e2e-bc.toml", &out, &["--name", "next"]);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("of dead run"),
        "{}",
        text(&o)
    );
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    let _ = std::fs::remove_dir_all(&out);
}

/// Ctrl-C (SIGINT to the whole process group, as a terminal sends it) stops every role
/// cleanly and leaves no shared memory.
#[test]
fn ctrl_c_stops_everything_cleanly() {
    let out = scratch("ctrlc");
    interrupt_run("configs/reacher-dagger.toml", "ctrlc", &out, "round  0");
    let dir = out.join("ctrlc");
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    assert!(
        pids_with(&[dir.to_str().unwrap()]).is_empty(),
        "processes of the run survive"
    );
    // Every role took the signal path (not the learner's normal STOP, which logs "stop
    // requested by the learner") and stopped in order rather than dying.
    let log = |role: &str| std::fs::read_to_string(dir.join(format!("logs/{role}.log"))).unwrap();
    let learner = log("learner");
    assert!(learner.contains("learner stopped by signal"), "{learner}");
    for role in ["expert", "actor-0", "actor-1"] {
        let log = log(role);
        assert!(log.contains("cause=stopped by a signal"), "{role}: {log}");
        assert!(
            !log.contains("stop requested by the learner"),
            "{role}: {log}"
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// `signal` and, at once, SIGCONT to `pid`: what systemd and GNU `timeout` send. The
/// process is stopped first, so both are pending when it resumes and it takes them one
/// right after the other, before it runs anything else: what happens to a process that
/// sleeps in a wait when the two arrive (a running one may look at its flag in between).
fn signal_then_cont(pid: i32, signal: libc::c_int) {
    // SAFETY: kill(2) on a pid this test started (or one of its children).
    unsafe {
        assert_eq!(libc::kill(pid, libc::SIGSTOP), 0);
        assert_eq!(libc::kill(pid, signal), 0);
        assert_eq!(libc::kill(pid, libc::SIGCONT), 0);
    }
}

/// Waits until no process's command line names `dir`.
fn wait_until_gone(dir: &Path, what: &str, limit: Duration) {
    let deadline = Instant::now() + limit;
    while !pids_with(&[dir.to_str().unwrap()]).is_empty() {
        assert!(
            Instant::now() < deadline,
            "{what}: still running after {limit:?}"
        );
        // /proc has no event to wait on; poll briefly.
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `timeout -s TERM 3 imitate run` of a run that would go on for minutes: timeout sends
/// SIGTERM and then SIGCONT to the launcher and to its whole process group (every role).
/// Everything stops within the launcher's grace period and leaves no process and no
/// shared memory.
#[test]
fn a_timeout_stops_a_run_whatever_signal_follows() {
    let out = scratch("timeout");
    let config = rounds_config(&out, 2000);
    let started = Instant::now();
    let mut child = Command::new("timeout")
        .args(["-s", "TERM", "3"])
        .arg(imitate_bin())
        .args(["run", &config, "--name", "timeout", "--out"])
        .arg(&out)
        .current_dir(repo())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let status = wait_with_deadline(&mut child, Duration::from_secs(3 + 10 + 5));
    assert_eq!(status.code(), Some(124), "timeout's own status: {status}");
    let dir = out.join("timeout");
    wait_until_gone(&dir, "roles after timeout", Duration::from_secs(5));
    assert!(started.elapsed() < Duration::from_secs(3 + 10 + 5));
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    let learner = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    assert!(learner.contains("learner stopped by signal"), "{learner}");
    let _ = std::fs::remove_dir_all(&out);
}

/// SIGTERM immediately followed by SIGCONT stops what it is sent to: an actor (which
/// leaves the run, not replaced), the bridge role (the run then stops), a launcher
/// hosting every role on threads, and a launcher of processes.
#[test]
fn term_then_cont_stops_an_actor_the_bridge_and_each_launcher() {
    let out = scratch("term-cont");
    let config = rounds_config(&out, 2000);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let key = secret_file(&out);
    let args = [
        "--name",
        "bridged",
        "--listen",
        &endpoint,
        "--secret-file",
        &key,
    ];
    let mut a = run(&config, &out, &args);
    let rx = lines(&mut a);
    wait_for_line(&rx, "round  0", Duration::from_secs(60));
    let dir = out.join("bridged");
    let actor = role_pid("actor --index 0", &dir);
    signal_then_cont(actor, libc::SIGTERM);
    wait_for_line(&rx, "actor-0 left the run", Duration::from_secs(15));
    let bridge = role_pid("bridge --listen", &dir);
    signal_then_cont(bridge, libc::SIGTERM);
    let status = wait_with_deadline(&mut a, Duration::from_secs(30));
    assert!(
        !status.success(),
        "a run whose bridge stopped finished: {status}"
    );
    wait_until_gone(&dir, "the bridged run's roles", Duration::from_secs(5));
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    for extra in [&["--in-process"][..], &[][..]] {
        let name = if extra.is_empty() {
            "processes"
        } else {
            "threads"
        };
        let mut args = vec!["--name", name];
        args.extend_from_slice(extra);
        let mut child = run(&config, &out, &args);
        let rx = lines(&mut child);
        wait_for_line(&rx, "round  0", Duration::from_secs(60));
        signal_then_cont(child.id() as i32, libc::SIGTERM);
        let status = wait_with_deadline(&mut child, Duration::from_secs(20));
        assert!(!status.success(), "{name}: {status}");
        let dir = out.join(name);
        wait_until_gone(&dir, name, Duration::from_secs(5));
        assert_eq!(residue(&dir), Vec::<PathBuf>::new(), "{name}");
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// A peer started with another schema is refused at start, naming both sides.
#[test]
fn a_peer_with_another_schema_is_refused() {
    let out = scratch("schema");
    let prepared = imitate()
        .args([
            "prepare",
            "configs/reacher-dagger.toml",
            "--name",
            "schema",
            "--actors",
            "1",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(prepared.status.success(), "{}", text(&prepared));
    let dir = out.join("schema");
    let mut learner = imitate()
        .args(["learner", "--run"])
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let rx = lines(&mut learner);
    wait_for_line(&rx, "waiting for the expert", Duration::from_secs(30));
    // Same run (same namespace), but a deterministic policy instead of a Gaussian one.
    let other = out.join("other");
    std::fs::create_dir_all(other.join("logs")).unwrap();
    std::fs::copy(dir.join("namespace"), other.join("namespace")).unwrap();
    let cfg = std::fs::read_to_string(dir.join("config.toml"))
        .unwrap()
        .replace("kind = \"gaussian\"", "kind = \"deterministic\"");
    std::fs::write(other.join("config.toml"), cfg).unwrap();
    let actor = imitate()
        .args(["actor", "--index", "0", "--run"])
        .arg(&other)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&actor.stderr);
    assert!(!actor.status.success(), "{}", text(&actor));
    assert!(err.contains("another schema"), "{err}");
    assert!(
        err.contains("gaussian") && err.contains("deterministic"),
        "{err}"
    );
    assert!(err.contains("differing: policy"), "{err}");
    kill(learner.id() as i32, "-TERM");
    let status = wait_with_deadline(&mut learner, Duration::from_secs(20));
    assert_eq!(status.code(), Some(130));
    clean_ok(&dir);
    let _ = std::fs::remove_dir_all(&out);
}

/// Bad configs and checkpoints are clear errors from the binary.
#[test]
fn bad_inputs_are_clear_errors() {
    let dir = scratch("bad");
    let cfg = dir.join("typo.toml");
    // `imitate run` on a config with this text fails; returns its stderr.
    let fails = |toml: &str| {
        std::fs::write(&cfg, toml).unwrap();
        // (A config that needs Python goes to IMITATE_PYTHON's `imitate`: none here.)
        let o = imitate()
            .arg("run")
            .arg(&cfg)
            .arg("--out")
            .arg(&dir)
            .env("IMITATE_PYTHON", "/nonexistent/python3")
            .output()
            .unwrap();
        assert!(!o.status.success(), "{}", text(&o));
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let err = fails("[env]\nid = \"reacher\"\n[train]\nlearning_rate = 0.1\n");
    assert!(
        err.contains("learning_rate") && err.contains("typo.toml"),
        "{err}"
    );
    let err = fails("[env]\nid = \"reacher\"\n[run]\nactors = \"two\"\n");
    assert!(err.contains("actors"), "{err}");
    let err = fails("[env]\nid = \"cartpole\"\n");
    assert!(err.contains("cartpole") && err.contains("reacher"), "{err}");
    // PPO's own checks.
    let ppo = "[env]\nid = \"reacher\"\n[algorithm]\nkind = \"ppo\"\n";
    let err = fails(&format!("{ppo}[ppo]\nvalue_hidden = []\n"));
    assert!(
        err.contains("ppo.value_hidden") && err.contains("value network"),
        "{err}"
    );
    let err = fails(&format!("{ppo}[ppo]\nclip = -0.2\n"));
    assert!(err.contains("ppo.clip"), "{err}");
    let err = fails("[env]\nid = \"reacher\"\n[algorithm]\nkind = \"ppo\"\nbc_weight = 0.1\n");
    assert!(err.contains("algorithm.bc_dataset"), "{err}");
    let err = fails(&format!(
        "[env]\nid = \"reacher\"\n[algorithm]\nkind = \"ppo\"\nbc_weight = 0.1\nbc_dataset = \"{}\"\n",
        dir.join("nowhere").display()
    ));
    assert!(
        err.contains("bc_dataset") && err.contains("nowhere"),
        "{err}"
    );
    // A Python expert needs Python roles: the binary says how to get them.
    let err = fails("[env]\nid = \"reacher\"\n[expert]\nkind = \"python\"\ncallable = \"m:f\"\n");
    assert!(
        err.contains("expert.kind = \"python\"")
            && err.contains("/nonexistent/python3")
            && err.contains("pip install ./python"),
        "{err}"
    );
    let err = fails("[env]\nid = \"reacher\"\n[expert]\nkind = \"python\"\ncallable = \"m\"\n");
    assert!(err.contains("expert.callable"), "{err}");
    // So does a Gymnasium env.
    let err = fails("[env]\ngymnasium = \"HalfCheetah-v5\"\n");
    assert!(
        err.contains("gymnasium:HalfCheetah-v5") && err.contains("pip install ./python"),
        "{err}"
    );

    let ckpt = dir.join("broken.safetensors");
    std::fs::write(&ckpt, b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":").unwrap();
    let o = imitate().arg("eval").arg(&ckpt).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("corrupt"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every shipped env config runs end to end through the real processes (tiny budgets:
/// this checks the plumbing per env, not learning).
#[test]
fn every_env_runs_end_to_end() {
    let out = scratch("envs");
    // (shipped config, run name, policy kind override): every env, and DAgger with every
    // policy family (the diffusion actor plans chunks while the expert labels each step).
    let runs = [
        ("pointmaze-umaze-dagger", "umaze-gaussian-dagger", None),
        (
            "pointmaze-umaze-dagger",
            "umaze-autoregressive-dagger",
            Some("autoregressive"),
        ),
        (
            "pointmaze-umaze-dagger",
            "umaze-diffusion-dagger",
            Some("diffusion"),
        ),
        ("pointmaze-fork-gaussian-bc", "fork-gaussian-bc", None),
        ("pusher-dagger", "pusher-dagger", None),
        (
            "reacher-dagger",
            "reacher-deterministic-dagger",
            Some("deterministic"),
        ),
    ];
    for (config, name, kind) in runs {
        let small = std::fs::read_to_string(repo().join(format!("configs/{config}.toml")))
            .unwrap()
            .lines()
            .map(|l| {
                let key = l.split('=').next().unwrap_or("").trim();
                match key {
                    "name" => format!("name = \"{name}\""),
                    "kind" if l.contains("gaussian") => match kind {
                        Some(k) => format!("kind = \"{k}\""),
                        None => l.to_owned(),
                    },
                    "rounds" => "rounds = 1".to_owned(),
                    "expert_episodes" | "episodes_per_round" => format!("{key} = 4"),
                    "steps_per_round" => "steps_per_round = 50".to_owned(),
                    "episodes" => "episodes = 4".to_owned(),
                    _ => l.to_owned(),
                }
            })
            .collect::<Vec<_>>()
            .join("\n");
        let cfg = out.join(format!("{name}.toml"));
        std::fs::write(&cfg, small).unwrap();
        let o = run(cfg.to_str().unwrap(), &out, &[])
            .wait_with_output()
            .unwrap();
        assert!(o.status.success(), "{name}: {}", text(&o));
        let row = last_round(&out.join(name));
        assert_eq!(row.rows.produced, row.rows.stored, "{name}: {row:?}");
        assert!(row.rows.stored > 0, "{name}: {row:?}");
        assert_eq!(row.eval.episodes, 4, "{name}: {row:?}");
        assert_eq!(residue(&out.join(name)), Vec::<PathBuf>::new(), "{name}");
        if let Some(k) = kind {
            let resolved = std::fs::read_to_string(out.join(name).join("config.toml")).unwrap();
            assert!(
                resolved.contains(&format!("kind = \"{k}\"")),
                "{name}: {resolved}"
            );
        }
    }
    // A diffusion policy always samples: `eval --sample` would change nothing.
    let diffusion = out.join("umaze-diffusion-dagger/policy.safetensors");
    fails_with(
        &["eval", diffusion.to_str().unwrap(), "--sample"],
        "changes nothing for a diffusion policy",
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// DAgger on hopper, labelled by the shipped PPO network expert in the expert process,
/// beats BC on the same small budget (the same 2 demonstrations and gradient steps):
/// the legged robot, the network expert and the three roles end to end.
#[test]
fn hopper_dagger_with_the_shipped_expert_beats_bc() {
    let out = scratch("hopper");
    let dagger = run("tests/configs/e2e-hopper-dagger.toml", &out, &[]);
    let bc = run("tests/configs/e2e-hopper-bc.toml", &out, &[]);
    let dagger = dagger.wait_with_output().unwrap();
    let bc = bc.wait_with_output().unwrap();
    assert!(dagger.status.success(), "{}", text(&dagger));
    assert!(bc.status.success(), "{}", text(&bc));
    assert!(
        String::from_utf8_lossy(&dagger.stdout).contains("no fall"),
        "{}",
        text(&dagger)
    );
    let d = last_round(&out.join("e2e-hopper-dagger"));
    let b = last_round(&out.join("e2e-hopper-bc"));
    for r in [&d, &b] {
        assert_eq!(r.rows.produced, r.rows.labelled, "{r:?}");
        assert_eq!(r.rows.labelled, r.rows.stored, "{r:?}");
        assert_eq!(r.eval.episodes, 10, "{r:?}");
    }
    assert!(d.rows.stored > b.rows.stored, "{d:?} {b:?}");
    let (dr, br) = (d.eval.return_mean, b.eval.return_mean);
    // Measured with seeds 0-4 (10 episodes each, clipped labels, AMD EPYC): DAgger
    // 1192-2119, BC 357-1374, DAgger ahead by 251-1577 (seed 0, the config's: 1192
    // against 496).
    assert!(
        dr > br + 200.0,
        "DAgger return {dr} does not beat BC's {br}"
    );
    // The labels are what the env executes: the expert's deterministic mean clipped to
    // the action bounds (it leaves them in about a quarter of its components).
    for name in ["e2e-hopper-dagger", "e2e-hopper-bc"] {
        let rows = imitate_learner::shards::load(&out.join(name).join("dataset"), "hopper", 11, 3)
            .unwrap();
        assert!(!rows.actions.is_empty());
        let outside = rows
            .actions
            .iter()
            .filter(|a| !(-1.0..=1.0).contains(*a))
            .count();
        assert_eq!(
            outside, 0,
            "{name}: {outside} label components outside [-1, 1]"
        );
    }
    for name in ["e2e-hopper-dagger", "e2e-hopper-bc"] {
        assert_eq!(residue(&out.join(name)), Vec::<PathBuf>::new(), "{name}");
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// `--in-process` runs the same loops on threads: the same rows, the same policy, and no
/// shared memory left behind.
#[test]
fn a_run_in_one_process_gives_what_processes_give() {
    let out = scratch("in-process");
    let bc = "tests/configs/e2e-bc.toml";
    run_ok(bc, &out, &["--name", "processes"]);
    let o = run_ok(bc, &out, &["--name", "threads", "--in-process"]);
    assert!(text(&o).contains("in this process"), "{}", text(&o));
    let (p, t) = (out.join("processes"), out.join("threads"));
    for f in ["dataset/round-000.safetensors", "policy.safetensors"] {
        assert_eq!(
            std::fs::read(p.join(f)).unwrap(),
            std::fs::read(t.join(f)).unwrap(),
            "{f} differs between processes and threads"
        );
    }
    assert_eq!(last_round(&t).rows, last_round(&p).rows);
    assert_eq!(residue(&t), Vec::<PathBuf>::new());
    let _ = std::fs::remove_dir_all(&out);
}

/// A run's `dataset/` trains another run (`--dataset`): the second run collects nothing in
/// round 0, stores the same rows (its round-0 shard is byte-for-byte the first run's),
/// and with the same config and seed trains the same policy. A run's policy starts
/// another (`--init-from`). Both refuse another env's files before anything starts.
#[test]
fn a_saved_dataset_trains_another_run() {
    let out = scratch("dataset");
    let bc = "tests/configs/e2e-bc.toml";
    run_ok(bc, &out, &["--name", "first"]);
    let src = out.join("first");
    run_ok(
        bc,
        &out,
        &["--name", "again", "--dataset", src.to_str().unwrap()],
    );
    let dst = out.join("again");
    let (a, b) = (last_round(&src), last_round(&dst));
    assert_eq!(b.rows.produced, 0);
    assert_eq!(b.rows.loaded, a.rows.stored);
    assert_eq!(b.rows.stored, a.rows.stored);
    assert_eq!(b.rows.dropped(), 0);
    let shard = "dataset/round-000.safetensors";
    assert_eq!(
        std::fs::read(src.join(shard)).unwrap(),
        std::fs::read(dst.join(shard)).unwrap(),
        "the loaded rows differ from the saved ones"
    );
    assert_eq!(
        std::fs::read(src.join("policy.safetensors")).unwrap(),
        std::fs::read(dst.join("policy.safetensors")).unwrap(),
        "same rows, config and seed, different policy"
    );
    // A dataset from another env is refused before anything starts.
    fails_with(
        &[
            "run",
            "configs/pointmaze-umaze-bc.toml",
            "--out",
            out.to_str().unwrap(),
            "--dataset",
            src.to_str().unwrap(),
        ],
        "recorded on reacher (obs 10, act 2); this run is pointmaze-umaze",
    );
    // --init-from: training continues from the first run's policy, so it ends below the
    // loss the first run ended with.
    let ckpt = src.join("policy.safetensors");
    let init = run_ok(
        bc,
        &out,
        &["--name", "init", "--init-from", ckpt.to_str().unwrap()],
    );
    assert!(text(&init).contains("starting from"), "{}", text(&init));
    let c = last_round(&out.join("init"));
    assert!(
        c.train_loss < a.train_loss,
        "loss {} after starting from a policy at {}",
        c.train_loss,
        a.train_loss
    );
    fails_with(
        &[
            "run",
            "configs/pointmaze-umaze-bc.toml",
            "--out",
            out.to_str().unwrap(),
            "--init-from",
            ckpt.to_str().unwrap(),
        ],
        "made for env `reacher`",
    );
    // The same policy as another env's expert is refused before anything starts.
    fails_with(
        &[
            "run",
            "configs/pointmaze-umaze-bc.toml",
            "--out",
            out.to_str().unwrap(),
            "--expert",
            ckpt.to_str().unwrap(),
        ],
        "made for env `reacher`",
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// An interrupted run goes on with `imitate resume`: every round appears once in log.csv,
/// the dataset and row counts agree, nothing is left in shared memory, and a finished run
/// has nothing to resume.
#[test]
fn an_interrupted_run_resumes_where_it_stopped() {
    let out = scratch("resume");
    // Rounds slow enough that the interrupt lands mid-run.
    let slow = std::fs::read_to_string(repo().join("configs/reacher-dagger.toml"))
        .unwrap()
        .replace("steps_per_round = 1000 ", "steps_per_round = 4000 ");
    assert!(slow.contains("steps_per_round = 4000"));
    let config = out.join("slow.toml");
    std::fs::write(&config, slow).unwrap();
    interrupt_run(config.to_str().unwrap(), "r", &out, "round  1");
    let dir = out.join("r");
    let before = rounds_logged(&dir);
    assert!(!before.is_empty() && before.len() < 6, "{before:?}");
    let again = imitate().args(["resume"]).arg(&dir).output().unwrap();
    assert!(again.status.success(), "{}", text(&again));
    assert!(
        text(&again).contains(&format!("resuming after round {}", before.len() - 1)),
        "{}",
        text(&again)
    );
    assert_eq!(rounds_logged(&dir), (0..=5).collect::<Vec<u32>>());
    let last = last_round(&dir);
    assert_eq!(last.rows.stored, last.samples as u64);
    assert_eq!(last.rows.produced, last.rows.stored);
    assert_eq!(last.weights_version, 6);
    let manifest = std::fs::read_to_string(dir.join("dataset/manifest.json")).unwrap();
    assert_eq!(manifest.matches("\"file\"").count(), 6, "{manifest}");
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    // The resumed rounds trained on: the policy is as good as an uninterrupted run's
    // (0.96 at 0.02 m with 1000 steps per round).
    assert!(last.eval.success_rate >= 0.7, "{last:?}");
    fails_with(&["resume", dir.to_str().unwrap()], "nothing to resume");
    // A learner started by hand on a directory with rounds refuses unless told to resume.
    fails_with(
        &["learner", "--run", dir.to_str().unwrap()],
        "imitate resume",
    );
    clean_ok(&dir);
    let _ = std::fs::remove_dir_all(&out);
}

/// A robot arm read from a URDF file (`configs/arm3-dagger.toml`: `robots/arm3.urdf`,
/// its path relative to the config) through the real processes on a small budget: the
/// inverse-kinematics expert labels, DAgger's final distance falls well below round 0's
/// (measured: 0.79 m at round 0, 0.07 at round 3 on the AMD EPYC), every row is accounted
/// for, the policy's episodes render (the 3-D arm drawn from the side), and a URDF file
/// that cannot be used is refused before anything starts, naming the element.
#[test]
fn a_urdf_robot_learns_to_reach_by_dagger_through_real_processes() {
    let out = scratch("urdf");
    let small = [
        "--set",
        "algorithm.rounds=3",
        "--set",
        "algorithm.episodes_per_round=20",
        "--set",
        "train.steps_per_round=500",
        "--set",
        "eval.episodes=20",
        "--set",
        "policy.hidden=[64,64]",
    ];
    let o = run_ok("configs/arm3-dagger.toml", &out, &small);
    let dir = out.join("arm3-dagger");
    let rounds = imitate_learner::log::read(&dir.join("log.csv")).unwrap();
    assert_eq!(rounds.len(), 4, "{}", text(&o));
    let (first, last) = (&rounds[0], &rounds[3]);
    assert!(
        last.eval.final_distance_mean <= 0.5 * first.eval.final_distance_mean,
        "final distance {} -> {}",
        first.eval.final_distance_mean,
        last.eval.final_distance_mean
    );
    assert_eq!(last.rows.produced, last.rows.stored, "{last:?}");
    let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let urdf = repo().join("robots/arm3.urdf");
    assert!(
        config.contains(&format!("urdf:{}", urdf.display())),
        "{config}"
    );
    let gif = out.join("arm3.gif");
    let e = imitate()
        .arg("eval")
        .arg(dir.join("policy.safetensors"))
        .args(["--episodes", "2", "--gif"])
        .arg(&gif)
        .output()
        .unwrap();
    assert!(e.status.success(), "{}", text(&e));
    assert!(std::fs::metadata(&gif).unwrap().len() > 1000);
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    // A robot whose chain to its end effector has no movable joint.
    let bad = out.join("bad.urdf");
    std::fs::write(
        &bad,
        "<robot name=\"r\"><link name=\"a\"/><link name=\"b\"/><joint name=\"j\" \
         type=\"fixed\"><parent link=\"a\"/><child link=\"b\"/></joint></robot>",
    )
    .unwrap();
    let o = imitate()
        .args(["run", "configs/arm3-dagger.toml", "--out"])
        .arg(&out)
        .args(["--name", "bad", "--set"])
        .arg(format!("env.urdf=\"{}\"", bad.display()))
        .output()
        .unwrap();
    assert!(!o.status.success(), "{}", text(&o));
    let said = text(&o);
    assert!(
        said.contains("no movable joint") && said.contains("bad.urdf"),
        "{said}"
    );
    assert!(
        !out.join("bad/logs").exists(),
        "roles started for a robot that cannot be used"
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// PPO from scratch through the real processes (no expert process runs): on a small
/// budget the deterministic policy's return and final distance improve well past the
/// initial policy's (a sign error in the surrogate makes them worse). Measured with seeds
/// 0-2: return -10.4 / -12.6 / -10.3 at round 0, -6.5 / -8.2 / -7.3 after 40 updates.
#[test]
fn ppo_from_scratch_learns_through_real_processes() {
    let out = scratch("ppo");
    let o = run_ok("tests/configs/e2e-ppo.toml", &out, &[]);
    let dir = out.join("e2e-ppo");
    let rounds = imitate_learner::log::read(&dir.join("log.csv")).unwrap();
    assert_eq!(rounds.len(), 41, "{}", text(&o));
    let (first, last) = (&rounds[0], &rounds[40]);
    assert!(
        last.eval.return_mean >= first.eval.return_mean + 2.0,
        "return {} -> {}",
        first.eval.return_mean,
        last.eval.return_mean
    );
    assert!(
        last.eval.final_distance_mean <= 0.8 * first.eval.final_distance_mean,
        "final distance {} -> {}",
        first.eval.final_distance_mean,
        last.eval.final_distance_mean
    );
    // 40 rollouts of 40 episodes of 50 steps, every row used, none stale.
    assert_eq!(last.env_steps, 40 * 40 * 50);
    assert_eq!((last.rows.dropped_stale, last.rows.unaccounted()), (0, 0));
    for r in &rounds[1..] {
        let p = &r.ppo;
        assert!(
            p.approx_kl.is_finite() && p.clip_fraction.is_finite() && p.value_loss.is_finite(),
            "round {}: {p:?}",
            r.round
        );
    }
    assert!(
        !dir.join("logs/expert.log").exists(),
        "PPO started an expert process"
    );
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    let _ = std::fs::remove_dir_all(&out);
}

/// A PPO run's data and results depend on its seed, not on its actor count: the same
/// seed with 1 and 3 actors logs the same returns and losses, and trains the same policy.
#[test]
fn ppo_results_do_not_depend_on_the_actor_count() {
    let out = scratch("ppo-actors");
    let cfg = "tests/configs/e2e-ppo.toml";
    let short = ["--seed", "3", "--name"];
    let a = run(
        cfg,
        &out,
        &[short[0], short[1], short[2], "one", "--actors", "1"],
    );
    let a = a.wait_with_output().unwrap();
    assert!(a.status.success(), "{}", text(&a));
    let b = run(
        cfg,
        &out,
        &[short[0], short[1], short[2], "three", "--actors", "3"],
    );
    let b = b.wait_with_output().unwrap();
    assert!(b.status.success(), "{}", text(&b));
    let read = |n: &str| imitate_learner::log::read(&out.join(n).join("log.csv")).unwrap();
    let (one, three) = (read("one"), read("three"));
    assert_eq!(one.len(), three.len());
    for (x, y) in one.iter().zip(&three) {
        let key = |r: &RoundRecord| {
            [
                r.eval.return_mean,
                r.eval.final_distance_mean,
                r.rollout_return,
                r.ppo.policy_loss as f64,
                r.ppo.value_loss as f64,
            ]
            .map(f64::to_bits)
        };
        assert_eq!(key(x), key(y), "round {}", x.round);
    }
    assert_eq!(
        std::fs::read(out.join("one/policy.safetensors")).unwrap(),
        std::fs::read(out.join("three/policy.safetensors")).unwrap()
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// A PPO learner killed outright mid-run is resumed by its launcher from its last
/// finished round with the model's whole saved state (both networks and their Adam
/// moments, the running observation moments, the reward scaler, the RNG): every round is
/// logged once and the run finishes by itself with the unfaulted run's policy, byte for
/// byte.
#[test]
fn a_killed_ppo_learner_is_resumed_and_trains_the_same_policy() {
    let out = scratch("ppo-killed");
    let _logs = LogsOnPanic(vec![out.clone()]);
    let text = std::fs::read_to_string(repo().join("tests/configs/e2e-ppo.toml"))
        .unwrap()
        .replace("rounds = 40", "rounds = 10");
    assert!(
        text.contains("rounds = 10"),
        "tests/configs/e2e-ppo.toml changed shape"
    );
    let config = out.join("ppo-10.toml");
    std::fs::write(&config, text).unwrap();
    let config = config.to_str().unwrap();
    run_ok(config, &out, &["--name", "clean"]);
    let dir = out.join("killed");
    kill_learner_mid_run(run(config, &out, &["--name", "killed"]), &dir, "round  3");
    assert_eq!(rounds_logged(&dir), (0..=10).collect::<Vec<_>>());
    let (last, clean) = (last_round(&dir), last_round(&out.join("clean")));
    assert_eq!(last.resumes, 1, "{last:?}");
    assert_eq!(last.env_steps, 10 * 40 * 50, "{last:?}");
    assert_eq!(
        last.eval.return_mean.to_bits(),
        clean.eval.return_mean.to_bits(),
        "{last:?} vs {clean:?}"
    );
    assert_eq!(
        std::fs::read(out.join("clean/policy.safetensors")).unwrap(),
        std::fs::read(dir.join("policy.safetensors")).unwrap(),
        "the resumed PPO run's policy differs from the clean run's"
    );
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    let _ = std::fs::remove_dir_all(&out);
}

/// Every env draws its episodes into a GIF: one frame per state (the reset state and the
/// state after each step), or every k-th and each episode's last with `--frame-skip k`,
/// counted against the steps `--trace` writes for the same episode.
#[test]
fn every_env_renders_a_gif_with_a_frame_per_state() {
    let out = scratch("gifs");
    let skip = 7;
    for entry in imitate_envs::REGISTRY {
        let id = entry.id;
        let expert = repo().join(format!("assets/experts/{id}.safetensors"));
        let (gif, trace) = (out.join(format!("{id}.gif")), out.join(format!("{id}.csv")));
        let mut cmd = imitate();
        cmd.arg("eval");
        if expert.exists() {
            cmd.arg(&expert);
        } else {
            cmd.args(["--expert", id]);
        }
        let o = cmd
            .args(["--episodes", "1", "--envs", "1", "--gif-episodes", "1"])
            .args(["--frame-skip", &skip.to_string(), "--trace"])
            .arg(&trace)
            .arg("--gif")
            .arg(&gif)
            .output()
            .unwrap();
        assert!(o.status.success(), "{id}: {}", text(&o));
        let steps = std::fs::read_to_string(&trace).unwrap().lines().count() - 1;
        let expected = steps / skip + 1 + usize::from(steps % skip != 0);
        let frames = gif_frames(&gif);
        assert_eq!(
            frames.len(),
            expected,
            "{id}: {steps} steps, every {skip}th state"
        );
        assert!(
            frames.iter().all(|&(w, h)| w == 400 && h >= 64),
            "{id}: {frames:?}"
        );
    }
    // `imitate render`: every state of two reacher episodes (50 steps each).
    let gif = out.join("reacher.gif");
    let o = imitate()
        .args([
            "render",
            "--expert",
            "reacher",
            "--episodes",
            "2",
            "--width",
            "128",
            "--out",
        ])
        .arg(&gif)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("(102 frames)"), "{}", text(&o));
    assert_eq!(gif_frames(&gif), vec![(128, 128); 102]);
    fails_with(
        &["render", "--expert", "reacher", "--out", "/tmp/x.png"],
        "written as a .gif file",
    );
    fails_with(
        &["render", "--expert", "reacher", "--frame-skip", "0"],
        "--frame-skip must be at least 1",
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// A two-value, one-seed sweep runs both runs end to end and writes a CSV row per run
/// and a chart; run again it keeps what finished and redoes only what is missing; a bad
/// `--set` or `--metric` is refused before anything starts, naming it.
#[test]
fn a_sweep_runs_its_grid_and_goes_on_where_it_stopped() {
    let out = scratch("sweep");
    let cfg = out.join("tiny.toml");
    std::fs::write(
        &cfg,
        "[run]\nname = \"tiny\"\nactors = 1\n[env]\nid = \"reacher\"\n[algorithm]\nkind = \"dagger\"\n\
         rounds = 1\nexpert_episodes = 4\nepisodes_per_round = 4\n[train]\nsteps_per_round = 50\n\
         [eval]\nepisodes = 4\n",
    )
    .unwrap();
    let folder = out.join("lr");
    let sweep = |extra: &[&str]| {
        imitate()
            .arg("sweep")
            .arg(&cfg)
            .args(["--set", "train.lr=1e-3,3e-3", "--seeds", "5", "--out"])
            .arg(&folder)
            .args(extra)
            .output()
            .unwrap()
    };
    let o = sweep(&[]);
    assert!(o.status.success(), "{}", text(&o));
    let csv = std::fs::read_to_string(folder.join("sweep.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 3, "{csv}");
    assert_eq!(&rows[0][..4], ["train.lr", "seed", "run", "round"], "{csv}");
    assert_eq!(&rows[1][..3], ["1e-3", "5", "train.lr_1e-3-s5"], "{csv}");
    assert_eq!(&rows[2][..3], ["3e-3", "5", "train.lr_3e-3-s5"], "{csv}");
    assert!(
        rows[1..].iter().all(|r| r[3] == "1"),
        "both runs reached round 1: {csv}"
    );
    for r in &rows[1..] {
        let run = folder.join("runs").join(r[2]);
        let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
        let lr = config
            .lines()
            .find_map(|l| l.strip_prefix("lr = "))
            .and_then(|v| v.trim().parse::<f64>().ok());
        assert_eq!(lr, r[0].parse::<f64>().ok(), "{config}");
        assert!(config.contains("seed = 5"), "{config}");
        assert_eq!(last_round(&run).round, 1);
    }
    let (w, h, pixels) = png_pixels(&folder.join("sweep.png"));
    assert_eq!((w, h), (800, 400));
    assert!(colour_count(&pixels, imitate_viz::chart::colour(0)) > 20);
    // Interrupted after its first run: the second run's folder is gone. Again, the sweep
    // keeps the first and runs only the second.
    std::fs::remove_dir_all(folder.join("runs/train.lr_3e-3-s5")).unwrap();
    let o = sweep(&[]);
    assert!(o.status.success(), "{}", text(&o));
    let said = text(&o);
    assert!(said.contains("1 run(s) finished before: kept"), "{said}");
    assert!(said.contains("[2/2] train.lr=3e-3 seed 5"), "{said}");
    // The same rows, but for the second run's wall time: its data depend on its seed only.
    let without_time = |text: &str| {
        let wall = rows[0].iter().position(|c| *c == "wall_seconds").unwrap();
        text.lines()
            .map(|l| {
                let mut f: Vec<&str> = l.split(',').collect();
                f.remove(wall);
                f.join(",")
            })
            .collect::<Vec<_>>()
    };
    let again = std::fs::read_to_string(folder.join("sweep.csv")).unwrap();
    assert_eq!(without_time(&again), without_time(&csv));
    // Bad input is refused before a folder is made.
    let other = out.join("bad");
    let refused = |set: &str, extra: &[&str], needles: &[&str]| {
        let o = imitate()
            .arg("sweep")
            .arg(&cfg)
            .args(["--set", set, "--out"])
            .arg(&other)
            .args(extra)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{set}: {}", text(&o));
        for n in needles {
            assert!(text(&o).contains(n), "{set}: no `{n}` in {}", text(&o));
        }
        assert!(!other.exists(), "{set}: the sweep made its folder");
    };
    refused(
        "train.lrr=1e-3",
        &[],
        &["train.lrr", "unknown field `lrr`", "`lr`", "`batch_size`"],
    );
    refused("train.lr=fast", &[], &["train.lr=fast", "invalid type"]);
    refused("trian.lr=1", &[], &["unknown field `trian`", "`train`"]);
    refused(
        "train.lr=1e-3",
        &["--metric", "sucess"],
        &["--metric sucess", "success_rate"],
    );
    refused("run.seed=1,2", &[], &["--seeds"]);
    // Another sweep into the same folder is refused, naming why.
    let o = imitate()
        .arg("sweep")
        .arg(&cfg)
        .args(["--set", "train.lr=1e-2", "--out"])
        .arg(&folder)
        .output()
        .unwrap();
    assert!(
        !o.status.success() && text(&o).contains("holds another sweep"),
        "{}",
        text(&o)
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// Checks that the finished run in `dir` (of `rounds_config(rounds)`) has the one-host
/// run's dataset byte for byte, every row it produced stored; its last round.
fn has_one_hosts_data(dir: &Path, rounds: u32) -> RoundRecord {
    let one_host = clean_run(rounds);
    let (last, one) = (last_round(dir), last_round(&one_host));
    assert_eq!(last.rows.stored, one.rows.stored);
    assert_eq!(last.rows.produced, last.rows.stored, "{last:?}");
    assert!(
        dataset_files(&one_host) == dataset_files(dir),
        "the dataset of {} depends on which host ran a block",
        dir.display()
    );
    last
}

/// A free TCP port on loopback (the OS's choice; released for the test to listen on).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A fresh secret in `dir/key`, made by `imitate secret` as a user would.
fn secret_file(dir: &Path) -> String {
    let key = dir.join("key");
    let o = imitate().arg("secret").arg(&key).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    key.to_str().unwrap().to_owned()
}

/// `imitate join ENDPOINT --actors 1 --secret-file KEY --out OUT EXTRA...`, waiting for
/// the run to listen; its stderr goes to `OUT.N.err` beside `OUT` (shown by
/// [`LogsOnPanic`] when the test fails).
fn join(endpoint: &str, key: &str, out: &Path, extra: &[&str]) -> Child {
    let err = (0..)
        .map(|n| out.with_extension(format!("{n}.err")))
        .find(|p| !p.exists())
        .unwrap();
    let err = std::fs::File::create(err).unwrap();
    imitate()
        .args(["join", endpoint, "--actors", "1", "--wait", "60"])
        .args(["--secret-file", key, "--out"])
        .arg(out)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(err)
        .spawn()
        .unwrap()
}

/// On a failing test, prints the last lines of every `.log` and `.err` file under its
/// roots (the roles' logs, a joined host's stderr): what a hang was waiting for.
struct LogsOnPanic(Vec<PathBuf>);

impl Drop for LogsOnPanic {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            return;
        }
        let mut stack = self.0.clone();
        while let Some(p) = stack.pop() {
            if p.is_dir() {
                if let Ok(rd) = std::fs::read_dir(&p) {
                    stack.extend(rd.filter_map(|e| e.ok()).map(|e| e.path()));
                }
            } else if p.extension().is_some_and(|x| x == "log" || x == "err") {
                let text = std::fs::read_to_string(&p).unwrap_or_default();
                let lines: Vec<&str> = text.lines().collect();
                eprintln!("--- {} (last 40 lines)", p.display());
                for l in &lines[lines.len().saturating_sub(40)..] {
                    eprintln!("{l}");
                }
            }
        }
    }
}

/// Two "hosts" on one machine: the run with one actor and a bridge on loopback, and
/// `imitate join` with another actor in a namespace of its own. The joined host is killed
/// outright mid-run (its bridge with it) and another joins: the run goes on with what it
/// has, finishes with exact row accounting, and its dataset is byte for byte that of the
/// same run on one host.
#[test]
fn a_run_across_two_hosts_gives_one_hosts_data_and_survives_losing_one() {
    let out = scratch("bridge");
    let _logs = LogsOnPanic(vec![out.clone()]);
    let config = rounds_config(&out, RUN_ROUNDS);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let key = secret_file(&out);
    let mut a = run(
        &config,
        &out,
        &[
            "--name",
            "two-hosts",
            "--actors",
            "1",
            "--listen",
            &endpoint,
            "--secret-file",
            &key,
        ],
    );
    let rx = lines(&mut a);
    let b_out = out.join("b");
    let mut b = join(&endpoint, &key, &b_out, &[]);
    let rx_b = lines(&mut b);
    wait_for_line(
        &rx_b,
        "joined run two-hosts as host 1",
        Duration::from_secs(90),
    );
    wait_for_line(&rx_b, "first rows sent to the run", Duration::from_secs(60));
    wait_for_line(&rx, "host 1 (", Duration::from_secs(30));
    // Host B goes away at once: its bridge with it (its actor follows by parent-death).
    kill(b.id() as i32, "-KILL");
    let _ = b.wait();
    let mut b2 = join(&endpoint, &key, &b_out, &[]);
    let rx_b2 = lines(&mut b2);
    wait_for_line(&rx_b2, "as host 2", Duration::from_secs(60));
    wait_for_line(&rx, ") lost: nothing heard", Duration::from_secs(30));
    let status = wait_with_deadline(&mut a, Duration::from_secs(240));
    let mut stderr = String::new();
    std::io::Read::read_to_string(a.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{status}: {stderr}");
    let status_b2 = wait_with_deadline(&mut b2, Duration::from_secs(60));
    let b2_said: Vec<String> = rx_b2.try_iter().collect();
    assert!(status_b2.success(), "{status_b2}: {b2_said:?}");
    assert!(
        b2_said.iter().any(|l| l.contains("the run finished")),
        "{b2_said:?}"
    );
    let dir = out.join("two-hosts");
    let last = has_one_hosts_data(&dir, RUN_ROUNDS);
    assert!(
        last.peers_left >= 1,
        "the lost host's actor went unnoticed: {last:?}"
    );
    let learner_log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    assert!(learner_log.contains("actor-32 joined"), "{learner_log}");
    assert!(learner_log.contains("actor-33 joined"), "{learner_log}");
    // The same, structured, in events.jsonl: both joined, and the lost host's actor went.
    let events = std::fs::read_to_string(dir.join("events.jsonl")).unwrap();
    let peer = |name: &str, change: &str| {
        events.lines().any(|l| {
            let e: serde_json::Value = serde_json::from_str(l).unwrap();
            e["event"] == "peer" && e["name"] == name && e["change"] == change
        })
    };
    assert!(
        peer("actor-32", "joined") && peer("actor-33", "joined"),
        "{events}"
    );
    assert!(
        peer("actor-32", "died") || peer("actor-32", "left"),
        "{events}"
    );
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    // The killed host's namespace is left to `imitate clean` (or the next run's sweep);
    // the host that stayed cleaned up after itself.
    let joined: Vec<PathBuf> = std::fs::read_dir(&b_out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(joined.len(), 2, "{joined:?}");
    // The host that stayed wrote what it gave the run to its events.jsonl.
    let summaries: Vec<serde_json::Value> = joined
        .iter()
        .filter_map(|d| std::fs::read_to_string(d.join("events.jsonl")).ok())
        .flat_map(|t| {
            t.lines()
                .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                .collect::<Vec<_>>()
        })
        .filter(|e| e["event"] == "host_summary")
        .collect();
    assert!(
        summaries
            .iter()
            .any(|e| e["rows_up"].as_u64().is_some_and(|r| r > 0)),
        "{summaries:?}"
    );
    for d in &joined {
        let gone = pids_with(&["actor", d.to_str().unwrap()]);
        assert!(
            gone.is_empty(),
            "actors of {} still run: {gone:?}",
            d.display()
        );
        clean_ok(d);
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// A joined host whose run's bridge goes away mid-run (killed outright: the launcher
/// starts a new one, which does not know the host) stops its roles and exits saying why,
/// instead of waiting on them; the run goes on with its own actor. The hosts speak TLS
/// with certificates of `imitate certs`, and both log at `RUST_LOG=trace`: the secret's
/// text is in no file of either run directory, which are owner-only.
#[test]
fn a_joined_host_that_loses_its_run_stops_its_roles() {
    use std::os::unix::fs::PermissionsExt;
    let out = scratch("bridge-lost");
    let _logs = LogsOnPanic(vec![out.clone()]);
    let config = rounds_config(&out, RUN_ROUNDS);
    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let key = secret_file(&out);
    let secret = std::fs::read_to_string(&key).unwrap().trim().to_owned();
    let certs = out.join("certs");
    let o = imitate()
        .arg("certs")
        .arg(&certs)
        .args(["--host", "127.0.0.1", "--host", "b"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let tls = |host: &str| imitate_bridge::Tls::of_host(&certs, host).unwrap().flags();
    let args = ["--name", "lost", "--actors", "1", "--listen", &endpoint];
    let mut a = imitate()
        .args(["run", &config, "--out"])
        .arg(&out)
        .args(args)
        .args(["--secret-file", &key])
        .args(tls("127.0.0.1"))
        .env("RUST_LOG", "trace")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let rx = lines(&mut a);
    let b_out = out.join("b");
    let mut b = {
        let mut cmd = imitate();
        cmd.args(["join", &endpoint, "--actors", "1", "--wait", "60"])
            .args(["--secret-file", &key])
            .args(tls("b"))
            .arg("--out")
            .arg(&b_out)
            .env("RUST_LOG", "trace")
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(b_out.with_extension("0.err")).unwrap());
        cmd.spawn().unwrap()
    };
    let rx_b = lines(&mut b);
    wait_for_line(&rx_b, "first rows sent to the run", Duration::from_secs(90));
    let dir = out.join("lost");
    kill(role_pid("bridge --listen", &dir), "-KILL");
    let status = wait_with_deadline(&mut b, Duration::from_secs(30));
    assert!(!status.success(), "{status}");
    let said = std::fs::read_to_string(b_out.with_extension("0.err")).unwrap();
    assert!(said.contains("this host's roles stop"), "{said}");
    let b_dir = b_out.to_str().unwrap();
    assert!(
        pids_with(&["actor", b_dir]).is_empty(),
        "the joined host's actor runs on"
    );
    // The run itself is still going: a round after the loss, then it is stopped.
    wait_for_line(&rx, "round ", Duration::from_secs(60));
    kill(a.id() as i32, "-INT");
    wait_with_deadline(&mut a, Duration::from_secs(60));
    // Review finding 4: zenoh logs its config (the password in it) at debug.
    let joined = b_out.join("lost-joined");
    for run_dir in [&dir, &joined] {
        let mode = std::fs::metadata(run_dir).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o700, "{}", run_dir.display());
    }
    // A line of host B's private key, as well.
    let private = std::fs::read_to_string(certs.join("b.key")).unwrap();
    let private = private.lines().nth(1).unwrap().to_owned();
    let mut stack = vec![dir.clone(), b_out.clone()];
    let mut logged = 0;
    while let Some(p) = stack.pop() {
        if p.is_dir() {
            stack.extend(std::fs::read_dir(&p).unwrap().map(|e| e.unwrap().path()));
        } else {
            let bytes = std::fs::read(&p).unwrap();
            logged += bytes.len();
            for needle in [&secret, &private] {
                let found = bytes.windows(needle.len()).any(|w| w == needle.as_bytes());
                assert!(!found, "the secret or a private key is in {}", p.display());
            }
        }
    }
    let bridge_log = std::fs::read_to_string(dir.join("logs/bridge.log")).unwrap();
    // RUST_LOG took effect (nothing of ours logs at trace; debug lines show it).
    assert!(
        bridge_log.contains("DEBUG"),
        "not logged past info: {bridge_log}"
    );
    assert!(logged > 10_000, "{logged} bytes in the run directories");
    let _ = std::fs::remove_dir_all(&out);
}

/// A host that cannot prove the run's secret, or whose config gives another schema, is
/// refused, and both sides say why; listening needs a secret (on loopback too) of at
/// least 32 characters in an owner-only file.
#[test]
fn hosts_without_the_secret_or_with_another_schema_are_refused() {
    use std::os::unix::fs::PermissionsExt;
    use std::os::unix::process::CommandExt;
    let out = scratch("bridge-refusals");
    let config = long_config(&out);
    for endpoint in ["tcp/0.0.0.0:7447", "tcp/127.0.0.1:7447"] {
        let args = [
            "run",
            &config,
            "--listen",
            endpoint,
            "--out",
            "/nonexistent",
        ];
        fails_with(&args, "--secret-file");
    }
    let key = secret_file(&out);
    let weak = out.join("weak");
    std::fs::write(&weak, "correct horse\n").unwrap();
    std::fs::set_permissions(&weak, std::fs::Permissions::from_mode(0o600)).unwrap();
    let shared = out.join("shared");
    std::fs::copy(&key, &shared).unwrap();
    std::fs::set_permissions(&shared, std::fs::Permissions::from_mode(0o644)).unwrap();
    for (file, why) in [
        (&weak, "fewer than 32"),
        (&shared, "readable by other users"),
    ] {
        let file = file.to_str().unwrap();
        let args = [
            "run",
            &config,
            "--listen",
            "tcp/127.0.0.1:7447",
            "--secret-file",
            file,
        ];
        fails_with(&args, why);
    }
    let wrong = out.join("wrong");
    let o = imitate().arg("secret").arg(&wrong).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    fails_with(&["secret", wrong.to_str().unwrap()], "File exists");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut a = imitate()
        .args([
            "run",
            &config,
            "--actors",
            "1",
            "--listen",
            &endpoint,
            "--secret-file",
        ])
        .arg(&key)
        .arg("--out")
        .arg(&out)
        .process_group(0)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let rx = lines(&mut a);
    wait_for_line(&rx, "round  0", Duration::from_secs(60));
    let b_out = out.join("b");
    let refused = |extra: &[&str], needle: &str| {
        let o = imitate()
            .args(["join", &endpoint, "--out"])
            .arg(&b_out)
            .args(extra)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{extra:?} joined: {}", text(&o));
        assert!(text(&o).contains(needle), "{extra:?}: {}", text(&o));
    };
    refused(&[], "joining needs the run's secret");
    refused(&["--secret-file", wrong.to_str().unwrap()], "cannot join");
    let pusher = repo().join("configs/pusher-dagger.toml");
    refused(
        &["--secret-file", &key, "--config", pusher.to_str().unwrap()],
        &format!(
            "the host has: protocol={} env=pusher",
            imitate_protocol::PROTOCOL_VERSION
        ),
    );
    let said = wait_for_line(&rx, "refused host", Duration::from_secs(10));
    assert!(said.contains("schema differs"), "{said}");
    assert!(
        !b_out.exists() || std::fs::read_dir(&b_out).unwrap().next().is_none(),
        "a refused host left a run directory"
    );
    kill(-(a.id() as i32), "-INT");
    let status = wait_with_deadline(&mut a, Duration::from_secs(30));
    assert_eq!(status.code(), Some(130), "{status}");
    let dir = out.join("reacher-dagger");
    let bridge_log = std::fs::read_to_string(dir.join("logs/bridge.log")).unwrap();
    assert!(bridge_log.contains("Invalid password"), "{bridge_log}");
    assert!(bridge_log.contains("env=pusher"), "{bridge_log}");
    assert!(
        !dir.join("bridge.users").exists(),
        "the secret's file stayed"
    );
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    let _ = std::fs::remove_dir_all(&out);
}
