//! The `bigrasp-pipeline` command line. Thin: it parses arguments, sets up
//! logging and hands each subcommand to the library crates. The kernel backend
//! is injected so the same CLI runs inside Python (pyo3) or in tests.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use bigrasp_config::{ConfigError, PipelineConfig};
use bigrasp_orchestrator::{
    check_task, evaluate_checkpoint, run_pipeline, Backend, BenchParts, OrchestratorError, RunOptions,
};
use bigrasp_store::{RunDir, Value};
use clap::{Args, Parser, Subcommand};

/// Exit codes: 0 success, 1 runtime failure, 2 bad input (config, arguments,
/// run directory), 130 interrupted after a clean checkpoint.
pub const EXIT_FAILURE: i32 = 1;
pub const EXIT_BAD_INPUT: i32 = 2;
pub const EXIT_INTERRUPTED: i32 = 130;

#[derive(Parser, Debug)]
#[command(
    name = "bigrasp-pipeline",
    version,
    about = "GPU-first RL for two-arm manipulation: Rust orchestrator over JAX/MJX kernels.",
    propagate_version = true
)]
struct Cli {
    /// Print only warnings and errors (no progress bar).
    #[arg(long, global = true)]
    quiet: bool,
    /// Print a machine-readable JSON summary on stdout at the end.
    #[arg(long, global = true)]
    json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run a pipeline config: train, evaluate every `eval.every` iterations, checkpoint.
    #[command(after_help = "Several hosts: with BIGRASP_COORDINATOR=host:port, BIGRASP_NUM_PROCESSES and \
BIGRASP_PROCESS_ID set (or under SLURM with more than one task), every process runs the same command \
with the same --out; process 0 writes the run directory, process K only OUT.process-K. Only the base \
PPO / SAC phase runs across processes (README: Several hosts).")]
    Run(RunArgs),
    /// Evaluate a run's checkpoint on `eval.num_envs` fresh envs.
    Eval(EvalArgs),
    /// Show a run directory: config, one line per phase (iterations done of planned, env
    /// steps, env-steps/s, finished, last evaluation), last metrics, evaluations, checkpoints.
    Inspect(InspectArgs),
    /// List the tasks with episode length, observation and action sizes.
    Tasks,
    /// Measure env-steps/s of physics alone and of the full training iteration (PPO or SAC, as the config says).
    Bench(BenchArgs),
    /// Render one image pair of the config's task, ask its `[vlm_teacher]` both stages and print the answers.
    VlmCheck(VlmCheckArgs),
    /// Plot one or several runs (seeds: mean ± std) into PNGs and a report.md; optionally an episode GIF.
    Report(ReportArgs),
    /// Write a run's metrics, evaluations, preferences or checkpoint rollouts as one Arrow IPC or Parquet file.
    Export(ExportArgs),
}

#[derive(Args, Debug)]
struct ExportArgs {
    /// Run directory made by `run`.
    run_dir: PathBuf,
    /// What to export: `metrics` / `eval` (every phase's table, with run_id and phase columns), `preferences` (the answered queries), `trajectories` (roll out --checkpoint).
    #[arg(long, value_parser = ["trajectories", "preferences", "metrics", "eval"])]
    what: String,
    /// File format: `arrow` (Arrow IPC file) or `parquet` (Snappy-compressed).
    #[arg(long, default_value = "arrow", value_parser = ["arrow", "parquet"])]
    format: String,
    /// Output file to create (must not exist).
    #[arg(long)]
    out: PathBuf,
    /// Value of the run_id column (default: the run directory's name).
    #[arg(long)]
    run_id: Option<String>,
    /// Trajectories: the checkpoint to roll out, any phase's (best, latest, adapter_best, adapter_latest, finetune_best, pretrain_latest, ...).
    #[arg(long, default_value = "best")]
    checkpoint: String,
    /// Trajectories: parallel envs (default: the run's eval.num_envs).
    #[arg(long)]
    envs: Option<u32>,
    /// Trajectories: env steps per env (default: one episode of the task).
    #[arg(long)]
    steps: Option<u32>,
    /// Trajectories: the envs reset with keys jax.random.split(PRNGKey(seed), envs).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Trajectories: env steps per record batch (default: about 65536 rows a batch, 4096 with --depth).
    #[arg(long)]
    chunk_steps: Option<u32>,
    /// Trajectories: add both wrist depth images of every step (needs task.depth_cameras = true).
    #[arg(long)]
    depth: bool,
}

#[derive(Args, Debug)]
struct ReportArgs {
    /// Run directories made by `run`; several (seeds of one config) are drawn as mean ± std across the runs.
    #[arg(required = true, value_name = "RUN_DIR")]
    run_dirs: Vec<PathBuf>,
    /// Directory for report.md, the PNGs and episode.gif (created if needed); default <first RUN_DIR>/report.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Render one evaluation episode of this many envs with the first run's base policy into episode.gif (0: no video).
    #[arg(long, default_value_t = 0)]
    video: u32,
    /// Side in pixels of each env's square image in episode.gif (16 to 512).
    #[arg(long, default_value_t = 96)]
    video_size: u32,
    /// Base checkpoint the video acts with: `best` (falls back to `latest` when the run has none) or `latest`.
    #[arg(long, default_value = "best", value_parser = ["best", "latest"])]
    checkpoint: String,
}

#[derive(Args, Debug)]
struct VlmCheckArgs {
    /// Pipeline config (TOML) with a `[vlm_teacher]` section, e.g. pipelines/push_box_bigrasp.toml.
    config: PathBuf,
    /// Override a config key, e.g. --set vlm_teacher.model="gpt-4.1" (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Write the two images sent (first.png, second.png) into this directory.
    #[arg(long)]
    save_images: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct RunArgs {
    /// Pipeline config (TOML), e.g. pipelines/smoke.toml.
    #[arg(required_unless_present = "resume")]
    config: Option<PathBuf>,
    /// Run directory to create (must not exist or be empty); default runs/<run.name>-<UTC time>.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override a config key, e.g. --set task.num_envs=4096 --set ppo.learning_rate=1e-4 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Go on with a stopped or killed run from its last complete checkpoint, with the
    /// config saved in it (tables are cut back to that checkpoint first).
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["config", "out", "overrides"])]
    resume: Option<PathBuf>,
    /// Skip the base phase: take the finished base policy of RUN_DIR (its `best`, else
    /// `latest` checkpoint, its tables) and go on with this config's adaptation (and
    /// fine-tuning), e.g. to train another adapter without retraining the base policy.
    /// The task, `train.algorithm`, `[encoder]`, the hidden sizes, `task.num_envs`, the steps
    /// per iteration and `[randomization]` must match RUN_DIR's.
    #[arg(long, value_name = "RUN_DIR", requires = "config")]
    base_from: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct EvalArgs {
    /// Run directory made by `run`.
    run_dir: PathBuf,
    /// Checkpoint to evaluate: `best` (highest eval success_once, ties to the higher success_at_end) or `latest`.
    #[arg(long, default_value = "best")]
    checkpoint: String,
    /// Override a config key for evaluation only, e.g. --set eval.num_envs=1024.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
}

#[derive(Args, Debug)]
struct InspectArgs {
    /// Run directory made by `run`.
    run_dir: PathBuf,
}

#[derive(Args, Debug)]
struct BenchArgs {
    /// Task to benchmark [default: the config's task, else two_robot_pick_cube].
    #[arg(long)]
    task: Option<String>,
    /// Parallel envs [default: the config's `task.num_envs`, else 4096].
    #[arg(long)]
    envs: Option<u32>,
    /// Timed iterations (after the untimed compile iteration): physics `ppo.rollout_steps` env
    /// steps each, the loop one training iteration each.
    #[arg(long, default_value_t = 5)]
    iters: u32,
    /// Config to take the loop's settings from: `train.algorithm` picks the PPO or the SAC
    /// loop (default: the documented defaults, PPO).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Time physics only (random actions) and skip the training loop and its compile.
    #[arg(long, conflicts_with = "loop_only")]
    physics_only: bool,
    /// Time the training loop only and skip the physics program and its compile.
    #[arg(long)]
    loop_only: bool,
    /// Override a config key, as for `run`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
}

/// Log writer that goes to the run's `run.log` once the run directory exists.
#[derive(Clone, Default)]
struct RunLog(Arc<Mutex<Option<std::fs::File>>>);

impl Write for RunLog {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self.0.lock().ok().as_deref_mut().and_then(Option::as_mut) {
            Some(f) => f.write(buf),
            None => Ok(buf.len()),
        }
    }
    fn flush(&mut self) -> std::io::Result<()> {
        match self.0.lock().ok().as_deref_mut().and_then(Option::as_mut) {
            Some(f) => f.flush(),
            None => Ok(()),
        }
    }
}

fn init_logging(quiet: bool) -> RunLog {
    use tracing_subscriber::{fmt, layer::SubscriberExt, util::SubscriberInitExt, EnvFilter, Layer};
    let log = RunLog::default();
    let stderr_level = if quiet { "warn" } else { "info" };
    let stderr_filter = EnvFilter::try_from_env("BIGRASP_LOG").unwrap_or_else(|_| EnvFilter::new(stderr_level));
    let file_log = log.clone();
    let _ = tracing_subscriber::registry()
        .with(
            fmt::layer()
                .with_writer(std::io::stderr)
                .with_ansi(std::io::stderr().is_terminal())
                .with_target(false)
                .with_filter(stderr_filter),
        )
        .with(
            fmt::layer()
                .with_ansi(false)
                .with_target(false)
                .with_writer(move || file_log.clone())
                .with_filter(EnvFilter::new("info")),
        )
        .try_init();
    log
}

/// Entry point: parse `argv` (program name first), run, return the exit code.
pub fn main_with(argv: Vec<String>, backend: &dyn Backend) -> i32 {
    let cli = match Cli::try_parse_from(argv) {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { EXIT_BAD_INPUT } else { 0 };
        }
    };
    let log = init_logging(cli.quiet);
    match dispatch(&cli, backend, &log) {
        Ok(code) => code,
        Err(err) => {
            let code = exit_code(&err);
            eprintln!("error: {err:#}");
            if let Some(OrchestratorError::Kernel(k)) = err.downcast_ref::<OrchestratorError>() {
                if let Some(tb) = &k.traceback {
                    eprintln!("\nPython traceback:\n{tb}");
                }
            }
            code
        }
    }
}

fn exit_code(err: &anyhow::Error) -> i32 {
    if err.downcast_ref::<ConfigError>().is_some() {
        return EXIT_BAD_INPUT;
    }
    match err.downcast_ref::<OrchestratorError>() {
        Some(OrchestratorError::Invalid(_)) => EXIT_BAD_INPUT,
        _ if err.downcast_ref::<BadInput>().is_some() => EXIT_BAD_INPUT,
        _ => EXIT_FAILURE,
    }
}

/// An error in what the user gave us (exit code 2).
#[derive(Debug)]
struct BadInput(String);

impl std::fmt::Display for BadInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadInput {}

fn dispatch(cli: &Cli, backend: &dyn Backend, log: &RunLog) -> Result<i32> {
    match &cli.command {
        Command::Run(args) => cmd_run(cli, args, backend, log),
        Command::Eval(args) => cmd_eval(cli, args, backend),
        Command::Inspect(args) => cmd_inspect(cli, args),
        Command::Tasks => cmd_tasks(cli, backend),
        Command::Bench(args) => cmd_bench(cli, args, backend),
        Command::VlmCheck(args) => cmd_vlm_check(cli, args, backend),
        Command::Report(args) => cmd_report(cli, args, backend),
        Command::Export(args) => cmd_export(cli, args, backend),
    }
}

fn default_run_dir(name: &str) -> PathBuf {
    PathBuf::from("runs").join(format!("{name}-{}", utc_stamp()))
}

/// `YYYYmmdd-HHMMSS` in UTC, from the system clock.
fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}{month:02}{day:02}-{:02}{:02}{:02}", rem / 3600, rem % 3600 / 60, rem % 60)
}

fn cmd_run(cli: &Cli, args: &RunArgs, backend: &dyn Backend, log: &RunLog) -> Result<i32> {
    let (cfg, run) = match (&args.resume, &args.config) {
        (Some(dir), _) => {
            let run = open_run(dir)?;
            let cfg = load_run_config(&run, &[])?;
            // Said before JAX starts (seconds): every process of a finished run sees its summary.
            if let Some(done) = finished_summary(&run)? {
                return Ok(report_finished(cli, &run, &done));
            }
            backend.configure(&cfg.run.platform.to_string()).map_err(OrchestratorError::from)?;
            check_task(backend, &cfg, &run.config())?;
            let run = match process_run_dir(backend, &cfg, dir)? {
                Some(own) => open_run(&own)?,
                None => run,
            };
            if let Some(done) = finished_summary(&run)? {
                return Ok(report_finished(cli, &run, &done));
            }
            let file = std::fs::OpenOptions::new().append(true).create(true).open(run.log());
            let file = file.with_context(|| format!("opening {}", run.log().display()))?;
            if let Ok(mut slot) = log.0.lock() {
                *slot = Some(file);
            }
            tracing::info!(run_dir = %run.root.display(), "run resumed");
            (cfg, run)
        }
        (None, Some(config)) => {
            // Everything is validated before the run directory exists.
            let cfg = bigrasp_config::load(config, &args.overrides)?;
            let base_source = match &args.base_from {
                Some(dir) => {
                    let source = open_run(dir)?;
                    let source_cfg = load_run_config(&source, &[])?;
                    if let Some(why) = bigrasp_orchestrator::base_from_mismatch(&cfg, &source_cfg) {
                        return Err(BadInput(format!("--base-from {}: {why}", dir.display())).into());
                    }
                    Some(source)
                }
                None => None,
            };
            backend.configure(&cfg.run.platform.to_string()).map_err(OrchestratorError::from)?;
            check_task(backend, &cfg, config)?;
            let root = args.out.clone().unwrap_or_else(|| default_run_dir(&cfg.run.name));
            let root = process_run_dir(backend, &cfg, &root)?.unwrap_or(root);
            let run = RunDir::create(&root).map_err(|e| BadInput(e.to_string()))?;
            bigrasp_store::write_atomic(&run.config(), cfg.to_toml().as_bytes())?;
            let file = std::fs::File::create(run.log()).with_context(|| format!("creating {}", run.log().display()))?;
            if let Ok(mut slot) = log.0.lock() {
                *slot = Some(file);
            }
            tracing::info!(run_dir = %run.root.display(), config = %config.display(), "run started");
            if let Some(source) = &base_source {
                match bigrasp_orchestrator::adopt_base_phase(source, &run) {
                    Ok(checkpoint) => tracing::info!(
                        source = %source.root.display(), checkpoint, "base phase taken from another run"
                    ),
                    Err(err) => {
                        // The directory was made just now, empty: leave nothing half made.
                        let _ = std::fs::remove_dir_all(&run.root);
                        return Err(err.into());
                    }
                }
            }
            (cfg, run)
        }
        (None, None) => return Err(BadInput("give a pipeline config or --resume RUN_DIR".into()).into()),
    };
    let quiet = cli.quiet || !std::io::stderr().is_terminal();
    // A run on another's base phase starts as a resume does: the base phase is finished.
    let resume = args.resume.is_some() || args.base_from.is_some();
    let summary = run_pipeline(backend, &cfg, &run, RunOptions::new(quiet), resume)?;
    let steps_per_s = summary.base.env_steps_per_s as u64;
    if summary.interrupted {
        tracing::info!(run_dir = %run.root.display(), env_steps_per_s = steps_per_s, "run stopped at a checkpoint; `run --resume` goes on");
    } else {
        tracing::info!(run_dir = %run.root.display(), env_steps_per_s = steps_per_s, "run finished");
    }
    if cli.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        let eval = summary
            .base
            .final_eval
            .as_ref()
            .and_then(|e| e.get("success_once"))
            .and_then(|v| v.as_f64())
            .map_or("n/a".to_string(), |v| format!("{v:.3}"));
        let state = if summary.interrupted { "stopped; resume with `run --resume`" } else { "finished" };
        println!(
            "results in {} ({state}: {} iterations, {} env steps, {:.0} env-steps/s, final eval success_once {eval})",
            run.root.display(),
            summary.base.iterations,
            summary.base.env_steps,
            summary.base.env_steps_per_s
        );
    }
    Ok(if summary.interrupted { EXIT_INTERRUPTED } else { 0 })
}

/// In a multi-process (multi-host) run, process K > 0 keeps its own log and bookkeeping in
/// `RUN_DIR.process-K` (never in RUN_DIR, which process 0 owns); None for process 0 or a
/// single process. The kernels write checkpoints from process 0 only and read them there,
/// sending the state to the others, so RUN_DIR.process-K holds no checkpoint data. Only
/// the base PPO / SAC phase is data parallel across processes: other phases are refused.
fn process_run_dir(backend: &dyn Backend, cfg: &PipelineConfig, root: &Path) -> Result<Option<PathBuf>> {
    let (index, count) = backend.process_info().map_err(OrchestratorError::from)?;
    if count > 1 && (cfg.adaptation.enabled || cfg.preference.enabled) {
        return Err(BadInput(format!(
            "this run has {count} processes, and only the base PPO / SAC phase runs across processes: \
             set adaptation.enabled = false and preference.enabled = false, or run on one host"
        ))
        .into());
    }
    if index == 0 {
        return Ok(None);
    }
    let name = root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into());
    Ok(Some(root.with_file_name(format!("{name}.process-{index}"))))
}

/// `run --resume` of a finished run: says so (and prints its summary with `--json`), exit 0.
fn report_finished(cli: &Cli, run: &RunDir, summary: &serde_json::Value) -> i32 {
    println!("{} already finished; nothing to resume", run.root.display());
    if cli.json {
        println!("{summary}");
    }
    0
}

/// The summary of a run that finished (not interrupted), if it did.
fn finished_summary(run: &RunDir) -> Result<Option<serde_json::Value>> {
    let Ok(bytes) = std::fs::read(run.summary()) else { return Ok(None) };
    let summary: serde_json::Value =
        serde_json::from_slice(&bytes).with_context(|| format!("reading {}", run.summary().display()))?;
    let interrupted = summary.get("interrupted").and_then(serde_json::Value::as_bool).unwrap_or(true);
    Ok((!interrupted).then_some(summary))
}

fn load_run_config(run: &RunDir, overrides: &[String]) -> Result<PipelineConfig> {
    Ok(bigrasp_config::load(&run.config(), overrides)?)
}

fn open_run(dir: &Path) -> Result<RunDir> {
    RunDir::open(dir).map_err(|e| anyhow::Error::new(BadInput(e.to_string())))
}

fn cmd_eval(cli: &Cli, args: &EvalArgs, backend: &dyn Backend) -> Result<i32> {
    let run = open_run(&args.run_dir)?;
    let cfg = load_run_config(&run, &args.overrides)?;
    backend.configure(&cfg.run.platform.to_string()).map_err(OrchestratorError::from)?;
    let row = evaluate_checkpoint(backend, &cfg, &run, &args.checkpoint)?;
    if cli.json {
        println!("{row}");
    } else {
        println!("{}", serde_json::to_string_pretty(&row)?);
    }
    Ok(0)
}

fn fmt_value(v: &Value) -> String {
    match v {
        Value::F64(x) => format!("{x:.4}"),
        Value::I64(x) => x.to_string(),
        Value::Bool(x) => x.to_string(),
        Value::Str(s) => s.clone(),
        Value::Bytes(b) => format!("<{} bytes>", b.len()),
    }
}

fn cmd_inspect(cli: &Cli, args: &InspectArgs) -> Result<i32> {
    let run = open_run(&args.run_dir)?;
    let cfg = load_run_config(&run, &[])?;
    let (phases, mut tables): (Vec<_>, Vec<_>) =
        bigrasp_orchestrator::status::phase_statuses(&cfg, &run)?.into_iter().unzip();
    // The base policy's tables are the run's own (`metrics.arrow`, `eval.arrow`).
    let base = phases.iter().position(|p| p.phase == "base").map(|i| tables.swap_remove(i)).unwrap_or_default();
    let (metrics, evals) = (base.metrics, base.evaluations);
    let checkpoints = run.list_checkpoints()?;
    // Copied without their state.npz (scripts/pack_runs.sh): they resume with fresh envs.
    let portable_only: Vec<&String> =
        checkpoints.iter().filter(|name| bigrasp_store::is_portable_only(&run.checkpoint(name))).collect();
    let to_json = |row: &Vec<(String, Value)>| bigrasp_orchestrator::row_json(row);
    if cli.json {
        let out = serde_json::json!({
            "run_dir": run.root,
            "task": cfg.task.name,
            "num_envs": cfg.task.num_envs,
            "iterations_planned": cfg.num_iterations(),
            "iterations_done": metrics.len(),
            "phases": phases,
            "last_metrics": metrics.last().map(to_json),
            "evaluations": evals.iter().map(to_json).collect::<Vec<_>>(),
            "checkpoints": checkpoints,
            "portable_only_checkpoints": portable_only,
        });
        println!("{out}");
        return Ok(0);
    }
    println!("run dir     {}", run.root.display());
    println!("task        {} ({} envs)", cfg.task.name, cfg.task.num_envs);
    println!("iterations  {} of {}", metrics.len(), cfg.num_iterations());
    print_phases(&phases);
    if let Some(last) = metrics.last() {
        println!("last iteration:");
        for (k, v) in last {
            println!("  {k:<22} {}", fmt_value(v));
        }
    }
    if !evals.is_empty() {
        println!("evaluations (env_steps: success_once / success_at_end / return):");
        for row in &evals {
            let get = |key: &str| row.iter().find(|(k, _)| k == key).map_or("-".into(), |(_, v)| fmt_value(v));
            println!(
                "  {:>12}: {} / {} / {}",
                get("env_steps"),
                get("success_once"),
                get("success_at_end"),
                get("episode_return")
            );
        }
    }
    let listed: Vec<String> = checkpoints
        .iter()
        .map(|name| {
            if portable_only.contains(&name) {
                format!("{name} (portable: resumes with fresh envs)")
            } else {
                name.clone()
            }
        })
        .collect();
    println!("checkpoints {}", if listed.is_empty() { "none".into() } else { listed.join(", ") });
    Ok(0)
}

/// `inspect`'s phase lines: progress, speed and the last evaluation of each phase.
fn print_phases(phases: &[bigrasp_orchestrator::status::PhaseStatus]) {
    println!("phases (iterations done of planned, env steps, median env-steps/s after the first iteration):");
    for p in phases {
        let planned = p.iterations_planned.map_or("?".to_string(), |n| n.to_string());
        let speed = p.env_steps_per_s.map_or("-".to_string(), |x| format!("{x:.0}"));
        let state = if p.finished {
            "finished"
        } else if p.iterations_done > 0 {
            "cut or running"
        } else {
            "not started"
        };
        let mut line = format!(
            "  {:<11} {:>6} of {:<6} {:>11} env steps {:>9} env-steps/s  {state}",
            p.phase, p.iterations_done, planned, p.env_steps, speed
        );
        if let Some(eval) = &p.last_eval {
            let get = |key: &str| eval.get(key).and_then(serde_json::Value::as_f64);
            let pair = |prefix: &str| {
                let once = get(&format!("{prefix}success_once"))?;
                let end = get(&format!("{prefix}success_at_end")).map_or("-".to_string(), |x| format!("{x:.3}"));
                Some(format!("{once:.3} / {end}"))
            };
            if let Some(last) = pair("") {
                line.push_str(&format!("; last eval success_once / at_end {last}"));
            }
            if let Some(base) = pair("base_") {
                line.push_str(&format!(" (base policy with z: {base})"));
            }
        }
        println!("{line}");
    }
}

fn cmd_tasks(cli: &Cli, backend: &dyn Backend) -> Result<i32> {
    backend.configure("cpu").map_err(OrchestratorError::from)?;
    let tasks = backend.tasks().map_err(OrchestratorError::from)?;
    if cli.json {
        println!("{}", serde_json::to_string(&tasks)?);
        return Ok(0);
    }
    println!(
        "{:<26} {:>8} {:>5} {:>5} {:>6} {:>8}  description",
        "task", "episode", "obs", "priv", "action", "control"
    );
    for t in tasks {
        println!(
            "{:<26} {:>8} {:>5} {:>5} {:>6} {:>6.0}Hz  {}",
            t.name,
            t.episode_length,
            t.observation_size,
            t.privileged_size,
            t.action_size,
            1.0 / t.control_dt,
            t.description
        );
    }
    Ok(0)
}

/// The config `bench` measures: `--config`'s, whose task and env count stand unless `--task` /
/// `--envs` are given; without one, the documented defaults for `--task` (Pick Cube) at 4,096 envs.
fn bench_config(args: &BenchArgs) -> Result<bigrasp_config::PipelineConfig> {
    let mut overrides: Vec<String> = Vec::new();
    Ok(match &args.config {
        Some(path) => {
            overrides.extend(args.task.iter().map(|t| format!("task.name=\"{t}\"")));
            overrides.extend(args.envs.map(|n| format!("task.num_envs={n}")));
            overrides.extend(args.overrides.iter().cloned());
            bigrasp_config::load(path, &overrides)?
        }
        None => {
            let task = args.task.as_deref().unwrap_or("two_robot_pick_cube");
            overrides.push(format!("task.name=\"{task}\""));
            overrides.push(format!("task.num_envs={}", args.envs.unwrap_or(4096)));
            overrides.extend(args.overrides.iter().cloned());
            let base = bigrasp_config::default_for_task(task).to_toml();
            bigrasp_config::parse(&base, Path::new("(defaults)"), &overrides)?
        }
    })
}

fn bench_parts(args: &BenchArgs) -> BenchParts {
    match (args.physics_only, args.loop_only) {
        (true, _) => BenchParts::PhysicsOnly,
        (_, true) => BenchParts::LoopOnly,
        _ => BenchParts::Both,
    }
}

fn cmd_bench(cli: &Cli, args: &BenchArgs, backend: &dyn Backend) -> Result<i32> {
    let cfg = bench_config(args)?;
    backend.configure(&cfg.run.platform.to_string()).map_err(OrchestratorError::from)?;
    check_task(backend, &cfg, args.config.as_deref().unwrap_or(Path::new("(defaults)")))?;
    if !cli.quiet {
        eprintln!(
            "benchmarking {} at {} envs for {} iterations (compiling first)...",
            cfg.task.name, cfg.task.num_envs, args.iters
        );
    }
    let result = backend.bench(&cfg.to_json(), args.iters, bench_parts(args)).map_err(OrchestratorError::from)?;
    println!("{}", if cli.json { result.to_string() } else { serde_json::to_string_pretty(&result)? });
    Ok(0)
}

fn cmd_vlm_check(cli: &Cli, args: &VlmCheckArgs, backend: &dyn Backend) -> Result<i32> {
    let cfg = bigrasp_config::load(&args.config, &args.overrides)?;
    backend.configure(&cfg.run.platform.to_string()).map_err(OrchestratorError::from)?;
    let task = check_task(backend, &cfg, &args.config)?;
    // A bad prompt file or a missing key variable is bad input (exit 2), before any request.
    let teacher = bigrasp_orchestrator::preference::new_vlm_teacher(&cfg)
        .map_err(|e| BadInput(format!("{}: {e}", args.config.display())))?;
    let size = cfg.preference.image_size;
    if !cli.quiet {
        eprintln!(
            "rendering one {size}x{size} pair of {} and asking {} at {} ...",
            task.name, cfg.vlm_teacher.model, cfg.vlm_teacher.base_url
        );
    }
    let (first, second) = backend.render_pair(&cfg.to_json(), size).map_err(OrchestratorError::from)?;
    if let Some(dir) = &args.save_images {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::write(dir.join("first.png"), &first)?;
        std::fs::write(dir.join("second.png"), &second)?;
    }
    let query =
        bigrasp_teacher::Query::new(0, 0, 1, vec![0.0], vec![0.0], task.description.clone()).with_images(first, second);
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let answers =
        runtime.block_on(teacher.label_detailed(std::slice::from_ref(&query))).map_err(|e| anyhow::anyhow!("{e}"))?;
    let (record, detail) = answers.into_iter().next().context("the teacher returned no answer")?;
    let outcome = serde_json::to_value(detail.outcome)?;
    let report = serde_json::json!({
        "model": cfg.vlm_teacher.model,
        "endpoint": cfg.vlm_teacher.endpoint(),
        "task": task.description,
        "stage1": record.raw_stage1,
        "stage2": record.raw_stage2,
        "label": record.label.as_i8(),
        "outcome": outcome,
        "reason": detail.reason,
        "latency_ms": detail.latency_ms,
        "attempts": detail.attempts,
        "cache_hit": detail.cache_hit,
        "tokens": detail.prompt_tokens + detail.completion_tokens,
    });
    if cli.json {
        println!("{report}");
    } else {
        println!("stage 1 answer:\n{}\n", record.raw_stage1.as_deref().unwrap_or("(none)"));
        println!("stage 2 answer:\n{}\n", record.raw_stage2.as_deref().unwrap_or("(none)"));
        println!(
            "label {} ({}), {} ms, {} attempt(s){}",
            record.label.as_i8(),
            outcome.as_str().unwrap_or("?"),
            detail.latency_ms,
            detail.attempts,
            if detail.cache_hit { ", from the cache" } else { "" }
        );
        if let Some(reason) = &detail.reason {
            println!("reason: {reason}");
        }
    }
    let failed = matches!(detail.outcome, bigrasp_vlm::QueryOutcome::Failed);
    Ok(if failed { 1 } else { 0 })
}

fn cmd_report(cli: &Cli, args: &ReportArgs, backend: &dyn Backend) -> Result<i32> {
    let bad = |e: bigrasp_report::ReportError| {
        if e.is_bad_input() {
            anyhow::Error::new(BadInput(e.to_string()))
        } else {
            e.into()
        }
    };
    // Every run directory and table is checked before anything is rendered or written.
    for dir in &args.run_dirs {
        bigrasp_report::RunData::load(dir).map_err(bad)?;
    }
    let first = args.run_dirs.first().context("give at least one run directory")?;
    let out = args.out.clone().unwrap_or_else(|| first.join("report"));
    let mut opts = bigrasp_report::ReportOptions::default();
    if args.video > 0 {
        if args.video > 64 || !(16..=512).contains(&args.video_size) {
            let msg =
                format!("--video {} --video-size {}: at most 64 envs of 16 to 512 px", args.video, args.video_size);
            return Err(BadInput(msg).into());
        }
        let run = open_run(first)?;
        let cfg = load_run_config(&run, &[])?;
        let (name, dir) = bigrasp_report::pick_checkpoint(&run.root, &args.checkpoint).ok_or_else(|| {
            BadInput(format!(
                "{}: no complete base checkpoint (best or latest) to render --video with",
                run.root.display()
            ))
        })?;
        backend.configure(&cfg.run.platform.to_string()).map_err(OrchestratorError::from)?;
        if !cli.quiet {
            eprintln!(
                "rendering one episode of {} envs with checkpoint `{name}` at {} px (compiling first)...",
                args.video, args.video_size
            );
        }
        let frames = backend
            .render_episode(&cfg.to_json(), &dir, args.video, args.video_size)
            .map_err(OrchestratorError::from)?;
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        let gif = out.join(bigrasp_report::GIF_NAME);
        let (width, height) = bigrasp_report::write_gif(
            &gif,
            &frames,
            args.video,
            args.video_size,
            bigrasp_report::video::FRAME_DELAY_CS,
        )?;
        opts.video = Some(bigrasp_report::VideoEmbed {
            file: bigrasp_report::GIF_NAME.into(),
            run_dir: run.root.clone(),
            checkpoint: name,
            num_envs: args.video,
            size: args.video_size,
            frames: frames.len(),
            width,
            height,
        });
    }
    let summary = bigrasp_report::write_report(&args.run_dirs, &out, &opts).map_err(bad)?;
    if cli.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        let video = if summary.video.is_some() { format!(", {}", bigrasp_report::GIF_NAME) } else { String::new() };
        println!(
            "report in {} ({} plots, {} skipped{video})",
            summary.report.display(),
            summary.plots.len(),
            summary.skipped.len()
        );
    }
    Ok(0)
}

fn cmd_export(cli: &Cli, args: &ExportArgs, backend: &dyn Backend) -> Result<i32> {
    use bigrasp_export::ExportError;
    let run = open_run(&args.run_dir)?;
    let cfg = load_run_config(&run, &[])?;
    let opts = bigrasp_export::ExportOptions {
        what: args.what.parse().map_err(BadInput)?,
        format: args.format.parse().map_err(BadInput)?,
        out: args.out.clone(),
        run_id: args.run_id.clone(),
        checkpoint: args.checkpoint.clone(),
        envs: args.envs,
        steps: args.steps,
        seed: args.seed,
        chunk_steps: args.chunk_steps,
        depth: args.depth,
    };
    let summary = bigrasp_export::export(backend, &cfg, &run, &opts).map_err(|e| match e {
        ExportError::BadInput(m) => anyhow::Error::new(BadInput(m)),
        ExportError::Kernel(k) => OrchestratorError::Kernel(k).into(),
        other => other.into(),
    })?;
    if cli.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else if summary.interrupted {
        println!("interrupted: nothing written to {}", summary.out.display());
    } else {
        println!(
            "{} rows ({} batches) of {} written to {}",
            summary.rows,
            summary.batches,
            args.what,
            summary.out.display()
        );
    }
    Ok(if summary.interrupted { EXIT_INTERRUPTED } else { 0 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_subcommand_has_help() {
        use clap::CommandFactory;
        let cmd = Cli::command();
        cmd.clone().debug_assert();
        for sub in ["run", "eval", "inspect", "tasks", "bench", "vlm-check", "export", "report"] {
            let help = cmd.clone().try_get_matches_from(["bigrasp-pipeline", sub, "--help"]).unwrap_err().to_string();
            assert!(help.contains("Usage: bigrasp-pipeline"), "{sub}: {help}");
        }
    }

    fn bench_args(words: &[&str]) -> BenchArgs {
        let cli = Cli::try_parse_from([&["bigrasp-pipeline", "bench"], words].concat()).unwrap();
        match cli.command {
            Command::Bench(args) => args,
            other => panic!("not bench: {other:?}"),
        }
    }

    #[test]
    fn bench_times_both_parts_unless_told_one() {
        assert_eq!(bench_parts(&bench_args(&[])), BenchParts::Both);
        assert_eq!(bench_parts(&bench_args(&["--physics-only"])), BenchParts::PhysicsOnly);
        assert_eq!(bench_parts(&bench_args(&["--loop-only"])), BenchParts::LoopOnly);
        let both = Cli::try_parse_from(["bigrasp-pipeline", "bench", "--physics-only", "--loop-only"]);
        assert!(both.unwrap_err().to_string().contains("cannot be used with"));
    }

    #[test]
    fn bench_keeps_the_configs_task_and_envs_unless_given() {
        let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../../pipelines/push_box_bigrasp.toml");
        let cfg = bench_config(&bench_args(&["--config", config])).unwrap();
        assert_eq!((cfg.task.name.as_str(), cfg.task.num_envs), ("two_robot_push_box_y", 256));
        assert_eq!(cfg.train.algorithm, bigrasp_config::Algorithm::Sac);
        let cfg =
            bench_config(&bench_args(&["--config", config, "--envs", "64", "--task", "two_robot_push_box"])).unwrap();
        assert_eq!((cfg.task.name.as_str(), cfg.task.num_envs), ("two_robot_push_box", 64));
        let cfg = bench_config(&bench_args(&[])).unwrap();
        assert_eq!((cfg.task.name.as_str(), cfg.task.num_envs), ("two_robot_pick_cube", 4096));
        assert_eq!(cfg.train.algorithm, bigrasp_config::Algorithm::Ppo);
    }

    #[test]
    fn utc_stamp_has_expected_shape() {
        let s = utc_stamp();
        assert_eq!(s.len(), 15, "{s}");
        assert_eq!(&s[8..9], "-");
        assert!(s.starts_with("20"));
    }
}
