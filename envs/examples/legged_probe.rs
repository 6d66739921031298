//! Probe: how each legged env behaves under zero, random and bang-bang actions, and how
//! fast it steps. `cargo run --release -p imitate-envs --example legged_probe`
use imitate_envs::locomotion::Legged;
use imitate_envs::{Env, cheetah, hopper, walker};
use rand::{Rng, SeedableRng};
use std::time::Instant;

fn main() {
    let only = std::env::args().nth(1);
    for task in [&hopper::TASK, &walker::TASK, &cheetah::TASK] {
        if only.as_deref().is_some_and(|id| id != task.id) {
            continue;
        }
        let mut env = Legged::new(task);
        zero_actions(&mut env);
        for mode in ["random", "bang"] {
            driven(&mut env, mode);
        }
    }
}

/// The reset state, then the state at a few steps under zero actions.
fn zero_actions(env: &mut Legged) {
    let spec = env.spec().clone();
    let mut obs = vec![0.0; spec.obs_dim];
    env.reset(0, &mut obs);
    println!("== {} reset qpos {:?}", spec.id, env.state().0);
    let zero = vec![0.0; spec.act_dim];
    let mut ret = 0.0;
    for t in 1..=400 {
        let out = env.step(&zero, &mut obs).unwrap();
        ret += out.reward;
        if [1, 10, 50, 100, 200, 400].contains(&t) || out.done() {
            let (q, _) = env.state();
            println!(
                "  zero t {t:>3} qpos {:?} low {:.4} gap {:.2e} ret {ret:.2} done {}",
                q.iter()
                    .map(|x| (x * 1000.0).round() / 1000.0)
                    .collect::<Vec<_>>(),
                env.robot().map_or(f32::NAN, |r| r.lowest_point()),
                env.robot().map_or(f32::NAN, |r| r.joint_gap()),
                out.done()
            );
        }
        if out.done() {
            break;
        }
    }
}

/// 20,000 steps of random (`mode = "random"`) or bang-bang actions (full torque, its
/// sign flipped every 10 steps): the rate, episodes, errors, largest state and joint gap.
fn driven(env: &mut Legged, mode: &str) {
    let spec = env.spec().clone();
    let mut obs = vec![0.0; spec.obs_dim];
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let mut a = vec![0.0; spec.act_dim];
    let (mut episodes, mut maxabs, mut gap, mut lens) = (0, 0.0f32, 0.0f32, 0u64);
    let mut errors = 0;
    let mut seed = 0;
    env.reset(seed, &mut obs);
    let t0 = Instant::now();
    let n = 20_000;
    for t in 0..n {
        for x in a.iter_mut() {
            *x = match mode {
                "random" => rng.random_range(-1.0..1.0),
                _ if (t / 10) % 2 == 0 => 1.0,
                _ => -1.0,
            };
        }
        match env.step(&a, &mut obs) {
            Ok(out) => {
                lens += 1;
                let (q, qd) = env.state();
                maxabs = q
                    .iter()
                    .skip(1)
                    .chain(qd)
                    .fold(maxabs, |m, x| m.max(x.abs()));
                if let Some(r) = env.robot() {
                    gap = gap.max(r.joint_gap());
                }
                if out.done() {
                    episodes += 1;
                    seed += 1;
                    env.reset(seed, &mut obs);
                }
            }
            Err(e) => {
                errors += 1;
                eprintln!("  {mode} error {e}");
                seed += 1;
                env.reset(seed, &mut obs);
            }
        }
    }
    let s = t0.elapsed().as_secs_f64();
    println!(
        "  {mode:>6}: {:.0} steps/s, {episodes} episodes (mean len {:.0}), {errors} errors, max |state| {maxabs:.1}, max gap {gap:.2e}",
        n as f64 / s,
        lens as f64 / episodes.max(1) as f64
    );
}
