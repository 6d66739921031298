//! Environments behind one [`Env`] trait, with Gymnasium semantics.
//!
//! - [`Env`]: `reset(seed)` then `step(action)` until `terminated` or `truncated`.
//!   Observations are written into caller-owned buffers so a rollout loop never
//!   allocates per step.
//! - [`EnvSpec`]: the spaces, bounds, time step, limits and success rule of an env.
//! - [`VecEnv`]: K envs of one kind stepped together over flat row-major buffers.
//! - [`make`] / [`spec`]: envs by id: the built-in [`REGISTRY`] and those another crate
//!   added with [`register`] (a binary of its own that registers its envs, then runs the
//!   command line: every role it starts runs the same binary, so every role sees them).
//! - [`load_foreign`]: a Gymnasium env or a factory's (`[env] gymnasium` / `factory`), made
//!   by the Python package's native module where it is loaded.
//! - [`reacher`]: planar 2-link arm on rapier2d; [`pusher`]: the 6.884 puck pusher;
//!   [`maze`]: D4RL-style point mazes.
//! - [`hopper`], [`walker`], [`cheetah`]: Gymnasium v5's planar legged robots on rapier2d
//!   multibodies ([`locomotion`] holds what they share).
//! - [`urdf`]: a robot arm read from a URDF file reaching a target, on a rapier3d multibody
//!   (`[env] urdf = "robot.urdf"`; id `urdf:PATH`).
//!
//! This crate knows nothing of processes, policies or the wire.

pub mod cheetah;
mod foreign;
pub mod hopper;
pub mod locomotion;
pub mod maze;
pub mod pusher;
pub mod reacher;
pub mod scene;
pub mod urdf;
mod vec_env;
pub mod walker;

pub use foreign::{
    ForeignEnv, ForeignSource, ListGymnasium, MakeForeign, gymnasium_ids, gymnasium_source,
    has_foreign_maker, is_foreign_id, load_foreign, register_foreign_maker,
    register_gymnasium_lister,
};
pub use scene::{Colour, Scene, Shape};
pub use vec_env::{EpisodeEnd, VecEnv};

/// What an env is: every number a user needs to know about the task.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    /// Registry id, e.g. `reacher`.
    pub id: &'static str,
    /// Length of the observation vector.
    pub obs_dim: usize,
    /// Length of the action vector.
    pub act_dim: usize,
    /// Lower action bound per dimension (actions below are clipped and counted).
    pub action_low: Vec<f32>,
    /// Upper action bound per dimension.
    pub action_high: Vec<f32>,
    /// Simulated seconds per `step` (physics dt times frame skip).
    pub step_dt: f32,
    /// Physics steps per `step`.
    pub frame_skip: u32,
    /// Steps after which an episode is truncated.
    pub max_episode_steps: u32,
    /// Success radius: see [`EnvSpec::success`] for when the distance is judged; a distance
    /// counts when it is at most this ([`within`]).
    pub success_radius: f32,
    /// A looser radius also reported by evaluation (one seed course grades with it).
    pub loose_success_radius: f32,
    /// When success is judged: at the end of the episode, or the first time the goal is
    /// reached (which ends the episode).
    pub success: SuccessRule,
    /// The task this env is modelled on, and how it differs.
    pub reference: &'static str,
    /// One line on the reward.
    pub reward: &'static str,
    /// One line per observation component.
    pub observation: &'static str,
    /// What `info.blocked` means in this env, as evaluation reports it.
    pub blocked: BlockedReport,
}

/// When an env judges success.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SuccessRule {
    /// The episode runs to its step limit; it succeeded when its final distance to the goal
    /// is within the radius (Reacher, the 6.884 pusher).
    FinalDistance,
    /// The episode terminates, successfully, the first time the distance is within the
    /// radius (D4RL / Gymnasium-Robotics point mazes).
    ReachedGoal,
    /// No goal: an episode succeeds when it runs to its step limit without terminating
    /// (a legged robot that did not fall). Returns are the figure to read.
    Survived,
    /// The env says (a Gymnasium env's `info[success_key]` at the episode's last step).
    Reported,
    /// No success figure: the env does not say (a Gymnasium env whose info has no
    /// `is_success`, as MuJoCo's locomotion envs). Returns are the figure to read; the
    /// success columns of `log.csv` are NaN.
    None,
}

impl SuccessRule {
    /// One line for `imitate envs` and `imitate eval`.
    pub fn describe(self, radius: f32) -> String {
        match self {
            SuccessRule::FinalDistance => {
                format!("final distance to the goal <= {radius} at the end of the episode")
            }
            SuccessRule::ReachedGoal => {
                format!(
                    "distance to the goal <= {radius} at any step (the episode then terminates)"
                )
            }
            SuccessRule::Survived => {
                "the episode reaches its step limit without terminating (no fall)".to_owned()
            }
            SuccessRule::Reported => {
                "the env's info says so at the episode's last step (`is_success` or \
                 env.success_key)"
                    .to_owned()
            }
            SuccessRule::None => {
                "none: the env's info has no `is_success` (set env.success_key to name \
                 another); returns only"
                    .to_owned()
            }
        }
    }

    /// Whether success is judged by a distance to a goal (and distances mean anything).
    pub fn uses_distance(self) -> bool {
        matches!(self, SuccessRule::FinalDistance | SuccessRule::ReachedGoal)
    }

    /// Whether the env has a success figure at all.
    pub fn has_success(self) -> bool {
        self != SuccessRule::None
    }
}

/// The one distance test of every success rule: `distance <= radius`, as the reference
/// tasks write it.
pub fn within(distance: f32, radius: f32) -> bool {
    distance <= radius
}

impl EnvSpec {
    /// Whether `distance` to the goal counts as success.
    pub fn is_success(&self, distance: f32) -> bool {
        within(distance, self.success_radius)
    }
}

/// How evaluation names the episodes that ended blocked (`info.blocked`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BlockedReport {
    /// What such an episode is called, e.g. `ended between routes`.
    pub label: &'static str,
    /// Where the effector is then, e.g. `above the block, in neither route`.
    pub meaning: &'static str,
    /// Report the rate even when it is 0: it is the failure this env is built to show.
    pub always: bool,
}

/// What one `step` returned besides the observation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepOutcome {
    pub reward: f32,
    /// The task ended by itself (goal state or failure); no bootstrapping past it.
    pub terminated: bool,
    /// The episode hit its step limit.
    pub truncated: bool,
    pub info: StepInfo,
}

impl StepOutcome {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// Per-step diagnostics (Gymnasium's `info`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepInfo {
    /// Distance from the effector (fingertip, ball, puck) to the goal after this step.
    pub distance: f32,
    /// The distance is within the success radius now ([`EnvSpec::is_success`]).
    pub success: bool,
    /// Number of action components that were outside the bounds and got clipped.
    pub clipped: u32,
    /// The effector is stuck at an obstacle (per-env meaning, in its spec; for
    /// pointmaze-fork: between the two routes, on neither).
    pub blocked: bool,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EnvError {
    #[error("unknown env `{0}`; known envs: {known}", known = known_ids())]
    UnknownEnv(String),
    #[error("env `{0}` is registered already (each id names one env)")]
    DuplicateEnv(String),
    #[error("env `{id}` cannot be registered: {why}")]
    BadEntry { id: String, why: String },
    #[error("{env}: action has {got} components, expected {expected}")]
    ActionDim {
        env: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("{env}: action component {index} is {value} (NaN or infinite actions are refused)")]
    NonFiniteAction {
        env: &'static str,
        index: usize,
        value: f32,
    },
    #[error(
        "{env}: the physics state became non-finite at step {step} (a blow-up); the episode is discarded"
    )]
    NonFiniteState { env: &'static str, step: u32 },
    #[error(
        "{env}: its reset returned an observation that is not finite (NaN or infinity): no \
         episode can start from it"
    )]
    NonFiniteReset { env: &'static str },
    #[error("{env}: step called before reset or after the episode ended")]
    NotRunning { env: &'static str },
    #[error(
        "env `{0}` is a Python env: install the Python package (pip install ./python) and \
         run the config with its command (`python -m imitate run CONFIG`) or \
         `imitate.run(CONFIG)`, whose roles are Python processes"
    )]
    NoPython(String),
    /// A Python env failed: where and why (the traceback's last line).
    #[error("{env}: {message}")]
    Foreign { env: &'static str, message: String },
}

/// A Gymnasium-style environment.
pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;
    /// Starts an episode; the same seed gives the same initial state and, with the same
    /// actions, the same trajectory. Writes the first observation into `obs`.
    fn reset(&mut self, seed: u64, obs: &mut [f32]);
    /// [`Env::reset`] for an env that can fail (a Python env that raises): what
    /// [`VecEnv`] calls. The default never fails.
    fn try_reset(&mut self, seed: u64, obs: &mut [f32]) -> Result<(), EnvError> {
        self.reset(seed, obs);
        Ok(())
    }
    /// Advances one step; writes the next observation into `obs`.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError>;
    /// What the env looks like now (after `reset` or `step`), read from its physics
    /// state: bodies, joints, target or goal, walls. Before the first reset: the
    /// env's fixed parts only.
    fn scene(&self) -> Scene;
}

/// An entry of the env registry.
#[derive(Clone, Copy)]
pub struct EnvEntry {
    pub id: &'static str,
    pub make: fn() -> Box<dyn Env>,
    pub spec: fn() -> EnvSpec,
}

/// The envs built into this crate (see [`entries`] for every env this process knows).
pub const REGISTRY: &[EnvEntry] = &[
    EnvEntry {
        id: reacher::ID,
        make: || Box::new(reacher::Reacher::new()),
        spec: reacher::spec,
    },
    EnvEntry {
        id: "pointmaze-umaze",
        make: || Box::new(maze::PointMaze::new(&maze::UMAZE, false)),
        spec: || maze::UMAZE.spec(false),
    },
    EnvEntry {
        id: "pointmaze-umaze-dense",
        make: || Box::new(maze::PointMaze::new(&maze::UMAZE, true)),
        spec: || maze::UMAZE.spec(true),
    },
    EnvEntry {
        id: "pointmaze-medium",
        make: || Box::new(maze::PointMaze::new(&maze::MEDIUM, false)),
        spec: || maze::MEDIUM.spec(false),
    },
    EnvEntry {
        id: "pointmaze-medium-dense",
        make: || Box::new(maze::PointMaze::new(&maze::MEDIUM, true)),
        spec: || maze::MEDIUM.spec(true),
    },
    EnvEntry {
        id: "pointmaze-fork",
        make: || Box::new(maze::PointMaze::new(&maze::FORK, false)),
        spec: || maze::FORK.spec(false),
    },
    EnvEntry {
        id: "pointmaze-fork-dense",
        make: || Box::new(maze::PointMaze::new(&maze::FORK, true)),
        spec: || maze::FORK.spec(true),
    },
    EnvEntry {
        id: pusher::ID,
        make: || Box::new(pusher::Pusher::new()),
        spec: pusher::spec,
    },
    EnvEntry {
        id: hopper::ID,
        make: || Box::new(locomotion::Legged::new(&hopper::TASK)),
        spec: hopper::spec,
    },
    EnvEntry {
        id: walker::ID,
        make: || Box::new(locomotion::Legged::new(&walker::TASK)),
        spec: walker::spec,
    },
    EnvEntry {
        id: cheetah::ID,
        make: || Box::new(locomotion::Legged::new(&cheetah::TASK)),
        spec: cheetah::spec,
    },
];

/// The maze layout of a `pointmaze-*` id (for planners and analysis).
pub fn maze_layout(id: &str) -> Option<&'static maze::Layout> {
    [&maze::UMAZE, &maze::MEDIUM, &maze::FORK]
        .into_iter()
        .find(|l| id == l.name || id.strip_suffix("-dense") == Some(l.name))
}

/// The envs registered by [`register`], after the built-in ones.
static REGISTERED: std::sync::RwLock<Vec<EnvEntry>> = std::sync::RwLock::new(Vec::new());

/// Adds an env of another crate to this process's registry, so [`make`] and [`spec`]
/// (and with them every role, `imitate envs` and `imitate eval`) know it. The entry's
/// spec must be the env's own (`spec().id == id`, dimensions matching its bounds); an id
/// already known is refused.
///
/// A crate with its own envs ships a binary that registers them first and then runs
/// the command line (`imitate_cli::cli`); the roles a run starts are that binary too.
pub fn register(entry: EnvEntry) -> Result<(), EnvError> {
    let spec = (entry.spec)();
    if spec.id != entry.id {
        return Err(EnvError::BadEntry {
            id: entry.id.to_owned(),
            why: format!("its spec says id `{}`", spec.id),
        });
    }
    check_spec(&spec)?;
    let mut registered = REGISTERED.write().unwrap_or_else(|p| p.into_inner());
    if REGISTRY
        .iter()
        .chain(registered.iter())
        .any(|e| e.id == entry.id)
    {
        return Err(EnvError::DuplicateEnv(entry.id.to_owned()));
    }
    registered.push(entry);
    Ok(())
}

/// What every env added at run time must be: a one-word id, at least one observation and
/// action component, one finite `low < high` pair per action component, a step limit.
fn check_spec(spec: &EnvSpec) -> Result<(), EnvError> {
    let bad = |why: String| {
        Err(EnvError::BadEntry {
            id: spec.id.to_owned(),
            why,
        })
    };
    if spec.id.is_empty() || spec.id.chars().any(|c| c.is_whitespace()) {
        return bad("an id is one word, e.g. `double-integrator`".into());
    }
    if spec.obs_dim == 0 || spec.act_dim == 0 {
        return bad("observations and actions need at least one component".into());
    }
    if spec.action_low.len() != spec.act_dim || spec.action_high.len() != spec.act_dim {
        return bad(format!(
            "{} lower and {} upper action bounds for {} action components",
            spec.action_low.len(),
            spec.action_high.len(),
            spec.act_dim
        ));
    }
    let ordered = |(l, h): (&f32, &f32)| l.is_finite() && h.is_finite() && l < h;
    if !spec.action_low.iter().zip(&spec.action_high).all(ordered) {
        return bad("every action bound needs finite low < high".into());
    }
    if spec.max_episode_steps == 0 {
        return bad("max_episode_steps must be at least 1".into());
    }
    Ok(())
}

/// Every env this process knows: the built-in ones, then the registered ones.
pub fn entries() -> Vec<EnvEntry> {
    let registered = REGISTERED.read().unwrap_or_else(|p| p.into_inner());
    REGISTRY.iter().chain(registered.iter()).copied().collect()
}

fn entry(id: &str) -> Result<EnvEntry, EnvError> {
    let registered = REGISTERED.read().unwrap_or_else(|p| p.into_inner());
    REGISTRY
        .iter()
        .chain(registered.iter())
        .find(|e| e.id == id)
        .copied()
        .ok_or_else(|| EnvError::UnknownEnv(id.to_owned()))
}

fn known_ids() -> String {
    entries()
        .iter()
        .map(|e| e.id)
        .chain(foreign::loaded_ids())
        .chain(urdf::loaded_ids())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Builds an env by id (a foreign env's making can fail: its Python raised).
pub fn make(id: &str) -> Result<Box<dyn Env>, EnvError> {
    if let Some(arm) = urdf::arm(id)? {
        return Ok(Box::new(urdf::Reach::new(arm)));
    }
    match foreign_env(id)? {
        Some(f) => (f.make)(),
        None => entry(id).map(|e| (e.make)()),
    }
}

/// The spec of an env by id, without building it.
pub fn spec(id: &str) -> Result<EnvSpec, EnvError> {
    if let Some(arm) = urdf::arm(id)? {
        return Ok(arm.spec.clone());
    }
    match foreign_env(id)? {
        Some(f) => Ok(f.spec.clone()),
        None => entry(id).map(|e| (e.spec)()),
    }
}

/// The foreign env of `id`: one loaded already, or (for `gymnasium:ID`, e.g. the env of a
/// checkpoint being evaluated) the Gymnasium env of that id made with no keyword
/// arguments.
fn foreign_env(id: &str) -> Result<Option<std::sync::Arc<ForeignEnv>>, EnvError> {
    if let Some(f) = foreign::loaded(id) {
        return Ok(Some(f));
    }
    let Some(gym) = id.strip_prefix("gymnasium:") else {
        return Ok(None);
    };
    load_foreign(&gymnasium_source(gym))?;
    Ok(foreign::loaded(id))
}

impl EnvError {
    /// An error of a Python env's own code (it raised): it would recur, so a rollout
    /// stops on it instead of going on with the next episode.
    pub fn is_foreign(&self) -> bool {
        matches!(self, EnvError::Foreign { .. })
    }
}

/// A non-finite observation after a step is a physics blow-up: an error, never data.
pub fn ensure_finite(obs: &[f32], env: &'static str, step: u32) -> Result<(), EnvError> {
    if obs.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(EnvError::NonFiniteState { env, step })
    }
}

/// Checks an action, clips it into the bounds and returns the clipped copy's count.
/// NaN or infinite components are an error, never data.
pub fn clip_action(spec: &EnvSpec, action: &[f32], out: &mut [f32]) -> Result<u32, EnvError> {
    if action.len() != spec.act_dim {
        return Err(EnvError::ActionDim {
            env: spec.id,
            got: action.len(),
            expected: spec.act_dim,
        });
    }
    let mut clipped = 0;
    for (i, (&a, o)) in action.iter().zip(out.iter_mut()).enumerate() {
        if !a.is_finite() {
            return Err(EnvError::NonFiniteAction {
                env: spec.id,
                index: i,
                value: a,
            });
        }
        let c = a.clamp(spec.action_low[i], spec.action_high[i]);
        if c != a {
            clipped += 1;
        }
        *o = c;
    }
    Ok(clipped)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reacher under another id: what another crate's env looks like to the registry.
    fn reacher_as(id: &'static str) -> EnvSpec {
        EnvSpec {
            id,
            ..reacher::spec()
        }
    }

    #[test]
    fn a_registered_env_is_made_listed_and_named_like_a_built_in_one() {
        // Each test registers ids of its own: the registry is the process's.
        let entry = EnvEntry {
            id: "test-registered",
            make: || Box::new(reacher::Reacher::new()),
            spec: || reacher_as("test-registered"),
        };
        register(entry).unwrap();
        assert_eq!(spec("test-registered").unwrap().id, "test-registered");
        assert_eq!(
            make("test-registered").unwrap().spec().obs_dim,
            reacher::OBS_DIM
        );
        let ids: Vec<_> = entries().iter().map(|e| e.id).collect();
        assert_eq!(
            ids[..REGISTRY.len()],
            REGISTRY.iter().map(|e| e.id).collect::<Vec<_>>()[..]
        );
        assert!(ids.contains(&"test-registered"));
        let unknown = make("test-nothing").err().unwrap().to_string();
        assert!(
            unknown.contains("test-registered") && unknown.contains("reacher"),
            "{unknown}"
        );
        // An id taken, by a built-in env or a registered one, is refused.
        assert_eq!(
            register(entry).unwrap_err(),
            EnvError::DuplicateEnv("test-registered".into())
        );
        let reacher = EnvEntry {
            id: reacher::ID,
            make: entry.make,
            spec: reacher::spec,
        };
        assert_eq!(
            register(reacher).unwrap_err(),
            EnvError::DuplicateEnv("reacher".into())
        );
    }

    #[test]
    fn an_entry_whose_spec_does_not_fit_is_refused_naming_why() {
        let why = |entry: EnvEntry| match register(entry) {
            Err(EnvError::BadEntry { why, .. }) => why,
            other => panic!("{other:?}"),
        };
        let make = || -> Box<dyn Env> { Box::new(reacher::Reacher::new()) };
        let other_id = EnvEntry {
            id: "test-a",
            make,
            spec: || reacher_as("test-b"),
        };
        assert!(why(other_id).contains("`test-b`"));
        let bounds = EnvEntry {
            id: "test-c",
            make,
            spec: || EnvSpec {
                action_low: vec![-1.0],
                ..reacher_as("test-c")
            },
        };
        assert!(why(bounds).contains("1 lower and 2 upper"));
        let inverted = EnvEntry {
            id: "test-d",
            make,
            spec: || EnvSpec {
                action_low: vec![1.0, 1.0],
                ..reacher_as("test-d")
            },
        };
        assert!(why(inverted).contains("low < high"));
        let spaced = EnvEntry {
            id: "test e",
            make,
            spec: || reacher_as("test e"),
        };
        assert!(why(spaced).contains("one word"));
        assert!(
            spec("test-a").is_err() && spec("test-c").is_err(),
            "nothing refused is kept"
        );
    }

    #[test]
    fn unknown_env_names_the_known_ones() {
        let err = make("cartpole").err().unwrap().to_string();
        assert!(err.contains("cartpole") && err.contains("reacher"), "{err}");
    }

    #[test]
    fn clip_counts_and_refuses_nan() {
        let spec = reacher::spec();
        let mut out = [0.0; 2];
        assert_eq!(clip_action(&spec, &[2.0, -0.5], &mut out), Ok(1));
        assert_eq!(out, [1.0, -0.5]);
        assert!(matches!(
            clip_action(&spec, &[f32::NAN, 0.0], &mut out),
            Err(EnvError::NonFiniteAction { index: 0, .. })
        ));
        assert!(matches!(
            clip_action(&spec, &[0.0], &mut out),
            Err(EnvError::ActionDim { got: 1, .. })
        ));
    }
}

/// What evaluation reports over a set of episodes, in the terms the env's users read.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EvalSummary {
    pub episodes: usize,
    /// Fraction that succeeded by the env's [`SuccessRule`]: final distance within the
    /// success radius, the goal reached, or (legged robots) no fall.
    pub success_rate: f64,
    /// Fraction whose final distance is within the looser radius (the success rate for
    /// an env without a goal).
    pub loose_success_rate: f64,
    pub return_mean: f64,
    pub return_std: f64,
    /// Mean return over successful episodes (NaN when none succeeded).
    pub success_return_mean: f64,
    pub final_distance_mean: f64,
    pub final_distance_std: f64,
    /// Episodes that ended in an error (non-finite action or state).
    pub failed: usize,
    /// Fraction that failed and ended blocked against an obstacle (`info.blocked`; for
    /// pointmaze-fork: above the block between the routes, on neither).
    pub blocked_rate: f64,
}

/// How one evaluation episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EpisodeResult {
    pub episode_return: f32,
    pub final_distance: f32,
    /// The env's `info.success` at the last step (its [`SuccessRule`]).
    pub success: bool,
    /// `info.blocked` at the last step.
    pub blocked: bool,
}

impl EvalSummary {
    /// One result per finished episode; `failed` counts the others.
    pub fn new(spec: &EnvSpec, episodes: &[EpisodeResult], failed: usize) -> Self {
        let n = episodes.len();
        let mean_std = |xs: &mut dyn Iterator<Item = f64>| {
            let v: Vec<f64> = xs.collect();
            if v.is_empty() {
                return (f64::NAN, f64::NAN);
            }
            let m = v.iter().sum::<f64>() / v.len() as f64;
            let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64;
            (m, var.sqrt())
        };
        let total = (n + failed).max(1) as f64;
        let (return_mean, return_std) =
            mean_std(&mut episodes.iter().map(|e| e.episode_return as f64));
        let (final_distance_mean, final_distance_std) =
            mean_std(&mut episodes.iter().map(|e| e.final_distance as f64));
        let (success_return_mean, _) = mean_std(
            &mut episodes
                .iter()
                .filter(|e| e.success)
                .map(|e| e.episode_return as f64),
        );
        let rate = |f: &dyn Fn(&EpisodeResult) -> bool| {
            episodes.iter().filter(|e| f(e)).count() as f64 / total
        };
        let loose = spec.loose_success_radius;
        let success_rate = if spec.success.has_success() {
            rate(&|e| e.success)
        } else {
            f64::NAN
        };
        Self {
            episodes: n + failed,
            success_rate,
            loose_success_rate: if spec.success.uses_distance() {
                rate(&|e| within(e.final_distance, loose))
            } else {
                success_rate
            },
            return_mean,
            return_std,
            success_return_mean,
            final_distance_mean,
            final_distance_std,
            failed,
            blocked_rate: rate(&|e| e.blocked && !e.success),
        }
    }
}
