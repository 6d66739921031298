//! The `faults` and `labellers` groups: how long a killed actor or labeller costs a real run, and labelling with several labellers.

use super::*;

/// A reacher DAgger run of `actors` actors and `episodes` episodes a round (1M rows at
/// 20000), with `fault` run on a thread of its own while it goes (given the launcher's
/// pid and the run directory); its rounds.
pub(crate) fn fault_run(
    settings: &Settings,
    name: &str,
    actors: usize,
    episodes: u32,
    rounds: u32,
    fault: impl FnOnce(u32, &Path, &std::sync::atomic::AtomicBool) + Send,
) -> anyhow::Result<Vec<RoundRecord>> {
    let cfg = format!(
        "[run]\nname = \"{name}\"\nactors = {actors}\n[env]\nid = \"reacher\"\n\
         [algorithm]\nkind = \"dagger\"\nrounds = {rounds}\nexpert_episodes = {episodes}\n\
         episodes_per_round = {episodes}\n[train]\nsteps_per_round = 50\n[eval]\nepisodes = 10\n"
    );
    let dir = settings.out.join(format!("faults-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, cfg)?;
    let mut child = SelfExe::current()?
        .command()
        .arg("run")
        .arg(&path)
        .args(["--name", "bench", "--out"])
        .arg(&dir)
        .stdout(Stdio::null())
        .spawn()?;
    let (pid, run_dir) = (child.id(), dir.join("bench"));
    let done = std::sync::atomic::AtomicBool::new(false);
    let status = std::thread::scope(|s| {
        s.spawn(|| fault(pid, &run_dir, &done));
        let status = child.wait();
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        status
    })?;
    anyhow::ensure!(status.success(), "the fault run {name} failed ({status})");
    imitate_learner::log::read(&run_dir.join("log.csv"))
        .with_context(|| format!("cannot read {}", run_dir.join("log.csv").display()))
}

/// A real run with 3 actors whose actor-2 is stopped (SIGSTOP) for 1 s every 3 s: its
/// rounds and the stops made.
fn straggler_run(
    settings: &Settings,
    episodes: u32,
    rounds: u32,
) -> anyhow::Result<(Vec<RoundRecord>, u32)> {
    use std::sync::atomic::{AtomicBool, Ordering};
    let stops = std::sync::Mutex::new(0u32);
    let straggler = fault_run(
        settings,
        "straggler",
        3,
        episodes,
        rounds,
        |pid, _, done| {
            let wait = |d: Duration, done: &AtomicBool| {
                let until = Instant::now() + d;
                while Instant::now() < until && !done.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(10));
                }
            };
            wait(Duration::from_millis(500), done);
            while !done.load(Ordering::Relaxed) {
                if let Some(p) = role_pid(pid, "actor-2") {
                    // SAFETY: kill(2) on a child of the run we started.
                    unsafe { libc::kill(p as libc::pid_t, libc::SIGSTOP) };
                    *stops.lock().unwrap_or_else(|e| e.into_inner()) += 1;
                    wait(Duration::from_secs(1), done);
                    unsafe { libc::kill(p as libc::pid_t, libc::SIGCONT) };
                }
                wait(Duration::from_secs(2), done);
            }
        },
    )?;
    let stops = *stops.lock().unwrap_or_else(|e| e.into_inner());
    Ok((straggler, stops))
}

/// Straggler tolerance and replacement time through real runs (issue 14's figures): a
/// round with one of three actors stopped for 1 s every 3 s, against two healthy actors
/// alone (the healthy share of the work); and an actor killed outright, timed to its
/// replacement's first claim (the launcher's back-off of 0.5 s included).
pub(crate) fn fault_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (episodes, rounds) = settings.pick((600, 2), (4000, 2), (20000, 5));
    let median_collect =
        |rs: &[RoundRecord]| median(rs.iter().map(|r| r.collect_seconds).collect());
    let healthy = fault_run(settings, "healthy", 2, episodes, rounds, |_, _, _| {})?;
    let three = fault_run(settings, "healthy-3", 3, episodes, rounds, |_, _, _| {})?;
    let (straggler, stops) = straggler_run(settings, episodes, rounds)?;
    let (h, st) = (median_collect(&healthy), median_collect(&straggler));
    let worst = straggler
        .iter()
        .map(|r| r.collect_seconds)
        .fold(0.0, f64::max);
    // One block: its episodes run as one wave of an actor's slots (50 steps each).
    let block = h * 2.0 * imitate_config::ActorSection::default().block(episodes, 3) as f64
        / (episodes as f64 / imitate_config::ActorSection::default().envs_per_actor as f64)
            .max(1.0);
    figs.push(Figure::new(
        "faults",
        format!("real run, 2 healthy actors: collect seconds a round (reacher DAgger, {episodes} episodes; median round)"),
        "s",
        h,
    ));
    let t3 = median_collect(&three);
    figs.push(Figure::new(
        "faults",
        "real run, 3 healthy actors: collect seconds a round (the same work; on 2 cores a third actor adds contention, not speed)",
        "s",
        t3,
    ));
    figs.push(
        Figure::new(
            "faults",
            format!("real run, 3 actors, actor-2 stopped 1 s every 3 s ({stops} stops): collect seconds a round (median; worst {worst:.2} s; {:.2}x the 3 healthy actors' median)", worst / t3),
            "s",
            st,
        )
        .against(h, "2 healthy actors (their share of the work)", h / st)
        .goal(format!("<= healthy share + one block ({:.2} s)", h + block), worst <= h + block),
    );
    replaced_figures(settings, episodes, figs)
}

/// A real run whose actor-1 is killed -9 1.5 s in: how long until the learner notices,
/// and until its replacement's first claim.
fn replaced_figures(
    settings: &Settings,
    episodes: u32,
    figs: &mut Vec<Figure>,
) -> anyhow::Result<()> {
    use std::sync::atomic::Ordering;
    let killed = std::sync::Mutex::new(None::<f64>);
    let replaced = fault_run(settings, "replaced", 2, episodes, 1, |pid, _, done| {
        std::thread::sleep(Duration::from_millis(1500));
        if let (Some(p), false) = (role_pid(pid, "actor-1"), done.load(Ordering::Relaxed)) {
            *killed.lock().unwrap_or_else(|e| e.into_inner()) = Some(unix_now());
            // SAFETY: kill(2) on a child of the run we started.
            unsafe { libc::kill(p as libc::pid_t, libc::SIGKILL) };
        }
    })?;
    let left = replaced.last().map_or(0, |r| r.peers_left);
    let events = run_events(&settings.out.join("faults-replaced/bench")).unwrap_or_default();
    let at = |change: &str, after: f64| peer_event(&events, "actor-1", change, after).map(|e| e.0);
    let killed = killed.into_inner().unwrap_or_else(|e| e.into_inner());
    let (noticed, joined) = match killed {
        Some(k) => (at("died", k).map(|t| t - k), at("joined", k).map(|t| t - k)),
        None => (None, None),
    };
    figs.push(Figure::new(
        "faults",
        format!(
            "real run: actor killed (kill -9) to the learner noticing its node gone ({left} peer(s) left)"
        ),
        "s",
        noticed.unwrap_or(f64::NAN),
    ));
    figs.push(Figure::new(
        "faults",
        "real run: actor killed to its replacement's first claim (0.5 s back-off, process start, connect)",
        "s",
        joined.unwrap_or(f64::NAN),
    ));
    Ok(())
}

/// Several labellers (`expert.processes`) where the expert is a network: hopper DAgger
/// labelled by the shipped PPO expert (embedded), 2 actors, M = 1 and 2 labellers, real
/// runs; collect rows/s of the DAgger rounds (median) and each role's CPU seconds, which
/// say whether labelling was the bottleneck.
pub(crate) fn labeller_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (episodes, rounds) = settings.pick((16, 2), (32, 2), (256, 4));
    let mut rates = Vec::new();
    for m in [1usize, 2] {
        let dir = settings.out.join(format!("labellers-{m}"));
        std::fs::create_dir_all(&dir)?;
        let expert = dir.join("hopper.safetensors");
        std::fs::write(
            &expert,
            include_bytes!("../../assets/experts/hopper.safetensors"),
        )?;
        let cfg = format!(
            "[run]\nname = \"bench-labellers\"\nactors = 2\n[env]\nid = \"hopper\"\n\
             [expert]\nkind = \"policy\"\ncheckpoint = \"{}\"\nprocesses = {m}\n\
             [algorithm]\nkind = \"dagger\"\nrounds = {rounds}\nexpert_episodes = 16\n\
             episodes_per_round = {episodes}\n[train]\nsteps_per_round = 50\n[eval]\nepisodes = 4\n",
            expert.display()
        );
        let path = dir.join("bench-labellers.toml");
        std::fs::write(&path, cfg)?;
        let (records, _, cpu) = run_and_watch(&path, &dir, true)?;
        let rate = median_collect_rate(&records)?;
        let roles = cpu_list(&cpu);
        note!(
            "labellers: M = {m}: {rate:.0} rows/s; CPU seconds: {}",
            roles.join(", ")
        );
        rates.push((m, rate, roles));
    }
    let one = rates[0].1;
    for (m, rate, roles) in rates {
        let fig = Figure::new(
            "labellers",
            format!(
                "real run, M = {m} labeller(s): collect rows/s (hopper DAgger labelled by the PPO expert network, 2 actors, {episodes} episodes a round; median round)"
            ),
            "rows/s",
            rate,
        );
        figs.push(if m == 1 {
            fig
        } else {
            fig.against(one, "M = 1, same run settings", rate / one)
        });
        figs.push(Figure::new(
            "labellers",
            format!("  CPU seconds per role at M = {m}: {}", roles.join(", ")),
            "",
            f64::NAN,
        ));
    }
    Ok(())
}
