//! The policy an actor acts with, as the learner last broadcast it.

use imitate_policy::{CheckpointError, Policy};
use imitate_protocol::messages::{UNKNOWN_US, WeightsHeader, micros_since};
use imitate_protocol::{Receiver, Service, WireError};

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error("weights version {version} from the learner are unusable: {source}")]
    Unusable {
        version: u64,
        source: CheckpointError,
    },
    #[error(
        "weights sent as version {header} hold a checkpoint of version {checkpoint}; the \
         learner and this actor disagree on the protocol"
    )]
    VersionMismatch { header: u64, checkpoint: u64 },
}

/// The newest weights received, as a [`Policy`] ready to act. The first version is parsed
/// into a new policy; every later one (same architecture, every round) is copied into it
/// in place, so taking new weights allocates nothing.
#[derive(Debug)]
pub struct HeldPolicy {
    policy: Option<Policy>,
    env_id: Option<String>,
    /// Microseconds from the learner sending the held version to this process holding it.
    broadcast_us: u32,
}

impl HeldPolicy {
    /// Nothing held yet; weights for another env than `env_id` (when given) are refused.
    pub fn new(env_id: Option<&str>) -> Self {
        Self {
            policy: None,
            env_id: env_id.map(str::to_owned),
            broadcast_us: UNKNOWN_US,
        }
    }

    /// The version held (0: none yet).
    pub fn version(&self) -> u64 {
        self.policy.as_ref().map_or(0, |p| p.meta.weights_version)
    }

    /// Microseconds from the learner sending the version held to this actor holding it
    /// ([`UNKNOWN_US`]: none held, or the header was not stamped).
    pub fn broadcast_us(&self) -> u32 {
        self.broadcast_us
    }

    pub fn policy_mut(&mut self) -> Option<&mut Policy> {
        self.policy.as_mut()
    }

    /// Takes every newer version waiting on `weights`, in order. Returns the version held
    /// afterwards when it changed.
    pub fn take_newest<S: Service>(
        &mut self,
        weights: &Receiver<S, [u8], WeightsHeader>,
    ) -> Result<Option<u64>, WeightsError> {
        let before = self.version();
        let mut failed = None;
        let mut published = None;
        weights.drain(|h, bytes| {
            if failed.is_some() || h.version <= self.version() {
                return;
            }
            match self.update(bytes) {
                Err(source) => {
                    failed = Some(WeightsError::Unusable {
                        version: h.version,
                        source,
                    })
                }
                Ok(()) if self.version() != h.version => {
                    failed = Some(WeightsError::VersionMismatch {
                        header: h.version,
                        checkpoint: self.version(),
                    })
                }
                Ok(()) => published = Some(h.published_ns),
            }
        })?;
        if let Some(e) = failed {
            return Err(e);
        }
        if let Some(ns) = published {
            self.broadcast_us = micros_since(ns);
        }
        Ok((self.version() != before).then(|| self.version()))
    }

    /// Takes one checkpoint (safetensors bytes).
    pub fn update(&mut self, bytes: &[u8]) -> Result<(), CheckpointError> {
        match self.policy.as_mut() {
            Some(p) => p.update_from_safetensors(bytes),
            None => {
                self.policy = Some(Policy::from_safetensors(bytes, self.env_id.as_deref())?);
                Ok(())
            }
        }
    }
}
