//! Experts: oracle controllers per env, and the labelling loop that runs as its own process.
//!
//! - [`Oracle`]: an expert that maps an observation to an action, with no state of its own,
//!   so any process (the labeller, or an actor executing the expert) gives the same label.
//! - [`oracle_for`]: the oracle of an env id.
//! - [`expert_for`]: the expert a config names: its env's oracle, or a trained policy
//!   ([`PolicyExpert`], `expert.kind = "policy"`), its actions clipped to the env's bounds
//!   ([`Bounded`]): a label is what the env would execute.
//! - [`labeller`]: the `imitate expert` role: transitions in, labelled rows out.

pub mod labeller;
pub mod maze;
mod network;
pub mod pusher;
pub mod reacher;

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
}

#[derive(Debug, thiserror::Error)]
pub enum ExpertError {
    #[error(
        "env `{0}` has no oracle expert, only a trained one: label with it in a config ([expert] kind = \"policy\", checkpoint = \"assets/experts/{0}.safetensors\", or `imitate run CONFIG --expert CKPT`), or evaluate it with `imitate eval assets/experts/{0}.safetensors`"
    )]
    NoOracle(String),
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
        "expert.checkpoint {path} is a diffusion policy, which samples every action: an \
         expert must give the same label wherever it runs (use a gaussian, deterministic or \
         autoregressive policy)"
    )]
    Sampling { path: std::path::PathBuf },
}

/// The oracle expert of an env.
pub fn oracle_for(env_id: &str) -> Result<Box<dyn Oracle>, ExpertError> {
    match env_id {
        imitate_envs::reacher::ID => Ok(Box::new(reacher::ReacherOracle::default())),
        imitate_envs::pusher::ID => Ok(Box::new(pusher::PusherOracle::default())),
        other => match imitate_envs::maze_layout(other) {
            Some(layout) => Ok(Box::new(maze::MazeOracle::new(layout))),
            None => Err(ExpertError::NoOracle(other.to_owned())),
        },
    }
}
