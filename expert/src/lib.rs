//! Experts: oracle controllers per env, and the labelling loop that runs as its own process.
//!
//! - [`Oracle`]: an expert that maps an observation to an action, with no state of its own,
//!   so any process (the labeller, or an actor executing the expert) gives the same label.
//! - [`oracle_for`]: the oracle of an env id.
//! - [`labeller`]: the `imitate expert` role: transitions in, labelled rows out.

pub mod labeller;
pub mod maze;
pub mod pusher;
pub mod reacher;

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
}

#[derive(Debug, thiserror::Error)]
pub enum ExpertError {
    #[error("no oracle expert for env `{0}`")]
    NoOracle(String),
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
