//! Schedules a pipeline's phases over a kernel backend.
//!
//! The backend (JAX kernels behind pyo3 in production) is a trait so this crate
//! has no Python dependency. Per training iteration the orchestrator makes one
//! backend call (a fused, jitted rollout + update) and writes one metrics row.

pub mod export;
pub mod preference;
pub mod status;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use bigrasp_config::PipelineConfig;
use bigrasp_store::{
    previous_checkpoint, publish_checkpoint_with, write_atomic, RunDir, StoreError, TableWriter, Value,
};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

/// A failure inside the kernels, with the Python traceback when there is one. An
/// out-of-memory failure's message says what to lower.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{message}{}", out_of_memory_hint(.message))]
pub struct KernelError {
    pub message: String,
    pub traceback: Option<String>,
}

impl KernelError {
    pub fn new(message: impl Into<String>) -> Self {
        Self { message: message.into(), traceback: None }
    }
}

/// XLA's word for an allocation the device could not make: its message names only the bytes.
fn out_of_memory_hint(message: &str) -> &'static str {
    if message.contains("RESOURCE_EXHAUSTED") {
        "\nhint: the device ran out of memory. A phase's memory grows with `task.num_envs` times its \
         rollout steps; the update's with the minibatch, so more minibatches (`ppo.num_minibatches`, \
         `adaptation.num_minibatches`: the depth adapter's convolutions are the largest) need less. Runs \
         sharing a GPU each get XLA_PYTHON_CLIENT_MEM_FRACTION of it (JAX's default 0.75)."
    } else {
        ""
    }
}

#[derive(Debug, thiserror::Error)]
pub enum OrchestratorError {
    // The message is in this line, so the error is not also a `source`: `{:#}` would print it twice.
    #[error("kernel failed: {0}")]
    Kernel(KernelError),
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Bad input: a config or run directory the pipeline cannot use (exit code 2).
    #[error("{0}")]
    Invalid(String),
    /// The preference teacher failed while the run was going (its endpoint, say).
    #[error("{0}")]
    Teacher(String),
    /// A loss went NaN or Inf (the run rolls back to its last checkpoint, per config).
    #[error("{phase} iteration {iteration}: `{metric}` is {value}")]
    NonFinite { phase: String, iteration: u64, metric: String, value: f64 },
    /// Non-finite losses that rollbacks did not cure (or `train.on_nonfinite = "stop"`).
    #[error("{0}")]
    Diverged(String),
}

impl From<KernelError> for OrchestratorError {
    fn from(err: KernelError) -> Self {
        Self::Kernel(err)
    }
}

/// One array the kernels return: a scalar, or one value per env.
#[derive(Debug, Clone, PartialEq)]
pub enum KernelValue {
    F64(f64),
    I64(i64),
    Bool(bool),
    PerEnv(Vec<f64>),
}

/// Named arrays from one kernel call, in the kernels' order.
pub type KernelOutput = Vec<(String, KernelValue)>;
/// PNG bytes of the (first, second) image of each preference query.
pub type QueryImagePairs = Vec<(Vec<u8>, Vec<u8>)>;

/// What the task registry reports about one task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskInfo {
    pub name: String,
    pub description: String,
    pub episode_length: u32,
    pub observation_size: u32,
    pub action_size: u32,
    pub control_dt: f64,
    pub physics_dt: f64,
    /// Entries of the privileged vector (environment parameters and privileged state); 0: none.
    #[serde(default)]
    pub privileged_size: u32,
}

/// What one env's state costs and what the device has (`Backend::memory_estimate`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct MemoryEstimate {
    pub per_env_bytes: u64,
    /// Memory of one device.
    pub device_bytes: u64,
    /// Devices the run's env batch is split over (data parallel; 1 unless several).
    #[serde(default = "one_device")]
    pub device_count: u64,
}

fn one_device() -> u64 {
    1
}

/// An env's state is held about this many times during a step (the state, the next state
/// and the contact solver's temporaries), so the check leaves that much room per env.
pub const ENV_MEMORY_FACTOR: u64 = 3;

/// The kernel side of the pipeline.
pub trait Backend {
    /// Choose the JAX platform; must come before any other call.
    fn configure(&self, platform: &str) -> Result<(), KernelError>;
    fn tasks(&self) -> Result<Vec<TaskInfo>, KernelError>;
    fn device(&self) -> Result<String, KernelError>;
    fn new_trainer(&self, config_json: &str) -> Result<Box<dyn Trainer>, KernelError>;
    /// The RMA adaptation phase on top of the base policy checkpointed in `base_checkpoint`.
    fn new_adapter(&self, config_json: &str, base_checkpoint: &Path) -> Result<Box<dyn Trainer>, KernelError>;
    /// RMA's fine-tuning phase: the base policy of `base_checkpoint` trained with PPO on the
    /// z_hat of the adapter checkpointed in `adapter_checkpoint`.
    fn new_finetuner(
        &self,
        _config_json: &str,
        _base_checkpoint: &Path,
        _adapter_checkpoint: &Path,
    ) -> Result<Box<dyn Trainer>, KernelError> {
        Err(KernelError::new("this backend has no fine-tuning phase"))
    }
    /// env-steps/s of physics alone and of the full training iteration (`parts` says which), as JSON.
    fn bench(&self, config_json: &str, iterations: u32, parts: BenchParts) -> Result<serde_json::Value, KernelError>;
    /// PNG images of two differently seeded start states of the config's task (`vlm-check`).
    fn render_pair(&self, config_json: &str, size: u32) -> Result<(Vec<u8>, Vec<u8>), KernelError> {
        let _ = (config_json, size);
        Err(KernelError::new("this backend renders no images"))
    }
    /// Bytes of one env's state for the config's task and the device's memory (None: unknown).
    fn memory_estimate(&self, config_json: &str) -> Result<Option<MemoryEstimate>, KernelError> {
        let _ = config_json;
        Ok(None)
    }
    /// (this process's index, number of processes) of a multi-process (multi-host) run;
    /// (0, 1) for a single process. Valid after `configure`.
    fn process_info(&self) -> Result<(u32, u32), KernelError> {
        Ok((0, 1))
    }
    /// True once the user asked to stop (Ctrl-C / SIGTERM).
    fn interrupted(&self) -> bool {
        false
    }
    /// `export --what trajectories`: roll out a checkpoint's deterministic policy and stream
    /// one row per env step, a chunk at a time. `request_json` holds the resolved `config`,
    /// the `checkpoint` directory and its `phase` (and `base_checkpoint` for an adapter),
    /// `num_envs`, `steps` (0: one episode), `seed`, `chunk_steps` (0: automatic), `depth`.
    fn export_trajectories(&self, request_json: &str) -> Result<Box<dyn export::RowStream>, KernelError> {
        let _ = request_json;
        Err(KernelError::new("this backend exports no trajectories"))
    }
    /// `report --video`: one deterministic evaluation episode of `num_envs` fresh envs acting
    /// with the base checkpoint in `checkpoint`, seen by the task's third-person camera at
    /// `size` x `size`. One entry per frame: the raw RGB bytes of an (N, H, W, 3) uint8 array.
    fn render_episode(
        &self,
        config_json: &str,
        checkpoint: &Path,
        num_envs: u32,
        size: u32,
    ) -> Result<Vec<Vec<u8>>, KernelError> {
        let _ = (config_json, checkpoint, num_envs, size);
        Err(KernelError::new("this backend renders no episodes"))
    }
}

/// A live training state held by the kernels (an opaque handle here).
pub trait Trainer {
    fn env_steps_per_iteration(&self) -> Result<u64, KernelError>;
    /// One fused rollout + update; returns scalar metrics.
    fn train_iteration(&mut self) -> Result<KernelOutput, KernelError>;
    /// Deterministic evaluation on fresh envs; returns per-env arrays.
    fn evaluate(&mut self) -> Result<KernelOutput, KernelError>;
    fn save_checkpoint(&mut self, dir: &Path) -> Result<(), KernelError>;
    fn load_checkpoint(&mut self, dir: &Path) -> Result<(), KernelError>;

    // Preference learning (Bi-GRASP trainers only; the others say so).

    /// Switch between "pretrain" (PEBBLE's state-entropy reward) and "train" (the
    /// learned reward; resets the critics once, after pretraining).
    fn set_phase(&mut self, phase: &str) -> Result<(), KernelError> {
        Err(KernelError::new(format!("this trainer has no preference phases (asked for `{phase}`)")))
    }
    /// `count` query pairs from the replay buffer: `first_index`, `second_index`,
    /// flattened per-step ground-truth `first_rewards` / `second_rewards`,
    /// `segment_length`, `recent_episode_return`, `episode_length`.
    fn sample_queries(&mut self, count: u32) -> Result<KernelOutput, KernelError> {
        let _ = count;
        Err(KernelError::new("this trainer does not learn from preferences"))
    }
    /// Labelled pairs into the kernels' preference buffer; `targets` 0 (first
    /// preferred), 1 (second) or 0.5 (equal).
    fn add_preferences(&mut self, first: &[i64], second: &[i64], targets: &[f64]) -> Result<(), KernelError> {
        let _ = (first, second, targets);
        Err(KernelError::new("this trainer does not learn from preferences"))
    }
    /// Train the reward ensemble on every labelled pair, then relabel the replay buffer.
    fn train_reward(&mut self) -> Result<KernelOutput, KernelError> {
        Err(KernelError::new("this trainer does not learn from preferences"))
    }
    /// PNG images (first, second) of each pair the last `sample_queries` returned,
    /// rendered by the task's third-person camera at `width` x `height`.
    fn query_images(&mut self, width: u32, height: u32) -> Result<QueryImagePairs, KernelError> {
        let _ = (width, height);
        Err(KernelError::new("this trainer renders no query images"))
    }
    /// Fault injection (`train.inject_nonfinite_at`): set the policy parameters to NaN.
    fn poison_parameters(&mut self) -> Result<(), KernelError> {
        Err(KernelError::new("this trainer cannot poison its parameters"))
    }
}

/// Check a config against the task registry before anything touches disk.
pub fn check_task(backend: &dyn Backend, cfg: &PipelineConfig, file: &Path) -> Result<TaskInfo, OrchestratorError> {
    let tasks = backend.tasks()?;
    let task = tasks.iter().find(|t| t.name == cfg.task.name).cloned().ok_or_else(|| {
        let known: Vec<&str> = tasks.iter().map(|t| t.name.as_str()).collect();
        OrchestratorError::Invalid(format!(
            "{}: key `task.name` = \"{}\" is not a known task; allowed: {}",
            file.display(),
            cfg.task.name,
            known.join(", ")
        ))
    })?;
    if cfg.encoder.enabled && task.privileged_size == 0 {
        let with: Vec<&str> = tasks.iter().filter(|t| t.privileged_size > 0).map(|t| t.name.as_str()).collect();
        return Err(OrchestratorError::Invalid(format!(
            "{}: key `encoder.enabled` = true, but task `{}` has no privileged vector for the encoder; \
             set encoder.enabled = false or use one of: {}",
            file.display(),
            task.name,
            with.join(", ")
        )));
    }
    if cfg.preference.enabled && cfg.preference.teacher == bigrasp_config::TeacherKind::Vlm {
        // The prompt file and the API key variable, before anything touches disk.
        preference::new_vlm_teacher(cfg).map_err(|e| OrchestratorError::Invalid(format!("{}: {e}", file.display())))?;
    }
    if let Some(memory) = backend.memory_estimate(&cfg.to_json())? {
        check_memory(cfg, memory, file)?;
    }
    Ok(task)
}

/// Training envs are split evenly over the devices (`task.num_envs` is global); each
/// device holds its share next to all evaluation envs, and both must fit.
fn check_memory(cfg: &PipelineConfig, memory: MemoryEstimate, file: &Path) -> Result<(), OrchestratorError> {
    let devices = memory.device_count.max(1);
    let (train, eval) = (u64::from(cfg.task.num_envs), u64::from(cfg.eval.num_envs));
    if !train.is_multiple_of(devices) {
        return Err(OrchestratorError::Invalid(format!(
            "{}: key `task.num_envs` = {train} is not divisible by the {devices} devices of this run \
             (each device steps an equal share); allowed: a multiple of {devices}, e.g. {}",
            file.display(),
            (train / devices + 1) * devices,
        )));
    }
    let per_env = memory.per_env_bytes.max(1) * ENV_MEMORY_FACTOR;
    let fits = memory.device_bytes / per_env;
    // What one device holds; the message names the configured (global) values.
    let share = train / devices;
    if share + eval <= fits {
        return Ok(());
    }
    let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
    let (key, value, allowed) = if share < fits {
        ("eval.num_envs", eval, format!("at most {} next to task.num_envs = {train}", fits - share))
    } else {
        let most = fits.saturating_sub(eval).max(1) * devices;
        ("task.num_envs", train, format!("at most {most} with eval.num_envs = {eval}"))
    };
    Err(OrchestratorError::Invalid(format!(
        "{}: key `{key}` = {value} does not fit in memory: each env's state takes {:.1} KiB (x{ENV_MEMORY_FACTOR} \
         during a step), so {} training + evaluation envs need about {:.1} GiB of the {:.1} GiB this device \
         has; allowed: {allowed}",
        file.display(),
        memory.per_env_bytes as f64 / 1024.0,
        share + eval,
        gib((share + eval) * per_env),
        gib(memory.device_bytes),
    )))
}

/// Per-env arrays -> one evaluation row (means, and std of the return).
pub fn summarise_eval(output: &KernelOutput) -> Vec<(String, Value)> {
    let mut row = Vec::new();
    for (name, value) in output {
        match value {
            KernelValue::PerEnv(xs) => {
                let n = xs.len().max(1) as f64;
                let mean = xs.iter().sum::<f64>() / n;
                row.push((name.clone(), Value::F64(mean)));
                if name == "episode_return" {
                    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
                    row.push(("episode_return_std".into(), Value::F64(var.sqrt())));
                }
            }
            other => row.push((name.clone(), scalar(other))),
        }
    }
    row
}

fn scalar(v: &KernelValue) -> Value {
    match v {
        KernelValue::F64(x) => Value::F64(*x),
        KernelValue::I64(x) => Value::I64(*x),
        KernelValue::Bool(x) => Value::Bool(*x),
        KernelValue::PerEnv(xs) => Value::F64(xs.iter().sum::<f64>() / xs.len().max(1) as f64),
    }
}

/// `metrics.arrow` -> `metrics.superseded.arrow`.
pub fn superseded_path(table: &Path) -> PathBuf {
    let stem = table.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    table.with_file_name(format!("{stem}.superseded.arrow"))
}

/// Rows of iterations that run again after a resume (a kill, or a rollback after a
/// non-finite loss) move to `<table>.superseded.arrow`, each with the checkpoint
/// iteration the re-run started from (`resumed_from`), so what led up to a divergence
/// stays readable. Best effort: a failure here is logged and never stops a resume.
fn keep_superseded(table: &Path, rows: Vec<bigrasp_store::Row>, resumed_from: u64) {
    if rows.is_empty() {
        return;
    }
    let path = superseded_path(table);
    let rows: Vec<bigrasp_store::Row> = rows
        .into_iter()
        .map(|mut row| {
            row.insert(0, ("resumed_from".to_string(), Value::I64(resumed_from as i64)));
            row
        })
        .collect();
    let kept = TableWriter::reopen(path.clone(), |_| true).and_then(|(mut table, _)| {
        table.append_rows(&rows)?;
        table.finish()
    });
    if let Err(e) = kept {
        tracing::warn!(path = %path.display(), error = %e, "could not keep the superseded rows");
    }
}

pub(crate) fn get_f64(row: &[(String, Value)], key: &str) -> Option<f64> {
    row.iter().find(|(k, _)| k == key).and_then(|(_, v)| v.as_f64())
}

/// An iteration's train success_once, if an episode ended in it (`bigrasp_store::episode_ended`).
fn latest_train_success(row: &[(String, Value)]) -> Option<f64> {
    get_f64(row, "success_once").filter(|_| bigrasp_store::episode_ended(get_f64(row, "episodes_done")))
}

fn get_i64(row: &[(String, Value)], key: &str) -> Option<i64> {
    row.iter().find(|(k, _)| k == key).and_then(|(_, v)| if let Value::I64(i) = v { Some(*i) } else { None })
}

/// How `run` reports progress.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunOptions {
    pub quiet: bool,
    /// `train.inject_nonfinite_at` while it has not fired yet.
    inject_nonfinite_at: Option<u64>,
}

impl RunOptions {
    pub fn new(quiet: bool) -> Self {
        Self { quiet, inject_nonfinite_at: None }
    }
}

/// The kernel metrics that must stay finite: losses and what they are made of.
fn watched_metric(name: &str) -> bool {
    name.contains("loss") || matches!(name, "approx_kl" | "entropy" | "alpha" | "action_std" | "q_mean")
}

/// [`run_training`], rolling back to the last checkpoint with smaller learning rates
/// when a loss goes non-finite (`train.on_nonfinite`, up to `train.max_rollbacks`
/// times). Each rollback rewrites the run's `config.toml` with the scaled learning
/// rates, so a later `--resume` goes on with them.
pub fn run_pipeline(
    backend: &dyn Backend,
    cfg: &PipelineConfig,
    run: &RunDir,
    opts: RunOptions,
    resume: bool,
) -> Result<RunSummary, OrchestratorError> {
    let mut cfg = cfg.clone();
    let mut opts = RunOptions {
        inject_nonfinite_at: (cfg.train.inject_nonfinite_at > 0).then_some(cfg.train.inject_nonfinite_at),
        ..opts
    };
    let mut resume = resume;
    let mut rollbacks = 0;
    loop {
        match run_training(backend, &cfg, run, opts, resume) {
            Err(OrchestratorError::NonFinite { phase, iteration, metric, value })
                if cfg.train.on_nonfinite == bigrasp_config::NonFinitePolicy::Rollback
                    && rollbacks < cfg.train.max_rollbacks =>
            {
                rollbacks += 1;
                cfg = cfg.with_learning_rates_scaled(cfg.train.rollback_lr_factor);
                tracing::warn!(
                    phase = %phase, iteration, metric = %metric, value, rollback = rollbacks,
                    ppo_learning_rate = cfg.ppo.learning_rate, sac_learning_rate = cfg.sac.learning_rate,
                    "non-finite loss: rolling back to the last checkpoint with smaller learning rates"
                );
                write_atomic(&run.config(), cfg.to_toml().as_bytes())?;
                opts.inject_nonfinite_at = None;
                resume = true;
            }
            Err(OrchestratorError::NonFinite { phase, iteration, metric, value }) => {
                let policy = match cfg.train.on_nonfinite {
                    bigrasp_config::NonFinitePolicy::Rollback => "rollback",
                    bigrasp_config::NonFinitePolicy::Stop => "stop",
                };
                return Err(OrchestratorError::Diverged(format!(
                    "{phase} iteration {iteration}: `{metric}` is {value} after {rollbacks} rollback(s) \
                     (train.on_nonfinite = \"{policy}\", train.max_rollbacks = {}); the last good checkpoint is kept: \
                     lower the learning rates and `run --resume`, or check the task's physics",
                    cfg.train.max_rollbacks
                )));
            }
            Ok(mut summary) => {
                summary.rollbacks = rollbacks;
                if rollbacks > 0 {
                    write_atomic(&run.summary(), &serde_json::to_vec_pretty(&summary).expect("summary serialises"))?;
                }
                return Ok(summary);
            }
            Err(e) => return Err(e),
        }
    }
}

/// What `bench` times: physics with random actions, the training iteration, or both.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BenchParts {
    Both,
    PhysicsOnly,
    LoopOnly,
}

impl BenchParts {
    /// The name the kernels' `bench` takes.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Both => "both",
            Self::PhysicsOnly => "physics",
            Self::LoopOnly => "loop",
        }
    }
}

/// What a finished (or interrupted) run reports, also written as `summary.json`.
/// The top-level phase fields (flattened, so the JSON keeps them at the top) describe
/// the base-policy phase; `adaptation` the RMA adaptation phase and its deployment
/// evaluations, and `finetune` the fine-tuning phase after it, when the config enables them.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunSummary {
    pub run_dir: PathBuf,
    pub task: String,
    pub device: String,
    #[serde(flatten)]
    pub base: PhaseSummary,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adaptation: Option<PhaseSummary>,
    /// RMA's fine-tuning of the policy on the adapter's z_hat (`[finetune]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub finetune: Option<PhaseSummary>,
    /// Bi-GRASP's unsupervised pretraining phase.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pretraining: Option<PhaseSummary>,
    /// Bi-GRASP's queries and the teacher's agreement with ground truth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preference: Option<PreferenceSummary>,
    pub interrupted: bool,
    /// Rollbacks after non-finite losses (`train.on_nonfinite`).
    #[serde(default)]
    pub rollbacks: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PreferenceSummary {
    pub queries: u64,
    /// Fraction of the teacher's preferences that agree with the ground-truth returns.
    pub teacher_accuracy: Option<f64>,
}

/// One phase's results.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PhaseSummary {
    pub iterations: u64,
    pub env_steps: u64,
    pub wall_time_s: f64,
    /// Training throughput: env steps of iterations 2.. over their time (compile, eval and checkpoints excluded).
    pub env_steps_per_s: f64,
    pub final_eval: Option<serde_json::Value>,
    pub best_success_once: Option<f64>,
    pub best_checkpoint: Option<String>,
    /// The evaluation row the best checkpoint was saved at (what its policy scored).
    #[serde(default)]
    pub best_eval: Option<serde_json::Value>,
}

impl PhaseSummary {
    fn empty() -> Self {
        Self {
            iterations: 0,
            env_steps: 0,
            wall_time_s: 0.0,
            env_steps_per_s: 0.0,
            final_eval: None,
            best_success_once: None,
            best_checkpoint: None,
            best_eval: None,
        }
    }
}

/// What the orchestrator needs to go on from a checkpoint, written as its
/// `manifest.json` (last, so its presence marks the checkpoint complete).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointManifest {
    pub format: u32,
    /// "pretrain", "base", "adaptation" or "finetune".
    pub phase: String,
    pub iteration: u64,
    pub env_steps: u64,
    /// The phase's best evaluation so far (success_once, checkpoint name).
    #[serde(default)]
    pub best: Option<(f64, String)>,
    /// That evaluation's row (absent in older manifests: their ties never replace `best`).
    #[serde(default)]
    pub best_eval: Option<serde_json::Value>,
    /// The phase's final evaluation row so far.
    #[serde(default)]
    pub last_eval: Option<serde_json::Value>,
    /// Wall time of the phase so far and the part of it spent in timed iterations.
    #[serde(default)]
    pub wall_time_s: f64,
    #[serde(default)]
    pub train_time_s: f64,
    /// Iterations timed into `train_time_s` (a process's first one compiles and is not).
    #[serde(default)]
    pub timed_iterations: u64,
    /// The preference loop's counters and teacher state (Bi-GRASP base phase).
    #[serde(default)]
    pub preference: Option<preference::PreferenceState>,
}

pub const MANIFEST_FORMAT: u32 = 2;

impl CheckpointManifest {
    /// The manifest of a run's complete checkpoint `name`, if there is one.
    pub fn read(run: &RunDir, name: &str) -> Result<Option<Self>, OrchestratorError> {
        let path = run.checkpoint(name).join(bigrasp_store::CHECKPOINT_MANIFEST);
        if !path.is_file() {
            return Ok(None);
        }
        let bytes = std::fs::read(&path).map_err(|e| OrchestratorError::Invalid(format!("{}: {e}", path.display())))?;
        let manifest: Self = serde_json::from_slice(&bytes).map_err(|e| {
            OrchestratorError::Invalid(format!(
                "{}: not a checkpoint manifest this version can resume from ({e})",
                path.display()
            ))
        })?;
        if manifest.format != MANIFEST_FORMAT {
            return Err(OrchestratorError::Invalid(format!(
                "{}: checkpoint format {} (this version resumes format {MANIFEST_FORMAT})",
                path.display(),
                manifest.format
            )));
        }
        Ok(Some(manifest))
    }
}

/// Phases that finished, with their summaries (`phases.json`), so a resumed run skips them.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct FinishedPhases {
    #[serde(default)]
    pretrain: Option<PhaseSummary>,
    #[serde(default)]
    base: Option<PhaseSummary>,
    #[serde(default)]
    adaptation: Option<PhaseSummary>,
    #[serde(default)]
    finetune: Option<PhaseSummary>,
}

const PHASES_FILE: &str = "phases.json";

/// The phase an interrupt cut short, with what it did.
type CutPhase = Option<(&'static str, PhaseSummary)>;

impl FinishedPhases {
    fn read(run: &RunDir) -> Result<Self, OrchestratorError> {
        let path = run.root.join(PHASES_FILE);
        if !path.is_file() {
            return Ok(Self::default());
        }
        let bytes = std::fs::read(&path).map_err(|e| OrchestratorError::Invalid(format!("{}: {e}", path.display())))?;
        serde_json::from_slice(&bytes).map_err(|e| OrchestratorError::Invalid(format!("{}: {e}", path.display())))
    }

    fn write(&self, run: &RunDir) -> Result<(), OrchestratorError> {
        write_atomic(&run.root.join(PHASES_FILE), &serde_json::to_vec_pretty(self).expect("phases serialise"))?;
        Ok(())
    }

    /// Phase `name`'s summary: `Some` once it finished.
    fn slot(&mut self, name: &str) -> &mut Option<PhaseSummary> {
        match name {
            "pretrain" => &mut self.pretrain,
            "base" => &mut self.base,
            "adaptation" => &mut self.adaptation,
            _ => &mut self.finetune,
        }
    }

    /// Record how phase `name` ended: finished (saved to `phases.json`, skipped by a
    /// resume) or stopped (the run's cut phase). Returns whether it was stopped.
    fn record(
        &mut self,
        run: &RunDir,
        cut: &mut CutPhase,
        name: &'static str,
        (summary, stopped): (PhaseSummary, bool),
    ) -> Result<bool, OrchestratorError> {
        if stopped {
            *cut = Some((name, summary));
        } else {
            *self.slot(name) = Some(summary);
            self.write(run)?;
        }
        Ok(stopped)
    }
}

/// A table row as a JSON object.
pub fn row_json(row: &[(String, Value)]) -> serde_json::Value {
    serde_json::Value::Object(row.iter().map(|(k, v)| (k.clone(), v.to_json())).collect())
}

/// Where one phase writes and how often it evaluates.
struct Phase {
    name: &'static str,
    metrics: PathBuf,
    eval: PathBuf,
    /// Checkpoint names `<prefix>best` and `<prefix>latest`.
    checkpoint_prefix: &'static str,
    iterations: u64,
    eval_every: u64,
    /// Evaluations before this many env steps never become `best` (report 4.1.1: the
    /// base policy is chosen among those trained on the full randomisation).
    best_after_env_steps: u64,
}

/// Bi-GRASP's unsupervised pretraining phase's tables in the run directory: (metrics, eval).
const PRETRAIN_TABLES: (&str, &str) = ("pretrain_metrics.arrow", "pretrain_eval.arrow");

/// The phases after the base policy's, whose evaluations are deployment evaluations.
const DEPLOYMENT_PHASES: [&str; 2] = ["adaptation", "finetune"];

/// A deployment phase's tables in the run directory: (metrics, eval).
fn deployment_tables(name: &str) -> (String, String) {
    (format!("{name}_metrics.arrow"), format!("{name}_eval.arrow"))
}

impl Phase {
    /// A phase after the base policy's whose evaluations are deployment evaluations
    /// (`deployment_tables`): every evaluation may become `best`.
    fn deployment(
        run: &RunDir,
        name: &'static str,
        checkpoint_prefix: &'static str,
        total_env_steps: u64,
        steps_per_iteration: u64,
        eval_every: u32,
    ) -> Self {
        let (metrics, eval) = deployment_tables(name);
        Self {
            name,
            metrics: run.root.join(metrics),
            eval: run.root.join(eval),
            checkpoint_prefix,
            iterations: total_env_steps.div_ceil(steps_per_iteration).max(1),
            eval_every: u64::from(eval_every),
            best_after_env_steps: 0,
        }
    }
}

/// Train a base policy (and, when `[adaptation]` is enabled, its RMA adapter next):
/// iterations, periodic evaluation, checkpoints, summary. With `resume`, phases that
/// finished are skipped and the phase that was cut goes on from its `latest`
/// checkpoint; its tables are cut back to that checkpoint first, so no iteration
/// appears twice.
pub fn run_training(
    backend: &dyn Backend,
    cfg: &PipelineConfig,
    run: &RunDir,
    opts: RunOptions,
    resume: bool,
) -> Result<RunSummary, OrchestratorError> {
    let device = backend.device()?;
    let mut finished = if resume { FinishedPhases::read(run)? } else { FinishedPhases::default() };
    let checkpoint = |name: &str| if resume { CheckpointManifest::read(run, name) } else { Ok(None) };
    let mut interrupted = false;
    let mut preference = None;
    let mut cut: CutPhase = None;

    if finished.base.is_none() {
        tracing::info!(task = %cfg.task.name, num_envs = cfg.task.num_envs, device = %device, "building kernels (first iteration compiles)");
        let build_start = Instant::now();
        let mut trainer = backend.new_trainer(&cfg.to_json())?;
        tracing::info!(built_in_s = build_start.elapsed().as_secs_f64(), "kernels built");
        // Loaded now: the preference loop starts from this checkpoint's counters.
        let base_resume = load_resume_point(trainer.as_mut(), run, "latest", checkpoint("latest"))?;
        let mut preference_loop = None;
        if cfg.preference.enabled {
            let task = backend
                .tasks()?
                .into_iter()
                .find(|t| t.name == cfg.task.name)
                .map_or_else(|| cfg.task.name.clone(), |t| t.description);
            let state = base_resume.as_ref().and_then(|m| m.preference.clone());
            let mut prefs = preference::PreferenceLoop::new(
                cfg,
                run.root.join("preferences.arrow"),
                task,
                resume.then_some(state.unwrap_or_default()),
            )?;
            if base_resume.is_none() {
                let steps = trainer.env_steps_per_iteration()?.max(1);
                let pretrain_iterations = cfg.preference.pretrain_env_steps.div_ceil(steps);
                if pretrain_iterations > 0 && finished.pretrain.is_none() {
                    tracing::info!(iterations = pretrain_iterations, "unsupervised pretraining (state-entropy reward)");
                    trainer.set_phase("pretrain")?;
                    let phase = Phase {
                        name: "pretrain",
                        metrics: run.root.join(PRETRAIN_TABLES.0),
                        eval: run.root.join(PRETRAIN_TABLES.1),
                        checkpoint_prefix: "pretrain_",
                        iterations: pretrain_iterations,
                        eval_every: 0,
                        best_after_env_steps: u64::MAX,
                    };
                    let start =
                        load_resume_point(trainer.as_mut(), run, "pretrain_latest", checkpoint("pretrain_latest"))?;
                    let outcome = run_phase(backend, cfg, run, opts, trainer.as_mut(), &phase, None, start)?;
                    interrupted = finished.record(run, &mut cut, "pretrain", outcome)?;
                } else if pretrain_iterations > 0 {
                    // Pretraining finished, the base phase had not checkpointed yet.
                    trainer.load_checkpoint(&run.checkpoint("pretrain_latest"))?;
                }
                if !interrupted {
                    trainer.set_phase("train")?;
                    prefs.initial_round(trainer.as_mut())?;
                }
            }
            preference_loop = Some(prefs);
        }
        if !interrupted {
            tracing::info!("base policy phase");
            let base = Phase {
                name: "base",
                metrics: run.metrics(),
                eval: run.eval(),
                checkpoint_prefix: "",
                iterations: cfg.num_iterations(),
                eval_every: u64::from(cfg.eval.every),
                best_after_env_steps: if cfg.randomization.enabled { cfg.randomization.end_step } else { 0 },
            };
            let start = base_resume;
            let outcome = run_phase(backend, cfg, run, opts, trainer.as_mut(), &base, preference_loop.as_mut(), start)?;
            interrupted = finished.record(run, &mut cut, "base", outcome)?;
        }
        if let Some(prefs) = preference_loop.as_mut() {
            prefs.finish(trainer.as_mut())?;
            let accuracy = prefs.teacher_accuracy();
            preference = Some(PreferenceSummary {
                queries: prefs.queries_total(),
                teacher_accuracy: accuracy.is_finite().then_some(accuracy),
            });
        }
    } else if cfg.preference.enabled {
        let state = CheckpointManifest::read(run, "latest")?.and_then(|m| m.preference).unwrap_or_default();
        let accuracy = state.teacher_accuracy();
        preference = Some(PreferenceSummary {
            queries: state.queries_total,
            teacher_accuracy: accuracy.is_finite().then_some(accuracy),
        });
    }

    if cfg.adaptation.enabled && !interrupted && finished.adaptation.is_none() {
        // Report 4.1.3: the adapter learns from the base policy chosen by evaluation.
        let base_ckpt = best_or_latest(finished.base.as_ref(), "best", "latest");
        tracing::info!(base_checkpoint = base_ckpt, "adaptation phase (base policy and encoder frozen)");
        if let Some(message) = short_adaptation_ramp(cfg) {
            tracing::warn!("{message}");
        }
        let mut adapter = backend.new_adapter(&cfg.to_json(), &run.checkpoint(base_ckpt))?;
        let steps = adapter.env_steps_per_iteration()?.max(1);
        let phase = Phase::deployment(
            run,
            "adaptation",
            "adapter_",
            cfg.adaptation.total_env_steps,
            steps,
            cfg.adaptation.eval_every,
        );
        let start = load_resume_point(adapter.as_mut(), run, "adapter_latest", checkpoint("adapter_latest"))?;
        let outcome = run_phase(backend, cfg, run, opts, adapter.as_mut(), &phase, None, start)?;
        interrupted = finished.record(run, &mut cut, "adaptation", outcome)?;
    }

    if cfg.finetune.enabled && !interrupted && finished.finetune.is_none() {
        // Report 4.1.5: the policy learns to act on the adapter's estimate. Built on the
        // checkpoints the adaptation phase used and chose (its critic, the adapter).
        let base_ckpt = best_or_latest(finished.base.as_ref(), "best", "latest");
        let adapter_ckpt = best_or_latest(finished.adaptation.as_ref(), "adapter_best", "adapter_latest");
        tracing::info!(
            base_checkpoint = base_ckpt,
            adapter_checkpoint = adapter_ckpt,
            "fine-tuning phase (adapter frozen)"
        );
        let mut finetuner =
            backend.new_finetuner(&cfg.to_json(), &run.checkpoint(base_ckpt), &run.checkpoint(adapter_ckpt))?;
        let steps = finetuner.env_steps_per_iteration()?.max(1);
        let phase = Phase::deployment(
            run,
            "finetune",
            "finetune_",
            cfg.finetune.total_env_steps,
            steps,
            cfg.finetune.eval_every,
        );
        let start = load_resume_point(finetuner.as_mut(), run, "finetune_latest", checkpoint("finetune_latest"))?;
        let outcome = run_phase(backend, cfg, run, opts, finetuner.as_mut(), &phase, None, start)?;
        interrupted = finished.record(run, &mut cut, "finetune", outcome)?;
    }

    let mut cut_phase = |name: &str| cut.take_if(|(n, _)| *n == name).map(|(_, s)| s);
    let summary = RunSummary {
        run_dir: run.root.clone(),
        task: cfg.task.name.clone(),
        device,
        pretraining: finished.pretrain.or_else(|| cut_phase("pretrain")),
        base: finished.base.or_else(|| cut_phase("base")).unwrap_or_else(PhaseSummary::empty),
        adaptation: finished.adaptation.or_else(|| cut_phase("adaptation")),
        finetune: finished.finetune.or_else(|| cut_phase("finetune")),
        preference,
        interrupted,
        rollbacks: 0,
    };
    write_atomic(&run.summary(), &serde_json::to_vec_pretty(&summary).expect("summary serialises"))?;
    Ok(summary)
}

/// Why `cfg` cannot build on the finished base phase of `source` (a run made by `run` with
/// config `source_cfg`), or None: the later phases load its policy's parameters, so the
/// task, the learner, the encoder and the networks must be the same, and there must be a
/// later phase. The env steps per iteration and the ramp must be too: the adaptation
/// continues the base's ramp from its iteration count times this config's batch.
pub fn base_from_mismatch(cfg: &PipelineConfig, source_cfg: &PipelineConfig) -> Option<String> {
    if !cfg.adaptation.enabled {
        return Some("needs `adaptation.enabled = true`: the base phase is what it skips".into());
    }
    if cfg.preference.enabled {
        return Some("is for RMA configs; a Bi-GRASP base phase is not taken from another run".into());
    }
    let same = [
        ("task.name", cfg.task.name == source_cfg.task.name),
        ("train.algorithm", cfg.train.algorithm == source_cfg.train.algorithm),
        ("encoder", cfg.encoder == source_cfg.encoder),
        ("ppo.hidden_sizes", cfg.ppo.hidden_sizes == source_cfg.ppo.hidden_sizes),
        ("sac.hidden_sizes", cfg.sac.hidden_sizes == source_cfg.sac.hidden_sizes),
        ("task.num_envs", cfg.task.num_envs == source_cfg.task.num_envs),
        ("ppo.rollout_steps", cfg.ppo.rollout_steps == source_cfg.ppo.rollout_steps),
        ("sac.steps_per_iteration", cfg.sac.steps_per_iteration == source_cfg.sac.steps_per_iteration),
        ("randomization", cfg.randomization == source_cfg.randomization),
    ];
    let differ: Vec<&str> = same.iter().filter(|(_, ok)| !ok).map(|(key, _)| *key).collect();
    (!differ.is_empty())
        .then(|| format!("its base policy was trained with another {} than this config's", differ.join(", ")))
}

/// Start `run` (just created, empty but for its config) from the finished base phase of
/// `source`: its chosen checkpoint (`best`, else `latest`), its tables and its entry in
/// `phases.json`, so that `run_pipeline(.., resume = true)` goes straight to adaptation
/// (report Algorithm 2 on an existing base policy: a new adapter, depth or length without
/// retraining the base). Returns the checkpoint's name.
pub fn adopt_base_phase(source: &RunDir, run: &RunDir) -> Result<&'static str, OrchestratorError> {
    let phases = FinishedPhases::read(source)?;
    let Some(base) = phases.base else {
        return Err(OrchestratorError::Invalid(format!(
            "{}: its base phase has not finished (no `base` in {PHASES_FILE}); finish it with `run --resume` first",
            source.root.display()
        )));
    };
    let name = best_or_latest(Some(&base), "best", "latest");
    let from = source.checkpoint(name);
    if CheckpointManifest::read(source, name)?.is_none() {
        return Err(OrchestratorError::Invalid(format!(
            "{}: the base phase's checkpoint `{name}` is missing or incomplete",
            from.display()
        )));
    }
    let to = run.checkpoint(name);
    // Bad input as a whole: the source run directory is what cannot be read.
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |e: std::io::Error| OrchestratorError::Invalid(format!("{path}: {e}"))
    };
    std::fs::create_dir_all(&to).map_err(io(&to))?;
    for entry in std::fs::read_dir(&from).map_err(io(&from))? {
        let path = entry.map_err(io(&from))?.path();
        if path.is_file() {
            std::fs::copy(&path, to.join(path.file_name().unwrap_or_default())).map_err(io(&path))?;
        }
    }
    for (table, target) in [(source.metrics(), run.metrics()), (source.eval(), run.eval())] {
        if table.is_file() {
            std::fs::copy(&table, &target).map_err(io(&table))?;
        }
    }
    FinishedPhases { base: Some(base), ..FinishedPhases::default() }.write(run)?;
    Ok(name)
}

/// The checkpoint of a finished phase that the next phase builds on: the best evaluation's
/// when the phase saved one, else its last.
fn best_or_latest(phase: Option<&PhaseSummary>, best: &'static str, latest: &'static str) -> &'static str {
    if phase.and_then(|p| p.best_checkpoint.as_ref()).is_some() {
        best
    } else {
        latest
    }
}

/// Load checkpoint `name` into `trainer` when resuming from it; a damaged one (manifest
/// or state unreadable) falls back to its previous version, and to a fresh start of
/// the phase when there is none.
fn load_resume_point(
    trainer: &mut dyn Trainer,
    run: &RunDir,
    name: &str,
    manifest: Result<Option<CheckpointManifest>, OrchestratorError>,
) -> Result<Option<CheckpointManifest>, OrchestratorError> {
    let newest = match manifest {
        Ok(None) => return Ok(None),
        Ok(Some(m)) => match trainer.load_checkpoint(&run.checkpoint(name)) {
            Ok(()) => {
                tracing::info!(checkpoint = name, iteration = m.iteration, "resuming");
                if bigrasp_store::is_portable_only(&run.checkpoint(name)) {
                    tracing::warn!(
                        checkpoint = name,
                        "portable checkpoint (no state.npz): networks, optimisers, keys and counters \
                         resume; env states are drawn afresh where the randomisation ramp stands, and any \
                         replay buffer starts empty"
                    );
                }
                return Ok(Some(m));
            }
            Err(e) => e.message,
        },
        Err(e) => e.to_string(),
    };
    let prev = previous_checkpoint(&run.checkpoint(name));
    let prev_name = prev.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    tracing::warn!(checkpoint = name, error = %newest, fallback = %prev_name, "checkpoint damaged; falling back to its previous version");
    match CheckpointManifest::read(run, &prev_name)? {
        Some(m) => {
            trainer.load_checkpoint(&prev)?;
            tracing::info!(checkpoint = %prev_name, iteration = m.iteration, "resuming");
            Ok(Some(m))
        }
        None => Err(OrchestratorError::Invalid(format!(
            "{}: checkpoint `{name}` is damaged ({newest}) and there is no previous version to fall back to",
            run.root.display()
        ))),
    }
}

/// One phase: `phase.iterations` fused kernel iterations with metrics rows, evaluations
/// every `eval_every` (and at the end), the best and latest checkpoints. Returns the
/// phase's summary and whether the user interrupted it.
#[allow(clippy::too_many_arguments)]
fn run_phase(
    backend: &dyn Backend,
    cfg: &PipelineConfig,
    run: &RunDir,
    opts: RunOptions,
    trainer: &mut dyn Trainer,
    phase: &Phase,
    mut preferences: Option<&mut preference::PreferenceLoop>,
    resume: Option<CheckpointManifest>,
) -> Result<(PhaseSummary, bool), OrchestratorError> {
    let steps_per_iter = trainer.env_steps_per_iteration()?;
    let iterations = phase.iterations;
    let first = resume.as_ref().map_or(0, |m| m.iteration);
    tracing::info!(phase = phase.name, iterations, first_iteration = first + 1, steps_per_iter, "training");
    if phase.eval_every > 0 {
        let episode_length = cfg.task.episode_length.or_else(|| {
            let tasks = backend.tasks().ok()?;
            tasks.into_iter().find(|t| t.name == cfg.task.name).map(|t| t.episode_length)
        });
        // A deployment evaluation rolls out three policies: z_hat, z_hat refreshed every k
        // steps, and the base policy with z.
        let rollouts = if DEPLOYMENT_PHASES.contains(&phase.name) { 3 } else { 1 };
        let episodes = u64::from(cfg.eval.num_envs) * rollouts;
        if let Some(message) = costly_evaluations(phase, steps_per_iter, episodes, episode_length) {
            tracing::warn!("{message}");
        }
    }

    // Rows after the checkpoint were made by iterations that are about to run again.
    let upto = |row: &bigrasp_store::Row| get_i64(row, "iteration").is_some_and(|i| i as u64 <= first);
    let (mut metrics, superseded) = TableWriter::reopen(phase.metrics.clone(), upto)?;
    keep_superseded(&phase.metrics, superseded, first);
    let (mut evals, superseded) = TableWriter::reopen(phase.eval.clone(), upto)?;
    keep_superseded(&phase.eval, superseded, first);
    let progress = if opts.quiet { ProgressBar::hidden() } else { ProgressBar::new(iterations) };
    progress.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {prefix} {bar:30} {pos}/{len} it  {msg}")
            .expect("static template")
            .progress_chars("=> "),
    );
    progress.set_prefix(phase.name);
    progress.enable_steady_tick(Duration::from_millis(250));

    let start = Instant::now();
    let earlier_wall_s = resume.as_ref().map_or(0.0, |m| m.wall_time_s);
    let mut train_time_s = resume.as_ref().map_or(0.0, |m| m.train_time_s);
    let mut timed_iterations = resume.as_ref().map_or(0, |m| m.timed_iterations);
    let mut best: Option<(f64, String)> = resume.as_ref().and_then(|m| m.best.clone());
    let mut best_eval = resume.as_ref().and_then(|m| m.best_eval.clone());
    let mut final_eval = resume.as_ref().and_then(|m| m.last_eval.clone());
    let mut last_log = Instant::now();
    // Train success of the latest iteration in which an episode ended: an iteration shorter
    // than an episode (SAC's 8 steps against Push Box's 16) reports 0 with no episode done.
    let mut train_success = f64::NAN;
    let mut done_iterations = first;
    progress.set_position(first);
    let mut interrupted = false;
    let ckpt_every = u64::from(cfg.train.checkpoint_every);
    let ckpt_min_interval = Duration::from_secs_f64(cfg.train.checkpoint_min_interval_s);
    let mut last_checkpoint = Instant::now();
    let best_name = format!("{}best", phase.checkpoint_prefix);
    let latest_name = format!("{}latest", phase.checkpoint_prefix);

    for it in first + 1..=iterations {
        let t0 = Instant::now();
        let out = trainer.train_iteration()?;
        let dt = t0.elapsed().as_secs_f64();
        for (name, value) in &out {
            let x = scalar(value).as_f64().unwrap_or(0.0);
            if watched_metric(name) && !x.is_finite() {
                // The row is not written (the iteration runs again): log it, for diagnosis.
                let all: Vec<String> = out
                    .iter()
                    .map(|(k, v)| match scalar(v) {
                        Value::F64(x) => format!("{k}={x}"),
                        other => format!("{k}={}", other.to_json()),
                    })
                    .collect();
                tracing::warn!(phase = phase.name, iteration = it, metrics = %all.join(" "), "non-finite iteration");
                return Err(OrchestratorError::NonFinite {
                    phase: phase.name.into(),
                    iteration: it,
                    metric: name.clone(),
                    value: x,
                });
            }
        }
        let env_steps = it * steps_per_iter;
        let sps = steps_per_iter as f64 / dt;
        // The first iteration of a process includes compilation: throughput counts the rest.
        if it > first + 1 {
            train_time_s += dt;
            timed_iterations += 1;
        }
        let mut row = vec![
            ("iteration".to_string(), Value::I64(it as i64)),
            ("env_steps".to_string(), Value::I64(env_steps as i64)),
            ("wall_time_s".to_string(), Value::F64(earlier_wall_s + start.elapsed().as_secs_f64())),
            ("iteration_time_s".to_string(), Value::F64(dt)),
            ("env_steps_per_s".to_string(), Value::F64(sps)),
        ];
        row.extend(out.iter().map(|(k, v)| (k.clone(), scalar(v))));
        if let Some(prefs) = preferences.as_deref_mut() {
            row.extend(prefs.after_iteration(trainer, it)?);
        }
        metrics.append(&row)?;
        done_iterations = it;
        if phase.name == "base" && opts.inject_nonfinite_at == Some(it) {
            tracing::warn!(iteration = it, "train.inject_nonfinite_at: poisoning the policy parameters with NaN");
            trainer.poison_parameters()?;
        }

        if let Some(success) = latest_train_success(&row) {
            train_success = success;
        }
        progress.set_position(it);
        progress.set_message(format!("{:.0} steps/s  train success_once {:.3}", sps, train_success));
        if last_log.elapsed() > Duration::from_secs(30) || it == first + 1 {
            tracing::info!(
                phase = phase.name,
                iteration = it,
                env_steps,
                env_steps_per_s = sps as u64,
                success_once = train_success,
                "progress"
            );
            last_log = Instant::now();
        }

        let stop = backend.interrupted();
        // A stop skips the closing evaluation: it would use an evaluation key the
        // resumed run needs for its own schedule (resumed evaluations stay identical).
        let last = it == iterations;
        if (phase.eval_every > 0 && it % phase.eval_every == 0) || last {
            let out = trainer.evaluate()?;
            let mut row = vec![
                ("iteration".to_string(), Value::I64(it as i64)),
                ("env_steps".to_string(), Value::I64(env_steps as i64)),
                ("num_envs".to_string(), Value::I64(i64::from(cfg.eval.num_envs))),
            ];
            row.extend(summarise_eval(&out));
            evals.append(&row)?;
            let s = get_f64(&row, "success_once").unwrap_or(0.0);
            tracing::info!(
                phase = phase.name,
                iteration = it,
                eval_success_once = s,
                eval_success_at_end = get_f64(&row, "success_at_end"),
                "evaluation"
            );
            progress.println(format!("{} eval @ {env_steps} steps: success_once {s:.3}", phase.name));
            final_eval = Some(row_json(&row));
            if env_steps >= phase.best_after_env_steps && improves_on_best(&row, best.as_ref(), best_eval.as_ref()) {
                best = Some((s, best_name.clone()));
                best_eval = final_eval.clone();
                let manifest = manifest(
                    phase,
                    it,
                    env_steps,
                    (&best, &best_eval),
                    &final_eval,
                    (earlier_wall_s + start.elapsed().as_secs_f64(), train_time_s, timed_iterations),
                    None,
                );
                save_checkpoint(trainer, run, &best_name, &manifest)?;
            }
        }
        let periodic = it % ckpt_every == 0 && last_checkpoint.elapsed() >= ckpt_min_interval;
        if periodic || last || stop {
            // An answer still out is folded in first, so the checkpoint holds every label asked for.
            let prefs = match preferences.as_deref_mut() {
                Some(p) => Some(p.settle(trainer)?),
                None => None,
            };
            let manifest = manifest(
                phase,
                it,
                env_steps,
                (&best, &best_eval),
                &final_eval,
                (earlier_wall_s + start.elapsed().as_secs_f64(), train_time_s, timed_iterations),
                prefs,
            );
            save_checkpoint(trainer, run, &latest_name, &manifest)?;
            last_checkpoint = Instant::now();
        }
        if stop {
            interrupted = true;
            progress.println("interrupted: checkpoint written, stopping");
            break;
        }
    }
    progress.finish_and_clear();
    metrics.finish()?;
    evals.finish()?;
    let wall = earlier_wall_s + start.elapsed().as_secs_f64();
    let env_steps = done_iterations * steps_per_iter;
    let timed_sps = if timed_iterations > 0 && train_time_s > 0.0 {
        (timed_iterations * steps_per_iter) as f64 / train_time_s
    } else {
        env_steps as f64 / wall
    };
    let summary = PhaseSummary {
        iterations: done_iterations,
        env_steps,
        wall_time_s: wall,
        env_steps_per_s: timed_sps,
        final_eval,
        best_success_once: best.as_ref().map(|b| b.0),
        best_checkpoint: best.map(|b| b.1),
        best_eval,
    };
    Ok((summary, interrupted))
}

/// With `adaptation.ramp = "restart"` the randomisation ramp replays on the adaptation's
/// own step count while deployment is evaluated at the base policy's final randomisation:
/// an adaptation shorter than the ramp never trains the adapter on the ranges it is
/// evaluated on.
fn short_adaptation_ramp(cfg: &PipelineConfig) -> Option<String> {
    let (steps, start, end) =
        (cfg.adaptation.total_env_steps, cfg.randomization.start_step, cfg.randomization.end_step);
    let restarts = cfg.adaptation.ramp == bigrasp_config::AdaptationRamp::Restart;
    (cfg.randomization.enabled && restarts && steps < end).then(|| {
        let beta = steps.saturating_sub(start) as f64 / (end - start) as f64;
        format!(
            "adaptation.total_env_steps = {steps} ends before randomization.end_step = {end}: with \
             adaptation.ramp = \"restart\" the adapter's randomisation reaches beta {:.2} at most, while \
             deployment is evaluated at the base policy's final randomisation; raise adaptation.total_env_steps \
             to {end} or set adaptation.ramp = \"continue\"",
            beta
        )
    })
}

/// Share of a phase's env steps that its evaluations add on top of training, above which
/// the run warns: a Bi-GRASP run with one env step per env and iteration evaluated every 20
/// iterations (the thirty-second session's Drawer run) spent about half its wall time evaluating.
const EVAL_SHARE_WARN: f64 = 0.25;

/// The warning for evaluations that roll out more than `EVAL_SHARE_WARN` of the env
/// steps that training takes between two of them, with the `eval_every` that would not.
/// Phases shorter than a million env steps (smoke runs) are not worth the line.
fn costly_evaluations(
    phase: &Phase,
    steps_per_iter: u64,
    episodes: u64,
    episode_length: Option<u32>,
) -> Option<String> {
    let episode_length = episode_length?;
    let eval_steps = episodes * u64::from(episode_length);
    let train_steps = phase.eval_every.checked_mul(steps_per_iter).filter(|&n| n > 0)?;
    if phase.iterations.saturating_mul(steps_per_iter) < 1_000_000 {
        return None;
    }
    let share = eval_steps as f64 / train_steps as f64;
    (share > EVAL_SHARE_WARN).then(|| {
        let key = match phase.name {
            "base" => "eval.every",
            "adaptation" => "adaptation.eval_every",
            _ => "finetune.eval_every",
        };
        let enough = (eval_steps as f64 / (EVAL_SHARE_WARN * steps_per_iter as f64)).ceil() as u64;
        format!(
            "{} phase: each evaluation rolls out {eval_steps} env steps ({episodes} episodes of {} steps) every \
             {} iterations of {steps_per_iter} env steps, {:.0}% on top of training; {key} = {enough} or more \
             keeps it at {:.0}%",
            phase.name,
            episode_length,
            phase.eval_every,
            100.0 * share,
            100.0 * EVAL_SHARE_WARN
        )
    })
}

/// Whether an evaluation row beats the phase's best: a higher success_once (the report's
/// criterion), or an equal one with a higher success_at_end. Once success_once saturates
/// at 1.0 the tie-break keeps the policy that also ends its episodes in success, instead
/// of the first evaluation that touched the goal.
fn improves_on_best(
    row: &[(String, Value)],
    best: Option<&(f64, String)>,
    best_eval: Option<&serde_json::Value>,
) -> bool {
    let Some((best_once, _)) = best else { return true };
    let once = get_f64(row, "success_once").unwrap_or(0.0);
    if once != *best_once {
        return once > *best_once;
    }
    let at_end = get_f64(row, "success_at_end").unwrap_or(f64::NEG_INFINITY);
    // A manifest written before the row was kept has no tie-break: only a higher score wins.
    let best_at_end = best_eval.and_then(|e| e.get("success_at_end")).and_then(serde_json::Value::as_f64);
    best_at_end.is_some_and(|b| at_end > b)
}

/// `times`: (wall, timed iteration seconds, timed iterations) of the phase so far.
fn manifest(
    phase: &Phase,
    iteration: u64,
    env_steps: u64,
    (best, best_eval): (&Option<(f64, String)>, &Option<serde_json::Value>),
    last_eval: &Option<serde_json::Value>,
    (wall_time_s, train_time_s, timed_iterations): (f64, f64, u64),
    preference: Option<preference::PreferenceState>,
) -> CheckpointManifest {
    CheckpointManifest {
        format: MANIFEST_FORMAT,
        phase: phase.name.to_string(),
        iteration,
        env_steps,
        best: best.clone(),
        best_eval: best_eval.clone(),
        last_eval: last_eval.clone(),
        wall_time_s,
        train_time_s,
        timed_iterations,
        preference,
    }
}

fn save_checkpoint(
    trainer: &mut dyn Trainer,
    run: &RunDir,
    name: &str,
    manifest: &CheckpointManifest,
) -> Result<(), OrchestratorError> {
    let iteration = manifest.iteration;
    let manifest = serde_json::to_value(manifest).expect("manifest serialises");
    let mut kernel_error = None;
    // The `latest` checkpoints keep their previous version: a resume falls back to it.
    let keep_previous = name.ends_with("latest");
    let result = publish_checkpoint_with(&run.checkpoint(name), &manifest, keep_previous, |dir| {
        trainer.save_checkpoint(dir).map_err(|e| {
            let msg = e.message.clone();
            kernel_error = Some(e);
            msg
        })
    });
    if let Some(e) = kernel_error {
        return Err(e.into());
    }
    result?;
    tracing::info!(checkpoint = name, iteration, "checkpoint written");
    Ok(())
}

/// Evaluate a run's checkpoint (`best` or `latest`) and return the eval row.
pub fn evaluate_checkpoint(
    backend: &dyn Backend,
    cfg: &PipelineConfig,
    run: &RunDir,
    checkpoint: &str,
) -> Result<serde_json::Value, OrchestratorError> {
    let dir = run.checkpoint(checkpoint);
    if !dir.join(bigrasp_store::CHECKPOINT_MANIFEST).is_file() {
        let have = run.list_checkpoints()?;
        return Err(OrchestratorError::Invalid(format!(
            "{}: no complete checkpoint `{checkpoint}`; available: {}",
            run.root.display(),
            if have.is_empty() { "none".to_string() } else { have.join(", ") }
        )));
    }
    if let Some(m) = CheckpointManifest::read(run, checkpoint)? {
        if DEPLOYMENT_PHASES.contains(&m.phase.as_str()) {
            let (_, table) = deployment_tables(&m.phase);
            return Err(OrchestratorError::Invalid(format!(
                "{}: `{checkpoint}` is a {} checkpoint; `eval` evaluates base-policy checkpoints (best, latest). \
                 Its deployment evaluations are in {table}; `export --what trajectories --checkpoint {checkpoint}` \
                 rolls it out",
                run.root.display(),
                m.phase
            )));
        }
    }
    let mut trainer = backend.new_trainer(&cfg.to_json())?;
    trainer.load_checkpoint(&dir)?;
    let out = trainer.evaluate()?;
    let mut row = vec![
        ("checkpoint".to_string(), Value::Str(checkpoint.into())),
        ("num_envs".to_string(), Value::I64(i64::from(cfg.eval.num_envs))),
    ];
    row.extend(summarise_eval(&out));
    Ok(row_json(&row))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_floats_read_back_exactly() {
        // A wall time from a run's phases.json that the default parser read one ulp off.
        let written = 7.587_907_450_999_999_5_f64;
        let text = serde_json::to_string(&written).expect("a finite float serialises");
        assert_eq!(serde_json::from_str::<f64>(&text).expect("it parses"), written, "{text}");
    }

    #[test]
    fn an_out_of_memory_kernel_error_says_what_to_lower() {
        // XLA's own line, as the CPU gave it for the adaptation phase's 26 GB buffer.
        let oom = KernelError::new("JaxRuntimeError: RESOURCE_EXHAUSTED: Out of memory allocating 26161578808 bytes.");
        let shown = OrchestratorError::Kernel(oom).to_string();
        assert!(shown.starts_with("kernel failed: JaxRuntimeError: RESOURCE_EXHAUSTED"), "{shown}");
        for names in ["task.num_envs", "adaptation.num_minibatches", "XLA_PYTHON_CLIENT_MEM_FRACTION"] {
            assert!(shown.contains(names), "{shown}");
        }
        let other = KernelError::new("ValueError: no such task").to_string();
        assert_eq!(other, "ValueError: no such task", "other failures carry no memory hint");
    }

    #[test]
    fn eval_summary_means_and_std() {
        let out = vec![
            ("success_once".to_string(), KernelValue::PerEnv(vec![1.0, 0.0, 1.0, 1.0])),
            ("episode_return".to_string(), KernelValue::PerEnv(vec![1.0, 3.0])),
        ];
        let row = summarise_eval(&out);
        assert_eq!(get_f64(&row, "success_once"), Some(0.75));
        assert_eq!(get_f64(&row, "episode_return"), Some(2.0));
        assert_eq!(get_f64(&row, "episode_return_std"), Some(1.0));
    }

    #[test]
    fn best_checkpoint_breaks_success_once_ties_by_success_at_end() {
        let row = |once: f64, at_end: f64| {
            vec![("success_once".to_string(), Value::F64(once)), ("success_at_end".to_string(), Value::F64(at_end))]
        };
        let best = (1.0, "best".to_string());
        let best_eval = serde_json::json!({"success_once": 1.0, "success_at_end": 0.71});
        assert!(improves_on_best(&row(0.2, 0.0), None, None), "the first evaluation is the best");
        assert!(improves_on_best(&row(1.0, 0.85), Some(&best), Some(&best_eval)), "tie: a higher success_at_end wins");
        assert!(!improves_on_best(&row(1.0, 0.71), Some(&best), Some(&best_eval)), "a full tie keeps the earlier");
        assert!(!improves_on_best(&row(1.0, 0.5), Some(&best), Some(&best_eval)));
        let lower = (0.9, "best".to_string());
        assert!(improves_on_best(&row(1.0, 0.0), Some(&lower), Some(&best_eval)), "success_once comes first");
        assert!(!improves_on_best(&row(0.8, 1.0), Some(&lower), Some(&best_eval)));
        // A manifest without the row (older runs): a tie never replaces the best.
        assert!(!improves_on_best(&row(1.0, 0.99), Some(&best), None));
    }

    #[test]
    fn an_adaptation_shorter_than_the_ramp_is_named() {
        let mut cfg = bigrasp_config::default_for_task("two_robot_push_box_y");
        cfg.randomization.enabled = true;
        (cfg.randomization.start_step, cfg.randomization.end_step) = (20_000, 100_000);
        cfg.adaptation.total_env_steps = 60_000;
        assert!(short_adaptation_ramp(&cfg).is_none(), "the default ramp goes on from the base's step");
        cfg.adaptation.ramp = bigrasp_config::AdaptationRamp::Restart;
        let message = short_adaptation_ramp(&cfg).expect("a warning");
        assert!(message.contains("adaptation.total_env_steps = 60000") && message.contains("beta 0.50"), "{message}");
        cfg.adaptation.total_env_steps = 100_000;
        assert!(short_adaptation_ramp(&cfg).is_none());
        cfg.adaptation.total_env_steps = 60_000;
        cfg.randomization.enabled = false;
        assert!(short_adaptation_ramp(&cfg).is_none());
    }

    #[test]
    fn evaluations_costing_more_than_a_quarter_of_training_are_named() {
        let phase = |name, eval_every| Phase {
            name,
            metrics: PathBuf::new(),
            eval: PathBuf::new(),
            checkpoint_prefix: "",
            iterations: 500,
            eval_every,
            best_after_env_steps: 0,
        };
        // The Drawer run: 4,096 env steps an iteration, 512 envs x 100 steps every 20.
        let message = costly_evaluations(&phase("base", 20), 4096, 512, Some(100)).expect("a warning");
        assert!(message.contains("51200 env steps") && message.contains("62%"), "{message}");
        assert!(message.contains("eval.every = 50 or more"), "{message}");
        assert!(costly_evaluations(&phase("base", 50), 4096, 512, Some(100)).is_none());
        // Push Box's 16-step episodes at the same cadence cost 10%.
        assert!(costly_evaluations(&phase("base", 20), 4096, 512, Some(16)).is_none());
        // A deployment evaluation's three rollouts of 512 episodes: 153,600 env steps.
        let adapt = costly_evaluations(&phase("adaptation", 10), 4096, 3 * 512, Some(100)).expect("a warning");
        assert!(adapt.contains("adaptation.eval_every = 150 or more"), "{adapt}");
        assert!(costly_evaluations(&phase("base", 20), 4096, 512, None).is_none(), "unknown episode length");
        let smoke = Phase { iterations: 200, ..phase("base", 20) };
        assert!(costly_evaluations(&smoke, 4096, 512, Some(100)).is_none(), "under a million env steps");
    }

    #[test]
    fn train_success_skips_iterations_without_an_ended_episode() {
        let row = |done: f64, success: f64| {
            vec![("episodes_done".to_string(), Value::F64(done)), ("success_once".to_string(), Value::F64(success))]
        };
        assert_eq!(latest_train_success(&row(256.0, 0.97)), Some(0.97));
        assert_eq!(latest_train_success(&row(0.0, 0.0)), None);
        assert_eq!(latest_train_success(&[("success_once".to_string(), Value::F64(0.5))]), Some(0.5));
    }

    #[test]
    fn memory_check_names_the_key_that_overflows() {
        let cfg = bigrasp_config::default_for_task("two_robot_pick_cube"); // 2048 train + 512 eval envs
        let file = Path::new("p.toml");
        // Room for exactly 2560 envs of 1 KiB (x3 during a step): fits.
        let memory = MemoryEstimate { per_env_bytes: 1024, device_bytes: 2560 * 3 * 1024, device_count: 1 };
        check_memory(&cfg, memory, file).unwrap();
        // One env less: the evaluation envs overflow, with the largest count that fits.
        let tight = MemoryEstimate { device_bytes: memory.device_bytes - 3 * 1024, ..memory };
        let err = check_memory(&cfg, tight, file).unwrap_err().to_string();
        assert!(err.contains("key `eval.num_envs` = 512") && err.contains("allowed: at most 511"), "{err}");
        // Training envs alone don't fit: task.num_envs is named.
        let tiny = MemoryEstimate { per_env_bytes: 1024, device_bytes: 1000 * 3 * 1024, device_count: 1 };
        let err = check_memory(&cfg, tiny, file).unwrap_err().to_string();
        assert!(err.contains("key `task.num_envs` = 2048") && err.contains("at most 488"), "{err}");
        // On 8 devices each holds an eighth of the training envs: 256 + 512 fit in 1000.
        check_memory(&cfg, MemoryEstimate { device_count: 8, ..tiny }, file).unwrap();
        // On 2 devices 1024 + 512 do not; the message names the global count and limit.
        let err = check_memory(&cfg, MemoryEstimate { device_count: 2, ..tiny }, file).unwrap_err().to_string();
        assert!(err.contains("key `task.num_envs` = 2048") && err.contains("at most 976"), "{err}");
    }

    #[test]
    fn env_count_must_split_evenly_over_the_devices() {
        let cfg = bigrasp_config::default_for_task("two_robot_pick_cube"); // 2048 train envs
        let memory = MemoryEstimate { per_env_bytes: 1, device_bytes: 1 << 30, device_count: 3 };
        let err = check_memory(&cfg, memory, Path::new("p.toml")).unwrap_err().to_string();
        assert!(
            err.contains("key `task.num_envs` = 2048 is not divisible by the 3 devices")
                && err.contains("a multiple of 3, e.g. 2049"),
            "{err}"
        );
        check_memory(&cfg, MemoryEstimate { device_count: 8, ..memory }, Path::new("p.toml")).unwrap();
    }
}
