//! Experts: oracle controllers per env, and the labelling loop that runs as its own process.
//!
//! - [`Oracle`]: an expert that maps an observation to an action, with no state of its own,
//!   so any process (the labeller, or an actor executing the expert) gives the same label.
//! - [`oracle_for`]: the oracle of an env id (this crate's, or one another crate added with
//!   [`register_oracle`] for its own env).
//! - [`expert_for`]: the expert a config names: its env's oracle, a trained policy
//!   ([`PolicyExpert`], `expert.kind = "policy"`) or a Python function (`expert.kind =
//!   "python"`, made by what the Python package registers with
//!   [`register_python_experts`]), its actions clipped to the env's bounds ([`Bounded`]):
//!   a label is what the env would execute.
//! - [`labeller`]: the `imitate expert` role: transitions in, labelled rows out.

pub mod labeller;
pub mod maze;
mod network;
pub mod pusher;
pub mod reacher;
pub mod urdf;

pub use network::{Bounded, PolicyExpert, expert_for};

/// An expert that labels observations.
///
/// `episode` identifies the episode the observation belongs to
/// ([`imitate_protocol::seeds::episode_key`]); an
/// oracle that must make one random choice per episode (the fork maze's route) derives
/// it from this key, so the actor executing the expert and the labeller relabelling the
/// same state agree. Oracles without such a choice ignore it.
pub trait Oracle: Send {
    /// Writes the expert action for `obs` into `action`.
    fn act(&self, obs: &[f32], episode: u64, action: &mut [f32]);

    /// Labels `episodes.len()` observations (`obs` row after row) into `actions`, the same
    /// labels [`Oracle::act`] gives one by one; a network expert infers them as one batch.
    fn act_batch(&self, obs: &[f32], episodes: &[u64], actions: &mut [f32]) {
        let n = episodes.len();
        if n == 0 {
            return;
        }
        let (od, ad) = (obs.len() / n, actions.len() / n);
        for ((o, a), &e) in obs
            .chunks_exact(od)
            .zip(actions.chunks_exact_mut(ad))
            .zip(episodes)
        {
            self.act(o, e, a);
        }
    }

    /// [`Oracle::act`] for an expert that can fail (a Python function that raises or
    /// returns the wrong shape): what the actors executing the expert call. The default
    /// never fails.
    fn try_act(&self, obs: &[f32], episode: u64, action: &mut [f32]) -> Result<(), ExpertError> {
        self.act(obs, episode, action);
        Ok(())
    }

    /// [`Oracle::act_batch`] for an expert that can fail: what the labeller calls.
    fn try_act_batch(
        &self,
        obs: &[f32],
        episodes: &[u64],
        actions: &mut [f32],
    ) -> Result<(), ExpertError> {
        self.act_batch(obs, episodes, actions);
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ExpertError {
    #[error(
        "env `{0}` has no oracle expert, only a trained one: label with it in a config ([expert] kind = \"policy\", checkpoint = \"assets/experts/{0}.safetensors\", or `imitate run CONFIG --expert CKPT`), or evaluate it with `imitate eval assets/experts/{0}.safetensors`"
    )]
    NoOracle(String),
    #[error("cannot register the oracle: {0}")]
    Register(String),
    #[error(transparent)]
    Env(#[from] imitate_envs::EnvError),
    #[error("expert.checkpoint {path}: {source}")]
    Checkpoint {
        path: std::path::PathBuf,
        source: imitate_policy::CheckpointError,
    },
    #[error(
        "expert.checkpoint {path} is a policy for obs {obs} / act {act}; env `{env}` has obs \
         {env_obs} / act {env_act}"
    )]
    Dims {
        path: std::path::PathBuf,
        env: String,
        obs: usize,
        act: usize,
        env_obs: usize,
        env_act: usize,
    },
    #[error("expert.kind = \"policy\" needs expert.checkpoint = PATH (a policy.safetensors)")]
    NoCheckpoint,
    #[error(
        "expert.kind = \"python\" calls a Python function, so every role must be a Python \
         process: install the Python package (pip install ./python) and run the config with \
         its command (`python -m imitate run CONFIG`) or `imitate.run(CONFIG)`"
    )]
    NoPython,
    /// The Python expert failed: what and why (the callable is named).
    #[error("{0}")]
    Python(String),
    #[error(
        "expert.checkpoint {path} is a diffusion policy, which samples every action: an \
         expert must give the same label wherever it runs (use a gaussian, deterministic or \
         autoregressive policy)"
    )]
    Sampling { path: std::path::PathBuf },
}

/// Makes the expert of `expert.kind = "python"` from the config (the Python package's
/// native module registers it with [`register_python_experts`] when it loads).
pub type MakePythonExpert = fn(&imitate_config::Config) -> Result<Box<dyn Oracle>, ExpertError>;
static PYTHON_EXPERTS: std::sync::OnceLock<MakePythonExpert> = std::sync::OnceLock::new();

/// Lets [`expert_for`] make `expert.kind = "python"` experts in this process (the first
/// call wins): the Python package's native module calls it, so its processes, and the
/// roles they start, label with Python functions.
pub fn register_python_experts(make: MakePythonExpert) {
    let _ = PYTHON_EXPERTS.set(make);
}

/// Whether this process can make `expert.kind = "python"` experts.
pub fn has_python_experts() -> bool {
    PYTHON_EXPERTS.get().is_some()
}

fn python_expert(config: &imitate_config::Config) -> Result<Box<dyn Oracle>, ExpertError> {
    let make = PYTHON_EXPERTS.get().ok_or(ExpertError::NoPython)?;
    make(config)
}

/// The oracles registered by [`register_oracle`], by env id.
type MakeOracle = fn() -> Box<dyn Oracle>;
static REGISTERED: std::sync::RwLock<Vec<(&'static str, MakeOracle)>> =
    std::sync::RwLock::new(Vec::new());

/// Gives an env registered by another crate ([`imitate_envs::register`]) its oracle
/// expert, so labellers, actors executing the expert and `imitate eval --expert` use it.
/// Refused for an env that is not registered, or that has an oracle already.
pub fn register_oracle(env_id: &'static str, make: MakeOracle) -> Result<(), ExpertError> {
    imitate_envs::spec(env_id).map_err(|e| ExpertError::Register(e.to_string()))?;
    let mut registered = REGISTERED.write().unwrap_or_else(|p| p.into_inner());
    if registered.iter().any(|(id, _)| *id == env_id) || builtin_oracle(env_id).is_some() {
        return Err(ExpertError::Register(format!(
            "env `{env_id}` has an oracle already"
        )));
    }
    registered.push((env_id, make));
    Ok(())
}

/// The oracle expert of an env: a registered one, or one built into this crate.
pub fn oracle_for(env_id: &str) -> Result<Box<dyn Oracle>, ExpertError> {
    let registered = REGISTERED.read().unwrap_or_else(|p| p.into_inner());
    if let Some((_, make)) = registered.iter().find(|(id, _)| *id == env_id) {
        return Ok(make());
    }
    drop(registered);
    match builtin_oracle(env_id) {
        Some(oracle) => Ok(oracle),
        None => {
            // An env nobody knows is named as such (with the known ones), not as one
            // without an oracle.
            imitate_envs::spec(env_id)?;
            Err(ExpertError::NoOracle(env_id.to_owned()))
        }
    }
}

/// The oracles of this crate's envs.
fn builtin_oracle(env_id: &str) -> Option<Box<dyn Oracle>> {
    match env_id {
        imitate_envs::reacher::ID => Some(Box::new(reacher::ReacherOracle::default())),
        imitate_envs::pusher::ID => Some(Box::new(pusher::PusherOracle::default())),
        other if other.starts_with(imitate_envs::urdf::PREFIX) => imitate_envs::urdf::arm(other)
            .ok()
            .flatten()
            .map(|arm| Box::new(urdf::UrdfReachOracle::new(arm)) as Box<dyn Oracle>),
        other => imitate_envs::maze_layout(other)
            .map(|layout| Box::new(maze::MazeOracle::new(layout)) as Box<dyn Oracle>),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pushes every action component to 0.25.
    struct Quarter;

    impl Oracle for Quarter {
        fn act(&self, _obs: &[f32], _episode: u64, action: &mut [f32]) {
            action.fill(0.25);
        }
    }

    #[test]
    fn a_registered_env_gets_its_oracle_and_nothing_else_does() {
        imitate_envs::register(imitate_envs::EnvEntry {
            id: "test-oracle-env",
            make: || Box::new(imitate_envs::reacher::Reacher::new()),
            spec: || imitate_envs::EnvSpec {
                id: "test-oracle-env",
                ..imitate_envs::reacher::spec()
            },
        })
        .unwrap();
        // No oracle yet: said so, as for the legged robots.
        assert!(matches!(
            oracle_for("test-oracle-env"),
            Err(ExpertError::NoOracle(_))
        ));
        register_oracle("test-oracle-env", || Box::new(Quarter)).unwrap();
        let mut a = [0.0; 2];
        oracle_for("test-oracle-env")
            .unwrap()
            .act(&[0.0; 11], 0, &mut a);
        assert_eq!(a, [0.25, 0.25]);
        let twice = register_oracle("test-oracle-env", || Box::new(Quarter));
        assert!(
            twice
                .unwrap_err()
                .to_string()
                .contains("has an oracle already")
        );
        let builtin = register_oracle(imitate_envs::reacher::ID, || Box::new(Quarter));
        assert!(
            builtin
                .unwrap_err()
                .to_string()
                .contains("has an oracle already")
        );
        let unknown = register_oracle("test-no-env", || Box::new(Quarter));
        assert!(unknown.unwrap_err().to_string().contains("unknown env"));
        // An env nobody registered is unknown, not merely without an oracle.
        let e = oracle_for("test-no-env").err().unwrap();
        assert!(matches!(e, ExpertError::Env(_)), "{e}");
    }
}
