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
    if config.train.backend == imitate_config::TrainBackend::Candle && !imitate_policy::HAS_CANDLE {
        return Err(LearnerError::Input {
            message: imitate_policy::NO_CANDLE.into(),
        });
    }
    let mut loaded_rows = None;
    if let Some(d) = &config.algorithm.dataset {
        let (_, manifest) = shards::open(d, spec.id, spec.obs_dim, spec.act_dim).map_err(|e| {
            LearnerError::Input {
                message: format!("algorithm.dataset: {e}"),
            }
        })?;
        loaded_rows = Some(manifest.shards.iter().map(|s| s.rows as u64).sum::<u64>());
        if loaded_rows == Some(0) {
            return Err(LearnerError::Input {
                message: format!(
                    "the dataset in {} holds no rows (its run stopped before round 0 finished)",
                    d.display()
                ),
            });
        }
    }
    if let Some(d) = &config.algorithm.bc_dataset {
        let (_, manifest) = shards::open(d, spec.id, spec.obs_dim, spec.act_dim).map_err(|e| {
            LearnerError::Input {
                message: format!("algorithm.bc_dataset: {e}"),
            }
        })?;
        let rows = manifest.shards.iter().map(|s| s.rows as u64).sum::<u64>();
        if rows == 0 {
            return Err(LearnerError::Input {
                message: format!(
                    "algorithm.bc_dataset: the dataset in {} holds no rows",
                    d.display()
                ),
            });
        }
        loaded_rows = Some(rows);
    }
    check_memory(config, spec, loaded_rows)?;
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

/// The learner's memory budget for its dataset, in bytes: `train.memory_budget_mb`, or
/// half of this machine's memory (`None` where that cannot be read).
pub fn memory_budget(config: &Config) -> Option<u64> {
    if let Some(mb) = config.train.memory_budget_mb {
        return Some(mb.saturating_mul(1 << 20));
    }
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kb: u64 = info
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024 / 2)
}

/// The most rows a run can store and the bytes they take once prepared: every episode
/// it collects at its longest (`env.max_episode_steps`), plus a loaded dataset's rows.
pub fn dataset_bound(config: &Config, spec: &EnvSpec, loaded_rows: Option<u64>) -> (u64, u64) {
    let a = &config.algorithm;
    let steps = spec.max_episode_steps as u64;
    let rows = if config.plan().on_policy() {
        // One rollout at a time (with its final observations), plus the demonstrations.
        let rollout = (a.episodes_per_round as u64).saturating_mul(steps + 1);
        rollout.saturating_add(loaded_rows.unwrap_or(0))
    } else {
        let first = loaded_rows.unwrap_or((a.expert_episodes as u64).saturating_mul(steps));
        let later = (config.plan().last_round as u64)
            .saturating_mul(a.episodes_per_round as u64)
            .saturating_mul(steps);
        first.saturating_add(later)
    };
    let meta = policy_meta(config, spec);
    let (x, y) = match meta.diffusion {
        Some(d) => (d.obs_horizon * spec.obs_dim, d.pred_horizon * spec.act_dim),
        None => (spec.obs_dim, spec.act_dim),
    };
    (rows, rows.saturating_mul((x + y) as u64 * 4))
}

/// Refuses a run whose dataset could outgrow the learner's memory budget.
fn check_memory(
    config: &Config,
    spec: &EnvSpec,
    loaded_rows: Option<u64>,
) -> Result<(), LearnerError> {
    let Some(budget) = memory_budget(config) else {
        return Ok(());
    };
    let (rows, bytes) = dataset_bound(config, spec, loaded_rows);
    if bytes <= budget {
        return Ok(());
    }
    let a = &config.algorithm;
    let first = match loaded_rows {
        Some(n) => format!("{n} rows loaded"),
        None => format!("{} expert episodes", a.expert_episodes),
    };
    Err(LearnerError::Input {
        message: format!(
            "this run can store up to {rows} rows ({first} + {} rounds x {} episodes, of up \
             to {} steps each), {} MiB prepared for training, more than the learner's memory \
             budget of {} MiB (train.memory_budget_mb{}): collect fewer episodes or rounds, \
             or raise the budget",
            config.plan().last_round,
            a.episodes_per_round,
            spec.max_episode_steps,
            bytes >> 20,
            budget >> 20,
            if config.train.memory_budget_mb.is_some() {
                ""
            } else {
                "; unset, half of this machine's memory"
            },
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(extra: &str) -> Config {
        Config::parse(
            &format!("[env]\nid = \"reacher\"\n{extra}"),
            std::path::Path::new("t.toml"),
        )
        .unwrap()
    }

    #[test]
    fn a_dataset_past_the_memory_budget_is_refused_up_front_naming_the_sizes() {
        let spec = imitate_envs::spec("reacher").unwrap();
        let fits = config("[train]\nmemory_budget_mb = 64\n");
        check_inputs(&fits, &spec).unwrap();
        let big = config(
            "[algorithm]\nkind = \"dagger\"\nrounds = 1000\nepisodes_per_round = 100000\n\
             [train]\nmemory_budget_mb = 64\n",
        );
        let (rows, bytes) = dataset_bound(&big, &spec, None);
        assert_eq!(rows % spec.max_episode_steps as u64, 0);
        assert_eq!(bytes, rows * (spec.obs_dim + spec.act_dim) as u64 * 4);
        let e = check_inputs(&big, &spec).unwrap_err().to_string();
        assert!(e.contains("memory budget of 64 MiB"), "{e}");
        assert!(e.contains(&format!("{rows} rows")), "{e}");
        // The default is half of this machine's memory, which this run exceeds too.
        let unset = config(
            "[algorithm]\nkind = \"dagger\"\nrounds = 100000\nepisodes_per_round = 1000000\n",
        );
        let e = check_inputs(&unset, &spec).unwrap_err().to_string();
        assert!(e.contains("half of this machine's memory"), "{e}");
    }
}
