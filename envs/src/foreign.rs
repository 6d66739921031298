//! Envs that are not Rust: a Gymnasium env (`[env] gymnasium = "HalfCheetah-v5"`) or a
//! factory (`[env] factory = "package.module:function"`), hosted in Python. This crate
//! knows only their description ([`ForeignSource`]) and the [`Env`] the Python package's
//! native module makes of one: the module registers its maker with
//! [`register_foreign_maker`] when it loads, so every process that loads it (the package's
//! `imitate` command, `imitate.run`, and the role processes they start) can make them.
//! A process without it refuses such a config ([`EnvError::NoPython`]).

use std::path::PathBuf;
use std::sync::{Arc, OnceLock, RwLock};

use crate::{Env, EnvError, EnvSpec};

/// Where a foreign env comes from, as a config gives it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ForeignSource {
    /// The registry id the env is known by (the config's `env.id`: `gymnasium:ID` or
    /// `factory:MODULE:FUNCTION`).
    pub id: String,
    /// A Gymnasium id for `gymnasium.make`.
    pub gymnasium: Option<String>,
    /// `gymnasium.make`'s keyword arguments, as a JSON object (`{}` for none).
    pub kwargs_json: String,
    /// `package.module:function`, called with no arguments, returning a Gymnasium env.
    pub factory: Option<String>,
    /// The folder searched first for the factory's module (the config's folder).
    pub python_path: Option<PathBuf>,
    /// The `info` key that says an episode succeeded (default `is_success`).
    pub success_key: Option<String>,
    /// The `info` key holding the distance to the goal, with the success radius and the
    /// looser one: success is then [`crate::SuccessRule::FinalDistance`].
    pub distance: Option<(String, f32, f32)>,
}

/// A foreign env: its spec (read from its spaces once) and how to make another.
pub struct ForeignEnv {
    pub spec: EnvSpec,
    pub make: Box<dyn Fn() -> Result<Box<dyn Env>, EnvError> + Send + Sync>,
}

/// Makes the [`ForeignEnv`] a source describes (the Python package's native module).
pub type MakeForeign = fn(&ForeignSource) -> Result<ForeignEnv, EnvError>;

/// The ids `gymnasium.make` knows in this process's interpreter (the Python package's
/// native module), sorted.
pub type ListGymnasium = fn() -> Result<Vec<String>, EnvError>;

static MAKER: OnceLock<MakeForeign> = OnceLock::new();
static LISTER: OnceLock<ListGymnasium> = OnceLock::new();
static LOADED: RwLock<Vec<(ForeignSource, Arc<ForeignEnv>)>> = RwLock::new(Vec::new());

/// Lets this process make foreign envs (the first call wins).
pub fn register_foreign_maker(make: MakeForeign) {
    let _ = MAKER.set(make);
}

/// Whether this process can make foreign envs.
pub fn has_foreign_maker() -> bool {
    MAKER.get().is_some()
}

/// Lets this process list Gymnasium's registry (the first call wins).
pub fn register_gymnasium_lister(list: ListGymnasium) {
    let _ = LISTER.set(list);
}

/// Every id Gymnasium's registry holds in this process's interpreter; refused without
/// the Python package's native module.
pub fn gymnasium_ids() -> Result<Vec<String>, EnvError> {
    let list = LISTER
        .get()
        .ok_or_else(|| EnvError::NoPython("gymnasium".into()))?;
    list()
}

/// Whether `id` names a Python-hosted env (`gymnasium:ID` or `factory:M:F`, as a config's
/// `[env] gymnasium` or `factory` is known to every role, log and checkpoint).
pub fn is_foreign_id(id: &str) -> bool {
    id.starts_with("gymnasium:") || id.starts_with("factory:")
}

/// The source of a registered Gymnasium id with no keyword arguments, as a config's
/// `[env] gymnasium = "ID"` gives it.
pub fn gymnasium_source(name: &str) -> ForeignSource {
    ForeignSource {
        id: format!("gymnasium:{name}"),
        gymnasium: Some(name.to_owned()),
        kwargs_json: "{}".into(),
        ..ForeignSource::default()
    }
}

/// Makes the env `source` describes known to this process under its id (once: a second
/// call with the same source finds it), and returns its spec. Another source under the
/// same id (other kwargs, another factory folder: a later run of the same process)
/// replaces it; envs made from the old one keep running. (A process runs one run at a
/// time: the command line's calls are serialised.) Refused without a maker.
pub fn load_foreign(source: &ForeignSource) -> Result<EnvSpec, EnvError> {
    let id = source.id.clone();
    {
        let loaded = LOADED.read().unwrap_or_else(|p| p.into_inner());
        if let Some((_, env)) = loaded.iter().find(|(s, _)| s == source) {
            return Ok(env.spec.clone());
        }
    }
    let make = MAKER.get().ok_or_else(|| EnvError::NoPython(id.clone()))?;
    let env = make(source)?;
    if env.spec.id != id {
        return Err(EnvError::BadEntry {
            id,
            why: format!("its spec says id `{}`", env.spec.id),
        });
    }
    crate::check_spec(&env.spec)?;
    let spec = env.spec.clone();
    let mut loaded = LOADED.write().unwrap_or_else(|p| p.into_inner());
    loaded.retain(|(_, e)| e.spec.id != id);
    loaded.push((source.clone(), Arc::new(env)));
    Ok(spec)
}

/// The foreign env loaded under `id`, if any.
pub(crate) fn loaded(id: &str) -> Option<Arc<ForeignEnv>> {
    let loaded = LOADED.read().unwrap_or_else(|p| p.into_inner());
    loaded
        .iter()
        .find(|(_, e)| e.spec.id == id)
        .map(|(_, e)| e.clone())
}

/// The ids of the foreign envs loaded in this process.
pub(crate) fn loaded_ids() -> Vec<&'static str> {
    let loaded = LOADED.read().unwrap_or_else(|p| p.into_inner());
    loaded.iter().map(|(_, e)| e.spec.id).collect()
}
