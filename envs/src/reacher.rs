//! `reacher`: a planar two-link arm must put its fingertip on a target.
//!
//! Spec (after Gymnasium's Reacher, rebuilt on rapier2d):
//!
//! - **Arm**: base fixed at the origin, link 1 of length 0.1 m, link 2 of length 0.11 m,
//!   both uniform rods of 1 kg, revolute joints without limits, no gravity (seen from above),
//!   no collisions between links. Viscous joint damping 0.02 and 0.003 N·m·s/rad.
//! - **Action** (2): joint torques in [-1, 1]^2, scaled by the gears 4.0 and 0.6 N·m.
//!   Out-of-bound actions are clipped and counted in `info.clipped`; NaN is an error.
//! - **Time**: physics dt 0.01 s, frame skip 2, so one step is 0.02 s; episodes are
//!   truncated after 50 steps (1 s) and never terminate early.
//! - **Observation** (10): cos q1, cos q2, sin q1, sin q2, target x, target y, q1', q2',
//!   fingertip x - target x, fingertip y - target y.
//! - **Reset**: q1, q2 ~ U(-0.1, 0.1), joint velocities ~ U(-0.005, 0.005); the target is
//!   uniform in the disk of radius 0.2 around the base.
//! - **Reward**: -|fingertip - target| - |action|^2 per step.
//! - **Success**: fingertip within 0.02 m of the target at the end of the episode
//!   (evaluation also reports the looser 0.1 m rule).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;

use crate::{Env, EnvError, EnvSpec, StepInfo, StepOutcome, clip_action, ensure_finite};

pub const ID: &str = "reacher";
pub const LINK1: f32 = 0.1;
pub const LINK2: f32 = 0.11;
pub const MASS1: f32 = 1.0;
pub const MASS2: f32 = 1.0;
pub const GEAR: [f32; 2] = [4.0, 0.6];
pub const DAMPING: [f32; 2] = [0.02, 0.003];
pub const PHYSICS_DT: f32 = 0.01;
pub const FRAME_SKIP: u32 = 2;
pub const MAX_STEPS: u32 = 50;
pub const TARGET_RADIUS: f32 = 0.2;
pub const SUCCESS_RADIUS: f32 = 0.02;
pub const OBS_DIM: usize = 10;
pub const ACT_DIM: usize = 2;

pub fn spec() -> EnvSpec {
    EnvSpec {
        id: ID,
        obs_dim: OBS_DIM,
        act_dim: ACT_DIM,
        action_low: vec![-1.0; ACT_DIM],
        action_high: vec![1.0; ACT_DIM],
        step_dt: PHYSICS_DT * FRAME_SKIP as f32,
        frame_skip: FRAME_SKIP,
        max_episode_steps: MAX_STEPS,
        success_radius: SUCCESS_RADIUS,
        loose_success_radius: 0.1,
        reward: "-|fingertip - target| - |action|^2 per step",
        blocked: crate::BlockedReport {
            label: "ended blocked",
            meaning: "never: the arm has no obstacle",
            always: false,
        },
        observation: "cos q1, cos q2, sin q1, sin q2, target x, target y, q1', q2', \
                      fingertip - target (x, y)",
    }
}

/// Joint-space state, used to place the bodies at reset.
#[derive(Debug, Clone, Copy)]
struct JointState {
    q: [f32; 2],
    qd: [f32; 2],
}

struct Arm {
    world: PhysicsWorld,
    link1: RigidBodyHandle,
    link2: RigidBodyHandle,
}

fn perp(v: Vector) -> Vector {
    Vector::new(-v.y, v.x)
}

impl Arm {
    /// Builds a fresh world in the given joint state. A fresh world per episode keeps no
    /// solver warm-start from the previous one, so a seed alone fixes the trajectory.
    fn new(s: JointState) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = PHYSICS_DT;
        world.integration_parameters.length_unit = 0.1;
        world.integration_parameters.num_solver_iterations = 1;
        let a1 = s.q[0];
        let a2 = s.q[0] + s.q[1];
        let w1 = s.qd[0];
        let w2 = s.qd[0] + s.qd[1];
        let dir1 = Vector::new(a1.cos(), a1.sin());
        let dir2 = Vector::new(a2.cos(), a2.sin());
        let elbow = dir1 * LINK1;
        // rapier's linear velocity is that of the centre of mass.
        let v_com1 = perp(dir1 * (LINK1 / 2.0)) * w1;
        let v_elbow = perp(elbow) * w1;
        let v_com2 = v_elbow + perp(dir2 * (LINK2 / 2.0)) * w2;

        let base = world.insert_body(RigidBodyBuilder::fixed());
        let rod = |mass: f32, len: f32| {
            MassProperties::new(Vector::new(len / 2.0, 0.0), mass, mass * len * len / 12.0)
        };
        let link1 = world.insert_body(
            RigidBodyBuilder::dynamic()
                .translation(Vector::ZERO)
                .rotation(a1)
                .linvel(v_com1)
                .angvel(w1)
                .additional_mass_properties(rod(MASS1, LINK1))
                .can_sleep(false),
        );
        let link2 = world.insert_body(
            RigidBodyBuilder::dynamic()
                .translation(elbow)
                .rotation(a2)
                .linvel(v_com2)
                .angvel(w2)
                .additional_mass_properties(rod(MASS2, LINK2))
                .can_sleep(false),
        );
        // Reduced-coordinate (multibody) joints: the links can never drift apart, which
        // impulse joints did by up to a millimetre under full torque. The chain is fixed
        // and acyclic, so insertion cannot fail.
        world.insert_multibody_joint(
            base,
            link1,
            RevoluteJointBuilder::new()
                .local_anchor1(Vector::ZERO)
                .local_anchor2(Vector::ZERO)
                .contacts_enabled(false),
        );
        world.insert_multibody_joint(
            link1,
            link2,
            RevoluteJointBuilder::new()
                .local_anchor1(Vector::new(LINK1, 0.0))
                .local_anchor2(Vector::ZERO)
                .contacts_enabled(false),
        );
        Self {
            world,
            link1,
            link2,
        }
    }

    fn joint_state(&self) -> JointState {
        let b1 = &self.world.bodies[self.link1];
        let b2 = &self.world.bodies[self.link2];
        let a1 = b1.rotation().angle();
        let a2 = b2.rotation().angle();
        let q2 = wrap_angle(a2 - a1);
        JointState {
            q: [a1, q2],
            qd: [b1.angvel(), b2.angvel() - b1.angvel()],
        }
    }

    fn fingertip(&self) -> Vector {
        self.world.bodies[self.link2]
            .position()
            .transform_point(Vector::new(LINK2, 0.0))
    }

    /// One physics step with joint torques `tau` (N·m) plus joint damping.
    fn physics_step(&mut self, tau: [f32; 2]) {
        let s = self.joint_state();
        let t1 = tau[0] - DAMPING[0] * s.qd[0];
        let t2 = tau[1] - DAMPING[1] * s.qd[1];
        // A joint torque acts on the child link and, opposite, on the parent.
        let b1 = &mut self.world.bodies[self.link1];
        b1.reset_torques(false);
        b1.add_torque(t1 - t2, false);
        let b2 = &mut self.world.bodies[self.link2];
        b2.reset_torques(false);
        b2.add_torque(t2, false);
        self.world.step();
    }
}

/// Wraps an angle into (-pi, pi].
pub fn wrap_angle(a: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    let r = (a + PI).rem_euclid(TAU) - PI;
    if r <= -PI { r + TAU } else { r }
}

/// The reacher env; see the module docs for its spec.
pub struct Reacher {
    spec: EnvSpec,
    arm: Option<Arm>,
    target: Vector,
    steps: u32,
    clipped: [f32; ACT_DIM],
}

impl Default for Reacher {
    fn default() -> Self {
        Self::new()
    }
}

impl Reacher {
    pub fn new() -> Self {
        Self {
            spec: spec(),
            arm: None,
            target: Vector::ZERO,
            steps: 0,
            clipped: [0.0; ACT_DIM],
        }
    }

    fn observe(&self, arm: &Arm, obs: &mut [f32]) -> f32 {
        let s = arm.joint_state();
        let tip = arm.fingertip();
        let d = tip - self.target;
        obs[..OBS_DIM].copy_from_slice(&[
            s.q[0].cos(),
            s.q[1].cos(),
            s.q[0].sin(),
            s.q[1].sin(),
            self.target.x,
            self.target.y,
            s.qd[0],
            s.qd[1],
            d.x,
            d.y,
        ]);
        d.length()
    }
}

impl Env for Reacher {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut u = |lo: f32, hi: f32| rng.random_range(lo..hi);
        let state = JointState {
            q: [u(-0.1, 0.1), u(-0.1, 0.1)],
            qd: [u(-0.005, 0.005), u(-0.005, 0.005)],
        };
        self.target = loop {
            let t = Vector::new(
                u(-TARGET_RADIUS, TARGET_RADIUS),
                u(-TARGET_RADIUS, TARGET_RADIUS),
            );
            if t.length() < TARGET_RADIUS {
                break t;
            }
        };
        let arm = Arm::new(state);
        self.observe(&arm, obs);
        self.arm = Some(arm);
        self.steps = 0;
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        let clipped = clip_action(&self.spec, action, &mut self.clipped)?;
        let a = self.clipped;
        let Some(mut arm) = self.arm.take() else {
            return Err(EnvError::NotRunning { env: ID });
        };
        for _ in 0..FRAME_SKIP {
            arm.physics_step([a[0] * GEAR[0], a[1] * GEAR[1]]);
        }
        self.steps += 1;
        let distance = self.observe(&arm, obs);
        ensure_finite(&obs[..OBS_DIM], ID, self.steps)?;
        let truncated = self.steps >= MAX_STEPS;
        if !truncated {
            self.arm = Some(arm);
        }
        Ok(StepOutcome {
            reward: -distance - (a[0] * a[0] + a[1] * a[1]),
            terminated: false,
            truncated,
            info: StepInfo {
                distance,
                success: distance < SUCCESS_RADIUS,
                clipped,
                blocked: false,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(seed: u64, actions: impl Fn(u32) -> [f32; 2]) -> Vec<f32> {
        let mut env = Reacher::new();
        let mut obs = [0.0; OBS_DIM];
        env.reset(seed, &mut obs);
        let mut trace = obs.to_vec();
        for t in 0..MAX_STEPS {
            let out = env.step(&actions(t), &mut obs).unwrap();
            trace.extend_from_slice(&obs);
            trace.push(out.reward);
            assert_eq!(out.truncated, t + 1 == MAX_STEPS);
        }
        trace
    }

    #[test]
    fn same_seed_same_trajectory() {
        let policy = |t: u32| [((t as f32) * 0.3).sin(), ((t as f32) * 0.7).cos()];
        let a = rollout(7, policy);
        let b = rollout(7, policy);
        let c = rollout(8, policy);
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn episode_ends_after_the_limit() {
        let mut env = Reacher::new();
        let mut obs = [0.0; OBS_DIM];
        env.reset(1, &mut obs);
        for _ in 0..MAX_STEPS {
            env.step(&[0.0, 0.0], &mut obs).unwrap();
        }
        assert_eq!(
            env.step(&[0.0, 0.0], &mut obs),
            Err(EnvError::NotRunning { env: ID })
        );
    }

    #[test]
    fn joints_hold_together_and_observation_is_consistent() {
        let mut env = Reacher::new();
        let mut obs = [0.0; OBS_DIM];
        env.reset(3, &mut obs);
        for t in 0..MAX_STEPS {
            let sign = if t % 10 < 5 { 1.0 } else { -1.0 };
            env.step(&[sign, -sign], &mut obs).unwrap();
            // Forward kinematics from the observed angles must land on the observed fingertip.
            let (q1, q2) = (obs[2].atan2(obs[0]), obs[3].atan2(obs[1]));
            let fk = Vector::new(
                LINK1 * q1.cos() + LINK2 * (q1 + q2).cos(),
                LINK1 * q1.sin() + LINK2 * (q1 + q2).sin(),
            );
            let tip = Vector::new(obs[8] + obs[4], obs[9] + obs[5]);
            assert!(
                (fk - tip).length() < 1e-5,
                "step {t}: joint drift {}",
                (fk - tip).length()
            );
        }
    }

    #[test]
    fn reset_follows_the_spec() {
        let mut env = Reacher::new();
        let mut obs = [0.0; OBS_DIM];
        let mut moving = 0;
        for seed in 0..50 {
            env.reset(seed, &mut obs);
            let (q1, q2) = (obs[2].atan2(obs[0]), obs[3].atan2(obs[1]));
            assert!(q1.abs() <= 0.1 && q2.abs() <= 0.1, "q = ({q1}, {q2})");
            assert!(obs[6].abs() <= 0.005 && obs[7].abs() <= 0.005);
            moving += (obs[6] != 0.0) as u32;
            assert!(obs[4].hypot(obs[5]) < TARGET_RADIUS);
        }
        assert!(moving > 40, "initial joint velocities are not applied");
    }

    #[test]
    fn wrap_angle_range() {
        for a in [-10.0f32, -3.2, 0.0, 3.2, 10.0] {
            let w = wrap_angle(a);
            assert!(w > -std::f32::consts::PI - 1e-6 && w <= std::f32::consts::PI + 1e-6);
            let turns = (a - w) / std::f32::consts::TAU;
            assert!((turns - turns.round()).abs() < 1e-4);
        }
    }
}
