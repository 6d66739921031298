//! `expert.kind = "python"`: a Python function as a run's expert (and `"sb3"`: the
//! function `imitate._sb3` makes of a Stable-Baselines3 model). This module registers
//! its maker with `imitate_expert` when it loads, so every process that loads it (the
//! `imitate` command of the package, `imitate.run`, and the role processes they start,
//! which load this module too) labels with the function; the plain binary refuses such a
//! config before anything starts (`ExpertError::NoPython`).
//!
//! The function takes a float32 array `[n, obs_dim]` and returns `[n, act_dim]` (any
//! array-like numpy turns into one). The labeller calls it once per batch, an actor
//! executing the expert (beta mixing) once per step and slot. An exception, a wrong shape
//! or a non-finite action is an error naming the function, which stops the role.

use std::path::Path;

use imitate_config::{Config, ExpertKind};
use imitate_expert::{ExpertError, Oracle};
use pyo3::buffer::PyBuffer;
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

/// A loaded `module:function` and the dimensions it must map between.
struct PyExpert {
    /// `expert.callable M:F` or `expert.checkpoint PATH (Stable-Baselines3 SAC)`, for
    /// messages.
    name: String,
    function: Py<PyAny>,
    obs_dim: usize,
    act_dim: usize,
}

/// The expert of a config with `expert.kind = "python"` (its function imported from
/// `expert.python_path` first, and checked to be callable) or `"sb3"` (the function
/// `imitate._sb3.load` makes of the model).
pub(crate) fn make(config: &Config) -> Result<Box<dyn Oracle>, ExpertError> {
    let spec = imitate_envs::spec(&config.env.id)?;
    let (name, function) = if config.expert.kind == ExpertKind::Sb3 {
        sb3(config)?
    } else {
        let callable = config.expert.callable.clone().ok_or_else(|| {
            ExpertError::Python("expert.kind = \"python\" needs expert.callable".into())
        })?;
        let name = format!("expert.callable {callable}");
        let function = Python::attach(|py| {
            import_callable(py, &callable, config.expert.python_path.as_deref())
        })
        .map_err(|e| ExpertError::Python(format!("{name}: {e}")))?;
        (name, function)
    };
    Ok(Box::new(PyExpert {
        name,
        function,
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
    }))
}

/// A Stable-Baselines3 model's expert function (`imitate._sb3.load`), named for messages
/// by its checkpoint and algorithm.
fn sb3(config: &Config) -> Result<(String, Py<PyAny>), ExpertError> {
    let checkpoint = config.expert.checkpoint.as_deref().ok_or_else(|| {
        ExpertError::Python("expert.kind = \"sb3\" needs expert.checkpoint".into())
    })?;
    let label = format!("expert.checkpoint {}", checkpoint.display());
    Python::attach(|py| -> PyResult<(String, Py<PyAny>)> {
        let vecnormalize = config.expert.vecnormalize.as_deref();
        let function = py
            .import("imitate._sb3")?
            .call_method1("load", (checkpoint, vecnormalize))?;
        let algorithm: String = function.getattr("algorithm")?.extract()?;
        Ok((
            format!("{label} (Stable-Baselines3 {algorithm})"),
            function.unbind(),
        ))
    })
    .map_err(|e| ExpertError::Python(format!("{label}: {e}")))
}

/// Imports `module` of `module:attr.path` (with `folder` first on `sys.path`), follows
/// the attribute path and checks that it is callable (a function, a class, an object
/// with `__call__`).
pub(crate) fn import_callable(
    py: Python<'_>,
    callable: &str,
    folder: Option<&Path>,
) -> PyResult<Py<PyAny>> {
    let (module, attrs) = callable
        .split_once(':')
        .ok_or_else(|| PyTypeError::new_err("not `module:function`"))?;
    if let Some(dir) = folder {
        let path = py.import("sys")?.getattr("path")?.cast_into::<PyList>()?;
        let dir = dir.to_string_lossy();
        if !path.contains(&*dir)? {
            path.insert(0, &*dir)?;
        }
    }
    let mut object = py
        .import("importlib")?
        .call_method1("import_module", (module,))?;
    for attr in attrs.split('.') {
        object = object.getattr(attr)?;
    }
    if !object.is_callable() {
        return Err(PyTypeError::new_err(format!(
            "`{attrs}` in {module} is a {}, not a function",
            object.get_type().name()?
        )));
    }
    Ok(object.unbind())
}

impl PyExpert {
    /// `function(obs[n, obs_dim])` into `actions` (`n * act_dim`), every check on the way.
    fn call(&self, obs: &[f32], actions: &mut [f32]) -> Result<(), ExpertError> {
        let n = obs.len() / self.obs_dim.max(1);
        Python::attach(|py| self.call_in(py, obs, n, actions))
            .map_err(|e| ExpertError::Python(format!("{}: {e}", self.name)))
    }

    fn call_in(
        &self,
        py: Python<'_>,
        obs: &[f32],
        n: usize,
        actions: &mut [f32],
    ) -> Result<(), String> {
        let np = py
            .import("numpy")
            .map_err(|e| format!("needs numpy ({e})"))?;
        let returned = self
            .invoke(py, &np, obs, n)
            .map_err(|e| format!("raised {e}"))?;
        let (shape, array) = as_f32(py, &np, &returned)
            .map_err(|e| format!("returned what is not an array of numbers ({e})"))?;
        if shape != [n, self.act_dim] {
            return Err(format!(
                "returned shape {shape:?} for observations of shape [{n}, {}]; it must return \
                 [{n}, {}] (one action of the env's {} dimensions per row)",
                self.obs_dim, self.act_dim, self.act_dim
            ));
        }
        PyBuffer::<f32>::get(&array)
            .and_then(|b| b.copy_to_slice(py, actions))
            .map_err(|e| e.to_string())?;
        match actions.iter().position(|a| !a.is_finite()) {
            Some(i) => Err(format!(
                "returned a non-finite action ({}) for row {} of {n}",
                actions[i],
                i / self.act_dim.max(1)
            )),
            None => Ok(()),
        }
    }

    /// The function called on a float32 array `[n, obs_dim]` of its own (writable).
    fn invoke<'py>(
        &self,
        py: Python<'py>,
        np: &Bound<'py, PyModule>,
        obs: &[f32],
        n: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let input = np.call_method1("empty", ((n, self.obs_dim), "float32"))?;
        PyBuffer::<f32>::get(&input)?.copy_from_slice(py, obs)?;
        self.function.bind(py).call1((input,))
    }
}

/// `value` as a C-contiguous float32 array, and its shape.
fn as_f32<'py>(
    py: Python<'py>,
    np: &Bound<'py, PyModule>,
    value: &Bound<'py, PyAny>,
) -> PyResult<(Vec<usize>, Bound<'py, PyAny>)> {
    let kwargs = PyDict::new(py);
    kwargs.set_item("dtype", "float32")?;
    let array = np.call_method("ascontiguousarray", (value,), Some(&kwargs))?;
    let shape: Vec<usize> = array.getattr("shape")?.extract()?;
    Ok((shape, array))
}

impl Oracle for PyExpert {
    /// Every caller of a run uses the fallible [`Oracle::try_act`]; here a failure is
    /// printed and the action made NaN, which the env refuses.
    fn act(&self, obs: &[f32], episode: u64, action: &mut [f32]) {
        if let Err(e) = self.try_act(obs, episode, action) {
            eprintln!("{e}");
            action.fill(f32::NAN);
        }
    }

    fn act_batch(&self, obs: &[f32], episodes: &[u64], actions: &mut [f32]) {
        if let Err(e) = self.try_act_batch(obs, episodes, actions) {
            eprintln!("{e}");
            actions.fill(f32::NAN);
        }
    }

    fn try_act(&self, obs: &[f32], _episode: u64, action: &mut [f32]) -> Result<(), ExpertError> {
        self.call(obs, action)
    }

    fn try_act_batch(
        &self,
        obs: &[f32],
        _episodes: &[u64],
        actions: &mut [f32],
    ) -> Result<(), ExpertError> {
        self.call(obs, actions)
    }
}
