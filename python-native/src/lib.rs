//! `tissue_scan_gym._native`: the simulation core in the Python process, the default backend
//! of `TissueScanEnv` and `TissueScanVectorEnv` (the gRPC path stays for remote servers).
//!
//! The gRPC backend's meaning is kept by reusing its one wire <-> domain boundary
//! (`tissuescan_proto::convert`): the configuration arrives as an encoded `EnvConfig` and is
//! checked by the server's own conversion, the spec and each info leave as encoded `EnvSpec` and
//! `Info` messages that the Python side reads with the same code as the server's answers, and
//! errors map through the server's status table (INVALID_ARGUMENT raises `ValueError`, anything
//! else `TissueScanError`). Only the observations take a shorter road: numpy arrays that own the
//! rendered buffers, handed over without a copy.
//!
//! Stepping releases the GIL. A panic inside closes that environment and raises
//! `TissueScanError` naming it; the process carries on. The renderer's devices and the tissues
//! are loaded once per process (a forked worker opens its own: a device does not survive fork).

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use prost::Message;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use tissue_scan_core::error::panic_message;
use tissue_scan_core::{
    DepthDtype, EnvConfig, EnvError, EnvSpec, GpuContext, Observation, ResetOptions, StepInfo, TissueLibrary,
    TissueScanEnv, VectorStep,
};
use tissuescan_proto::convert;
use tissuescan_proto::v1 as pb;

/// What every environment of a process shares: the tissues and the renderer's devices.
struct Shared {
    pid: u32,
    assets: PathBuf,
    library: Arc<TissueLibrary>,
    gpus: Vec<Arc<GpuContext>>,
    next_gpu: AtomicUsize,
}

static SHARED: Mutex<Option<Arc<Shared>>> = Mutex::new(None);

/// This process's tissues and devices, loaded on first use (again after a fork, or for another
/// assets folder).
fn shared(assets: Option<PathBuf>) -> Result<Arc<Shared>, EnvError> {
    let assets = assets.unwrap_or_else(TissueLibrary::default_dir);
    let mut slot = SHARED.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(s) = slot.as_ref().filter(|s| s.pid == std::process::id() && s.assets == assets) {
        return Ok(s.clone());
    }
    // As the server does: lavapipe's per-frame memory stays in the process instead of costing
    // fresh zeroed pages every frame (a third of a step otherwise).
    tissue_scan_core::render::keep_freed_memory();
    let library = Arc::new(TissueLibrary::load(&assets)?);
    let gpus = GpuContext::per_core(&library, None)?;
    let s = Arc::new(Shared { pid: std::process::id(), assets, library, gpus, next_gpu: AtomicUsize::new(0) });
    if let Some(inherited) = slot.replace(s.clone()).filter(|old| old.pid != std::process::id()) {
        // A fork's copy of the parent's devices: dropping it would wait for queues whose driver
        // threads stayed in the parent (forever, on lavapipe).
        std::mem::forget(inherited);
    }
    Ok(s)
}

impl Shared {
    /// A new environment, on the next device round-robin (as the server spreads its sessions).
    fn env(&self, config: &EnvConfig) -> Result<TissueScanEnv, EnvError> {
        let gpu = self.gpus[self.next_gpu.fetch_add(1, Ordering::Relaxed) % self.gpus.len()].clone();
        Ok(TissueScanEnv::new(config.clone(), self.library.clone())?.with_renderer(gpu))
    }
}

/// The Python exception of a status, as the gRPC backend raises it.
fn status_error(py: Python<'_>, status: &tonic::Status) -> PyErr {
    if status.code() == tonic::Code::InvalidArgument {
        return PyValueError::new_err(status.message().to_string());
    }
    tissue_scan_error(py, status.message().to_string())
}

/// The Python exception of a domain error.
fn env_error(py: Python<'_>, e: EnvError) -> PyErr {
    status_error(py, &convert::status(e))
}

/// `tissue_scan_gym.backend.TissueScanError(message)` (the package is imported before this module).
fn tissue_scan_error(py: Python<'_>, message: String) -> PyErr {
    match py.import("tissue_scan_gym.backend").and_then(|m| m.getattr("TissueScanError")) {
        Ok(class) => PyErr::from_type(class.cast_into().expect("TissueScanError is a type"), message),
        Err(e) => e,
    }
}

/// `f` with the GIL released; a panic inside becomes the message of the failure.
fn run_detached<T: Send>(py: Python<'_>, f: impl FnOnce() -> T + Send) -> Result<T, String> {
    py.detach(|| std::panic::catch_unwind(std::panic::AssertUnwindSafe(f))).map_err(|panic| panic_message(&*panic))
}

/// The configuration an encoded `EnvConfig` asks for, checked as the server checks it.
fn config_from(py: Python<'_>, encoded: &[u8]) -> PyResult<EnvConfig> {
    let wire = pb::EnvConfig::decode(encoded).map_err(|e| PyValueError::new_err(format!("invalid `config`: {e}")))?;
    convert::env_config(&wire).map_err(|s| status_error(py, &s))
}

/// The tissue override of a reset ("" or None: none), parsed as the server parses it.
fn reset_options(py: Python<'_>, tissue: Option<&str>) -> PyResult<ResetOptions> {
    let wire = pb::ResetOptions { tissue: tissue.unwrap_or_default().to_string() };
    Ok(ResetOptions { tissue: convert::reset_tissue(Some(&wire)).map_err(|s| status_error(py, &s))? })
}

fn info_bytes<'py>(py: Python<'py>, info: &StepInfo, episode_seed: u64) -> Bound<'py, PyBytes> {
    PyBytes::new(py, &convert::pb_info(info, episode_seed).encode_to_vec())
}

/// Observations as numpy arrays stacked over `observations` (`batch`: with a leading axis of
/// their number; else the one observation's own shapes), each owning its buffer: one
/// observation's buffers are moved in, a batch's copied once into one buffer each.
fn observation_dict<'py>(
    py: Python<'py>,
    observations: Vec<Observation>,
    depth_dtype: DepthDtype,
    batch: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let n = observations.len();
    let lead: Vec<usize> = if batch { vec![n] } else { vec![] };
    let shape = |tail: &[usize]| [lead.as_slice(), tail].concat();
    let out = PyDict::new(py);
    let positions: Vec<f32> = observations.iter().flat_map(|o| o.position).collect();
    out.set_item("position", PyArray1::from_vec(py, positions).reshape(shape(&[3]))?)?;
    let images: Vec<_> = observations.into_iter().filter_map(|o| o.images).collect();
    if images.len() != n || n == 0 {
        return Ok(out);
    }
    let side = images[0].size as usize;
    let has_depth = images.iter().all(|i| i.depth.is_some());
    let (rgb, depth) = if n == 1 {
        let image = images.into_iter().next().expect("one image");
        (image.rgb, image.depth.unwrap_or_default())
    } else {
        let (mut rgb, mut depth) = (Vec::with_capacity(n * side * side * 3), Vec::new());
        for image in &images {
            rgb.extend_from_slice(&image.rgb);
            depth.extend_from_slice(image.depth.as_deref().unwrap_or_default());
        }
        (rgb, depth)
    };
    out.set_item("rgb", PyArray1::from_vec(py, rgb).reshape(shape(&[side, side, 3]))?)?;
    if has_depth {
        let depth_shape = shape(&[side, side, 1]);
        match depth_dtype {
            DepthDtype::Float32 => out.set_item("depth", PyArray1::from_vec(py, depth).reshape(depth_shape)?)?,
            DepthDtype::Uint16 => {
                out.set_item("depth", PyArray1::from_vec(py, DepthDtype::millimetres(&depth)).reshape(depth_shape)?)?
            }
        }
    }
    Ok(out)
}

/// A native object that closing, or a failure inside it, empties: calls on it then raise.
struct Slot<T> {
    value: Mutex<Option<T>>,
    /// What it is, for messages ("environment", "vector environment", "environment pool").
    name: &'static str,
}

impl<T: Send> Slot<T> {
    fn new(value: T, name: &'static str) -> Self {
        Slot { value: Mutex::new(Some(value)), name }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Option<T>> {
        self.value.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// `f` on the open value with the GIL released. A failure inside (a panic, or
    /// `EnvError::Failed`) closes it and raises `TissueScanError` naming what failed; bad input
    /// raises as the gRPC backend raises it.
    fn with<R: Send>(&self, py: Python<'_>, f: impl FnOnce(&mut T) -> Result<R, EnvError> + Send) -> PyResult<R> {
        let mut guard = self.lock();
        let Some(value) = guard.as_mut() else {
            return Err(tissue_scan_error(py, format!("the {} is closed", self.name)));
        };
        match run_detached(py, || f(value)) {
            Ok(Ok(result)) => Ok(result),
            Ok(Err(EnvError::Failed(what))) | Err(what) => {
                guard.take();
                Err(tissue_scan_error(py, format!("the {} failed and was closed: {what}", self.name)))
            }
            Ok(Err(e)) => Err(env_error(py, e)),
        }
    }

    /// Frees the value (with the GIL released: a pool joins its threads); later calls raise.
    fn close(&self, py: Python<'_>) {
        let value = self.lock().take();
        py.detach(move || drop(value));
    }

    fn closed(&self) -> bool {
        self.lock().is_none()
    }
}

/// `num_envs` environments of the encoded `EnvConfig` `config` with the tissues of `assets`
/// (None: `$TISSUE_SCAN_ASSETS` or the workspace's), made with the GIL released; `build` makes
/// the native object of them. Returns it with the encoded `EnvSpec` (its `env_id` empty) and
/// the configuration.
fn open_envs<T: Send>(
    py: Python<'_>,
    config: &[u8],
    num_envs: usize,
    assets: Option<PathBuf>,
    build: impl FnOnce(Vec<TissueScanEnv>) -> Result<T, EnvError> + Send,
) -> PyResult<(T, Vec<u8>, EnvConfig)> {
    let config = config_from(py, config)?;
    tissue_scan_core::vector::check_count(num_envs).map_err(|e| env_error(py, e))?;
    let made = run_detached(py, || {
        let shared = shared(assets)?;
        let envs = (0..num_envs).map(|_| shared.env(&config)).collect::<Result<Vec<_>, _>>()?;
        let spec = EnvSpec::new(envs[0].config(), &envs[0].workspace());
        Ok((build(envs)?, spec))
    });
    match made {
        Ok(Ok((value, spec))) => Ok((value, convert::pb_spec("", &spec).encode_to_vec(), config)),
        Ok(Err(e)) => Err(env_error(py, e)),
        Err(what) => Err(tissue_scan_error(py, format!("creating the environments failed: {what}"))),
    }
}

/// Actions as a `(n, 3)` float32 array, `n` the number expected (`per` says of what).
fn actions_from(actions: PyReadonlyArray2<'_, f32>, n: usize, per: &str) -> PyResult<Vec<[f32; 3]>> {
    let shape = actions.shape().to_vec();
    if shape != [n, 3] {
        return Err(PyValueError::new_err(format!("invalid `actions`: shape {shape:?}, expected [{n}, 3] ({per})")));
    }
    Ok(actions.as_array().outer_iter().map(|a| [a[0], a[1], a[2]]).collect())
}

/// One environment in this process.
#[pyclass(module = "tissue_scan_gym._native")]
struct Env {
    env: Slot<TissueScanEnv>,
    spec: Vec<u8>,
    depth_dtype: DepthDtype,
    /// Test hook: a reset with this seed panics inside (proves that a failure stays contained).
    panic_on_seed: Option<u64>,
}

#[pymethods]
impl Env {
    /// An environment of the encoded `EnvConfig` `config`, with the tissues of `assets` (None:
    /// `$TISSUE_SCAN_ASSETS` or the workspace's).
    #[new]
    #[pyo3(signature = (config, assets=None, panic_on_seed=None))]
    fn new(py: Python<'_>, config: &[u8], assets: Option<PathBuf>, panic_on_seed: Option<u64>) -> PyResult<Self> {
        let first = |envs: Vec<TissueScanEnv>| Ok(envs.into_iter().next().expect("one environment"));
        let (env, spec, config) = open_envs(py, config, 1, assets, first)?;
        Ok(Env { env: Slot::new(env, "environment"), spec, depth_dtype: config.depth_dtype, panic_on_seed })
    }

    /// The encoded `EnvSpec` (its `env_id` empty).
    fn spec<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.spec)
    }

    /// Starts an episode: the observation and the encoded `Info`.
    #[pyo3(signature = (seed, tissue=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: u64,
        tissue: Option<&str>,
    ) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyBytes>)> {
        let options = reset_options(py, tissue)?;
        let panic_on_seed = self.panic_on_seed;
        let (observation, info, episode_seed) = self.env.with(py, |env| {
            if panic_on_seed == Some(seed) {
                panic!("injected failure (panic_on_seed)");
            }
            let (o, i) = env.reset(Some(seed), &options)?;
            Ok((o, i, env.episode_seed()?))
        })?;
        Ok((observation_dict(py, vec![observation], self.depth_dtype, false)?, info_bytes(py, &info, episode_seed)))
    }

    /// One step towards `action` (3 float32): observation, reward, terminated, truncated and the
    /// encoded `Info`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<(Bound<'py, PyDict>, f64, bool, bool, Bound<'py, PyBytes>)> {
        let action = action.as_slice().map_err(|e| PyValueError::new_err(format!("invalid `action`: {e}")))?.to_vec();
        let (r, episode_seed) = self.env.with(py, |env| Ok((env.step(&action)?, env.episode_seed()?)))?;
        let info = info_bytes(py, &r.info, episode_seed);
        Ok((
            observation_dict(py, vec![r.observation], self.depth_dtype, false)?,
            r.reward,
            r.terminated,
            r.truncated,
            info,
        ))
    }

    /// The expert's next `steps` targets, float32 `(steps, 3)`.
    fn expert_targets<'py>(&self, py: Python<'py>, steps: usize) -> PyResult<Bound<'py, PyAny>> {
        let targets = self.env.with(py, |env| env.expert_targets(steps))?;
        Ok(PyArray1::from_vec(py, targets.concat()).reshape([steps, 3])?.into_any())
    }

    /// The overview image, uint8 `(height, width, 3)`.
    fn render<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let image = self.env.with(py, |env| env.render_overview())?;
        let shape = [image.height as usize, image.width as usize, 3];
        Ok(PyArray1::from_vec(py, image.data).reshape(shape)?.into_any())
    }

    /// Frees the environment; later calls raise.
    fn close(&self, py: Python<'_>) {
        self.env.close(py);
    }

    /// Whether it is closed (by `close` or a failure).
    #[getter]
    fn closed(&self) -> bool {
        self.env.closed()
    }
}

type StepArrays<'py> =
    (Bound<'py, PyDict>, Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyList>);

/// Steps as batched arrays: observations, rewards, terminated, truncated, encoded infos.
fn step_arrays<'py>(py: Python<'py>, steps: Vec<VectorStep>, depth_dtype: DepthDtype) -> PyResult<StepArrays<'py>> {
    let rewards: Vec<f64> = steps.iter().map(|s| s.result.reward).collect();
    let terminated: Vec<bool> = steps.iter().map(|s| s.result.terminated).collect();
    let truncated: Vec<bool> = steps.iter().map(|s| s.result.truncated).collect();
    let infos = PyList::new(py, steps.iter().map(|s| info_bytes(py, &s.result.info, s.episode_seed)))?;
    let observations = steps.into_iter().map(|s| s.result.observation).collect();
    Ok((
        observation_dict(py, observations, depth_dtype, true)?,
        PyArray1::from_vec(py, rewards).into_any(),
        PyArray1::from_vec(py, terminated).into_any(),
        PyArray1::from_vec(py, truncated).into_any(),
        infos,
    ))
}

/// Environments of one configuration in this process, each on a thread of its own for its
/// lifetime (the core's `VectorEnv`, autoreset on the step after an episode ends): `send`
/// hands every environment its action and returns, `recv` waits for all of them with the GIL
/// released, so the caller can work meanwhile.
#[pyclass(module = "tissue_scan_gym._native")]
struct VectorEnv {
    envs: Slot<tissue_scan_core::VectorEnv>,
    num_envs: usize,
    depth_dtype: DepthDtype,
    spec: Vec<u8>,
}

#[pymethods]
impl VectorEnv {
    /// `num_envs` environments of the encoded `EnvConfig` `config` (tissues as for `Env`).
    #[new]
    #[pyo3(signature = (config, num_envs, assets=None))]
    fn new(py: Python<'_>, config: &[u8], num_envs: usize, assets: Option<PathBuf>) -> PyResult<Self> {
        let (envs, spec, config) = open_envs(py, config, num_envs, assets, tissue_scan_core::VectorEnv::new)?;
        let envs = Slot::new(envs, "vector environment");
        Ok(VectorEnv { envs, num_envs, depth_dtype: config.depth_dtype, spec })
    }

    /// The encoded `EnvSpec` (its `env_id` empty).
    fn spec<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.spec)
    }

    /// Resets every environment, environment i with `seeds[i]`: the batched observation and one
    /// encoded `Info` each.
    #[pyo3(signature = (seeds, tissue=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seeds: Vec<u64>,
        tissue: Option<&str>,
    ) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyList>)> {
        let options = reset_options(py, tissue)?;
        let results = self.envs.with(py, move |envs| envs.reset(Some(&seeds), &options))?;
        let infos = PyList::new(py, results.iter().map(|(_, info, seed)| info_bytes(py, info, *seed)))?;
        let observations = results.into_iter().map(|(o, _, _)| o).collect();
        Ok((observation_dict(py, observations, self.depth_dtype, true)?, infos))
    }

    /// Steps every environment (autoreset where its episode ended, with `reset_seeds[i]`) and
    /// waits: observations, rewards, terminated, truncated, encoded infos.
    fn step<'py>(
        &self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f32>,
        reset_seeds: Vec<u64>,
    ) -> PyResult<StepArrays<'py>> {
        self.send(py, actions, reset_seeds)?;
        self.recv(py)
    }

    /// Starts a step and returns at once; `recv` gives its result.
    fn send(&self, py: Python<'_>, actions: PyReadonlyArray2<'_, f32>, reset_seeds: Vec<u64>) -> PyResult<()> {
        let actions = actions_from(actions, self.num_envs, "one per environment")?;
        self.envs.with(py, move |envs| envs.send(&actions, Some(&reset_seeds)))
    }

    /// Waits for the step `send` started (the GIL released meanwhile) and returns its result.
    fn recv<'py>(&self, py: Python<'py>) -> PyResult<StepArrays<'py>> {
        let steps = self.envs.with(py, |envs| envs.recv())?;
        step_arrays(py, steps, self.depth_dtype)
    }

    /// Frees the environments (after any step in flight); later calls raise.
    fn close(&self, py: Python<'_>) {
        self.envs.close(py);
    }

    /// Whether it is closed (by `close` or a failure).
    #[getter]
    fn closed(&self) -> bool {
        self.envs.closed()
    }

    /// Number of environments.
    #[getter]
    fn num_envs(&self) -> usize {
        self.num_envs
    }
}

/// Environments in this process, each on a thread of its own (the core's `EnvPool`): `send`
/// starts steps of some of them and returns, `recv(n)` waits for the first `n` to finish (the
/// GIL released) and returns them with their ids.
#[pyclass(module = "tissue_scan_gym._native")]
struct EnvPool {
    pool: Slot<tissue_scan_core::EnvPool>,
    num_envs: usize,
    depth_dtype: DepthDtype,
    spec: Vec<u8>,
}

#[pymethods]
impl EnvPool {
    /// `num_envs` environments of the encoded `EnvConfig` `config` (tissues as for `Env`).
    #[new]
    #[pyo3(signature = (config, num_envs, assets=None))]
    fn new(py: Python<'_>, config: &[u8], num_envs: usize, assets: Option<PathBuf>) -> PyResult<Self> {
        let (pool, spec, config) = open_envs(py, config, num_envs, assets, tissue_scan_core::EnvPool::new)?;
        let pool = Slot::new(pool, "environment pool");
        Ok(EnvPool { pool, num_envs, depth_dtype: config.depth_dtype, spec })
    }

    /// The encoded `EnvSpec` (its `env_id` empty).
    fn spec<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        PyBytes::new(py, &self.spec)
    }

    /// Starts a reset of every environment, environment i with `seeds[i]`; `recv` returns them.
    #[pyo3(signature = (seeds, tissue=None))]
    fn reset(&self, py: Python<'_>, seeds: Vec<u64>, tissue: Option<&str>) -> PyResult<()> {
        let options = reset_options(py, tissue)?;
        self.pool.with(py, move |pool| pool.reset(Some(&seeds), &options))
    }

    /// Starts a step of environment `env_ids[j]` towards `actions[j]` (an autoreset with
    /// `reset_seeds[j]` where its episode ended) and returns at once.
    fn send(
        &self,
        py: Python<'_>,
        actions: PyReadonlyArray2<'_, f32>,
        env_ids: Vec<usize>,
        reset_seeds: Vec<u64>,
    ) -> PyResult<()> {
        let actions = actions_from(actions, env_ids.len(), "one per env_id")?;
        self.pool.with(py, move |pool| pool.send(&env_ids, &actions, Some(&reset_seeds)))
    }

    /// Waits for the first `batch_size` environments to finish: observations, rewards,
    /// terminated, truncated, encoded infos, and the environments' ids, in the order they
    /// finished.
    fn recv<'py>(&self, py: Python<'py>, batch_size: usize) -> PyResult<(StepArrays<'py>, Bound<'py, PyAny>)> {
        let steps = self.pool.with(py, move |pool| pool.recv(batch_size))?;
        let (ids, steps): (Vec<usize>, Vec<VectorStep>) = steps.into_iter().unzip();
        let ids: Vec<i64> = ids.into_iter().map(|i| i as i64).collect();
        Ok((step_arrays(py, steps, self.depth_dtype)?, PyArray1::from_vec(py, ids).into_any()))
    }

    /// Frees the environments (after the steps in flight); later calls raise.
    fn close(&self, py: Python<'_>) {
        self.pool.close(py);
    }

    /// Whether it is closed (by `close` or a failure).
    #[getter]
    fn closed(&self) -> bool {
        self.pool.closed()
    }

    /// Number of environments.
    #[getter]
    fn num_envs(&self) -> usize {
        self.num_envs
    }
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VectorEnv>()?;
    m.add_class::<EnvPool>()?;
    Ok(())
}
