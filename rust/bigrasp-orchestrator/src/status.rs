//! Where each phase of a run stands, read back from its run directory alone (what
//! `inspect` prints): iterations done and planned, env steps, training speed, whether
//! the phase finished (`phases.json`) and its last evaluation. Works on a run that is
//! still going or was killed: the tables read back up to their last complete row.

use bigrasp_config::PipelineConfig;
use bigrasp_store::{read_table, Row, RunDir};
use serde::Serialize;

use crate::{deployment_tables, get_f64, row_json, FinishedPhases, OrchestratorError, PRETRAIN_TABLES};

/// One phase's progress.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PhaseStatus {
    /// "pretrain", "base", "adaptation" or "finetune".
    pub phase: &'static str,
    /// Rows in the phase's metrics table.
    pub iterations_done: u64,
    /// Iterations the config asks for; `None` where it depends on the trainer's env
    /// steps per iteration and no row says it yet (a phase that has not started).
    pub iterations_planned: Option<u64>,
    /// The last row's `env_steps` (0 before the first).
    pub env_steps: u64,
    /// Median `env_steps_per_s` over the rows after the phase's first (whose time
    /// includes compiling); `None` with fewer than two rows.
    pub env_steps_per_s: Option<f64>,
    /// The phase is in `phases.json`: a resume skips it.
    pub finished: bool,
    /// The phase's last evaluation row, if any.
    pub last_eval: Option<serde_json::Value>,
}

/// One phase's tables as read, so a caller that shows them reads each file once.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PhaseTables {
    /// The metrics table's rows, one per iteration.
    pub metrics: Vec<Row>,
    /// The evaluation table's rows.
    pub evaluations: Vec<Row>,
}

/// The phases `cfg` runs, in order, with their metrics and evaluation table files.
fn planned_phases(cfg: &PipelineConfig) -> Vec<(&'static str, String, String)> {
    let mut phases = Vec::new();
    if cfg.preference.enabled && cfg.preference.pretrain_env_steps > 0 {
        phases.push(("pretrain", PRETRAIN_TABLES.0.to_string(), PRETRAIN_TABLES.1.to_string()));
    }
    phases.push(("base", RunDir::METRICS.to_string(), RunDir::EVAL.to_string()));
    for (name, enabled) in [("adaptation", cfg.adaptation.enabled), ("finetune", cfg.finetune.enabled)] {
        if enabled {
            let (metrics, eval) = deployment_tables(name);
            phases.push((name, metrics, eval));
        }
    }
    phases
}

/// The median of `values` (NaNs dropped); `None` when none is left.
fn median(mut values: Vec<f64>) -> Option<f64> {
    values.retain(|v| !v.is_nan());
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let mid = values.len() / 2;
    Some(if values.len() % 2 == 1 { values[mid] } else { (values[mid - 1] + values[mid]) / 2.0 })
}

/// Every phase `cfg` runs, in run order, as far as `run`'s files tell, with the tables
/// it was read from.
pub fn phase_statuses(
    cfg: &PipelineConfig,
    run: &RunDir,
) -> Result<Vec<(PhaseStatus, PhaseTables)>, OrchestratorError> {
    let mut finished = FinishedPhases::read(run)?;
    let mut statuses = Vec::new();
    for (phase, metrics_file, eval_file) in planned_phases(cfg) {
        let read = |file: &str| -> Result<Vec<Row>, OrchestratorError> {
            let path = run.root.join(file);
            Ok(if path.is_file() { read_table(&path)? } else { Vec::new() })
        };
        let rows = read(&metrics_file)?;
        let evals = read(&eval_file)?;
        // Env steps per iteration, from the first row (the trainer decides it, not the config).
        let steps_per_iteration = rows.first().and_then(|row| {
            let steps = get_f64(row, "env_steps")?;
            let iteration = get_f64(row, "iteration")?;
            (iteration >= 1.0 && steps > 0.0).then(|| (steps / iteration).round() as u64)
        });
        let total = |env_steps: u64| steps_per_iteration.map(|s| env_steps.div_ceil(s.max(1)).max(1));
        let iterations_planned = match phase {
            "base" => Some(cfg.num_iterations()),
            "pretrain" => total(cfg.preference.pretrain_env_steps),
            "adaptation" => total(cfg.adaptation.total_env_steps),
            _ => total(cfg.finetune.total_env_steps),
        };
        let status = PhaseStatus {
            phase,
            iterations_done: rows.len() as u64,
            iterations_planned,
            env_steps: rows.last().and_then(|row| get_f64(row, "env_steps")).map_or(0, |x| x as u64),
            env_steps_per_s: median(rows.iter().skip(1).filter_map(|row| get_f64(row, "env_steps_per_s")).collect()),
            finished: finished.slot(phase).is_some(),
            last_eval: evals.last().map(|row| row_json(row)),
        };
        statuses.push((status, PhaseTables { metrics: rows, evaluations: evals }));
    }
    Ok(statuses)
}

#[cfg(test)]
mod tests {
    use super::*;
    use bigrasp_store::Value;

    #[test]
    fn median_drops_nan_and_averages_the_middle_pair() {
        assert_eq!(median(vec![]), None);
        assert_eq!(median(vec![f64::NAN]), None);
        assert_eq!(median(vec![3.0, f64::NAN, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), Some(2.5));
    }

    #[test]
    fn the_config_decides_which_phases_a_run_has() {
        let mut cfg = bigrasp_config::default_for_task("two_robot_push_box_y");
        let names = |cfg: &PipelineConfig| planned_phases(cfg).into_iter().map(|p| p.0).collect::<Vec<_>>();
        assert_eq!(names(&cfg), ["base"]);
        cfg.preference.enabled = true;
        cfg.adaptation.enabled = true;
        cfg.finetune.enabled = true;
        let expected = if cfg.preference.pretrain_env_steps > 0 {
            vec!["pretrain", "base", "adaptation", "finetune"]
        } else {
            vec!["base", "adaptation", "finetune"]
        };
        assert_eq!(names(&cfg), expected);
        cfg.preference.pretrain_env_steps = 0;
        assert_eq!(names(&cfg), ["base", "adaptation", "finetune"]);
    }

    fn row(iteration: i64, env_steps: i64, env_steps_per_s: f64) -> Row {
        vec![
            ("iteration".to_string(), Value::I64(iteration)),
            ("env_steps".to_string(), Value::I64(env_steps)),
            ("env_steps_per_s".to_string(), Value::F64(env_steps_per_s)),
        ]
    }

    #[test]
    fn a_run_cut_in_adaptation_reads_back_phase_by_phase() {
        let mut cfg = bigrasp_config::default_for_task("two_robot_push_box_y");
        cfg.adaptation.enabled = true;
        cfg.adaptation.total_env_steps = 1_000;
        cfg.finetune.enabled = true;
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::create(&dir.path().join("run")).unwrap();
        let base_rows: Vec<_> = (1..=cfg.num_iterations() as i64)
            .map(|i| row(i, i * cfg.steps_per_iteration() as i64, [10.0, 200.0, 300.0, 400.0][(i as usize - 1) % 4]))
            .collect();
        let mut base = bigrasp_store::TableWriter::create(run.metrics());
        base.append_rows(&base_rows).unwrap();
        base.finish().unwrap();
        let mut eval = bigrasp_store::TableWriter::create(run.eval());
        eval.append(&vec![("success_once".to_string(), Value::F64(0.75))]).unwrap();
        eval.finish().unwrap();
        // Adaptation at 128 env steps per iteration, cut after 3 of its 8 iterations.
        let mut adapt = bigrasp_store::TableWriter::create(run.root.join("adaptation_metrics.arrow"));
        adapt.append_rows(&[row(1, 128, 5.0), row(2, 256, 50.0), row(3, 384, 70.0)]).unwrap();
        adapt.finish().unwrap();
        let finished = FinishedPhases { base: Some(crate::PhaseSummary::empty()), ..Default::default() };
        finished.write(&run).unwrap();

        let (statuses, tables): (Vec<_>, Vec<_>) = phase_statuses(&cfg, &run).unwrap().into_iter().unzip();
        assert_eq!(tables[0].metrics, base_rows, "the rows read come back with the status");
        assert_eq!((tables[1].metrics.len(), tables[1].evaluations.len(), tables[2].metrics.len()), (3, 0, 0));
        let phases: Vec<_> = statuses.iter().map(|s| s.phase).collect();
        assert_eq!(phases, ["base", "adaptation", "finetune"]);
        let [base, adapt, finetune] = &statuses[..] else { unreachable!() };
        assert!(base.finished && !adapt.finished && !finetune.finished);
        assert_eq!(base.iterations_done, cfg.num_iterations());
        assert_eq!(base.iterations_planned, Some(cfg.num_iterations()));
        assert_eq!(base.env_steps, cfg.num_iterations() * cfg.steps_per_iteration());
        assert_eq!(base.last_eval, Some(serde_json::json!({"success_once": 0.75})));
        assert_eq!((adapt.iterations_done, adapt.iterations_planned, adapt.env_steps), (3, Some(8), 384));
        assert_eq!(adapt.env_steps_per_s, Some(60.0), "the first, compiling, iteration is left out");
        assert_eq!(adapt.last_eval, None);
        let not_started = PhaseStatus {
            phase: "finetune",
            iterations_done: 0,
            iterations_planned: None,
            env_steps: 0,
            env_steps_per_s: None,
            finished: false,
            last_eval: None,
        };
        assert_eq!(finetune, &not_started);
    }
}
