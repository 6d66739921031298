//! `hopper`: a one-legged planar robot must hop forward without falling.
//!
//! Spec (after Gymnasium's Hopper-v5, `hopper.xml`, rebuilt on rapier2d; see
//! [`crate::locomotion`] for how a MuJoCo model becomes a rapier multibody):
//!
//! - **Body**: a free torso (capsule from z 1.45 to 1.05, radius 0.05) and one leg: thigh
//!   (to z 0.60, r 0.05), leg (to z 0.10, r 0.04) and a foot along x (from x -0.13 to 0.26 at
//!   z 0.10, r 0.06). Masses and inertias are MuJoCo's for capsules of density 1000 (3.665,
//!   4.058, 2.781, 5.316 kg; 15.82 kg in all). Joints: thigh and leg in [-150°, 0°], foot
//!   in [-45°, 45°], each with armature 1 and damping 1. Friction 0.9, the foot 2.0, the
//!   floor 1.0 (pairs take the larger). Links other than a parent and its child collide.
//! - **Action** (3): torques in [-1, 1]^3 times the gear 200 N·m on the thigh, leg and foot
//!   joints. Out-of-bound actions are clipped for the physics and counted; NaN is an error.
//! - **Time**: physics dt 0.002 s, frame skip 4, so one step is 0.008 s; 1000 steps.
//! - **Observation** (11): `qpos[1..]` (torso height z, torso pitch, thigh, leg, foot angles)
//!   and `qvel` (x', z', pitch', three joint rates), velocities clipped to ±10. The torso's
//!   x is left out, as Gymnasium's default does.
//! - **Reset**: `qpos = [0, 1.25, 0, 0, 0, 0] + U(±0.005)`, `qvel = U(±0.005)`, written as
//!   the multibody's coordinates (the first observation is the state the physics starts
//!   from). The foot starts 4 cm above the floor.
//! - **Reward**: `dx/dt + 1 (while healthy) - 1e-3 |a|^2`, where `dx` is the torso's x
//!   displacement over the step and `a` the action as given (unclipped).
//! - **Termination**: when unhealthy after a step: healthy iff every element of
//!   `(pitch, joint angles, qvel)` is in (-100, 100), `z > 0.7` and `|pitch| < 0.2`
//!   (unclipped velocities, strict inequalities, as Hopper-v5).
//! - **Success**: the episode reaches its 1000 steps without falling (Hopper-v5 has no
//!   success rule; returns are the figure to read).
//! - **Differences from Hopper-v5**: rapier's semi-implicit integrator and hard joint
//!   limits and contacts (MuJoCo: RK4, soft limits and contacts with `solref .02 1`);
//!   returns are therefore not MuJoCo's and are not compared with its 3800 threshold.

use crate::EnvSpec;
use crate::locomotion::{
    Capsule, Drive, Inertial, Link, Model, Part, SelfContacts, Task, VelocityNoise,
};

pub const ID: &str = "hopper";
pub const OBS_DIM: usize = 11;
pub const ACT_DIM: usize = 3;
pub const MAX_STEPS: u32 = 1000;

/// Thigh and leg (knee) range, [-150°, 0°] (walker's too).
pub const KNEE_RANGE: [f32; 2] = [-150.0 * std::f32::consts::PI / 180.0, 0.0];
/// Foot range, [-45°, 45°] (walker's too).
pub const FOOT_RANGE: [f32; 2] = [-std::f32::consts::FRAC_PI_4, std::f32::consts::FRAC_PI_4];

/// A vertical capsule from `top` to `bottom` (x = 0) of radius `r`, mass `m` at height
/// `com` (its centre, written out: computing it would round differently, and the shipped
/// experts were trained on these exact numbers) and inertia `i` about it.
const fn upright(top: f32, bottom: f32, r: f32, m: f32, com: f32, i: f32) -> Part {
    Part {
        capsule: Capsule {
            a: [0.0, top],
            b: [0.0, bottom],
            radius: r,
        },
        inertial: Inertial {
            mass: m,
            com: [0.0, com],
            inertia: i,
        },
    }
}

/// The torso (walker's too): MuJoCo's capsule of density 1000, size 0.05 x 0.2.
pub const TORSO: Part = upright(1.45, 1.05, 0.05, 3.665191, 1.25, 0.069246);
/// The thigh (walker's too).
pub const THIGH: Part = upright(1.05, 0.60, 0.05, 4.057891, 0.825, 0.093299);
/// The leg, below the knee (walker's too).
pub const LEG: Part = upright(0.60, 0.10, 0.04, 2.781357, 0.35, 0.072303);
/// A foot along x from `x0` to `x1` at z 0.10, radius 0.06, mass `m` at `com_x`, inertia `i`.
pub const fn foot(x0: f32, x1: f32, m: f32, com_x: f32, i: f32) -> Part {
    Part {
        capsule: Capsule {
            a: [x0, 0.10],
            b: [x1, 0.10],
            radius: 0.06,
        },
        inertial: Inertial {
            mass: m,
            com: [com_x, 0.10],
            inertia: i,
        },
    }
}

/// One leg hanging from the hip at z 1.05: thigh, leg and `foot` (friction 0.9, the foot
/// `foot_friction`), its thigh link at index `first` of the model's links.
pub const fn leg(
    names: [&'static str; 3],
    first: usize,
    drive: Drive,
    foot: Part,
    foot_friction: f32,
) -> [Link; 3] {
    [
        Link::new(names[0], None, [0.0, 1.05], KNEE_RANGE, drive, THIGH, 0.9),
        Link::new(
            names[1],
            Some(first),
            [0.0, 0.60],
            KNEE_RANGE,
            drive,
            LEG,
            0.9,
        ),
        Link::new(
            names[2],
            Some(first + 1),
            [0.0, 0.10],
            FOOT_RANGE,
            drive,
            foot,
            foot_friction,
        ),
    ]
}

/// Hopper's torso (its root joints at the torso's centre, `rootz` measured from the
/// floor) with `links`, at MuJoCo's 0.002 s x 4 steps.
pub const fn model(
    links: &'static [Link],
    floor_friction: f32,
    self_contacts: SelfContacts,
) -> Model {
    Model {
        torso_capsules: std::slice::from_ref(&TORSO.capsule),
        torso: TORSO.inertial,
        torso_friction: 0.9,
        pivot: [0.0, 1.25],
        z_offset: 0.0,
        pitch_sign: -1.0,
        links,
        floor_friction,
        self_contacts,
        physics_dt: 0.002,
        physics_steps: 4,
        substeps: 1,
        prediction_distance: 0.02,
    }
}

/// Gear 200, armature 1, damping 1 (hopper.xml's joint defaults).
const DRIVE: Drive = Drive {
    sign: 1.0,
    gear: 200.0,
    damping: 1.0,
    armature: 1.0,
    stiffness: 0.0,
};

const LINKS: [Link; 3] = leg(
    ["thigh", "leg", "foot"],
    0,
    DRIVE,
    foot(-0.13, 0.26, 5.315575, 0.065, 0.103523),
    2.0,
);

pub static MODEL: Model = model(&LINKS, 1.0, SelfContacts::NonAdjacent);

/// Hopper-v5's health rule (see the module docs).
pub fn healthy(qpos: &[f32], qvel: &[f32]) -> bool {
    let state_ok = qpos[2..]
        .iter()
        .chain(qvel)
        .all(|&x| -100.0 < x && x < 100.0);
    state_ok && qpos[1] > 0.7 && -0.2 < qpos[2] && qpos[2] < 0.2
}

/// Gymnasium's hopper and walker task over `model`: reward `dx/dt + 1 while healthy -
/// 1e-3 |a|^2`, termination when unhealthy, reset noise U(±0.005), velocities clipped to
/// ±10 in the observation, 1000 steps.
pub const fn upright_task(
    id: &'static str,
    model: &'static Model,
    init_qpos: &'static [f32],
    healthy: fn(&[f32], &[f32]) -> bool,
    spec: fn() -> EnvSpec,
) -> Task {
    Task {
        id,
        model,
        init_qpos,
        reset_noise: 5e-3,
        velocity_noise: VelocityNoise::Uniform,
        forward_weight: 1.0,
        ctrl_cost_weight: 1e-3,
        healthy_reward: 1.0,
        terminates: true,
        healthy,
        obs_velocity_clip: 10.0,
        max_steps: MAX_STEPS,
        spec,
    }
}

pub static TASK: Task = upright_task(ID, &MODEL, &[0.0, 1.25, 0.0, 0.0, 0.0, 0.0], healthy, spec);

pub fn spec() -> EnvSpec {
    crate::locomotion::spec(
        &TASK,
        "Gymnasium Hopper-v5 on rapier2d: MuJoCo's masses, lengths, gears (200), armature and \
         damping (1), ranges, frictions, frame skip (4 x 0.002 s), observation, reward, reset \
         noise and health rule; rapier's semi-implicit integrator, hard joint limits and \
         contacts instead of MuJoCo's RK4 and soft ones, so returns are not MuJoCo's",
        "x velocity + 1 while healthy - 1e-3 |action|^2 (the action as given)",
        "z, pitch, thigh, leg, foot angles, then x', z', pitch' and the three joint rates \
         (velocities clipped to ±10)",
    )
}
