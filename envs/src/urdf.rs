//! Robot arms from URDF files (`[env] urdf = "robot.urdf"`, `task = "reach"`) on rapier3d.
//!
//! The file is read with `rapier3d-urdf` and inserted as one rapier multibody (reduced
//! coordinates: no joint drifts off its axis) whose root link is fixed: every link's mass,
//! centre of mass and inertia tensor come from its `<inertial>`, every revolute and
//! prismatic joint's range from its `<limit>`, and damping from its `<dynamics>`. No
//! collider is made (the reach task has no contact: no ground, no self-collision), so no
//! mesh is read.
//!
//! **The reach task.** The *actuated joints* are the movable (revolute, continuous,
//! prismatic) joints on the path from the root link to the end effector
//! (`end_effector = "link"`, default the file's last link); any other movable joint (a
//! gripper's fingers) is held at 0 by its own motor and is neither observed nor actuated.
//! An action is one joint position *change* per actuated joint, at most [`STEP_SHARE`] of
//! its range a step: the motor's position target is the joint's position plus it, kept
//! within the joint's range, tracked by a rapier joint motor (a PD controller: stiffness
//! [`STIFFNESS`], damping [`DAMPING`], in acceleration units) whose force is capped at the
//! joint's URDF `effort`. (Absolute targets over a whole range asked a policy for 0.5 %
//! precision of its output to land within 0.02 m; a change within a twentieth of the
//! range asks twenty times less. On `robots/arm3.urdf`, DAgger's success after 8 rounds
//! was 0.06 with absolute targets and 0.25 with changes of a tenth and the end effector's
//! offset observed; after 12 rounds of a larger budget, 0.71 with changes of a tenth and
//! 0.83 with a twentieth; AMD EPYC.) The arm is gravity-compensated (its world has no gravity), as a
//! torque-controlled arm's controller makes it. Observation: joint positions, joint
//! velocities, the target (x, y, z in the root link's frame), then the end effector's
//! offset from the target (as Reacher-v5 observes its fingertip's). The target is the end
//! effector's position at joint positions drawn uniformly within the middle
//! [`TARGET_SPAN`] of each range, so it is reachable; the arm starts at the middle of each
//! range plus uniform noise of ±[`START_NOISE`]. Reward: minus the end effector's
//! distance to the target; success: that distance within 0.02 at the episode's last
//! step.
//!
//! [`Arm`] is the robot's kinematic model (forward kinematics of the URDF's joint chain
//! and its Jacobian), shared by the env and the damped-least-squares expert of the
//! `expert` crate; the tests check it against rapier's link poses.

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::EulerRot;
use rapier3d::math::{Pose, Rotation, Vector};
use rapier3d::prelude::{
    JointAxis, MultibodyJointHandle, PhysicsWorld, RigidBodyBuilder, RigidBodyHandle,
};
use rapier3d_urdf::{UrdfLoaderOptions, UrdfMultibodyOptions, UrdfRobot, urdf_rs};

use crate::scene::{Colour, Scene, Shape, palette};
use crate::{BlockedReport, Env, EnvError, EnvSpec, StepInfo, StepOutcome, SuccessRule};

/// The id prefix of a URDF env: `urdf:PATH` or `urdf:PATH#END_EFFECTOR`.
pub const PREFIX: &str = "urdf:";
/// Physics time step (s).
pub const PHYSICS_DT: f32 = 0.01;
/// Physics steps per env step.
pub const FRAME_SKIP: u32 = 5;
/// Env steps per episode (5 s).
pub const MAX_EPISODE_STEPS: u32 = 100;
/// Success radius (m) at the episode's last step; the looser one is also reported.
pub const SUCCESS_RADIUS: f32 = 0.02;
pub const LOOSE_SUCCESS_RADIUS: f32 = 0.05;
/// The position motors' stiffness and damping, in acceleration units (rapier's
/// acceleration-based motor model: 5 Hz, critically damped, whatever a link's mass). At
/// 2 Hz the joints lagged their targets so far that the pybullet robots' links swung past
/// a target the expert had stopped at (its success: the Panda's 88 of 100 episodes, the
/// xArm6's 92; 100 of 100 for both at 5 Hz; AMD EPYC).
pub const STIFFNESS: f32 = 987.0;
pub const DAMPING: f32 = 63.0;
/// The share of each joint's range the target's joint positions are drawn from (its
/// middle part).
pub const TARGET_SPAN: f32 = 0.8;
/// The largest joint position change of one action, as a share of the joint's range.
pub const STEP_SHARE: f32 = 0.05;
/// Start noise on each joint position (rad or m).
pub const START_NOISE: f32 = 0.1;
/// The range given to a continuous joint (rad).
const CONTINUOUS_RANGE: [f32; 2] = [-std::f32::consts::PI, std::f32::consts::PI];

/// Which URDF env: the file and the end effector, as a config gives them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UrdfSource {
    /// The URDF file (absolute once a config is resolved).
    pub path: PathBuf,
    /// The link whose origin reaches the target (default: the file's last link).
    pub end_effector: Option<String>,
}

impl UrdfSource {
    /// The registry id every role, log and checkpoint knows the env by.
    pub fn id(&self) -> String {
        match &self.end_effector {
            Some(e) => format!("{PREFIX}{}#{e}", self.path.display()),
            None => format!("{PREFIX}{}", self.path.display()),
        }
    }

    /// The source of a `urdf:` id (a checkpoint's env, evaluated without its config).
    pub fn from_id(id: &str) -> Option<Self> {
        let rest = id.strip_prefix(PREFIX)?;
        let (path, end_effector) = match rest.rsplit_once('#') {
            Some((p, e)) => (p, Some(e.to_owned())),
            None => (rest, None),
        };
        Some(Self {
            path: PathBuf::from(path),
            end_effector,
        })
    }
}

/// How an actuated joint moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Motion {
    /// About its axis (revolute or continuous), in radians.
    Revolute,
    /// Along its axis (prismatic), in metres.
    Prismatic,
}

/// An actuated joint, as the URDF gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmJoint {
    pub name: String,
    pub motion: Motion,
    /// The axis in the joint's frame (unit length).
    pub axis: Vector,
    /// Its range (a continuous joint's: ±pi).
    pub range: [f32; 2],
    /// The URDF `effort` limit (N m or N): the motor's force cap.
    pub effort: f32,
    /// The URDF `<dynamics damping>` (0 without).
    pub damping: f32,
}

/// One step of the chain from the root link to the end effector: a joint's fixed origin
/// (its pose in its parent link's frame), then its motion if it is actuated.
#[derive(Debug, Clone, PartialEq)]
struct ChainStep {
    origin: Pose,
    /// Index into [`Arm::joints`].
    joint: Option<usize>,
}

/// A URDF robot arm: its actuated joints, its chain's kinematics and its env spec.
pub struct Arm {
    pub source: UrdfSource,
    pub spec: EnvSpec,
    /// The end effector's link name.
    pub end_effector: String,
    /// The actuated joints, root first.
    pub joints: Vec<ArmJoint>,
    chain: Vec<ChainStep>,
    /// The parsed file, inserted again for every episode.
    robot: urdf_rs::Robot,
    /// The URDF index of each actuated joint.
    urdf_joint: Vec<usize>,
}

impl ArmJoint {
    /// The largest position change of one action ([`STEP_SHARE`] of the range).
    pub fn max_change(&self) -> f32 {
        STEP_SHARE * (self.range[1] - self.range[0])
    }
}

/// Joint positions and the end effector's position; a joint's world position and axis.
pub struct Kinematics {
    /// Each actuated joint's origin in the root frame.
    pub joint_origin: Vec<Vector>,
    /// Each actuated joint's axis in the root frame.
    pub joint_axis: Vec<Vector>,
    /// The end effector's origin in the root frame.
    pub end_effector: Vector,
    /// Every chain step's origin (root first, end effector last), for pictures.
    pub points: Vec<Vector>,
}

fn err(source: &UrdfSource, why: impl std::fmt::Display) -> EnvError {
    EnvError::BadEntry {
        id: source.id(),
        why: format!("{}: {why}", source.path.display()),
    }
}

fn vec3(v: &urdf_rs::Vec3) -> Vector {
    Vector::new(v[0] as f32, v[1] as f32, v[2] as f32)
}

/// A URDF `<origin>` as a pose (rpy: fixed-axis roll, pitch, yaw, as URDF defines it).
fn pose_of(o: &urdf_rs::Pose) -> Pose {
    Pose::from_parts(
        vec3(&o.xyz),
        Rotation::from_euler(
            EulerRot::ZYX,
            o.rpy[2] as f32,
            o.rpy[1] as f32,
            o.rpy[0] as f32,
        ),
    )
}

impl Arm {
    /// Reads and checks the file: the end effector is a link, the chain to it has at
    /// least one movable joint and only revolute, continuous, prismatic or fixed joints,
    /// every actuated joint has a range and an effort, and each link it moves has mass.
    pub fn load(source: &UrdfSource) -> Result<Arm, EnvError> {
        let text = std::fs::read_to_string(&source.path)
            .map_err(|e| err(source, format!("cannot be read ({e})")))?;
        let mesh_dir = source.path.parent().unwrap_or(Path::new("."));
        // Parsed by the loader we insert with, so the same file means the same links.
        let (_, robot) = UrdfRobot::from_str(&text, options(), mesh_dir)
            .map_err(|e| err(source, format!("is not a URDF robot ({e:#})")))?;
        let Some(last) = robot.links.last() else {
            return Err(err(source, "has no <link>"));
        };
        let end_effector = source
            .end_effector
            .clone()
            .unwrap_or_else(|| last.name.clone());
        if !robot.links.iter().any(|l| l.name == end_effector) {
            let names: Vec<&str> = robot.links.iter().map(|l| l.name.as_str()).collect();
            return Err(err(
                source,
                format!(
                    "has no link `{end_effector}` (the end effector); its links: {}",
                    names.join(", ")
                ),
            ));
        }
        // The path from the end effector up to the root, then reversed.
        let mut path = Vec::new();
        let mut link = end_effector.as_str();
        while let Some((i, j)) = robot
            .joints
            .iter()
            .enumerate()
            .find(|(_, j)| j.child.link == link)
        {
            if path.len() > robot.joints.len() {
                return Err(err(
                    source,
                    format!("its joints form a loop at `{}`", j.name),
                ));
            }
            path.push(i);
            link = j.parent.link.as_str();
        }
        path.reverse();
        let mut joints = Vec::new();
        let mut chain = Vec::new();
        let mut urdf_joint = Vec::new();
        for &i in &path {
            let j = &robot.joints[i];
            let motion = match j.joint_type {
                urdf_rs::JointType::Fixed => None,
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => {
                    Some(Motion::Revolute)
                }
                urdf_rs::JointType::Prismatic => Some(Motion::Prismatic),
                ref other => {
                    return Err(err(
                        source,
                        format!(
                            "joint `{}` is {other:?}: the chain to the end effector may have \
                             only revolute, continuous, prismatic and fixed joints",
                            j.name
                        ),
                    ));
                }
            };
            let index = match motion {
                None => None,
                Some(motion) => {
                    let axis = vec3(&j.axis.xyz);
                    if axis.length() <= 1e-6 || !axis.is_finite() {
                        return Err(err(source, format!("joint `{}` has no <axis>", j.name)));
                    }
                    let range = if j.joint_type == urdf_rs::JointType::Continuous {
                        CONTINUOUS_RANGE
                    } else {
                        [j.limit.lower as f32, j.limit.upper as f32]
                    };
                    if !(range[0].is_finite() && range[1].is_finite() && range[0] < range[1]) {
                        return Err(err(
                            source,
                            format!(
                                "joint `{}` has no range (<limit lower=\"...\" upper=\"...\"> \
                                 with lower < upper)",
                                j.name
                            ),
                        ));
                    }
                    let effort = j.limit.effort as f32;
                    if !(effort.is_finite() && effort > 0.0) {
                        return Err(err(
                            source,
                            format!(
                                "joint `{}` has no effort limit (<limit effort=\"...\">, \
                                 above 0): its motor needs one",
                                j.name
                            ),
                        ));
                    }
                    joints.push(ArmJoint {
                        name: j.name.clone(),
                        motion,
                        axis: axis.normalize(),
                        range,
                        effort,
                        damping: j.dynamics.as_ref().map_or(0.0, |d| d.damping as f32),
                    });
                    urdf_joint.push(i);
                    Some(joints.len() - 1)
                }
            };
            chain.push(ChainStep {
                origin: pose_of(&j.origin),
                joint: index,
            });
        }
        if joints.is_empty() {
            return Err(err(
                source,
                format!(
                    "no movable joint (revolute, continuous or prismatic) moves the end \
                     effector `{end_effector}`"
                ),
            ));
        }
        // Each actuated joint moves its child link and everything fixed to it: that must
        // weigh something, or rapier cannot move it.
        for (k, &i) in urdf_joint.iter().enumerate() {
            let mass = rigid_group_mass(&robot, &robot.joints[i].child.link);
            if mass.is_nan() || mass <= 0.0 {
                return Err(err(
                    source,
                    format!(
                        "link `{}` (moved by joint `{}`) has no <inertial> mass, nor does \
                         any link fixed to it",
                        robot.joints[i].child.link, joints[k].name
                    ),
                ));
            }
        }
        let spec = spec_of(source, &end_effector, &joints);
        Ok(Arm {
            source: source.clone(),
            spec,
            end_effector,
            joints,
            chain,
            robot,
            urdf_joint,
        })
    }

    /// Walks the chain at joint positions `q` (one per actuated joint): `joint(i, origin,
    /// axis)` at each actuated joint (its origin and axis in the root frame), `point(p)` at
    /// the root and after every step; returns the end effector's position.
    fn walk(
        &self,
        q: &[f32],
        mut joint: impl FnMut(usize, Vector, Vector),
        mut point: impl FnMut(Vector),
    ) -> Vector {
        let mut t = Pose::IDENTITY;
        point(t.translation);
        for step in &self.chain {
            t *= step.origin;
            if let Some(i) = step.joint {
                let j = &self.joints[i];
                joint(i, t.translation, t.rotation * j.axis);
                t *= match j.motion {
                    Motion::Revolute => {
                        Pose::from_rotation(Rotation::from_axis_angle(j.axis, q[i]))
                    }
                    Motion::Prismatic => Pose::from_translation(j.axis * q[i]),
                };
            }
            point(t.translation);
        }
        t.translation
    }

    /// The end effector's position at joint positions `q` (nothing allocated: every env
    /// step asks).
    pub fn end_effector(&self, q: &[f32]) -> Vector {
        self.walk(q, |_, _, _| {}, |_| {})
    }

    /// Forward kinematics at joint positions `q` (one per actuated joint).
    pub fn kinematics(&self, q: &[f32]) -> Kinematics {
        let n = self.joints.len();
        let (mut joint_origin, mut joint_axis) = (Vec::with_capacity(n), Vec::with_capacity(n));
        let mut points = Vec::with_capacity(self.chain.len() + 1);
        let end_effector = self.walk(
            q,
            |_, origin, axis| {
                joint_origin.push(origin);
                joint_axis.push(axis);
            },
            |p| points.push(p),
        );
        Kinematics {
            joint_origin,
            joint_axis,
            end_effector,
            points,
        }
    }

    /// The end effector's position Jacobian at `q` (3 rows of `joints.len()`, row-major)
    /// and its position.
    pub fn jacobian(&self, q: &[f32], out: &mut [f32]) -> Vector {
        let k = self.kinematics(q);
        let n = self.joints.len();
        for (i, j) in self.joints.iter().enumerate() {
            let col = match j.motion {
                Motion::Revolute => k.joint_axis[i].cross(k.end_effector - k.joint_origin[i]),
                Motion::Prismatic => k.joint_axis[i],
            };
            out[i] = col.x;
            out[n + i] = col.y;
            out[2 * n + i] = col.z;
        }
        k.end_effector
    }

    /// The middle of each actuated joint's range: where episodes start (before noise).
    pub fn home(&self) -> Vec<f32> {
        self.joints
            .iter()
            .map(|j| 0.5 * (j.range[0] + j.range[1]))
            .collect()
    }
}

/// The mass of `link` and of every link attached below it by fixed joints.
fn rigid_group_mass(robot: &urdf_rs::Robot, link: &str) -> f64 {
    let own = robot
        .links
        .iter()
        .find(|l| l.name == link)
        .map_or(0.0, |l| l.inertial.mass.value);
    own + robot
        .joints
        .iter()
        .filter(|j| j.parent.link == link && j.joint_type == urdf_rs::JointType::Fixed)
        .map(|j| rigid_group_mass(robot, &j.child.link))
        .sum::<f64>()
}

/// The loader's options: URDF inertials, fixed root, no colliders (so no meshes), and
/// links that never sleep (a sleeping arm at rest ignored its next motor targets).
fn options() -> UrdfLoaderOptions {
    UrdfLoaderOptions {
        create_colliders_from_collision_shapes: false,
        create_colliders_from_visual_shapes: false,
        apply_imported_mass_props: true,
        make_roots_fixed: true,
        rigid_body_blueprint: RigidBodyBuilder::dynamic().can_sleep(false),
        ..UrdfLoaderOptions::default()
    }
}

fn leak(s: String) -> &'static str {
    Box::leak(s.into_boxed_str())
}

fn spec_of(source: &UrdfSource, end_effector: &str, joints: &[ArmJoint]) -> EnvSpec {
    let n = joints.len();
    let names: Vec<&str> = joints.iter().map(|j| j.name.as_str()).collect();
    EnvSpec {
        id: leak(source.id()),
        obs_dim: 2 * n + 6,
        act_dim: n,
        action_low: joints.iter().map(|j| -j.max_change()).collect(),
        action_high: joints.iter().map(|j| j.max_change()).collect(),
        step_dt: PHYSICS_DT * FRAME_SKIP as f32,
        frame_skip: FRAME_SKIP,
        max_episode_steps: MAX_EPISODE_STEPS,
        success_radius: SUCCESS_RADIUS,
        loose_success_radius: LOOSE_SUCCESS_RADIUS,
        success: SuccessRule::FinalDistance,
        reference: leak(format!(
            "reach: the URDF robot {} ({n} actuated joints: {}; end effector `{end_effector}`) \
             on a rapier3d multibody, root fixed, gravity-compensated; actions are joint \
             position changes (at most a twentieth of each range a step) whose targets motors \
             capped at each joint's URDF effort track; no MuJoCo counterpart",
            source.path.display(),
            names.join(", "),
        )),
        reward: "minus the end effector's distance to the target (m)",
        observation: leak(format!(
            "joint positions ({n}: {}), joint velocities ({n}), target x, y, z (m, root \
             frame), end effector minus target x, y, z",
            names.join(", ")
        )),
        blocked: BlockedReport {
            label: "ended blocked",
            meaning: "never: the arm has no obstacle",
            always: false,
        },
    }
}

/// The URDF robots this process has loaded, by source.
static LOADED: RwLock<Vec<Arc<Arm>>> = RwLock::new(Vec::new());

/// Reads `source`'s robot (once per process: a second call finds it) and returns it.
pub fn load(source: &UrdfSource) -> Result<Arc<Arm>, EnvError> {
    if let Some(a) = LOADED
        .read()
        .unwrap_or_else(|p| p.into_inner())
        .iter()
        .find(|a| a.source == *source)
    {
        return Ok(a.clone());
    }
    let arm = Arc::new(Arm::load(source)?);
    crate::check_spec(&arm.spec)?;
    LOADED
        .write()
        .unwrap_or_else(|p| p.into_inner())
        .push(arm.clone());
    Ok(arm)
}

/// The robot of a `urdf:` id, read from its file where this process has not yet.
pub fn arm(id: &str) -> Result<Option<Arc<Arm>>, EnvError> {
    match UrdfSource::from_id(id) {
        Some(source) => load(&source).map(Some),
        None => Ok(None),
    }
}

/// The ids of the URDF envs loaded in this process.
pub(crate) fn loaded_ids() -> Vec<&'static str> {
    LOADED
        .read()
        .unwrap_or_else(|p| p.into_inner())
        .iter()
        .map(|a| a.spec.id)
        .collect()
}

/// The reach env of one URDF robot.
pub struct Reach {
    arm: Arc<Arm>,
    world: PhysicsWorld,
    /// The multibody link id of each actuated joint's child, in [`Arm::joints`] order.
    links: Vec<usize>,
    /// A handle of the robot's multibody.
    handle: Option<MultibodyJointHandle>,
    /// Every link's body and its URDF name (for tests: their poses and masses).
    bodies: Vec<(String, RigidBodyHandle)>,
    target: Vector,
    q: Vec<f32>,
    qd: Vec<f32>,
    /// The end effector minus the target, read with `q`.
    offset: Vector,
    /// The clipped action (kept: no allocation per step).
    clipped: Vec<f32>,
    steps: u32,
    running: bool,
}

impl Reach {
    pub fn new(arm: Arc<Arm>) -> Self {
        let n = arm.joints.len();
        let mut env = Self {
            arm,
            world: PhysicsWorld::new(),
            links: Vec::new(),
            handle: None,
            bodies: Vec::new(),
            target: Vector::ZERO,
            q: vec![0.0; n],
            qd: vec![0.0; n],
            offset: Vector::ZERO,
            clipped: vec![0.0; n],
            steps: 0,
            running: false,
        };
        env.build(&vec![0.0; n]);
        env
    }

    /// A fresh world with the robot at joint positions `q`, at rest.
    fn build(&mut self, q: &[f32]) {
        let arm = self.arm.clone();
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = PHYSICS_DT;
        let mesh_dir = arm.source.path.parent().unwrap_or(Path::new("."));
        let robot = UrdfRobot::from_robot(&arm.robot, options(), mesh_dir);
        // The loader's joints in its order, each with the URDF joint it was made from.
        let from: Vec<usize> = robot.joints.iter().map(|j| j.urdf_joint_index).collect();
        let names: Vec<String> = robot
            .links
            .iter()
            .map(|l| arm.robot.links[l.urdf_link_index].name.clone())
            .collect();
        let handles = robot.insert_using_multibody_joints(
            &mut world.bodies,
            &mut world.colliders,
            &mut world.multibody_joints,
            UrdfMultibodyOptions::DISABLE_SELF_CONTACTS,
        );
        self.bodies = names
            .into_iter()
            .zip(handles.links.iter().map(|l| l.body))
            .collect();
        let mut links = vec![usize::MAX; arm.joints.len()];
        let mut handle = None;
        // Every movable joint gets a position motor: the actuated ones track the actions,
        // the others hold 0.
        for (h, &urdf) in handles.joints.iter().zip(&from) {
            let Some(jh) = h.joint else { continue };
            handle = Some(jh);
            let Some((mb, link_id)) = world.multibody_joints.get_mut(jh) else {
                continue;
            };
            let actuated = arm.urdf_joint.iter().position(|&u| u == urdf);
            let Some(link) = mb.link_mut(link_id) else {
                continue;
            };
            if link.joint.data.locked_axes.is_all() {
                continue;
            }
            let axis = if link.joint.data.locked_axes.contains(JointAxis::AngX.into()) {
                JointAxis::LinX
            } else {
                JointAxis::AngX
            };
            let effort = match actuated {
                Some(k) => arm.joints[k].effort,
                None => f32::MAX,
            };
            link.joint
                .data
                .set_motor_position(axis, 0.0, STIFFNESS, DAMPING);
            link.joint.data.set_motor_max_force(axis, effort);
            if let Some(k) = actuated {
                links[k] = link_id;
            }
        }
        debug_assert!(
            links.iter().all(|&l| l != usize::MAX),
            "every actuated joint is a link"
        );
        // The URDF inertials are additional mass properties, applied when rapier next
        // recomputes a body's: now, so the first forward kinematics sees each link's
        // centre of mass (and its mass is right before any step).
        for (_, b) in &self.bodies {
            let colliders = &world.colliders;
            if let Some(body) = world.bodies.get_mut(*b) {
                body.recompute_mass_properties_from_colliders(colliders);
            }
        }
        if let Some(jh) = handle {
            let bodies = &mut world.bodies;
            if let Some((mb, _)) = world.multibody_joints.get_mut(jh) {
                mb.forward_kinematics(bodies, false);
                let mut disp = vec![0.0; mb.ndofs()];
                let mut damping = vec![0.0; mb.ndofs()];
                for (k, &id) in links.iter().enumerate() {
                    if let Some(link) = mb.link(id) {
                        disp[link.assembly_id()] = q[k];
                        damping[link.assembly_id()] = arm.joints[k].damping;
                    }
                }
                mb.apply_displacements(&disp);
                mb.damping_mut().copy_from_slice(&damping);
                mb.forward_kinematics(bodies, false);
                mb.update_rigid_bodies(bodies, true);
            }
        }
        self.world = world;
        self.links = links;
        self.handle = handle;
        self.read_state();
    }

    /// Reads joint positions and velocities from the multibody.
    fn read_state(&mut self) {
        let Some((mb, _)) = self.handle.and_then(|h| self.world.multibody_joints.get(h)) else {
            return;
        };
        let v = mb.generalized_velocity();
        for (k, &id) in self.links.iter().enumerate() {
            if let Some(link) = mb.link(id) {
                let i = match self.arm.joints[k].motion {
                    Motion::Revolute => 3,
                    Motion::Prismatic => 0,
                };
                self.q[k] = link.joint.coords()[i];
                self.qd[k] = v[link.assembly_id()];
            }
        }
        self.offset = self.arm.end_effector(&self.q) - self.target;
    }

    /// Joint positions and velocities now.
    pub fn state(&self) -> (&[f32], &[f32]) {
        (&self.q, &self.qd)
    }

    /// Every link body's world pose (the root's first), as rapier holds them, by name.
    pub fn link_poses(&self) -> Vec<(String, Pose)> {
        self.bodies
            .iter()
            .map(|(name, b)| (name.clone(), *self.world.bodies[*b].position()))
            .collect()
    }

    /// The masses rapier gives the links (the root's first), by name.
    pub fn link_masses(&self) -> Vec<(String, f32)> {
        self.bodies
            .iter()
            .map(|(name, b)| (name.clone(), self.world.bodies[*b].mass()))
            .collect()
    }

    fn observe(&self, obs: &mut [f32]) {
        let n = self.q.len();
        obs[..n].copy_from_slice(&self.q);
        obs[n..2 * n].copy_from_slice(&self.qd);
        obs[2 * n..2 * n + 3].copy_from_slice(&self.target.to_array());
        obs[2 * n + 3..2 * n + 6].copy_from_slice(&self.offset.to_array());
    }
}

impl Env for Reach {
    fn spec(&self) -> &EnvSpec {
        &self.arm.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let arm = self.arm.clone();
        let goal: Vec<f32> = arm
            .joints
            .iter()
            .map(|j| {
                let (mid, half) = (
                    0.5 * (j.range[0] + j.range[1]),
                    0.5 * (j.range[1] - j.range[0]),
                );
                mid + TARGET_SPAN * half * rng.random_range(-1.0f32..1.0)
            })
            .collect();
        self.target = arm.end_effector(&goal);
        let start: Vec<f32> = arm
            .home()
            .iter()
            .zip(&arm.joints)
            .map(|(h, j)| {
                (h + rng.random_range(-START_NOISE..START_NOISE)).clamp(j.range[0], j.range[1])
            })
            .collect();
        self.build(&start);
        self.steps = 0;
        self.running = true;
        self.observe(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        if !self.running {
            return Err(EnvError::NotRunning {
                env: self.arm.spec.id,
            });
        }
        let clips = crate::clip_action(&self.arm.spec, action, &mut self.clipped)?;
        if let Some((mb, _)) = self
            .handle
            .and_then(|h| self.world.multibody_joints.get_mut(h))
        {
            for (k, &id) in self.links.iter().enumerate() {
                let axis = match self.arm.joints[k].motion {
                    Motion::Revolute => JointAxis::AngX,
                    Motion::Prismatic => JointAxis::LinX,
                };
                let j = &self.arm.joints[k];
                let target = (self.q[k] + self.clipped[k]).clamp(j.range[0], j.range[1]);
                if let Some(link) = mb.link_mut(id) {
                    link.joint
                        .data
                        .set_motor_position(axis, target, STIFFNESS, DAMPING);
                }
            }
        }
        for _ in 0..FRAME_SKIP {
            self.world.step();
        }
        self.read_state();
        self.steps += 1;
        self.observe(obs);
        if !self.world.quarantine().is_empty() || !obs.iter().all(|x| x.is_finite()) {
            self.running = false;
            return Err(EnvError::NonFiniteState {
                env: self.arm.spec.id,
                step: self.steps,
            });
        }
        let distance = self.offset.length();
        let truncated = self.steps >= MAX_EPISODE_STEPS;
        self.running = !truncated;
        Ok(StepOutcome {
            reward: -distance,
            terminated: false,
            truncated,
            info: StepInfo {
                distance,
                success: self.arm.spec.is_success(distance),
                clipped: clips,
                blocked: false,
            },
        })
    }

    /// A side view (x right, z up) of the chain, the depth axis y drawn receding at 30
    /// degrees: links as segments between joint origins, the target and the end effector.
    fn scene(&self) -> Scene {
        let k = self.arm.kinematics(&self.q);
        let project = |p: Vector| {
            let (c, s) = (0.5 * 0.866, 0.5 * 0.5);
            [p.x + c * p.y, p.z + s * p.y]
        };
        let reach: f32 = k
            .points
            .windows(2)
            .map(|w| (w[1] - w[0]).length())
            .sum::<f32>()
            .max(0.1);
        let base = project(Vector::ZERO);
        let half = 1.15 * reach;
        let mut scene = Scene::new([
            base[0] - half,
            base[1] - 0.35 * half,
            base[0] + half,
            base[1] + 1.25 * half,
        ]);
        let width = (0.025 * reach).max(0.005);
        scene.push(Shape::Rect {
            min: [base[0] - 3.0 * width, base[1] - 2.0 * width],
            max: [base[0] + 3.0 * width, base[1]],
            fill: palette::WALL,
        });
        for w in k.points.windows(2) {
            scene.push(Shape::Segment {
                a: project(w[0]),
                b: project(w[1]),
                width,
                colour: palette::BODY,
            });
        }
        for &p in &k.joint_origin {
            scene.push(Shape::Circle {
                centre: project(p),
                radius: 0.8 * width,
                fill: palette::JOINT,
                outline: palette::JOINT,
                outline_width: 0.0,
            });
        }
        scene.push(Shape::Ring {
            centre: project(self.target),
            radius: SUCCESS_RADIUS.max(width),
            width: 0.3 * width,
            colour: palette::GOAL,
        });
        scene.push(Shape::Circle {
            centre: project(self.target),
            radius: 0.5 * width,
            fill: palette::GOAL,
            outline: Colour::rgb(0, 0, 0).with_alpha(0),
            outline_width: 0.0,
        });
        let tip = project(k.end_effector);
        scene.push(Shape::Circle {
            centre: tip,
            radius: 0.7 * width,
            fill: palette::EFFECTOR,
            outline: palette::EFFECTOR,
            outline_width: 0.0,
        });
        scene.effector = Some(tip);
        scene
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The three-joint arm in `robots/arm3.urdf`.
    fn arm3() -> Arc<Arm> {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../robots/arm3.urdf");
        load(&UrdfSource {
            path,
            end_effector: None,
        })
        .unwrap()
    }

    fn close(a: Vector, b: Vector, tol: f32) -> bool {
        (a - b).length() <= tol
    }

    #[test]
    fn the_spec_has_one_action_per_actuated_joint_within_its_range() {
        let arm = arm3();
        assert_eq!(arm.joints.len(), 3);
        assert_eq!(arm.end_effector, "tip");
        let s = &arm.spec;
        assert_eq!((s.obs_dim, s.act_dim), (12, 3));
        let high = [0.3f32, 0.15, 0.25];
        for (i, h) in high.iter().enumerate() {
            assert!((s.action_high[i] - h).abs() < 1e-6 && s.action_low[i] == -s.action_high[i]);
        }
        assert!(
            s.id.starts_with("urdf:") && s.id.ends_with("arm3.urdf"),
            "{}",
            s.id
        );
        assert_eq!(UrdfSource::from_id(s.id), Some(arm.source.clone()));
    }

    /// Our forward kinematics (read off the URDF's chain) puts every link where rapier's
    /// multibody puts its body, at the reset state and after random motion.
    #[test]
    fn forward_kinematics_agrees_with_rapiers_link_poses() {
        let arm = arm3();
        let mut env = Reach::new(arm.clone());
        let mut obs = vec![0.0; arm.spec.obs_dim];
        for seed in 0..3 {
            env.reset(seed, &mut obs);
            let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
            for _ in 0..20 {
                let a: Vec<f32> = arm
                    .joints
                    .iter()
                    .map(|j| rng.random_range(-j.max_change()..j.max_change()))
                    .collect();
                env.step(&a, &mut obs).unwrap();
                let (q, _) = env.state();
                let k = arm.kinematics(q);
                let poses = env.link_poses();
                let tip = poses.iter().find(|(n, _)| n == "tip").unwrap().1;
                assert!(
                    close(k.end_effector, tip.translation, 1e-3),
                    "FK {:?} against rapier {:?}",
                    k.end_effector,
                    tip.translation
                );
            }
        }
    }

    /// A reset state is the state the next step starts from: the observation's joint
    /// positions are the multibody's, at rest, and the target is where it says.
    #[test]
    fn reset_state_is_the_physics_state_and_episodes_are_seeded() {
        let arm = arm3();
        let mut env = Reach::new(arm.clone());
        let mut a = vec![0.0; arm.spec.obs_dim];
        let mut b = vec![0.0; arm.spec.obs_dim];
        env.reset(7, &mut a);
        let (q, qd) = env.state();
        assert_eq!(&a[..3], q);
        assert!(qd.iter().all(|v| *v == 0.0), "{qd:?}");
        let home = arm.home();
        assert!(
            q.iter()
                .zip(&home)
                .all(|(q, h)| (q - h).abs() <= START_NOISE + 1e-6)
        );
        let mut other = Reach::new(arm.clone());
        other.reset(7, &mut b);
        assert_eq!(a, b);
        let act = [0.5, -0.5, 1.0];
        let (mut oa, mut ob) = (a.clone(), b.clone());
        for _ in 0..30 {
            env.step(&act, &mut oa).unwrap();
            other.step(&act, &mut ob).unwrap();
        }
        assert_eq!(oa, ob, "the same seed and actions give the same trajectory");
        other.reset(8, &mut b);
        assert_ne!(a[6..9], b[6..9], "another seed, another target");
    }

    /// Masses come from the file; the motors hold every joint inside its range even when
    /// driven past it; the joints reach a pose inside the ranges and settle there.
    #[test]
    fn masses_ranges_and_motors_are_the_files() {
        let arm = arm3();
        let mut env = Reach::new(arm.clone());
        let masses = env.link_masses();
        let mass = |n: &str| masses.iter().find(|(m, _)| m == n).unwrap().1;
        assert!((mass("upper") - 1.5).abs() < 1e-5, "{masses:?}");
        assert!((mass("fore") - 1.0).abs() < 1e-5, "{masses:?}");
        let mut obs = vec![0.0; arm.spec.obs_dim];
        env.reset(0, &mut obs);
        // Past every upper bound: clipped, and the limits hold.
        for _ in 0..40 {
            let out = env.step(&[10.0, 10.0, 10.0], &mut obs).unwrap();
            assert_eq!(out.info.clipped, 3);
        }
        let (q, _) = env.state();
        for (q, j) in q.iter().zip(&arm.joints) {
            assert!(
                *q <= j.range[1] + 0.02,
                "{} at {q} past {:?}",
                j.name,
                j.range
            );
            assert!(
                *q >= j.range[1] - 0.05,
                "{} at {q} short of {:?}",
                j.name,
                j.range
            );
        }
        // Back to a pose inside the ranges, a change of at most a twentieth of each a step.
        let want = [0.3f32, -0.2, 0.4];
        for _ in 0..59 {
            let (q, _) = env.state();
            let a: Vec<f32> = q.iter().zip(want).map(|(q, w)| w - q).collect();
            env.step(&a, &mut obs).unwrap();
        }
        let (q, qd) = env.state();
        for (got, want) in q.iter().zip([0.3, -0.2, 0.4]) {
            assert!((got - want).abs() < 0.01, "{q:?}");
        }
        assert!(qd.iter().all(|v| v.abs() < 0.25), "{qd:?}");
    }

    /// The Jacobian is the derivative of the end effector's position.
    #[test]
    fn the_jacobian_is_the_derivative_of_forward_kinematics() {
        let arm = arm3();
        let q = [0.4f32, -0.7, 1.1];
        let mut jac = vec![0.0; 9];
        let p = arm.jacobian(&q, &mut jac);
        for i in 0..3 {
            let mut dq = q;
            dq[i] += 1e-3;
            let d = (arm.kinematics(&dq).end_effector - p) / 1e-3;
            let col = Vector::new(jac[i], jac[3 + i], jac[6 + i]);
            assert!(close(d, col, 2e-3), "joint {i}: {d:?} against {col:?}");
        }
    }

    #[test]
    fn a_urdf_that_cannot_be_used_is_refused_naming_the_element() {
        let dir = std::env::temp_dir().join(format!("imitate-urdf-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let text = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../robots/arm3.urdf"),
        )
        .unwrap();
        let cases = [
            (
                text.replace("type=\"revolute\"", "type=\"fixed\""),
                "no movable joint",
            ),
            (
                text.replacen("<mass value=\"1.5\"/>", "<mass value=\"0\"/>", 1),
                "link `upper` (moved by joint `shoulder`) has no <inertial> mass",
            ),
            (
                text.replacen("effort=\"20\"", "effort=\"0\"", 1),
                "joint `yaw` has no effort limit",
            ),
            (
                text.replacen("type=\"revolute\"", "type=\"floating\"", 1),
                "joint `yaw` is Floating",
            ),
            (
                "<robot name=\"x\"><link name=\"a\"></robot>".to_owned(),
                "is not a URDF robot",
            ),
        ];
        for (i, (urdf, want)) in cases.iter().enumerate() {
            let path = dir.join(format!("bad-{i}.urdf"));
            std::fs::write(&path, urdf).unwrap();
            let e = Arm::load(&UrdfSource {
                path,
                end_effector: None,
            })
            .err()
            .unwrap_or_else(|| panic!("case {i} was accepted"))
            .to_string();
            assert!(e.contains(want), "case {i}: {e}");
        }
        let e = Arm::load(&UrdfSource {
            path: Path::new(env!("CARGO_MANIFEST_DIR")).join("../robots/arm3.urdf"),
            end_effector: Some("hand".into()),
        })
        .err()
        .unwrap()
        .to_string();
        assert!(
            e.contains("has no link `hand`") && e.contains("base, turret, upper"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
