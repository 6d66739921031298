//! `walker`: a two-legged planar robot must walk forward without falling.
//!
//! Spec (after Gymnasium's Walker2d-v5, `walker2d_v5.xml`, rebuilt on rapier2d; see
//! [`crate::locomotion`]):
//!
//! - **Body**: hopper's free torso, and two identical legs hanging from the hip at z 1.05,
//!   each a thigh (to z 0.60, r 0.05), a leg (to z 0.10, r 0.04) and a foot along x (x 0 to
//!   0.20 at z 0.10, r 0.06). Masses are MuJoCo's for capsules of density 1000 (torso 3.665,
//!   thigh 4.058, leg 2.781, foot 3.167 kg; 23.68 kg in all). Joints: thighs and legs in
//!   [-150°, 0°], feet in [-45°, 45°], armature 0.01 and damping 0.1 each. Friction 0.9,
//!   the feet 1.9, the floor 0.7 (pairs take the larger). The legs pass through each other
//!   (no self-collisions, as MuJoCo's `conaffinity = 0`).
//! - **Action** (6): torques in [-1, 1]^6 times the gear 100 N·m on the right thigh, leg,
//!   foot, then the left ones. Clipped for the physics and counted; NaN is an error.
//! - **Time**: physics dt 0.002 s, frame skip 4, so one step is 0.008 s; 1000 steps.
//! - **Observation** (17): `qpos[1..]` (torso z, pitch, six joint angles) and `qvel` (x', z',
//!   pitch', six joint rates), velocities clipped to ±10.
//! - **Reset**: `qpos = [0, 1.25, 0 x 7] + U(±0.005)`, `qvel = U(±0.005)`, as the multibody's
//!   coordinates.
//! - **Reward**: `dx/dt + 1 (while healthy) - 1e-3 |a|^2`, the action as given.
//! - **Termination**: when unhealthy after a step: healthy iff `0.8 < z < 2.0` and
//!   `-1 < pitch < 1` (as Walker2d-v5; no state-range check).
//! - **Success**: the episode reaches its 1000 steps without falling.
//! - **Differences from Walker2d-v5**: rapier's semi-implicit integrator, hard limits and
//!   contacts instead of MuJoCo's RK4 and soft ones; returns are not MuJoCo's.

use crate::EnvSpec;
use crate::hopper::{foot, leg, model, upright_task};
use crate::locomotion::{Drive, Link, Model, Part, SelfContacts, Task};

pub const ID: &str = "walker";
pub const OBS_DIM: usize = 17;
pub const ACT_DIM: usize = 6;
pub const MAX_STEPS: u32 = 1000;

/// Gear 100, armature 0.01, damping 0.1 (walker2d_v5.xml's defaults).
const DRIVE: Drive = Drive {
    sign: 1.0,
    gear: 100.0,
    damping: 0.1,
    armature: 0.01,
    stiffness: 0.0,
};

const FOOT: Part = foot(0.0, 0.20, 3.166725, 0.10, 0.023998);
const RIGHT: [Link; 3] = leg(["thigh", "leg", "foot"], 0, DRIVE, FOOT, 1.9);
const LEFT: [Link; 3] = leg(["thigh_left", "leg_left", "foot_left"], 3, DRIVE, FOOT, 1.9);
const LINKS: [Link; 6] = [RIGHT[0], RIGHT[1], RIGHT[2], LEFT[0], LEFT[1], LEFT[2]];

pub static MODEL: Model = model(&LINKS, 0.7, SelfContacts::None);

/// Walker2d-v5's health rule (see the module docs).
pub fn healthy(qpos: &[f32], _qvel: &[f32]) -> bool {
    0.8 < qpos[1] && qpos[1] < 2.0 && -1.0 < qpos[2] && qpos[2] < 1.0
}

pub static TASK: Task = upright_task(
    ID,
    &MODEL,
    &[0.0, 1.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    healthy,
    spec,
);

pub fn spec() -> EnvSpec {
    crate::locomotion::spec(
        &TASK,
        "Gymnasium Walker2d-v5 on rapier2d: MuJoCo's masses, lengths, gears (100), armature \
         (0.01) and damping (0.1), ranges, frictions (feet 1.9), frame skip (4 x 0.002 s), \
         observation, reward, reset noise and health rule; rapier's semi-implicit integrator, \
         hard joint limits and contacts instead of MuJoCo's RK4 and soft ones, so returns are \
         not MuJoCo's",
        "x velocity + 1 while healthy - 1e-3 |action|^2 (the action as given)",
        "z, pitch, right thigh, leg, foot, left thigh, leg, foot angles, then x', z', pitch' \
         and the six joint rates (velocities clipped to ±10)",
    )
}
