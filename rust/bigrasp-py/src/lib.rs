//! The Python bridge: `bigrasp._native.main(argv)` runs the CLI inside the
//! Python process, and `PyBackend` drives the JAX kernels in `jax_kernels.api`.
//!
//! Built as an abi3 extension so one wheel (made on a CPU machine) runs on any
//! CPython >= 3.11, including the GPU machine's. Only whole iterations cross
//! the boundary; numpy arrays come back through the `numpy` crate.

use std::path::Path;

use bigrasp_orchestrator::export::{ColumnData, RowChunk, RowColumn, RowStream};
use bigrasp_orchestrator::{
    Backend, BenchParts, KernelError, KernelOutput, KernelValue, MemoryEstimate, QueryImagePairs, TaskInfo, Trainer,
};
use numpy::{PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyIterator};

const API: &str = "jax_kernels.api";
const RUNTIME: &str = "jax_kernels.runtime";

/// Python exception -> KernelError, keeping the formatted traceback.
fn kernel_error(py: Python<'_>, err: PyErr) -> KernelError {
    let message = err.value(py).str().map(|s| s.to_string()).unwrap_or_else(|_| err.to_string());
    let kind = err.get_type(py).name().map(|n| n.to_string()).unwrap_or_else(|_| "Exception".into());
    let traceback = py
        .import("traceback")
        .and_then(|tb| tb.call_method1("format_exception", (err.value(py),)))
        .and_then(|lines| lines.extract::<Vec<String>>())
        .map(|lines| lines.concat())
        .ok();
    KernelError { message: format!("{kind}: {message}"), traceback }
}

fn with_py<T>(f: impl for<'py> FnOnce(Python<'py>) -> PyResult<T>) -> Result<T, KernelError> {
    Python::attach(|py| f(py).map_err(|e| kernel_error(py, e)))
}

/// dict[str, np.ndarray] -> ordered named values (0-d: scalar, 1-d: per env).
fn kernel_output(dict: &Bound<'_, PyAny>) -> PyResult<KernelOutput> {
    let dict = dict.downcast::<PyDict>()?;
    let mut out = Vec::with_capacity(dict.len());
    for (key, value) in dict.iter() {
        let name: String = key.extract()?;
        let array = value.downcast::<PyUntypedArray>()?;
        let kind = array.dtype().kind();
        let as_f64 = value.call_method1("astype", ("float64",))?;
        let typed = as_f64.downcast::<PyArrayDyn<f64>>()?.readonly();
        let view = typed.as_array();
        let v = match view.ndim() {
            0 => {
                let x = *view.first().expect("0-d array has one element");
                match kind {
                    b'b' => KernelValue::Bool(x != 0.0),
                    b'i' | b'u' => KernelValue::I64(x as i64),
                    _ => KernelValue::F64(x),
                }
            }
            1 => KernelValue::PerEnv(view.iter().copied().collect()),
            n => {
                return Err(pyo3::exceptions::PyValueError::new_err(format!(
                    "kernel output `{name}` has {n} dimensions; only scalars and per-env vectors are accepted"
                )))
            }
        };
        out.push((name, v));
    }
    Ok(out)
}

/// Say at once that a stop was asked for. The runtime's handlers only run when Python next
/// gets the main thread (after a compile or a long CPU iteration); `signals` is the read end
/// of the pipe its wakeup fd writes each signal's number to as the signal arrives.
#[cfg(unix)]
fn acknowledge_stop_signals(signals: i32) {
    use std::io::Read;
    use std::os::fd::FromRawFd;
    // SAFETY: the runtime made this pipe for this reader alone and never touches its read end.
    let mut pipe = unsafe { std::fs::File::from_raw_fd(signals) };
    let spawned = std::thread::Builder::new().name("stop-signals".into()).spawn(move || {
        let mut stop_asked = false;
        let mut signum = [0u8; 1];
        while let Ok(1) = pipe.read(&mut signum) {
            // POSIX fixes both numbers.
            let name = match i32::from(signum[0]) {
                2 => "SIGINT",
                15 => "SIGTERM",
                _ => continue,
            };
            if !stop_asked {
                stop_asked = true;
                tracing::warn!(
                    "{name} received: a training run stops after its current iteration and writes a checkpoint \
                     (`run --resume` goes on from it); a second Ctrl-C aborts without one"
                );
            } else {
                // Not "aborting": signals that arrive before Python's handler runs count as
                // one there (GNU `timeout` sends two at once, to its child and to its process
                // group), so only the runtime knows whether this one aborts, and says so.
                tracing::debug!("{name} again: a second Ctrl-C after the first was handled aborts the run");
            }
        }
    });
    if let Err(err) = spawned {
        tracing::debug!("no thread to acknowledge stop signals: {err}");
    }
}

#[cfg(not(unix))]
fn acknowledge_stop_signals(_signals: i32) {}

struct PyBackend;

impl Backend for PyBackend {
    fn configure(&self, platform: &str) -> Result<(), KernelError> {
        with_py(|py| {
            let runtime = py.import(RUNTIME)?;
            runtime.call_method1("configure", (platform,))?;
            let signals: i32 = runtime.call_method0("install_stop_handlers")?.extract()?;
            acknowledge_stop_signals(signals);
            Ok(())
        })
    }

    fn tasks(&self) -> Result<Vec<TaskInfo>, KernelError> {
        with_py(|py| {
            let infos = py.import(API)?.call_method0("task_infos")?;
            let json = py.import("json")?.call_method1("dumps", (infos,))?.extract::<String>()?;
            serde_json::from_str(&json)
                .map_err(|e| pyo3::exceptions::PyValueError::new_err(format!("task_infos returned bad JSON: {e}")))
        })
    }

    fn memory_estimate(&self, config_json: &str) -> Result<Option<MemoryEstimate>, KernelError> {
        with_py(|py| {
            let estimate = py.import(API)?.call_method1("memory_estimate", (config_json,))?;
            let json = py.import("json")?.call_method1("dumps", (estimate,))?.extract::<String>()?;
            serde_json::from_str(&json)
                .map(Some)
                .map_err(|e| pyo3::exceptions::PyValueError::new_err(format!("memory_estimate returned bad JSON: {e}")))
        })
    }

    fn device(&self) -> Result<String, KernelError> {
        with_py(|py| py.import(RUNTIME)?.call_method0("device_description")?.extract())
    }

    fn process_info(&self) -> Result<(u32, u32), KernelError> {
        with_py(|py| py.import(RUNTIME)?.call_method0("process_info")?.extract())
    }

    fn new_trainer(&self, config_json: &str) -> Result<Box<dyn Trainer>, KernelError> {
        with_py(|py| {
            let trainer = py.import(API)?.call_method1("make_trainer", (config_json,))?;
            Ok(Box::new(PyTrainer { handle: trainer.unbind() }) as Box<dyn Trainer>)
        })
    }

    fn new_adapter(&self, config_json: &str, base_checkpoint: &Path) -> Result<Box<dyn Trainer>, KernelError> {
        with_py(|py| {
            let dir = base_checkpoint.to_string_lossy().into_owned();
            let trainer = py.import(API)?.getattr("AdaptTrainer")?.call1((config_json, dir))?;
            Ok(Box::new(PyTrainer { handle: trainer.unbind() }) as Box<dyn Trainer>)
        })
    }

    fn new_finetuner(
        &self,
        config_json: &str,
        base_checkpoint: &Path,
        adapter_checkpoint: &Path,
    ) -> Result<Box<dyn Trainer>, KernelError> {
        with_py(|py| {
            let base = base_checkpoint.to_string_lossy().into_owned();
            let adapter = adapter_checkpoint.to_string_lossy().into_owned();
            let trainer = py.import(API)?.getattr("FinetuneTrainer")?.call1((config_json, base, adapter))?;
            Ok(Box::new(PyTrainer { handle: trainer.unbind() }) as Box<dyn Trainer>)
        })
    }

    fn bench(&self, config_json: &str, iterations: u32, parts: BenchParts) -> Result<serde_json::Value, KernelError> {
        with_py(|py| {
            let result = py.import(API)?.call_method1("bench", (config_json, iterations, parts.as_str()))?;
            let json = py.import("json")?.call_method1("dumps", (result,))?.extract::<String>()?;
            serde_json::from_str(&json).map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))
        })
    }

    fn render_pair(&self, config_json: &str, size: u32) -> Result<(Vec<u8>, Vec<u8>), KernelError> {
        with_py(|py| py.import(API)?.call_method1("render_pair", (config_json, size))?.extract())
    }

    fn render_episode(
        &self,
        config_json: &str,
        checkpoint: &Path,
        num_envs: u32,
        size: u32,
    ) -> Result<Vec<Vec<u8>>, KernelError> {
        with_py(|py| {
            let dir = checkpoint.to_string_lossy().into_owned();
            py.import("jax_kernels.video")?
                .call_method1("episode_frames", (config_json, dir, num_envs, size))?
                .extract()
        })
    }

    fn interrupted(&self) -> bool {
        // Runs the pending signal handlers, which only set the runtime's stop flag.
        Python::attach(|py| {
            let raised = py.check_signals().is_err();
            let asked =
                py.import(RUNTIME).and_then(|m| m.call_method0("stop_requested")).and_then(|v| v.extract::<bool>());
            raised || asked.unwrap_or(false)
        })
    }

    fn export_trajectories(&self, request_json: &str) -> Result<Box<dyn RowStream>, KernelError> {
        with_py(|py| {
            let export = py.import(EXPORT)?.getattr("TrajectoryExport")?.call1((request_json,))?;
            let json = py.import("json")?.call_method1("dumps", (export.getattr("info")?,))?.extract::<String>()?;
            let info =
                serde_json::from_str(&json).map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))?;
            let chunks = export.try_iter()?;
            Ok(Box::new(PyRowStream { info, chunks: chunks.unbind() }) as Box<dyn RowStream>)
        })
    }
}

const EXPORT: &str = "jax_kernels.export";

/// The chunks of a `jax_kernels.export.TrajectoryExport`, pulled one `next()` at a time.
struct PyRowStream {
    info: serde_json::Value,
    chunks: Py<PyIterator>,
}

impl RowStream for PyRowStream {
    fn info(&self) -> serde_json::Value {
        self.info.clone()
    }

    fn next_chunk(&mut self) -> Result<Option<RowChunk>, KernelError> {
        with_py(|py| match self.chunks.bind(py).clone().next() {
            None => Ok(None),
            Some(chunk) => row_chunk(&chunk?).map(Some),
        })
    }
}

/// dict[str, np.ndarray] of rows (1-d: a value per row, 2-d: a list per row) -> RowChunk.
fn row_chunk(dict: &Bound<'_, PyAny>) -> PyResult<RowChunk> {
    let dict = dict.downcast::<PyDict>()?;
    let mut chunk = RowChunk::default();
    for (i, (key, value)) in dict.iter().enumerate() {
        let name: String = key.extract()?;
        let array = value.downcast::<PyUntypedArray>()?;
        let shape = array.shape().to_vec();
        let width = match shape.len() {
            1 => None,
            2 => Some(shape[1]),
            n => {
                return Err(pyo3::exceptions::PyValueError::new_err(format!(
                    "export column `{name}` has {n} dimensions; only 1 (a value per row) and 2 (a list per row) are accepted"
                )))
            }
        };
        if i == 0 {
            chunk.rows = shape[0];
        } else if shape[0] != chunk.rows {
            return Err(pyo3::exceptions::PyValueError::new_err(format!(
                "export column `{name}` has {} rows, the chunk's first column {}",
                shape[0], chunk.rows
            )));
        }
        let data = match array.dtype().kind() {
            b'b' => {
                ColumnData::Bool(value.downcast::<PyArrayDyn<bool>>()?.readonly().as_array().iter().copied().collect())
            }
            b'i' | b'u' => {
                let cast = value.call_method1("astype", ("int64",))?;
                ColumnData::I64(cast.downcast::<PyArrayDyn<i64>>()?.readonly().as_array().iter().copied().collect())
            }
            _ => {
                let cast = value.call_method1("astype", ("float32",))?;
                ColumnData::F32(cast.downcast::<PyArrayDyn<f32>>()?.readonly().as_array().iter().copied().collect())
            }
        };
        chunk.columns.push(RowColumn { name, width, data });
    }
    Ok(chunk)
}

/// Opaque handle on a `jax_kernels.api` trainer (PPO, SAC or the RMA adapter).
struct PyTrainer {
    handle: Py<PyAny>,
}

impl Trainer for PyTrainer {
    fn env_steps_per_iteration(&self) -> Result<u64, KernelError> {
        with_py(|py| self.handle.bind(py).getattr("env_steps_per_iteration")?.extract())
    }

    fn train_iteration(&mut self) -> Result<KernelOutput, KernelError> {
        with_py(|py| kernel_output(&self.handle.bind(py).call_method0("train_iteration")?))
    }

    fn evaluate(&mut self) -> Result<KernelOutput, KernelError> {
        with_py(|py| kernel_output(&self.handle.bind(py).call_method0("evaluate")?))
    }

    fn save_checkpoint(&mut self, dir: &Path) -> Result<(), KernelError> {
        with_py(|py| {
            self.handle.bind(py).call_method1("save_checkpoint", (dir.to_string_lossy().into_owned(),))?;
            Ok(())
        })
    }

    fn load_checkpoint(&mut self, dir: &Path) -> Result<(), KernelError> {
        with_py(|py| {
            self.handle.bind(py).call_method1("load_checkpoint", (dir.to_string_lossy().into_owned(),))?;
            Ok(())
        })
    }

    fn set_phase(&mut self, phase: &str) -> Result<(), KernelError> {
        with_py(|py| {
            self.handle.bind(py).call_method1("set_phase", (phase,))?;
            Ok(())
        })
    }

    fn sample_queries(&mut self, count: u32) -> Result<KernelOutput, KernelError> {
        with_py(|py| kernel_output(&self.handle.bind(py).call_method1("sample_queries", (count,))?))
    }

    fn add_preferences(&mut self, first: &[i64], second: &[i64], targets: &[f64]) -> Result<(), KernelError> {
        with_py(|py| {
            self.handle
                .bind(py)
                .call_method1("add_preferences", (first.to_vec(), second.to_vec(), targets.to_vec()))?;
            Ok(())
        })
    }

    fn train_reward(&mut self) -> Result<KernelOutput, KernelError> {
        with_py(|py| kernel_output(&self.handle.bind(py).call_method0("train_reward")?))
    }

    fn query_images(&mut self, width: u32, height: u32) -> Result<QueryImagePairs, KernelError> {
        with_py(|py| self.handle.bind(py).call_method1("query_images", (width, height))?.extract())
    }

    fn poison_parameters(&mut self) -> Result<(), KernelError> {
        with_py(|py| {
            self.handle.bind(py).call_method0("poison_parameters")?;
            Ok(())
        })
    }
}

/// Run `bigrasp-pipeline` with `argv` (program name first); returns the exit code.
#[pyfunction]
fn main(argv: Vec<String>) -> i32 {
    bigrasp_cli::main_with(argv, &PyBackend)
}

/// A pipeline config file resolved as `run` resolves it (overrides applied, every
/// default filled in, validated), as the JSON the kernels read. For scripts reading a
/// run directory's `config.toml`, which an older version may have written without the
/// keys added since. A bad file raises ValueError with the config error's message.
#[pyfunction]
#[pyo3(signature = (path, overrides = Vec::new()))]
fn resolve_config(path: std::path::PathBuf, overrides: Vec<String>) -> PyResult<String> {
    bigrasp_config::load(&path, &overrides)
        .map(|cfg| cfg.to_json())
        .map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(main, m)?)?;
    m.add_function(wrap_pyfunction!(resolve_config, m)?)?;
    Ok(())
}
