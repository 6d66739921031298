//! Experts: oracle controllers per env, and the labelling loop that runs as its own process.
//!
//! - [`Oracle`]: an expert that maps an observation to an action, with no state of its own,
//!   so any process (the labeller, or an actor executing the expert) gives the same label.
//! - [`oracle_for`]: the oracle of an env id.
//! - [`labeller`]: the `imitate expert` role: transitions in, labelled rows out.

pub mod labeller;
pub mod reacher;

/// An expert that labels observations.
pub trait Oracle: Send {
    /// Writes the expert action for `obs` into `action`.
    fn act(&self, obs: &[f32], action: &mut [f32]);

    /// Labels a batch of rows: `obs` is `[n * obs_dim]`, `actions` is `[n * act_dim]`.
    fn act_batch(&self, obs: &[f32], obs_dim: usize, actions: &mut [f32], act_dim: usize) {
        for (o, a) in obs
            .chunks_exact(obs_dim)
            .zip(actions.chunks_exact_mut(act_dim))
        {
            self.act(o, a);
        }
    }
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
        other => Err(ExpertError::NoOracle(other.to_owned())),
    }
}
