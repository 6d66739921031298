//! `cheetah`: a planar half-cheetah must run forward as fast as it can.
//!
//! Spec (after Gymnasium's HalfCheetah-v5, `half_cheetah.xml`, rebuilt on rapier2d; see
//! [`crate::locomotion`]):
//!
//! - **Body**: a free torso (a 1 m capsule at height 0.7 and a head capsule), a back leg
//!   (thigh, shin, foot) and a front leg (thigh, shin, foot), capsules of radius 0.046 with
//!   MuJoCo's poses. Masses and inertias are MuJoCo's after `settotalmass = 14` (torso 6.25
//!   kg with its COM 0.15 m ahead of the root joints). Joints (MuJoCo's ranges, in radians):
//!   bthigh [-0.52, 1.05], bshin [-0.785, 0.785], bfoot [-0.4, 0.785], fthigh [-1, 0.7],
//!   fshin [-1.2, 0.87], ffoot [-0.5, 0.5], each with armature 0.1 and MuJoCo's stiffness
//!   (240, 180, 120, 180, 120, 60 N·m/rad, rest angle 0) and damping (6, 4.5, 3, 4.5, 3,
//!   1.5). Friction 0.4 everywhere; the legs do not collide with each other or the torso.
//! - **Action** (6): torques in [-1, 1]^6 times the gears 120, 90, 60, 120, 60, 30 N·m, in
//!   the joint order above. Clipped for the physics and counted; NaN is an error.
//! - **Time**: physics dt 0.01 s, frame skip 5, so one step is 0.05 s; 1000 steps, no
//!   termination. Each physics step runs one rapier solver iteration
//!   (`num_solver_iterations = 1`), and contacts are predicted 0.1 m ahead
//!   (`normalized_prediction_distance`; rapier's default 0.02 let fast feet sink 9 cm
//!   into the floor at this step).
//! - **Observation** (17): `qpos[1..]` (root z relative to its start height 0.7, pitch, six
//!   joint angles) and `qvel` (x', z', pitch', six joint rates), not clipped. Angles carry
//!   MuJoCo's sign (its hinges turn about +y, so a positive pitch lowers the nose).
//! - **Reset**: `qpos = U(±0.1)` on every coordinate, `qvel = 0.1 N(0, 1)`, as the
//!   multibody's coordinates.
//! - **Reward**: `dx/dt - 0.1 |a|^2`, `dx` the root joints' x displacement, the action as
//!   given.
//! - **Success**: every episode runs its 1000 steps (the cheetah cannot fall); returns are
//!   the figure to read.
//! - **Differences from HalfCheetah-v5**: rapier's semi-implicit integrator (MuJoCo's
//!   `half_cheetah.xml` sets no integrator, so it uses MuJoCo's default Euler, with
//!   implicit joint damping; the hopper and walker use RK4), hard limits (MuJoCo's are
//!   soft, `solreflimit .02 1`) and contacts; returns are not MuJoCo's.

use crate::EnvSpec;
use crate::locomotion::{
    Capsule, Drive, Inertial, Link, Model, Part, SelfContacts, Task, VelocityNoise,
};

pub const ID: &str = "cheetah";
pub const OBS_DIM: usize = 17;
pub const ACT_DIM: usize = 6;
pub const MAX_STEPS: u32 = 1000;
const R: f32 = 0.046;

/// A hinge about +y (so -1: its angle is minus rapier's) with MuJoCo's stiffness, damping
/// and gear, and the default armature 0.1.
const fn drive(stiffness: f32, damping: f32, gear: f32) -> Drive {
    Drive {
        sign: -1.0,
        gear,
        damping,
        armature: 0.1,
        stiffness,
    }
}

/// A capsule of radius 0.046 from `a` to `b`, with mass `m` at `com` (its centre, MuJoCo's
/// geom position, written out as MuJoCo's file gives it) and inertia `i` about it.
const fn limb(a: [f32; 2], b: [f32; 2], m: f32, com: [f32; 2], i: f32) -> Part {
    Part {
        capsule: Capsule { a, b, radius: R },
        inertial: Inertial {
            mass: m,
            com,
            inertia: i,
        },
    }
}

const F: f32 = 0.4;

// Capsule end points: each geom's centre -+ its half length along (sin θ, cos θ), θ its
// `axisangle` about +y, in world (x, z) at joint angles 0.
pub static MODEL: Model = Model {
    torso_capsules: &[
        Capsule {
            a: [-0.5, 0.7],
            b: [0.5, 0.7],
            radius: R,
        },
        Capsule {
            a: [0.485351, 0.703276],
            b: [0.714649, 0.896724],
            radius: R,
        },
    ],
    torso: Inertial {
        mass: 6.250209,
        com: [0.15239, 0.7254],
        inertia: 0.897118,
    },
    torso_friction: F,
    pivot: [0.0, 0.7],
    z_offset: 0.7,
    pitch_sign: -1.0,
    links: &[
        Link::new(
            "bthigh",
            None,
            [-0.5, 0.7],
            [-0.52, 1.05],
            drive(240.0, 6.0, 120.0),
            limb(
                [-0.488719, 0.684690],
                [-0.311281, 0.455310],
                1.543515,
                [-0.40, 0.57],
                0.016844,
            ),
            F,
        ),
        Link::new(
            "bshin",
            Some(0),
            [-0.34, 0.45],
            [-0.785, 0.785],
            drive(180.0, 4.5, 90.0),
            limb(
                [-0.345539, 0.446485],
                [-0.614461, 0.313515],
                1.587448,
                [-0.48, 0.38],
                0.018267,
            ),
            F,
        ),
        Link::new(
            "bfoot",
            Some(1),
            [-0.62, 0.31],
            [-0.4, 0.785],
            drive(120.0, 3.0, 60.0),
            limb(
                [-0.564927, 0.122406],
                [-0.615073, 0.303594],
                1.095397,
                [-0.59, 0.213],
                0.006352,
            ),
            F,
        ),
        Link::new(
            "fthigh",
            None,
            [0.5, 0.7],
            [-1.0, 0.7],
            drive(180.0, 4.5, 120.0),
            limb(
                [0.363915, 0.464580],
                [0.496085, 0.695420],
                1.438075,
                [0.43, 0.58],
                0.013740,
            ),
            F,
        ),
        Link::new(
            "fshin",
            Some(3),
            [0.36, 0.46],
            [-1.2, 0.87],
            drive(120.0, 3.0, 60.0),
            limb(
                [0.484852, 0.282514],
                [0.365148, 0.457486],
                1.200837,
                [0.425, 0.37],
                0.008222,
            ),
            F,
        ),
        Link::new(
            "ffoot",
            Some(4),
            [0.49, 0.28],
            [-0.5, 0.5],
            drive(60.0, 1.5, 30.0),
            limb(
                [0.574525, 0.152227],
                [0.495475, 0.267773],
                0.884519,
                [0.535, 0.21],
                0.003529,
            ),
            F,
        ),
    ],
    floor_friction: F,
    self_contacts: SelfContacts::None,
    physics_dt: 0.01,
    physics_steps: 5,
    substeps: 1,
    // At 10 ms steps a foot closes 5 cm a step: predicted 2 cm ahead (rapier's default)
    // feet sank up to 8.7 cm into the floor under bang-bang torques, 10 cm ahead 4.0 cm,
    // for 5% more time a step (envs/examples/layout_probe.rs).
    prediction_distance: 0.1,
};

pub static TASK: Task = Task {
    id: ID,
    model: &MODEL,
    init_qpos: &[0.0; 9],
    reset_noise: 0.1,
    velocity_noise: VelocityNoise::Normal,
    forward_weight: 1.0,
    ctrl_cost_weight: 0.1,
    healthy_reward: 0.0,
    terminates: false,
    healthy: |_, _| true,
    obs_velocity_clip: f32::INFINITY,
    max_steps: MAX_STEPS,
    spec,
};

pub fn spec() -> EnvSpec {
    crate::locomotion::spec(
        &TASK,
        "Gymnasium HalfCheetah-v5 on rapier2d: MuJoCo's masses (total 14 kg), poses, gears, \
         armature, joint stiffness and damping, ranges, friction (0.4), frame skip (5 x 0.01 \
         s), observation, reward and reset noise; one rapier solver iteration per physics \
         step, contacts predicted 0.1 m ahead; rapier's semi-implicit integrator (MuJoCo: \
         Euler, its default), hard joint limits and contacts instead of MuJoCo's soft ones, \
         so returns are not MuJoCo's",
        "x velocity - 0.1 |action|^2 (the action as given)",
        "root z - 0.7, pitch, bthigh, bshin, bfoot, fthigh, fshin, ffoot angles, then x', z', \
         pitch' and the six joint rates (not clipped)",
    )
}
