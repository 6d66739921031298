//! `imitate._imitate`: the native half of the `imitate` Python package. It wraps the
//! workspace's crates and adds no second implementation of anything: envs are
//! `imitate_envs`, policies `imitate_policy`, datasets and logs `imitate_learner`'s
//! readers and writers, pictures `imitate_viz`, and `cli`/`run` the `imitate` command
//! line itself (`imitate_cli`).
//!
//! Arrays cross as buffers: the Python side (`python/imitate/`) allocates numpy arrays
//! once and the methods here read and write them in place through the buffer protocol,
//! so stepping an env allocates nothing on the Rust side. Errors arrive as Python
//! exceptions carrying the Rust message.

mod expert;
mod gym;

use std::path::PathBuf;

use imitate_envs::{EnvError, EnvSpec};
use imitate_protocol::exe::SelfExe;
use pyo3::buffer::{Element, PyBuffer};
use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

create_exception!(
    _imitate,
    CheckpointError,
    PyValueError,
    "A policy checkpoint that cannot be used: unreadable, corrupt, or for another env."
);
create_exception!(
    _imitate,
    DatasetError,
    PyValueError,
    "A dataset that cannot be read or written: no manifest, a changed shard, another env."
);
create_exception!(
    _imitate,
    PhysicsError,
    PyRuntimeError,
    "The physics state became non-finite (a blow-up); the episode is over: reset."
);

fn env_error(e: EnvError) -> PyErr {
    match e {
        EnvError::NonFiniteState { .. } => PhysicsError::new_err(e.to_string()),
        _ => PyValueError::new_err(e.to_string()),
    }
}

/// The C-contiguous memory of a buffer of `T` with `len` items, read-only.
fn view<'a, T: Element + Copy>(
    _py: Python<'a>,
    buf: &'a PyBuffer<T>,
    len: usize,
    what: &str,
) -> PyResult<&'a [T]> {
    let ptr = contiguous(buf, len, what)?;
    // SAFETY: the buffer holds `len` items of T (checked), stays alive and exported for
    // 'a, and the GIL is held for 'a; the slice is only read.
    Ok(unsafe { std::slice::from_raw_parts(ptr.cast::<T>().as_ptr(), len) })
}

/// The C-contiguous memory of a writable buffer of `T` with `len` items.
#[allow(clippy::mut_from_ref)]
fn view_mut<'a, T: Element + Copy>(
    _py: Python<'a>,
    buf: &'a PyBuffer<T>,
    len: usize,
    what: &str,
) -> PyResult<&'a mut [T]> {
    if buf.readonly() {
        return Err(PyValueError::new_err(format!(
            "{what}: the array is read-only"
        )));
    }
    let ptr = contiguous(buf, len, what)?;
    // SAFETY: as in `view`, and the buffer is writable; every caller takes each output
    // buffer once, after copying its inputs out, and checks that its outputs do not
    // overlap (`disjoint`), so no other slice of ours aliases this one. No caller keeps
    // a view while the GIL is released (the threaded step writes into memory of its own
    // and copies out after), so no other Python thread can touch the array meanwhile.
    Ok(unsafe { std::slice::from_raw_parts_mut(ptr.cast::<T>().as_ptr(), len) })
}

/// Refuses output arrays that share memory: each becomes a `&mut` slice of its own.
fn disjoint(outputs: &[(&str, &pyo3::buffer::PyUntypedBuffer)]) -> PyResult<()> {
    for (i, (a, x)) in outputs.iter().enumerate() {
        for (b, y) in &outputs[i + 1..] {
            let (x0, y0) = (x.buf_ptr() as usize, y.buf_ptr() as usize);
            if x0 < y0 + y.len_bytes() && y0 < x0 + x.len_bytes() {
                return Err(PyValueError::new_err(format!(
                    "{a} and {b} share memory: give each its own array"
                )));
            }
        }
    }
    Ok(())
}

fn contiguous<T: Element>(
    buf: &PyBuffer<T>,
    len: usize,
    what: &str,
) -> PyResult<std::ptr::NonNull<[T]>> {
    let ptr = buf
        .as_slice_ptr()
        .ok_or_else(|| PyValueError::new_err(format!("{what}: not a C-contiguous array")))?;
    if ptr.len() != len {
        return Err(PyValueError::new_err(format!(
            "{what}: {} values where {len} were expected",
            ptr.len()
        )));
    }
    Ok(ptr)
}

fn spec_dict<'py>(py: Python<'py>, s: &EnvSpec) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let d = pyo3::types::PyDict::new(py);
    d.set_item("id", s.id)?;
    d.set_item("obs_dim", s.obs_dim)?;
    d.set_item("act_dim", s.act_dim)?;
    d.set_item("action_low", s.action_low.clone())?;
    d.set_item("action_high", s.action_high.clone())?;
    d.set_item("step_dt", s.step_dt)?;
    d.set_item("frame_skip", s.frame_skip)?;
    d.set_item("max_episode_steps", s.max_episode_steps)?;
    d.set_item("success_radius", s.success_radius)?;
    d.set_item("loose_success_radius", s.loose_success_radius)?;
    d.set_item("success", s.success.describe(s.success_radius))?;
    d.set_item("uses_distance", s.success.uses_distance())?;
    d.set_item("reference", s.reference)?;
    d.set_item("reward", s.reward)?;
    d.set_item("observation", s.observation)?;
    Ok(d)
}

/// The ids of every env, as `imitate envs` lists them.
#[pyfunction]
fn env_ids() -> Vec<&'static str> {
    imitate_envs::entries().iter().map(|e| e.id).collect()
}

/// The spec of env `id` as a dict (raises ValueError listing the known ids).
#[pyfunction]
fn env_spec<'py>(py: Python<'py>, id: &str) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    spec_dict(py, &imitate_envs::spec(id).map_err(env_error)?)
}

/// Seed of episode `j` of a command whose seed is `base` (what actors reset with).
#[pyfunction]
fn episode_seed(base: u64, j: u32) -> u64 {
    imitate_protocol::seeds::episode_seed(base, j)
}

/// The base seed of evaluation episodes for `seed` (`imitate eval --seed`); episode `j`
/// of an evaluation resets with `episode_seed(eval_seed(seed), j)`.
#[pyfunction]
fn eval_seed(seed: u64) -> u64 {
    imitate_protocol::seeds::eval_seed(seed)
}

/// What a mutex of `&mut self` holds (no lock taken: nothing else can hold it), poisoned
/// or not.
fn unpoisoned<T>(m: &mut std::sync::Mutex<T>) -> &mut T {
    m.get_mut().unwrap_or_else(|p| p.into_inner())
}

/// One env, stepped in place: `reset(seed, obs)` and `step(action, obs)` write the
/// observation into the float32 array `obs`.
/// (Its env behind a mutex, only ever taken through `&mut self`, so the class is `Sync`:
/// an `Env` may be dropped on any thread, as Python's garbage collector does.)
#[pyclass]
struct Env {
    env: std::sync::Mutex<Box<dyn imitate_envs::Env>>,
    spec: EnvSpec,
    action: Vec<f32>,
    /// The effector's positions this episode, kept only once `render` was called.
    trail: Option<Vec<[f32; 2]>>,
    painter: Option<imitate_viz::Painter>,
}

impl Env {
    fn remember_effector(&mut self) {
        if let Some(t) = &mut self.trail
            && let Some(p) = unpoisoned(&mut self.env).scene().effector
        {
            t.push(p);
        }
    }
}

#[pymethods]
impl Env {
    #[new]
    fn new(id: &str) -> PyResult<Self> {
        let env = imitate_envs::make(id).map_err(env_error)?;
        let spec = env.spec().clone();
        Ok(Self {
            action: vec![0.0; spec.act_dim],
            spec,
            env: std::sync::Mutex::new(env),
            trail: None,
            painter: None,
        })
    }

    #[getter]
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        spec_dict(py, &self.spec)
    }

    /// Starts an episode from `seed` (the Rust env's `reset(seed)`); writes the first
    /// observation into `obs`.
    fn reset(&mut self, py: Python<'_>, seed: u64, obs: &Bound<'_, PyAny>) -> PyResult<()> {
        let buf = PyBuffer::<f32>::get(obs)?;
        let out = view_mut(py, &buf, self.spec.obs_dim, "obs")?;
        unpoisoned(&mut self.env).reset(seed, out);
        if let Some(t) = &mut self.trail {
            t.clear();
        }
        self.remember_effector();
        Ok(())
    }

    /// One step with `action` (float32, act_dim); writes the next observation into `obs`
    /// and returns (reward, terminated, truncated, distance, success, clipped, blocked).
    #[allow(clippy::type_complexity)]
    fn step(
        &mut self,
        py: Python<'_>,
        action: &Bound<'_, PyAny>,
        obs: &Bound<'_, PyAny>,
    ) -> PyResult<(f64, bool, bool, f32, bool, u32, bool)> {
        let a = PyBuffer::<f32>::get(action)?;
        self.action
            .copy_from_slice(view(py, &a, self.spec.act_dim, "action")?);
        let o = PyBuffer::<f32>::get(obs)?;
        let out = view_mut(py, &o, self.spec.obs_dim, "obs")?;
        let r = unpoisoned(&mut self.env)
            .step(&self.action, out)
            .map_err(env_error)?;
        self.remember_effector();
        Ok((
            r.reward as f64,
            r.terminated,
            r.truncated,
            r.info.distance,
            r.info.success,
            r.info.clipped,
            r.info.blocked,
        ))
    }

    /// Keeps the effector's positions from now on (for the trail `render` draws); the
    /// Python env calls it when made with `render_mode="rgb_array"`.
    fn keep_trail(&mut self) {
        self.trail.get_or_insert_with(Vec::new);
    }

    /// The env now as an RGB picture `width` pixels wide (its height from the scene's
    /// aspect), drawn as `imitate render` draws a frame: (height, width, bytes).
    fn render(&mut self, width: u32) -> PyResult<(u32, u32, Vec<u8>)> {
        let scene = unpoisoned(&mut self.env).scene();
        let fresh = self.painter.as_ref().is_none_or(|p| p.width() != width);
        if fresh {
            self.painter = Some(
                imitate_viz::Painter::new(width, scene.aspect())
                    .map_err(|e| PyValueError::new_err(e.to_string()))?,
            );
        }
        let trail = self.trail.get_or_insert_with(Vec::new);
        if trail.is_empty()
            && let Some(p) = scene.effector
        {
            trail.push(p);
        }
        let painter = self.painter.as_mut().expect("made above");
        painter
            .draw(&scene, trail, &[])
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        let (w, h) = (painter.width(), painter.height());
        let mut rgb = vec![0; (w * h * 3) as usize];
        painter.rgb_into(&mut rgb);
        Ok((h, w, rgb))
    }
}

/// K envs of one id stepped together in Rust, with Gymnasium's next-step autoreset: a
/// slot whose episode ended is reset by the following `step`, which ignores its action
/// and reports reward 0 and no termination for it. Slot `i` reset with base seed `s`
/// runs episodes `s`, then `episode_seed(s, 1)`, `episode_seed(s, 2)`, ... (the single
/// env's rule for `reset(seed=s)` followed by unseeded resets). With `threads` > 1 the
/// slots are split into that many contiguous shards stepped in parallel; every slot's
/// numbers are the same whatever the thread count.
/// (Its shards behind a mutex, so the class is `Sync`, as [`Env`]'s env: reached through
/// `&mut self` without locking, but for the `threads` getter's length.)
#[pyclass]
struct VecEnv {
    shards: std::sync::Mutex<Vec<Shard>>,
    /// Slots per shard (the last may hold fewer).
    per_shard: usize,
    spec: EnvSpec,
    len: usize,
    actions: Vec<f32>,
    /// Where the threaded step writes while the GIL is released: the caller's arrays are
    /// written only from here, with the GIL held, so another Python thread touching them
    /// never races with Rust.
    staged: Staged,
    pool: Option<rayon::ThreadPool>,
}

/// A step's outputs in memory of our own (see [`VecEnv::staged`]).
#[derive(Default)]
struct Staged {
    obs: Vec<f32>,
    rewards: Vec<f64>,
    terminated: Vec<u8>,
    truncated: Vec<u8>,
    distance: Vec<f32>,
    success: Vec<u8>,
}

impl Staged {
    fn new(k: usize, od: usize) -> Self {
        Self {
            obs: vec![0.0; k * od],
            rewards: vec![0.0; k],
            terminated: vec![0; k],
            truncated: vec![0; k],
            distance: vec![0.0; k],
            success: vec![0; k],
        }
    }
}

/// One thread's slots of a [`VecEnv`].
struct Shard {
    envs: imitate_envs::VecEnv,
    /// Index of its first slot in the whole vector.
    first: usize,
    base: Vec<u64>,
    next: Vec<u32>,
    /// The slot's episode ended on the last step: the next step resets it.
    pending: Vec<bool>,
}

/// What one shard's step writes, each its slots' part of the caller's arrays.
struct Out<'a> {
    obs: &'a mut [f32],
    rewards: &'a mut [f64],
    terminated: &'a mut [u8],
    truncated: &'a mut [u8],
    distance: &'a mut [f32],
    success: &'a mut [u8],
}

/// A slot that could not step: its index in the whole vector and why.
enum SlotError {
    Env(usize, EnvError),
    NotRunning(usize),
}

impl Shard {
    fn step(&mut self, actions: &[f32], out: Out<'_>) -> Result<(), SlotError> {
        if let Some((i, e)) = self.envs.step(actions) {
            // The other slots stepped; none is reset here.
            return Err(SlotError::Env(self.first + i, e));
        }
        for i in 0..self.envs.len() {
            if self.pending[i] {
                let seed = imitate_protocol::seeds::episode_seed(self.base[i], self.next[i]);
                self.next[i] += 1;
                self.envs
                    .reset_slot(i, seed)
                    .map_err(|e| SlotError::Env(self.first + i, e))?;
                self.pending[i] = false;
                out.rewards[i] = 0.0;
                (out.terminated[i], out.truncated[i]) = (0, 0);
                (out.distance[i], out.success[i]) = (f32::NAN, 0);
                continue;
            }
            let o = self
                .envs
                .outcome(i)
                .ok_or(SlotError::NotRunning(self.first + i))?;
            out.rewards[i] = o.reward as f64;
            (out.terminated[i], out.truncated[i]) = (o.terminated as u8, o.truncated as u8);
            (out.distance[i], out.success[i]) = (o.info.distance, o.info.success as u8);
            self.pending[i] = o.done();
        }
        out.obs.copy_from_slice(self.envs.obs());
        Ok(())
    }
}

#[pymethods]
impl VecEnv {
    #[new]
    #[pyo3(signature = (id, num_envs, threads=1))]
    fn new(id: &str, num_envs: usize, threads: usize) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        if threads == 0 || threads > 256 {
            return Err(PyValueError::new_err(format!(
                "threads must be 1 to 256, not {threads}"
            )));
        }
        let spec = imitate_envs::spec(id).map_err(env_error)?;
        let per_shard = num_envs.div_ceil(threads.min(num_envs));
        let mut shards = Vec::new();
        for first in (0..num_envs).step_by(per_shard) {
            let k = per_shard.min(num_envs - first);
            shards.push(Shard {
                envs: imitate_envs::VecEnv::new(id, k).map_err(env_error)?,
                first,
                base: vec![0; k],
                next: vec![1; k],
                pending: vec![false; k],
            });
        }
        let pool = if shards.len() > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(shards.len())
                    .thread_name(|i| format!("imitate-vec-{i}"))
                    .build()
                    .map_err(|e| PyRuntimeError::new_err(e.to_string()))?,
            )
        } else {
            None
        };
        Ok(Self {
            actions: vec![0.0; num_envs * spec.act_dim],
            staged: Staged::new(num_envs, spec.obs_dim),
            len: num_envs,
            per_shard,
            spec,
            shards: std::sync::Mutex::new(shards),
            pool,
        })
    }

    #[getter]
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        spec_dict(py, &self.spec)
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.len
    }

    #[getter]
    fn threads(&self) -> usize {
        self.shards.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// Resets slot i from `seeds[i]` (or, with `None`, each slot from the next seed of its
    /// chain, as an unseeded single env does); writes the observations into `obs` (K x
    /// obs_dim) and returns the episode seeds.
    fn reset(
        &mut self,
        py: Python<'_>,
        seeds: Option<Vec<u64>>,
        obs: &Bound<'_, PyAny>,
    ) -> PyResult<Vec<u64>> {
        let continued = seeds.is_none();
        let seeds = match seeds {
            Some(s) => s,
            None => unpoisoned(&mut self.shards)
                .iter_mut()
                .flat_map(|sh| {
                    let seeds: Vec<u64> = (0..sh.envs.len())
                        .map(|i| imitate_protocol::seeds::episode_seed(sh.base[i], sh.next[i]))
                        .collect();
                    sh.next.iter_mut().for_each(|n| *n += 1);
                    seeds
                })
                .collect(),
        };
        if seeds.len() != self.len {
            return Err(PyValueError::new_err(format!(
                "{} seeds for {} envs",
                seeds.len(),
                self.len
            )));
        }
        let od = self.spec.obs_dim;
        let buf = PyBuffer::<f32>::get(obs)?;
        let out = view_mut(py, &buf, self.len * od, "obs")?;
        for shard in unpoisoned(&mut self.shards) {
            for i in 0..shard.envs.len() {
                let s = seeds[shard.first + i];
                shard.envs.reset_slot(i, s).map_err(env_error)?;
                if !continued {
                    (shard.base[i], shard.next[i]) = (s, 1);
                }
                shard.pending[i] = false;
            }
            let at = shard.first * od;
            out[at..at + shard.envs.obs().len()].copy_from_slice(shard.envs.obs());
        }
        Ok(seeds)
    }

    /// Steps every slot with its row of `actions` (K x act_dim float32) and writes the
    /// observations (K x obs_dim float32), rewards (K float64), terminated, truncated (K
    /// uint8 views of bool arrays), distance (K float32) and success (K uint8) in place.
    /// An error (a NaN action, a physics blow-up) names its slot; reset before stepping
    /// again.
    #[allow(clippy::too_many_arguments)]
    fn step(
        &mut self,
        py: Python<'_>,
        actions: &Bound<'_, PyAny>,
        obs: &Bound<'_, PyAny>,
        rewards: &Bound<'_, PyAny>,
        terminated: &Bound<'_, PyAny>,
        truncated: &Bound<'_, PyAny>,
        distance: &Bound<'_, PyAny>,
        success: &Bound<'_, PyAny>,
    ) -> PyResult<()> {
        let (k, od, ad) = (self.len, self.spec.obs_dim, self.spec.act_dim);
        let a = PyBuffer::<f32>::get(actions)?;
        self.actions
            .copy_from_slice(view(py, &a, k * ad, "actions")?);
        // Checked before any slot steps, so a bad action stops nothing.
        if let Some(j) = self.actions.iter().position(|v| !v.is_finite()) {
            return Err(PyValueError::new_err(format!(
                "env {}: action component {} is {} (NaN or infinite actions are refused); \
                 no env was stepped",
                j / ad,
                j % ad,
                self.actions[j]
            )));
        }
        let (ob, rb, tb, ub, db, sb) = (
            PyBuffer::<f32>::get(obs)?,
            PyBuffer::<f64>::get(rewards)?,
            PyBuffer::<u8>::get(terminated)?,
            PyBuffer::<u8>::get(truncated)?,
            PyBuffer::<f32>::get(distance)?,
            PyBuffer::<u8>::get(success)?,
        );
        disjoint(&[
            ("obs", &ob),
            ("rewards", &rb),
            ("terminated", &tb),
            ("truncated", &ub),
            ("distance", &db),
            ("success", &sb),
        ])?;
        // Every output checked (shape, writable) before any slot steps.
        view_mut(py, &ob, k * od, "obs")?;
        view_mut(py, &rb, k, "rewards")?;
        view_mut(py, &tb, k, "terminated")?;
        view_mut(py, &ub, k, "truncated")?;
        view_mut(py, &db, k, "distance")?;
        view_mut(py, &sb, k, "success")?;
        let result = self.step_shards(py);
        let st = &self.staged;
        // The GIL is held again: the caller's arrays get the step's numbers in one go.
        view_mut(py, &ob, k * od, "obs")?.copy_from_slice(&st.obs);
        view_mut(py, &rb, k, "rewards")?.copy_from_slice(&st.rewards);
        view_mut(py, &tb, k, "terminated")?.copy_from_slice(&st.terminated);
        view_mut(py, &ub, k, "truncated")?.copy_from_slice(&st.truncated);
        view_mut(py, &db, k, "distance")?.copy_from_slice(&st.distance);
        view_mut(py, &sb, k, "success")?.copy_from_slice(&st.success);
        result.map_err(slot_error)
    }
}

impl VecEnv {
    /// Steps every shard with its actions into the staged outputs: on the pool's threads
    /// with the GIL released, or here when there is one shard.
    fn step_shards(&mut self, py: Python<'_>) -> Result<(), SlotError> {
        use rayon::prelude::*;
        let (od, ad) = (self.spec.obs_dim, self.spec.act_dim);
        let n = self.per_shard;
        let st = &mut self.staged;
        match &self.pool {
            None => unpoisoned(&mut self.shards)[0].step(
                &self.actions,
                Out {
                    obs: &mut st.obs,
                    rewards: &mut st.rewards,
                    terminated: &mut st.terminated,
                    truncated: &mut st.truncated,
                    distance: &mut st.distance,
                    success: &mut st.success,
                },
            ),
            Some(pool) => {
                let (shards, actions) = (unpoisoned(&mut self.shards), &self.actions);
                py.detach(|| {
                    pool.install(|| {
                        shards
                            .par_iter_mut()
                            .zip(actions.par_chunks(n * ad))
                            .zip(st.obs.par_chunks_mut(n * od))
                            .zip(st.rewards.par_chunks_mut(n))
                            .zip(st.terminated.par_chunks_mut(n))
                            .zip(st.truncated.par_chunks_mut(n))
                            .zip(st.distance.par_chunks_mut(n))
                            .zip(st.success.par_chunks_mut(n))
                            .map(|(((((((shard, a), o), r), t), u), d), s)| {
                                shard.step(
                                    a,
                                    Out {
                                        obs: o,
                                        rewards: r,
                                        terminated: t,
                                        truncated: u,
                                        distance: d,
                                        success: s,
                                    },
                                )
                            })
                            .collect::<Result<(), SlotError>>()
                    })
                })
            }
        }
    }
}

/// The Python exception of a slot's step error.
fn slot_error(e: SlotError) -> PyErr {
    match e {
        SlotError::Env(i, e) => {
            let message = format!("env {i}: {e}");
            match e {
                EnvError::NonFiniteState { .. } => PhysicsError::new_err(message),
                _ => PyValueError::new_err(message),
            }
        }
        SlotError::NotRunning(i) => PyRuntimeError::new_err(format!(
            "env {i} is not running (an earlier error stopped it): reset first"
        )),
    }
}

/// A policy checkpoint loaded for inference, the code actors and `imitate eval` act with.
/// Usable from any thread (a Python expert that wraps one is made on the caller's thread
/// and called on a run's own with `in_process=True`); its methods hold the GIL.
#[pyclass]
struct Policy {
    policy: imitate_policy::Policy,
    rng: ChaCha8Rng,
    /// The observations of the last `act`, copied out of the caller's array (which may be
    /// the output array too); reused, so acting allocates only when a batch grows.
    obs: Vec<f32>,
}

#[pymethods]
impl Policy {
    /// Loads `path` (raises CheckpointError; with `env`, a checkpoint of another env is
    /// refused naming both).
    #[new]
    #[pyo3(signature = (path, env=None))]
    fn new(path: PathBuf, env: Option<&str>) -> PyResult<Self> {
        if let Some(id) = env {
            imitate_envs::spec(id).map_err(env_error)?;
        }
        let policy = imitate_policy::Policy::load(&path, env)
            .map_err(|e| CheckpointError::new_err(format!("{}: {e}", path.display())))?;
        Ok(Self {
            policy,
            rng: ChaCha8Rng::seed_from_u64(0),
            obs: Vec::new(),
        })
    }

    /// Acts on `n` observations (n x obs_dim float32), writing n x act_dim env actions
    /// into `out`: deterministic (`sample=False`: the Gaussian's mean, each discretised
    /// dimension's most likely bin) or sampled from this policy's RNG (`seed`). A
    /// diffusion policy always samples.
    fn act(
        &mut self,
        py: Python<'_>,
        obs: &Bound<'_, PyAny>,
        out: &Bound<'_, PyAny>,
        n: usize,
        sample: bool,
    ) -> PyResult<()> {
        let (od, ad) = (self.policy.meta.obs_dim, self.policy.meta.act_dim);
        let ob = PyBuffer::<f32>::get(obs)?;
        self.obs.clear();
        self.obs.extend_from_slice(view(py, &ob, n * od, "obs")?);
        let ab = PyBuffer::<f32>::get(out)?;
        let a = view_mut(py, &ab, n * ad, "out")?;
        let mode = if sample {
            imitate_policy::ActMode::Sample
        } else {
            imitate_policy::ActMode::Deterministic
        };
        self.policy.act(&self.obs, a, mode, &mut self.rng);
        Ok(())
    }

    /// Reseeds the RNG that sampled actions draw from.
    fn seed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    #[getter]
    fn env_id(&self) -> String {
        self.policy.meta.env_id.clone()
    }

    #[getter]
    fn obs_dim(&self) -> usize {
        self.policy.meta.obs_dim
    }

    #[getter]
    fn act_dim(&self) -> usize {
        self.policy.meta.act_dim
    }

    #[getter]
    fn kind(&self) -> String {
        format!("{:?}", self.policy.meta.kind).to_lowercase()
    }

    #[getter]
    fn weights_version(&self) -> u64 {
        self.policy.meta.weights_version
    }

    #[getter]
    fn round(&self) -> u32 {
        self.policy.meta.round
    }

    /// One line on what the policy is (kind, sizes, env), as `imitate eval` prints it.
    fn describe(&self) -> String {
        self.policy.meta.describe()
    }
}

fn dataset_error(e: impl std::fmt::Display) -> PyErr {
    DatasetError::new_err(e.to_string())
}

/// The manifest of a dataset (a run directory or its `dataset/`):
/// (dataset folder, env id, obs_dim, act_dim, rows, final observations).
#[pyfunction]
fn dataset_info(dir: PathBuf) -> PyResult<(PathBuf, String, usize, usize, usize, usize)> {
    let (d, m) = imitate_learner::shards::read_manifest(&dir).map_err(dataset_error)?;
    let rows = m.shards.iter().map(|s| s.rows).sum();
    let finals = m.shards.iter().map(|s| s.finals).sum();
    Ok((d, m.env_id, m.obs_dim, m.act_dim, rows, finals))
}

/// Reads every shard the manifest names (each checked against its CRC-32) in round order
/// into the arrays: obs (rows x obs_dim float32), actions (rows x act_dim float32),
/// episode, step and round (rows uint32), reward (rows float32, NaN where not recorded),
/// flags (rows uint32); final_obs (finals x obs_dim float32), final_episode and
/// final_round (finals uint32): the observation each ended episode ended in.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn dataset_fill(
    py: Python<'_>,
    dir: PathBuf,
    expected: (usize, usize),
    obs: &Bound<'_, PyAny>,
    actions: &Bound<'_, PyAny>,
    episode: &Bound<'_, PyAny>,
    step: &Bound<'_, PyAny>,
    round: &Bound<'_, PyAny>,
    reward: &Bound<'_, PyAny>,
    flags: &Bound<'_, PyAny>,
    finals: (Bound<'_, PyAny>, Bound<'_, PyAny>, Bound<'_, PyAny>),
) -> PyResult<()> {
    let (_, env, od, ad, rows, nf) = dataset_info(dir.clone())?;
    if (rows, nf) != expected {
        return Err(DatasetError::new_err(format!(
            "{}: the dataset changed while it was read ({} rows and {} final observations, \
             then {rows} and {nf}): read it again",
            dir.display(),
            expected.0,
            expected.1
        )));
    }
    let (ob, ab, eb, sb, rb) = (
        PyBuffer::<f32>::get(obs)?,
        PyBuffer::<f32>::get(actions)?,
        PyBuffer::<u32>::get(episode)?,
        PyBuffer::<u32>::get(step)?,
        PyBuffer::<u32>::get(round)?,
    );
    let (wb, fb) = (PyBuffer::<f32>::get(reward)?, PyBuffer::<u32>::get(flags)?);
    let (fob, feb, frb) = (
        PyBuffer::<f32>::get(&finals.0)?,
        PyBuffer::<u32>::get(&finals.1)?,
        PyBuffer::<u32>::get(&finals.2)?,
    );
    disjoint(&[
        ("obs", &ob),
        ("actions", &ab),
        ("episode", &eb),
        ("step", &sb),
        ("round", &rb),
        ("reward", &wb),
        ("flags", &fb),
        ("final_obs", &fob),
        ("final_episode", &feb),
        ("final_round", &frb),
    ])?;
    let (o, a, e, s, r) = (
        view_mut(py, &ob, rows * od, "obs")?,
        view_mut(py, &ab, rows * ad, "actions")?,
        view_mut(py, &eb, rows, "episode")?,
        view_mut(py, &sb, rows, "step")?,
        view_mut(py, &rb, rows, "round")?,
    );
    let (w, f) = (
        view_mut(py, &wb, rows, "reward")?,
        view_mut(py, &fb, rows, "flags")?,
    );
    let (fo, fe, fr) = (
        view_mut(py, &fob, nf * od, "final_obs")?,
        view_mut(py, &feb, nf, "final_episode")?,
        view_mut(py, &frb, nf, "final_round")?,
    );
    let (mut at, mut at_final) = (0, 0);
    let mut overflow = false;
    imitate_learner::shards::visit_rounds(&dir, &env, od, ad, |round, rows| {
        let (n, m) = (rows.len(), rows.final_episodes.len());
        if at + n > e.len() || at_final + m > fe.len() {
            overflow = true;
            return;
        }
        o[at * od..(at + n) * od].copy_from_slice(&rows.obs);
        a[at * ad..(at + n) * ad].copy_from_slice(&rows.actions);
        w[at..at + n].copy_from_slice(&rows.rewards);
        f[at..at + n].copy_from_slice(&rows.flags);
        for (i, &(ep, st)) in rows.keys.iter().enumerate() {
            (e[at + i], s[at + i], r[at + i]) = (ep, st, round);
        }
        fo[at_final * od..(at_final + m) * od].copy_from_slice(&rows.final_obs);
        for (i, &ep) in rows.final_episodes.iter().enumerate() {
            (fe[at_final + i], fr[at_final + i]) = (ep, round);
        }
        at += n;
        at_final += m;
    })
    .map_err(dataset_error)?;
    if overflow || at != rows || at_final != nf {
        return Err(DatasetError::new_err(format!(
            "{}: the shards hold other row counts than the manifest records ({rows} rows, \
             {nf} final observations)",
            dir.display()
        )));
    }
    Ok(())
}

/// Writes `rounds` as a dataset in `dir`; on failure nothing half-written is left to
/// look like a dataset.
fn write_rounds(
    dir: &std::path::Path,
    env: &str,
    (od, ad): (usize, usize),
    rounds: &std::collections::BTreeMap<u32, imitate_learner::RoundRows>,
) -> PyResult<()> {
    let created = !dir.exists();
    let written = (|| {
        let mut w = imitate_learner::shards::ShardWriter::create(dir, env, od, ad)?;
        for (round, rows) in rounds {
            w.append(*round, rows)?;
        }
        Ok::<_, imitate_learner::shards::ShardError>(())
    })();
    if let Err(e) = written {
        if created {
            let _ = std::fs::remove_dir_all(dir);
        } else {
            let _ = std::fs::remove_file(dir.join("manifest.json"));
            for round in rounds.keys() {
                let _ = std::fs::remove_file(dir.join(format!("round-{round:03}.safetensors")));
            }
        }
        return Err(dataset_error(e));
    }
    Ok(())
}

/// Final observations handed to `dataset_save`: their count, `final_obs` (float32),
/// `final_episode` and `final_round` (uint32).
type Finals<'py> = (
    usize,
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
);

/// Writes a dataset folder `dir` as runs write theirs (one shard per round, the
/// manifest last), so `imitate run --dataset DIR` trains on it. Refuses a folder that
/// already holds a dataset, unknown envs, wrong dimensions, non-finite values and a
/// repeated (round, episode, step) or (round, episode) of a final observation. `steps`
/// (reward float32, flags uint32 per row) and `finals` (count, final_obs, final_episode,
/// final_round) are optional: without them rewards are NaN and flags 0, and no final
/// observation is kept.
#[pyfunction]
#[pyo3(signature = (dir, env, n, obs, actions, episode, step, round, steps=None, finals=None))]
#[allow(clippy::too_many_arguments)]
fn dataset_save(
    py: Python<'_>,
    dir: PathBuf,
    env: &str,
    n: usize,
    obs: &Bound<'_, PyAny>,
    actions: &Bound<'_, PyAny>,
    episode: &Bound<'_, PyAny>,
    step: &Bound<'_, PyAny>,
    round: &Bound<'_, PyAny>,
    steps: Option<(Bound<'_, PyAny>, Bound<'_, PyAny>)>,
    finals: Option<Finals<'_>>,
) -> PyResult<usize> {
    let spec = imitate_envs::spec(env).map_err(env_error)?;
    let (od, ad) = (spec.obs_dim, spec.act_dim);
    if imitate_learner::shards::dataset_dir(&dir).is_ok() {
        return Err(DatasetError::new_err(format!(
            "{} already holds a dataset (a manifest.json): choose another folder",
            dir.display()
        )));
    }
    let (ob, ab, eb, sb, rb) = (
        PyBuffer::<f32>::get(obs)?,
        PyBuffer::<f32>::get(actions)?,
        PyBuffer::<u32>::get(episode)?,
        PyBuffer::<u32>::get(step)?,
        PyBuffer::<u32>::get(round)?,
    );
    let (o, a, e, s, r) = (
        view(py, &ob, n * od, "obs")?,
        view(py, &ab, n * ad, "actions")?,
        view(py, &eb, n, "episode")?,
        view(py, &sb, n, "step")?,
        view(py, &rb, n, "round")?,
    );
    let step_bufs = match &steps {
        Some((w, f)) => Some((PyBuffer::<f32>::get(w)?, PyBuffer::<u32>::get(f)?)),
        None => None,
    };
    let (w, f) = match &step_bufs {
        Some((wb, fb)) => (
            Some(view(py, wb, n, "reward")?),
            Some(view(py, fb, n, "flags")?),
        ),
        None => (None, None),
    };
    let final_bufs = match &finals {
        Some((m, fo, fe, fr)) => Some((
            *m,
            PyBuffer::<f32>::get(fo)?,
            PyBuffer::<u32>::get(fe)?,
            PyBuffer::<u32>::get(fr)?,
        )),
        None => None,
    };
    let final_views = match &final_bufs {
        Some((m, fo, fe, fr)) => Some((
            *m,
            view(py, fo, m * od, "final_obs")?,
            view(py, fe, *m, "final_episode")?,
            view(py, fr, *m, "final_round")?,
        )),
        None => None,
    };
    let non_finite = o
        .iter()
        .chain(a)
        .chain(final_views.iter().flat_map(|v| v.1.iter()))
        .position(|v| !v.is_finite());
    if let Some(i) = non_finite {
        let (what, row) = if i < o.len() {
            ("obs", i / od)
        } else if i < o.len() + a.len() {
            ("actions", (i - o.len()) / ad)
        } else {
            ("final_obs", (i - o.len() - a.len()) / od)
        };
        return Err(DatasetError::new_err(format!(
            "{what} of row {row} is not finite: a dataset holds only finite values"
        )));
    }
    let mut rounds: std::collections::BTreeMap<u32, imitate_learner::RoundRows> =
        Default::default();
    for i in 0..n {
        let (reward, flags) = match (w, f) {
            (Some(w), Some(f)) => (w[i], f[i]),
            _ => (f32::NAN, 0),
        };
        rounds.entry(r[i]).or_default().push_step(
            e[i],
            s[i],
            &o[i * od..(i + 1) * od],
            &a[i * ad..(i + 1) * ad],
            reward,
            flags,
        );
    }
    if let Some((m, fo, fe, fr)) = final_views {
        for i in 0..m {
            rounds
                .entry(fr[i])
                .or_default()
                .push_final(fe[i], &fo[i * od..(i + 1) * od]);
        }
    }
    for (round, rows) in &mut rounds {
        rows.sort();
        if let Some(k) = rows.keys.windows(2).find(|k| k[0] == k[1]) {
            return Err(DatasetError::new_err(format!(
                "round {round} has episode {} step {} twice",
                k[0].0, k[0].1
            )));
        }
        if let Some(k) = rows.final_episodes.windows(2).find(|k| k[0] == k[1]) {
            return Err(DatasetError::new_err(format!(
                "round {round} has two final observations of episode {}",
                k[0]
            )));
        }
    }
    write_rounds(&dir, env, (od, ad), &rounds)?;
    Ok(rounds.len())
}

/// The rounds of a run's log.csv, read and checked as `imitate` reads it:
/// (column names, one list of values per column).
#[pyfunction]
fn read_log(dir: PathBuf) -> PyResult<(Vec<String>, Vec<Vec<f64>>)> {
    let path = if dir.is_dir() {
        dir.join("log.csv")
    } else {
        dir.clone()
    };
    if !path.is_file() {
        return Err(pyo3::exceptions::PyFileNotFoundError::new_err(format!(
            "{}: no log.csv (a run directory or its log.csv)",
            dir.display()
        )));
    }
    let records = imitate_learner::log::read(&path)
        .map_err(|e| PyValueError::new_err(format!("{}: {e}", path.display())))?;
    let names: Vec<String> = imitate_learner::log::HEADER
        .split(',')
        .map(str::to_owned)
        .collect();
    let mut columns = vec![Vec::with_capacity(records.len()); names.len()];
    for rec in &records {
        let line = rec.csv();
        for (c, v) in columns.iter_mut().zip(line.split(',')) {
            c.push(v.parse().unwrap_or(f64::NAN));
        }
    }
    Ok((names, columns))
}

/// Every catchable signal's handler as the command line left them when its last call in
/// this process returned: put back when it runs again (a runtime's handlers, tokio's for
/// SIGINT, SIGTERM and SIGCHLD among them, are installed once per process and must be
/// there when it thinks they are).
static LEFT: std::sync::Mutex<Option<Vec<(libc::c_int, libc::sigaction)>>> =
    std::sync::Mutex::new(None);

/// One command-line call at a time in this process: a run's signals, its log subscriber
/// and its stop flag are the process's.
static CALL: std::sync::Mutex<()> = std::sync::Mutex::new(());

extern "C" fn ignore_signal(_: libc::c_int) {}

/// Every signal a process can catch (1 to 31).
fn catchable() -> impl Iterator<Item = libc::c_int> {
    (1..32).filter(|&s| s != libc::SIGKILL && s != libc::SIGSTOP)
}

/// While it lives, the process's signals are the command line's (a Ctrl-C stops a run
/// cleanly, as in the binary); dropped, every handler is the host's (Python's) again,
/// whichever the call changed. Before the first call a do-nothing handler stands in for
/// Python's SIGINT and SIGTERM, so the handlers the command line installs, which call the
/// one they replaced, do not also raise KeyboardInterrupt.
struct CliSignals {
    host: Vec<(libc::c_int, libc::sigaction)>,
}

impl CliSignals {
    fn enter() -> Self {
        // SAFETY: sigaction with valid pointers to zeroed or read-back structs.
        unsafe {
            let mut host = Vec::new();
            for sig in catchable() {
                let mut old: libc::sigaction = std::mem::zeroed();
                if libc::sigaction(sig, std::ptr::null(), &mut old) == 0 {
                    host.push((sig, old));
                }
            }
            let left = LEFT.lock().ok().and_then(|g| g.clone());
            match left {
                Some(left) => {
                    for (sig, action) in &left {
                        libc::sigaction(*sig, action, std::ptr::null_mut());
                    }
                }
                None => {
                    for sig in imitate_protocol::signals::STOP_SIGNALS {
                        let mut a: libc::sigaction = std::mem::zeroed();
                        a.sa_sigaction = ignore_signal as extern "C" fn(libc::c_int) as usize;
                        libc::sigemptyset(&mut a.sa_mask);
                        libc::sigaction(sig, &a, std::ptr::null_mut());
                    }
                    imitate_protocol::signals::install();
                }
            }
            // A stop signal of an earlier call is not this one's.
            imitate_protocol::signals::reset();
            CliSignals { host }
        }
    }
}

impl Drop for CliSignals {
    fn drop(&mut self) {
        // SAFETY: as in `enter`.
        unsafe {
            let mut left = Vec::new();
            for (sig, host) in &self.host {
                let mut now: libc::sigaction = std::mem::zeroed();
                if libc::sigaction(*sig, host, &mut now) == 0 {
                    left.push((*sig, now));
                }
            }
            if let Ok(mut g) = LEFT.lock() {
                *g = Some(left);
            }
        }
    }
}

/// Runs `f` as the only command-line call of this process, with the command line's
/// signals, and the GIL released.
fn exclusive<R: Send>(py: Python<'_>, f: impl FnOnce() -> R + Send) -> R {
    py.detach(|| {
        let _one = CALL.lock().unwrap_or_else(|e| e.into_inner());
        let _signals = CliSignals::enter();
        f()
    })
}

/// Runs the `imitate` command line (`args[0]` the program name) in this process and
/// returns its exit status, as the binary would exit.
#[pyfunction]
fn cli(py: Python<'_>, args: Vec<String>) -> u8 {
    exclusive(py, || imitate_cli::cli(args))
}

/// `imitate run ARGS...` in this process (its roles as processes started through the
/// host's Python, or threads with `--in-process`): (status, run directory, error).
#[pyfunction]
fn run(py: Python<'_>, args: Vec<String>) -> (u8, Option<PathBuf>, Option<String>) {
    let out = exclusive(py, || imitate_cli::run(args));
    (out.status, out.dir, out.error)
}

/// What a role process started from Python runs: `python -c LOADER NATIVE_MODULE
/// SUBCOMMAND ARGS...` loads this native module straight from its file (not the
/// `imitate` package, so a role does not import numpy or gymnasium) and runs the command
/// line. The module is loaded as `imitate._imitate`, the name the package imports it by,
/// so code of the run that imports `imitate` in a role (a Python expert wrapping
/// `imitate.load_policy`) gets this module object, not a second one.
const ROLE_LOADER: &str = "import sys, importlib.util as u; \
s = u.spec_from_file_location('imitate._imitate', sys.argv[1]); m = u.module_from_spec(s); \
sys.modules[s.name] = m; s.loader.exec_module(m); \
sys.exit(m.role_main(sys.executable, sys.argv[1], sys.argv[2:]))";

/// Makes this process start imitate's roles with the Python interpreter `python`
/// loading the native module at `module` (see [`ROLE_LOADER`]); the first call wins.
#[pyfunction]
fn host(python: PathBuf, module: String) -> bool {
    SelfExe::host(SelfExe {
        program: python,
        prefix: vec!["-c".into(), ROLE_LOADER.into(), module.into()],
    })
}

/// The entry of a role process (`ROLE_LOADER`): the command line `args` (without the
/// program name), its roles hosted the same way.
#[pyfunction]
fn role_main(py: Python<'_>, python: PathBuf, module: String, args: Vec<String>) -> u8 {
    host(python, module);
    let argv: Vec<String> = std::iter::once("imitate".to_owned()).chain(args).collect();
    exclusive(py, || imitate_cli::cli(argv))
}

/// The inference kernel this process takes ("x86_64 avx2", ...; `IMITATE_KERNEL`
/// forces one).
#[pyfunction]
fn inference_kernel() -> String {
    imitate_policy::inference_kernel()
}

/// `imitate.<module>.<function>(**kwargs)` for the command line
/// (`imitate_launch::python_host::call_python`): a ValueError (DatasetError, PhysicsError
/// and a refused input among them) or a missing file is its message alone; any other
/// exception also names its type and prints its traceback.
fn python_call(
    module: &str,
    function: &str,
    kwargs: &[(&str, Option<String>)],
) -> anyhow::Result<()> {
    use std::sync::atomic::{AtomicBool, Ordering};
    // The command line's handlers only record SIGINT and SIGTERM (Python's are out of the
    // way while a command runs): a watcher hands a stop signal to the Python code as a
    // KeyboardInterrupt, so a long import or export stops (and cleans up after itself).
    let done = std::sync::Arc::new(AtomicBool::new(false));
    let watcher = {
        let done = done.clone();
        std::thread::spawn(move || {
            while !done.load(Ordering::Relaxed) {
                if imitate_protocol::signals::received().is_some() {
                    // SAFETY: PyErr_SetInterrupt may be called from any thread, without
                    // the GIL; it only sets Python's pending-SIGINT flag.
                    unsafe { pyo3::ffi::PyErr_SetInterrupt() };
                    return;
                }
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
        })
    };
    let result = python_call_now(module, function, kwargs);
    done.store(true, Ordering::Relaxed);
    let _ = watcher.join();
    result
}

fn python_call_now(
    module: &str,
    function: &str,
    kwargs: &[(&str, Option<String>)],
) -> anyhow::Result<()> {
    Python::attach(|py| {
        let call = || -> PyResult<()> {
            let kw = pyo3::types::PyDict::new(py);
            for (k, v) in kwargs {
                kw.set_item(k, v)?;
            }
            py.import(module)?.getattr(function)?.call((), Some(&kw))?;
            Ok(())
        };
        call().map_err(|e| {
            if e.is_instance_of::<pyo3::exceptions::PyKeyboardInterrupt>(py) {
                return anyhow::anyhow!(
                    "{module}.{function} stopped by a signal before it finished (nothing \
                     half-written is left)"
                );
            }
            let expected = e.is_instance_of::<PyValueError>(py)
                || e.is_instance_of::<pyo3::exceptions::PyFileNotFoundError>(py);
            if expected {
                anyhow::anyhow!("{}", e.value(py))
            } else {
                e.display(py);
                anyhow::anyhow!("{module}.{function} failed: {e}")
            }
        })
    })
}

#[pymodule]
fn _imitate(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    // IMITATE_KERNEL names a path this CPU cannot run (or none): refused at import, as
    // the binary refuses it before any command.
    imitate_policy::kernel::check_env().map_err(pyo3::exceptions::PyValueError::new_err)?;
    // `expert.kind = "python"` runs in every process that loads this module.
    imitate_expert::register_python_experts(expert::make);
    // So does `[env] gymnasium` / `factory`.
    imitate_envs::register_foreign_maker(gym::make);
    imitate_envs::register_gymnasium_lister(gym::registered_ids);
    // And commands the Python package carries out (Minari's datasets).
    imitate_launch::python_host::register_python_call(python_call);
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("CheckpointError", py.get_type::<CheckpointError>())?;
    m.add("DatasetError", py.get_type::<DatasetError>())?;
    m.add("PhysicsError", py.get_type::<PhysicsError>())?;
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_class::<Policy>()?;
    for f in [
        wrap_pyfunction!(env_ids, m)?,
        wrap_pyfunction!(env_spec, m)?,
        wrap_pyfunction!(episode_seed, m)?,
        wrap_pyfunction!(eval_seed, m)?,
        wrap_pyfunction!(dataset_info, m)?,
        wrap_pyfunction!(dataset_fill, m)?,
        wrap_pyfunction!(dataset_save, m)?,
        wrap_pyfunction!(read_log, m)?,
        wrap_pyfunction!(cli, m)?,
        wrap_pyfunction!(run, m)?,
        wrap_pyfunction!(host, m)?,
        wrap_pyfunction!(role_main, m)?,
        wrap_pyfunction!(inference_kernel, m)?,
    ] {
        m.add_function(f)?;
    }
    Ok(())
}
