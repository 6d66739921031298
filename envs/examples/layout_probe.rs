//! Probe: env steps/s of the legged robots under other rapier step layouts.
use imitate_envs::locomotion::{Model, Robot, Task};
use imitate_envs::{cheetah, hopper, walker};
use rand::{Rng, SeedableRng};
use std::time::Instant;

fn run(name: &str, task: &'static Task, model: &'static Model) {
    let (q, qd) = task.reset_state(0);
    let mut robot = Robot::new(model, &q, &qd);
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let mut a = vec![0.0; model.act_dim()];
    let n = 10_000;
    let t0 = Instant::now();
    let (mut maxq, mut gap, mut low, mut high) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
    let mut qpos = vec![0.0; model.nq()];
    let mut qvel = vec![0.0; model.nq()];
    for t in 0..n {
        for x in a.iter_mut() {
            *x = if t % 2000 < 1000 {
                rng.random_range(-1.0..1.0)
            } else if (t / 7) % 2 == 0 {
                1.0
            } else {
                -1.0
            };
        }
        robot.step(&a);
        robot.state(&mut qpos, &mut qvel);
        maxq = qpos[2..]
            .iter()
            .chain(&qvel)
            .fold(maxq, |m, x| m.max(x.abs()));
        gap = gap.max(robot.joint_gap());
        low = low.min(robot.lowest_point());
        high = high.max(qpos[1]);
    }
    let s = t0.elapsed().as_secs_f64();
    let (q, qd) = task.reset_state(0);
    let mut still = Robot::new(model, &q, &qd);
    for _ in 0..200 {
        still.step(&vec![0.0; model.act_dim()]);
    }
    still.state(&mut qpos, &mut qvel);
    println!(
        "{name:<28} {:>7.0} steps/s  max|q,qd| {maxq:6.1}  gap {gap:.1e}  lowest {low:.4}  max z {high:.2}  rest z {:.4} blew {}",
        n as f64 / s,
        qpos[1],
        robot.blew_up()
    );
}

fn variant(
    task: &'static Task,
    dt: f32,
    steps: u32,
    sub: usize,
    pred: f32,
) -> (&'static Task, &'static Model) {
    let m: &'static Model = Box::leak(Box::new(Model {
        physics_dt: dt,
        physics_steps: steps,
        substeps: sub,
        prediction_distance: pred,
        ..*task.model
    }));
    let t: &'static Task = Box::leak(Box::new(Task { model: m, ..*task }));
    (t, m)
}

/// `layout_probe [ENV]`: each env as shipped, then under other step layouts (rapier dt x
/// steps per env step, substeps, contact prediction distance).
fn main() {
    let only = std::env::args().nth(1);
    for task in [&hopper::TASK, &walker::TASK, &cheetah::TASK] {
        if only.as_deref().is_some_and(|id| id != task.id) {
            continue;
        }
        run(&format!("{} as shipped", task.id), task, task.model);
        let layouts = [
            (5u32, 1usize, 0.1f32),
            (1, 5, 0.02),
            (1, 5, 0.1),
            (1, 5, 0.3),
            (1, 4, 0.3),
            (2, 2, 0.1),
            (2, 2, 0.3),
            (1, 3, 0.3),
        ];
        for (steps, sub, pred) in layouts {
            let h = task.model.step_dt() / steps as f32;
            let (t, m) = variant(task, h, steps, sub, pred);
            run(
                &format!("{} dt {h:.4} x{steps} sub {sub} pred {pred}", task.id),
                t,
                m,
            );
        }
    }
}
