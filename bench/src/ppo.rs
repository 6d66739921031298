//! The `ppo` group: real PPO runs at 1 and more actors.

use super::*;

/// PPO from scratch on reacher (the shipped `configs/reacher-ppo.toml`, embedded; fewer
/// updates with `--quick`) through real `imitate run`s with N = 1 and 2 actors: env steps
/// over the whole command's wall time (launcher, process start, every rollout, update,
/// broadcast and evaluation, teardown), and the rollout phase alone (median round).
/// Returns `(end-to-end steps/s, rollout-phase steps/s, last eval return)`.
pub(crate) fn ppo_run(settings: &Settings, actors: usize) -> anyhow::Result<(f64, f64, f64)> {
    let out = settings.out.join(format!("ppo-{actors}"));
    std::fs::create_dir_all(&out)?;
    let rounds = settings.pick(6, 20, 150);
    let text = include_str!("../../configs/reacher-ppo.toml")
        .replace("actors = 2 ", &format!("actors = {actors} "))
        .replace("rounds = 150 ", &format!("rounds = {rounds} "));
    anyhow::ensure!(
        text.contains(&format!("rounds = {rounds} ")),
        "configs/reacher-ppo.toml changed shape"
    );
    let config = out.join("reacher-ppo.toml");
    std::fs::write(&config, text)?;
    let (rounds, total, _) = run_and_watch(&config, &out, false)?;
    let last = rounds.last().context("no round logged")?;
    anyhow::ensure!(
        last.env_steps > 0,
        "the PPO benchmark run took no env steps"
    );
    let rollout = median(
        rounds
            .iter()
            .skip(1)
            .map(|r| r.samples as f64 / r.collect_seconds.max(1e-9))
            .collect(),
    );
    Ok((
        last.env_steps as f64 / total,
        rollout,
        last.eval.return_mean,
    ))
}

pub(crate) fn ppo_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let (one, one_rollout, _) = ppo_run(settings, 1)?;
    let (two, two_rollout, ret) = ppo_run(settings, 2)?;
    let peers = settings.peers();
    let fig = Figure::new(
        "ppo",
        format!(
            "PPO reacher from scratch, N = 2: env steps/s of the whole `imitate run` (2000-step rollouts, 10 x 32 minibatches, eval every update; final return {ret:.2})"
        ),
        "steps/s",
        two,
    );
    figs.push(
        match peers.and_then(|p| p.get("sb3.ppo.reacher_v5.steps_per_s")) {
            Some(sb3) => fig
                .against(
                    sb3,
                    "Stable-Baselines3 PPO defaults, Reacher-v5, one env, CPU, measured now",
                    two / sb3,
                )
                .goal(">= 20x SB3", two >= 20.0 * sb3),
            None => fig.quoted(
                1_400.0,
                "Stable-Baselines3 PPO defaults on Reacher-v5, one env, CPU, this machine",
            ),
        },
    );
    figs.push(Figure::new(
        "ppo",
        "PPO reacher from scratch, N = 1: env steps/s of the whole `imitate run`",
        "steps/s",
        one,
    ));
    figs.push(
        Figure::new(
            "ppo",
            "PPO end to end, N = 2 over N = 1 (the update runs in the learner between rollouts)",
            "x",
            two / one,
        )
        .goal(">= 1.7x", two >= 1.7 * one),
    );
    figs.push(
        Figure::new(
            "ppo",
            "PPO rollout phase alone, N = 2: env steps/s (median round)",
            "steps/s",
            two_rollout,
        )
        .against(
            one_rollout,
            "N = 1, rollout phase",
            two_rollout / one_rollout,
        ),
    );
    Ok(())
}
