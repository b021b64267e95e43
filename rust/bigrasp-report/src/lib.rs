//! `bigrasp-pipeline report`: learning-curve plots (PNG), a `report.md` with the final
//! numbers, and the episode GIF, from one or several run directories.
//!
//! Every table is read with `bigrasp_store::read_table`. With several run directories
//! (seeds of one config) each curve is the mean over the runs at the env-step points
//! they all share, drawn with a mean +- std band (population std), and the final
//! numbers are given per run and as mean +- std. A plot whose inputs a run lacks is
//! skipped, and `report.md` says why.

pub mod plot;
pub mod stats;
mod text;
pub mod video;

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use bigrasp_store::{read_table, Row, StoreError};
use serde::Serialize;

pub use plot::{PLOT_HEIGHT, PLOT_WIDTH};
pub use video::{pick_checkpoint, write_gif, GIF_NAME};

/// File name of the report inside the output directory.
pub const REPORT_NAME: &str = "report.md";

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// A run directory, its config or summary the report cannot use (bad input).
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    /// A table that does not read back (bad input; the message names the file).
    #[error(transparent)]
    Table(#[from] StoreError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: cannot draw the plot: {message}")]
    Plot { path: PathBuf, message: String },
    #[error("{path}: cannot write the video: {message}")]
    Video { path: PathBuf, message: String },
}

impl ReportError {
    /// True for errors in what the user gave (run directories and their files): exit code 2.
    pub fn is_bad_input(&self) -> bool {
        matches!(self, ReportError::Input { .. } | ReportError::Table(_))
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io { path: path.to_path_buf(), source }
}

/// The episode GIF to embed (written by the caller, which holds the kernels).
#[derive(Debug, Clone, Serialize)]
pub struct VideoEmbed {
    /// File name inside the output directory.
    pub file: String,
    pub run_dir: PathBuf,
    pub checkpoint: String,
    pub num_envs: u32,
    /// Side of each env's square image, pixels.
    pub size: u32,
    pub frames: usize,
    pub width: u32,
    pub height: u32,
}

#[derive(Debug, Clone, Default)]
pub struct ReportOptions {
    pub video: Option<VideoEmbed>,
}

#[derive(Debug, Clone, Serialize)]
pub struct PlotInfo {
    pub file: String,
    pub title: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Skipped {
    pub file: String,
    pub title: String,
    pub reason: String,
}

/// One final number: per run (None where a run lacks it) and mean +- std over those that have it.
#[derive(Debug, Clone, Serialize)]
pub struct Number {
    pub name: String,
    pub values: Vec<Option<f64>>,
    pub mean: Option<f64>,
    pub std: Option<f64>,
    pub n: usize,
}

/// What `write_report` made (`--json` prints it).
#[derive(Debug, Clone, Serialize)]
pub struct ReportSummary {
    pub out_dir: PathBuf,
    pub report: PathBuf,
    pub runs: Vec<PathBuf>,
    pub plot_width: u32,
    pub plot_height: u32,
    pub plots: Vec<PlotInfo>,
    pub skipped: Vec<Skipped>,
    pub video: Option<VideoEmbed>,
    pub numbers: Vec<Number>,
}

// -- run directories --------------------------------------------------------------------

const METRICS: &str = "metrics.arrow";
const EVAL: &str = "eval.arrow";
const PRETRAIN_METRICS: &str = "pretrain_metrics.arrow";
const PRETRAIN_EVAL: &str = "pretrain_eval.arrow";
const ADAPT_METRICS: &str = "adaptation_metrics.arrow";
const ADAPT_EVAL: &str = "adaptation_eval.arrow";
const FINETUNE_METRICS: &str = "finetune_metrics.arrow";
const FINETUNE_EVAL: &str = "finetune_eval.arrow";
const PREFERENCES: &str = "preferences.arrow";
const TABLES: [&str; 9] = [
    METRICS,
    EVAL,
    PRETRAIN_METRICS,
    PRETRAIN_EVAL,
    ADAPT_METRICS,
    ADAPT_EVAL,
    FINETUNE_METRICS,
    FINETUNE_EVAL,
    PREFERENCES,
];

/// One run directory's tables, summary and config facts.
#[derive(Debug, Clone)]
pub struct RunData {
    pub root: PathBuf,
    pub label: String,
    pub task: Option<String>,
    pub seed: Option<i64>,
    pub summary: Option<serde_json::Value>,
    tables: BTreeMap<&'static str, Vec<Row>>,
}

impl RunData {
    /// Read a run directory: `config.toml` must exist; every table and `summary.json` are optional.
    pub fn load(root: &Path) -> Result<Self, ReportError> {
        let input = |message: String| ReportError::Input { path: root.to_path_buf(), message };
        if !root.is_dir() {
            return Err(input("no such run directory".into()));
        }
        let config_path = root.join(bigrasp_store::RunDir::CONFIG);
        if !config_path.is_file() {
            return Err(input(format!("not a run directory: no {}", bigrasp_store::RunDir::CONFIG)));
        }
        let text = std::fs::read_to_string(&config_path).map_err(io_err(&config_path))?;
        let config: toml::Table = toml::from_str(&text)
            .map_err(|e| ReportError::Input { path: config_path.clone(), message: format!("not valid TOML: {e}") })?;
        let section = |name: &str, key: &str| config.get(name).and_then(|s| s.get(key)).cloned();
        let task = section("task", "name").and_then(|v| v.as_str().map(str::to_string));
        let seed = section("run", "seed").and_then(|v| v.as_integer());
        let summary_path = root.join(bigrasp_store::RunDir::SUMMARY);
        let summary = if summary_path.is_file() {
            let bytes = std::fs::read(&summary_path).map_err(io_err(&summary_path))?;
            Some(serde_json::from_slice(&bytes).map_err(|e| ReportError::Input {
                path: summary_path.clone(),
                message: format!("not valid JSON: {e}"),
            })?)
        } else {
            None
        };
        let mut tables = BTreeMap::new();
        for name in TABLES {
            let path = root.join(name);
            if path.is_file() {
                tables.insert(name, read_table(&path)?);
            }
        }
        let dir_name =
            root.file_name().map_or_else(|| root.display().to_string(), |n| n.to_string_lossy().into_owned());
        let label = match seed {
            Some(s) => format!("{dir_name} (seed {s})"),
            None => dir_name,
        };
        Ok(Self { root: root.to_path_buf(), label, task, seed, summary, tables })
    }

    fn table(&self, name: &str) -> Option<&[Row]> {
        self.tables.get(name).map(Vec::as_slice).filter(|rows| !rows.is_empty())
    }

    fn summary_f64(&self, path: &[&str]) -> Option<f64> {
        let mut v = self.summary.as_ref()?;
        for key in path {
            v = v.get(key)?;
        }
        v.as_f64()
    }
}

fn get(row: &Row, key: &str) -> Option<f64> {
    row.iter().find(|(k, _)| k == key).and_then(|(_, v)| v.as_f64())
}

fn has_column(rows: &[Row], key: &str) -> bool {
    rows.first().is_some_and(|r| r.iter().any(|(k, _)| k == key))
}

/// Last finite value of a column.
fn last_finite(rows: Option<&[Row]>, key: &str) -> Option<f64> {
    rows?.iter().rev().filter_map(|r| get(r, key)).find(|v| v.is_finite())
}

// -- curves -------------------------------------------------------------------------------

/// A row filter, and what the rows it keeps are (for the message when none is left).
struct Keep {
    test: fn(&Row) -> bool,
    what: &'static str,
}

const ALL: Keep = Keep { test: |_| true, what: "rows" };
/// Train rows report 0 when no episode ended in the rollout: not a measurement.
const EPISODES_ENDED: Keep =
    Keep { test: |row| bigrasp_store::episode_ended(get(row, "episodes_done")), what: "row in which an episode ended" };

/// (x, y) of every row with finite x and y that `keep` accepts; Err names what a run lacks.
fn run_curve(run: &RunData, file: &str, x: &str, y: &str, keep: &Keep) -> Result<Vec<(f64, f64)>, String> {
    let Some(rows) = run.table(file) else {
        return Err(format!("{} has no {file}", run.label));
    };
    if !has_column(rows, y) {
        return Err(format!("{file} of {} has no `{y}` column", run.label));
    }
    let kept: Vec<&Row> = rows.iter().filter(|r| (keep.test)(r)).collect();
    if kept.is_empty() {
        return Err(format!("{file} of {} has no {}", run.label, keep.what));
    }
    let points: Vec<(f64, f64)> = kept
        .into_iter()
        .filter_map(|r| Some((get(r, x)?, get(r, y)?)))
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .collect();
    if points.is_empty() {
        return Err(format!("{file} of {} has no finite `{y}` values to plot", run.label));
    }
    Ok(points)
}

/// The aggregated curve of every run, or why there is none.
fn curve(runs: &[RunData], file: &str, x: &str, y: &str, keep: &Keep) -> Result<Vec<stats::Point>, String> {
    if runs.iter().all(|r| r.table(file).is_none()) {
        return Err(format!("no run has {file}"));
    }
    let curves = runs.iter().map(|r| run_curve(r, file, x, y, keep)).collect::<Result<Vec<_>, _>>()?;
    let points = stats::aggregate(&curves);
    if points.is_empty() {
        return Err(format!("the runs share no `{x}` points of `{y}` in {file}"));
    }
    Ok(points)
}

/// Cumulative agreement of the teacher with ground truth over `query_id` (verdicts only).
fn agreement_curve(run: &RunData) -> Result<Vec<(f64, f64)>, String> {
    let Some(rows) = run.table(PREFERENCES) else {
        return Err(format!("{} has no {PREFERENCES}", run.label));
    };
    if !has_column(rows, "agrees") || !has_column(rows, "query_id") {
        return Err(format!("{PREFERENCES} of {} lacks the `query_id` or `agrees` column", run.label));
    }
    let mut by_id: Vec<(f64, f64)> =
        rows.iter().filter_map(|r| Some((get(r, "query_id")?, get(r, "agrees")?))).collect();
    by_id.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut verdicts, mut agreed) = (0u64, 0u64);
    let mut out = Vec::new();
    for (id, agrees) in by_id {
        if agrees >= 0.0 {
            verdicts += 1;
            agreed += u64::from(agrees >= 0.5);
        }
        if verdicts > 0 {
            out.push((id, agreed as f64 / verdicts as f64));
        }
    }
    if out.is_empty() {
        return Err(format!("{PREFERENCES} of {} has no query with a verdict", run.label));
    }
    Ok(out)
}

// -- plot specifications ------------------------------------------------------------------

struct PhaseSpec {
    key: &'static str,
    title: &'static str,
    metrics: &'static str,
    eval: &'static str,
    train_label: &'static str,
    eval_label: &'static str,
    /// The deployment evaluation's async variant (z_hat refreshed every k steps).
    async_label: Option<&'static str>,
    /// A phase few configs enable: when no run has its tables, the report leaves it out
    /// instead of listing its plots as not plotted.
    optional: bool,
}

const PHASES: [PhaseSpec; 4] = [
    PhaseSpec {
        key: "pretrain",
        title: "Bi-GRASP pretraining (state entropy)",
        metrics: PRETRAIN_METRICS,
        eval: PRETRAIN_EVAL,
        train_label: "train rollouts",
        eval_label: "evaluation (deterministic policy)",
        async_label: None,
        optional: false,
    },
    PhaseSpec {
        key: "base",
        title: "base policy",
        metrics: METRICS,
        eval: EVAL,
        train_label: "train rollouts",
        eval_label: "evaluation (deterministic policy)",
        async_label: None,
        optional: false,
    },
    PhaseSpec {
        key: "adaptation",
        title: "RMA adaptation",
        metrics: ADAPT_METRICS,
        eval: ADAPT_EVAL,
        train_label: "adaptation rollouts (z_hat)",
        eval_label: "deployment (z_hat every step)",
        async_label: Some("deployment (z_hat every k steps)"),
        optional: false,
    },
    PhaseSpec {
        key: "finetune",
        title: "RMA fine-tuning on z_hat",
        metrics: FINETUNE_METRICS,
        eval: FINETUNE_EVAL,
        train_label: "fine-tuning rollouts (z_hat)",
        eval_label: "deployment (z_hat every step)",
        async_label: Some("deployment (z_hat every k steps)"),
        optional: true,
    },
];

/// A planned figure: its file, title and either a chart or why it is skipped.
struct Planned {
    file: String,
    title: String,
    section: &'static str,
    chart: Result<plot::Chart, String>,
    /// Series left out of a drawn chart, and why.
    notes: Vec<String>,
}

fn suffix(runs: &[RunData]) -> String {
    if runs.len() > 1 {
        format!(", mean ± std of {} runs", runs.len())
    } else {
        String::new()
    }
}

fn plan(runs: &[RunData]) -> Vec<Planned> {
    let sfx = suffix(runs);
    let mut out = Vec::new();
    for phase in &PHASES {
        if phase.optional && runs.iter().all(|r| r.table(phase.metrics).is_none()) {
            continue;
        }
        for (metric, y_label, y_range) in
            [("success_once", "success_once", Some((0.0, 1.0))), ("episode_return", "mean episode return", None)]
        {
            let mut series = Vec::new();
            let mut notes = Vec::new();
            let mut reasons = Vec::new();
            let mut add = |color: usize,
                           label: &str,
                           style: plot::Style,
                           file: &str,
                           column: &str,
                           keep: &Keep,
                           required: bool| {
                match curve(runs, file, "env_steps", column, keep) {
                    Ok(points) => series.push(plot::Series { label: format!("{label}{sfx}"), style, color, points }),
                    Err(reason) => {
                        if required || !reason.starts_with("no run has") {
                            notes.push(format!("{label}: {reason}"));
                        }
                        reasons.push(reason);
                    }
                }
            };
            add(0, phase.train_label, plot::Style::Line, phase.metrics, metric, &EPISODES_ENDED, true);
            add(1, phase.eval_label, plot::Style::Points, phase.eval, metric, &ALL, false);
            if let Some(label) = phase.async_label {
                add(2, label, plot::Style::Crosses, phase.eval, &format!("async_{metric}"), &ALL, false);
            }
            let chart = if series.is_empty() {
                Err(reasons.first().cloned().unwrap_or_default())
            } else {
                Ok(plot::Chart {
                    title: format!("{metric}: {}", phase.title),
                    x_label: "env steps".into(),
                    y_label: y_label.into(),
                    y_range,
                    series,
                })
            };
            out.push(Planned {
                file: format!("{}_{metric}.png", phase.key),
                title: format!("{metric}, {}", phase.title),
                section: phase.title,
                chart,
                notes,
            });
        }
    }
    let single = |file: &str, column: &str, title: &str, y_label: &str, y_range, section, label: &str| {
        let chart = curve(runs, file, "env_steps", column, &ALL).map(|points| plot::Chart {
            title: title.to_string(),
            x_label: "env steps".into(),
            y_label: y_label.into(),
            y_range,
            series: vec![plot::Series { label: format!("{label}{sfx}"), style: plot::Style::Line, color: 0, points }],
        });
        (chart, section)
    };
    let (chart, section) = single(
        ADAPT_METRICS,
        "adaptation_loss",
        "adaptation loss: MSE(z_hat, z)",
        "adaptation_loss",
        None,
        "RMA adaptation",
        "adaptation_loss",
    );
    out.push(Planned {
        file: "adaptation_loss.png".into(),
        title: "adaptation loss".into(),
        section,
        chart,
        notes: Vec::new(),
    });
    let (chart, section) = single(
        METRICS,
        "teacher_accuracy",
        "teacher agreement with ground truth (so far)",
        "teacher_accuracy",
        Some((0.0, 1.0)),
        "Bi-GRASP preferences",
        "teacher_accuracy",
    );
    out.push(Planned {
        file: "teacher_accuracy.png".into(),
        title: "teacher accuracy".into(),
        section,
        chart,
        notes: Vec::new(),
    });
    let (chart, section) = single(
        METRICS,
        "reward_correlation",
        "learned vs true reward: Pearson correlation",
        "reward_correlation",
        Some((-1.0, 1.0)),
        "Bi-GRASP preferences",
        "learned vs env reward on fresh transitions",
    );
    out.push(Planned {
        file: "reward_correlation.png".into(),
        title: "learned vs true reward".into(),
        section,
        chart,
        notes: Vec::new(),
    });
    let agreement = if runs.iter().all(|r| r.table(PREFERENCES).is_none()) {
        Err(format!("no run has {PREFERENCES}"))
    } else {
        runs.iter().map(agreement_curve).collect::<Result<Vec<_>, _>>().and_then(|curves| {
            let points = stats::aggregate(&curves);
            if points.is_empty() {
                Err(format!("the runs share no query ids in {PREFERENCES}"))
            } else {
                Ok(plot::Chart {
                    title: "cumulative teacher agreement with ground truth".into(),
                    x_label: "query id".into(),
                    y_label: "fraction of verdicts that agree".into(),
                    y_range: Some((0.0, 1.0)),
                    series: vec![plot::Series {
                        label: format!("agreement so far{sfx}"),
                        style: plot::Style::Line,
                        color: 0,
                        points,
                    }],
                })
            }
        })
    };
    out.push(Planned {
        file: "preference_agreement.png".into(),
        title: "cumulative preference agreement".into(),
        section: "Bi-GRASP preferences",
        chart: agreement,
        notes: Vec::new(),
    });
    out
}

// -- final numbers --------------------------------------------------------------------------

#[derive(Clone, Copy)]
enum Fmt {
    Int,
    Fixed(usize),
}

struct NumberSpec {
    name: &'static str,
    fmt: Fmt,
    get: fn(&RunData) -> Option<f64>,
}

fn last_eval(run: &RunData, file: &str, key: &str, summary_phase: Option<&str>) -> Option<f64> {
    last_finite(run.table(file), key).or_else(|| match summary_phase {
        Some(phase) => run.summary_f64(&[phase, "final_eval", key]),
        None => run.summary_f64(&["final_eval", key]),
    })
}

const NUMBERS: &[NumberSpec] = &[
    NumberSpec {
        name: "base: final eval success_once",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, EVAL, "success_once", None),
    },
    NumberSpec {
        name: "base: final eval success_at_end",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, EVAL, "success_at_end", None),
    },
    NumberSpec {
        name: "base: final eval episode_return",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, EVAL, "episode_return", None),
    },
    NumberSpec {
        name: "base: best eval success_once",
        fmt: Fmt::Fixed(3),
        get: |r| r.summary_f64(&["best_success_once"]),
    },
    NumberSpec {
        name: "base: env steps",
        fmt: Fmt::Int,
        get: |r| r.summary_f64(&["env_steps"]).or_else(|| last_finite(r.table(METRICS), "env_steps")),
    },
    NumberSpec { name: "base: env_steps_per_s", fmt: Fmt::Fixed(0), get: |r| r.summary_f64(&["env_steps_per_s"]) },
    NumberSpec { name: "base: wall time (s)", fmt: Fmt::Fixed(1), get: |r| r.summary_f64(&["wall_time_s"]) },
    NumberSpec {
        name: "pretraining: env steps",
        fmt: Fmt::Int,
        get: |r| {
            r.summary_f64(&["pretraining", "env_steps"]).or_else(|| last_finite(r.table(PRETRAIN_METRICS), "env_steps"))
        },
    },
    NumberSpec {
        name: "adaptation: env steps",
        fmt: Fmt::Int,
        get: |r| {
            r.summary_f64(&["adaptation", "env_steps"]).or_else(|| last_finite(r.table(ADAPT_METRICS), "env_steps"))
        },
    },
    NumberSpec {
        name: "adaptation: final adaptation_loss",
        fmt: Fmt::Fixed(4),
        get: |r| last_finite(r.table(ADAPT_METRICS), "adaptation_loss"),
    },
    NumberSpec {
        name: "deployment: success_once",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, ADAPT_EVAL, "success_once", Some("adaptation")),
    },
    NumberSpec {
        name: "deployment: base_success_once",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, ADAPT_EVAL, "base_success_once", Some("adaptation")),
    },
    NumberSpec {
        name: "deployment: success_at_end",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, ADAPT_EVAL, "success_at_end", Some("adaptation")),
    },
    NumberSpec {
        name: "deployment: base_success_at_end",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, ADAPT_EVAL, "base_success_at_end", Some("adaptation")),
    },
    NumberSpec {
        name: "deployment: async_success_once",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, ADAPT_EVAL, "async_success_once", Some("adaptation")),
    },
    NumberSpec {
        name: "deployment: episode_return",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, ADAPT_EVAL, "episode_return", Some("adaptation")),
    },
    NumberSpec {
        name: "deployment: async_episode_return",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, ADAPT_EVAL, "async_episode_return", Some("adaptation")),
    },
    NumberSpec {
        name: "fine-tuning: env steps",
        fmt: Fmt::Int,
        get: |r| {
            r.summary_f64(&["finetune", "env_steps"]).or_else(|| last_finite(r.table(FINETUNE_METRICS), "env_steps"))
        },
    },
    NumberSpec {
        name: "fine-tuned deployment: success_once",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, FINETUNE_EVAL, "success_once", Some("finetune")),
    },
    NumberSpec {
        name: "fine-tuned deployment: async_success_once",
        fmt: Fmt::Fixed(3),
        get: |r| last_eval(r, FINETUNE_EVAL, "async_success_once", Some("finetune")),
    },
    NumberSpec {
        name: "Bi-GRASP: teacher accuracy",
        fmt: Fmt::Fixed(3),
        get: |r| {
            r.summary_f64(&["preference", "teacher_accuracy"])
                .or_else(|| last_finite(r.table(METRICS), "teacher_accuracy"))
        },
    },
    NumberSpec {
        name: "Bi-GRASP: queries",
        fmt: Fmt::Int,
        get: |r| r.summary_f64(&["preference", "queries"]).or_else(|| last_finite(r.table(METRICS), "queries_total")),
    },
    NumberSpec {
        name: "Bi-GRASP: final reward_correlation",
        fmt: Fmt::Fixed(3),
        get: |r| last_finite(r.table(METRICS), "reward_correlation"),
    },
];

fn numbers(runs: &[RunData]) -> Vec<(Number, Fmt)> {
    NUMBERS
        .iter()
        .filter_map(|spec| {
            let values: Vec<Option<f64>> = runs.iter().map(|r| (spec.get)(r).filter(|v| v.is_finite())).collect();
            let present: Vec<f64> = values.iter().flatten().copied().collect();
            let (mean, std) = stats::mean_std(&present)?;
            Some((
                Number { name: spec.name.to_string(), values, mean: Some(mean), std: Some(std), n: present.len() },
                spec.fmt,
            ))
        })
        .collect()
}

fn fmt_number(v: f64, fmt: Fmt) -> String {
    match fmt {
        Fmt::Int => format!("{}", v.round() as i64),
        Fmt::Fixed(d) => format!("{v:.d$}"),
    }
}

// -- the report -------------------------------------------------------------------------------

/// Read `run_dirs`, draw the plots into `out` (created if needed), write `out/report.md`.
pub fn write_report(run_dirs: &[PathBuf], out: &Path, opts: &ReportOptions) -> Result<ReportSummary, ReportError> {
    if run_dirs.is_empty() {
        return Err(ReportError::Input { path: out.to_path_buf(), message: "no run directory given".into() });
    }
    let runs = run_dirs.iter().map(|d| RunData::load(d)).collect::<Result<Vec<_>, _>>()?;
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let mut plots = Vec::new();
    let mut skipped = Vec::new();
    let mut drawn: Vec<(Planned, Vec<String>)> = Vec::new();
    for planned in plan(&runs) {
        let path = out.join(&planned.file);
        match &planned.chart {
            Ok(chart) => {
                plot::draw(&path, chart)?;
                plots.push(PlotInfo { file: planned.file.clone(), title: planned.title.clone() });
                let notes = planned.notes.clone();
                drawn.push((planned, notes));
            }
            Err(reason) => {
                // A stale figure from an earlier report would contradict this one.
                if path.is_file() {
                    std::fs::remove_file(&path).map_err(io_err(&path))?;
                }
                skipped.push(Skipped {
                    file: planned.file.clone(),
                    title: planned.title.clone(),
                    reason: reason.clone(),
                });
            }
        }
    }
    let numbers = numbers(&runs);
    let markdown = render_markdown(&runs, &drawn, &skipped, &numbers, opts);
    let report = out.join(REPORT_NAME);
    bigrasp_store::write_atomic(&report, markdown.as_bytes())?;
    Ok(ReportSummary {
        out_dir: out.to_path_buf(),
        report,
        runs: runs.iter().map(|r| r.root.clone()).collect(),
        plot_width: PLOT_WIDTH,
        plot_height: PLOT_HEIGHT,
        plots,
        skipped,
        video: opts.video.clone(),
        numbers: numbers.into_iter().map(|(n, _)| n).collect(),
    })
}

fn md_escape(s: &str) -> String {
    s.replace('|', "\\|")
}

fn render_markdown(
    runs: &[RunData],
    drawn: &[(Planned, Vec<String>)],
    skipped: &[Skipped],
    numbers: &[(Number, Fmt)],
    opts: &ReportOptions,
) -> String {
    let mut md = String::new();
    let tasks: Vec<&str> = {
        let mut t: Vec<&str> = runs.iter().filter_map(|r| r.task.as_deref()).collect();
        t.dedup();
        t
    };
    let task = if tasks.is_empty() { "unknown task".to_string() } else { tasks.join(", ") };
    let _ = writeln!(md, "# Report: {task}\n");
    let _ = writeln!(
        md,
        "Made by `bigrasp-pipeline report` from {} run director{}.",
        runs.len(),
        if runs.len() == 1 { "y" } else { "ies" }
    );
    if runs.len() > 1 {
        let _ = writeln!(
            md,
            "Curves are the mean over the runs at the env-step points all of them share, with a band \
             (train curves) or error bars (evaluations) of one standard deviation (population std, ddof = 0)."
        );
    }
    let _ = writeln!(md, "\n| run | directory | task | seed | device | interrupted |\n|---|---|---|---|---|---|");
    for run in runs {
        let device = run.summary.as_ref().and_then(|s| s.get("device")).and_then(|v| v.as_str()).unwrap_or("-");
        let interrupted = match run.summary.as_ref().and_then(|s| s.get("interrupted")).and_then(|v| v.as_bool()) {
            Some(b) => b.to_string(),
            None => "no summary.json".into(),
        };
        let _ = writeln!(
            md,
            "| {} | `{}` | {} | {} | {} | {} |",
            md_escape(&run.label),
            md_escape(&run.root.display().to_string()),
            run.task.as_deref().unwrap_or("-"),
            run.seed.map_or("-".into(), |s| s.to_string()),
            md_escape(device),
            interrupted
        );
    }

    let _ = writeln!(md, "\n## Final numbers\n");
    if numbers.is_empty() {
        let _ = writeln!(md, "No run has a summary.json or any table with final numbers yet.");
    } else {
        let _ = writeln!(
            md,
            "From `summary.json` and the last rows of the tables (final eval: the last evaluation; \
             deployment: the last row of `adaptation_eval.arrow`).\n"
        );
        let mut header = String::from("| number |");
        let mut rule = String::from("|---|");
        for run in runs {
            let _ = write!(header, " {} |", md_escape(&run.label));
            rule.push_str("---:|");
        }
        if runs.len() > 1 {
            header.push_str(" mean ± std |");
            rule.push_str("---:|");
        }
        let _ = writeln!(md, "{header}\n{rule}");
        for (number, fmt) in numbers {
            let mut line = format!("| {} |", number.name);
            for v in &number.values {
                let _ = write!(line, " {} |", v.map_or("-".into(), |v| fmt_number(v, *fmt)));
            }
            if runs.len() > 1 {
                let (mean, std) = (number.mean.unwrap_or(f64::NAN), number.std.unwrap_or(f64::NAN));
                let of = if number.n < runs.len() { format!(" (n = {})", number.n) } else { String::new() };
                let _ = write!(
                    line,
                    " {} ± {}{of} |",
                    fmt_number(mean, *fmt),
                    fmt_number(std, if let Fmt::Int = fmt { Fmt::Fixed(1) } else { *fmt })
                );
            }
            let _ = writeln!(md, "{line}");
        }
    }

    if let Some(v) = &opts.video {
        let _ = writeln!(md, "\n## Episode\n");
        let _ = writeln!(md, "![episode: {} evaluation envs](./{})\n", v.num_envs, v.file);
        let _ = writeln!(
            md,
            "One deterministic evaluation episode of {} env{} ({} frames, {}x{} px per env, {}x{} in all) from the \
             third-person camera, acting with the `{}` base checkpoint of `{}`. An env that finished stays on its last frame.",
            v.num_envs,
            if v.num_envs == 1 { "" } else { "s" },
            v.frames,
            v.size,
            v.size,
            v.width,
            v.height,
            v.checkpoint,
            md_escape(&v.run_dir.display().to_string())
        );
    }

    let _ = writeln!(md, "\n## Plots\n");
    let _ = writeln!(
        md,
        "Every plot is a {PLOT_WIDTH}x{PLOT_HEIGHT} PNG. Train curves come from the metrics rows (rows in which \
         no episode ended are left out), evaluation points from the evaluation rows."
    );
    let mut section = "";
    for (planned, notes) in drawn {
        if planned.section != section {
            section = planned.section;
            if !md.ends_with("\n\n") {
                md.push('\n');
            }
            let _ = writeln!(md, "### {section}\n");
        }
        let _ = writeln!(md, "![{}](./{})\n", planned.title, planned.file);
        for note in notes {
            let _ = writeln!(md, "- not in this plot: {}", md_escape(note));
        }
        if !notes.is_empty() {
            md.push('\n');
        }
    }
    if !skipped.is_empty() {
        let _ = writeln!(md, "\n## Not plotted\n");
        for s in skipped {
            let _ = writeln!(md, "- `{}` ({}): {}", s.file, s.title, md_escape(&s.reason));
        }
    }
    md
}

#[cfg(test)]
mod tests;
