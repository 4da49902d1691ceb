//! `chorus._chorus`: the native half of the `chorus` Python package (distribution
//! `chorus_marl`).
//!
//! The pure-Python half (`python/chorus/__init__.py`) wraps [`ParallelCore`] into a PettingZoo
//! `ParallelEnv` (spaces, `agents` bookkeeping, the AEC conversion); everything that runs per
//! step lives here so that a step costs one call into Rust:
//!
//! - [`ParallelCore`]: one environment stepped through PettingZoo's dictionaries;
//! - [`PyVecEnv`] (`chorus.VecEnv`): the batched runner, read through NumPy views of its
//!   buffers, stepped with the GIL released;
//! - [`list_envs`], [`spec`], [`check_config`]: the registry.
//!
//! Every error caused by the caller's input is a Python `ValueError` or `KeyError` carrying the
//! message the `chorus` CLI prints for the same input (the registry's and the environment's
//! [`EnvError`] texts; for an action of the wrong type, the words serde uses for the same value
//! in an actions file); no user input reaches a panic.

#![warn(missing_docs)]

use chorus_env::batch::VecEnv;
use chorus_env::{Env, EnvError, EnvSpec};
use chorus_rng::Rng;
use numpy::ndarray::{ArrayView1, ArrayView2, ArrayView3};
use numpy::npyffi::NPY_ARRAY_WRITEABLE;
use numpy::{
    Element, PyArray, PyArray1, PyArrayMethods, PyReadonlyArray2, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyKeyError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use serde_json::Value;
use std::sync::Mutex;

/// An [`EnvError`] as the `ValueError` the Python API raises for it.
fn value_error(e: EnvError) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// A random seed for `reset(seed=None)` on an environment that was never seeded: the standard
/// library's per-process random hash keys (no extra dependency, never the same twice).
fn entropy_seed() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    if let Ok(t) = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH) {
        h.write_u128(t.as_nanos());
    }
    h.finish()
}

/// A Python seed as `u64`, or a `ValueError` naming the value.
fn seed_of(obj: &Bound<'_, PyAny>) -> PyResult<u64> {
    if obj.is_instance_of::<PyBool>() {
        return Err(PyValueError::new_err(format!(
            "seed must be a non-negative integer below 2**64, got {}",
            obj.repr()?
        )));
    }
    obj.extract::<u64>().map_err(|_| {
        let shown = obj
            .repr()
            .map(|r| r.to_string())
            .unwrap_or_else(|_| "?".into());
        PyValueError::new_err(format!(
            "seed must be a non-negative integer below 2**64, got {shown}"
        ))
    })
}

/// Converts a Python value (dict with string keys, list, tuple, str, int, float, bool, None)
/// into JSON, for configuration overrides and explicit states. `path` names the value in errors.
fn to_json(obj: &Bound<'_, PyAny>, path: &str) -> PyResult<Value> {
    if obj.is_none() {
        return Ok(Value::Null);
    }
    if let Ok(b) = obj.downcast::<PyBool>() {
        return Ok(Value::Bool(b.is_true()));
    }
    if obj.is_instance_of::<PyInt>() {
        if let Ok(i) = obj.extract::<i64>() {
            return Ok(Value::from(i));
        }
        if let Ok(u) = obj.extract::<u64>() {
            return Ok(Value::from(u));
        }
        return Err(PyValueError::new_err(format!(
            "{path}: integer {} does not fit in 64 bits",
            obj.repr()?
        )));
    }
    if obj.is_instance_of::<PyFloat>() {
        let f: f64 = obj.extract()?;
        return serde_json::Number::from_f64(f)
            .map(Value::Number)
            .ok_or_else(|| PyValueError::new_err(format!("{path}: {f} is not a finite number")));
    }
    if let Ok(s) = obj.downcast::<PyString>() {
        return Ok(Value::String(s.extract::<String>()?));
    }
    if let Ok(d) = obj.downcast::<PyDict>() {
        let mut m = serde_json::Map::new();
        for (k, v) in d.iter() {
            let key: String = k.extract().map_err(|_| {
                PyValueError::new_err(format!("{path}: dictionary keys must be strings"))
            })?;
            let sub = format!("{path}.{key}");
            m.insert(key, to_json(&v, &sub)?);
        }
        return Ok(Value::Object(m));
    }
    if obj.downcast::<PyList>().is_ok() || obj.downcast::<PyTuple>().is_ok() {
        let mut out = Vec::new();
        for (i, v) in obj.try_iter()?.enumerate() {
            out.push(to_json(&v?, &format!("{path}[{i}]"))?);
        }
        return Ok(Value::Array(out));
    }
    // NumPy scalars and arrays: through their Python equivalents.
    if obj.hasattr("tolist")? {
        let plain = obj.call_method0("tolist")?;
        if !plain.is(obj) {
            return to_json(&plain, path);
        }
    }
    Err(PyValueError::new_err(format!(
        "{path}: a value of type '{}' cannot be converted to JSON",
        obj.get_type().name()?
    )))
}

/// The `**config` keyword arguments as the registry's JSON overrides (`None` when empty).
fn overrides(config: Option<&Bound<'_, PyDict>>) -> PyResult<Option<Value>> {
    match config {
        Some(d) if !d.is_empty() => Ok(Some(to_json(d.as_any(), "config")?)),
        _ => Ok(None),
    }
}

/// Agent names: `mpe2`'s `speaker_0`/`listener_0` for the speaker–listener task, `agent_<i>`
/// everywhere else.
fn agent_names(spec: &EnvSpec) -> Vec<String> {
    if spec.name == "simple_speaker_listener" && spec.n_agents == 2 {
        return vec!["speaker_0".into(), "listener_0".into()];
    }
    (0..spec.n_agents).map(|i| format!("agent_{i}")).collect()
}

/// The text serde (and so the CLI, reading an actions file) gives a value that is not an
/// action index, e.g. ``invalid type: floating point `1.5`, expected usize``.
fn not_an_action(obj: &Bound<'_, PyAny>) -> String {
    let what = if obj.is_none() {
        "invalid type: null".to_string()
    } else if let Ok(b) = obj.downcast::<PyBool>() {
        format!("invalid type: boolean `{}`", b.is_true())
    } else if obj.is_instance_of::<PyInt>() {
        format!(
            "invalid value: integer `{}`",
            obj.str().map(|s| s.to_string()).unwrap_or_default()
        )
    } else if let Ok(s) = obj.downcast::<PyString>() {
        format!("invalid type: string {:?}", s.to_string_lossy())
    } else if is_numpy_bool(obj) {
        let b = obj.is_truthy().unwrap_or(false);
        format!("invalid type: boolean `{b}`")
    } else if obj.is_instance_of::<PyFloat>() || obj.hasattr("__float__").unwrap_or(false) {
        match obj.extract::<f64>() {
            Ok(f) if f.is_finite() && f == f.trunc() && f.abs() < 1e16 => {
                format!("invalid type: floating point `{f:.1}`")
            }
            Ok(f) => format!("invalid type: floating point `{f}`"),
            Err(_) => "invalid type: floating point".to_string(),
        }
    } else if obj.downcast::<PyDict>().is_ok() {
        "invalid type: map".to_string()
    } else if obj.downcast::<PyList>().is_ok() || obj.downcast::<PyTuple>().is_ok() {
        "invalid type: sequence".to_string()
    } else {
        let t = obj
            .get_type()
            .name()
            .map(|n| n.to_string())
            .unwrap_or_else(|_| "object".into());
        format!("invalid type: {t}")
    };
    format!("{what}, expected usize")
}

/// Whether `obj` is a NumPy `bool_` (named `bool` in NumPy 2, `bool_` before).
fn is_numpy_bool(obj: &Bound<'_, PyAny>) -> bool {
    let t = obj.get_type();
    let module = t
        .getattr("__module__")
        .and_then(|m| m.extract::<String>())
        .unwrap_or_default();
    let name = t.name().map(|n| n.to_string()).unwrap_or_default();
    module == "numpy" && (name == "bool" || name == "bool_")
}

/// One action: an `int` or NumPy integer in `0..n_actions`. `bool` and floats are rejected, as
/// the CLI's JSON actions files reject `true` and `1.0`.
fn action_of(
    obj: &Bound<'_, PyAny>,
    spec: &EnvSpec,
    agent: usize,
    name: &Bound<'_, PyString>,
    numpy_bool: &Bound<'_, PyAny>,
) -> PyResult<usize> {
    let fail = |msg: String| PyValueError::new_err(format!("{}: {msg}", spec.name));
    // NumPy 1.x and 2.0 still let `bool_` act as an index (deprecated): reject it first.
    if obj.is_instance_of::<PyBool>()
        || obj.is_instance_of::<PyFloat>()
        || obj.get_type().is(numpy_bool)
    {
        return Err(fail(format!("action of {name}: {}", not_an_action(obj))));
    }
    match obj.extract::<i64>() {
        Ok(a) if a >= 0 => {
            let a = a as usize;
            if a >= spec.n_actions[agent] {
                Err(value_error(EnvError::ActionOutOfRange {
                    env: spec.name.clone(),
                    agent,
                    action: a,
                    n_actions: spec.n_actions[agent],
                }))
            } else {
                Ok(a)
            }
        }
        Ok(a) => Err(fail(format!(
            "action of {name}: invalid value: integer `{a}`, expected usize"
        ))),
        Err(_) => {
            // NumPy's bool_ has no __index__; big Python ints do not fit i64.
            Err(fail(format!("action of {name}: {}", not_an_action(obj))))
        }
    }
}

/// One Chorus environment driven through PettingZoo's Parallel API dictionaries. Used by
/// `chorus.ParallelEnv`; not meant to be used directly.
#[pyclass(module = "chorus._chorus")]
pub struct ParallelCore {
    /// The environment (behind a mutex only so that the class is `Sync`; `&mut self` methods
    /// reach it without locking).
    env: Mutex<Box<dyn Env>>,
    spec: EnvSpec,
    names: Vec<Py<PyString>>,
    obs: Vec<f32>,
    rewards: Vec<f32>,
    actions: Vec<usize>,
    state: Vec<f32>,
    tokens: Vec<u32>,
    has_oracle: bool,
    /// Seeds the episodes of `reset(seed=None)`.
    seeds: Option<Rng>,
    /// The current episode is running (reset called, not yet terminated or truncated).
    live: bool,
    /// `reset` was called at least once.
    started: bool,
    /// Keys of the info dictionaries.
    k_tokens: Py<PyString>,
    k_text: Py<PyString>,
    /// `numpy.bool_`, rejected as an action.
    numpy_bool: Py<PyAny>,
}

impl ParallelCore {
    fn env(&mut self) -> &mut Box<dyn Env> {
        self.env.get_mut().unwrap_or_else(|e| e.into_inner())
    }

    /// `{agent: obs}` for every agent, copies of the observation rows without padding.
    fn obs_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        let s = &self.spec;
        for (i, name) in self.names.iter().enumerate() {
            let row = &self.obs[i * s.obs_stride..i * s.obs_stride + s.obs_dims[i]];
            d.set_item(name.bind(py), PyArray1::from_slice(py, row))?;
        }
        Ok(d)
    }

    /// `{agent: info}`: empty dictionaries, plus the oracle's sentence where the task has one.
    fn infos_dict<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for i in 0..self.names.len() {
            let info = PyDict::new(py);
            if self.has_oracle {
                let (stride, dim) = (self.spec.obs_stride, self.spec.obs_dims[i]);
                let env = self.env.get_mut().unwrap_or_else(|e| e.into_inner());
                if let Some(oracle) = env.oracle() {
                    self.tokens.fill(0);
                    oracle.describe(&self.obs[i * stride..i * stride + dim], &mut self.tokens);
                    let text = oracle.decode(&self.tokens);
                    let ids: Vec<i64> = self.tokens.iter().map(|&t| t as i64).collect();
                    info.set_item(self.k_tokens.bind(py), PyArray1::from_vec(py, ids))?;
                    info.set_item(self.k_text.bind(py), text)?;
                }
            }
            d.set_item(self.names[i].bind(py), info)?;
        }
        Ok(d)
    }
}

#[pymethods]
impl ParallelCore {
    /// Builds environment `name` with `preset` (default: the registry's first) and the
    /// configuration overrides `config` (a dict merged into the preset's configuration).
    #[new]
    #[pyo3(signature = (name, preset=None, config=None))]
    fn new(
        py: Python<'_>,
        name: &str,
        preset: Option<&str>,
        config: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let o = overrides(config)?;
        let env = chorus_zoo::make_with(name, preset, o.as_ref()).map_err(value_error)?;
        let spec = env.spec().clone();
        let (has_oracle, slots) = match env.oracle() {
            Some(o) => (true, o.max_len() + 1),
            None => (false, 0),
        };
        let names = agent_names(&spec)
            .iter()
            .map(|n| PyString::intern(py, n).unbind())
            .collect();
        Ok(Self {
            obs: vec![0.0; spec.obs_len()],
            rewards: vec![0.0; spec.n_agents],
            actions: vec![0; spec.n_agents],
            state: vec![0.0; spec.state_dim],
            tokens: vec![0; slots],
            has_oracle,
            names,
            env: Mutex::new(env),
            spec,
            seeds: None,
            live: false,
            started: false,
            k_tokens: PyString::intern(py, "oracle_tokens").unbind(),
            k_text: PyString::intern(py, "oracle_text").unbind(),
            numpy_bool: py.import("numpy")?.getattr("bool_")?.unbind(),
        })
    }

    /// The agents' names, in the environment's agent order.
    #[getter]
    fn agent_names(&self, py: Python<'_>) -> Vec<Py<PyString>> {
        self.names.iter().map(|n| n.clone_ref(py)).collect()
    }

    /// The environment's sizes and metadata as a dict (`name`, `n_agents`, `obs_dims`,
    /// `obs_stride`, `n_actions`, `state_dim`, `max_steps`, `per_agent_rewards`,
    /// `action_names`).
    #[getter]
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        spec_dict(py, &self.spec)
    }

    /// The oracle's vocabulary (token id → word), or `None` for tasks without a language.
    #[getter]
    fn oracle_vocab(&mut self) -> Option<Vec<String>> {
        self.env()
            .oracle()
            .map(|o| o.vocab().iter().map(|w| w.to_string()).collect())
    }

    /// Whether an episode is running (reset was called and it has not ended).
    #[getter]
    fn live(&self) -> bool {
        self.live
    }

    /// Starts an episode and returns `(observations, infos)`. With `seed`, the episode is
    /// `chorus env rollout --seed SEED`'s; without, the next seed of the stream the last seed
    /// started (a random one if the environment was never seeded). With `state` (a dict in the
    /// environment's state format), the episode starts from that state.
    #[pyo3(signature = (seed=None, state=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<&Bound<'py, PyAny>>,
        state: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        // A failed reset (bad seed or state) leaves no episode running.
        self.live = false;
        let episode_seed = match seed {
            Some(s) if !s.is_none() => {
                let s = seed_of(s)?;
                self.seeds = Some(Rng::new(s));
                s
            }
            _ => self
                .seeds
                .get_or_insert_with(|| Rng::new(entropy_seed()))
                .next_u64(),
        };
        let state = match state {
            Some(s) if !s.is_none() => Some(to_json(s, "state")?),
            _ => None,
        };
        let mut obs = std::mem::take(&mut self.obs);
        let r = match &state {
            None => {
                self.env().reset(episode_seed, &mut obs);
                Ok(())
            }
            Some(st) => self.env().reset_to_json(st, episode_seed, &mut obs),
        };
        self.obs = obs;
        r.map_err(value_error)?;
        self.live = true;
        self.started = true;
        let o = self.obs_dict(py)?;
        let i = self.infos_dict(py)?;
        Ok((o, i))
    }

    /// Steps with `actions` (`{agent: int}`, one entry per live agent) and returns
    /// `(observations, rewards, terminations, truncations, infos)`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<(
        Bound<'py, PyDict>,
        Bound<'py, PyDict>,
        Bound<'py, PyDict>,
        Bound<'py, PyDict>,
        Bound<'py, PyDict>,
    )> {
        if !self.live {
            let why = if self.started {
                "the episode has ended"
            } else {
                "reset() was never called"
            };
            return Err(PyValueError::new_err(format!(
                "{}: step() called but {why}; call reset() first",
                self.spec.name
            )));
        }
        let actions = actions.downcast::<PyDict>().map_err(|_| {
            PyValueError::new_err(format!(
                "{}: actions must be a dict {{agent: action}}, got {}",
                self.spec.name,
                actions
                    .get_type()
                    .name()
                    .map(|n| n.to_string())
                    .unwrap_or_default()
            ))
        })?;
        let mut found = 0;
        for i in 0..self.names.len() {
            if let Some(a) = actions.get_item(self.names[i].bind(py))? {
                let (name, nb) = (self.names[i].bind(py), self.numpy_bool.bind(py));
                self.actions[i] = action_of(&a, &self.spec, i, name, nb)?;
                found += 1;
            }
        }
        if found != self.names.len() || actions.len() != found {
            // An unknown key first (it names the problem better), then the CLI's count message.
            for (k, _) in actions.iter() {
                let known = self.names.iter().any(|n| k.eq(n.bind(py)).unwrap_or(false));
                if !known {
                    let all: Vec<String> =
                        self.names.iter().map(|n| n.bind(py).to_string()).collect();
                    return Err(PyKeyError::new_err(format!(
                        "{}: unknown agent {}; agents: {}",
                        self.spec.name,
                        k.repr()?,
                        all.join(", ")
                    )));
                }
            }
            return Err(PyKeyError::new_err(
                EnvError::WrongActionCount {
                    env: self.spec.name.clone(),
                    expected: self.names.len(),
                    got: found,
                }
                .to_string(),
            ));
        }
        let (mut obs, mut rewards, acts) = (
            std::mem::take(&mut self.obs),
            std::mem::take(&mut self.rewards),
            std::mem::take(&mut self.actions),
        );
        let out = self.env().try_step(&acts, &mut obs, &mut rewards);
        (self.obs, self.rewards, self.actions) = (obs, rewards, acts);
        let out = out.map_err(value_error)?;
        self.live = !out.done();
        let obs = self.obs_dict(py)?;
        let rew = PyDict::new(py);
        let term = PyDict::new(py);
        let trunc = PyDict::new(py);
        for (i, name) in self.names.iter().enumerate() {
            let n = name.bind(py);
            rew.set_item(n, self.rewards[i] as f64)?;
            term.set_item(n, out.terminated)?;
            trunc.set_item(n, out.truncated)?;
        }
        let infos = self.infos_dict(py)?;
        Ok((obs, rew, term, trunc, infos))
    }

    /// The global state (`spec["state_dim"]` values, float32) of the current step.
    fn state<'py>(&mut self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        let (obs, mut out) = (
            std::mem::take(&mut self.obs),
            std::mem::take(&mut self.state),
        );
        self.env().global_state(&obs, &mut out);
        let arr = PyArray1::from_slice(py, &out);
        (self.obs, self.state) = (obs, out);
        arr
    }

    /// The environment's full dynamic state in its documented JSON format, as a JSON string.
    fn state_json(&mut self) -> String {
        self.env().state_json().to_string()
    }

    /// The current state drawn as an RGB image, a `uint8` array `[height, width, 3]`.
    fn render<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let f = self.env().render();
        let (h, w) = (f.height as usize, f.width as usize);
        let arr = PyArray1::from_vec(py, f.rgb);
        Ok(arr.reshape([h, w, 3])?.into_any())
    }
}

fn spec_dict<'py>(py: Python<'py>, s: &EnvSpec) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("name", &s.name)?;
    d.set_item("n_agents", s.n_agents)?;
    d.set_item("obs_dims", s.obs_dims.clone())?;
    d.set_item("obs_stride", s.obs_stride)?;
    d.set_item("n_actions", s.n_actions.clone())?;
    d.set_item("state_dim", s.state_dim)?;
    d.set_item("max_steps", s.max_steps)?;
    d.set_item("per_agent_rewards", s.per_agent_rewards)?;
    d.set_item("action_names", s.action_names.clone())?;
    Ok(d)
}

/// Every environment and its presets, `{name: [preset, ...]}` with the default preset first,
/// in `chorus env list` order.
#[pyfunction]
fn list_envs(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let d = PyDict::new(py);
    for name in chorus_zoo::names() {
        d.set_item(name, chorus_zoo::presets(name).map_err(value_error)?)?;
    }
    Ok(d)
}

/// The sizes of `name`/`preset` with `config` overrides, as `ParallelCore.spec` gives them.
#[pyfunction]
#[pyo3(signature = (name, preset=None, **config))]
fn spec<'py>(
    py: Python<'py>,
    name: &str,
    preset: Option<&str>,
    config: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyDict>> {
    let o = overrides(config)?;
    let env = chorus_zoo::make_with(name, preset, o.as_ref()).map_err(value_error)?;
    spec_dict(py, env.spec())
}

/// `B` copies of one environment stepped together: Chorus' batched runner
/// (`chorus_env::batch::VecEnv`) read through NumPy arrays.
///
/// `obs`, `final_obs`, `rewards`, `team_reward`, `terminated`, `truncated`, `episode_return`
/// and `episode_len` are read-only NumPy *views* of the runner's own buffers: no copy is made,
/// and every `step`/`reset` overwrites them in place. Copy (`.copy()`) what must outlive the
/// next step.
#[pyclass(module = "chorus._chorus", name = "VecEnv")]
pub struct PyVecEnv {
    inner: Mutex<VecEnv<Box<dyn Env>>>,
    spec: EnvSpec,
    actions: Vec<usize>,
    started: bool,
}

/// A read-only NumPy view of `len` elements at `ptr`, shaped `shape`, kept alive by `owner`.
///
/// # Safety
/// `ptr..ptr + len` must stay allocated while `owner` lives.
unsafe fn view<'py, T: Element, const N: usize>(
    owner: &Bound<'py, PyAny>,
    ptr: *const T,
    shape: [usize; N],
) -> Bound<'py, PyAny> {
    let arr = match N {
        1 => {
            let v = ArrayView1::from_shape_ptr(shape[0], ptr);
            PyArray::borrow_from_array(&v, owner.clone()).into_any()
        }
        2 => {
            let v = ArrayView2::from_shape_ptr((shape[0], shape[1]), ptr);
            PyArray::borrow_from_array(&v, owner.clone()).into_any()
        }
        _ => {
            let v = ArrayView3::from_shape_ptr((shape[0], shape[1], shape[2]), ptr);
            PyArray::borrow_from_array(&v, owner.clone()).into_any()
        }
    };
    let untyped = arr.downcast_unchecked::<PyUntypedArray>();
    (*untyped.as_array_ptr()).flags &= !NPY_ARRAY_WRITEABLE;
    arr
}

/// Copies validated actions (`0 <= x < limits[agent]`) row by row into `out`, or returns the
/// copy, agent and value of the first one out of range: the hot loop only compares, the caller
/// words the error. A C-contiguous array (what NumPy makes unless sliced) is read as one slice:
/// ndarray's strided iterators cost several times more per element.
fn convert_actions<T>(
    actions: ArrayView2<'_, T>,
    limits: &[usize],
    out: &mut [usize],
) -> Result<(), (usize, usize, i128)>
where
    T: Copy + TryInto<usize> + Into<i128>,
{
    let n = limits.len();
    let out = out.chunks_exact_mut(n).enumerate();
    match actions.as_slice() {
        Some(xs) => {
            for (xs, (copy, out)) in xs.chunks_exact(n).zip(out) {
                convert_row(copy, xs.iter().copied(), limits, out)?;
            }
        }
        None => {
            for (row, (copy, out)) in actions.rows().into_iter().zip(out) {
                convert_row(copy, row.iter().copied(), limits, out)?;
            }
        }
    }
    Ok(())
}

/// One copy's row of [`convert_actions`].
#[inline(always)]
fn convert_row<T>(
    copy: usize,
    row: impl Iterator<Item = T>,
    limits: &[usize],
    out: &mut [usize],
) -> Result<(), (usize, usize, i128)>
where
    T: Copy + TryInto<usize> + Into<i128>,
{
    for (agent, ((x, o), &limit)) in row.zip(out).zip(limits).enumerate() {
        match x.try_into() {
            Ok(v) if v < limit => *o = v,
            _ => return Err((copy, agent, x.into())),
        }
    }
    Ok(())
}

/// Reads an integer NumPy array (any integer dtype; lists go through `numpy.asarray`) of shape
/// `[B, n]` into `out`, validating every action.
fn read_actions(
    obj: &Bound<'_, PyAny>,
    spec: &EnvSpec,
    b: usize,
    out: &mut [usize],
) -> PyResult<()> {
    let py = obj.py();
    let n = spec.n_agents;
    let arr = if obj.downcast::<PyUntypedArray>().is_ok() {
        obj.clone()
    } else {
        py.import("numpy")?.call_method1("asarray", (obj,))?
    };
    let shape_err = |got: String| {
        PyValueError::new_err(format!(
            "{}: actions must be an integer array of shape [n_envs, n_agents] = [{b}, {n}], got {got}",
            spec.name
        ))
    };
    let untyped = arr
        .downcast::<PyUntypedArray>()
        .map_err(|_| shape_err("a value numpy cannot read".into()))?;
    if untyped.shape() != [b, n] {
        return Err(shape_err(format!("shape {:?}", untyped.shape())));
    }
    macro_rules! read_as {
        ($($t:ty),*) => {{
            $(
                if let Ok(a) = arr.extract::<PyReadonlyArray2<$t>>() {
                    if let Err((copy, agent, x)) = convert_actions(a.as_array(), &spec.n_actions, out) {
                        let msg = if x < 0 {
                            format!("{}: action of agent {agent}: invalid value: integer `{x}`, expected usize", spec.name)
                        } else {
                            EnvError::ActionOutOfRange {
                                env: spec.name.clone(),
                                agent,
                                action: usize::try_from(x).unwrap_or(usize::MAX),
                                n_actions: spec.n_actions[agent],
                            }
                            .to_string()
                        };
                        return Err(PyValueError::new_err(format!("copy {copy}: {msg}")));
                    }
                    return Ok(());
                }
            )*
        }};
    }
    read_as!(i64, i32, u8, u32, u64, i16, u16, i8);
    let dtype = untyped.dtype().str()?.to_string();
    Err(shape_err(format!("dtype {dtype}")))
}

#[pymethods]
impl PyVecEnv {
    /// `n_envs` copies of `name`/`preset` (with `config` overrides) stepped on `threads`
    /// threads (results are identical for any thread count).
    #[new]
    #[pyo3(signature = (name, n_envs, preset=None, threads=1, **config))]
    fn new(
        name: &str,
        n_envs: i64,
        preset: Option<&str>,
        threads: i64,
        config: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        if n_envs < 1 {
            return Err(PyValueError::new_err(format!(
                "n_envs must be at least 1, got {n_envs}"
            )));
        }
        if threads < 1 {
            return Err(PyValueError::new_err(format!(
                "threads must be at least 1, got {threads}"
            )));
        }
        let (n_envs, threads) = (n_envs as usize, threads as usize);
        let o = overrides(config)?;
        let v = chorus_zoo::make_batch(name, preset, o.as_ref(), n_envs, threads)
            .map_err(value_error)?;
        let spec = v.spec().clone();
        Ok(Self {
            actions: vec![0; n_envs * spec.n_agents],
            inner: Mutex::new(v),
            spec,
            started: false,
        })
    }

    /// Number of copies.
    #[getter]
    fn n_envs(&self) -> usize {
        self.actions.len() / self.spec.n_agents
    }

    /// Agents per copy.
    #[getter]
    fn n_agents(&self) -> usize {
        self.spec.n_agents
    }

    /// Width of an observation row (the largest agent observation; shorter rows are
    /// zero-padded).
    #[getter]
    fn obs_dim(&self) -> usize {
        self.spec.obs_stride
    }

    /// Threads the batch is split over.
    #[getter]
    fn threads(&mut self) -> usize {
        self.inner
            .get_mut()
            .unwrap_or_else(|e| e.into_inner())
            .threads()
    }

    /// The environment's sizes and metadata (as `chorus.spec`).
    #[getter]
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        spec_dict(py, &self.spec)
    }

    /// Starts a fresh episode in every copy and returns `obs`. Copy `b`'s episodes are seeded
    /// from the `b`-th split of `Rng(seed)` (see `chorus_env::batch`); `seed=None` draws one.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(
        slf: &Bound<'py, Self>,
        seed: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let s = match seed {
            Some(s) if !s.is_none() => seed_of(s)?,
            _ => entropy_seed(),
        };
        let py = slf.py();
        {
            let mut this = slf.borrow_mut();
            this.started = true;
            let v = this.inner.get_mut().unwrap_or_else(|e| e.into_inner());
            py.allow_threads(|| v.reset(s));
        }
        Ok(slf.borrow().obs_view(slf.as_any()))
    }

    /// Steps every copy with `actions` (integers, shape `[n_envs, n_agents]`) with the GIL
    /// released, resets the copies whose episode ended, and returns
    /// `(obs, rewards, terminated, truncated)` (views; see the class docs).
    fn step<'py>(
        slf: &Bound<'py, Self>,
        actions: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let py = slf.py();
        {
            let mut guard = slf.borrow_mut();
            let this = &mut *guard;
            if !this.started {
                return Err(PyValueError::new_err(format!(
                    "{}: step() called but reset() was never called; call reset() first",
                    this.spec.name
                )));
            }
            let b = this.actions.len() / this.spec.n_agents;
            read_actions(actions, &this.spec, b, &mut this.actions)?;
            let acts = &this.actions;
            let v = this.inner.get_mut().unwrap_or_else(|e| e.into_inner());
            py.allow_threads(|| v.step(acts));
        }
        let me = slf.borrow();
        let owner = slf.as_any();
        PyTuple::new(
            py,
            [
                me.obs_view(owner),
                me.rewards_view(owner),
                me.flag_view(owner, true),
                me.flag_view(owner, false),
            ],
        )
    }

    /// Observations `[n_envs, n_agents, obs_dim]` (float32) to act on next; for a copy whose
    /// episode just ended, the first observation of its new episode.
    #[getter]
    fn obs<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyAny> {
        slf.borrow().obs_view(slf.as_any())
    }

    /// Last observations `[n_envs, n_agents, obs_dim]` of the episodes that ended in the
    /// latest step (valid only where `terminated | truncated`).
    #[getter]
    fn final_obs<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyAny> {
        let me = slf.borrow();
        let p = me.lock().final_obs().as_ptr();
        unsafe { view(slf.as_any(), p, me.obs_shape()) }
    }

    /// Per-agent rewards `[n_envs, n_agents]` (float32) of the latest step.
    #[getter]
    fn rewards<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyAny> {
        slf.borrow().rewards_view(slf.as_any())
    }

    /// Team rewards `[n_envs]` (float32) of the latest step.
    #[getter]
    fn team_reward<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyAny> {
        let me = slf.borrow();
        let p = me.lock().team_reward().as_ptr();
        unsafe { view(slf.as_any(), p, [me.n_envs()]) }
    }

    /// `[n_envs]` bool: the copy's episode reached a terminal state in the latest step.
    #[getter]
    fn terminated<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyAny> {
        slf.borrow().flag_view(slf.as_any(), true)
    }

    /// `[n_envs]` bool: the copy's episode was cut by the step limit in the latest step.
    #[getter]
    fn truncated<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyAny> {
        slf.borrow().flag_view(slf.as_any(), false)
    }

    /// `[n_envs]` float32: team return of the episode that ended in the latest step (valid
    /// where done).
    #[getter]
    fn episode_return<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyAny> {
        let me = slf.borrow();
        let p = me.lock().episode_return().as_ptr();
        unsafe { view(slf.as_any(), p, [me.n_envs()]) }
    }

    /// `[n_envs]` uint32: length of the episode that ended in the latest step (valid where
    /// done).
    #[getter]
    fn episode_len<'py>(slf: &Bound<'py, Self>) -> Bound<'py, PyAny> {
        let me = slf.borrow();
        let p = me.lock().episode_len().as_ptr();
        unsafe { view(slf.as_any(), p, [me.n_envs()]) }
    }

    /// Global states `[n_envs, state_dim]` (float32, a new array) of the current step.
    fn state<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let sd = self.spec.state_dim;
        let v = self.inner.get_mut().unwrap_or_else(|e| e.into_inner());
        let mut out = vec![0.0f32; v.len() * sd];
        for (b, env) in v.envs().iter().enumerate() {
            env.global_state(v.obs_of(b), &mut out[b * sd..(b + 1) * sd]);
        }
        let n = v.len();
        Ok(PyArray1::from_vec(py, out).reshape([n, sd])?.into_any())
    }
}

impl PyVecEnv {
    fn lock(&self) -> std::sync::MutexGuard<'_, VecEnv<Box<dyn Env>>> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn obs_shape(&self) -> [usize; 3] {
        [self.n_envs(), self.spec.n_agents, self.spec.obs_stride]
    }

    fn obs_view<'py>(&self, owner: &Bound<'py, PyAny>) -> Bound<'py, PyAny> {
        let p = self.lock().obs().as_ptr();
        // SAFETY: the batch's buffers are allocated once and never resized; `owner` keeps it.
        unsafe { view(owner, p, self.obs_shape()) }
    }

    fn rewards_view<'py>(&self, owner: &Bound<'py, PyAny>) -> Bound<'py, PyAny> {
        let p = self.lock().rewards().as_ptr();
        // SAFETY: as in `obs_view`.
        unsafe { view(owner, p, [self.n_envs(), self.spec.n_agents]) }
    }

    fn flag_view<'py>(&self, owner: &Bound<'py, PyAny>, terminated: bool) -> Bound<'py, PyAny> {
        let g = self.lock();
        let p = if terminated {
            g.terminated().as_ptr()
        } else {
            g.truncated().as_ptr()
        };
        drop(g);
        // SAFETY: as in `obs_view`; `bool` is one byte, 0 or 1, as NumPy's `bool_`.
        unsafe { view(owner, p, [self.n_envs()]) }
    }
}

/// Checks `name`/`preset`/`config` without keeping the environment: raises the `ValueError`
/// the constructors would.
#[pyfunction]
#[pyo3(signature = (name, preset=None, **config))]
fn check_config(
    name: &str,
    preset: Option<&str>,
    config: Option<&Bound<'_, PyDict>>,
) -> PyResult<()> {
    let o = overrides(config)?;
    chorus_zoo::reward_bounds(name, preset, o.as_ref()).map_err(value_error)?;
    Ok(())
}

/// The native module `chorus._chorus`.
#[pymodule]
fn _chorus(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<ParallelCore>()?;
    m.add_class::<PyVecEnv>()?;
    m.add_function(wrap_pyfunction!(list_envs, m)?)?;
    m.add_function(wrap_pyfunction!(spec, m)?)?;
    m.add_function(wrap_pyfunction!(check_config, m)?)?;
    Ok(())
}
