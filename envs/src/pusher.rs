//! `pusher`: a force-controlled disk must push a puck onto a goal on a table, on rapier2d.
//!
//! This is the planar puck-pushing task of the 6.884 exercise (behaviour cloning, then
//! PPO fine-tuning; its metric is the final puck-goal L2 distance), not Gymnasium's
//! Pusher-v5 (a 7-joint arm in 3D).
//!
//! Spec:
//!
//! - **Table**: the square [-1, 1]^2 seen from above (no gravity), bounded by walls; table
//!   friction is modelled as linear damping: 4 s^-1 on the pusher, 3 s^-1 on the puck.
//! - **Pusher**: disk of radius 0.05 m and 1 kg; **puck**: disk of radius 0.05 m and
//!   0.5 kg; neither rotates; contact friction 0.2, no restitution; CCD on both.
//! - **Action** (2): force on the pusher in [-1, 1]^2, scaled by 3 N; out-of-bound actions
//!   are clipped and counted; NaN is an error.
//! - **Time**: physics dt 0.02 s, frame skip 2 (0.04 s per step); 200 steps per episode,
//!   never terminated early.
//! - **Observation** (10): pusher x, y, vx, vy, puck x, y, vx, vy, goal x, goal y.
//! - **Reset**: puck uniform in [-0.4, 0.4]^2, goal uniform in [-0.6, 0.6]^2 at least
//!   0.3 from the puck, pusher uniform in [-0.6, 0.6]^2 at least 0.2 from the puck; all at rest.
//! - **Reward**: -|puck - goal| - 0.1 |pusher - puck| per step.
//! - **Figure of merit**: the final puck-goal distance; success when it is within 0.05 m
//!   (distance <= 0.05) at the end of the episode (evaluation also reports the looser 0.1 m).
//! - **Blocked** (`info.blocked`): the puck touches a table wall.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;

use crate::scene::{self, Scene, palette};
use crate::{Env, EnvError, EnvSpec, StepInfo, StepOutcome, clip_action, ensure_finite};

pub const ID: &str = "pusher";
pub const PUSHER_RADIUS: f32 = 0.05;
pub const PUCK_RADIUS: f32 = 0.05;
pub const FORCE: f32 = 3.0;
pub const PUSHER_DAMPING: f32 = 4.0;
pub const PUCK_DAMPING: f32 = 3.0;
pub const HALF_TABLE: f32 = 1.0;
pub const PHYSICS_DT: f32 = 0.02;
pub const FRAME_SKIP: u32 = 2;
pub const MAX_STEPS: u32 = 200;
pub const SUCCESS_RADIUS: f32 = 0.05;
pub const OBS_DIM: usize = 10;
/// What [`Env::scene`] shows: the table and a strip of its walls.
pub const VIEW: [f32; 4] = [-1.1, -1.1, 1.1, 1.1];
/// Half the walls' thickness.
const WALL_HALF: f32 = 0.5;
/// Drawn goal dot and success-ring width (metres).
const GOAL_DOT: f32 = 0.015;
const RING_WIDTH: f32 = 0.008;

pub fn spec() -> EnvSpec {
    EnvSpec {
        id: ID,
        obs_dim: OBS_DIM,
        act_dim: 2,
        action_low: vec![-1.0; 2],
        action_high: vec![1.0; 2],
        step_dt: PHYSICS_DT * FRAME_SKIP as f32,
        frame_skip: FRAME_SKIP,
        max_episode_steps: MAX_STEPS,
        success_radius: SUCCESS_RADIUS,
        loose_success_radius: 0.1,
        success: crate::SuccessRule::FinalDistance,
        reference: "the planar puck-pushing task of the 6.884 behaviour-cloning and PPO \
                    exercise (its metric: the final puck-goal L2 distance), not Gymnasium's \
                    7-joint Pusher-v5",
        reward: "-|puck - goal| - 0.1 |pusher - puck| per step",
        observation: "pusher x, y, vx, vy, puck x, y, vx, vy, goal x, goal y",
        blocked: crate::BlockedReport {
            label: "ended blocked",
            meaning: "the puck against a table wall",
            always: false,
        },
    }
}

/// The table's four walls as the physics builds them: (centre, half extents) of each box.
pub fn walls() -> [([f32; 2], [f32; 2]); 4] {
    let (h, t) = (HALF_TABLE, WALL_HALF);
    [
        ([0.0, h + t], [h + 2.0 * t, t]),
        ([0.0, -h - t], [h + 2.0 * t, t]),
        ([h + t, 0.0], [t, h]),
        ([-h - t, 0.0], [t, h]),
    ]
}

struct Table {
    world: PhysicsWorld,
    pusher: RigidBodyHandle,
    puck: RigidBodyHandle,
}

/// The pusher env; see the module docs for its spec.
pub struct Pusher {
    spec: EnvSpec,
    /// The table of the last episode, kept after it ends so [`Env::scene`] shows its end.
    table: Option<Table>,
    /// An episode is under way (`step` may be called).
    running: bool,
    goal: [f32; 2],
    steps: u32,
    clipped: [f32; 2],
}

impl Default for Pusher {
    fn default() -> Self {
        Self::new()
    }
}

fn disk(at: [f32; 2], radius: f32, mass: f32, damping: f32) -> (RigidBodyBuilder, ColliderBuilder) {
    (
        RigidBodyBuilder::dynamic()
            .translation(Vector::new(at[0], at[1]))
            .linear_damping(damping)
            .lock_rotations()
            .ccd_enabled(true)
            .can_sleep(false),
        ColliderBuilder::ball(radius)
            .density(mass / (std::f32::consts::PI * radius * radius))
            .friction(0.2)
            .restitution(0.0),
    )
}

impl Pusher {
    pub fn new() -> Self {
        Self {
            spec: spec(),
            table: None,
            running: false,
            goal: [0.0; 2],
            steps: 0,
            clipped: [0.0; 2],
        }
    }

    fn build(pusher_at: [f32; 2], puck_at: [f32; 2]) -> Table {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = PHYSICS_DT;
        world.integration_parameters.length_unit = 0.1;
        for ([x, y], [hx, hy]) in walls() {
            world.insert_collider(
                ColliderBuilder::cuboid(hx, hy)
                    .translation(Vector::new(x, y))
                    .friction(0.0),
                None,
            );
        }
        let (b, c) = disk(pusher_at, PUSHER_RADIUS, 1.0, PUSHER_DAMPING);
        let (pusher, _) = world.insert(b, c);
        let (b, c) = disk(puck_at, PUCK_RADIUS, 0.5, PUCK_DAMPING);
        let (puck, _) = world.insert(b, c);
        Table {
            world,
            pusher,
            puck,
        }
    }

    fn observe(&self, t: &Table, obs: &mut [f32]) -> (f32, f32) {
        let (p, pv) = (
            t.world.bodies[t.pusher].translation(),
            t.world.bodies[t.pusher].linvel(),
        );
        let (q, qv) = (
            t.world.bodies[t.puck].translation(),
            t.world.bodies[t.puck].linvel(),
        );
        obs[..OBS_DIM].copy_from_slice(&[
            p.x,
            p.y,
            pv.x,
            pv.y,
            q.x,
            q.y,
            qv.x,
            qv.y,
            self.goal[0],
            self.goal[1],
        ]);
        (
            (q.x - self.goal[0]).hypot(q.y - self.goal[1]),
            (p.x - q.x).hypot(p.y - q.y),
        )
    }
}

impl Env for Pusher {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut point = |r: f32| [rng.random_range(-r..r), rng.random_range(-r..r)];
        let dist = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
        let puck = point(0.4);
        let goal = loop {
            let g = point(0.6);
            if dist(g, puck) >= 0.3 {
                break g;
            }
        };
        let pusher = loop {
            let p = point(0.6);
            if dist(p, puck) >= 0.2 {
                break p;
            }
        };
        self.goal = goal;
        let table = Self::build(pusher, puck);
        self.observe(&table, obs);
        self.table = Some(table);
        self.running = true;
        self.steps = 0;
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        let clipped = clip_action(&self.spec, action, &mut self.clipped)?;
        let a = self.clipped;
        let Some(mut t) = self.table.take_if(|_| self.running) else {
            return Err(EnvError::NotRunning { env: ID });
        };
        for _ in 0..FRAME_SKIP {
            let b = &mut t.world.bodies[t.pusher];
            b.reset_forces(false);
            b.add_force(Vector::new(a[0] * FORCE, a[1] * FORCE), false);
            t.world.step();
        }
        self.steps += 1;
        let (distance, reach) = self.observe(&t, obs);
        ensure_finite(&obs[..OBS_DIM], ID, self.steps)?;
        let blocked = obs[4].abs().max(obs[5].abs()) > HALF_TABLE - PUCK_RADIUS - 0.01;
        let truncated = self.steps >= MAX_STEPS;
        self.running = !truncated;
        self.table = Some(t);
        Ok(StepOutcome {
            reward: -distance - 0.1 * reach,
            terminated: false,
            truncated,
            info: StepInfo {
                distance,
                success: self.spec.is_success(distance),
                clipped,
                blocked,
            },
        })
    }

    /// The table's walls (the physics' boxes, cut to the view), the goal (a dot and the
    /// success ring), the pusher and the puck at their bodies' positions with their
    /// colliders' radii; the effector is the puck (its distance to the goal is the task's).
    /// Before the first reset: the walls only.
    fn scene(&self) -> Scene {
        let mut s = Scene::new(VIEW);
        for (c, h) in walls() {
            let rect = [c[0] - h[0], c[1] - h[1], c[0] + h[0], c[1] + h[1]];
            if let Some(wall) = scene::clip_rect(rect, VIEW, palette::WALL) {
                s.push(wall);
            }
        }
        let Some(t) = &self.table else {
            return s;
        };
        s.push(scene::Shape::disk(self.goal, GOAL_DOT, palette::GOAL));
        let mut disk = |body: RigidBodyHandle, radius: f32, fill| {
            let p = t.world.bodies[body].translation();
            let r = scene::ball_radius(&t.world, body).unwrap_or(radius);
            s.push(scene::Shape::disk([p.x, p.y], r, fill));
            [p.x, p.y]
        };
        disk(t.pusher, PUSHER_RADIUS, palette::BODY);
        let puck = disk(t.puck, PUCK_RADIUS, palette::OTHER);
        s.push(scene::Shape::success_ring(
            self.goal,
            self.spec.success_radius,
            RING_WIDTH,
        ));
        s.effector = Some(puck);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(seed: u64) -> Vec<f32> {
        let mut env = Pusher::new();
        let mut obs = [0.0; OBS_DIM];
        env.reset(seed, &mut obs);
        let mut trace = obs.to_vec();
        for t in 0..MAX_STEPS {
            // Drive at the puck so contacts happen.
            let (dx, dy) = (obs[4] - obs[0], obs[5] - obs[1]);
            let n = dx.hypot(dy).max(1e-6);
            let wobble = 0.3 * ((t as f32) * 0.1).sin();
            let a = [dx / n + wobble, dy / n - wobble];
            env.step(&a, &mut obs).unwrap();
            trace.extend_from_slice(&obs);
        }
        trace
    }

    #[test]
    fn same_seed_same_trajectory_with_contacts() {
        let a = rollout(11);
        assert_eq!(a, rollout(11));
        assert_ne!(a, rollout(12));
        // The puck moved: contacts happened.
        assert!((a[4] - a[a.len() - 6]).abs() + (a[5] - a[a.len() - 5]).abs() > 0.01);
    }

    /// Full force into the walls and the puck never leaves the table or overlaps.
    #[test]
    fn bodies_stay_on_the_table_and_apart() {
        let mut env = Pusher::new();
        let mut obs = [0.0; OBS_DIM];
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for seed in 0..30 {
            env.reset(seed, &mut obs);
            let mut a = [1.0f32, 1.0];
            for t in 0..MAX_STEPS {
                if t % 15 == 0 {
                    a = [
                        rng.random_range(-1.0..1.0f32).signum(),
                        rng.random_range(-1.0..1.0f32).signum(),
                    ];
                }
                env.step(&a, &mut obs).unwrap();
                for i in [0, 1, 4, 5] {
                    assert!(
                        obs[i].abs() < HALF_TABLE,
                        "seed {seed} step {t}: left the table {obs:?}"
                    );
                }
                let gap = (obs[0] - obs[4]).hypot(obs[1] - obs[5]);
                assert!(
                    gap > 0.5 * (PUSHER_RADIUS + PUCK_RADIUS),
                    "seed {seed}: disks overlap ({gap})"
                );
            }
        }
    }

    /// The walls drawn are the fixed colliders (cut to the view); the pusher and the puck
    /// are drawn at their bodies' positions with their colliders' radii, and the effector
    /// is the puck, whose distance to the drawn goal is the env's distance.
    #[test]
    fn the_scene_draws_the_bodies_the_distance_is_measured_from() {
        use crate::scene::{
            Shape, clip_rect,
            tests::{dist, inside},
        };
        let mut env = Pusher::new();
        let before = env.scene();
        assert_eq!(before.shapes.len(), 4, "the walls only");
        let mut obs = [0.0; OBS_DIM];
        env.reset(5, &mut obs);
        {
            let t = env.table.as_ref().unwrap();
            let fixed: Vec<Shape> = t
                .world
                .colliders
                .iter()
                .filter(|(_, c)| c.parent().is_none())
                .filter_map(|(_, c)| {
                    let a = c.compute_aabb();
                    clip_rect(
                        [a.mins.x, a.mins.y, a.maxs.x, a.maxs.y],
                        VIEW,
                        palette::WALL,
                    )
                })
                .collect();
            let drawn = &env.scene().shapes[..4];
            assert_eq!(fixed.len(), 4);
            for f in &fixed {
                let fb = f.bounds();
                assert!(
                    drawn.iter().any(|d| d
                        .bounds()
                        .iter()
                        .zip(fb)
                        .all(|(a, b)| (a - b).abs() < 1e-5)),
                    "{f:?}"
                );
            }
        }
        let circle = |s: &Scene, colour| s.disk_of(colour).unwrap();
        for t in 0..MAX_STEPS {
            let (dx, dy) = (obs[4] - obs[0], obs[5] - obs[1]);
            let n = dx.hypot(dy).max(1e-6);
            let out = env
                .step(&[dx / n, dy / n + 0.3 * (t as f32 * 0.2).sin()], &mut obs)
                .unwrap();
            let s = env.scene();
            let tb = env.table.as_ref().unwrap();
            let body = |h: RigidBodyHandle| {
                let p = tb.world.bodies[h].translation();
                [p.x, p.y]
            };
            let (pusher, pr) = circle(&s, palette::BODY);
            let (puck, qr) = circle(&s, palette::OTHER);
            assert_eq!((pusher, pr), (body(tb.pusher), PUSHER_RADIUS));
            assert_eq!((puck, qr), (body(tb.puck), PUCK_RADIUS));
            assert_eq!(s.effector, Some(puck));
            let (goal, _) = circle(&s, palette::GOAL);
            assert!(
                (dist(puck, goal) - out.info.distance).abs() < 1e-5,
                "step {t}"
            );
            assert!(s.shapes.iter().all(|sh| inside(sh, s.view, 1e-5)));
        }
        // The episode is over; its last frame is still drawn.
        assert_eq!(env.scene().shapes.len(), 8);
    }
}
