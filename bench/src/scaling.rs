//! The `scaling` group: real runs' collection rate and CPU per role as actors are added.

use super::*;

/// Weight-broadcast latency inside a real `imitate run` (reacher DAgger, `actors` actor
/// processes, the real expert and learner, short rounds so there are many broadcasts):
/// each round's `broadcast_us` (the learner's publish to the slowest actor holding the
/// weights, on the host's monotonic clock) from log.csv. Returns the rounds measured and
/// their p50 and p99.
pub(crate) fn run_broadcast(
    settings: &Settings,
    actors: usize,
) -> anyhow::Result<(usize, f64, f64)> {
    let rounds = settings.pick(10, 40, 400);
    let cfg = format!(
        "[run]\nname = \"bench-broadcast\"\nactors = {actors}\n[env]\nid = \"reacher\"\n\
         [algorithm]\nkind = \"dagger\"\nrounds = {rounds}\nexpert_episodes = 16\n\
         episodes_per_round = 16\n[train]\nsteps_per_round = 100\nkeep_checkpoints = 2\n\
         [eval]\nepisodes = 8\n"
    );
    let dir = settings.out.join(format!("broadcast-{actors}"));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("bench-broadcast.toml");
    std::fs::write(&path, cfg)?;
    let (records, _, _) = run_and_watch(&path, &dir, false)?;
    let lat: Vec<f64> = records.iter().map(|w| w.record.broadcast_us).collect();
    anyhow::ensure!(
        lat.iter().all(|us| us.is_finite()),
        "a round of the broadcast run has no broadcast latency from every actor"
    );
    Ok((lat.len(), percentile(&lat, 0.5), percentile(&lat, 0.99)))
}

/// Collect-phase rows/s of a real `imitate run` (reacher DAgger, the real expert and
/// learner, rounds of `episodes` episodes) with `actors` actors: the median over its
/// DAgger rounds of rows stored in the round / the round's collect time (log.csv), and the
/// CPU seconds each role process used (sampled from /proc while it ran).
pub(crate) fn run_scaling(
    settings: &Settings,
    actors: usize,
    episodes: u32,
    rounds: u32,
) -> anyhow::Result<(f64, std::collections::BTreeMap<String, f64>)> {
    let cfg = format!(
        "[run]\nname = \"bench-scaling\"\nactors = {actors}\n[env]\nid = \"reacher\"\n\
         [algorithm]\nkind = \"dagger\"\nrounds = {rounds}\nexpert_episodes = 200\n\
         episodes_per_round = {episodes}\n[train]\nsteps_per_round = 50\n[eval]\nepisodes = 10\n"
    );
    let dir = settings.out.join(format!("scaling-{actors}"));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("bench-scaling.toml");
    std::fs::write(&path, cfg)?;
    let (records, _, cpu) = run_and_watch(&path, &dir, true)?;
    Ok((median_collect_rate(&records)?, cpu))
}

/// The median over a watched run's DAgger rounds of the rows each added over its
/// collection time.
pub(crate) fn median_collect_rate(records: &[Watched]) -> anyhow::Result<f64> {
    let rates: Vec<f64> = records
        .windows(2)
        .map(|w| (w[1].samples - w[0].samples) as f64 / w[1].collect_seconds.max(1e-9))
        .collect();
    anyhow::ensure!(
        !rates.is_empty(),
        "the benchmark run logged no DAgger round"
    );
    Ok(median(rates))
}

/// `role seconds` for each role's CPU seconds.
pub(crate) fn cpu_list(cpu: &std::collections::BTreeMap<String, f64>) -> Vec<String> {
    cpu.iter().map(|(k, v)| format!("{k} {v:.2}")).collect()
}

/// Actor scaling through the real system: N = 1, 2, 4, 8 actors in real runs.
pub(crate) fn scaling_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (episodes, rounds) = settings.pick((100, 2), (400, 2), (3000, 6));
    let mut rates = Vec::new();
    for n in [1usize, 2, 4, 8] {
        let (rate, cpu) = run_scaling(settings, n, episodes, rounds)?;
        let roles = cpu_list(&cpu);
        note!(
            "scaling: N = {n}: {rate:.0} rows/s; CPU seconds per role: {}",
            roles.join(", ")
        );
        rates.push((n, rate, roles));
    }
    let one = rates[0].1;
    let two = rates[1].1;
    for (n, rate, roles) in &rates {
        let fig = Figure::new(
            "scaling",
            format!(
                "real run, N = {n} actor(s): collect rows/s (reacher DAgger, {episodes} episodes a round, real expert and learner; median round)"
            ),
            "rows/s",
            *rate,
        );
        figs.push(match n {
            1 => fig,
            2 => fig
                .against(one, "N = 1, same run settings", rate / one)
                .goal(">= 1.8x N = 1", *rate >= 1.8 * one),
            _ => fig
                .against(two, "N = 2", rate / two)
                .goal("no worse than N = 2 (>= 0.95x)", *rate >= 0.95 * two),
        });
        if *n == 2 {
            figs.push(Figure::new(
                "scaling",
                format!("  CPU seconds per role at N = 2: {}", roles.join(", ")),
                "",
                f64::NAN,
            ));
        }
    }
    Ok(())
}
