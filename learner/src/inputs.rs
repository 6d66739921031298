//! What a run starts from: the policy its config describes, a saved dataset
//! (`--dataset`) and an initial checkpoint (`--init-from`), checked before any process
//! starts so a mistake is reported at once.

use imitate_config::{Config, PolicyKind};
use imitate_envs::EnvSpec;
use imitate_policy::{DiffusionMeta, Policy, PolicyMeta};

use crate::LearnerError;
use crate::shards;

/// The policy `config` trains on `spec`: the one place a config becomes a
/// [`PolicyMeta`] (the checkpoint metadata, and through
/// [`PolicyMeta::architecture`] the schema every service carries).
pub fn policy_meta(config: &Config, spec: &EnvSpec) -> PolicyMeta {
    let p = &config.policy;
    PolicyMeta {
        format_version: imitate_policy::FORMAT_VERSION,
        env_id: spec.id.to_owned(),
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        kind: p.kind,
        hidden: p.hidden.clone(),
        activation: p.activation,
        min_log_std: p.min_log_std,
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        weights_version: 0,
        round: 0,
        bins: match p.kind {
            PolicyKind::Autoregressive => p.bins,
            _ => 0,
        },
        diffusion: (p.kind == PolicyKind::Diffusion).then_some(DiffusionMeta {
            obs_horizon: p.obs_horizon,
            pred_horizon: p.pred_horizon,
            action_horizon: p.action_horizon,
            steps: p.diffusion_steps,
            sampler: p.sampler,
            sampler_steps: p.sampler_steps,
            time_dim: 16,
        }),
    }
}

/// Checks what `config` trains from besides its own collection: its dataset
/// (`algorithm.dataset`: recorded on this env, with rows) and its initial checkpoint
/// (`train.init_from`: loads, and fits this run's policy).
pub fn check_inputs(config: &Config, spec: &EnvSpec) -> Result<(), LearnerError> {
    if let Some(d) = &config.algorithm.dataset {
        let (_, manifest) = shards::open(d, spec.id, spec.obs_dim, spec.act_dim).map_err(|e| {
            LearnerError::Input {
                message: format!("algorithm.dataset: {e}"),
            }
        })?;
        if manifest.shards.iter().all(|s| s.rows == 0) {
            return Err(LearnerError::Input {
                message: format!(
                    "the dataset in {} holds no rows (its run stopped before round 0 finished)",
                    d.display()
                ),
            });
        }
    }
    if let Some(c) = &config.train.init_from {
        let p = Policy::load(c, Some(spec.id)).map_err(|e| LearnerError::Input {
            message: format!("cannot start from {}: {e}", c.display()),
        })?;
        let differences = policy_meta(config, spec).architecture_differences(&p.meta);
        if !differences.is_empty() {
            return Err(LearnerError::Input {
                message: format!(
                    "cannot start from {}: it does not fit this run's policy: {}",
                    c.display(),
                    differences.join("; ")
                ),
            });
        }
    }
    Ok(())
}
