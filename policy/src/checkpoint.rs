//! The checkpoint format: safetensors with JSON metadata under the key `imitate`.
//!
//! Tensors (all `F32`, readable from Python with `safetensors.numpy.load_file`):
//! `layers.{i}.weight` `[out, in]`, `layers.{i}.bias` `[out]` (MLP kinds), or
//! `heads.{d}.layers.{i}.*` (one head per action dimension, autoregressive), `log_std`
//! `[act_dim]` (Gaussian only), `obs_mean` and `obs_std` `[obs_dim]`, and `obs_clip` `[1]`
//! where the normaliser clips its outputs (PPO's running normalisation). Files are written to a
//! temporary name, fsynced and renamed, so a crash never leaves a torn checkpoint. The
//! metadata's field `crc32` holds the CRC-32 of every tensor (name and bytes, in name
//! order), checked when a checkpoint file is loaded: a flipped byte in the weights is an
//! error, not a policy (files written before it was recorded load unchecked).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use imitate_config::PolicyKind;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::meta::{FORMAT_VERSION, Normaliser, PolicyMeta};
use crate::mlp::{Dense, Policy};

const META_KEY: &str = "imitate";
/// The field of the metadata JSON that holds the tensors' CRC-32 (outside [`PolicyMeta`]:
/// it describes the file, not the policy).
const CRC_FIELD: &str = "crc32";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("cannot read checkpoint {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write checkpoint {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("not a valid safetensors file (truncated or corrupt?): {0}")]
    Corrupt(String),
    #[error("safetensors file has no `imitate` metadata: it was not written by imitate")]
    NoMetadata,
    #[error("checkpoint metadata is unreadable: {0}")]
    BadMetadata(String),
    #[error(
        "checkpoint format version {found} is not supported (this build reads {FORMAT_VERSION})"
    )]
    FormatVersion { found: u32 },
    #[error("checkpoint was made for env `{found}`, but this run uses env `{expected}`")]
    EnvMismatch { found: String, expected: String },
    #[error("checkpoint tensor `{name}` is missing")]
    MissingTensor { name: String },
    #[error(
        "checkpoint tensor `{name}` has shape {found:?} and dtype {dtype}, expected {expected:?} F32"
    )]
    TensorShape {
        name: String,
        found: Vec<usize>,
        expected: Vec<usize>,
        dtype: String,
    },
    #[error("checkpoint is a {found}, but this process holds a {expected}")]
    Architecture { found: String, expected: String },
    #[error("checkpoint tensor `{name}` holds non-finite values")]
    NonFinite { name: String },
    #[error(
        "checkpoint tensors have CRC-32 {found:08x}, but {recorded:08x} was recorded when it \
         was written: the file changed since (refused)"
    )]
    Checksum { found: u32, recorded: u32 },
}

/// CRC-32 over `(name, bytes)` tensors taken in name order.
pub(crate) fn tensors_crc<'a>(mut tensors: Vec<(&'a str, &'a [u8])>) -> u32 {
    tensors.sort_by_key(|t| t.0);
    let mut h = crc32fast::Hasher::new();
    for (name, bytes) in tensors {
        h.update(name.as_bytes());
        h.update(bytes);
    }
    h.finalize()
}

pub(crate) fn f32_bytes(xs: &[f32]) -> Vec<u8> {
    xs.iter().flat_map(|x| x.to_le_bytes()).collect()
}

impl Policy {
    /// The policy as safetensors bytes (what the learner broadcasts and saves).
    pub fn to_safetensors(&self) -> Vec<u8> {
        let mut named: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        let mut push_layers = |prefix: &str, layers: &[Dense]| {
            for (i, l) in layers.iter().enumerate() {
                named.push((
                    format!("{prefix}layers.{i}.weight"),
                    vec![l.outputs, l.inputs],
                    f32_bytes(&l.weight),
                ));
                named.push((
                    format!("{prefix}layers.{i}.bias"),
                    vec![l.outputs],
                    f32_bytes(&l.bias),
                ));
            }
        };
        push_layers("", &self.layers);
        for (h, head) in self.heads.iter().enumerate() {
            push_layers(&format!("heads.{h}."), head);
        }
        if self.meta.kind == PolicyKind::Gaussian {
            named.push((
                "log_std".into(),
                vec![self.meta.act_dim],
                f32_bytes(&self.log_std),
            ));
        }
        let d = self.meta.obs_dim;
        named.push(("obs_mean".into(), vec![d], f32_bytes(&self.normaliser.mean)));
        named.push(("obs_std".into(), vec![d], f32_bytes(&self.normaliser.std)));
        if let Some(c) = self.normaliser.clip {
            named.push(("obs_clip".into(), vec![1], f32_bytes(&[c])));
        }
        let views: Vec<(String, TensorView<'_>)> = named
            .iter()
            .map(|(n, s, b)| {
                // Shapes and byte lengths are built together above, so a view always fits.
                let view = TensorView::new(Dtype::F32, s.clone(), b)
                    .unwrap_or_else(|e| unreachable!("tensor view {n}: {e}"));
                (n.clone(), view)
            })
            .collect();
        // One metadata key: safetensors writes its metadata map in hash order, and the
        // bytes of a policy must depend on the policy only.
        let crc = tensors_crc(named.iter().map(|(n, _, b)| (n.as_str(), &b[..])).collect());
        let mut meta = serde_json::to_value(&self.meta).unwrap_or_default();
        if let Some(fields) = meta.as_object_mut() {
            fields.insert(CRC_FIELD.to_owned(), crc.into());
        }
        let info = HashMap::from([(META_KEY.to_owned(), meta.to_string())]);
        safetensors::serialize(views, Some(info))
            .unwrap_or_else(|e| unreachable!("serialising a well-formed tensor set: {e}"))
    }

    /// Reads a policy from safetensors bytes; `expected_env` refuses a checkpoint made for
    /// another env.
    pub fn from_safetensors(
        bytes: &[u8],
        expected_env: Option<&str>,
    ) -> Result<Self, CheckpointError> {
        let meta = read_meta(bytes)?;
        if let Some(env) = expected_env
            && env != meta.env_id
        {
            return Err(CheckpointError::EnvMismatch {
                found: meta.env_id,
                expected: env.to_owned(),
            });
        }
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| CheckpointError::Corrupt(e.to_string()))?;
        let get = |name: &str, shape: &[usize]| read_f32(&st, name, shape);
        let (layers, heads) = match meta.kind {
            PolicyKind::Autoregressive => {
                if meta.bins < 2 {
                    return Err(CheckpointError::BadMetadata(format!(
                        "autoregressive checkpoint with {} bins",
                        meta.bins
                    )));
                }
                let heads = (0..meta.act_dim)
                    .map(|h| read_layers(&st, &format!("heads.{h}."), &meta.head_dims(h)))
                    .collect::<Result<Vec<_>, _>>()?;
                (Vec::new(), heads)
            }
            PolicyKind::Diffusion => {
                if meta.diffusion.is_none() {
                    return Err(CheckpointError::BadMetadata(
                        "diffusion checkpoint without its horizons".into(),
                    ));
                }
                (read_layers(&st, "", &meta.diffusion_dims())?, Vec::new())
            }
            _ => (read_layers(&st, "", &meta.layer_dims())?, Vec::new()),
        };
        let log_std = match meta.kind {
            PolicyKind::Gaussian => get("log_std", &[meta.act_dim])?,
            PolicyKind::Deterministic | PolicyKind::Autoregressive | PolicyKind::Diffusion => {
                Vec::new()
            }
        };
        let normaliser = read_normaliser(&st, meta.obs_dim)?;
        Ok(Policy::from_parts(meta, normaliser, layers, heads, log_std))
    }

    /// Takes the weights of a checkpoint with this policy's architecture into this policy's
    /// own weight buffers (none is reallocated: what an actor does on every update). Every
    /// tensor is checked before any is copied, so a bad checkpoint changes nothing.
    pub fn update_from_safetensors(&mut self, bytes: &[u8]) -> Result<(), CheckpointError> {
        // The header is parsed once (an actor does this for every version it takes).
        let (header_len, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| CheckpointError::Corrupt(e.to_string()))?;
        let meta = meta_of(&header)?;
        self.check_update(&meta, &header)?;
        let mut clip = self.normaliser.clip.map(|c| vec![c]);
        // `read_metadata` checked that the offsets tile the data section exactly.
        let data = &bytes[8 + header_len..];
        let mut targets = self.weight_targets(clip.as_mut());
        let mut views = Vec::with_capacity(targets.len());
        for (name, dst) in &targets {
            let t = header
                .info(name)
                .ok_or_else(|| CheckpointError::MissingTensor { name: name.clone() })?;
            let (start, end) = t.data_offsets;
            let bytes = &data[start..end];
            if t.dtype != Dtype::F32 || bytes.len() != dst.len() * 4 {
                return Err(CheckpointError::TensorShape {
                    name: name.clone(),
                    found: t.shape.clone(),
                    expected: vec![dst.len()],
                    dtype: format!("{:?}", t.dtype),
                });
            }
            if !all_finite_le(bytes) {
                return Err(CheckpointError::NonFinite { name: name.clone() });
            }
            views.push(bytes);
        }
        for ((_, dst), bytes) in targets.iter_mut().zip(&views) {
            copy_le(dst, bytes);
        }
        drop(targets);
        if let Some(c) = clip {
            self.normaliser.clip = Some(c[0]);
        }
        self.weights_changed();
        self.meta = meta;
        Ok(())
    }

    /// Refuses an update whose checkpoint has another architecture than this policy's, or
    /// a normaliser with or without a clip where this one has none or one.
    fn check_update(
        &self,
        meta: &PolicyMeta,
        header: &safetensors::tensor::Metadata,
    ) -> Result<(), CheckpointError> {
        let same = |a: &PolicyMeta, b: &PolicyMeta| {
            (
                &a.env_id,
                a.obs_dim,
                a.act_dim,
                a.kind,
                &a.hidden,
                a.activation,
                a.bins,
                a.diffusion,
            ) == (
                &b.env_id,
                b.obs_dim,
                b.act_dim,
                b.kind,
                &b.hidden,
                b.activation,
                b.bins,
                b.diffusion,
            )
        };
        if !same(meta, &self.meta) {
            return Err(CheckpointError::Architecture {
                found: meta.describe(),
                expected: self.meta.describe(),
            });
        }
        // A clip is part of the normaliser: a version that adds or drops one is another
        // policy's input, not new weights.
        if header.info("obs_clip").is_some() != self.normaliser.clip.is_some() {
            let clip = |c: bool| if c { "clipped" } else { "unclipped" };
            return Err(CheckpointError::Architecture {
                found: format!(
                    "{} ({} observations)",
                    meta.describe(),
                    clip(header.info("obs_clip").is_some())
                ),
                expected: format!(
                    "{} ({} observations)",
                    self.meta.describe(),
                    clip(self.normaliser.clip.is_some())
                ),
            });
        }
        Ok(())
    }

    /// Every weight buffer of this policy (and `clip`, the normaliser's clip as a
    /// tensor) with the name of its tensor in a checkpoint.
    fn weight_targets<'a>(
        &'a mut self,
        clip: Option<&'a mut Vec<f32>>,
    ) -> Vec<(String, &'a mut Vec<f32>)> {
        let mut targets: Vec<(String, &mut Vec<f32>)> = Vec::new();
        for (i, l) in self.layers.iter_mut().enumerate() {
            targets.push((format!("layers.{i}.weight"), &mut l.weight));
            targets.push((format!("layers.{i}.bias"), &mut l.bias));
        }
        for (h, head) in self.heads.iter_mut().enumerate() {
            for (i, l) in head.iter_mut().enumerate() {
                targets.push((format!("heads.{h}.layers.{i}.weight"), &mut l.weight));
                targets.push((format!("heads.{h}.layers.{i}.bias"), &mut l.bias));
            }
        }
        if !self.log_std.is_empty() {
            targets.push(("log_std".into(), &mut self.log_std));
        }
        targets.push(("obs_mean".into(), &mut self.normaliser.mean));
        targets.push(("obs_std".into(), &mut self.normaliser.std));
        if let Some(c) = clip {
            targets.push(("obs_clip".into(), c));
        }
        targets
    }

    /// Reads a checkpoint file, checking its tensors against the CRC-32 recorded in it.
    pub fn load(path: &Path, expected_env: Option<&str>) -> Result<Self, CheckpointError> {
        let bytes = std::fs::read(path).map_err(|source| CheckpointError::Read {
            path: path.to_owned(),
            source,
        })?;
        verify_crc(&bytes)?;
        Self::from_safetensors(&bytes, expected_env)
    }

    /// Writes the checkpoint atomically (temporary file, fsync, rename).
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        imitate_durable::write_atomically(path, &self.to_safetensors()).map_err(|source| {
            CheckpointError::Write {
                path: path.to_owned(),
                source,
            }
        })
    }
}

/// Checks the tensors of checkpoint `bytes` against their recorded CRC-32 (if any).
fn verify_crc(bytes: &[u8]) -> Result<(), CheckpointError> {
    let st =
        SafeTensors::deserialize(bytes).map_err(|e| CheckpointError::Corrupt(e.to_string()))?;
    let (_, header) =
        SafeTensors::read_metadata(bytes).map_err(|e| CheckpointError::Corrupt(e.to_string()))?;
    let (_, fields) = meta_json(&header)?;
    let Some(value) = fields.get(CRC_FIELD) else {
        return Ok(());
    };
    let recorded = value
        .as_u64()
        .and_then(|v| u32::try_from(v).ok())
        .ok_or_else(|| CheckpointError::BadMetadata(format!("{CRC_FIELD} is {value}")))?;
    let found = tensors_crc(
        st.tensors()
            .iter()
            .map(|(n, t)| (n.as_str(), t.data()))
            .collect(),
    );
    if found == recorded {
        Ok(())
    } else {
        Err(CheckpointError::Checksum { found, recorded })
    }
}

/// Reads only the metadata of a checkpoint.
pub fn read_meta(bytes: &[u8]) -> Result<PolicyMeta, CheckpointError> {
    let (_, header) =
        SafeTensors::read_metadata(bytes).map_err(|e| CheckpointError::Corrupt(e.to_string()))?;
    read_meta_of(&header)
}

/// The metadata of an already parsed header: parsed straight into a [`PolicyMeta`] when it
/// is one of this format version (the common case), else through [`read_meta_of`], which
/// names what is wrong.
fn meta_of(header: &safetensors::tensor::Metadata) -> Result<PolicyMeta, CheckpointError> {
    let fast = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .and_then(|json| serde_json::from_str::<PolicyMeta>(json).ok())
        .filter(|m| m.format_version == FORMAT_VERSION);
    match fast {
        Some(meta) => {
            meta.validate().map_err(CheckpointError::BadMetadata)?;
            Ok(meta)
        }
        None => read_meta_of(header),
    }
}

/// The `imitate` metadata of a header: its text and its parsed JSON.
fn meta_json(
    header: &safetensors::tensor::Metadata,
) -> Result<(&str, serde_json::Value), CheckpointError> {
    let json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or(CheckpointError::NoMetadata)?;
    let value =
        serde_json::from_str(json).map_err(|e| CheckpointError::BadMetadata(e.to_string()))?;
    Ok((json, value))
}

fn read_meta_of(header: &safetensors::tensor::Metadata) -> Result<PolicyMeta, CheckpointError> {
    let (json, version) = meta_json(header)?;
    let found = version
        .get("format_version")
        .and_then(|v| v.as_u64())
        .unwrap_or(0) as u32;
    if found != FORMAT_VERSION {
        return Err(CheckpointError::FormatVersion { found });
    }
    let meta: PolicyMeta =
        serde_json::from_str(json).map_err(|e| CheckpointError::BadMetadata(e.to_string()))?;
    meta.validate().map_err(CheckpointError::BadMetadata)?;
    Ok(meta)
}

/// Whether every little-endian f32 in `bytes` is finite: a branch-free pass (no early
/// exit, so it vectorises), on the process's kernel's vectors (16 lanes on AVX-512, 8 on
/// AVX2). An actor runs it over every tensor of every weight update.
fn all_finite_le(bytes: &[u8]) -> bool {
    use crate::kernel::Kernel;
    match crate::kernel::kernel() {
        // SAFETY (both): a kernel is only ever one its CPU can run.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { all_finite_le_avx512(bytes) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => unsafe { all_finite_le_avx2(bytes) },
        _ => all_finite_le_portable(bytes),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn all_finite_le_avx512(bytes: &[u8]) -> bool {
    all_finite_le_portable(bytes)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn all_finite_le_avx2(bytes: &[u8]) -> bool {
    all_finite_le_portable(bytes)
}

#[inline(always)]
fn all_finite_le_portable(bytes: &[u8]) -> bool {
    // An f32 is not finite exactly when its exponent bits are all ones.
    const EXP: u32 = 0x7f80_0000;
    let bad = bytes.chunks_exact(4).fold(0u32, |acc, c| {
        let bits = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        acc | ((bits & EXP) == EXP) as u32
    });
    bad == 0
}

/// Copies little-endian f32 `bytes` into `dst` (as many as both hold).
fn copy_le(dst: &mut [f32], bytes: &[u8]) {
    let n = dst.len().min(bytes.len() / 4);
    #[cfg(target_endian = "little")]
    {
        // SAFETY: `n` f32s fit both buffers; the byte layout of a little-endian f32 is its
        // in-memory layout here, and the buffers do not overlap (a & and a &mut).
        unsafe {
            std::ptr::copy_nonoverlapping(bytes.as_ptr(), dst.as_mut_ptr().cast::<u8>(), n * 4)
        };
    }
    #[cfg(not(target_endian = "little"))]
    for (d, c) in dst[..n].iter_mut().zip(bytes.chunks_exact(4)) {
        *d = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
    }
}

/// The f32 tensor `name` of `st`, which must have `shape` and finite values.
fn read_f32(st: &SafeTensors, name: &str, shape: &[usize]) -> Result<Vec<f32>, CheckpointError> {
    let t = st
        .tensor(name)
        .map_err(|_| CheckpointError::MissingTensor {
            name: name.to_owned(),
        })?;
    if t.dtype() != Dtype::F32 || t.shape() != shape {
        return Err(CheckpointError::TensorShape {
            name: name.to_owned(),
            found: t.shape().to_vec(),
            expected: shape.to_vec(),
            dtype: format!("{:?}", t.dtype()),
        });
    }
    let xs: Vec<f32> = t
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    if !xs.iter().all(|x| x.is_finite()) {
        return Err(CheckpointError::NonFinite {
            name: name.to_owned(),
        });
    }
    Ok(xs)
}

/// The dense layers `PREFIXlayers.i.{weight,bias}` of `st` for layer widths `dims`.
fn read_layers(
    st: &SafeTensors,
    prefix: &str,
    dims: &[usize],
) -> Result<Vec<Dense>, CheckpointError> {
    dims.windows(2)
        .enumerate()
        .map(|(i, w)| {
            Ok(Dense {
                weight: read_f32(st, &format!("{prefix}layers.{i}.weight"), &[w[1], w[0]])?,
                bias: read_f32(st, &format!("{prefix}layers.{i}.bias"), &[w[1]])?,
                inputs: w[0],
                outputs: w[1],
            })
        })
        .collect()
}

/// The observation normaliser of `st` (`obs_mean`, `obs_std`, `obs_clip` if there):
/// positive deviations, a positive clip.
fn read_normaliser(st: &SafeTensors, obs_dim: usize) -> Result<Normaliser, CheckpointError> {
    let clip = match st.tensor("obs_clip") {
        Err(_) => None,
        Ok(_) => Some(read_f32(st, "obs_clip", &[1])?[0]),
    };
    let normaliser = Normaliser {
        mean: read_f32(st, "obs_mean", &[obs_dim])?,
        std: read_f32(st, "obs_std", &[obs_dim])?,
        clip,
    };
    if normaliser.std.iter().any(|&s| s <= 0.0) {
        return Err(CheckpointError::NonFinite {
            name: "obs_std".into(),
        });
    }
    if normaliser.clip.is_some_and(|c| c <= 0.0) {
        return Err(CheckpointError::NonFinite {
            name: "obs_clip".into(),
        });
    }
    Ok(normaliser)
}

#[cfg(test)]
mod tests {
    #[test]
    fn non_finite_values_are_found_anywhere_and_finite_ones_copy_exactly() {
        let xs: Vec<f32> = (0..1000).map(|i| i as f32 * 0.37 - 100.0).collect();
        let bytes: Vec<u8> = xs.iter().flat_map(|v| v.to_le_bytes()).collect();
        assert!(super::all_finite_le(&bytes));
        let mut back = vec![0.0f32; 1000];
        super::copy_le(&mut back, &bytes);
        assert_eq!(back, xs);
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for at in [0, 17, 999] {
                let mut b = bytes.clone();
                b[at * 4..at * 4 + 4].copy_from_slice(&bad.to_le_bytes());
                assert!(!super::all_finite_le(&b), "{bad} at {at}");
            }
        }
    }
}
