//! What an env looks like now: a list of shapes in world coordinates, read from the
//! physics state, for `imitate render` and `eval --gif` to rasterise.
//!
//! This crate draws nothing: [`Env::scene`](crate::Env::scene) only describes; the
//! rasteriser (the `viz` crate) maps [`Scene::view`] onto the picture, y up.

/// An RGBA colour, 8 bits a channel, not premultiplied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Colour(pub u8, pub u8, pub u8, pub u8);

impl Colour {
    pub const fn rgb(r: u8, g: u8, b: u8) -> Self {
        Colour(r, g, b, 255)
    }
    /// The same colour at `alpha` (0-255).
    pub const fn with_alpha(self, alpha: u8) -> Self {
        Colour(self.0, self.1, self.2, alpha)
    }
}

/// The palette envs draw with, so every env reads alike.
pub mod palette {
    use super::Colour;
    /// Background (floor, table, sky).
    pub const BACKGROUND: Colour = Colour::rgb(250, 250, 247);
    /// Walls, ground and fixed bodies.
    pub const WALL: Colour = Colour::rgb(90, 90, 96);
    /// The bodies the policy moves (links, limbs).
    pub const BODY: Colour = Colour::rgb(31, 119, 180);
    /// A second kind of moving body (the pusher's puck, a robot's far-side limbs).
    pub const OTHER: Colour = Colour::rgb(255, 127, 14);
    /// Joints.
    pub const JOINT: Colour = Colour::rgb(40, 40, 40);
    /// The goal or target.
    pub const GOAL: Colour = Colour::rgb(44, 160, 44);
    /// The effector (fingertip, ball) and its trail.
    pub const EFFECTOR: Colour = Colour::rgb(214, 39, 40);
}

/// One shape, in world coordinates (metres, y up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// A filled disk, with an outline of `outline_width` metres when that is above 0.
    Circle {
        centre: [f32; 2],
        radius: f32,
        fill: Colour,
        outline: Colour,
        outline_width: f32,
    },
    /// A stroked segment with round caps (`width` metres wide): links, capsules, rods.
    Segment {
        a: [f32; 2],
        b: [f32; 2],
        width: f32,
        colour: Colour,
    },
    /// A filled axis-aligned rectangle: walls, the ground.
    Rect {
        min: [f32; 2],
        max: [f32; 2],
        fill: Colour,
    },
    /// A ring (an unfilled circle `width` metres wide): a success radius.
    Ring {
        centre: [f32; 2],
        radius: f32,
        width: f32,
        colour: Colour,
    },
}

/// What an env looks like at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// The world rectangle to show, `[x_min, y_min, x_max, y_max]` (metres, y up). Envs
    /// whose bodies travel (legged robots) centre it on the body, so it moves.
    pub view: [f32; 4],
    /// Painted in order, so later shapes are on top.
    pub shapes: Vec<Shape>,
    /// The point whose path the renderer traces over an episode (fingertip, ball, puck,
    /// torso), if any.
    pub effector: Option<[f32; 2]>,
}

impl Scene {
    /// An empty scene showing `view`.
    pub fn new(view: [f32; 4]) -> Self {
        Self {
            view,
            shapes: Vec::new(),
            effector: None,
        }
    }

    pub fn push(&mut self, shape: Shape) -> &mut Self {
        self.shapes.push(shape);
        self
    }

    /// The centre and radius of the first disk filled with `fill` (e.g. the effector).
    pub fn disk_of(&self, fill: Colour) -> Option<([f32; 2], f32)> {
        self.shapes.iter().find_map(|s| match *s {
            Shape::Circle {
                centre,
                radius,
                fill: f,
                ..
            } if f == fill => Some((centre, radius)),
            _ => None,
        })
    }

    /// The view's width over its height.
    pub fn aspect(&self) -> f32 {
        let [x0, y0, x1, y1] = self.view;
        (x1 - x0) / (y1 - y0)
    }
}

impl Shape {
    /// A filled disk with no outline.
    pub const fn disk(centre: [f32; 2], radius: f32, fill: Colour) -> Self {
        Shape::Circle {
            centre,
            radius,
            fill,
            outline: fill,
            outline_width: 0.0,
        }
    }

    /// The goal's success radius as a ring `width` metres wide.
    pub const fn success_ring(goal: [f32; 2], radius: f32, width: f32) -> Self {
        Shape::Ring {
            centre: goal,
            radius,
            width,
            colour: palette::GOAL,
        }
    }

    /// The smallest axis-aligned box holding everything the shape paints,
    /// `[x_min, y_min, x_max, y_max]`.
    pub fn bounds(&self) -> [f32; 4] {
        let around = |c: [f32; 2], r: f32| [c[0] - r, c[1] - r, c[0] + r, c[1] + r];
        match *self {
            Shape::Circle {
                centre,
                radius,
                outline_width,
                ..
            } => around(centre, radius + outline_width.max(0.0) / 2.0),
            Shape::Segment { a, b, width, .. } => {
                let h = width / 2.0;
                [
                    a[0].min(b[0]) - h,
                    a[1].min(b[1]) - h,
                    a[0].max(b[0]) + h,
                    a[1].max(b[1]) + h,
                ]
            }
            Shape::Rect { min, max, .. } => [min[0], min[1], max[0], max[1]],
            Shape::Ring {
                centre,
                radius,
                width,
                ..
            } => around(centre, radius + width / 2.0),
        }
    }
}

/// The radius of the first ball collider on `body` (the drawn size is the simulated one).
pub(crate) fn ball_radius(
    world: &rapier2d::prelude::PhysicsWorld,
    body: rapier2d::prelude::RigidBodyHandle,
) -> Option<f32> {
    world.bodies.get(body)?.colliders().iter().find_map(|&c| {
        world
            .colliders
            .get(c)
            .and_then(|c| c.shape().as_ball())
            .map(|b| b.radius)
    })
}

/// `rect` cut to `view`, or `None` when they do not overlap.
pub(crate) fn clip_rect(rect: [f32; 4], view: [f32; 4], fill: Colour) -> Option<Shape> {
    let min = [rect[0].max(view[0]), rect[1].max(view[1])];
    let max = [rect[2].min(view[2]), rect[3].min(view[3])];
    (min[0] < max[0] && min[1] < max[1]).then_some(Shape::Rect { min, max, fill })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::REGISTRY;

    /// Whether `shape` lies inside `view` (to `tol` metres).
    pub(crate) fn inside(shape: &Shape, view: [f32; 4], tol: f32) -> bool {
        let b = shape.bounds();
        b[0] >= view[0] - tol
            && b[1] >= view[1] - tol
            && b[2] <= view[2] + tol
            && b[3] <= view[3] + tol
    }

    pub(crate) fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
        (a[0] - b[0]).hypot(a[1] - b[1])
    }

    fn check(scene: &Scene, what: &str) {
        let [x0, y0, x1, y1] = scene.view;
        assert!(
            scene.view.iter().all(|x| x.is_finite()) && x1 > x0 && y1 > y0,
            "{what}: view {:?}",
            scene.view
        );
        for shape in &scene.shapes {
            assert!(
                shape.bounds().iter().all(|x| x.is_finite()),
                "{what}: {shape:?}"
            );
        }
        if let Some(e) = scene.effector {
            assert!(e.iter().all(|x| x.is_finite()), "{what}: effector {e:?}");
        }
    }

    /// Every env has a scene before its first reset (its fixed parts) and after reset and
    /// a few steps (at least one shape, an effector, a finite view of positive size).
    #[test]
    fn every_env_has_a_finite_scene() {
        for entry in REGISTRY {
            let mut env = (entry.make)();
            check(&env.scene(), &format!("{} before reset", entry.id));
            let spec = env.spec().clone();
            let mut obs = vec![0.0; spec.obs_dim];
            env.reset(3, &mut obs);
            for t in 0..5 {
                let s = env.scene();
                check(&s, &format!("{} step {t}", entry.id));
                assert!(!s.shapes.is_empty(), "{}: an empty scene", entry.id);
                assert!(s.effector.is_some(), "{}: no effector", entry.id);
                let a: Vec<f32> = (0..spec.act_dim)
                    .map(|i| ((t + i) as f32 * 0.7).sin())
                    .collect();
                env.step(&a, &mut obs).unwrap();
            }
        }
    }

    #[test]
    fn bounds_cover_what_is_painted() {
        let s = Shape::Segment {
            a: [0.0, 1.0],
            b: [2.0, -1.0],
            width: 0.5,
            colour: palette::BODY,
        };
        assert_eq!(s.bounds(), [-0.25, -1.25, 2.25, 1.25]);
        let r = Shape::Ring {
            centre: [1.0, 1.0],
            radius: 0.5,
            width: 0.5,
            colour: palette::GOAL,
        };
        assert_eq!(r.bounds(), [0.25, 0.25, 1.75, 1.75]);
        assert!(clip_rect([0.0, 0.0, 1.0, 1.0], [2.0, 2.0, 3.0, 3.0], palette::WALL).is_none());
        assert_eq!(
            clip_rect([0.0, 0.0, 3.0, 1.0], [2.0, -1.0, 4.0, 3.0], palette::WALL),
            Some(Shape::Rect {
                min: [2.0, 0.0],
                max: [3.0, 1.0],
                fill: palette::WALL
            })
        );
    }
}
