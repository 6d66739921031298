//! Planar legged robots on rapier2d multibodies: what `hopper`, `walker` and `cheetah`
//! share.
//!
//! A [`Model`] is a MuJoCo planar robot written down as data, in MuJoCo's own frame: every
//! position is a world (x, z) point of the robot at joint angles 0, every joint angle has
//! MuJoCo's sign. [`Robot`] builds it as one rapier multibody:
//!
//! - the torso is the multibody's **free root** (a dynamic root body: 3 generalized
//!   coordinates x, y, angle), with its frame at its centre of mass (rapier integrates a
//!   free root's frame with its COM velocity, so the two must coincide);
//! - every other link hangs from its parent on a reduced-coordinate revolute joint with
//!   MuJoCo's range (a hard limit in rapier, soft in MuJoCo), armature, damping and
//!   stiffness (rapier's implicit per-DoF spring at rest angle 0); rapier's default damping
//!   of 0.1 on every angular coordinate, the root's included, is replaced by the model's;
//! - motors are joint torques `gear * action`, applied as `+tau` on the child link and
//!   `-tau` on its parent (a generalized force on that joint's coordinate only);
//! - capsules collide with a long ground cuboid whose top is at y = 0; frictions combine by
//!   their maximum, as MuJoCo's do; rapier's CCD is off (it moves link poses outside the
//!   multibody and pulled links off their joints), speculative contacts remain.
//!
//! [`Legged`] is the env over a [`Task`]: Gymnasium v5's observation, reward, health rule
//! and reset noise for that robot. MuJoCo's generalized coordinates (`qpos`, `qvel`: root
//! x, root z, root pitch, then the joints) are converted from and to rapier's on every
//! read and write, so the observation is Gymnasium's, sign for sign.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rapier2d::prelude::*;

use crate::scene::{self, Scene, palette};
use crate::{Env, EnvError, EnvSpec, StepInfo, StepOutcome, clip_action, ensure_finite};

/// A capsule between two world points (at joint angles 0), MuJoCo's `fromto`.
#[derive(Debug, Clone, Copy)]
pub struct Capsule {
    pub a: [f32; 2],
    pub b: [f32; 2],
    pub radius: f32,
}

/// Mass, world COM (at joint angles 0) and the inertia about the COM, of one body.
#[derive(Debug, Clone, Copy)]
pub struct Inertial {
    pub mass: f32,
    pub com: [f32; 2],
    pub inertia: f32,
}

/// A link's body: one capsule and its mass properties.
#[derive(Debug, Clone, Copy)]
pub struct Part {
    pub capsule: Capsule,
    pub inertial: Inertial,
}

/// A joint's actuator and passive terms, all per MuJoCo's `<joint>` and `<motor>`.
#[derive(Debug, Clone, Copy)]
pub struct Drive {
    /// +1 when MuJoCo's hinge axis is `0 -1 0` (its angle is rapier's), -1 for `0 1 0`.
    pub sign: f32,
    pub gear: f32,
    pub damping: f32,
    pub armature: f32,
    pub stiffness: f32,
}

/// One actuated link below the torso.
#[derive(Debug, Clone, Copy)]
pub struct Link {
    pub name: &'static str,
    /// Index of the parent in [`Model::links`], or `None` for the torso.
    pub parent: Option<usize>,
    /// The joint's world position at joint angles 0; the link's frame sits there.
    pub joint: [f32; 2],
    /// Joint range in MuJoCo's sign (radians).
    pub range: [f32; 2],
    pub drive: Drive,
    pub friction: f32,
    pub part: Part,
}

impl Link {
    pub const fn new(
        name: &'static str,
        parent: Option<usize>,
        joint: [f32; 2],
        range: [f32; 2],
        drive: Drive,
        part: Part,
        friction: f32,
    ) -> Self {
        Self {
            name,
            parent,
            joint,
            range,
            drive,
            friction,
            part,
        }
    }
}

/// Which pairs of the robot's own links may touch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SelfContacts {
    /// None (MuJoCo's `conaffinity = 0` on the robot).
    None,
    /// Every pair but a parent and its child (MuJoCo's default parent filter).
    NonAdjacent,
}

/// A planar robot: a free torso and a tree of actuated links.
#[derive(Debug, Clone, Copy)]
pub struct Model {
    pub torso_capsules: &'static [Capsule],
    pub torso: Inertial,
    pub torso_friction: f32,
    /// The torso frame point MuJoCo's root joints sit at (world, joint angles 0).
    pub pivot: [f32; 2],
    /// MuJoCo's `rootz` is the pivot height minus this (0 when `rootz` has `ref` equal to
    /// the body's height, as hopper and walker; the body's height when it has none).
    pub z_offset: f32,
    /// Sign of MuJoCo's `rooty` (-1: axis `0 1 0`, as in all three robots).
    pub pitch_sign: f32,
    pub links: &'static [Link],
    pub floor_friction: f32,
    pub self_contacts: SelfContacts,
    /// Physics time step (seconds) of one rapier step.
    pub physics_dt: f32,
    /// rapier steps per env step (MuJoCo's frame skip when `physics_dt` is its timestep).
    pub physics_steps: u32,
    /// rapier substeps per step (`num_solver_iterations`).
    pub substeps: usize,
    /// How far apart (metres) two colliders start to get contact constraints (rapier's
    /// `normalized_prediction_distance`, default 0.02): with few collision passes per
    /// second, fast feet need contacts predicted further ahead.
    pub prediction_distance: f32,
}

impl Model {
    /// Generalized coordinates: root x, root z, root pitch, then one per link.
    pub const fn nq(&self) -> usize {
        3 + self.links.len()
    }

    pub const fn act_dim(&self) -> usize {
        self.links.len()
    }

    /// Seconds of simulated time per env step.
    pub fn step_dt(&self) -> f32 {
        self.physics_dt * self.physics_steps as f32
    }

    /// The torso's COM relative to its pivot, at pitch 0.
    fn com_offset(&self) -> Vector {
        Vector::new(
            self.torso.com[0] - self.pivot[0],
            self.torso.com[1] - self.pivot[1],
        )
    }

    /// World frame origin of body `i` at joint angles 0 (0 is the torso, `i` is link `i - 1`).
    fn origin(&self, body: usize) -> Vector {
        match body {
            0 => v(self.torso.com),
            i => v(self.links[i - 1].joint),
        }
    }
}

fn v(p: [f32; 2]) -> Vector {
    Vector::new(p[0], p[1])
}

/// `omega x r` in the plane.
fn cross(omega: f32, r: Vector) -> Vector {
    Vector::new(-omega * r.y, omega * r.x)
}

fn rotate(angle: f32, r: Vector) -> Vector {
    let (s, c) = angle.sin_cos();
    Vector::new(c * r.x - s * r.y, s * r.x + c * r.y)
}

/// Bodies a model may have, torso included (the torques of one step live on the stack).
pub const MAX_BODIES: usize = 8;

/// Half the ground's length: the cheetah covers a few hundred metres an episode.
pub const GROUND_HALF_LENGTH: f32 = 5_000.0;

/// The window [`Env::scene`] shows, metres: it follows the torso's x, the ground's top
/// [`VIEW_BELOW_GROUND`] above its bottom edge.
pub const VIEW_WIDTH: f32 = 4.0;
pub const VIEW_HEIGHT: f32 = 2.5;
pub const VIEW_BELOW_GROUND: f32 = 0.3;
/// Ground tick marks: one every [`TICK_SPACING`] metres of world x, so motion shows while
/// the view follows the robot.
pub const TICK_SPACING: f32 = 1.0;
const TICK_HALF_WIDTH: f32 = 0.015;
const TICK_DEPTH: f32 = 0.1;
const JOINT_RADIUS: f32 = 0.025;

/// The suffix of a far-side link's name (walker's left leg), drawn in [`palette::OTHER`].
pub const FAR_SIDE_SUFFIX: &str = "_left";

/// A robot in its own rapier world.
pub struct Robot {
    model: &'static Model,
    world: PhysicsWorld,
    /// Torso first, then one per link.
    bodies: Vec<RigidBodyHandle>,
    /// A joint of the multibody (which holds every link).
    handle: MultibodyJointHandle,
    /// The multibody link id of each body, in `bodies` order.
    link_ids: Vec<usize>,
}

/// A fresh physics world for `model`: its step, solver and contact settings, and the
/// ground.
fn world_of(model: &Model) -> PhysicsWorld {
    let mut world = PhysicsWorld::new();
    let p = &mut world.integration_parameters;
    p.dt = model.physics_dt;
    p.num_solver_iterations = model.substeps;
    p.length_unit = 1.0;
    // rapier's CCD moves a fast link's body pose by itself, behind the multibody's back:
    // with it on, the cheetah's links drifted up to 4 cm off their joints under random
    // torques (the next step reads the moved root pose back). Speculative contacts
    // still keep links out of the ground.
    p.max_ccd_substeps = 0;
    p.normalized_prediction_distance = model.prediction_distance;
    let ground = world.insert_body(RigidBodyBuilder::fixed());
    world.insert_collider(
        ColliderBuilder::cuboid(GROUND_HALF_LENGTH, 1.0)
            .translation(Vector::new(0.0, -1.0))
            .friction(model.floor_friction)
            .friction_combine_rule(CoefficientCombineRule::Max),
        Some(ground),
    );
    world
}

/// The torso and every link as dynamic bodies (with MuJoCo's masses and inertias about
/// their origins) and their capsules; the handles in model order, torso first.
fn insert_bodies(world: &mut PhysicsWorld, model: &Model) -> Vec<RigidBodyHandle> {
    let mut bodies = Vec::with_capacity(model.links.len() + 1);
    let parts = std::iter::once((model.torso_capsules, model.torso, model.torso_friction)).chain(
        model.links.iter().map(|l| {
            (
                std::slice::from_ref(&l.part.capsule),
                l.part.inertial,
                l.friction,
            )
        }),
    );
    for (i, (capsules, inertial, friction)) in parts.enumerate() {
        let origin = model.origin(i);
        // Poses here do not matter: forward kinematics below places every body.
        let body = world.insert_body(
            RigidBodyBuilder::dynamic()
                .additional_mass_properties(MassProperties::new(
                    v(inertial.com) - origin,
                    inertial.mass,
                    inertial.inertia,
                ))
                .can_sleep(false),
        );
        for c in capsules {
            world.insert_collider(
                ColliderBuilder::capsule_from_endpoints(v(c.a) - origin, v(c.b) - origin, c.radius)
                    .density(0.0)
                    .friction(friction)
                    .friction_combine_rule(CoefficientCombineRule::Max),
                Some(body),
            );
        }
        bodies.push(body);
    }
    bodies
}

/// Every link's revolute joint to its parent, in one multibody; a joint's handle.
fn insert_joints(
    world: &mut PhysicsWorld,
    model: &Model,
    bodies: &[RigidBodyHandle],
) -> MultibodyJointHandle {
    let mut handle = None;
    for (i, link) in model.links.iter().enumerate() {
        let parent = link.parent.map_or(0, |p| p + 1);
        let r = link.range;
        let limits = if link.drive.sign > 0.0 {
            [r[0], r[1]]
        } else {
            [-r[1], -r[0]]
        };
        let joint = RevoluteJointBuilder::new()
            .local_anchor1(v(link.joint) - model.origin(parent))
            .local_anchor2(Vector::ZERO)
            .limits(limits)
            .contacts_enabled(false);
        handle = world.insert_multibody_joint(bodies[parent], bodies[i + 1], joint);
        assert!(
            handle.is_some(),
            "{}: a tree is a valid multibody",
            link.name
        );
    }
    handle.unwrap_or_else(|| unreachable!("every model has a link"))
}

impl Robot {
    /// Builds a fresh world with the robot in MuJoCo state (`qpos`, `qvel`). A fresh world
    /// per episode keeps no solver warm start from the last one, so a seed alone fixes the
    /// trajectory.
    pub fn new(model: &'static Model, qpos: &[f32], qvel: &[f32]) -> Self {
        assert_eq!(qpos.len(), model.nq(), "qpos length");
        assert_eq!(qvel.len(), model.nq(), "qvel length");
        assert!(
            model.links.len() < MAX_BODIES,
            "a model has at most {} links below its torso",
            MAX_BODIES - 1
        );
        let mut world = world_of(model);
        let bodies = insert_bodies(&mut world, model);
        let handle = insert_joints(&mut world, model, &bodies);
        let mut robot = Self {
            model,
            world,
            bodies,
            handle,
            link_ids: Vec::new(),
        };
        robot.set_state(qpos, qvel);
        robot
    }

    fn multibody(&self) -> &Multibody {
        self.world
            .multibody_joints
            .get(self.handle)
            .unwrap_or_else(|| unreachable!("the robot's joints are never removed"))
            .0
    }

    /// Writes MuJoCo state into the fresh multibody (every coordinate still 0).
    fn set_state(&mut self, qpos: &[f32], qvel: &[f32]) {
        let model = self.model;
        let PhysicsWorld {
            bodies,
            colliders,
            multibody_joints,
            ..
        } = &mut self.world;
        // The first forward kinematics below must see the links' COMs.
        for &h in &self.bodies {
            bodies[h].recompute_mass_properties_from_colliders(colliders);
        }
        let (mb, _) = multibody_joints
            .get_mut(self.handle)
            .unwrap_or_else(|| unreachable!("the joint was just inserted"));
        mb.set_self_contacts_enabled(model.self_contacts == SelfContacts::NonAdjacent);
        mb.forward_kinematics(bodies, false);
        let n = model.nq();
        assert_eq!(mb.ndofs(), n, "a free torso and one coordinate per link");
        self.link_ids = self
            .bodies
            .iter()
            .map(|&h| {
                mb.links()
                    .position(|l| l.rigid_body_handle() == h)
                    .unwrap_or_else(|| unreachable!("every body is a link"))
            })
            .collect();
        let (disp, vel) = to_rapier(model, qpos, qvel);
        // Coordinates are laid out by link insertion order: the root's three first, then
        // one per link in the order the joints were inserted (the model's order).
        mb.apply_displacements(&disp);
        mb.generalized_velocity_mut().copy_from_slice(&vel);
        let mut damping = vec![0.0; n];
        let mut armature = vec![0.0; n];
        for (i, l) in model.links.iter().enumerate() {
            damping[3 + i] = l.drive.damping;
            armature[3 + i] = l.drive.armature;
        }
        mb.damping_mut().copy_from_slice(&damping);
        mb.armature_mut().copy_from_slice(&armature);
        for (i, l) in model.links.iter().enumerate() {
            if l.drive.stiffness != 0.0 {
                let id = self.link_ids[i + 1];
                if let Some(link) = mb.link_mut(id) {
                    // Axis 2 is a 2D revolute joint's angle; the spring rests at angle 0.
                    link.joint.set_spring(2, l.drive.stiffness, 0.0);
                }
            }
        }
        mb.forward_kinematics(bodies, false);
        mb.update_rigid_bodies(bodies, true);
    }

    /// The MuJoCo state (`qpos`, `qvel`, each [`Model::nq`] long).
    pub fn state(&self, qpos: &mut [f32], qvel: &mut [f32]) {
        let mb = self.multibody();
        let model = self.model;
        let c = mb.root().joint.coords();
        let g = mb.generalized_velocity();
        let theta = c[2];
        let omega = g[2];
        let arm = rotate(theta, model.com_offset());
        let pivot = Vector::new(c[0], c[1]) - arm;
        let vpivot = Vector::new(g[0], g[1]) - cross(omega, arm);
        qpos[0] = pivot.x - model.pivot[0];
        qpos[1] = pivot.y - model.z_offset;
        qpos[2] = model.pitch_sign * theta;
        qvel[0] = vpivot.x;
        qvel[1] = vpivot.y;
        qvel[2] = model.pitch_sign * omega;
        for (i, l) in model.links.iter().enumerate() {
            let id = self.link_ids[i + 1];
            let link = mb
                .link(id)
                .unwrap_or_else(|| unreachable!("link ids are valid"));
            qpos[3 + i] = l.drive.sign * link.joint.coords()[2];
            qvel[3 + i] = l.drive.sign * g[link.assembly_id()];
        }
    }

    /// One env step: the model's rapier steps with joint torques `gear * action` (the
    /// action already clipped to [-1, 1]).
    pub fn step(&mut self, action: &[f32]) {
        let model = self.model;
        let mut torque = [0.0f32; MAX_BODIES];
        let torque = &mut torque[..=model.links.len()];
        for (i, l) in model.links.iter().enumerate() {
            let tau = l.drive.sign * l.drive.gear * action[i];
            torque[i + 1] += tau;
            torque[l.parent.map_or(0, |p| p + 1)] -= tau;
        }
        // User torques persist across steps: set them once, they hold for the frame skip.
        for (&h, &t) in self.bodies.iter().zip(torque.iter()) {
            let b = &mut self.world.bodies[h];
            b.reset_torques(false);
            b.add_torque(t, false);
        }
        for _ in 0..model.physics_steps {
            self.world.step();
        }
    }

    /// rapier quarantined a body (its state became non-finite).
    pub fn blew_up(&self) -> bool {
        !self.world.quarantine().is_empty()
    }

    /// The world pose of every body, torso first (for tests and pictures).
    pub fn poses(&self) -> Vec<Pose> {
        self.bodies
            .iter()
            .map(|&h| *self.world.bodies[h].position())
            .collect()
    }

    /// Every capsule in world coordinates, with the index of its body (0 the torso, `i`
    /// link `i - 1`): the model's capsules moved by their bodies' current poses.
    pub fn world_capsules(&self) -> Vec<(usize, Capsule)> {
        let poses = self.poses();
        let model = self.model;
        let capsules = std::iter::once(model.torso_capsules).chain(
            model
                .links
                .iter()
                .map(|l| std::slice::from_ref(&l.part.capsule)),
        );
        let mut out = Vec::with_capacity(model.links.len() + model.torso_capsules.len());
        for (i, caps) in capsules.enumerate() {
            let origin = model.origin(i);
            let at = |p: [f32; 2]| {
                let w = poses[i].transform_point(v(p) - origin);
                [w.x, w.y]
            };
            for c in caps {
                out.push((
                    i,
                    Capsule {
                        a: at(c.a),
                        b: at(c.b),
                        radius: c.radius,
                    },
                ));
            }
        }
        out
    }

    /// The largest distance between a joint's point as seen from its parent and from its
    /// child: 0 for joined bodies, up to rounding.
    pub fn joint_gap(&self) -> f32 {
        let poses = self.poses();
        let model = self.model;
        model
            .links
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let parent = l.parent.map_or(0, |p| p + 1);
                let anchor = v(l.joint) - model.origin(parent);
                let from_parent = poses[parent].transform_point(anchor);
                let from_child = poses[i + 1].translation;
                (from_parent - from_child).length()
            })
            .fold(0.0, f32::max)
    }

    /// The lowest point of any capsule (metres above the ground's top).
    pub fn lowest_point(&self) -> f32 {
        let poses = self.poses();
        let model = self.model;
        let capsules = std::iter::once(model.torso_capsules)
            .chain(
                model
                    .links
                    .iter()
                    .map(|l| std::slice::from_ref(&l.part.capsule)),
            )
            .enumerate();
        let mut low = f32::INFINITY;
        for (i, caps) in capsules {
            let origin = model.origin(i);
            for c in caps {
                for p in [c.a, c.b] {
                    let w = poses[i].transform_point(v(p) - origin);
                    low = low.min(w.y - c.radius);
                }
            }
        }
        low
    }
}

/// MuJoCo (`qpos`, `qvel`) to rapier generalized coordinates and velocities.
fn to_rapier(model: &Model, qpos: &[f32], qvel: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let theta = model.pitch_sign * qpos[2];
    let omega = model.pitch_sign * qvel[2];
    let arm = rotate(theta, model.com_offset());
    let pivot = Vector::new(qpos[0] + model.pivot[0], qpos[1] + model.z_offset);
    let com = pivot + arm;
    let vcom = Vector::new(qvel[0], qvel[1]) + cross(omega, arm);
    let mut disp = vec![com.x, com.y, theta];
    let mut vel = vec![vcom.x, vcom.y, omega];
    for (i, l) in model.links.iter().enumerate() {
        disp.push(l.drive.sign * qpos[3 + i]);
        vel.push(l.drive.sign * qvel[3 + i]);
    }
    (disp, vel)
}

/// How reset perturbs the velocities.
#[derive(Debug, Clone, Copy)]
pub enum VelocityNoise {
    /// `U(-scale, scale)` (Hopper-v5, Walker2d-v5).
    Uniform,
    /// `scale * N(0, 1)` (HalfCheetah-v5).
    Normal,
}

/// Gymnasium v5's task over a [`Model`].
pub struct Task {
    pub id: &'static str,
    pub model: &'static Model,
    /// MuJoCo's `init_qpos`.
    pub init_qpos: &'static [f32],
    pub reset_noise: f32,
    pub velocity_noise: VelocityNoise,
    pub forward_weight: f32,
    pub ctrl_cost_weight: f32,
    /// Paid every step the robot is healthy (0 for the cheetah).
    pub healthy_reward: f32,
    /// Whether an unhealthy state ends the episode (`terminated`).
    pub terminates: bool,
    /// The health rule, on the MuJoCo state after the step.
    pub healthy: fn(qpos: &[f32], qvel: &[f32]) -> bool,
    /// Velocities in the observation are clipped to +-this (`f32::INFINITY`: not clipped).
    pub obs_velocity_clip: f32,
    pub max_steps: u32,
    pub spec: fn() -> EnvSpec,
}

impl Task {
    pub fn obs_dim(&self) -> usize {
        2 * self.model.nq() - 1
    }

    /// Gymnasium's observation: `qpos[1..]`, then `qvel` (clipped for hopper and walker).
    pub fn observe(&self, qpos: &[f32], qvel: &[f32], obs: &mut [f32]) {
        let n = self.model.nq();
        obs[..n - 1].copy_from_slice(&qpos[1..]);
        let c = self.obs_velocity_clip;
        for (o, &q) in obs[n - 1..2 * n - 1].iter_mut().zip(qvel) {
            *o = q.clamp(-c, c);
        }
    }

    /// `forward_weight * dx / dt + healthy_reward * healthy - ctrl_cost_weight * |a|^2`,
    /// with the action as given (unclipped), as Gymnasium computes it.
    pub fn reward(&self, x_before: f32, x_after: f32, healthy: bool, action: &[f32]) -> f32 {
        let velocity = (x_after - x_before) / self.model.step_dt();
        let ctrl: f32 = action.iter().map(|a| a * a).sum();
        self.forward_weight * velocity + if healthy { self.healthy_reward } else { 0.0 }
            - self.ctrl_cost_weight * ctrl
    }

    /// Draws a reset state: `init_qpos + U(+-noise)`, velocities per [`VelocityNoise`].
    pub fn reset_state(&self, seed: u64) -> (Vec<f32>, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let s = self.reset_noise;
        let qpos: Vec<f32> = self
            .init_qpos
            .iter()
            .map(|&q| q + rng.random_range(-s..s))
            .collect();
        let qvel = (0..self.model.nq())
            .map(|_| match self.velocity_noise {
                VelocityNoise::Uniform => rng.random_range(-s..s),
                VelocityNoise::Normal => {
                    let z: f32 = StandardNormal.sample(&mut rng);
                    s * z
                }
            })
            .collect();
        (qpos, qvel)
    }
}

/// A legged env: a [`Task`] stepped on a [`Robot`].
pub struct Legged {
    task: &'static Task,
    spec: EnvSpec,
    /// The robot of the last episode, kept after it ends so [`Env::scene`] shows its end.
    robot: Option<Robot>,
    /// An episode is under way (`step` may be called).
    running: bool,
    qpos: Vec<f32>,
    qvel: Vec<f32>,
    steps: u32,
    clipped: Vec<f32>,
}

impl Legged {
    pub fn new(task: &'static Task) -> Self {
        let n = task.model.nq();
        Self {
            task,
            spec: (task.spec)(),
            robot: None,
            running: false,
            qpos: vec![0.0; n],
            qvel: vec![0.0; n],
            steps: 0,
            clipped: vec![0.0; task.model.act_dim()],
        }
    }

    /// Starts an episode from MuJoCo state (`qpos`, `qvel`); writes the observation.
    pub fn start(&mut self, qpos: &[f32], qvel: &[f32], obs: &mut [f32]) {
        let robot = Robot::new(self.task.model, qpos, qvel);
        robot.state(&mut self.qpos, &mut self.qvel);
        self.task.observe(&self.qpos, &self.qvel, obs);
        self.robot = Some(robot);
        self.running = true;
        self.steps = 0;
    }

    /// The robot of the last episode (kept after it ends, for [`Env::scene`]), if any.
    pub fn robot(&self) -> Option<&Robot> {
        self.robot.as_ref()
    }

    /// The MuJoCo state after the last reset or step.
    pub fn state(&self) -> (&[f32], &[f32]) {
        (&self.qpos, &self.qvel)
    }
}

impl Env for Legged {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let (qpos, qvel) = self.task.reset_state(seed);
        self.start(&qpos, &qvel, obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        let id = self.spec.id;
        let clipped = clip_action(&self.spec, action, &mut self.clipped)?;
        let Some(mut robot) = self.robot.take_if(|_| self.running) else {
            return Err(EnvError::NotRunning { env: id });
        };
        let x_before = self.qpos[0];
        robot.step(&self.clipped);
        self.steps += 1;
        if robot.blew_up() {
            return Err(EnvError::NonFiniteState {
                env: id,
                step: self.steps,
            });
        }
        robot.state(&mut self.qpos, &mut self.qvel);
        ensure_finite(&self.qpos, id, self.steps)?;
        ensure_finite(&self.qvel, id, self.steps)?;
        self.task.observe(&self.qpos, &self.qvel, obs);
        let healthy = (self.task.healthy)(&self.qpos, &self.qvel);
        let terminated = self.task.terminates && !healthy;
        let truncated = !terminated && self.steps >= self.task.max_steps;
        self.running = !(terminated || truncated);
        self.robot = Some(robot);
        Ok(StepOutcome {
            reward: self.task.reward(x_before, self.qpos[0], healthy, action),
            terminated,
            truncated,
            info: StepInfo {
                distance: 0.0,
                success: !terminated,
                clipped,
                blocked: false,
            },
        })
    }

    /// The ground (the top of the physics' ground box at y = 0) with tick marks every
    /// metre, and every capsule of the robot at its body's current pose (a segment as
    /// wide as the capsule, a disk when it has no length), far-side links (walker's left
    /// leg) first in [`palette::OTHER`], then the joints. The view is a fixed window
    /// centred on the torso's x; the effector is the torso's centre of mass. Before the
    /// first reset: the ground only, the view where the torso stands at reset.
    fn scene(&self) -> Scene {
        let model = self.task.model;
        let robot = self.robot.as_ref();
        let poses = robot.map(Robot::poses);
        let torso = poses
            .as_ref()
            .map_or(v(model.torso.com), |p| p[0].translation);
        let cx = if torso.x.is_finite() { torso.x } else { 0.0 };
        let view = [
            cx - VIEW_WIDTH / 2.0,
            -VIEW_BELOW_GROUND,
            cx + VIEW_WIDTH / 2.0,
            VIEW_HEIGHT - VIEW_BELOW_GROUND,
        ];
        let mut s = Scene::new(view);
        // The ground box: [-GROUND_HALF_LENGTH, GROUND_HALF_LENGTH] x [-2, 0].
        let ground = [-GROUND_HALF_LENGTH, -2.0, GROUND_HALF_LENGTH, 0.0];
        if let Some(g) = scene::clip_rect(ground, view, palette::WALL) {
            s.push(g);
        }
        let first = ((view[0] + TICK_HALF_WIDTH) / TICK_SPACING).ceil() as i64;
        let last = ((view[2] - TICK_HALF_WIDTH) / TICK_SPACING).floor() as i64;
        for k in first..=last {
            let x = k as f32 * TICK_SPACING;
            if x.abs() + TICK_HALF_WIDTH <= GROUND_HALF_LENGTH {
                s.push(scene::Shape::Rect {
                    min: [x - TICK_HALF_WIDTH, -TICK_DEPTH],
                    max: [x + TICK_HALF_WIDTH, 0.0],
                    fill: palette::BACKGROUND,
                });
            }
        }
        let (Some(robot), Some(poses)) = (robot, poses) else {
            return s;
        };
        let far = |body: usize| body > 0 && model.links[body - 1].name.ends_with(FAR_SIDE_SUFFIX);
        let capsules = robot.world_capsules();
        for far_pass in [true, false] {
            for &(_, c) in capsules.iter().filter(|(b, _)| far(*b) == far_pass) {
                let colour = if far_pass {
                    palette::OTHER
                } else {
                    palette::BODY
                };
                s.push(if c.a == c.b {
                    scene::Shape::disk(c.a, c.radius, colour)
                } else {
                    scene::Shape::Segment {
                        a: c.a,
                        b: c.b,
                        width: 2.0 * c.radius,
                        colour,
                    }
                });
            }
        }
        // A link's frame sits on its joint.
        for p in &poses[1..] {
            let j = p.translation;
            s.push(scene::Shape::disk([j.x, j.y], JOINT_RADIUS, palette::JOINT));
        }
        s.effector = Some([torso.x, torso.y]);
        s
    }
}

/// The [`EnvSpec`] of a legged task: actions in [-1, 1], success = not fallen.
pub fn spec(
    task: &Task,
    reference: &'static str,
    reward: &'static str,
    observation: &'static str,
) -> EnvSpec {
    let ad = task.model.act_dim();
    EnvSpec {
        id: task.id,
        obs_dim: task.obs_dim(),
        act_dim: ad,
        action_low: vec![-1.0; ad],
        action_high: vec![1.0; ad],
        step_dt: task.model.step_dt(),
        frame_skip: task.model.physics_steps,
        max_episode_steps: task.max_steps,
        success_radius: 0.0,
        loose_success_radius: 0.0,
        success: crate::SuccessRule::Survived,
        reference,
        reward,
        observation,
        blocked: crate::BlockedReport {
            label: "ended blocked",
            meaning: "never: the robot has no obstacle",
            always: false,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{cheetah, hopper, walker};

    const TASKS: [&Task; 3] = [&hopper::TASK, &walker::TASK, &cheetah::TASK];

    fn random_actions(n: usize, dim: usize, seed: u64) -> Vec<Vec<f32>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect()
    }

    #[test]
    fn specs_have_gymnasiums_dims_and_times() {
        let dims = [(hopper::ID, 11, 3, 0.008), (walker::ID, 17, 6, 0.008)];
        for (id, od, ad, dt) in dims.into_iter().chain([(cheetah::ID, 17, 6, 0.05)]) {
            let s = crate::spec(id).unwrap();
            assert_eq!(
                (s.obs_dim, s.act_dim, s.max_episode_steps),
                (od, ad, 1000),
                "{id}"
            );
            assert!((s.step_dt - dt).abs() < 1e-7, "{id}: {}", s.step_dt);
            let env = crate::make(id).unwrap();
            assert_eq!(env.spec(), &s);
        }
        assert_eq!(hopper::OBS_DIM, hopper::TASK.obs_dim());
        assert_eq!(walker::ACT_DIM, walker::MODEL.act_dim());
    }

    #[test]
    fn a_seed_fixes_the_trajectory() {
        for task in TASKS {
            let run = |seed| {
                let mut env = Legged::new(task);
                let mut obs = vec![0.0; task.obs_dim()];
                env.reset(seed, &mut obs);
                let mut trace = obs.clone();
                for a in random_actions(200, task.model.act_dim(), 9) {
                    let out = env.step(&a, &mut obs).unwrap();
                    trace.extend_from_slice(&obs);
                    trace.push(out.reward);
                    if out.done() {
                        break;
                    }
                }
                trace
            };
            assert_eq!(run(3), run(3), "{}", task.id);
            assert_ne!(run(3), run(4), "{}", task.id);
        }
    }

    /// The state written at reset is the state the physics holds (and the next step
    /// starts from), whatever the pitch and the cheetah's COM offset.
    #[test]
    fn the_reset_state_is_the_physics_state() {
        for task in TASKS {
            let n = task.model.nq();
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let mut qpos: Vec<f32> = task.init_qpos.to_vec();
            qpos[0] += 0.3;
            qpos[1] += 0.8;
            qpos[2] = 0.15;
            let mut qvel: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            for (i, l) in task.model.links.iter().enumerate() {
                qpos[3 + i] = 0.5 * (l.range[0] + l.range[1]);
                qvel[3 + i] *= 0.5;
            }
            let robot = Robot::new(task.model, &qpos, &qvel);
            let (mut q, mut qd) = (vec![0.0; n], vec![0.0; n]);
            robot.state(&mut q, &mut qd);
            for i in 0..n {
                assert!((q[i] - qpos[i]).abs() < 1e-5, "{} qpos[{i}] {q:?}", task.id);
                assert!(
                    (qd[i] - qvel[i]).abs() < 1e-5,
                    "{} qvel[{i}] {qd:?}",
                    task.id
                );
            }
            // The pivot MuJoCo's root joints sit at is where qpos puts it.
            let m = task.model;
            let torso = robot.poses()[0];
            let pivot = torso.transform_point(v(m.pivot) - v(m.torso.com));
            assert!(
                (pivot.x - (qpos[0] + m.pivot[0])).abs() < 1e-5,
                "{}",
                task.id
            );
            assert!(
                (pivot.y - (qpos[1] + m.z_offset)).abs() < 1e-5,
                "{}",
                task.id
            );
            assert!((torso.rotation.angle() - m.pitch_sign * qpos[2]).abs() < 1e-5);
            assert!(robot.joint_gap() < 1e-5, "{}", task.id);
            // The first observation is Gymnasium's: qpos without x, then qvel.
            let mut env = Legged::new(task);
            let mut obs = vec![0.0; task.obs_dim()];
            env.start(&qpos, &qvel, &mut obs);
            assert_eq!(env.state().0, &q[..]);
            assert_eq!(&obs[..n - 1], &q[1..]);
        }
    }

    /// Before any contact, a robot with zero torques falls as one body: its root height
    /// follows the parabola (rapier's semi-implicit Euler, exactly), its pitch holds.
    #[test]
    fn free_fall_follows_gravity() {
        for task in TASKS {
            let n = task.model.nq();
            let mut qpos = task.init_qpos.to_vec();
            qpos[1] += 3.0;
            qpos[2] = 0.1;
            let mut robot = Robot::new(task.model, &qpos, &vec![0.0; n]);
            let steps = 10;
            for _ in 0..steps {
                robot.step(&vec![0.0; task.model.act_dim()]);
            }
            let (mut q, mut qd) = (vec![0.0; n], vec![0.0; n]);
            robot.state(&mut q, &mut qd);
            let h = task.model.physics_dt / task.model.substeps as f32;
            let k = (steps as u32 * task.model.physics_steps) as f32 * task.model.substeps as f32;
            let drop = 9.81 * h * h * k * (k + 1.0) / 2.0;
            assert!(
                ((qpos[1] - q[1]) - drop).abs() < 0.01 * drop,
                "{}: fell {} not {drop}",
                task.id,
                qpos[1] - q[1]
            );
            assert!((q[2] - 0.1).abs() < 1e-3, "{}: pitch {}", task.id, q[2]);
            assert!(q[0].abs() < 1e-3, "{}: drifted to x {}", task.id, q[0]);
        }
    }

    /// One link of mass 1.5 kg (COM 0.2 m out, inertia 0.03 about it) on a torso a million
    /// times heavier, in zero gravity and far from the floor, with `drive`'s passive terms:
    /// the joint angle and rate after each of `steps` physics steps of `dt` from
    /// `(theta0, omega0)`, with the inertia about the joint (armature included).
    fn one_joint(
        drive: Drive,
        dt: f32,
        theta0: f32,
        omega0: f32,
        steps: usize,
    ) -> (f32, Vec<(f32, f32)>) {
        let link = Link::new(
            "arm",
            None,
            [0.0, 0.0],
            [-3.0, 3.0],
            drive,
            Part {
                capsule: Capsule {
                    a: [0.0, 0.0],
                    b: [0.4, 0.0],
                    radius: 0.03,
                },
                inertial: Inertial {
                    mass: 1.5,
                    com: [0.2, 0.0],
                    inertia: 0.03,
                },
            },
            0.4,
        );
        let links: &'static [Link] = Box::leak(Box::new([link]));
        let torso: &'static [Capsule] = Box::leak(Box::new([Capsule {
            a: [-0.4, 0.0],
            b: [0.0, 0.0],
            radius: 0.03,
        }]));
        let model: &'static Model = Box::leak(Box::new(Model {
            torso_capsules: torso,
            torso: Inertial {
                mass: 1.5e6,
                com: [-0.2, 0.0],
                inertia: 1e6,
            },
            torso_friction: 0.4,
            pivot: [-0.2, 0.0],
            z_offset: 0.0,
            pitch_sign: -1.0,
            links,
            floor_friction: 0.4,
            self_contacts: SelfContacts::None,
            physics_dt: dt,
            physics_steps: 1,
            substeps: 1,
            prediction_distance: 0.02,
        }));
        // Ten metres up: the floor is never near.
        let mut robot = Robot::new(model, &[0.0, 10.0, 0.0, theta0], &[0.0, 0.0, 0.0, omega0]);
        robot.world.gravity = Vector::ZERO;
        let (mut q, mut qd) = ([0.0f32; 4], [0.0f32; 4]);
        let mut path = Vec::with_capacity(steps);
        for _ in 0..steps {
            robot.step(&[0.0]);
            robot.state(&mut q, &mut qd);
            path.push((q[3], qd[3]));
        }
        (0.03 + 1.5 * 0.2 * 0.2 + drive.armature, path)
    }

    /// The passive terms of a joint against the hand solution of one joint: with the
    /// cheetah's bthigh spring, damping and armature (240 N m/rad, 6, 0.1) the free
    /// response of a damped oscillator, `theta(t) = e^(-zeta w t) (theta0 cos(w_d t) +
    /// zeta w theta0 / w_d sin(w_d t))` with `w = sqrt(k / I)`, `zeta = c / (2 sqrt(k I))`;
    /// with the hopper's damping and armature (1, 1) and no spring, a rate that decays as
    /// `omega0 e^(-c t / I)`; with the walker's (0.1, 0.01), the same. `I` is the link's
    /// inertia about the joint plus the armature: a wrong armature moves the period, a
    /// wrong damping the decay, a wrong stiffness both. rapier integrates the spring and
    /// damping implicitly, so the fine step (1 ms) keeps its error to a fraction of a
    /// percent of the oscillation.
    #[test]
    fn a_joints_damping_armature_and_spring_match_the_hand_solution() {
        let spring = Drive {
            sign: 1.0,
            gear: 1.0,
            damping: 6.0,
            armature: 0.1,
            stiffness: 240.0,
        };
        let theta0 = 0.3;
        // The largest error over 0.4 s (2.3 periods) against the hand solution.
        let error = |dt: f32| {
            let (inertia, path) = one_joint(spring, dt, theta0, 0.0, (0.4 / dt) as usize);
            let (k, c) = (spring.stiffness, spring.damping);
            let w = (k / inertia).sqrt();
            let zeta = c / (2.0 * (k * inertia).sqrt());
            let wd = w * (1.0 - zeta * zeta).sqrt();
            let mut worst = 0.0f32;
            for (i, &(theta, _)) in path.iter().enumerate() {
                let t = (i + 1) as f32 * dt;
                let want = (-zeta * w * t).exp()
                    * (theta0 * (wd * t).cos() + zeta * w * theta0 / wd * (wd * t).sin());
                worst = worst.max((theta - want).abs());
            }
            worst
        };
        // rapier's implicit spring and damping are first-order accurate: the error is a
        // couple of percent at 1 ms and halves with the step, so it converges to the hand
        // solution (measured: 4.6e-3 rad at 1 ms, 2.3e-3 at 0.5 ms; a missing armature or
        // damping is off by a tenth of a radian).
        let (coarse, fine) = (error(0.001), error(0.0005));
        assert!(
            coarse < 0.02 * theta0,
            "spring: off by up to {coarse} rad (of {theta0})"
        );
        assert!(
            fine < 0.55 * coarse,
            "spring: {fine} rad at 0.5 ms against {coarse} at 1 ms: not converging"
        );
        let dt = 0.0005;
        for (name, drive) in [
            (
                "hopper",
                Drive {
                    sign: 1.0,
                    gear: 1.0,
                    damping: 1.0,
                    armature: 1.0,
                    stiffness: 0.0,
                },
            ),
            (
                "walker",
                Drive {
                    sign: 1.0,
                    gear: 1.0,
                    damping: 0.1,
                    armature: 0.01,
                    stiffness: 0.0,
                },
            ),
        ] {
            let omega0 = 1.0;
            let (inertia, path) = one_joint(drive, dt, 0.0, omega0, 1000);
            for (i, &(_, omega)) in path.iter().enumerate().step_by(100) {
                let t = (i + 1) as f32 * dt;
                let want = omega0 * (-drive.damping * t / inertia).exp();
                assert!(
                    (omega - want).abs() < 0.003 * omega0,
                    "{name}: rate {omega} at {t} s, not {want}"
                );
            }
        }
    }

    /// Ten thousand steps of random and bang-bang torques (no termination: the robot falls
    /// and flails on the ground): the state stays finite, the links joined, above the
    /// floor and on the ground.
    #[test]
    fn extreme_actions_keep_the_robot_whole() {
        for task in TASKS {
            let m = task.model;
            let (qpos, qvel) = task.reset_state(1);
            let mut robot = Robot::new(m, &qpos, &qvel);
            let (mut q, mut qd) = (vec![0.0; m.nq()], vec![0.0; m.nq()]);
            let mut rng = ChaCha8Rng::seed_from_u64(2);
            let mut a = vec![0.0; m.act_dim()];
            let (mut low, mut high, mut fastest) = (f32::INFINITY, 0.0f32, 0.0f32);
            for t in 0..10_000 {
                for (i, x) in a.iter_mut().enumerate() {
                    *x = if t < 5_000 {
                        rng.random_range(-1.0..1.0)
                    } else if (t / (3 + i)) % 2 == 0 {
                        1.0
                    } else {
                        -1.0
                    };
                }
                robot.step(&a);
                assert!(!robot.blew_up(), "{} quarantined at {t}", task.id);
                robot.state(&mut q, &mut qd);
                assert!(
                    q.iter().chain(&qd).all(|x| x.is_finite()),
                    "{} at {t}",
                    task.id
                );
                let gap = robot.joint_gap();
                assert!(gap < 1e-3, "{}: joints {gap} m apart at {t}", task.id);
                low = low.min(robot.lowest_point());
                high = high.max(q[1] + m.z_offset);
                fastest = qd.iter().fold(fastest, |f, x| f.max(x.abs()));
            }
            assert!(low > -0.05, "{}: sank {low} m into the floor", task.id);
            assert!(high < 2.0, "{}: flew to {high} m", task.id);
            assert!(fastest < 200.0, "{}: a rate of {fastest}", task.id);
        }
    }

    #[test]
    fn torques_turn_the_joints_their_mujoco_way() {
        for task in TASKS {
            let m = task.model;
            for (i, l) in m.links.iter().enumerate() {
                // Mid-range, in the air: a positive action raises MuJoCo's angle.
                let mut qpos = task.init_qpos.to_vec();
                qpos[1] += 2.0;
                qpos[3 + i] = 0.5 * (l.range[0] + l.range[1]);
                let mut robot = Robot::new(m, &qpos, &vec![0.0; m.nq()]);
                let mut a = vec![0.0; m.act_dim()];
                a[i] = 1.0;
                robot.step(&a);
                let (mut q, mut qd) = (vec![0.0; m.nq()], vec![0.0; m.nq()]);
                robot.state(&mut q, &mut qd);
                assert!(
                    qd[3 + i] > 0.1,
                    "{} {}: rate {}",
                    task.id,
                    l.name,
                    qd[3 + i]
                );
                assert!(q[3 + i] > qpos[3 + i], "{} {}", task.id, l.name);
            }
        }
    }

    /// rapier's limits act once a joint is past them, so a joint swung into its limit at
    /// full torque overshoots by about its rate times the step (MuJoCo's soft limits give
    /// way too): under 0.04 rad with hopper's and walker's 2 ms steps (walker's light feet
    /// reach 0.021), 0.08 rad with the cheetah's 10 ms (0.058), and never through.
    #[test]
    fn joint_limits_hold_under_full_torque() {
        for (task, slack) in [
            (&hopper::TASK, 0.04),
            (&walker::TASK, 0.04),
            (&cheetah::TASK, 0.08),
        ] {
            let m = task.model;
            let mut worst = 0.0f32;
            for sign in [1.0f32, -1.0] {
                let (qpos, qvel) = task.reset_state(0);
                let mut qpos = qpos;
                qpos[1] += 2.0;
                let mut robot = Robot::new(m, &qpos, &qvel);
                let (mut q, mut qd) = (vec![0.0; m.nq()], vec![0.0; m.nq()]);
                for _ in 0..40 {
                    robot.step(&vec![sign; m.act_dim()]);
                    robot.state(&mut q, &mut qd);
                    for (i, l) in m.links.iter().enumerate() {
                        let over = (l.range[0] - q[3 + i]).max(q[3 + i] - l.range[1]);
                        worst = worst.max(over);
                        assert!(
                            over < slack,
                            "{} {} at {} outside {:?}",
                            task.id,
                            l.name,
                            q[3 + i],
                            l.range
                        );
                    }
                }
                // Held at the limit, the joints settle back within it.
                for (i, l) in m.links.iter().enumerate() {
                    let over = (l.range[0] - q[3 + i]).max(q[3 + i] - l.range[1]);
                    assert!(
                        over < slack / 2.0,
                        "{} {} rests {over} past",
                        task.id,
                        l.name
                    );
                }
            }
            eprintln!("{}: worst overshoot {worst} rad", task.id);
            assert!(worst > 0.0, "{}: full torque reaches the limits", task.id);
        }
    }

    #[test]
    fn reward_is_velocity_health_and_control_cost() {
        // Hand-made: 8 mm forward in one 0.008 s hopper step at full thigh action.
        let r = hopper::TASK.reward(0.0, 0.008, true, &[1.0, 0.0, 0.0]);
        assert!((r - (1.0 + 1.0 - 1e-3)).abs() < 1e-6, "{r}");
        assert_eq!(hopper::TASK.reward(0.0, 0.0, false, &[0.0; 3]), 0.0);
        let r = cheetah::TASK.reward(1.0, 1.1, true, &[0.5; 6]);
        assert!((r - (0.1 / 0.05 - 0.1 * 1.5)).abs() < 1e-5, "{r}");
        let r = walker::TASK.reward(0.0, -0.008, true, &[2.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!((r - (-1.0 + 1.0 - 4e-3)).abs() < 1e-6, "{r}");
        // Through a step: the reward is rebuilt from the state before and after, with the
        // control cost on the action as given (2.0 is clipped for the physics only).
        for task in TASKS {
            let mut env = Legged::new(task);
            let mut obs = vec![0.0; task.obs_dim()];
            env.reset(7, &mut obs);
            let mut a = vec![0.3; task.model.act_dim()];
            a[0] = 2.0;
            for _ in 0..5 {
                let x0 = env.state().0[0];
                let out = env.step(&a, &mut obs).unwrap();
                let (q, qd) = env.state();
                let healthy = (task.healthy)(q, qd);
                let want = task.forward_weight * (q[0] - x0) / task.model.step_dt()
                    + if healthy { task.healthy_reward } else { 0.0 }
                    - task.ctrl_cost_weight * a.iter().map(|x| x * x).sum::<f32>();
                assert!((out.reward - want).abs() < 1e-4, "{}", task.id);
                assert_eq!(out.info.clipped, 1);
            }
        }
    }

    #[test]
    fn health_rules_are_gymnasiums() {
        let q = [0.0, 1.25, 0.0, 0.0, 0.0, 0.0];
        let qd = [0.0; 6];
        assert!(hopper::healthy(&q, &qd));
        let with = |i: usize, x: f32| {
            let mut q = q;
            q[i] = x;
            q
        };
        assert!(!hopper::healthy(&with(1, 0.7), &qd), "z > 0.7, strictly");
        assert!(hopper::healthy(&with(1, 0.71), &qd));
        assert!(!hopper::healthy(&with(2, 0.2), &qd), "|pitch| < 0.2");
        assert!(!hopper::healthy(&with(2, -0.21), &qd));
        let mut fast = qd;
        fast[0] = 100.0;
        assert!(!hopper::healthy(&q, &fast), "every velocity in (-100, 100)");
        // x and z are outside hopper's state check: only the elements from pitch on.
        assert!(hopper::healthy(&with(0, 500.0), &qd));
        let w = [0.0, 1.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let wd = [0.0; 9];
        let wwith = |i: usize, x: f32| {
            let mut q = w;
            q[i] = x;
            q
        };
        assert!(walker::healthy(&w, &wd));
        assert!(!walker::healthy(&wwith(1, 0.8), &wd));
        assert!(!walker::healthy(&wwith(1, 2.0), &wd));
        assert!(!walker::healthy(&wwith(2, 1.0), &wd));
        assert!(walker::healthy(&wwith(2, -0.99), &wd));
        let mut wfast = wd;
        wfast[4] = 1e4;
        assert!(
            walker::healthy(&w, &wfast),
            "walker has no state-range check"
        );
    }

    #[test]
    fn falling_terminates_and_the_cheetah_runs_to_its_limit() {
        for task in [&hopper::TASK, &walker::TASK] {
            // Pitched past the healthy range: the first step terminates, unsuccessfully.
            let mut qpos = task.init_qpos.to_vec();
            qpos[2] = 1.1;
            let mut env = Legged::new(task);
            let mut obs = vec![0.0; task.obs_dim()];
            env.start(&qpos, &vec![0.0; task.model.nq()], &mut obs);
            let out = env
                .step(&vec![0.0; task.model.act_dim()], &mut obs)
                .unwrap();
            assert!(
                out.terminated && !out.truncated && !out.info.success,
                "{}",
                task.id
            );
            assert!(
                (out.reward - qpos_dx(&env, &qpos)).abs() < 1e-4,
                "{}",
                task.id
            );
            assert!(matches!(
                env.step(&vec![0.0; task.model.act_dim()], &mut obs),
                Err(EnvError::NotRunning { .. })
            ));
        }
        let mut env = Legged::new(&cheetah::TASK);
        let mut obs = vec![0.0; 17];
        env.reset(0, &mut obs);
        let actions = random_actions(1000, 6, 1);
        for (t, a) in actions.iter().enumerate() {
            let out = env.step(a, &mut obs).unwrap();
            assert!(!out.terminated);
            assert_eq!(out.truncated, t == 999);
            assert!(out.info.success);
        }
    }

    /// The forward-velocity term alone of the last step (the fallen robot earns no health
    /// reward and the zero action costs nothing).
    fn qpos_dx(env: &Legged, before: &[f32]) -> f32 {
        (env.state().0[0] - before[0]) / env.task.model.step_dt()
    }

    #[test]
    fn nan_actions_are_refused() {
        for task in TASKS {
            let mut env = Legged::new(task);
            let mut obs = vec![0.0; task.obs_dim()];
            env.reset(0, &mut obs);
            let mut a = vec![0.0; task.model.act_dim()];
            a[1] = f32::NAN;
            assert!(matches!(
                env.step(&a, &mut obs),
                Err(EnvError::NonFiniteAction { index: 1, .. })
            ));
        }
    }

    /// The view follows the torso and holds every shape after 20 steps; the capsules are
    /// drawn where the bodies are (their lowest edge is the robot's lowest point); walker's
    /// left leg is told apart; a fallen robot's last frame is still drawn.
    #[test]
    fn the_scene_follows_the_torso_and_draws_every_capsule() {
        use crate::scene::{Shape, tests::inside};
        for task in TASKS {
            let m = task.model;
            let mut env = Legged::new(task);
            let before = env.scene();
            assert!(
                before.effector.is_none() && !before.shapes.is_empty(),
                "{}",
                task.id
            );
            let mut obs = vec![0.0; task.obs_dim()];
            env.reset(1, &mut obs);
            for a in random_actions(20, m.act_dim(), 4) {
                env.step(&a, &mut obs).unwrap();
            }
            let s = env.scene();
            let robot = env.robot().unwrap();
            let torso = robot.poses()[0].translation;
            let [x0, y0, x1, y1] = s.view;
            assert!(
                ((x0 + x1) / 2.0 - torso.x).abs() < 1e-4,
                "{}: view {:?}",
                task.id,
                s.view
            );
            assert!((x1 - x0 - VIEW_WIDTH).abs() < 1e-4 && (y1 - y0 - VIEW_HEIGHT).abs() < 1e-4);
            assert!(torso.x.abs() > 0.01, "{}: the robot moved", task.id);
            assert_eq!(s.effector, Some([torso.x, torso.y]));
            for sh in &s.shapes {
                assert!(
                    inside(sh, s.view, 1e-4),
                    "{}: {sh:?} outside {:?}",
                    task.id,
                    s.view
                );
            }
            let limbs: Vec<&Shape> = s
                .shapes
                .iter()
                .filter(|sh| match sh {
                    Shape::Segment { colour, .. } => *colour != palette::BACKGROUND,
                    _ => false,
                })
                .collect();
            assert_eq!(
                limbs.len(),
                m.torso_capsules.len() + m.links.len(),
                "{}",
                task.id
            );
            let low = limbs
                .iter()
                .map(|sh| sh.bounds()[1])
                .fold(f32::INFINITY, f32::min);
            assert!(
                (low - robot.lowest_point()).abs() < 1e-5,
                "{}: {low}",
                task.id
            );
            let far = limbs
                .iter()
                .filter(
                    |sh| matches!(sh, Shape::Segment { colour, .. } if *colour == palette::OTHER),
                )
                .count();
            assert_eq!(
                far,
                if task.id == walker::ID { 3 } else { 0 },
                "{}",
                task.id
            );
            let joints = s
                .shapes
                .iter()
                .filter(|sh| matches!(sh, Shape::Circle { fill, .. } if *fill == palette::JOINT))
                .count();
            assert_eq!(joints, m.links.len());
            // The ground's top is the physics' floor, y = 0, across the view; ticks on it.
            assert!(s.shapes.iter().any(|sh| matches!(*sh,
                Shape::Rect { min, max, fill } if fill == palette::WALL && max[1] == 0.0
                    && min[0] == x0 && max[0] == x1)));
            let ticks = s
                .shapes
                .iter()
                .filter(|sh| matches!(sh, Shape::Rect { fill, .. } if *fill == palette::BACKGROUND))
                .count();
            assert!(ticks >= 3, "{}: {ticks} ticks", task.id);
            let drawn = limbs.len();
            if task.terminates {
                // Pitched past the healthy range: the first step ends the episode.
                let mut qpos = task.init_qpos.to_vec();
                qpos[2] = 1.1;
                env.start(&qpos, &vec![0.0; m.nq()], &mut obs);
                let out = env.step(&vec![0.0; m.act_dim()], &mut obs).unwrap();
                assert!(out.terminated);
                let last = env.scene();
                assert!(
                    last.effector.is_some(),
                    "{}: the last frame is drawn",
                    task.id
                );
                let limbs = last
                    .shapes
                    .iter()
                    .filter(|sh| matches!(sh, Shape::Segment { .. }))
                    .count();
                assert_eq!(limbs, drawn, "{}", task.id);
            }
        }
    }
}
