//! The schema every service of a run carries as iceoryx2 attributes.

use iceoryx2::prelude::*;

use crate::PROTOCOL_VERSION;

/// What both ends of a service must agree on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Schema {
    pub env_id: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Policy family and architecture, e.g. `gaussian 64x64 tanh`.
    pub policy: String,
}

impl Schema {
    /// Attribute key/value pairs, protocol version first.
    pub fn pairs(&self) -> Vec<(&'static str, String)> {
        vec![
            ("imitate.protocol", PROTOCOL_VERSION.to_string()),
            ("imitate.env", self.env_id.clone()),
            ("imitate.obs_dim", self.obs_dim.to_string()),
            ("imitate.act_dim", self.act_dim.to_string()),
            ("imitate.policy", self.policy.clone()),
        ]
    }

    pub fn verifier(&self) -> Result<AttributeVerifier, String> {
        let mut v = AttributeVerifier::new();
        for (k, val) in self.pairs() {
            let key = k
                .try_into()
                .map_err(|e| format!("attribute key {k}: {e:?}"))?;
            let value = val
                .as_str()
                .try_into()
                .map_err(|e| format!("attribute {k} = {val}: {e:?}"))?;
            v = v
                .require(&key, &value)
                .map_err(|e| format!("attribute {k}: {e:?}"))?;
        }
        Ok(v)
    }

    /// One line: `protocol=1 env=reacher obs_dim=10 act_dim=2 policy=...`.
    pub fn describe_pairs(pairs: &[(String, String)]) -> String {
        pairs
            .iter()
            .map(|(k, v)| format!("{}={v}", k.trim_start_matches("imitate.")))
            .collect::<Vec<_>>()
            .join(" ")
    }

    pub fn describe(&self) -> String {
        let pairs: Vec<(String, String)> = self
            .pairs()
            .into_iter()
            .map(|(k, v)| (k.to_owned(), v))
            .collect();
        Self::describe_pairs(&pairs)
    }

    /// The keys on which `found` differs from this schema.
    pub fn differences(&self, found: &[(String, String)]) -> Vec<String> {
        self.pairs()
            .into_iter()
            .filter(|(k, v)| !found.iter().any(|(fk, fv)| fk == k && fv == v))
            .map(|(k, _)| k.trim_start_matches("imitate.").to_owned())
            .collect()
    }
}
