use super::*;
use bigrasp_store::{TableWriter, Value};

fn write(path: &Path, rows: &[Row]) {
    let mut w = TableWriter::create(path);
    for row in rows {
        w.append(row).unwrap();
    }
    w.finish().unwrap();
}

fn f(name: &str, v: f64) -> (String, Value) {
    (name.to_string(), Value::F64(v))
}

fn i(name: &str, v: i64) -> (String, Value) {
    (name.to_string(), Value::I64(v))
}

/// A fake Bi-GRASP + RMA run directory; `offset` shifts every metric so runs differ.
fn fake_run(root: &Path, seed: i64, offset: f64, with_preferences: bool) {
    std::fs::create_dir_all(root).unwrap();
    std::fs::write(
        root.join("config.toml"),
        format!("[run]\nseed = {seed}\n\n[task]\nname = \"two_robot_push_box\"\n"),
    )
    .unwrap();
    let metrics: Vec<Row> = (1..=4)
        .map(|it| {
            vec![
                i("iteration", it),
                i("env_steps", it * 32),
                f("env_steps_per_s", 100.0),
                f("episodes_done", if it == 1 { 0.0 } else { 8.0 }),
                f("success_once", 0.1 * it as f64 + offset),
                f("episode_return", it as f64 + offset),
                f("teacher_accuracy", if it == 1 { f64::NAN } else { 0.8 + offset }),
                f("reward_correlation", 0.5 + offset),
                f("queries_total", (it * 8) as f64),
            ]
        })
        .collect();
    write(&root.join(METRICS), &metrics);
    let evals: Vec<Row> = [2, 4]
        .iter()
        .map(|&it| {
            vec![
                i("iteration", it),
                i("env_steps", it * 32),
                i("num_envs", 8),
                f("success_once", 0.25 * it as f64 / 4.0 + offset),
                f("episode_return", 2.0 + offset),
            ]
        })
        .collect();
    write(&root.join(EVAL), &evals);
    let adapt: Vec<Row> = (1..=3)
        .map(|it| {
            vec![
                i("iteration", it),
                i("env_steps", it * 16),
                f("adaptation_loss", 1.0 / it as f64 + offset),
                f("episodes_done", 4.0),
                f("success_once", 0.2),
                f("episode_return", 1.0),
            ]
        })
        .collect();
    write(&root.join(ADAPT_METRICS), &adapt);
    let deploy = vec![vec![
        i("iteration", 3),
        i("env_steps", 48),
        i("num_envs", 8),
        f("success_once", 0.5 + offset),
        f("episode_return", 3.0),
        f("async_success_once", 0.25 + offset),
        f("async_episode_return", 2.5),
        f("base_success_once", 0.75 + offset),
    ]];
    write(&root.join(ADAPT_EVAL), &deploy);
    if with_preferences {
        let agrees = [1, -1, 0, 1];
        let prefs: Vec<Row> =
            agrees.iter().enumerate().map(|(q, &a)| vec![i("query_id", q as i64), i("agrees", a)]).collect();
        write(&root.join(PREFERENCES), &prefs);
    }
    let summary = serde_json::json!({
        "run_dir": root, "task": "two_robot_push_box", "device": "cpu:cpu x1",
        "iterations": 4, "env_steps": 128, "wall_time_s": 10.0, "env_steps_per_s": 1000.0 + 100.0 * offset,
        "final_eval": {"success_once": 0.25 + offset}, "best_success_once": 0.25 + offset, "best_checkpoint": "best",
        "adaptation": {"iterations": 3, "env_steps": 48, "wall_time_s": 1.0, "env_steps_per_s": 50.0, "final_eval": null,
                       "best_success_once": null, "best_checkpoint": null},
        "preference": {"queries": 24, "teacher_accuracy": 0.9},
        "interrupted": false,
    });
    std::fs::write(root.join("summary.json"), serde_json::to_vec(&summary).unwrap()).unwrap();
}

/// (width, height) from a PNG's IHDR; panics unless the file is a PNG.
fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "{} is not a PNG", path.display());
    assert_eq!(&bytes[12..16], b"IHDR");
    let be = |k: usize| u32::from_be_bytes([bytes[k], bytes[k + 1], bytes[k + 2], bytes[k + 3]]);
    (be(16), be(20))
}

#[test]
fn finetune_phase_is_plotted_when_a_run_has_it() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run0");
    fake_run(&run, 0, 0.0, false);
    // The fine-tuning tables have the adaptation tables' deployment columns.
    std::fs::copy(run.join(ADAPT_METRICS), run.join(FINETUNE_METRICS)).unwrap();
    std::fs::copy(run.join(ADAPT_EVAL), run.join(FINETUNE_EVAL)).unwrap();
    let summary =
        write_report(std::slice::from_ref(&run), &dir.path().join("report"), &ReportOptions::default()).unwrap();
    let files: Vec<&str> = summary.plots.iter().map(|p| p.file.as_str()).collect();
    assert!(
        files.contains(&"finetune_success_once.png") && files.contains(&"finetune_episode_return.png"),
        "{files:?}"
    );
    let number = |name: &str| summary.numbers.iter().find(|n| n.name == name).and_then(|n| n.mean);
    assert_eq!(number("fine-tuned deployment: success_once"), Some(0.5));
    assert_eq!(number("fine-tuned deployment: async_success_once"), Some(0.25));
    assert_eq!(number("fine-tuning: env steps"), Some(48.0));
}

#[test]
fn single_run_report_has_plots_of_the_stated_size_and_names_them() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run0");
    fake_run(&run, 0, 0.0, true);
    let out = dir.path().join("report");
    let summary = write_report(std::slice::from_ref(&run), &out, &ReportOptions::default()).unwrap();
    let files: Vec<&str> = summary.plots.iter().map(|p| p.file.as_str()).collect();
    for expected in [
        "base_success_once.png",
        "base_episode_return.png",
        "adaptation_success_once.png",
        "adaptation_episode_return.png",
        "adaptation_loss.png",
        "teacher_accuracy.png",
        "reward_correlation.png",
        "preference_agreement.png",
    ] {
        assert!(files.contains(&expected), "{expected} missing from {files:?}");
    }
    let md = std::fs::read_to_string(out.join(REPORT_NAME)).unwrap();
    for p in &summary.plots {
        assert_eq!(png_size(&out.join(&p.file)), (PLOT_WIDTH, PLOT_HEIGHT), "{}", p.file);
        assert!(md.contains(&format!("](./{})", p.file)), "report.md does not embed {}", p.file);
    }
    // No pretraining tables: those plots are skipped, and the report says why (no
    // fine-tuning tables either: an optional phase, left out without a word).
    let skipped: Vec<&str> = summary.skipped.iter().map(|s| s.file.as_str()).collect();
    assert_eq!(skipped, vec!["pretrain_success_once.png", "pretrain_episode_return.png"]);
    assert!(md.contains("## Not plotted") && md.contains("no run has pretrain_metrics.arrow"), "{md}");
    // Final numbers from summary.json and the last eval rows.
    let number =
        |name: &str| summary.numbers.iter().find(|n| n.name == name).unwrap_or_else(|| panic!("{name}")).mean.unwrap();
    assert_eq!(number("base: final eval success_once"), 0.25);
    assert_eq!(number("deployment: async_success_once"), 0.25);
    assert_eq!(number("deployment: base_success_once"), 0.75);
    assert_eq!(number("Bi-GRASP: teacher accuracy"), 0.9);
    assert_eq!(number("Bi-GRASP: queries"), 24.0);
    assert!(md.contains("| deployment: success_once | 0.500 |"), "{md}");
}

#[test]
fn curves_skip_nan_and_rows_without_finished_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("run0");
    fake_run(&root, 0, 0.0, true);
    let run = RunData::load(&root).unwrap();
    let acc = run_curve(&run, METRICS, "env_steps", "teacher_accuracy", &ALL).unwrap();
    assert_eq!(acc.iter().map(|p| p.0).collect::<Vec<_>>(), vec![64.0, 96.0, 128.0]);
    let success = run_curve(&run, METRICS, "env_steps", "success_once", &EPISODES_ENDED).unwrap();
    assert_eq!(success.len(), 3, "iteration 1 ended no episode");
    // agrees 1, -1 (no verdict), 0, 1: 1/1, 1/1, 1/2, 2/3.
    let agreement = agreement_curve(&run).unwrap();
    assert_eq!(agreement, vec![(0.0, 1.0), (1.0, 1.0), (2.0, 0.5), (3.0, 2.0 / 3.0)]);
    let missing = run_curve(&run, METRICS, "env_steps", "no_such_column", &ALL).unwrap_err();
    assert!(missing.contains("no_such_column"), "{missing}");
    // A phase in which no episode ended yet has no train curve, and the reason says so.
    write(&root.join(PRETRAIN_METRICS), &[vec![i("env_steps", 32), f("episodes_done", 0.0), f("success_once", 0.0)]]);
    let run = RunData::load(&root).unwrap();
    let none = run_curve(&run, PRETRAIN_METRICS, "env_steps", "success_once", &EPISODES_ENDED).unwrap_err();
    assert!(none.contains("no row in which an episode ended"), "{none}");
}

#[test]
fn several_runs_give_mean_and_std_and_skip_what_one_lacks() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("seed0"), dir.path().join("seed1"));
    fake_run(&a, 0, 0.0, true);
    fake_run(&b, 1, 0.5, false);
    let out = dir.path().join("out");
    let summary = write_report(&[a.clone(), b.clone()], &out, &ReportOptions::default()).unwrap();
    let number =
        |name: &str| summary.numbers.iter().find(|n| n.name == name).unwrap_or_else(|| panic!("{name}")).clone();
    let success = number("base: final eval success_once");
    assert_eq!(success.values, vec![Some(0.25), Some(0.75)]);
    assert!((success.mean.unwrap() - 0.5).abs() < 1e-12);
    assert!((success.std.unwrap() - 0.25).abs() < 1e-12);
    let sps = number("base: env_steps_per_s");
    assert!((sps.mean.unwrap() - 1025.0).abs() < 1e-9 && (sps.std.unwrap() - 25.0).abs() < 1e-9);
    // The aggregated train curve: mean of the two runs at each shared env step, std |a - b| / 2.
    let runs = vec![RunData::load(&a).unwrap(), RunData::load(&b).unwrap()];
    let planned = plan(&runs);
    let base = planned.iter().find(|p| p.file == "base_success_once.png").unwrap();
    let train = &base.chart.as_ref().unwrap().series[0];
    assert_eq!(train.points.len(), 3);
    for p in &train.points {
        let it = p.x / 32.0;
        assert!((p.mean - (0.1 * it + 0.25)).abs() < 1e-12, "{p:?}");
        assert!((p.std - 0.25).abs() < 1e-12 && p.n == 2, "{p:?}");
    }
    assert!(train.label.contains("mean ± std of 2 runs"));
    // seed1 has no preferences.arrow: that plot is skipped, naming the run.
    let skip = summary.skipped.iter().find(|s| s.file == "preference_agreement.png").expect("skipped");
    assert!(skip.reason.contains("seed1 (seed 1)") && skip.reason.contains("preferences.arrow"), "{}", skip.reason);
    let md = std::fs::read_to_string(out.join(REPORT_NAME)).unwrap();
    assert!(md.contains("| base: final eval success_once | 0.250 | 0.750 | 0.500 ± 0.250 |"), "{md}");
    for p in &summary.plots {
        assert_eq!(png_size(&out.join(&p.file)), (PLOT_WIDTH, PLOT_HEIGHT));
    }
}

#[test]
fn video_is_embedded_when_given() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run0");
    fake_run(&run, 0, 0.0, false);
    let out = dir.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    let (width, height) =
        write_gif(&out.join(GIF_NAME), &[vec![10; 4 * 4 * 3], vec![200; 4 * 4 * 3]], 1, 4, 5).unwrap();
    let video = VideoEmbed {
        file: GIF_NAME.into(),
        run_dir: run.clone(),
        checkpoint: "best".into(),
        num_envs: 1,
        size: 4,
        frames: 2,
        width,
        height,
    };
    write_report(&[run], &out, &ReportOptions { video: Some(video) }).unwrap();
    let md = std::fs::read_to_string(out.join(REPORT_NAME)).unwrap();
    assert!(md.contains("](./episode.gif)"), "{md}");
}

#[test]
fn bad_run_directories_are_bad_input_naming_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope");
    let err =
        write_report(std::slice::from_ref(&missing), &dir.path().join("out"), &ReportOptions::default()).unwrap_err();
    assert!(err.is_bad_input());
    assert!(err.to_string().contains(&missing.display().to_string()), "{err}");
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let err = RunData::load(&empty).unwrap_err();
    assert!(err.is_bad_input() && err.to_string().contains("config.toml"), "{err}");
    // A table that is not Arrow: bad input, naming the file.
    fake_run(&empty, 0, 0.0, false);
    std::fs::write(empty.join(EVAL), b"not arrow").unwrap();
    let err = RunData::load(&empty).unwrap_err();
    assert!(err.is_bad_input() && err.to_string().contains("eval.arrow"), "{err}");
}

#[test]
fn checkpoint_choice_falls_back_to_latest() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    assert!(pick_checkpoint(root, "best").is_none());
    let latest = root.join("checkpoints/latest");
    std::fs::create_dir_all(&latest).unwrap();
    std::fs::write(latest.join("manifest.json"), "{}").unwrap();
    assert_eq!(pick_checkpoint(root, "best").unwrap().0, "latest");
    let best = root.join("checkpoints/best");
    std::fs::create_dir_all(&best).unwrap();
    std::fs::write(best.join("manifest.json"), "{}").unwrap();
    assert_eq!(pick_checkpoint(root, "best").unwrap().0, "best");
    assert_eq!(pick_checkpoint(root, "latest").unwrap().0, "latest");
}
