//! `pointmaze-*`: a force-actuated ball in a maze of unit cells, after the D4RL /
//! Gymnasium-Robotics point mazes, on rapier2d.
//!
//! Spec (shared by every layout):
//!
//! - **Maze**: unit cells, `#` a static wall, `.` free; cell `(row, col)` has its centre at
//!   `x = col - (cols - 1) / 2`, `y = (rows - 1) / 2 - row`. Walls are merged per row into
//!   boxes, so the ball slides along them without catching on seams.
//! - **Ball**: radius 0.1, mass 1 kg, linear damping 2 s^-1 (rolling friction), no
//!   gravity (top-down); continuous collision detection on, so it cannot tunnel.
//! - **Action** (2): force in [-1, 1]^2, scaled by 5 N. Out-of-bound actions are clipped
//!   and counted; NaN is an error.
//! - **Time**: physics dt 0.02 s, frame skip 2, so one step is 0.04 s.
//! - **Observation** (6): ball x, y, ball vx, vy, goal x, goal y.
//! - **Reset**: start and goal cells drawn uniformly from the free cells (distinct), or
//!   fixed by the layout (`pointmaze-fork`); positions are cell centres plus uniform
//!   noise in +-0.25 on each axis (the fork's start: on x only); the ball starts at rest.
//! - **Static friction** (`pointmaze-fork` only): a ball at rest (speed under 0.05) stays
//!   at rest while the commanded force is at most 1.5 N (0.3 of the full force).
//! - **Reward**: sparse (1 on reaching the goal, else 0), or dense (`-dense` ids:
//!   `exp(-distance)` per step).
//! - **Success / termination**: the episode terminates, successfully, the first time the
//!   ball's centre is within 0.45 of the goal (distance <= 0.45, as D4RL writes it);
//!   otherwise it is truncated at the layout's limit.
//! - **Blocked** (`info.blocked`): the ball touches a wall; for `pointmaze-fork`, the ball
//!   is above the block, not in either route's column (where a policy that averages the
//!   two routes' actions stays).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier2d::prelude::*;

use crate::scene::{self, Scene, palette};
use crate::{Env, EnvError, EnvSpec, StepInfo, StepOutcome, clip_action, ensure_finite};

pub const BALL_RADIUS: f32 = 0.1;
pub const FORCE: f32 = 5.0;
pub const DAMPING: f32 = 2.0;
pub const PHYSICS_DT: f32 = 0.02;
pub const FRAME_SKIP: u32 = 2;
pub const SUCCESS_RADIUS: f32 = 0.45;
pub const RESET_NOISE: f32 = 0.25;
pub const OBS_DIM: usize = 6;
/// Speed under which a ball counts as at rest for static friction.
pub const REST_SPEED: f32 = 0.05;
/// Drawn goal disk and success-ring width (metres).
const GOAL_DOT: f32 = 0.08;
const RING_WIDTH: f32 = 0.03;

/// A maze: its cells, episode limit, and optionally fixed start and goal cells.
#[derive(Debug)]
pub struct Layout {
    pub name: &'static str,
    pub rows: &'static [&'static str],
    pub max_steps: u32,
    pub start: Option<(usize, usize)>,
    pub goal: Option<(usize, usize)>,
    /// For the fork: the wall cells between the routes (`blocked`: the ball is in a cell
    /// above them, in none of the routes' columns).
    pub divider: &'static [(usize, usize)],
    /// Half-widths (x, y) of the uniform noise added to the start and goal cell centres.
    pub start_noise: [f32; 2],
    pub goal_noise: [f32; 2],
    /// Largest force (N) that leaves a ball at rest where it is (0.0: no static friction).
    pub static_friction: f32,
}

pub const UMAZE: Layout = Layout {
    name: "pointmaze-umaze",
    rows: &["#####", "#...#", "###.#", "#...#", "#####"],
    max_steps: 300,
    start: None,
    goal: None,
    divider: &[],
    start_noise: [RESET_NOISE; 2],
    goal_noise: [RESET_NOISE; 2],
    static_friction: 0.0,
};

pub const MEDIUM: Layout = Layout {
    name: "pointmaze-medium",
    rows: &[
        "########", "#..##..#", "#..#...#", "##...###", "#..#...#", "#.#..#.#", "#...#..#",
        "########",
    ],
    max_steps: 600,
    start: None,
    goal: None,
    divider: &[],
    start_noise: [RESET_NOISE; 2],
    goal_noise: [RESET_NOISE; 2],
    static_friction: 0.0,
};

/// Two equally short routes around a central block. The ball starts at rest in the
/// middle of a corridor along the top of the block, so the first thing the demonstrator
/// does is pick a side: full force left or full force right, from the start state itself
/// (the start noise is along the corridor only, and the goal noise does not change the
/// choice, so both routes begin at every start). The average of the two is no force at
/// all, and static friction keeps a ball at rest under a push of up to 0.3 of full force:
/// a policy that averages the routes stays at the start, above the block.
pub const FORK: Layout = Layout {
    name: "pointmaze-fork",
    rows: &[
        "#######", "#.....#", "#.###.#", "#.###.#", "#.....#", "#######",
    ],
    max_steps: 200,
    start: Some((1, 3)),
    goal: Some((4, 3)),
    divider: &[(2, 2), (2, 3), (2, 4), (3, 2), (3, 3), (3, 4)],
    start_noise: [RESET_NOISE, 0.0],
    goal_noise: [RESET_NOISE; 2],
    static_friction: 0.3 * FORCE,
};

impl Layout {
    pub fn height(&self) -> usize {
        self.rows.len()
    }

    pub fn width(&self) -> usize {
        self.rows[0].len()
    }

    pub fn is_wall(&self, r: usize, c: usize) -> bool {
        self.rows[r].as_bytes()[c] == b'#'
    }

    pub fn free_cells(&self) -> Vec<(usize, usize)> {
        (0..self.height())
            .flat_map(|r| (0..self.width()).map(move |c| (r, c)))
            .filter(|&(r, c)| !self.is_wall(r, c))
            .collect()
    }

    pub fn centre(&self, (r, c): (usize, usize)) -> [f32; 2] {
        [
            c as f32 - (self.width() as f32 - 1.0) / 2.0,
            (self.height() as f32 - 1.0) / 2.0 - r as f32,
        ]
    }

    /// The wall boxes the physics builds, as (centre, half extents): each row's runs of
    /// wall cells merged into one box (so the ball slides along them).
    pub fn wall_boxes(&self) -> Vec<([f32; 2], [f32; 2])> {
        let mut boxes = Vec::new();
        for r in 0..self.height() {
            let mut c = 0;
            while c < self.width() {
                if !self.is_wall(r, c) {
                    c += 1;
                    continue;
                }
                let first = c;
                while c < self.width() && self.is_wall(r, c) {
                    c += 1;
                }
                let [x0, y] = self.centre((r, first));
                let len = (c - first) as f32;
                boxes.push(([x0 - 0.5 + len / 2.0, y], [len / 2.0, 0.5]));
            }
        }
        boxes
    }

    /// The maze's outer edges, `[x_min, y_min, x_max, y_max]` (unit cells around the
    /// origin).
    pub fn bounds(&self) -> [f32; 4] {
        let (w, h) = (self.width() as f32 / 2.0, self.height() as f32 / 2.0);
        [-w, -h, w, h]
    }

    /// The cell containing point `(x, y)` (clamped to the grid).
    pub fn cell_of(&self, x: f32, y: f32) -> (usize, usize) {
        let c = (x + (self.width() as f32 - 1.0) / 2.0).round();
        let r = ((self.height() as f32 - 1.0) / 2.0 - y).round();
        (
            (r.max(0.0) as usize).min(self.height() - 1),
            (c.max(0.0) as usize).min(self.width() - 1),
        )
    }

    /// Distance from `(x, y)` to the nearest point of wall cell `(r, c)`.
    pub fn distance_to_cell(&self, x: f32, y: f32, cell: (usize, usize)) -> f32 {
        let [cx, cy] = self.centre(cell);
        let dx = ((x - cx).abs() - 0.5).max(0.0);
        let dy = ((y - cy).abs() - 0.5).max(0.0);
        dx.hypot(dy)
    }

    pub fn spec(&self, dense: bool) -> EnvSpec {
        EnvSpec {
            id: if dense {
                dense_id(self.name)
            } else {
                self.name
            },
            obs_dim: OBS_DIM,
            act_dim: 2,
            action_low: vec![-1.0; 2],
            action_high: vec![1.0; 2],
            step_dt: PHYSICS_DT * FRAME_SKIP as f32,
            frame_skip: FRAME_SKIP,
            max_episode_steps: self.max_steps,
            success_radius: SUCCESS_RADIUS,
            loose_success_radius: 1.0,
            success: crate::SuccessRule::ReachedGoal,
            reference: if self.divider.is_empty() {
                "D4RL / Gymnasium-Robotics PointMaze (same layouts, goal radius 0.45 and \
                 sparse or dense reward) on rapier2d: a disk pushed by a force, not MuJoCo's \
                 ball with slide joints"
            } else {
                "built here on the PointMaze rules: two equally short routes for multimodal \
                 demonstrations"
            },
            reward: if dense {
                "exp(-distance to goal) per step"
            } else {
                "1 on reaching the goal (distance <= 0.45), else 0"
            },
            observation: "ball x, y, ball vx, vy, goal x, goal y",
            blocked: if self.divider.is_empty() {
                crate::BlockedReport {
                    label: "ended blocked",
                    meaning: "the ball against a wall",
                    always: false,
                }
            } else {
                crate::BlockedReport {
                    label: "ended between routes",
                    meaning: "above the block, in neither route",
                    always: true,
                }
            },
        }
    }
}

fn dense_id(name: &str) -> &'static str {
    match name {
        "pointmaze-umaze" => "pointmaze-umaze-dense",
        "pointmaze-medium" => "pointmaze-medium-dense",
        _ => "pointmaze-fork-dense",
    }
}

/// The point-maze env on one layout; see the module docs for its spec.
pub struct PointMaze {
    layout: &'static Layout,
    spec: EnvSpec,
    dense: bool,
    /// The world of the last episode, kept after it ends so [`Env::scene`] shows its end.
    world: Option<(PhysicsWorld, RigidBodyHandle)>,
    /// An episode is under way (`step` may be called).
    running: bool,
    goal: [f32; 2],
    steps: u32,
    clipped: [f32; 2],
    /// For a layout with a divider: its top row and its first and last columns (the
    /// cells above them, between the routes, are what `blocked` means there).
    between: Option<(usize, usize, usize)>,
}

impl PointMaze {
    pub fn new(layout: &'static Layout, dense: bool) -> Self {
        let d = layout.divider;
        let between = match (
            d.iter().map(|c| c.0).min(),
            d.iter().map(|c| c.1).min(),
            d.iter().map(|c| c.1).max(),
        ) {
            (Some(top), Some(left), Some(right)) => Some((top, left, right)),
            _ => None,
        };
        Self {
            between,
            spec: layout.spec(dense),
            layout,
            dense,
            world: None,
            running: false,
            goal: [0.0; 2],
            steps: 0,
            clipped: [0.0; 2],
        }
    }

    pub fn layout(&self) -> &'static Layout {
        self.layout
    }

    fn build(&self, start: [f32; 2]) -> (PhysicsWorld, RigidBodyHandle) {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = PHYSICS_DT;
        for (centre, half) in self.layout.wall_boxes() {
            world.insert_collider(
                ColliderBuilder::cuboid(half[0], half[1])
                    .translation(Vector::new(centre[0], centre[1]))
                    .friction(0.0),
                None,
            );
        }
        let (ball, _) = world.insert(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(start[0], start[1]))
                .linear_damping(DAMPING)
                .lock_rotations()
                .ccd_enabled(true)
                .can_sleep(false),
            ColliderBuilder::ball(BALL_RADIUS)
                .density(1.0 / (std::f32::consts::PI * BALL_RADIUS * BALL_RADIUS))
                .friction(0.0)
                .restitution(0.0),
        );
        (world, ball)
    }

    fn observe(&self, world: &PhysicsWorld, ball: RigidBodyHandle, obs: &mut [f32]) -> f32 {
        let b = &world.bodies[ball];
        let (p, v) = (b.translation(), b.linvel());
        obs[..OBS_DIM].copy_from_slice(&[p.x, p.y, v.x, v.y, self.goal[0], self.goal[1]]);
        (p.x - self.goal[0]).hypot(p.y - self.goal[1])
    }

    fn blocked(&self, x: f32, y: f32) -> bool {
        let (r, c) = self.layout.cell_of(x, y);
        if let Some((top, left, right)) = self.between {
            return r < top && (left..=right).contains(&c);
        }
        let near = |cell| self.layout.distance_to_cell(x, y, cell) < BALL_RADIUS + 0.02;
        (r.saturating_sub(1)..=(r + 1).min(self.layout.height() - 1))
            .flat_map(|rr| {
                (c.saturating_sub(1)..=(c + 1).min(self.layout.width() - 1)).map(move |cc| (rr, cc))
            })
            .any(|cell| self.layout.is_wall(cell.0, cell.1) && near(cell))
    }
}

impl Env for PointMaze {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let free = self.layout.free_cells();
        let start_cell = self
            .layout
            .start
            .unwrap_or_else(|| free[rng.random_range(0..free.len())]);
        let goal_cell = self.layout.goal.unwrap_or_else(|| {
            loop {
                let g = free[rng.random_range(0..free.len())];
                if g != start_cell {
                    break g;
                }
            }
        });
        let mut jitter = |p: [f32; 2], noise: [f32; 2]| {
            let mut axis = |v: f32, n: f32| {
                if n > 0.0 {
                    v + rng.random_range(-n..n)
                } else {
                    v
                }
            };
            [axis(p[0], noise[0]), axis(p[1], noise[1])]
        };
        let start = jitter(self.layout.centre(start_cell), self.layout.start_noise);
        self.goal = jitter(self.layout.centre(goal_cell), self.layout.goal_noise);
        let (world, ball) = self.build(start);
        self.observe(&world, ball, obs);
        self.world = Some((world, ball));
        self.running = true;
        self.steps = 0;
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        let clipped = clip_action(&self.spec, action, &mut self.clipped)?;
        let a = self.clipped;
        let Some((mut world, ball)) = self.world.take_if(|_| self.running) else {
            return Err(EnvError::NotRunning { env: self.spec.id });
        };
        let force = Vector::new(a[0] * FORCE, a[1] * FORCE);
        let stick =
            self.layout.static_friction > 0.0 && force.length() <= self.layout.static_friction;
        for _ in 0..FRAME_SKIP {
            let b = &mut world.bodies[ball];
            b.reset_forces(false);
            if stick && b.linvel().length() < REST_SPEED {
                b.set_linvel(Vector::ZERO, false);
            } else {
                b.add_force(force, false);
            }
            world.step();
        }
        self.steps += 1;
        let distance = self.observe(&world, ball, obs);
        ensure_finite(&obs[..OBS_DIM], self.spec.id, self.steps)?;
        let success = self.spec.is_success(distance);
        let truncated = !success && self.steps >= self.layout.max_steps;
        let reward = if self.dense {
            (-distance).exp()
        } else {
            success as u8 as f32
        };
        let blocked = self.blocked(obs[0], obs[1]);
        self.running = !(success || truncated);
        self.world = Some((world, ball));
        Ok(StepOutcome {
            reward,
            terminated: success,
            truncated,
            info: StepInfo {
                distance,
                success,
                clipped,
                blocked,
            },
        })
    }

    /// The walls (the boxes the physics collides with), the goal (a dot and the success
    /// ring) and the ball at its body's position with its collider's radius (the
    /// effector); the view is the maze's bounds. Before the first reset: the walls only.
    fn scene(&self) -> Scene {
        let mut s = Scene::new(self.layout.bounds());
        for (c, h) in self.layout.wall_boxes() {
            s.push(scene::Shape::Rect {
                min: [c[0] - h[0], c[1] - h[1]],
                max: [c[0] + h[0], c[1] + h[1]],
                fill: palette::WALL,
            });
        }
        let Some((world, ball)) = &self.world else {
            return s;
        };
        s.push(scene::Shape::disk(self.goal, GOAL_DOT, palette::GOAL));
        let p = world.bodies[*ball].translation();
        let centre = [p.x, p.y];
        let radius = scene::ball_radius(world, *ball).unwrap_or(BALL_RADIUS);
        s.push(scene::Shape::disk(centre, radius, palette::EFFECTOR));
        s.push(scene::Shape::success_ring(
            self.goal,
            self.spec.success_radius,
            RING_WIDTH,
        ));
        s.effector = Some(centre);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(layout: &'static Layout, seed: u64) -> Vec<f32> {
        let mut env = PointMaze::new(layout, false);
        let mut obs = [0.0; OBS_DIM];
        env.reset(seed, &mut obs);
        let mut trace = obs.to_vec();
        for t in 0..100 {
            let a = [((t as f32) * 0.21).sin(), ((t as f32) * 0.13).cos()];
            let out = env.step(&a, &mut obs).unwrap();
            trace.extend_from_slice(&obs);
            if out.done() {
                break;
            }
        }
        trace
    }

    #[test]
    fn same_seed_same_trajectory() {
        for layout in [&UMAZE, &MEDIUM, &FORK] {
            assert_eq!(rollout(layout, 5), rollout(layout, 5));
            assert_ne!(rollout(layout, 5), rollout(layout, 6));
        }
    }

    /// A ball at rest stays under a push of at most the static friction and moves under a
    /// stronger one; the fork's start is the same state for either route, and the average
    /// of the two routes' first actions (no force) leaves the ball between the routes.
    #[test]
    fn fork_static_friction_holds_the_average_of_the_routes() {
        let mut env = PointMaze::new(&FORK, false);
        let mut obs = [0.0; OBS_DIM];
        for seed in 0..20 {
            env.reset(seed, &mut obs);
            let start = obs;
            assert_eq!(start[1], FORK.centre(FORK.start.unwrap())[1]);
            let weak = FORK.static_friction / FORCE;
            for t in 0..FORK.max_steps {
                let out = env.step(&[weak, 0.0], &mut obs).unwrap();
                assert!(out.info.blocked, "between the routes at step {t}");
                if out.done() {
                    assert!(out.truncated && !out.info.success);
                }
            }
            assert_eq!(&obs[..4], &start[..4], "seed {seed}: the ball moved");
            env.reset(seed, &mut obs);
            for _ in 0..10 {
                env.step(&[weak * 1.1, 0.0], &mut obs).unwrap();
            }
            assert!(
                obs[0] > start[0] + 0.01 && obs[2] > 0.0,
                "a stronger push moves it"
            );
            // Once moving, a weak push keeps acting (friction only holds a ball at rest):
            // the same history, then a weak push versus none.
            let mut twin = PointMaze::new(&FORK, false);
            let mut twin_obs = [0.0; OBS_DIM];
            twin.reset(seed, &mut twin_obs);
            for _ in 0..10 {
                twin.step(&[weak * 1.1, 0.0], &mut twin_obs).unwrap();
            }
            env.step(&[weak * 0.5, 0.0], &mut obs).unwrap();
            twin.step(&[0.0, 0.0], &mut twin_obs).unwrap();
            assert!(
                obs[2] > twin_obs[2] && twin_obs[2] > 0.0,
                "{obs:?} {twin_obs:?}"
            );
            // In a route's column the ball is no longer between the routes.
            env.reset(seed, &mut obs);
            let mut left = false;
            for _ in 0..60 {
                let out = env.step(&[-1.0, 0.0], &mut obs).unwrap();
                if obs[0] < -1.5 {
                    assert!(!out.info.blocked, "x = {}", obs[0]);
                    left = true;
                }
            }
            assert!(left, "full force reaches the left route");
        }
    }

    /// The other layouts have no static friction: a slow ball with no force keeps rolling.
    #[test]
    fn only_the_fork_has_static_friction() {
        for layout in [&UMAZE, &MEDIUM] {
            assert_eq!(layout.static_friction, 0.0);
            let mut env = PointMaze::new(layout, false);
            let mut obs = [0.0; OBS_DIM];
            env.reset(2, &mut obs);
            env.step(&[0.1, 0.0], &mut obs).unwrap();
            let (x, v) = (obs[0], obs[2]);
            assert!(v > 0.0 && v < REST_SPEED, "v = {v}");
            env.step(&[0.0, 0.0], &mut obs).unwrap();
            assert!(
                obs[0] > x && obs[2] > 0.0,
                "{}: a slow ball froze",
                layout.name
            );
        }
    }

    /// Full-force actions, switching often, never put the ball inside a wall.
    #[test]
    fn the_ball_never_passes_through_a_wall() {
        for layout in [&UMAZE, &MEDIUM, &FORK] {
            let walls: Vec<(usize, usize)> = (0..layout.height())
                .flat_map(|r| (0..layout.width()).map(move |c| (r, c)))
                .filter(|&(r, c)| layout.is_wall(r, c))
                .collect();
            let mut env = PointMaze::new(layout, false);
            let mut obs = [0.0; OBS_DIM];
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let mut worst = f32::INFINITY;
            for seed in 0..40 {
                env.reset(seed, &mut obs);
                let mut a = [1.0f32, 1.0];
                for t in 0..layout.max_steps {
                    if t % 7 == 0 {
                        a = [
                            if rng.random::<bool>() { 1.0 } else { -1.0 },
                            if rng.random::<bool>() { 1.0 } else { -1.0 },
                        ];
                    }
                    let out = env.step(&a, &mut obs).unwrap();
                    for &w in &walls {
                        worst = worst.min(layout.distance_to_cell(obs[0], obs[1], w));
                    }
                    if out.done() {
                        break;
                    }
                }
            }
            // Penetration may be a little under the radius (soft contacts), never through.
            assert!(
                worst > BALL_RADIUS * 0.5,
                "{}: ball centre {worst} from a wall",
                layout.name
            );
        }
    }

    #[test]
    fn reset_draws_distinct_free_cells() {
        let mut env = PointMaze::new(&MEDIUM, true);
        let mut obs = [0.0; OBS_DIM];
        for seed in 0..50 {
            env.reset(seed, &mut obs);
            let s = MEDIUM.cell_of(obs[0], obs[1]);
            let g = MEDIUM.cell_of(obs[4], obs[5]);
            assert!(!MEDIUM.is_wall(s.0, s.1) && !MEDIUM.is_wall(g.0, g.1));
            assert_ne!(s, g);
            assert_eq!(&obs[2..4], &[0.0, 0.0]);
        }
    }

    #[test]
    fn reaching_the_goal_terminates_with_success() {
        let mut env = PointMaze::new(&UMAZE, false);
        let mut obs = [0.0; OBS_DIM];
        env.reset(3, &mut obs);
        // Push straight at the goal; in the U-maze some seeds have a straight line.
        let mut done = None;
        for _ in 0..300 {
            let (dx, dy) = (obs[4] - obs[0], obs[5] - obs[1]);
            let n = dx.hypot(dy).max(1e-6);
            let out = env.step(&[dx / n, dy / n], &mut obs).unwrap();
            if out.done() {
                done = Some(out);
                break;
            }
        }
        let out = done.unwrap();
        assert_eq!(out.terminated, out.info.success);
        assert_eq!(out.reward, out.info.success as u8 as f32);
    }

    /// The walls drawn are the fixed colliders; the ball is drawn at its body's position
    /// with its collider's radius, and that position's distance to the drawn goal is the
    /// env's distance, to the episode's last frame.
    #[test]
    fn the_scene_draws_the_colliders_and_the_ball() {
        use crate::scene::{
            Shape,
            tests::{dist, inside},
        };
        let rects = |s: &Scene| -> Vec<[f32; 4]> {
            s.shapes
                .iter()
                .filter_map(|s| match *s {
                    Shape::Rect { min, max, .. } => Some([min[0], min[1], max[0], max[1]]),
                    _ => None,
                })
                .collect()
        };
        for layout in [&UMAZE, &MEDIUM, &FORK] {
            let mut env = PointMaze::new(layout, false);
            let before = env.scene();
            assert_eq!(before.view, layout.bounds());
            let walls = rects(&before);
            assert_eq!(walls.len(), before.shapes.len(), "walls only before reset");
            for r in 0..layout.height() {
                for c in 0..layout.width() {
                    let [x, y] = layout.centre((r, c));
                    let covered = walls
                        .iter()
                        .any(|w| w[0] < x && x < w[2] && w[1] < y && y < w[3]);
                    assert_eq!(
                        covered,
                        layout.is_wall(r, c),
                        "{} cell {r},{c}",
                        layout.name
                    );
                }
            }
            let mut obs = [0.0; OBS_DIM];
            env.reset(2, &mut obs);
            {
                let (world, _) = env.world.as_ref().unwrap();
                let mut fixed: Vec<[f32; 4]> = world
                    .colliders
                    .iter()
                    .filter(|(_, c)| c.parent().is_none())
                    .map(|(_, c)| {
                        let a = c.compute_aabb();
                        [a.mins.x, a.mins.y, a.maxs.x, a.maxs.y]
                    })
                    .collect();
                let mut drawn = rects(&env.scene());
                let key = |r: &[f32; 4]| (-r[1] * 1e4 + r[0]) as i64;
                fixed.sort_by_key(key);
                drawn.sort_by_key(key);
                assert_eq!(fixed.len(), drawn.len());
                for (f, d) in fixed.iter().zip(&drawn) {
                    assert!(
                        f.iter().zip(d).all(|(a, b)| (a - b).abs() < 1e-5),
                        "{f:?} {d:?}"
                    );
                }
            }
            let mut ended = false;
            for t in 0..layout.max_steps {
                let (dx, dy) = (obs[4] - obs[0], obs[5] - obs[1]);
                let a = [dx + 0.5 * (t as f32 * 0.1).sin(), dy];
                let out = env.step(&a, &mut obs).unwrap();
                let s = env.scene();
                let (centre, radius) = s.disk_of(palette::EFFECTOR).expect("the ball");
                let goal = s
                    .shapes
                    .iter()
                    .find_map(|s| match *s {
                        Shape::Ring { centre, radius, .. } if radius == SUCCESS_RADIUS => {
                            Some(centre)
                        }
                        _ => None,
                    })
                    .expect("the success ring");
                let (world, ball) = env.world.as_ref().unwrap();
                let p = world.bodies[*ball].translation();
                assert_eq!(centre, [p.x, p.y]);
                assert_eq!(radius, BALL_RADIUS);
                assert_eq!(s.effector, Some(centre));
                assert!(
                    (dist(centre, goal) - out.info.distance).abs() < 1e-5,
                    "{} step {t}",
                    layout.name
                );
                assert!(s.shapes.iter().all(|sh| inside(sh, s.view, 1e-4)));
                if out.done() {
                    ended = true;
                    break;
                }
            }
            assert!(ended, "{}: the episode ends", layout.name);
            // Its last frame is still drawn.
            assert_eq!(env.scene().shapes.len(), before.shapes.len() + 3);
        }
    }
}
