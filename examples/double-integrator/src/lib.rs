//! A 2-D double integrator: a point mass pushed by a bounded force toward a goal, and a
//! PD controller as its oracle expert. Nothing here is part of imitate: it implements
//! [`imitate_envs::Env`] and [`imitate_expert::Oracle`] and registers both at run time
//! ([`register`]), as any crate with its own env would.

use imitate_envs::scene::palette;
use imitate_envs::{
    BlockedReport, Env, EnvEntry, EnvError, EnvSpec, Scene, Shape, StepInfo, StepOutcome,
    SuccessRule,
};
use imitate_expert::Oracle;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The env's id in configs (`[env] id = "double-integrator"`).
pub const ID: &str = "double-integrator";
/// Seconds per step.
const DT: f32 = 0.05;
/// Acceleration per unit of action (m/s^2).
const GAIN: f32 = 2.0;
/// Steps per episode (5 s).
const MAX_STEPS: u32 = 100;
/// Observation: position (2), velocity (2), goal (2).
const OBS_DIM: usize = 6;
const ACT_DIM: usize = 2;

/// What the env is, for every role and `imitate envs`.
pub fn spec() -> EnvSpec {
    EnvSpec {
        id: ID,
        obs_dim: OBS_DIM,
        act_dim: ACT_DIM,
        action_low: vec![-1.0; ACT_DIM],
        action_high: vec![1.0; ACT_DIM],
        step_dt: DT,
        frame_skip: 1,
        max_episode_steps: MAX_STEPS,
        success_radius: 0.05,
        loose_success_radius: 0.1,
        success: SuccessRule::FinalDistance,
        reference: "a textbook double integrator (no simulator): x'' = 2 a, |a_i| <= 1",
        reward: "-|p - g| - 0.01 |a|^2 per step",
        observation: "position x, y; velocity x, y; goal x, y",
        blocked: BlockedReport {
            label: "blocked",
            meaning: "never: there are no obstacles",
            always: false,
        },
    }
}

/// The point mass, its goal and its step count.
pub struct DoubleIntegrator {
    spec: EnvSpec,
    p: [f32; 2],
    v: [f32; 2],
    goal: [f32; 2],
    steps: u32,
    running: bool,
    clipped: [f32; ACT_DIM],
}

impl Default for DoubleIntegrator {
    fn default() -> Self {
        Self {
            spec: spec(),
            p: [0.0; 2],
            v: [0.0; 2],
            goal: [0.0; 2],
            steps: 0,
            running: false,
            clipped: [0.0; ACT_DIM],
        }
    }
}

impl DoubleIntegrator {
    fn observe(&self, obs: &mut [f32]) {
        obs[..6].copy_from_slice(&[
            self.p[0],
            self.p[1],
            self.v[0],
            self.v[1],
            self.goal[0],
            self.goal[1],
        ]);
    }

    fn distance(&self) -> f32 {
        (self.p[0] - self.goal[0]).hypot(self.p[1] - self.goal[1])
    }
}

impl Env for DoubleIntegrator {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// A start anywhere in the 2 m square at rest, a goal in the middle 1 m square: the
    /// seed alone decides both.
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.p = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        self.v = [0.0; 2];
        self.goal = [rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5)];
        self.steps = 0;
        self.running = true;
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        let clipped = imitate_envs::clip_action(&self.spec, action, &mut self.clipped)?;
        if !self.running {
            return Err(EnvError::NotRunning { env: ID });
        }
        for ((v, p), a) in self.v.iter_mut().zip(&mut self.p).zip(self.clipped) {
            *v += GAIN * a * DT;
            *p += *v * DT;
        }
        self.steps += 1;
        self.observe(obs);
        imitate_envs::ensure_finite(&obs[..OBS_DIM], ID, self.steps)?;
        let truncated = self.steps >= MAX_STEPS;
        self.running = !truncated;
        let distance = self.distance();
        Ok(StepOutcome {
            reward: -distance - 0.01 * (action[0] * action[0] + action[1] * action[1]),
            terminated: false,
            truncated,
            info: StepInfo {
                distance,
                success: self.spec.is_success(distance),
                clipped,
                blocked: false,
            },
        })
    }

    /// The goal with its success ring, and the mass (the effector, whose path GIFs trace).
    fn scene(&self) -> Scene {
        let mut s = Scene::new([-1.6, -1.6, 1.6, 1.6]);
        s.push(Shape::success_ring(
            self.goal,
            self.spec.success_radius,
            0.01,
        ));
        s.push(Shape::disk(self.goal, 0.02, palette::GOAL));
        s.push(Shape::disk(self.p, 0.06, palette::EFFECTOR));
        s.effector = Some(self.p);
        s
    }
}

/// A critically damped PD controller (natural frequency 3 rad/s) toward the goal, its
/// force clipped to the bounds: it ends every episode within a centimetre of the goal.
#[derive(Debug, Default, Clone, Copy)]
pub struct PdOracle;

impl Oracle for PdOracle {
    fn act(&self, obs: &[f32], _episode: u64, action: &mut [f32]) {
        let (kp, kd) = (9.0 / GAIN, 6.0 / GAIN);
        for (i, a) in action.iter_mut().enumerate().take(2) {
            *a = (kp * (obs[4 + i] - obs[i]) - kd * obs[2 + i]).clamp(-1.0, 1.0);
        }
    }
}

/// Registers the env and its oracle in this process (every role of a run calls it first,
/// being this binary too).
pub fn register() -> Result<(), Box<dyn std::error::Error>> {
    imitate_envs::register(EnvEntry {
        id: ID,
        make: || Box::new(DoubleIntegrator::default()),
        spec,
    })?;
    imitate_expert::register_oracle(ID, || Box::new(PdOracle))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_oracle_ends_every_episode_at_its_goal() {
        let mut env = DoubleIntegrator::default();
        let mut obs = [0.0; OBS_DIM];
        let mut a = [0.0; ACT_DIM];
        for seed in 0..50 {
            env.reset(seed, &mut obs);
            let mut out = StepOutcome::default();
            while !out.done() {
                PdOracle.act(&obs, seed, &mut a);
                out = env.step(&a, &mut obs).unwrap();
            }
            assert!(out.info.success, "seed {seed}: {}", out.info.distance);
        }
    }

    #[test]
    fn a_seed_fixes_the_episode_and_bad_actions_are_refused() {
        let (mut a, mut b) = (DoubleIntegrator::default(), DoubleIntegrator::default());
        let (mut oa, mut ob) = ([0.0; OBS_DIM], [0.0; OBS_DIM]);
        a.reset(7, &mut oa);
        b.reset(7, &mut ob);
        assert_eq!(oa, ob);
        a.reset(8, &mut ob);
        assert_ne!(oa, ob);
        let e = b.step(&[f32::NAN, 0.0], &mut ob).unwrap_err();
        assert!(matches!(e, EnvError::NonFiniteAction { .. }), "{e}");
        let e = b.step(&[0.0], &mut ob).unwrap_err();
        assert!(matches!(e, EnvError::ActionDim { .. }), "{e}");
    }
}
