//! A trained policy as the expert (`expert.kind = "policy"`): its deterministic action
//! labels every state, inferred in batches by the labeller and row by row by an actor's
//! beta-mixing (the same numbers: inference of a row does not depend on its batch).

use std::cell::RefCell;
use std::path::Path;

use imitate_config::{Config, ExpertKind};
use imitate_policy::{ActMode, Policy};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::{ExpertError, Oracle, oracle_for};

/// The expert a config names: `expert.kind = "oracle"` (the default) gives the env's
/// oracle, `"policy"` the checkpoint at `expert.checkpoint`, refused unless it is a policy
/// of this env with this env's dimensions. Either way its actions are clipped to the
/// env's action bounds ([`Bounded`]): a label is what the env would execute (unless
/// `expert.clip_labels = false`).
pub fn expert_for(config: &Config) -> Result<Box<dyn Oracle>, ExpertError> {
    let inner: Box<dyn Oracle> = match config.expert.kind {
        ExpertKind::Oracle => oracle_for(&config.env.id)?,
        ExpertKind::Policy => {
            let path = config
                .expert
                .checkpoint
                .as_deref()
                .ok_or(ExpertError::NoCheckpoint)?;
            Box::new(PolicyExpert::load(path, &config.env.id)?)
        }
        ExpertKind::Python | ExpertKind::Sb3 => crate::python_expert(config)?,
    };
    if !config.expert.clip_labels {
        return Ok(inner);
    }
    let spec = imitate_envs::spec(&config.env.id)?;
    Ok(Box::new(Bounded::new(
        inner,
        &spec.action_low,
        &spec.action_high,
    )))
}

/// An expert whose actions are clipped to the env's action bounds, as the env clips what
/// it executes: a network expert's deterministic mean can leave them (the shipped legged
/// experts' did, in 28-45 % of components, up to 3.77), and BC and DAgger would learn the
/// unclipped value as the label. A NaN stays NaN (the env refuses it).
pub struct Bounded {
    inner: Box<dyn Oracle>,
    low: Vec<f32>,
    high: Vec<f32>,
}

impl Bounded {
    pub fn new(inner: Box<dyn Oracle>, low: &[f32], high: &[f32]) -> Self {
        Self {
            inner,
            low: low.to_vec(),
            high: high.to_vec(),
        }
    }

    fn clip(&self, actions: &mut [f32]) {
        let d = self.low.len().max(1);
        for row in actions.chunks_exact_mut(d) {
            for ((a, lo), hi) in row.iter_mut().zip(&self.low).zip(&self.high) {
                *a = a.clamp(*lo, *hi);
            }
        }
    }
}

impl Oracle for Bounded {
    fn act(&self, obs: &[f32], episode: u64, action: &mut [f32]) {
        self.inner.act(obs, episode, action);
        self.clip(action);
    }

    fn act_batch(&self, obs: &[f32], episodes: &[u64], actions: &mut [f32]) {
        self.inner.act_batch(obs, episodes, actions);
        self.clip(actions);
    }

    fn try_act(&self, obs: &[f32], episode: u64, action: &mut [f32]) -> Result<(), ExpertError> {
        self.inner.try_act(obs, episode, action)?;
        self.clip(action);
        Ok(())
    }

    fn try_act_batch(
        &self,
        obs: &[f32],
        episodes: &[u64],
        actions: &mut [f32],
    ) -> Result<(), ExpertError> {
        self.inner.try_act_batch(obs, episodes, actions)?;
        self.clip(actions);
        Ok(())
    }
}

/// A trained policy acting deterministically (the Gaussian's mean, each dimension's most
/// likely bin) as the expert.
pub struct PolicyExpert {
    /// Inference needs scratch space; an expert lives on one thread.
    policy: RefCell<Policy>,
    rng: RefCell<ChaCha8Rng>,
}

impl PolicyExpert {
    /// The checkpoint at `path`, which must be a policy of `env_id` with its dimensions.
    pub fn load(path: &Path, env_id: &str) -> Result<Self, ExpertError> {
        let policy =
            Policy::load(path, Some(env_id)).map_err(|source| ExpertError::Checkpoint {
                path: path.to_owned(),
                source,
            })?;
        let spec = imitate_envs::spec(env_id)?;
        if policy.meta.kind == imitate_config::PolicyKind::Diffusion {
            return Err(ExpertError::Sampling {
                path: path.to_owned(),
            });
        }
        if policy.meta.obs_dim != spec.obs_dim || policy.meta.act_dim != spec.act_dim {
            return Err(ExpertError::Dims {
                path: path.to_owned(),
                env: env_id.to_owned(),
                obs: policy.meta.obs_dim,
                act: policy.meta.act_dim,
                env_obs: spec.obs_dim,
                env_act: spec.act_dim,
            });
        }
        Ok(Self::new(policy))
    }

    pub fn new(policy: Policy) -> Self {
        Self {
            policy: RefCell::new(policy),
            rng: RefCell::new(ChaCha8Rng::seed_from_u64(0)),
        }
    }
}

impl Oracle for PolicyExpert {
    fn act(&self, obs: &[f32], _episode: u64, action: &mut [f32]) {
        self.policy.borrow_mut().act(
            obs,
            action,
            ActMode::Deterministic,
            &mut *self.rng.borrow_mut(),
        );
    }

    fn act_batch(&self, obs: &[f32], _episodes: &[u64], actions: &mut [f32]) {
        self.policy.borrow_mut().act(
            obs,
            actions,
            ActMode::Deterministic,
            &mut *self.rng.borrow_mut(),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use imitate_config::{Activation, PolicyKind};
    use imitate_policy::{PolicyMeta, Trainer};
    use rand::Rng;

    fn reacher_policy(kind: PolicyKind) -> Policy {
        let spec = imitate_envs::spec("reacher").unwrap();
        let meta = PolicyMeta {
            format_version: imitate_policy::FORMAT_VERSION,
            env_id: "reacher".into(),
            obs_dim: spec.obs_dim,
            act_dim: spec.act_dim,
            kind,
            hidden: vec![32, 32],
            activation: Activation::Tanh,
            min_log_std: -5.0,
            action_low: spec.action_low.to_vec(),
            action_high: spec.action_high.to_vec(),
            weights_version: 1,
            round: 0,
            bins: if kind == PolicyKind::Autoregressive {
                7
            } else {
                0
            },
            diffusion: None,
        };
        Trainer::new(meta, -0.5, 1e-3, 3)
            .unwrap()
            .export(1, 0)
            .unwrap()
    }

    /// The labeller's batched labels, and an actor's one-row labels, are exactly the
    /// policy's own deterministic actions.
    #[test]
    fn labels_are_the_policys_deterministic_actions_bit_for_bit() {
        for kind in [PolicyKind::Gaussian, PolicyKind::Autoregressive] {
            let policy = reacher_policy(kind);
            let (od, ad) = (policy.meta.obs_dim, policy.meta.act_dim);
            let expert = PolicyExpert::new(policy.clone());
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let n = 37;
            let obs: Vec<f32> = (0..n * od).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut batch = vec![0.0; n * ad];
            expert.act_batch(&obs, &vec![0; n], &mut batch);
            let mut own = policy;
            let mut want = vec![0.0; ad];
            for (i, o) in obs.chunks_exact(od).enumerate() {
                own.act(o, &mut want, ActMode::Deterministic, &mut rng);
                let mut one = vec![0.0; ad];
                expert.act(o, 9, &mut one);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(&batch[i * ad..(i + 1) * ad]),
                    bits(&want),
                    "{kind:?} row {i}"
                );
                assert_eq!(bits(&one), bits(&want), "{kind:?} row {i}");
            }
        }
    }

    /// A checkpoint of another env is refused up front, naming both envs.
    #[test]
    fn an_expert_of_another_env_is_refused() {
        let dir = std::env::temp_dir().join(format!("imitate-expert-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("reacher.safetensors");
        reacher_policy(PolicyKind::Gaussian).save(&path).unwrap();
        let e = PolicyExpert::load(&path, "pusher")
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("reacher") && e.contains("pusher"), "{e}");
        assert!(PolicyExpert::load(&path, "reacher").is_ok());
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The shipped hopper expert's labels, from the config: within the action bounds by
    /// default (its mean leaves them in about a quarter of the components, as here), its
    /// unclipped mean with `expert.clip_labels = false`; NaN stays NaN.
    #[test]
    fn labels_are_clipped_to_the_bounds_unless_the_config_says_otherwise() {
        let ckpt = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../assets/experts/hopper.safetensors");
        let config = |clip: bool| {
            imitate_config::Config::parse(
                &format!(
                    "[env]\nid = \"hopper\"\n[expert]\nkind = \"policy\"\ncheckpoint = {:?}\nclip_labels = {clip}\n",
                    ckpt.display().to_string()
                ),
                std::path::Path::new("t.toml"),
            )
            .unwrap()
        };
        // States the expert visits: an episode it drives itself.
        let mut env = imitate_envs::make("hopper").unwrap();
        let mut o = vec![0.0; 11];
        env.reset(3, &mut o);
        let mut obs = vec![o.clone()];
        let raw = expert_for(&config(false)).unwrap();
        let mut a = vec![0.0; 3];
        for _ in 0..200 {
            raw.act(&o, 0, &mut a);
            let out = env.step(&a, &mut o).unwrap();
            if out.terminated || out.truncated {
                break;
            }
            obs.push(o.clone());
        }
        let flat: Vec<f32> = obs.concat();
        let n = obs.len();
        let (mut clipped, mut unclipped) = (vec![0.0; n * 3], vec![0.0; n * 3]);
        expert_for(&config(true))
            .unwrap()
            .act_batch(&flat, &vec![0; n], &mut clipped);
        raw.act_batch(&flat, &vec![0; n], &mut unclipped);
        assert!(clipped.iter().all(|a| (-1.0..=1.0).contains(a)));
        let outside = unclipped.iter().filter(|a| a.abs() > 1.0).count();
        assert!(
            outside * 10 > n * 3,
            "only {outside} of {} components outside",
            n * 3
        );
        for (c, u) in clipped.iter().zip(&unclipped) {
            assert_eq!(*c, u.clamp(-1.0, 1.0));
        }
        let nan = Bounded::new(Box::new(Nan), &[-1.0], &[1.0]);
        let mut one = [0.0];
        nan.act(&[0.0], 0, &mut one);
        assert!(one[0].is_nan());
    }

    /// An expert that answers NaN.
    struct Nan;
    impl Oracle for Nan {
        fn act(&self, _: &[f32], _: u64, action: &mut [f32]) {
            action.fill(f32::NAN);
        }
    }
}
