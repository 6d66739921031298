//! The experiment configuration: one TOML file per run.
//!
//! Every field is documented here, where it is defined; the files in `configs/` are the
//! worked examples and a test loads each one. Unknown fields are an error that names the
//! field and the file. Defaults are chosen so that a file only states what it changes.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

mod plan;
mod set;
pub use plan::{Learning, RowsTo, RunPlan};
pub use set::{parse_assignment, parse_value};

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("invalid config {path}:\n{message}")]
    Parse { path: PathBuf, message: String },
    #[error("invalid config {path}: {field}: {message}")]
    Invalid {
        path: PathBuf,
        field: &'static str,
        message: String,
    },
}

/// A whole experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default)]
    pub run: RunSection,
    #[serde(default)]
    pub env: EnvSection,
    #[serde(default)]
    pub policy: PolicySection,
    #[serde(default)]
    pub algorithm: AlgorithmSection,
    #[serde(default)]
    pub train: TrainSection,
    #[serde(default)]
    pub eval: EvalSection,
    #[serde(default)]
    pub actor: ActorSection,
    /// Only read when `algorithm.kind = "ppo"`.
    #[serde(default)]
    pub ppo: PpoSection,
    #[serde(default)]
    pub expert: ExpertSection,
}

/// Which expert labels states (BC, DAgger) and acts where beta says so.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExpertKind {
    /// The env's analytic oracle (`imitate eval --expert ENV`).
    #[default]
    Oracle,
    /// A trained policy (`expert.checkpoint`), acting deterministically: the Gaussian's
    /// mean, each dimension's most likely bin.
    Policy,
    /// A Python function (`expert.callable`), called with a float32 array `[n, obs_dim]`
    /// and returning `[n, act_dim]`; runs where every role is a Python process (the
    /// Python package's `imitate` command and `imitate.run`).
    Python,
    /// A Stable-Baselines3 model (`expert.checkpoint = "model.zip"` of PPO, SAC, TD3, A2C
    /// or DDPG; `expert.vecnormalize` its VecNormalize statistics), its deterministic
    /// `predict` batched in the labeller; Python roles with `stable-baselines3`
    /// installed, as for `python`.
    Sb3,
}

/// `[expert]`: the expert of BC and DAgger runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertSection {
    /// `oracle` (default), `policy`, `python` or `sb3`.
    pub kind: ExpertKind,
    /// `kind = "python"`: the function, `package.module:function` (the function may be an
    /// attribute path, `module:object.method`). Its module is imported from
    /// `expert.python_path`, then `PYTHONPATH` and the interpreter's own paths.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub callable: Option<String>,
    /// `kind = "python"`: the folder searched first for the callable's module; the
    /// launcher sets it to the config file's folder (absolute) when it is not given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub python_path: Option<std::path::PathBuf>,
    /// `kind = "policy"`: the checkpoint (a `policy.safetensors` of this env, e.g. a PPO
    /// run's). A relative path is taken from the current directory; the run's config.toml
    /// stores it absolute. `imitate run --expert CKPT` sets both fields.
    /// `kind = "sb3"`: the model's `.zip` (what `model.save` wrote), taken the same way.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<std::path::PathBuf>,
    /// `kind = "sb3"`: the VecNormalize statistics the model was trained with (what
    /// `VecNormalize.save` wrote): observations are normalised with them before
    /// `predict`. Taken as `checkpoint` is.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vecnormalize: Option<std::path::PathBuf>,
    /// Labeller processes (1 to 8): labeller `m` labels the blocks `b` with
    /// `b % processes == m`, so rows are labelled exactly as by one. More than one helps
    /// when the expert is a network and labelling is the bottleneck.
    pub processes: usize,
    /// Label with what the env executes: the expert's action clipped to the env's action
    /// bounds (the default). `false` keeps a network expert's unclipped mean as the label,
    /// which the clone then learns past the bound: measured on the legged robots (same
    /// seeds, AVX2 machine), a clone of clipped labels reaches the bound at only half the
    /// components where the expert saturates, and ends 9-22 % lower in return (README,
    /// "Legged robots"). The oracles' actions are within the bounds either way.
    pub clip_labels: bool,
}

impl Default for ExpertSection {
    fn default() -> Self {
        Self {
            kind: ExpertKind::Oracle,
            callable: None,
            python_path: None,
            checkpoint: None,
            vecnormalize: None,
            processes: 1,
            clip_labels: true,
        }
    }
}

/// `[run]`: naming, seeding and process counts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Name of the run directory under the output folder (`--name` overrides it).
    pub name: String,
    /// Master seed: episode seeds, beta mixing, weight init and minibatch order derive from it.
    /// With the same seed a run collects the same data whatever the number of actors.
    pub seed: u64,
    /// Number of actor processes (`--actors` overrides it; `imitate scale DIR --actors N`
    /// changes it while the run goes on).
    pub actors: usize,
    /// Restarts the launcher may make of each role when its process dies (actor `i`,
    /// labeller `m` and the learner each have this budget), after a back-off of 0.5 s that
    /// doubles with each restart of that role (at most 8 s). A dead actor or labeller is
    /// replaced and the round goes on (its blocks are done again); a dead learner is
    /// restarted by resuming the run. Once a role's budget is spent, its next death stops
    /// the run. 0: any death stops the run.
    pub restarts: u32,
    /// Also write TensorBoard event files under `<run>/tensorboard/` (every `log.csv`
    /// column each round, the config as text): `tensorboard --logdir runs` shows the runs,
    /// live. `false`: none.
    pub tensorboard: bool,
}

impl Default for RunSection {
    fn default() -> Self {
        Self {
            name: "run".into(),
            seed: 0,
            actors: 2,
            restarts: 3,
            tensorboard: true,
        }
    }
}

/// `[env]`: which environment: one of ours (`id`), a robot read from a URDF file (`urdf`),
/// a Gymnasium env (`gymnasium`) or a factory's (`factory`), the last two hosted in
/// Python.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSection {
    /// Registry id (`imitate envs` lists them), e.g. `reacher`. For a Python env, parsing
    /// sets it to `gymnasium:ID` or `factory:MODULE:FUNCTION`, the id every role and
    /// checkpoint knows it by.
    #[serde(default)]
    pub id: String,
    /// A Gymnasium id (`gymnasium.make(ID, **kwargs)`), e.g. `HalfCheetah-v5`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gymnasium: Option<String>,
    /// `gymnasium.make`'s keyword arguments (with `gymnasium` only).
    #[serde(default, skip_serializing_if = "toml::Table::is_empty")]
    pub kwargs: toml::Table,
    /// `package.module:function`, called with no arguments, returning a Gymnasium env;
    /// its module is imported from `python_path` first, then `PYTHONPATH`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub factory: Option<String>,
    /// The `info` key that says an episode succeeded (default `is_success`; an env
    /// without it reports returns only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub success_key: Option<String>,
    /// The `info` key holding the distance to the goal (a number, every step): success is
    /// then that distance at the episode's last step within `success_radius` (also
    /// reported: within `loose_success_radius`), as our goal envs judge it, and
    /// evaluation reports final distances.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distance_key: Option<String>,
    /// With `distance_key`: the success radius (e.g. 0.02 for Reacher-v5, as 579 grades).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub success_radius: Option<f32>,
    /// With `distance_key`: a looser radius also reported (default `success_radius`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loose_success_radius: Option<f32>,
    /// The folder searched first for a factory's module; the launcher sets it to the
    /// config file's folder (absolute) when it is not given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub python_path: Option<std::path::PathBuf>,
    /// A robot's URDF file (relative to the config file's folder; parsing makes it
    /// absolute), on rapier3d: its arm reaches targets (`task`). Parsing sets `id` to
    /// `urdf:PATH` (`urdf:PATH#END_EFFECTOR` with `end_effector`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub urdf: Option<std::path::PathBuf>,
    /// With `urdf`: the task, `reach` (the default and, for now, the only one).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    /// With `urdf`: the link whose origin reaches the target (default: the file's last
    /// link).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub end_effector: Option<String>,
}

impl EnvSection {
    /// Whether this env is hosted in Python (a Gymnasium env or a factory's).
    pub fn is_python(&self) -> bool {
        self.gymnasium.is_some() || self.factory.is_some()
    }

    /// Sets `id` for a Python env; refuses anything but exactly one of `id`,
    /// `gymnasium` and `factory` (a resolved config's `id` is its Python env's own).
    fn resolve(&mut self, path: &Path) -> Result<(), ConfigError> {
        if self.urdf.is_some() {
            return self.resolve_urdf(path);
        }
        for (field, given) in [
            ("env.task", self.task.is_some()),
            ("env.end_effector", self.end_effector.is_some()),
        ] {
            if given {
                return invalid(path, field, "is for a URDF robot (env.urdf)");
            }
        }
        let derived = match (&self.gymnasium, &self.factory) {
            (Some(_), Some(_)) => {
                return invalid(
                    path,
                    "env.factory",
                    "give one of env.gymnasium and env.factory",
                );
            }
            (Some(g), None) => format!("gymnasium:{g}"),
            (None, Some(f)) if !is_callable_path(f) => {
                return invalid(
                    path,
                    "env.factory",
                    "must be `package.module:function` (dotted Python names)",
                );
            }
            (None, Some(f)) => format!("factory:{f}"),
            (None, None) => {
                if self.id.is_empty() {
                    return invalid(
                        path,
                        "env.id",
                        "say which env: id = \"reacher\" (`imitate envs` lists them), \
                         gymnasium = \"HalfCheetah-v5\", or factory = \"package.module:function\"",
                    );
                }
                if let Some(field) = self.python_field() {
                    return invalid(
                        path,
                        field,
                        "is for a Python env (env.gymnasium or env.factory)",
                    );
                }
                return Ok(());
            }
        };
        if self
            .gymnasium
            .as_deref()
            .is_some_and(|g| g.trim().is_empty() || g.contains(char::is_whitespace))
        {
            return invalid(
                path,
                "env.gymnasium",
                "must be a registered id, e.g. \"HalfCheetah-v5\"",
            );
        }
        if self.factory.is_some() && !self.kwargs.is_empty() {
            return invalid(
                path,
                "env.kwargs",
                "is for env.gymnasium (a factory takes no arguments)",
            );
        }
        if !self.id.is_empty() && self.id != derived {
            return invalid(
                path,
                "env.id",
                "give one of env.id, env.gymnasium and env.factory",
            );
        }
        self.check_distance(path)?;
        self.id = derived;
        Ok(())
    }

    /// The first field given that only a Python env takes (beside `gymnasium` and
    /// `factory` themselves).
    fn python_field(&self) -> Option<&'static str> {
        [
            ("env.kwargs", !self.kwargs.is_empty()),
            ("env.success_key", self.success_key.is_some()),
            ("env.distance_key", self.distance_key.is_some()),
            ("env.success_radius", self.success_radius.is_some()),
            (
                "env.loose_success_radius",
                self.loose_success_radius.is_some(),
            ),
            ("env.python_path", self.python_path.is_some()),
        ]
        .into_iter()
        .find_map(|(field, given)| given.then_some(field))
    }

    /// `urdf`: no Python env's fields beside it, the task `reach`, a plain end effector
    /// name; the path made absolute (against the config file's folder) and the id set.
    fn resolve_urdf(&mut self, path: &Path) -> Result<(), ConfigError> {
        let python = match (&self.gymnasium, &self.factory) {
            (Some(_), _) => Some("env.gymnasium"),
            (_, Some(_)) => Some("env.factory"),
            _ => self.python_field(),
        };
        if let Some(field) = python {
            return invalid(
                path,
                field,
                "is for a Python env, not a URDF robot (env.urdf)",
            );
        }
        match self.task.as_deref() {
            None | Some("reach") => {}
            Some(_) => {
                return invalid(path, "env.task", "the URDF robots' task is \"reach\"");
            }
        }
        if let Some(e) = &self.end_effector
            && (e.is_empty() || e.contains(['#', '\n']))
        {
            return invalid(
                path,
                "env.end_effector",
                "must be a link name of the URDF file",
            );
        }
        let file = self.urdf.clone().unwrap_or_default();
        let text = file.to_string_lossy();
        if text.is_empty() || text.contains('#') {
            return invalid(path, "env.urdf", "must be a file path without `#`");
        }
        let file = if file.is_absolute() {
            file
        } else {
            let folder = path.parent().unwrap_or(Path::new(""));
            std::path::absolute(folder.join(&file)).unwrap_or_else(|_| folder.join(&file))
        };
        // One file, one id, however a config spells its path (`..`, links); a file not
        // there (yet) keeps its absolute spelling, and loading it names it.
        let file = std::fs::canonicalize(&file).unwrap_or(file);
        let derived = match &self.end_effector {
            Some(e) => format!("urdf:{}#{e}", file.display()),
            None => format!("urdf:{}", file.display()),
        };
        if !self.id.is_empty() && self.id != derived {
            return invalid(path, "env.id", "give one of env.id and env.urdf");
        }
        self.urdf = Some(file);
        self.id = derived;
        Ok(())
    }

    /// `distance_key` comes with a positive `success_radius` (and an optional looser one),
    /// instead of `success_key`; the radii come only with it.
    fn check_distance(&self, path: &Path) -> Result<(), ConfigError> {
        let positive = |r: Option<f32>| r.is_none_or(|r| r.is_finite() && r > 0.0);
        match (&self.distance_key, self.success_radius) {
            (Some(_), None) => invalid(
                path,
                "env.success_radius",
                "env.distance_key needs the radius success is judged by (e.g. 0.02)",
            ),
            (Some(_), Some(_)) if self.success_key.is_some() => invalid(
                path,
                "env.success_key",
                "give one of env.success_key and env.distance_key (the distance judges success)",
            ),
            (None, _) if self.success_radius.is_some() || self.loose_success_radius.is_some() => {
                invalid(
                    path,
                    "env.distance_key",
                    "the radii judge the distance in info[env.distance_key]: name that key",
                )
            }
            _ if !positive(self.success_radius) || !positive(self.loose_success_radius) => {
                invalid(path, "env.success_radius", "radii must be positive numbers")
            }
            _ => Ok(()),
        }
    }
}

/// Which policy family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyKind {
    /// Diagonal Gaussian with a state-dependent mean and a learned, state-independent
    /// log-std; trained by negative log-likelihood, evaluated with the mean.
    Gaussian,
    /// A plain MLP trained with mean squared error; acts with its output.
    Deterministic,
    /// Each action dimension split into `bins` bins; p(a|s) = prod_i p(a_i | a_<i, s), one
    /// categorical MLP head per dimension that sees the state and the earlier dimensions.
    /// Trained by cross-entropy with the true earlier bins as inputs; acts by sampling one
    /// dimension after another (evaluation: the most likely bin of each dimension in
    /// turn); a bin maps to its centre.
    Autoregressive,
    /// A noise-prediction network eps(x_k, k, observation stack) trained with MSE on a
    /// cosine DDPM schedule; acts by denoising an action chunk (DDPM or DDIM), executing
    /// `action_horizon` of its `pred_horizon` actions, then re-planning. Acts with EMA weights.
    Diffusion,
}

/// How a diffusion policy samples an action chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sampler {
    /// Ancestral sampling through every training step.
    Ddpm,
    /// Deterministic DDIM (eta = 0) through `sampler_steps` evenly spaced steps.
    Ddim,
}

impl PolicyKind {
    pub fn as_str(self) -> &'static str {
        match self {
            PolicyKind::Gaussian => "gaussian",
            PolicyKind::Deterministic => "deterministic",
            PolicyKind::Autoregressive => "autoregressive",
            PolicyKind::Diffusion => "diffusion",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Tanh,
    Relu,
}

impl Activation {
    pub fn as_str(self) -> &'static str {
        match self {
            Activation::Tanh => "tanh",
            Activation::Relu => "relu",
        }
    }
}

/// `[policy]`: the network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicySection {
    /// `gaussian`, `deterministic`, `autoregressive` or `diffusion`.
    pub kind: PolicyKind,
    /// Hidden layer widths, e.g. `[64, 64]`.
    pub hidden: Vec<usize>,
    /// Hidden activation: `tanh` or `relu`.
    pub activation: Activation,
    /// Initial log standard deviation of the Gaussian (ignored by `deterministic`, and
    /// with `train.init_from`, whose checkpoint brings its own).
    pub init_log_std: f32,
    /// Lower clamp of the learned log-std, so the likelihood cannot collapse to a spike.
    pub min_log_std: f32,
    /// Bins per action dimension (`autoregressive`), spanning the env's action bounds.
    pub bins: usize,
    /// Observations stacked as the diffusion policy's condition (`diffusion`).
    pub obs_horizon: usize,
    /// Actions predicted per plan (`diffusion`).
    pub pred_horizon: usize,
    /// Actions executed from each plan before re-planning (`diffusion`).
    pub action_horizon: usize,
    /// Training noise steps of the cosine DDPM schedule (`diffusion`).
    pub diffusion_steps: usize,
    /// `ddim` (few steps, deterministic given the initial noise) or `ddpm` (all steps).
    pub sampler: Sampler,
    /// Denoising steps of the DDIM sampler.
    pub sampler_steps: usize,
    /// Decay of the exponential moving average of the weights used for acting.
    pub ema_decay: f32,
}

impl Default for PolicySection {
    fn default() -> Self {
        Self {
            kind: PolicyKind::Gaussian,
            hidden: vec![64, 64],
            activation: Activation::Tanh,
            init_log_std: -0.5,
            min_log_std: -5.0,
            bins: 10,
            obs_horizon: 2,
            pred_horizon: 16,
            action_horizon: 8,
            diffusion_steps: 100,
            sampler: Sampler::Ddim,
            sampler_steps: 10,
            ema_decay: 0.995,
        }
    }
}

/// Which imitation algorithm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlgorithmKind {
    /// Behaviour cloning: round 0 only (expert demonstrations), then train.
    Bc,
    /// DAgger: round 0 as BC, then `rounds` rounds of rolling out the current policy,
    /// labelling every visited state with the expert, aggregating and retraining.
    Dagger,
    /// PPO: `rounds` updates, each on `episodes_per_round` on-policy episodes the actors
    /// roll out with the newest weights (no expert; settings in `[ppo]`). From a BC
    /// checkpoint with `train.init_from`, optionally with `bc_weight` x the BC loss on
    /// `bc_dataset`'s demonstrations added to the PPO loss.
    Ppo,
}

/// How much of the expert is executed in DAgger round `i >= 1` (round 0 is always beta = 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// beta = 0: always execute the policy (the common practical choice).
    Zero,
    /// beta = max(0, 1 - i / rounds).
    Linear,
    /// beta = beta_decay ^ i.
    Exponential,
}

/// `[algorithm]`: BC or DAgger and its round structure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlgorithmSection {
    /// `bc` or `dagger`.
    pub kind: AlgorithmKind,
    /// DAgger rounds after round 0 (ignored by `bc`, which has none).
    pub rounds: u32,
    /// Expert demonstration episodes collected in round 0.
    pub expert_episodes: u32,
    /// Policy rollout episodes per DAgger round (all of them labelled).
    pub episodes_per_round: u32,
    /// Mixing schedule for rounds >= 1.
    pub beta: BetaSchedule,
    /// Base of the `exponential` schedule.
    pub beta_decay: f32,
    /// Keep training the previous round's network (true) or start each round from fresh
    /// weights (false; with `train.init_from`, from that checkpoint's weights again).
    pub warm_start: bool,
    /// How the policy acts in DAgger rollouts: `sample` from its distribution (explores
    /// around its own path) or take the `mean` (the states evaluation will see). A
    /// diffusion policy samples either way (its noise from each episode's seeded RNG).
    pub rollout_actions: RolloutActions,
    /// Round 0 trains on the rows of a saved dataset (a run directory or its `dataset/`
    /// folder, recorded on the same env) instead of collecting `expert_episodes`
    /// demonstrations. A relative path is taken from the current directory; the run's
    /// config.toml stores it absolute. `imitate run --dataset DIR` sets it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dataset: Option<std::path::PathBuf>,
    /// PPO: weight of the joint behaviour-cloning loss (the demonstrations' negative
    /// log-likelihood, averaged over a minibatch of them) added to every PPO minibatch's
    /// loss; 0 turns it off. Needs `bc_dataset`.
    pub bc_weight: f32,
    /// PPO with `bc_weight > 0`: the demonstrations (a run directory or its `dataset/`
    /// folder, e.g. the BC run the policy was initialised from). A relative path is taken
    /// from the current directory; the run's config.toml stores it absolute.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bc_dataset: Option<std::path::PathBuf>,
}

/// How the policy picks actions while collecting data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutActions {
    Sample,
    Mean,
}

impl Default for AlgorithmSection {
    fn default() -> Self {
        Self {
            kind: AlgorithmKind::Dagger,
            rounds: 5,
            expert_episodes: 20,
            episodes_per_round: 20,
            beta: BetaSchedule::Zero,
            beta_decay: 0.5,
            warm_start: true,
            rollout_actions: RolloutActions::Sample,
            dataset: None,
            bc_weight: 0.0,
            bc_dataset: None,
        }
    }
}

/// `[ppo]`: PPO's settings. The defaults are CleanRL's `ppo_continuous_action.py`
/// (MuJoCo): GAE(0.99, 0.95), 10 epochs of 32 minibatches, clip 0.2 for the surrogate and
/// the value, value coefficient 0.5, no entropy bonus, gradient norm 0.5, Adam epsilon
/// 1e-5, the learning rate (`train.lr`, 3e-4 there) annealed linearly to 0, running
/// observation normalisation and reward scaling. Rollouts are whole episodes
/// (`algorithm.episodes_per_round` of them; CleanRL's 2048 steps are about 41 reacher
/// episodes of 50 steps), so a run's data do not depend on the actor count.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoSection {
    /// Discount.
    pub gamma: f32,
    /// GAE's lambda.
    pub gae_lambda: f32,
    /// Passes over each rollout.
    pub epochs: u32,
    /// Minibatches each pass is split into (a minibatch: the rollout's rows / this).
    pub minibatches: u32,
    /// The surrogate's clip range: ratios outside [1 - clip, 1 + clip] give no gradient.
    pub clip: f32,
    /// The value loss's clip range around the rollout's values (0: unclipped loss).
    pub value_clip: f32,
    /// Weight of the value loss.
    pub vf_coef: f32,
    /// Weight of the entropy bonus.
    pub entropy: f32,
    /// Each network's gradient is rescaled to at most this global L2 norm.
    pub max_grad_norm: f32,
    /// Adam's epsilon.
    pub adam_eps: f32,
    /// Anneal the learning rate linearly from `train.lr` to 0 over the run's updates.
    pub anneal_lr: bool,
    /// Hidden layers of the value network (same activation as the policy). The value
    /// network lives in the learner only: actors never need it.
    pub value_hidden: Vec<usize>,
    /// Normalise observations by running statistics over every rollout so far (frozen
    /// into each checkpoint's normaliser; a run from `train.init_from` keeps the
    /// checkpoint's normaliser fixed, the inputs its weights were trained on).
    pub normalise_observations: bool,
    /// Running normalisation clips each whitened observation to `±` this (CleanRL's
    /// `TransformObservation` clip, 10; 0: no clip). Saved with the checkpoint's
    /// normaliser, so actors and `imitate eval` clip the same way. A fine-tuned run's
    /// fixed normaliser is the checkpoint's, unclipped unless it was.
    pub clip_observations: f32,
    /// Divide rewards by the running standard deviation of the discounted return.
    pub scale_rewards: bool,
    /// Scaled rewards are clipped to `±` this (CleanRL's `TransformReward` clip, 10; 0: no
    /// clip). Only with `scale_rewards`.
    pub clip_rewards: f32,
    /// Updates at the start that train the value network alone, the policy held as it is
    /// (a critic warm-up: fine-tuning a good policy with a fresh value network otherwise
    /// starts from noise advantages). Their rollouts count in the run's env steps.
    pub value_warmup: u32,
    /// Stop an update's epochs early, the policy's and the value network's alike, once the
    /// approximate KL between the updated policy and the rollout's passes this (CleanRL's
    /// `target_kl`, unset by default); checked after every epoch on the whole rollout
    /// (CleanRL checks the last minibatch's estimate).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_kl: Option<f32>,
    /// Fine-tuning (`train.init_from`): start the policy's log-std here instead of at the
    /// checkpoint's (a BC policy's is small, and PPO's steps are then large against it).
    /// Unset: the checkpoint's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_log_std: Option<f32>,
}

impl Default for PpoSection {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            gae_lambda: 0.95,
            epochs: 10,
            minibatches: 32,
            clip: 0.2,
            value_clip: 0.2,
            vf_coef: 0.5,
            entropy: 0.0,
            max_grad_norm: 0.5,
            adam_eps: 1e-5,
            anneal_lr: true,
            value_hidden: vec![64, 64],
            normalise_observations: true,
            clip_observations: 10.0,
            scale_rewards: true,
            clip_rewards: 10.0,
            value_warmup: 0,
            target_kl: None,
            init_log_std: None,
        }
    }
}

impl AlgorithmSection {
    /// Probability of executing the expert's action in round `round`.
    pub fn beta(&self, round: u32) -> f32 {
        if round == 0 {
            return 1.0;
        }
        match self.beta {
            BetaSchedule::Zero => 0.0,
            BetaSchedule::Linear => (1.0 - round as f32 / self.rounds.max(1) as f32).max(0.0),
            BetaSchedule::Exponential => self.beta_decay.powi(round as i32),
        }
    }
}

/// `[train]`: the supervised learning step run after every round.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSection {
    /// Gradient steps after each round.
    pub steps_per_round: u32,
    /// Minibatch size (sampled with replacement from the aggregated dataset).
    pub batch_size: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Fraction of episodes held out to report a validation loss (0 disables it). The loss
    /// is computed on at most 65536 of their rows, an even stride through them, so a
    /// round's cost does not grow with the dataset.
    pub validation_fraction: f32,
    /// `native` (hand-written forward/backward over gemm: fastest for MLPs) or `candle`
    /// (candle autograd; the reference implementation).
    pub backend: TrainBackend,
    /// Threads the learner trains with: the native backend splits each minibatch's
    /// matrix products over them, candle's kernels use them (`RAYON_NUM_THREADS`). Actors
    /// sit idle while the learner trains, so on a workstation the cores are free then; 1
    /// keeps the learner to one core.
    pub threads: usize,
    /// The most memory, in MiB, the learner's dataset may take (its prepared rows). A run
    /// whose rows could exceed it is refused before it starts, naming the sizes; unset,
    /// half of this machine's memory.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub memory_budget_mb: Option<u64>,
    /// Round checkpoints kept in `checkpoints/`: the last `keep_checkpoints` and the best
    /// by evaluation (the final `policy.safetensors` is always kept). 0 keeps every one.
    pub keep_checkpoints: u32,
    /// Start from a checkpoint's weights and observation normaliser instead of a random
    /// init (same env and architecture; a fresh optimiser). A relative path is taken from
    /// the current directory; the run's config.toml stores it absolute. `imitate run
    /// --init-from CKPT` sets it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_from: Option<std::path::PathBuf>,
}

impl Default for TrainSection {
    fn default() -> Self {
        Self {
            steps_per_round: 1000,
            batch_size: 256,
            lr: 1e-3,
            validation_fraction: 0.0,
            backend: TrainBackend::Native,
            threads: 1,
            memory_budget_mb: None,
            keep_checkpoints: 3,
            init_from: None,
        }
    }
}

/// Which implementation trains MLP policies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainBackend {
    Native,
    Candle,
}

/// `[eval]`: evaluation episodes, run by the actors with the deterministic policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalSection {
    /// Episodes after every round (the final round's figures are the run's result).
    pub episodes: u32,
}

impl Default for EvalSection {
    fn default() -> Self {
        Self { episodes: 100 }
    }
}

/// `[actor]`: the rollout processes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorSection {
    /// Envs stepped together in one actor process (batched inference).
    pub envs_per_actor: usize,
    /// Rows per published transition batch.
    pub batch_rows: usize,
    /// Episodes per claimed block (0: automatic: `envs_per_actor`, one wave of an
    /// actor's env slots, or fewer when a command has too few episodes for four blocks
    /// per actor). Actors claim blocks from the learner as their env slots free up, so a slow or
    /// lost actor holds up at most the blocks it claimed; smaller blocks balance better,
    /// larger ones cost fewer messages. The data do not depend on it.
    pub block_episodes: usize,
    /// Waves of its env slots an actor keeps claimed ahead of the ones running (1 to 16):
    /// the next blocks are there before the slots free up. A host that joins over the
    /// network takes more (`imitate join --claim-ahead`), so a claim's round trip through
    /// the bridges does not leave its slots idle. The data do not depend on it.
    pub claim_ahead: usize,
}

impl Default for ActorSection {
    fn default() -> Self {
        Self {
            envs_per_actor: 8,
            batch_rows: 256,
            block_episodes: 0,
            claim_ahead: 1,
        }
    }
}

impl ActorSection {
    /// Episodes per claimed block of a command of `episodes` episodes among `actors`
    /// actors: `block_episodes`, or automatically one wave of an actor's slots
    /// (`envs_per_actor`), made smaller when that would leave each actor fewer than four
    /// blocks (a few large blocks split unevenly between actors).
    pub fn block(&self, episodes: u32, actors: usize) -> u32 {
        match self.block_episodes {
            0 => {
                let share = episodes / (4 * actors.max(1) as u32);
                share.clamp(1, self.envs_per_actor.max(1) as u32)
            }
            n => n as u32,
        }
    }
}

/// Largest minibatch (rows per gradient step).
pub const MAX_BATCH: usize = 65_536;
/// Most learner threads.
pub const MAX_THREADS: usize = 256;
/// Most gradient steps after one round.
pub const MAX_STEPS_PER_ROUND: u32 = 10_000_000;
/// Most hidden layers, and units per hidden layer.
pub const MAX_LAYERS: usize = 16;
pub const MAX_WIDTH: usize = 8_192;
/// Most episodes one command may ask for (demonstrations, rollouts or evaluation).
pub const MAX_EPISODES: u32 = 1_000_000;
/// Most DAgger rounds after round 0.
pub const MAX_ROUNDS: u32 = 100_000;

/// The error for `field` of the config file at `path`.
/// `module.path:attr.path`: dotted Python identifiers on both sides of one colon.
fn is_callable_path(text: &str) -> bool {
    let dotted = |part: &str| {
        !part.is_empty()
            && part.split('.').all(|name| {
                let mut chars = name.chars();
                chars.next().is_some_and(|c| c == '_' || c.is_alphabetic())
                    && chars.all(|c| c == '_' || c.is_alphanumeric())
            })
    };
    text.split_once(':')
        .is_some_and(|(module, function)| dotted(module) && dotted(function))
}

fn invalid(path: &Path, field: &'static str, message: &str) -> Result<(), ConfigError> {
    Err(ConfigError::Invalid {
        path: path.to_owned(),
        field,
        message: message.to_owned(),
    })
}

impl Config {
    /// Reads, parses and checks a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and checks config text; `path` is only used in messages.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let mut config: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        config.env.resolve(path)?;
        config.check(path)?;
        Ok(config)
    }

    /// Semantic checks that serde cannot express.
    pub fn check(&self, path: &Path) -> Result<(), ConfigError> {
        if self.run.actors == 0 || self.run.actors > 64 {
            return invalid(path, "run.actors", "must be between 1 and 64");
        }
        if self.run.name.is_empty()
            || !self
                .run
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
        {
            return invalid(
                path,
                "run.name",
                "use letters, digits, '-', '_' and '.' only",
            );
        }
        self.check_policy(path)?;
        self.check_algorithm(path)?;
        self.check_sizes(path)
    }

    /// `[policy]`: widths, the log-std range and each family's settings.
    fn check_policy(&self, path: &Path) -> Result<(), ConfigError> {
        if self.policy.hidden.is_empty() || self.policy.hidden.contains(&0) {
            return invalid(
                path,
                "policy.hidden",
                "needs at least one layer, each wider than 0",
            );
        }
        let (init, min) = (self.policy.init_log_std, self.policy.min_log_std);
        if !(init.is_finite() && min.is_finite()) {
            return invalid(
                path,
                "policy.init_log_std",
                "init_log_std and min_log_std must be numbers",
            );
        }
        if min >= init || init >= 4.0 {
            return invalid(
                path,
                "policy.min_log_std",
                "needs min_log_std < init_log_std < 4 (the log-std is clamped to [min, 4])",
            );
        }
        if !(2..=256).contains(&self.policy.bins) {
            return invalid(path, "policy.bins", "must be between 2 and 256");
        }
        let p = &self.policy;
        if p.obs_horizon == 0 || p.obs_horizon > 16 {
            return invalid(path, "policy.obs_horizon", "must be between 1 and 16");
        }
        if p.pred_horizon == 0 || p.pred_horizon > 64 {
            return invalid(path, "policy.pred_horizon", "must be between 1 and 64");
        }
        if p.action_horizon == 0 || p.action_horizon > p.pred_horizon {
            return invalid(
                path,
                "policy.action_horizon",
                "must be between 1 and policy.pred_horizon",
            );
        }
        if p.diffusion_steps < 2 || p.diffusion_steps > 1000 {
            return invalid(path, "policy.diffusion_steps", "must be between 2 and 1000");
        }
        if p.sampler_steps == 0 || p.sampler_steps > p.diffusion_steps {
            return invalid(
                path,
                "policy.sampler_steps",
                "must be between 1 and policy.diffusion_steps",
            );
        }
        if !(0.0..1.0).contains(&p.ema_decay) {
            return invalid(path, "policy.ema_decay", "must be in [0, 1)");
        }
        if matches!(
            self.policy.kind,
            PolicyKind::Autoregressive | PolicyKind::Diffusion
        ) && self.train.backend == TrainBackend::Candle
        {
            return invalid(
                path,
                "train.backend",
                "the candle backend trains gaussian and deterministic policies; use native",
            );
        }
        Ok(())
    }

    /// `[algorithm]`, `[ppo]` and `[expert]`: rounds, episodes, the expert each kind uses.
    fn check_algorithm(&self, path: &Path) -> Result<(), ConfigError> {
        if self.algorithm.expert_episodes == 0 {
            return invalid(path, "algorithm.expert_episodes", "must be at least 1");
        }
        if self.algorithm.kind != AlgorithmKind::Bc && self.algorithm.episodes_per_round == 0 {
            return invalid(
                path,
                "algorithm.episodes_per_round",
                "must be at least 1 for dagger and ppo",
            );
        }
        self.check_ppo(path)?;
        self.check_python_expert(path)?;
        match (self.expert.kind, &self.expert.checkpoint) {
            (ExpertKind::Policy, None) => {
                return invalid(
                    path,
                    "expert.checkpoint",
                    "expert.kind = \"policy\" needs the checkpoint (a policy.safetensors)",
                );
            }
            (ExpertKind::Sb3, None) => {
                return invalid(
                    path,
                    "expert.checkpoint",
                    "expert.kind = \"sb3\" needs the checkpoint (the model's .zip)",
                );
            }
            (ExpertKind::Oracle | ExpertKind::Python, Some(_)) => {
                return invalid(
                    path,
                    "expert.kind",
                    "expert.checkpoint is set: say kind = \"policy\" (a policy.safetensors) or \
                     \"sb3\" (a Stable-Baselines3 .zip) to label with it",
                );
            }
            (_, _) if self.expert.vecnormalize.is_some() && self.expert.kind != ExpertKind::Sb3 => {
                return invalid(
                    path,
                    "expert.vecnormalize",
                    "is a Stable-Baselines3 model's statistics: only with kind = \"sb3\"",
                );
            }
            (ExpertKind::Policy | ExpertKind::Python | ExpertKind::Sb3, _)
                if self.algorithm.kind == AlgorithmKind::Ppo =>
            {
                return invalid(path, "expert.kind", "PPO runs use no expert");
            }
            _ => {}
        }
        if !(0.0..=1.0).contains(&self.algorithm.beta_decay) {
            return invalid(path, "algorithm.beta_decay", "must be in [0, 1]");
        }
        Ok(())
    }

    /// `expert.callable` is given exactly for `kind = "python"`, as `module:function`.
    fn check_python_expert(&self, path: &Path) -> Result<(), ConfigError> {
        let e = &self.expert;
        match (e.kind, &e.callable) {
            (ExpertKind::Python, None) => invalid(
                path,
                "expert.callable",
                "expert.kind = \"python\" needs callable = \"package.module:function\"",
            ),
            (ExpertKind::Python, Some(c)) if !is_callable_path(c) => invalid(
                path,
                "expert.callable",
                "must be `package.module:function` (Python names, dotted; the function may be \
                 an attribute path)",
            ),
            (ExpertKind::Oracle | ExpertKind::Policy | ExpertKind::Sb3, Some(_)) => invalid(
                path,
                "expert.kind",
                "expert.callable is set: say kind = \"python\" to label with it",
            ),
            _ if e.python_path.is_some() && e.kind != ExpertKind::Python => invalid(
                path,
                "expert.python_path",
                "is where a python expert's module is found: only with kind = \"python\"",
            ),
            _ => Ok(()),
        }
    }

    /// Every size (batch, steps, widths, episodes, rounds, threads, rows) within its bound.
    fn check_sizes(&self, path: &Path) -> Result<(), ConfigError> {
        // Sizes are bounded up front: a size the machine cannot hold must be an error here,
        // not an allocation that grows until the process is killed.
        if self.train.batch_size == 0 || self.train.batch_size > MAX_BATCH {
            return invalid(
                path,
                "train.batch_size",
                &format!("must be between 1 and {MAX_BATCH}"),
            );
        }
        if self.train.steps_per_round > MAX_STEPS_PER_ROUND {
            return invalid(
                path,
                "train.steps_per_round",
                &format!("must be at most {MAX_STEPS_PER_ROUND}"),
            );
        }
        if self.policy.hidden.len() > MAX_LAYERS
            || self.policy.hidden.iter().any(|&w| w > MAX_WIDTH)
        {
            return invalid(
                path,
                "policy.hidden",
                &format!("at most {MAX_LAYERS} layers of at most {MAX_WIDTH} units"),
            );
        }
        let a = &self.algorithm;
        if a.expert_episodes > MAX_EPISODES || a.episodes_per_round > MAX_EPISODES {
            return invalid(
                path,
                "algorithm.expert_episodes",
                &format!("expert_episodes and episodes_per_round must be at most {MAX_EPISODES}"),
            );
        }
        if a.rounds > MAX_ROUNDS {
            return invalid(
                path,
                "algorithm.rounds",
                &format!("must be at most {MAX_ROUNDS}"),
            );
        }
        if self.eval.episodes == 0 || self.eval.episodes > MAX_EPISODES {
            return invalid(
                path,
                "eval.episodes",
                &format!("must be between 1 and {MAX_EPISODES}"),
            );
        }
        if !(self.train.lr > 0.0 && self.train.lr.is_finite()) {
            return invalid(path, "train.lr", "must be a positive number");
        }
        if !(0.0..0.9).contains(&self.train.validation_fraction) {
            return invalid(path, "train.validation_fraction", "must be in [0, 0.9)");
        }
        if self.train.threads == 0 || self.train.threads > MAX_THREADS {
            return invalid(
                path,
                "train.threads",
                &format!("must be between 1 and {MAX_THREADS}"),
            );
        }
        if self.train.memory_budget_mb == Some(0) {
            return invalid(path, "train.memory_budget_mb", "must be at least 1");
        }
        self.check_roles(path)
    }

    /// `[actor]`, `[expert]` and `[run]`: what each role process is given.
    fn check_roles(&self, path: &Path) -> Result<(), ConfigError> {
        if self.actor.envs_per_actor == 0 || self.actor.envs_per_actor > 1024 {
            return invalid(path, "actor.envs_per_actor", "must be between 1 and 1024");
        }
        if self.actor.claim_ahead == 0 || self.actor.claim_ahead > 16 {
            return invalid(path, "actor.claim_ahead", "must be between 1 and 16");
        }
        if self.actor.batch_rows == 0 || self.actor.batch_rows > 65536 {
            return invalid(path, "actor.batch_rows", "must be between 1 and 65536");
        }
        if self.actor.block_episodes > 65536 {
            return invalid(
                path,
                "actor.block_episodes",
                "must be at most 65536 (0: automatic)",
            );
        }
        if self.expert.processes == 0 || self.expert.processes > 8 {
            return invalid(path, "expert.processes", "must be between 1 and 8");
        }
        if self.run.restarts > 1000 {
            return invalid(path, "run.restarts", "must be at most 1000");
        }
        Ok(())
    }

    /// The `[ppo]` section and PPO's fields of `[algorithm]`.
    fn check_ppo(&self, path: &Path) -> Result<(), ConfigError> {
        let (a, p) = (&self.algorithm, &self.ppo);
        let ppo = a.kind == AlgorithmKind::Ppo;
        if !(a.bc_weight.is_finite() && a.bc_weight >= 0.0) {
            return invalid(path, "algorithm.bc_weight", "must be a number >= 0");
        }
        if !ppo && (a.bc_weight > 0.0 || a.bc_dataset.is_some()) {
            return invalid(
                path,
                "algorithm.bc_weight",
                "bc_weight and bc_dataset are PPO's joint loss: set algorithm.kind = \"ppo\"",
            );
        }
        if !ppo {
            return Ok(());
        }
        if a.bc_weight > 0.0 && a.bc_dataset.is_none() {
            return invalid(
                path,
                "algorithm.bc_dataset",
                "bc_weight > 0 needs the demonstrations: bc_dataset = \"runs/<bc run>\"",
            );
        }
        if a.dataset.is_some() {
            return invalid(
                path,
                "algorithm.dataset",
                "PPO collects its own rollouts; for demonstrations use bc_dataset",
            );
        }
        if self.policy.kind != PolicyKind::Gaussian {
            return invalid(
                path,
                "policy.kind",
                "PPO trains a gaussian policy (its log-probabilities are the surrogate's)",
            );
        }
        if self.train.backend != TrainBackend::Native {
            return invalid(path, "train.backend", "PPO trains on the native backend");
        }
        if p.value_hidden.is_empty() || p.value_hidden.contains(&0) {
            return invalid(
                path,
                "ppo.value_hidden",
                "PPO needs a value network: at least one hidden layer, each wider than 0",
            );
        }
        if p.value_hidden.len() > MAX_LAYERS || p.value_hidden.iter().any(|&w| w > MAX_WIDTH) {
            return invalid(
                path,
                "ppo.value_hidden",
                &format!("at most {MAX_LAYERS} layers of at most {MAX_WIDTH} units"),
            );
        }
        self.check_ppo_settings(path)
    }

    /// `[ppo]`'s numbers: discounts, clips, optimiser, epochs and minibatches.
    fn check_ppo_settings(&self, path: &Path) -> Result<(), ConfigError> {
        let (a, p) = (&self.algorithm, &self.ppo);
        let unit = |v: f32| v.is_finite() && (0.0..=1.0).contains(&v);
        if !unit(p.gamma) {
            return invalid(path, "ppo.gamma", "must be in [0, 1]");
        }
        if !unit(p.gae_lambda) {
            return invalid(path, "ppo.gae_lambda", "must be in [0, 1]");
        }
        if !(p.clip.is_finite() && p.clip > 0.0 && p.clip < 1.0) {
            return invalid(path, "ppo.clip", "must be in (0, 1)");
        }
        if !(p.value_clip.is_finite() && p.value_clip >= 0.0) {
            return invalid(
                path,
                "ppo.value_clip",
                "must be >= 0 (0: unclipped value loss)",
            );
        }
        for (field, v) in [
            ("ppo.vf_coef", p.vf_coef),
            ("ppo.entropy", p.entropy),
            ("ppo.max_grad_norm", p.max_grad_norm),
            ("ppo.clip_observations", p.clip_observations),
            ("ppo.clip_rewards", p.clip_rewards),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return invalid(path, field, "must be a number >= 0");
            }
        }
        if !(p.adam_eps.is_finite() && p.adam_eps > 0.0) {
            return invalid(path, "ppo.adam_eps", "must be a positive number");
        }
        if p.epochs == 0 || p.epochs > 1000 {
            return invalid(path, "ppo.epochs", "must be between 1 and 1000");
        }
        if p.minibatches == 0 || p.minibatches > 65_536 {
            return invalid(path, "ppo.minibatches", "must be between 1 and 65536");
        }
        if let Some(l) = p.init_log_std
            && !(l.is_finite() && l > self.policy.min_log_std && l < 4.0)
        {
            return invalid(
                path,
                "ppo.init_log_std",
                "must be between policy.min_log_std and 4 (the log-std is clamped there)",
            );
        }
        if p.target_kl.is_some_and(|k| !(k.is_finite() && k > 0.0)) {
            return invalid(path, "ppo.target_kl", "must be a positive number");
        }
        if p.value_warmup >= a.rounds.max(1) {
            return invalid(
                path,
                "ppo.value_warmup",
                "must be fewer than algorithm.rounds (the policy would never be trained)",
            );
        }
        Ok(())
    }

    /// The resolved config as TOML, as written to `runs/<name>/config.toml`.
    pub fn to_toml(&self) -> String {
        // Serialising plain data structs cannot fail.
        toml::to_string_pretty(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shipped experiment files, `configs/` at the repository's root.
    fn configs_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs")
    }

    #[test]
    fn every_shipped_config_loads() {
        let mut n = 0;
        let top = std::fs::read_dir(configs_dir()).unwrap();
        let mujoco = std::fs::read_dir(configs_dir().join("mujoco")).unwrap();
        for entry in top.chain(mujoco) {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let c = Config::load(&path).unwrap_or_else(|e| panic!("{e}"));
                // The resolved form round-trips.
                let again = Config::parse(&c.to_toml(), &path).unwrap();
                assert_eq!(c, again);
                n += 1;
            }
        }
        assert!(n >= 30, "expected the shipped configs, found {n}");
    }

    #[test]
    fn unknown_field_names_field_and_file() {
        let err = Config::parse(
            "[env]\nid = \"reacher\"\n[train]\nlearning_rate = 0.1\n",
            Path::new("my.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("my.toml"), "{err}");
        assert!(err.contains("learning_rate"), "{err}");
    }

    #[test]
    fn ill_typed_field_is_an_error() {
        let err = Config::parse(
            "[env]\nid = \"reacher\"\n[train]\nbatch_size = \"big\"\n",
            Path::new("t.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("batch_size"), "{err}");
    }

    #[test]
    fn semantic_check_names_the_field() {
        let err = Config::parse(
            "[env]\nid = \"reacher\"\n[run]\nactors = 0\n",
            Path::new("t.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("run.actors"), "{err}");
    }

    /// Sizes a machine cannot hold are refused up front, naming the field (a batch of
    /// 999999999999 was once accepted and grew the learner to 18.5 GB).
    #[test]
    fn oversized_fields_are_refused_naming_them() {
        for (section, field, value) in [
            ("train", "batch_size", "999999999999"),
            ("train", "steps_per_round", "4000000000"),
            ("policy", "hidden", "[100000]"),
            ("algorithm", "expert_episodes", "4000000000"),
            ("algorithm", "rounds", "4000000000"),
            ("eval", "episodes", "0"),
        ] {
            let text = format!("[env]\nid = \"reacher\"\n[{section}]\n{field} = {value}\n");
            let err = Config::parse(&text, Path::new("big.toml"))
                .unwrap_err()
                .to_string();
            assert!(err.contains(field), "{section}.{field} = {value}: {err}");
        }
    }

    /// `[env]` names one env: ours by id, a Gymnasium id (with kwargs) or a factory;
    /// parsing gives a Python env its registry id, and a resolved config parses again.
    #[test]
    fn the_env_is_one_of_id_gymnasium_and_factory() {
        let parse = |t: &str| Config::parse(t, Path::new("env.toml"));
        let gym =
            parse("[env]\ngymnasium = \"HalfCheetah-v5\"\nkwargs = { reset_noise_scale = 0.2 }\n")
                .unwrap();
        assert_eq!(gym.env.id, "gymnasium:HalfCheetah-v5");
        assert!(gym.env.is_python());
        assert_eq!(parse(&gym.to_toml()).unwrap().env, gym.env);
        let factory = parse("[env]\nfactory = \"my.envs:make\"\n").unwrap();
        assert_eq!(factory.env.id, "factory:my.envs:make");
        let judged = parse(
            "[env]\nfactory = \"m:f\"\ndistance_key = \"distance\"\nsuccess_radius = 0.02\n\
             loose_success_radius = 0.1\n",
        )
        .unwrap();
        assert_eq!(parse(&judged.to_toml()).unwrap().env, judged.env);
        assert!(!parse("[env]\nid = \"reacher\"\n").unwrap().env.is_python());
        for (text, field) in [
            ("[env]\n", "env.id"),
            ("[run]\nseed = 1\n", "env.id"),
            (
                "[env]\nid = \"reacher\"\ngymnasium = \"Hopper-v5\"\n",
                "env.id",
            ),
            (
                "[env]\ngymnasium = \"Hopper-v5\"\nfactory = \"m:f\"\n",
                "env.factory",
            ),
            ("[env]\nfactory = \"m\"\n", "env.factory"),
            (
                "[env]\nfactory = \"m:f\"\nkwargs = { a = 1 }\n",
                "env.kwargs",
            ),
            ("[env]\ngymnasium = \"Hopper v5\"\n", "env.gymnasium"),
            (
                "[env]\nid = \"reacher\"\nkwargs = { a = 1 }\n",
                "env.kwargs",
            ),
            (
                "[env]\nid = \"reacher\"\nsuccess_key = \"ok\"\n",
                "env.success_key",
            ),
            (
                "[env]\nid = \"reacher\"\ndistance_key = \"d\"\nsuccess_radius = 0.02\n",
                "env.distance_key",
            ),
            (
                "[env]\nfactory = \"m:f\"\ndistance_key = \"d\"\n",
                "env.success_radius",
            ),
            (
                "[env]\nfactory = \"m:f\"\nsuccess_radius = 0.02\n",
                "env.distance_key",
            ),
            (
                "[env]\nfactory = \"m:f\"\ndistance_key = \"d\"\nsuccess_radius = -1.0\n",
                "env.success_radius",
            ),
            (
                "[env]\nfactory = \"m:f\"\ndistance_key = \"d\"\nsuccess_radius = 0.1\nsuccess_key = \"ok\"\n",
                "env.success_key",
            ),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.contains(field), "{text}: {e}");
        }
        // Naming the env anew with --set replaces the old one.
        let swapped = gym
            .with_fields(
                &[("env.gymnasium", toml::Value::String("Walker2d-v5".into()))],
                Path::new("env.toml"),
            )
            .unwrap();
        assert_eq!(swapped.env.id, "gymnasium:Walker2d-v5");
        let ours = gym
            .with_fields(
                &[("env.id", toml::Value::String("reacher".into()))],
                Path::new("e"),
            )
            .unwrap_err()
            .to_string();
        assert!(ours.contains("env.kwargs"), "{ours}");
    }

    /// `[env] urdf` makes the path absolute against the config's folder (canonical where
    /// the file exists) and sets the id;
    /// a URDF robot's fields are refused beside another env's and another task.
    #[test]
    fn a_urdf_robot_is_named_by_its_absolute_path() {
        let at = Path::new("/robots/runs/reach.toml");
        let c = Config::parse("[env]\nurdf = \"../arms/panda.urdf\"\n", at).unwrap();
        assert_eq!(c.env.id, "urdf:/robots/runs/../arms/panda.urdf");
        assert_eq!(
            c.env.urdf.as_deref(),
            Some(Path::new("/robots/runs/../arms/panda.urdf"))
        );
        let ee = Config::parse(
            "[env]\nurdf = \"/a/panda.urdf\"\ntask = \"reach\"\nend_effector = \"panda_hand\"\n",
            at,
        )
        .unwrap();
        assert_eq!(ee.env.id, "urdf:/a/panda.urdf#panda_hand");
        // A resolved config (a run's config.toml) parses to itself.
        let again = Config::parse(&toml::to_string(&ee).unwrap(), at).unwrap();
        assert_eq!(again.env, ee.env);
        let moved = ee
            .with_fields(
                &[(
                    "env.end_effector",
                    toml::Value::String("panda_link7".into()),
                )],
                at,
            )
            .unwrap();
        assert_eq!(moved.env.id, "urdf:/a/panda.urdf#panda_link7");
        let ours = ee
            .with_fields(&[("env.id", toml::Value::String("reacher".into()))], at)
            .unwrap();
        assert_eq!(
            (ours.env.id.as_str(), ours.env.urdf.as_ref()),
            ("reacher", None)
        );
        for (text, field) in [
            ("[env]\nurdf = \"a.urdf\"\ntask = \"push\"\n", "env.task"),
            (
                "[env]\nurdf = \"a.urdf\"\ngymnasium = \"Hopper-v5\"\n",
                "env.gymnasium",
            ),
            ("[env]\nurdf = \"a.urdf\"\nid = \"reacher\"\n", "env.id"),
            (
                "[env]\nid = \"reacher\"\nend_effector = \"tip\"\n",
                "env.end_effector",
            ),
            ("[env]\nurdf = \"\"\n", "env.urdf"),
        ] {
            let e = Config::parse(text, at).unwrap_err().to_string();
            assert!(e.contains(field), "{text}: {e}");
        }
    }

    /// A policy expert needs its checkpoint, a checkpoint needs `kind = "policy"`.
    #[test]
    fn expert_fields_are_checked() {
        let base = "[env]\nid = \"reacher\"\n";
        for (extra, field) in [
            ("[expert]\nkind = \"policy\"\n", "expert.checkpoint"),
            ("[expert]\ncheckpoint = \"e.safetensors\"\n", "expert.kind"),
            (
                "[algorithm]\nkind = \"ppo\"\n[expert]\nkind = \"policy\"\ncheckpoint = \"e\"\n",
                "expert.kind",
            ),
            ("[expert]\nkind = \"python\"\n", "expert.callable"),
            (
                "[expert]\nkind = \"python\"\ncallable = \"mod\"\n",
                "expert.callable",
            ),
            (
                "[expert]\nkind = \"python\"\ncallable = \"m:f:g\"\n",
                "expert.callable",
            ),
            (
                "[expert]\nkind = \"python\"\ncallable = \"1m:f\"\n",
                "expert.callable",
            ),
            (
                "[expert]\nkind = \"python\"\ncallable = \"m.:f\"\n",
                "expert.callable",
            ),
            ("[expert]\ncallable = \"m:f\"\n", "expert.kind"),
            ("[expert]\npython_path = \"/x\"\n", "expert.python_path"),
            (
                "[expert]\nkind = \"python\"\ncallable = \"m:f\"\ncheckpoint = \"e\"\n",
                "expert.kind",
            ),
            (
                "[algorithm]\nkind = \"ppo\"\n[expert]\nkind = \"python\"\ncallable = \"m:f\"\n",
                "expert.kind",
            ),
            ("[expert]\nkind = \"sb3\"\n", "expert.checkpoint"),
            (
                "[expert]\nkind = \"sb3\"\ncheckpoint = \"m.zip\"\ncallable = \"m:f\"\n",
                "expert.kind",
            ),
            (
                "[expert]\nkind = \"policy\"\ncheckpoint = \"e\"\nvecnormalize = \"v.pkl\"\n",
                "expert.vecnormalize",
            ),
            (
                "[algorithm]\nkind = \"ppo\"\n[expert]\nkind = \"sb3\"\ncheckpoint = \"m.zip\"\n",
                "expert.kind",
            ),
        ] {
            let e = Config::parse(&format!("{base}{extra}"), Path::new("x.toml")).unwrap_err();
            assert!(e.to_string().contains(field), "{extra}: {e}");
        }
        let python =
            format!("{base}[expert]\nkind = \"python\"\ncallable = \"pkg.experts:Pd.act\"\n");
        let c = Config::parse(&python, Path::new("ok.toml")).unwrap();
        assert_eq!(c.expert.kind, ExpertKind::Python);
        assert_eq!(c.expert.callable.as_deref(), Some("pkg.experts:Pd.act"));
        let sb3 = format!(
            "{base}[expert]\nkind = \"sb3\"\ncheckpoint = \"m.zip\"\nvecnormalize = \"v.pkl\"\n"
        );
        let c = Config::parse(&sb3, Path::new("ok.toml")).unwrap();
        assert_eq!(c.expert.kind, ExpertKind::Sb3);
        assert_eq!(c.expert.vecnormalize.as_deref(), Some(Path::new("v.pkl")));
        let ok = format!("{base}[expert]\nkind = \"policy\"\ncheckpoint = \"e.safetensors\"\n");
        assert_eq!(
            Config::parse(&ok, Path::new("ok.toml"))
                .unwrap()
                .expert
                .kind,
            ExpertKind::Policy
        );
    }

    /// PPO's own fields are checked, naming the field.
    #[test]
    fn ppo_fields_are_checked() {
        let ppo = "[env]\nid = \"reacher\"\n[algorithm]\nkind = \"ppo\"\nrounds = 5\n";
        for (extra, field) in [
            ("[ppo]\nvalue_hidden = []\n", "ppo.value_hidden"),
            ("[ppo]\nclip = 0\n", "ppo.clip"),
            ("[ppo]\ngamma = 1.5\n", "ppo.gamma"),
            ("[ppo]\nvalue_warmup = 5\n", "ppo.value_warmup"),
            ("[ppo]\ntarget_kl = -1.0\n", "ppo.target_kl"),
            ("[ppo]\ninit_log_std = -9.0\n", "ppo.init_log_std"),
            ("[policy]\nkind = \"deterministic\"\n", "policy.kind"),
        ] {
            let e = Config::parse(&format!("{ppo}{extra}"), Path::new("p.toml")).unwrap_err();
            assert!(e.to_string().contains(field), "{extra}: {e}");
        }
        let e = Config::parse(
            "[env]\nid = \"reacher\"\n[algorithm]\nkind = \"dagger\"\nbc_weight = 0.1\n",
            Path::new("d.toml"),
        )
        .unwrap_err();
        assert!(e.to_string().contains("ppo"), "{e}");
        Config::parse(ppo, Path::new("ok.toml")).unwrap();
    }

    #[test]
    fn beta_schedules() {
        let mut a = AlgorithmSection {
            rounds: 4,
            ..Default::default()
        };
        assert_eq!(a.beta(0), 1.0);
        assert_eq!(a.beta(2), 0.0);
        a.beta = BetaSchedule::Linear;
        assert_eq!(a.beta(2), 0.5);
        a.beta = BetaSchedule::Exponential;
        assert_eq!(a.beta(2), 0.25);
    }
}
