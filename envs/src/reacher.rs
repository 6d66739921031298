//! `reacher`: a planar two-link arm must put its fingertip on a target.
//!
//! Spec (after Gymnasium's Reacher-v5, rebuilt on rapier2d):
//!
//! - **Arm**: base fixed at the origin, link 1 of length 0.1 m, link 2 of length 0.11 m,
//!   both uniform rods of 1 kg, no gravity (seen from above), no collisions between links.
//!   Reduced-coordinate (multibody) revolute joints: the shoulder turns freely, the elbow
//!   is limited to q2 in [-3.0, 3.0] rad (as Reacher-v5's `joint1`). Viscous joint damping
//!   0.02 and 0.003 N·m·s/rad, applied by rapier's multibody solver (its default damping of
//!   0.1 per joint is replaced), and nothing else.
//! - **Action** (2): joint torques in [-1, 1]^2, scaled by the gears 4.0 and 0.6 N·m.
//!   Out-of-bound actions are clipped for the physics and counted in `info.clipped`; NaN
//!   is an error.
//! - **Time**: physics dt 0.01 s, frame skip 2, so one step is 0.02 s; episodes are
//!   truncated after 50 steps (1 s) and never terminate early.
//! - **Observation** (10): cos q1, cos q2, sin q1, sin q2, target x, target y, q1', q2',
//!   fingertip x - target x, fingertip y - target y.
//! - **Reset**: q1, q2 ~ U(-0.1, 0.1), joint velocities ~ U(-0.005, 0.005), set as the
//!   multibody's joint coordinates and rates (the physics starts from exactly the state
//!   the first observation shows); the target is uniform in the disk of radius 0.2 around
//!   the base.
//! - **Reward**: -|fingertip - target| - |action|^2 per step, the distance after the step
//!   and the control cost on the action as given (unclipped), as Reacher-v5 computes them.
//! - **Success**: fingertip within 0.02 m (distance <= 0.02) of the target at the end of the
//!   episode (evaluation also reports the looser 0.1 m rule). Reacher-v5 has no success
//!   rule; this one is the course's (CSE 579).
//! - **Differences from Reacher-v5** (also in `imitate envs`): masses (1 kg rods, not
//!   capsules of density 1000), gears (4.0, 0.6 instead of 200), damping (0.02, 0.003
//!   instead of 1, and no armature), rapier's semi-implicit integrator instead of RK4.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;

use crate::scene::{self, Scene, palette};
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
/// Range of the elbow joint (Reacher-v5's `joint1`): q2 in [-3.0, 3.0] rad.
pub const Q2_LIMIT: f32 = 3.0;
pub const ACT_DIM: usize = 2;
/// What [`Env::scene`] shows: the full reach (0.21 m) and every target (within 0.2 m, with
/// its success ring) with a margin.
pub const VIEW: [f32; 4] = [-0.25, -0.25, 0.25, 0.25];
/// Drawn link width (Reacher-v5's capsules have radius 0.01).
const LINK_WIDTH: f32 = 0.02;
const JOINT_RADIUS: f32 = 0.012;
/// Drawn target disk (Reacher-v5's target sphere has radius 0.009).
const TARGET_DOT: f32 = 0.009;
const TIP_RADIUS: f32 = 0.006;
const RING_WIDTH: f32 = 0.003;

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
        success: crate::SuccessRule::FinalDistance,
        reference: "Gymnasium Reacher-v5 on rapier2d: the same observation, reward (control \
                    cost on the action as given), reset, elbow limit, step and horizon; other \
                    masses (1 kg rods), gears (4.0, 0.6), damping (0.02, 0.003) and no armature, \
                    a semi-implicit integrator instead of RK4, and a success rule (Reacher-v5 has \
                    none)",
        reward: "-|fingertip - target| - |action|^2 per step (the action as given, unclipped)",
        blocked: crate::BlockedReport {
            label: "ended blocked",
            meaning: "never: the arm has no obstacle",
            always: false,
        },
        observation: "cos q1, cos q2, sin q1, sin q2, target x, target y, q1', q2', \
                      fingertip - target (x, y)",
    }
}

/// Joint-space state: angles (q1 absolute, q2 relative to link 1) and their rates.
#[derive(Debug, Clone, Copy, PartialEq)]
struct JointState {
    q: [f32; 2],
    qd: [f32; 2],
}

/// The arm's rapier world. The joints are reduced-coordinate (multibody) joints, so the
/// links can never drift apart (impulse joints did by up to a millimetre under full
/// torque); the multibody's generalized coordinates and velocities are the state.
struct Arm {
    world: PhysicsWorld,
    link1: RigidBodyHandle,
    link2: RigidBodyHandle,
    /// A joint of the arm's multibody (which holds both).
    elbow: MultibodyJointHandle,
}

impl Arm {
    /// Builds a fresh world in joint state `s`. A fresh world per episode keeps no solver
    /// warm-start from the previous one, so a seed alone fixes the trajectory.
    fn new(s: JointState) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = PHYSICS_DT;
        world.integration_parameters.length_unit = 0.1;
        world.integration_parameters.num_solver_iterations = 1;
        let base = world.insert_body(RigidBodyBuilder::fixed());
        let rod = |mass: f32, len: f32| {
            MassProperties::new(Vector::new(len / 2.0, 0.0), mass, mass * len * len / 12.0)
        };
        // The bodies' poses here do not matter: forward kinematics below places them.
        let link = |mass, len| {
            RigidBodyBuilder::dynamic()
                .additional_mass_properties(rod(mass, len))
                .can_sleep(false)
        };
        let link1 = world.insert_body(link(MASS1, LINK1));
        let link2 = world.insert_body(link(MASS2, LINK2));
        let shoulder = RevoluteJointBuilder::new()
            .local_anchor1(Vector::ZERO)
            .local_anchor2(Vector::ZERO)
            .contacts_enabled(false);
        let elbow = RevoluteJointBuilder::new()
            .local_anchor1(Vector::new(LINK1, 0.0))
            .local_anchor2(Vector::ZERO)
            .limits([-Q2_LIMIT, Q2_LIMIT])
            .contacts_enabled(false);
        // The chain is fixed and acyclic, so insertion cannot fail.
        world.insert_multibody_joint(base, link1, shoulder);
        let elbow = world
            .insert_multibody_joint(link1, link2, elbow)
            .unwrap_or_else(|| unreachable!("a two-joint chain is a valid multibody"));
        let mut arm = Self {
            world,
            link1,
            link2,
            elbow,
        };
        let PhysicsWorld {
            bodies,
            multibody_joints,
            ..
        } = &mut arm.world;
        let (mb, _) = multibody_joints
            .get_mut(elbow)
            .unwrap_or_else(|| unreachable!("the joint was just inserted"));
        // The multibody takes its root (the fixed base) as fixed on its first forward
        // kinematics; from then on its generalized coordinates are (q1, q2).
        mb.forward_kinematics(bodies, false);
        assert_eq!(mb.ndofs(), 2, "the arm has two joint coordinates");
        // A new multibody joint starts at angle 0 and rate 0, and rapier places the links
        // from the joint coordinates: the state goes into the coordinates, then forward
        // kinematics moves the bodies there.
        mb.apply_displacements(&s.q);
        mb.generalized_velocity_mut().copy_from_slice(&s.qd);
        // rapier gives every angular multibody joint a damping of 0.1 by default; the
        // spec's viscous damping replaces it (applied implicitly by the solver).
        mb.damping_mut().copy_from_slice(&DAMPING);
        mb.forward_kinematics(bodies, false);
        mb.update_rigid_bodies(bodies, true);
        arm
    }

    /// The joint coordinates and rates, from the multibody itself.
    fn joint_state(&self) -> JointState {
        let (mb, _) = self
            .world
            .multibody_joints
            .get(self.elbow)
            .unwrap_or_else(|| unreachable!("the arm's joints are never removed"));
        let angle = |link: usize| mb.link(link).map_or(0.0, |l| l.joint.coords()[2]);
        let v = mb.generalized_velocity();
        JointState {
            q: [wrap_angle(angle(1)), angle(2)],
            qd: [v[0], v[1]],
        }
    }

    /// Each link's two ends in world coordinates, from its body pose: link 1 from the
    /// shoulder to the elbow, link 2 from the elbow to the fingertip.
    fn link_ends(&self) -> [[Vector; 2]; 2] {
        let p1 = self.world.bodies[self.link1].position();
        let p2 = self.world.bodies[self.link2].position();
        [
            [p1.translation, p1.transform_point(Vector::new(LINK1, 0.0))],
            [p2.translation, self.fingertip()],
        ]
    }

    fn fingertip(&self) -> Vector {
        self.world.bodies[self.link2]
            .position()
            .transform_point(Vector::new(LINK2, 0.0))
    }

    /// One physics step with joint torques `tau` (N·m); the solver applies the damping.
    fn physics_step(&mut self, tau: [f32; 2]) {
        let (link1, _) =
            self.world
                .multibody_joints
                .get(self.elbow)
                .map_or((None, None), |(mb, _)| {
                    (
                        mb.link(1).map(|l| l.rigid_body_handle()),
                        mb.link(2).map(|l| l.rigid_body_handle()),
                    )
                });
        // A joint torque acts on the child link and, opposite, on the parent.
        if let Some(h) = link1 {
            let b1 = &mut self.world.bodies[h];
            b1.reset_torques(false);
            b1.add_torque(tau[0] - tau[1], false);
        }
        let b2 = &mut self.world.bodies[self.link2];
        b2.reset_torques(false);
        b2.add_torque(tau[1], false);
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
    /// The arm of the last episode, kept after it ends so [`Env::scene`] shows its end.
    arm: Option<Arm>,
    /// An episode is under way (`step` may be called).
    running: bool,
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
            running: false,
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

impl Reacher {
    /// Starts an episode from joint state `state` (the target already set).
    fn start(&mut self, state: JointState, obs: &mut [f32]) {
        let arm = Arm::new(state);
        self.observe(&arm, obs);
        self.arm = Some(arm);
        self.running = true;
        self.steps = 0;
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
        self.start(state, obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        let clipped = clip_action(&self.spec, action, &mut self.clipped)?;
        let a = self.clipped;
        let Some(mut arm) = self.arm.take_if(|_| self.running) else {
            return Err(EnvError::NotRunning { env: ID });
        };
        for _ in 0..FRAME_SKIP {
            arm.physics_step([a[0] * GEAR[0], a[1] * GEAR[1]]);
        }
        self.steps += 1;
        let distance = self.observe(&arm, obs);
        ensure_finite(&obs[..OBS_DIM], ID, self.steps)?;
        let truncated = self.steps >= MAX_STEPS;
        self.running = !truncated;
        self.arm = Some(arm);
        Ok(StepOutcome {
            // The control cost is on the action as given (Gymnasium's Reacher-v5 does the
            // same); the physics gets it clipped.
            reward: -distance - (action[0] * action[0] + action[1] * action[1]),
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

    /// The target (a dot and the success ring), both links from their body poses, the
    /// base and elbow joints, and the fingertip (the effector). Before the first reset:
    /// the base only.
    fn scene(&self) -> Scene {
        let mut s = Scene::new(VIEW);
        let Some(arm) = &self.arm else {
            s.push(scene::Shape::disk([0.0, 0.0], JOINT_RADIUS, palette::JOINT));
            return s;
        };
        let p = |v: Vector| [v.x, v.y];
        let target = p(self.target);
        s.push(scene::Shape::disk(target, TARGET_DOT, palette::GOAL));
        let links = arm.link_ends();
        for [a, b] in links {
            s.push(scene::Shape::Segment {
                a: p(a),
                b: p(b),
                width: LINK_WIDTH,
                colour: palette::BODY,
            });
        }
        // The base (fixed at the origin) and the elbow, where link 2 hangs.
        s.push(scene::Shape::disk([0.0, 0.0], JOINT_RADIUS, palette::JOINT));
        s.push(scene::Shape::disk(
            p(links[1][0]),
            JOINT_RADIUS,
            palette::JOINT,
        ));
        let tip = p(links[1][1]);
        s.push(scene::Shape::disk(tip, TIP_RADIUS, palette::EFFECTOR));
        s.push(scene::Shape::success_ring(
            target,
            self.spec.success_radius,
            RING_WIDTH,
        ));
        s.effector = Some(tip);
        s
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

    /// Kinetic energy of the arm in joint state `s`: two uniform rods, the mass matrix of a
    /// planar two-link arm.
    fn kinetic_energy(s: JointState) -> f32 {
        let [m11, m12, m22] = mass_matrix(s.q[1]);
        let [w1, w2] = s.qd;
        0.5 * (m11 * w1 * w1 + 2.0 * m12 * w1 * w2 + m22 * w2 * w2)
    }

    /// The arm's mass matrix `[m11, m12, m22]` at elbow angle `q2`.
    fn mass_matrix(q2: f32) -> [f32; 3] {
        let (i1, i2) = (MASS1 * LINK1 * LINK1 / 12.0, MASS2 * LINK2 * LINK2 / 12.0);
        let (c1, c2) = (LINK1 / 2.0, LINK2 / 2.0);
        let cos2 = q2.cos();
        [
            i1 + MASS1 * c1 * c1 + i2 + MASS2 * (LINK1 * LINK1 + c2 * c2 + 2.0 * LINK1 * c2 * cos2),
            i2 + MASS2 * (c2 * c2 + LINK1 * c2 * cos2),
            i2 + MASS2 * c2 * c2,
        ]
    }

    /// Joint accelerations with zero torque: M q'' = (h (2 q1' q2' + q2'^2) - c1 q1',
    /// -h q1'^2 - c2 q2') with h = m2 l1 (l2 / 2) sin q2.
    fn acceleration(s: JointState) -> [f32; 2] {
        let [m11, m12, m22] = mass_matrix(s.q[1]);
        let h = MASS2 * LINK1 * (LINK2 / 2.0) * s.q[1].sin();
        let [w1, w2] = s.qd;
        let b1 = h * (2.0 * w1 * w2 + w2 * w2) - DAMPING[0] * w1;
        let b2 = -h * w1 * w1 - DAMPING[1] * w2;
        let det = m11 * m22 - m12 * m12;
        [(m22 * b1 - m12 * b2) / det, (m11 * b2 - m12 * b1) / det]
    }

    fn observed(obs: &[f32]) -> JointState {
        JointState {
            q: [obs[2].atan2(obs[0]), obs[3].atan2(obs[1])],
            qd: [obs[6], obs[7]],
        }
    }

    fn started(q: [f32; 2], qd: [f32; 2]) -> (Reacher, [f32; OBS_DIM]) {
        let mut env = Reacher::new();
        let mut obs = [0.0; OBS_DIM];
        env.target = Vector::new(0.1, 0.05);
        env.start(JointState { q, qd }, &mut obs);
        (env, obs)
    }

    /// The state a reset reports is the state the physics holds: one zero-torque step
    /// lands at q0 + q0' dt (to the integrator's tolerance), and the observed fingertip is
    /// where forward kinematics of the observed angles puts it.
    #[test]
    fn the_reset_state_is_the_state_the_first_step_starts_from() {
        let (q0, qd0) = ([0.3, -0.5], [1.0, -2.0]);
        let (mut env, mut obs) = started(q0, qd0);
        let s = observed(&obs);
        for j in 0..2 {
            assert!(
                (s.q[j] - q0[j]).abs() < 1e-6 && (s.qd[j] - qd0[j]).abs() < 1e-6,
                "{s:?}"
            );
        }
        let fk = |q: [f32; 2]| {
            Vector::new(
                LINK1 * q[0].cos() + LINK2 * (q[0] + q[1]).cos(),
                LINK1 * q[0].sin() + LINK2 * (q[0] + q[1]).sin(),
            )
        };
        let tip = |obs: &[f32]| Vector::new(obs[8] + obs[4], obs[9] + obs[5]);
        assert!(
            (fk(q0) - tip(&obs)).length() < 1e-6,
            "fingertip not at FK(q0)"
        );
        env.step(&[0.0, 0.0], &mut obs).unwrap();
        // To second order: q0 + q0' T + q0'' T^2 / 2, with q0'' from the arm's equations
        // of motion (zero torque: damping and the velocity-product terms only). The
        // semi-implicit integrator (two sub-steps) differs from that expansion by about
        // q'' T^2 / 4, here about 1e-3 rad; a physics that ignored the start state would be
        // off by the whole 0.3 rad.
        let t = PHYSICS_DT * FRAME_SKIP as f32;
        let qdd = acceleration(JointState { q: q0, qd: qd0 });
        let s = observed(&obs);
        for j in 0..2 {
            let expected = q0[j] + qd0[j] * t + 0.5 * qdd[j] * t * t;
            assert!(
                (s.q[j] - expected).abs() < 1.5e-3,
                "joint {j}: q = {} after one step from {} at {} rad/s (expected {expected})",
                s.q[j],
                q0[j],
                qd0[j]
            );
        }
        assert!((fk(s.q) - tip(&obs)).length() < 1e-5);
    }

    /// Free swinging (no torque) loses kinetic energy at the documented viscous rate,
    /// dE/dt = -(c1 q1'^2 + c2 q2'^2), and no faster: there is no damping but the spec's.
    #[test]
    fn a_free_swinging_arm_loses_energy_at_the_documented_rate() {
        let (mut env, mut obs) = started([0.2, 0.8], [3.0, -4.0]);
        let dt = PHYSICS_DT * FRAME_SKIP as f32;
        let e0 = kinetic_energy(observed(&obs));
        let mut expected_loss = 0.0;
        let mut prev = observed(&obs);
        for _ in 0..10 {
            env.step(&[0.0, 0.0], &mut obs).unwrap();
            let s = observed(&obs);
            // Trapezoid over the step of the dissipated power.
            let power = |s: JointState| DAMPING[0] * s.qd[0].powi(2) + DAMPING[1] * s.qd[1].powi(2);
            expected_loss += 0.5 * dt * (power(prev) + power(s));
            prev = s;
        }
        let loss = e0 - kinetic_energy(prev);
        assert!(
            (loss - expected_loss).abs() < 0.1 * expected_loss,
            "lost {loss} J of {e0} J in 0.2 s; the documented damping dissipates {expected_loss} J"
        );
    }

    /// Joint 2 stops at +-3.0 rad, as Reacher-v5's `joint1` does.
    #[test]
    fn the_elbow_stops_at_its_limit() {
        let (mut env, mut obs) = started([0.0, 2.8], [0.0, 0.0]);
        let mut most: f32 = 0.0;
        for _ in 0..MAX_STEPS {
            env.step(&[0.0, 1.0], &mut obs).unwrap();
            most = most.max(observed(&obs).q[1]);
        }
        assert!(most <= Q2_LIMIT + 0.02, "q2 reached {most}");
        assert!(most > Q2_LIMIT - 0.1, "q2 did not reach its limit: {most}");
    }

    /// The control cost is on the action as given, as Gymnasium's is; the physics gets it
    /// clipped.
    #[test]
    fn the_control_cost_is_on_the_action_as_given() {
        let (mut a, mut obs_a) = started([0.1, 0.2], [0.0, 0.0]);
        let (mut b, mut obs_b) = started([0.1, 0.2], [0.0, 0.0]);
        let ra = a.step(&[2.0, 0.0], &mut obs_a).unwrap();
        let rb = b.step(&[1.0, 0.0], &mut obs_b).unwrap();
        assert_eq!(obs_a, obs_b, "the physics sees the clipped action");
        assert_eq!(ra.info.clipped, 1);
        assert!(
            (ra.reward - (-ra.info.distance - 4.0)).abs() < 1e-6,
            "{}",
            ra.reward
        );
        assert!((rb.reward - (-rb.info.distance - 1.0)).abs() < 1e-6);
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

    /// The scene's links are the bodies' poses: link 1 from the base, link 2 from link 1's
    /// end to the fingertip the env measures its distance from; the last frame of an
    /// episode is still drawn.
    #[test]
    fn the_scene_draws_the_arm_the_distance_is_measured_from() {
        use crate::scene::{
            Shape,
            tests::{dist, inside},
        };
        let mut env = Reacher::new();
        let before = env.scene();
        assert_eq!(before.shapes.len(), 1, "the base only");
        assert_eq!(before.effector, None);
        let mut obs = [0.0; OBS_DIM];
        env.reset(4, &mut obs);
        for t in 0..MAX_STEPS {
            let a = [((t as f32) * 0.3).sin(), ((t as f32) * 0.5).cos()];
            let out = env.step(&a, &mut obs).unwrap();
            let s = env.scene();
            let segments: Vec<([f32; 2], [f32; 2])> = s
                .shapes
                .iter()
                .filter_map(|s| match *s {
                    Shape::Segment { a, b, .. } => Some((a, b)),
                    _ => None,
                })
                .collect();
            assert_eq!(segments.len(), 2);
            let (l1, l2) = (segments[0], segments[1]);
            assert!(dist(l1.0, [0.0, 0.0]) < 1e-5, "link 1 leaves the base");
            assert!(dist(l1.1, l2.0) < 1e-5, "link 2 hangs from link 1's end");
            assert!((dist(l1.0, l1.1) - LINK1).abs() < 1e-5);
            assert!((dist(l2.0, l2.1) - LINK2).abs() < 1e-5);
            let target = [env.target.x, env.target.y];
            assert!(
                (dist(l2.1, target) - out.info.distance).abs() < 1e-5,
                "step {t}: drawn tip {:?} is {} from the target, the env says {}",
                l2.1,
                dist(l2.1, target),
                out.info.distance
            );
            let tip = env.arm.as_ref().unwrap().fingertip();
            assert!(dist(l2.1, [tip.x, tip.y]) < 1e-6);
            assert_eq!(s.effector, Some(l2.1));
            assert!(s.shapes.iter().any(|s| matches!(*s,
                Shape::Ring { centre, radius, .. } if centre == target && radius == SUCCESS_RADIUS)));
            assert!(s.shapes.iter().all(|sh| inside(sh, s.view, 0.0)), "{s:?}");
            assert_eq!(out.truncated, t + 1 == MAX_STEPS);
        }
        // The episode is over, and its last frame is still there.
        assert_eq!(env.scene().shapes.len(), 7);
        assert!(env.step(&[0.0, 0.0], &mut obs).is_err());
        assert_eq!(env.scene().shapes.len(), 7);
    }
}
