//! Gymnasium envs in imitate's roles (`[env] gymnasium = "HalfCheetah-v5"` or `[env]
//! factory = "package.module:function"`): this module registers its maker with
//! `imitate_envs` when the native module loads, so every process that loads it makes them
//! and steps them through the same `Env` trait as a rapier env (the same rollouts,
//! claims, rows, accounting and evaluation).
//!
//! The spaces must be 1-D `Box` spaces (float32 on the wire) with finite action bounds;
//! anything else (`Discrete`, `Dict`, images) is refused when the env is first made,
//! naming the space. `reset(seed=...)` gets the episode's seed, so with a deterministic
//! env the data depend on the run's seed only. `terminated`/`truncated` are the env's;
//! success is `info[success_key]` (default `is_success`) where the env gives it; an env
//! whose info has no `is_success` (and no `success_key` set) reports returns only; with
//! `distance_key`, success is `info[distance_key]` at the last step within the radius. An
//! exception in `reset` or `step` is an error naming the env and the exception (the
//! traceback's last line).

use imitate_envs::{
    BlockedReport, Env, EnvError, EnvSpec, ForeignEnv, ForeignSource, Scene, StepInfo, StepOutcome,
    SuccessRule,
};
use pyo3::buffer::PyBuffer;
use pyo3::exceptions::PyTypeError;
use pyo3::intern;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString, PyTuple};

/// One Gymnasium env object and what a step needs to read from it.
struct PyEnv {
    spec: EnvSpec,
    env: Py<PyAny>,
    /// `info`'s success key, made a Python string once.
    success_key: Py<PyString>,
    /// `[env] distance_key`: success is this info number within the spec's radius.
    distance_key: Option<String>,
    /// The clipped action of a step, reused (no allocation per step on the Rust side).
    clipped: Vec<f32>,
    /// A float64 observation read through the buffer protocol, reused.
    wide: Vec<f64>,
    /// `numpy.empty` and its arguments `(act_dim, numpy.float32)`, made once: a step
    /// makes its action array with one call (no dtype string parsed, no tuple built).
    empty: Py<PyAny>,
    empty_args: Py<PyTuple>,
    /// Whether a step reads `info[success_key]`: not for an env found to report no
    /// success (MuJoCo's locomotion envs), whose every lookup would raise a KeyError.
    reads_success: bool,
    steps: u32,
}

/// The [`ForeignEnv`] a source describes: one env made to read its spaces (then closed),
/// and a maker of more.
pub(crate) fn make(source: &ForeignSource) -> Result<ForeignEnv, EnvError> {
    let id: &'static str = Box::leak(source.id.clone().into_boxed_str());
    let failed = |e: String| EnvError::Foreign {
        env: id,
        message: e,
    };
    let spec = Python::attach(|py| -> Result<EnvSpec, String> {
        let env = create(py, source).map_err(|e| format!("cannot make it: {e}"))?;
        let mut spec = spec_of(py, id, &env);
        if let Ok(s) = &mut spec {
            if let Some((_, radius, loose)) = &source.distance {
                s.success = SuccessRule::FinalDistance;
                s.success_radius = *radius;
                s.loose_success_radius = *loose;
            } else if source.success_key.is_none() && !reports_success(py, &env, s) {
                s.success = SuccessRule::None;
            }
        }
        let _ = env.call_method0("close");
        spec
    })
    .map_err(failed)?;
    let (source, template) = (source.clone(), spec.clone());
    Ok(ForeignEnv {
        spec,
        make: Box::new(move || {
            let spec = template.clone();
            Python::attach(|py| -> PyResult<Box<dyn Env>> {
                let env = create(py, &source)?;
                let numpy = py.import("numpy")?;
                let empty_args = PyTuple::new(
                    py,
                    [
                        spec.act_dim.into_pyobject(py)?.into_any(),
                        numpy.getattr("float32")?,
                    ],
                )?;
                Ok(Box::new(PyEnv {
                    success_key: PyString::new(
                        py,
                        source.success_key.as_deref().unwrap_or("is_success"),
                    )
                    .unbind(),
                    distance_key: source.distance.as_ref().map(|(k, _, _)| k.clone()),
                    env: env.unbind(),
                    clipped: vec![0.0; spec.act_dim],
                    wide: Vec::new(),
                    empty: numpy.getattr("empty")?.unbind(),
                    empty_args: empty_args.unbind(),
                    reads_success: spec.success != SuccessRule::None,
                    spec,
                    steps: 0,
                }))
            })
            .map_err(|e| EnvError::Foreign {
                env: id,
                message: format!("cannot make it: {e}"),
            })
        }),
    })
}

/// Every id of `gymnasium.registry`, sorted (for `imitate envs --gymnasium`).
pub(crate) fn registered_ids() -> Result<Vec<String>, EnvError> {
    Python::attach(|py| -> PyResult<Vec<String>> {
        let registry = py.import("gymnasium")?.getattr("registry")?;
        let mut ids = registry
            .call_method0("keys")?
            .try_iter()?
            .map(|k| k?.extract::<String>())
            .collect::<PyResult<Vec<_>>>()?;
        ids.sort();
        Ok(ids)
    })
    .map_err(|e| EnvError::Foreign {
        env: "gymnasium",
        message: format!("cannot read its registry: {e}"),
    })
}

/// `gymnasium.make(id, **kwargs)`, or the factory called with no arguments.
fn create<'py>(py: Python<'py>, source: &ForeignSource) -> PyResult<Bound<'py, PyAny>> {
    if let Some(id) = &source.gymnasium {
        let kwargs = py
            .import("json")?
            .call_method1("loads", (&source.kwargs_json,))?
            .cast_into::<PyDict>()?;
        return py
            .import("gymnasium")?
            .call_method("make", (id,), Some(&kwargs));
    }
    let factory = source
        .factory
        .as_deref()
        .ok_or_else(|| PyTypeError::new_err("neither env.gymnasium nor env.factory"))?;
    crate::expert::import_callable(py, factory, source.python_path.as_deref())?
        .bind(py)
        .call0()
}

/// The spec of a made env, from its spaces; refuses spaces imitate cannot carry.
fn spec_of(py: Python<'_>, id: &'static str, env: &Bound<'_, PyAny>) -> Result<EnvSpec, String> {
    let python = |e: PyErr| e.to_string();
    let boxed = py
        .import("gymnasium.spaces")
        .and_then(|m| m.getattr("Box"))
        .map_err(python)?;
    let space = |name: &str| -> Result<Bound<'_, PyAny>, String> {
        let s = env.getattr(name).map_err(python)?;
        let shape: Option<Vec<usize>> = s.getattr("shape").ok().and_then(|v| v.extract().ok());
        if !s.is_instance(&boxed).map_err(python)? || shape.as_ref().is_none_or(|v| v.len() != 1) {
            let text = s.repr().map(|r| r.to_string()).unwrap_or_default();
            return Err(format!(
                "its {name} is {text}: imitate carries 1-D Box spaces (float vectors) only, \
                 not Discrete, Dict or image spaces"
            ));
        }
        Ok(s)
    };
    let (obs, act) = (space("observation_space")?, space("action_space")?);
    let dim = |s: &Bound<'_, PyAny>| -> usize {
        s.getattr("shape")
            .and_then(|v| v.extract::<Vec<usize>>())
            .map(|v| v[0])
            .unwrap_or(0)
    };
    let bound = |name: &str| -> Result<Vec<f32>, String> {
        let v: Vec<f32> = act
            .getattr(name)
            .and_then(|a| a.call_method0("tolist"))
            .and_then(|a| a.extract())
            .map_err(python)?;
        if v.iter().all(|x| x.is_finite()) {
            Ok(v)
        } else {
            Err(format!(
                "its action_space.{name} is not finite: imitate clips actions into finite bounds"
            ))
        }
    };
    let limit = step_limit(env)?;
    let unwrapped = env.getattr("unwrapped").map_err(python)?;
    let frame_skip: u32 = unwrapped
        .getattr("frame_skip")
        .and_then(|v| v.extract())
        .unwrap_or(1);
    let step_dt: f32 = unwrapped
        .getattr("dt")
        .and_then(|v| v.extract())
        .unwrap_or(0.0);
    Ok(EnvSpec {
        id,
        obs_dim: dim(&obs),
        act_dim: dim(&act),
        action_low: bound("low")?,
        action_high: bound("high")?,
        step_dt,
        frame_skip,
        max_episode_steps: limit,
        success_radius: 0.0,
        loose_success_radius: 0.0,
        success: SuccessRule::Reported,
        reference: "a Gymnasium env, hosted in Python: its own dynamics, reward and spaces",
        reward: "the env's own",
        observation: "the env's observation_space (float32)",
        blocked: BlockedReport {
            label: "ended blocked",
            meaning: "never reported by a Gymnasium env",
            always: false,
        },
    })
}

/// Whether the env's info has `is_success`, after `reset(seed=0)` or one step of the
/// middle of the action bounds (on the env made to read the spaces, never one that
/// collects). Goal envs (Gymnasium-Robotics' mazes and arms) say it at every step;
/// MuJoCo's locomotion envs never do. An env that raises here is taken to report it:
/// the run's own reset or step then names the error.
fn reports_success(py: Python<'_>, env: &Bound<'_, PyAny>, spec: &EnvSpec) -> bool {
    let has = |info: &Bound<'_, PyAny>| info.contains("is_success").unwrap_or(false);
    let probe = || -> PyResult<bool> {
        let kwargs = PyDict::new(py);
        kwargs.set_item("seed", 0)?;
        let (_, info): (Bound<'_, PyAny>, Bound<'_, PyAny>) =
            env.call_method("reset", (), Some(&kwargs))?.extract()?;
        if has(&info) {
            return Ok(true);
        }
        let middle: Vec<f32> = (spec.action_low.iter().zip(&spec.action_high))
            .map(|(l, h)| 0.5 * (l + h))
            .collect();
        let action = py
            .import("numpy")?
            .call_method1("asarray", (middle, "float32"))?;
        // (obs, reward, terminated, truncated, info)
        let info = env.call_method1("step", (action,))?.get_item(4)?;
        Ok(has(&info))
    };
    probe().unwrap_or(true)
}

/// The registered step limit, or a TimeLimit wrapper's (a factory's env is not
/// registered); an env without one is refused.
fn step_limit(env: &Bound<'_, PyAny>) -> Result<u32, String> {
    let registered: Option<u32> = env
        .getattr("spec")
        .ok()
        .filter(|s| !s.is_none())
        .and_then(|s| s.getattr("max_episode_steps").ok())
        .and_then(|m| m.extract().ok());
    let wrapped = || -> Option<u32> {
        env.call_method1("get_wrapper_attr", ("_max_episode_steps",))
            .ok()?
            .extract()
            .ok()
    };
    registered.or_else(wrapped).ok_or_else(|| {
        "it has no step limit (spec.max_episode_steps): register it with one, or wrap it in \
         gymnasium.wrappers.TimeLimit"
            .to_owned()
    })
}

impl PyEnv {
    /// `obs` (any array-like) into `out` as float32, checked for its length. A float64
    /// array (MuJoCo's) or a float32 one is read through the buffer protocol with no numpy
    /// call (float64 rounded to the nearest float32, as numpy's `astype` rounds); anything
    /// else goes through one numpy conversion first.
    fn read_obs(
        &mut self,
        py: Python<'_>,
        obs: &Bound<'_, PyAny>,
        out: &mut [f32],
    ) -> Result<(), String> {
        if let Ok(buf) = PyBuffer::<f64>::get(obs)
            && buf.item_count() == out.len()
        {
            self.wide.resize(out.len(), 0.0);
            buf.copy_to_slice(py, &mut self.wide)
                .map_err(|e| e.to_string())?;
            for (o, w) in out.iter_mut().zip(&self.wide) {
                *o = *w as f32;
            }
            return Ok(());
        }
        if let Ok(buf) = PyBuffer::<f32>::get(obs)
            && buf.item_count() == out.len()
        {
            return buf.copy_to_slice(py, out).map_err(|e| e.to_string());
        }
        let kwargs = PyDict::new(py);
        kwargs
            .set_item("dtype", "float32")
            .map_err(|e| e.to_string())?;
        let array = py
            .import("numpy")
            .and_then(|np| np.call_method("ascontiguousarray", (obs,), Some(&kwargs)))
            .map_err(|e| format!("its observation is not an array of numbers ({e})"))?;
        let buf = PyBuffer::<f32>::get(&array).map_err(|e| e.to_string())?;
        if buf.item_count() != out.len() {
            return Err(format!(
                "its observation has {} numbers, its observation_space {}",
                buf.item_count(),
                out.len()
            ));
        }
        buf.copy_to_slice(py, out).map_err(|e| e.to_string())
    }

    fn error(&self, what: &str, message: String) -> EnvError {
        EnvError::Foreign {
            env: self.spec.id,
            message: format!("{what}: {message}"),
        }
    }

    fn reset_in(&mut self, py: Python<'_>, seed: u64, obs: &mut [f32]) -> Result<(), String> {
        let kwargs = PyDict::new(py);
        kwargs
            .set_item(intern!(py, "seed"), seed)
            .map_err(|e| e.to_string())?;
        let (first, _info): (Bound<'_, PyAny>, Bound<'_, PyAny>) = self
            .env
            .bind(py)
            .call_method(intern!(py, "reset"), (), Some(&kwargs))
            .and_then(|r| r.extract())
            .map_err(|e| format!("raised {e}"))?;
        self.steps = 0;
        self.read_obs(py, &first, obs)
    }

    fn step_in(
        &mut self,
        py: Python<'_>,
        clipped_action: &[f32],
        clipped: u32,
        obs: &mut [f32],
    ) -> Result<StepOutcome, String> {
        let python = |e: PyErr| format!("raised {e}");
        // A new array each step (the env may keep the one it was given), filled through
        // the buffer protocol.
        let action = self
            .empty
            .bind(py)
            .call1(self.empty_args.bind(py))
            .map_err(|e| e.to_string())?;
        PyBuffer::<f32>::get(&action)
            .and_then(|b| b.copy_from_slice(py, clipped_action))
            .map_err(|e| e.to_string())?;
        let (next, reward, terminated, truncated, info): (
            Bound<'_, PyAny>,
            f64,
            bool,
            bool,
            Bound<'_, PyAny>,
        ) = self
            .env
            .bind(py)
            .call_method1(intern!(py, "step"), (action,))
            .and_then(|r| r.extract())
            .map_err(python)?;
        self.read_obs(py, &next, obs)?;
        self.steps += 1;
        let (distance, success) = match &self.distance_key {
            Some(key) => {
                let d: f32 = info.get_item(key).and_then(|v| v.extract()).map_err(|_| {
                    format!("its info has no number under `{key}` (env.distance_key)")
                })?;
                (d, imitate_envs::within(d, self.spec.success_radius))
            }
            None if !self.reads_success => (f32::NAN, false),
            None => {
                // A plain dict's lookup raises nothing for a missing key; any other
                // mapping (a subclass too: its own `__getitem__`, `__missing__`) is asked.
                let key = self.success_key.bind(py);
                let value = match info.cast_exact::<PyDict>() {
                    Ok(d) => d.get_item(key).ok().flatten(),
                    Err(_) => info.get_item(key).ok(),
                };
                let reported = value.and_then(|v| v.is_truthy().ok()).unwrap_or(false);
                (f32::NAN, reported)
            }
        };
        Ok(StepOutcome {
            reward: reward as f32,
            terminated,
            truncated,
            info: StepInfo {
                distance,
                success,
                clipped,
                blocked: false,
            },
        })
    }
}

/// Closes the env while the interpreter is whole (a MuJoCo env's renderer and model),
/// rather than at its finalisation.
impl Drop for PyEnv {
    fn drop(&mut self) {
        Python::attach(|py| {
            let _ = self.env.bind(py).call_method0("close");
        });
    }
}

impl Env for PyEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Every rollout calls [`Env::try_reset`]; here a failure leaves NaN observations.
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        if self.try_reset(seed, obs).is_err() {
            obs.fill(f32::NAN);
        }
    }

    fn try_reset(&mut self, seed: u64, obs: &mut [f32]) -> Result<(), EnvError> {
        Python::attach(|py| self.reset_in(py, seed, obs)).map_err(|e| self.error("reset", e))
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<StepOutcome, EnvError> {
        let mut clipped_action = std::mem::take(&mut self.clipped);
        let clipped = imitate_envs::clip_action(&self.spec, action, &mut clipped_action);
        let step = self.steps;
        let out = clipped.and_then(|clipped| {
            Python::attach(|py| self.step_in(py, &clipped_action, clipped, obs))
                .map_err(|e| self.error(&format!("step {step}"), e))
        });
        self.clipped = clipped_action;
        let out = out?;
        imitate_envs::ensure_finite(obs, self.spec.id, step)?;
        Ok(out)
    }

    fn scene(&self) -> Scene {
        Scene::new([-1.0, -1.0, 1.0, 1.0])
    }
}
