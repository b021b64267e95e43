//! `bigrasp-pipeline export`: a run's tables (metrics, evaluations, preferences) and
//! rollouts of its checkpoints (trajectories) as one Arrow IPC or Parquet file each.
//!
//! The column names and types of every export are in [`schema`] (and README.md,
//! "export"). Trajectories stream: the kernels return a chunk of rows per
//! `chunk_steps` env steps and each chunk is written as a record batch (a Parquet row
//! group holds at most [`writer::PARQUET_ROW_GROUP`] rows), so memory stays flat
//! however many rows the rollout makes.

pub mod schema;
pub mod tables;
pub mod trajectories;
pub mod writer;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use arrow_schema::ArrowError;
use bigrasp_config::PipelineConfig;
use bigrasp_orchestrator::{Backend, KernelError};
use bigrasp_store::{read_table, RunDir, StoreError, CHECKPOINT_MANIFEST};
use serde::Serialize;

pub use writer::{ExportWriter, Format, WriteStats};

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// What the user asked for cannot be exported (exit code 2); the message names the fix.
    #[error("{0}")]
    BadInput(String),
    #[error(transparent)]
    Kernel(#[from] KernelError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: Arrow error: {source}")]
    Arrow {
        path: PathBuf,
        #[source]
        source: ArrowError,
    },
    #[error("{path}: Parquet error: {source}")]
    Parquet {
        path: PathBuf,
        #[source]
        source: parquet::errors::ParquetError,
    },
    #[error("{path}: {message}")]
    Table { path: PathBuf, message: String },
}

impl ExportError {
    fn arrow(path: &Path, source: ArrowError) -> Self {
        ExportError::Arrow { path: path.to_path_buf(), source }
    }
    fn parquet(path: &Path, source: parquet::errors::ParquetError) -> Self {
        ExportError::Parquet { path: path.to_path_buf(), source }
    }
}

/// What `--what` selects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum What {
    Trajectories,
    Preferences,
    Metrics,
    Eval,
}

impl FromStr for What {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "trajectories" => Ok(What::Trajectories),
            "preferences" => Ok(What::Preferences),
            "metrics" => Ok(What::Metrics),
            "eval" => Ok(What::Eval),
            other => Err(format!("unknown export `{other}`; allowed: trajectories, preferences, metrics, eval")),
        }
    }
}

/// The export's arguments (the CLI's flags).
#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub what: What,
    pub format: Format,
    pub out: PathBuf,
    /// The `run_id` column; default the run directory's name.
    pub run_id: Option<String>,
    // Trajectories only.
    pub checkpoint: String,
    /// Default `eval.num_envs`.
    pub envs: Option<u32>,
    /// Default one episode of the task.
    pub steps: Option<u32>,
    pub seed: u64,
    /// Env steps per chunk (record batch); default about 64k rows a chunk (4k with depth).
    pub chunk_steps: Option<u32>,
    pub depth: bool,
}

/// What `--json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct ExportSummary {
    pub what: What,
    pub format: Format,
    pub out: PathBuf,
    pub run_dir: PathBuf,
    pub run_id: String,
    pub rows: u64,
    pub batches: u64,
    /// The phases the rows come from.
    pub phases: Vec<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub iteration: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub num_envs: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub steps: Option<u64>,
    /// Stopped by Ctrl-C: nothing was written to `out`.
    pub interrupted: bool,
}

/// The run directory's name (its last component, `.` and `..` resolved).
pub fn default_run_id(run: &RunDir) -> String {
    let root = std::fs::canonicalize(&run.root).unwrap_or_else(|_| run.root.clone());
    root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into())
}

/// Write the export `opts` asks for. Bad input (the output exists, no such table or
/// checkpoint, depth from a task without cameras) is `ExportError::BadInput`, before anything is written.
pub fn export(
    backend: &dyn Backend,
    cfg: &PipelineConfig,
    run: &RunDir,
    opts: &ExportOptions,
) -> Result<ExportSummary, ExportError> {
    if opts.out.exists() {
        return Err(ExportError::BadInput(format!(
            "{}: the output already exists; remove it or pick another --out",
            opts.out.display()
        )));
    }
    let run_id = opts.run_id.clone().unwrap_or_else(|| default_run_id(run));
    let mut summary = ExportSummary {
        what: opts.what,
        format: opts.format,
        out: opts.out.clone(),
        run_dir: run.root.clone(),
        run_id: run_id.clone(),
        rows: 0,
        batches: 0,
        phases: Vec::new(),
        checkpoint: None,
        iteration: None,
        num_envs: None,
        steps: None,
        interrupted: false,
    };
    match opts.what {
        What::Metrics | What::Eval => {
            let (list, kind) = if opts.what == What::Metrics {
                (&schema::METRICS_TABLES, "metrics")
            } else {
                (&schema::EVAL_TABLES, "evaluation")
            };
            let phases = tables::read_phase_tables(run, list)?;
            if phases.is_empty() {
                let names: Vec<&str> = list.iter().map(|(_, f)| *f).collect();
                return Err(ExportError::BadInput(format!(
                    "{}: no {kind} table ({}); has the run done an iteration yet?",
                    run.root.display(),
                    names.join(", ")
                )));
            }
            let (schema, batches) = tables::phase_batches(&run_id, &phases, &run.root)?;
            let mut w = ExportWriter::create(&opts.out, opts.format, schema)?;
            for b in &batches {
                w.write(b)?;
            }
            let stats = w.finish()?;
            summary.rows = stats.rows;
            summary.batches = stats.batches;
            summary.phases = phases.iter().filter(|(_, rows)| !rows.is_empty()).map(|(p, _)| p.clone()).collect();
        }
        What::Preferences => {
            let path = run.root.join(schema::PREFERENCES_TABLE);
            if !path.is_file() {
                return Err(ExportError::BadInput(format!(
                    "{}: no {}; only runs with [preference] enabled (Bi-GRASP) ask for preferences",
                    run.root.display(),
                    schema::PREFERENCES_TABLE
                )));
            }
            let rows = read_table(&path)?;
            let (schema, batch) = tables::preference_batch(&run_id, &rows, &path)?;
            let mut w = ExportWriter::create(&opts.out, opts.format, schema)?;
            w.write(&batch)?;
            let stats = w.finish()?;
            summary.rows = stats.rows;
            summary.batches = stats.batches;
            summary.phases = vec![schema::PHASE_BASE.into()];
        }
        What::Trajectories => export_trajectories(backend, cfg, run, opts, &mut summary)?,
    }
    Ok(summary)
}

fn manifest_iteration(dir: &Path) -> Result<i64, ExportError> {
    let path = dir.join(CHECKPOINT_MANIFEST);
    let text = std::fs::read_to_string(&path).map_err(|source| ExportError::Io { path: path.clone(), source })?;
    let manifest: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| ExportError::Table { path: path.clone(), message: e.to_string() })?;
    manifest
        .get("iteration")
        .and_then(serde_json::Value::as_i64)
        .ok_or_else(|| ExportError::Table { path, message: "no integer `iteration`".into() })
}

fn no_checkpoint(run: &RunDir, name: &str, why: &str) -> Result<ExportError, ExportError> {
    let have = run.list_checkpoints()?;
    Ok(ExportError::BadInput(format!(
        "{}: no complete checkpoint `{name}`{why}; pick --checkpoint from: {}",
        run.root.display(),
        if have.is_empty() { "none (has the run checkpointed yet?)".to_string() } else { have.join(", ") }
    )))
}

fn export_trajectories(
    backend: &dyn Backend,
    cfg: &PipelineConfig,
    run: &RunDir,
    opts: &ExportOptions,
    summary: &mut ExportSummary,
) -> Result<(), ExportError> {
    let name = opts.checkpoint.as_str();
    let dir = run.checkpoint(name);
    if name.is_empty() || name.starts_with('.') || name.contains('/') || !dir.join(CHECKPOINT_MANIFEST).is_file() {
        return Err(no_checkpoint(run, name, "")?);
    }
    let phase = schema::checkpoint_phase(name);
    // An adapter checkpoint holds the frozen policy, but its trainer is built on a base one;
    // a fine-tuning one's on a base and an adapter one.
    let complete = |names: [&'static str; 2]| {
        names.into_iter().find(|b| run.checkpoint(b).join(CHECKPOINT_MANIFEST).is_file()).map(|b| run.checkpoint(b))
    };
    let (base, adapter) = match phase {
        schema::PHASE_ADAPTATION | schema::PHASE_FINETUNE => {
            let Some(base) = complete(["best", "latest"]) else {
                return Err(no_checkpoint(run, "best", &format!(" (a {phase} checkpoint's base policy)"))?);
            };
            let adapter = if phase == schema::PHASE_FINETUNE {
                match complete(["adapter_best", "adapter_latest"]) {
                    Some(a) => Some(a),
                    None => return Err(no_checkpoint(run, "adapter_best", " (a finetune checkpoint's adapter)")?),
                }
            } else {
                None
            };
            (Some(base), adapter)
        }
        _ => (None, None),
    };
    if opts.depth && !cfg.task.depth_cameras {
        return Err(ExportError::BadInput(format!(
            "{}: --depth, but the run's task renders no depth images (task.depth_cameras = false); drop --depth",
            run.config().display()
        )));
    }
    if opts.envs == Some(0) || opts.chunk_steps == Some(0) || opts.steps == Some(0) {
        return Err(ExportError::BadInput("--envs, --steps and --chunk-steps must be at least 1".into()));
    }
    let iteration = manifest_iteration(&dir)?;
    let config: serde_json::Value = serde_json::from_str(&cfg.to_json()).expect("the config serialises to JSON");
    let num_envs = opts.envs.unwrap_or(cfg.eval.num_envs);
    let request = serde_json::json!({
        "config": config,
        "checkpoint": dir,
        "phase": phase,
        "base_checkpoint": base,
        "adapter_checkpoint": adapter,
        "num_envs": num_envs,
        "steps": opts.steps.unwrap_or(0),
        "seed": opts.seed,
        "chunk_steps": opts.chunk_steps.unwrap_or(0),
        "depth": opts.depth,
    });
    backend.configure(&cfg.run.platform.to_string())?;
    let mut stream = backend.export_trajectories(&request.to_string())?;
    let info = stream.info();
    let text = |key: &str| match info.get(key) {
        Some(serde_json::Value::String(s)) => s.clone(),
        Some(serde_json::Value::Array(items)) => {
            items.iter().map(|v| v.as_str().map_or_else(|| v.to_string(), str::to_string)).collect::<Vec<_>>().join(",")
        }
        Some(v) => v.to_string(),
        None => String::new(),
    };
    let mut metadata = HashMap::new();
    metadata.insert(schema::META_TASK.to_string(), cfg.task.name.clone());
    metadata.insert(schema::META_RANDOMIZED_PARAMETERS.to_string(), text("randomized_parameters"));
    metadata.insert(schema::META_SEED.to_string(), opts.seed.to_string());
    metadata.insert(schema::META_RAND_BETA.to_string(), text("rand_beta"));
    if opts.depth {
        metadata.insert(schema::META_DEPTH_SHAPE.to_string(), text("depth_shape"));
    }
    let schema = schema::with_metadata(schema::trajectory_schema(opts.depth), metadata);
    let constants = trajectories::Constants {
        run_id: summary.run_id.clone(),
        phase: phase.into(),
        checkpoint: name.into(),
        iteration,
    };
    let steps = info.get("steps").and_then(serde_json::Value::as_u64);
    let mut w = ExportWriter::create(&opts.out, opts.format, schema.clone())?;
    summary.phases = vec![phase.into()];
    summary.checkpoint = Some(name.into());
    summary.iteration = Some(iteration);
    summary.num_envs = Some(u64::from(num_envs));
    summary.steps = steps;
    while let Some(chunk) = stream.next_chunk()? {
        let batch = trajectories::chunk_batch(&schema, &chunk, &constants)
            .map_err(|message| ExportError::Table { path: opts.out.clone(), message })?;
        w.write(&batch)?;
        if backend.interrupted() {
            // Dropping the writer removes its temporary file: `out` is never half written.
            summary.interrupted = true;
            return Ok(());
        }
    }
    if let Some(steps) = steps {
        let expected = steps * u64::from(num_envs);
        if w.rows() != expected {
            return Err(ExportError::Table {
                path: opts.out.clone(),
                message: format!("the kernels returned {} rows, expected {num_envs} envs x {steps} steps", w.rows()),
            });
        }
    }
    let stats = w.finish()?;
    summary.rows = stats.rows;
    summary.batches = stats.batches;
    Ok(())
}

#[cfg(test)]
mod tests;
