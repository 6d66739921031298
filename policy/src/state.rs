//! The trainer's whole state between rounds (native backends): every network's
//! parameters and Adam moments, Adam's step count, the EMA of a diffusion policy, the
//! minibatch RNG's position and named f64 statistics (PPO: the running observation
//! moments and the reward scaler's). A learner that resumes from it trains exactly as if it had
//! never stopped, so a restarted run's later rounds collect the same data.
//!
//! It is a safetensors file (`net.{i}.params`, `net.{i}.m`, `net.{i}.v`, `ema`, and an F64
//! tensor `extra.{name}` per statistic) whose
//! metadata key `imitate-trainer-state` holds the round, the policy architecture, the step
//! counts, the RNG position and the CRC-32 of the tensors (checked on load).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::checkpoint::{CheckpointError, f32_bytes, tensors_crc as crc};

const KEY: &str = "imitate-trainer-state";
/// The name prefix of an f64 statistic's tensor.
const EXTRA: &str = "extra.";

/// One native network's parameters, Adam moments and step count.
#[derive(Debug, Clone, PartialEq)]
pub struct NetState {
    pub params: Vec<f32>,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    pub t: i32,
}

/// See the module docs.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainerState {
    /// The round whose training produced it.
    pub round: u32,
    /// [`crate::PolicyMeta::architecture`] of the trainer.
    pub architecture: String,
    pub nets: Vec<NetState>,
    pub ema: Option<Vec<f32>>,
    pub rng_seed: [u8; 32],
    pub rng_stream: u64,
    pub rng_word_pos: u128,
    /// Named statistics in f64, exactly as their owner keeps them (e.g. `ppo.running`,
    /// `ppo.rewards`): stored bit for bit, so a resumed run goes on with the same sums.
    pub extras: BTreeMap<String, Vec<f64>>,
}

impl TrainerState {
    /// The minibatch RNG's position, to store with the rest.
    pub(crate) fn rng_of(rng: &rand_chacha::ChaCha8Rng) -> ([u8; 32], u64, u128) {
        (rng.get_seed(), rng.get_stream(), rng.get_word_pos())
    }

    /// The minibatch RNG where it was saved.
    pub(crate) fn rng(&self) -> rand_chacha::ChaCha8Rng {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::from_seed(self.rng_seed);
        rng.set_stream(self.rng_stream);
        rng.set_word_pos(self.rng_word_pos);
        rng
    }

    pub fn to_safetensors(&self) -> Vec<u8> {
        let mut named: Vec<(String, Vec<u8>)> = Vec::new();
        for (i, n) in self.nets.iter().enumerate() {
            named.push((format!("net.{i}.params"), f32_bytes(&n.params)));
            named.push((format!("net.{i}.m"), f32_bytes(&n.m)));
            named.push((format!("net.{i}.v"), f32_bytes(&n.v)));
        }
        if let Some(e) = &self.ema {
            named.push(("ema".into(), f32_bytes(e)));
        }
        let f32s = named.len();
        for (name, xs) in &self.extras {
            let bytes = xs.iter().flat_map(|x| x.to_le_bytes()).collect();
            named.push((format!("{EXTRA}{name}"), bytes));
        }
        let sum = crc(named.iter().map(|(n, b)| (n.as_str(), &b[..])).collect());
        let meta = serde_json::json!({
            "round": self.round,
            "architecture": self.architecture,
            "t": self.nets.iter().map(|n| n.t).collect::<Vec<_>>(),
            "rng_seed": self.rng_seed.iter().map(|b| format!("{b:02x}")).collect::<String>(),
            "rng_stream": self.rng_stream.to_string(),
            "rng_word_pos": self.rng_word_pos.to_string(),
            "crc32": sum,
        });
        let views: Vec<(String, TensorView<'_>)> = named
            .iter()
            .enumerate()
            .map(|(i, (n, b))| {
                let (dtype, width) = if i < f32s {
                    (Dtype::F32, 4)
                } else {
                    (Dtype::F64, 8)
                };
                let view = TensorView::new(dtype, vec![b.len() / width], b)
                    .unwrap_or_else(|e| unreachable!("tensor view {n}: {e}"));
                (n.clone(), view)
            })
            .collect();
        let info = HashMap::from([(KEY.to_owned(), meta.to_string())]);
        safetensors::serialize(views, Some(info))
            .unwrap_or_else(|e| unreachable!("serialising a well-formed tensor set: {e}"))
    }

    pub fn from_safetensors(bytes: &[u8]) -> Result<Self, CheckpointError> {
        let corrupt = |e: String| CheckpointError::Corrupt(e);
        let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(e.to_string()))?;
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(e.to_string()))?;
        let text = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(KEY))
            .ok_or(CheckpointError::NoMetadata)?;
        let bad = |what: &str| CheckpointError::BadMetadata(format!("trainer state: {what}"));
        let meta: serde_json::Value =
            serde_json::from_str(text).map_err(|e| bad(&e.to_string()))?;
        let found = crc(st
            .tensors()
            .iter()
            .map(|(n, t)| (n.as_str(), t.data()))
            .collect());
        let recorded = meta["crc32"].as_u64().ok_or_else(|| bad("crc32"))? as u32;
        if found != recorded {
            return Err(CheckpointError::Checksum { found, recorded });
        }
        let tensor = |name: &str| -> Result<Vec<f32>, CheckpointError> {
            let t = st
                .tensor(name)
                .map_err(|_| CheckpointError::MissingTensor { name: name.into() })?;
            Ok(t.data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect())
        };
        let ts = meta["t"].as_array().ok_or_else(|| bad("t"))?;
        let mut nets = Vec::new();
        for (i, t) in ts.iter().enumerate() {
            nets.push(NetState {
                params: tensor(&format!("net.{i}.params"))?,
                m: tensor(&format!("net.{i}.m"))?,
                v: tensor(&format!("net.{i}.v"))?,
                t: t.as_i64().ok_or_else(|| bad("t"))? as i32,
            });
        }
        let ema = if st.names().contains(&"ema") {
            Some(tensor("ema")?)
        } else {
            None
        };
        let extras = read_extras(&st)?;
        let rng_seed = read_seed(&meta["rng_seed"]).ok_or_else(|| bad("rng_seed"))?;
        let number = |k: &str| meta[k].as_str().ok_or_else(|| bad(k));
        Ok(Self {
            round: meta["round"].as_u64().ok_or_else(|| bad("round"))? as u32,
            architecture: meta["architecture"]
                .as_str()
                .ok_or_else(|| bad("architecture"))?
                .to_owned(),
            nets,
            ema,
            rng_seed,
            rng_stream: number("rng_stream")?
                .parse()
                .map_err(|_| bad("rng_stream"))?,
            rng_word_pos: number("rng_word_pos")?
                .parse()
                .map_err(|_| bad("rng_word_pos"))?,
            extras,
        })
    }

    pub fn load(path: &Path) -> Result<Self, CheckpointError> {
        let bytes = std::fs::read(path).map_err(|source| CheckpointError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_safetensors(&bytes)
    }

    /// Writes it atomically (temporary file, fsync, rename).
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        imitate_durable::write_atomically(path, &self.to_safetensors()).map_err(|source| {
            CheckpointError::Write {
                path: path.to_owned(),
                source,
            }
        })
    }
}

/// The `extra.*` tensors of a trainer state (F64), by their names without the prefix.
fn read_extras(st: &SafeTensors) -> Result<BTreeMap<String, Vec<f64>>, CheckpointError> {
    let mut extras = BTreeMap::new();
    for (name, t) in st.tensors() {
        let Some(key) = name.strip_prefix(EXTRA) else {
            continue;
        };
        if t.dtype() != Dtype::F64 {
            return Err(CheckpointError::BadMetadata(format!(
                "trainer state: {name} is {:?}, not F64",
                t.dtype()
            )));
        }
        let xs = t.data().chunks_exact(8);
        let xs = xs.map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])));
        extras.insert(key.to_owned(), xs.collect());
    }
    Ok(extras)
}

/// The RNG seed, 32 bytes written as 64 hex digits.
fn read_seed(hex: &serde_json::Value) -> Option<[u8; 32]> {
    let hex = hex.as_str()?;
    if hex.len() != 64 {
        return None;
    }
    let mut seed = [0u8; 32];
    for (i, b) in seed.iter_mut().enumerate() {
        *b = u8::from_str_radix(hex.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    Some(seed)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> TrainerState {
        TrainerState {
            round: 4,
            architecture: "gaussian 3->[2]->1".into(),
            nets: vec![NetState {
                params: vec![0.5, -1.0, 2.0],
                m: vec![0.1, 0.2, 0.3],
                v: vec![1e-3, 2e-3, 3e-3],
                t: 77,
            }],
            ema: Some(vec![0.25, 0.5, 0.75]),
            rng_seed: [9; 32],
            rng_stream: 3,
            rng_word_pos: 1 << 70,
            extras: BTreeMap::from([
                ("ppo.rewards".into(), vec![3.0, 0.1 + 0.2, -1e-300]),
                ("ppo.running".into(), vec![f64::MAX, 7.5]),
            ]),
        }
    }

    #[test]
    fn a_state_reads_back_exactly_and_a_changed_byte_is_refused() {
        let s = state();
        let bytes = s.to_safetensors();
        assert_eq!(TrainerState::from_safetensors(&bytes).unwrap(), s);
        let mut bad = bytes.clone();
        let last = bad.len() - 1;
        bad[last] ^= 1;
        assert!(matches!(
            TrainerState::from_safetensors(&bad),
            Err(CheckpointError::Checksum { .. })
        ));
    }
}
