//! Round trips of every export through both formats, on synthetic rows and a fake backend.

use std::cell::Cell;
use std::fs::File;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Int32Type, Int64Type};
use arrow_array::{Array, RecordBatch};
use arrow_ipc::reader::FileReader;
use arrow_schema::DataType;
use bigrasp_orchestrator::export::{ColumnData, RowChunk, RowColumn, RowStream};
use bigrasp_orchestrator::{TaskInfo, Trainer};
use bigrasp_store::{publish_checkpoint, Row, TableWriter, Value};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use super::*;

fn read_back(path: &Path, format: Format) -> (arrow_schema::SchemaRef, Vec<RecordBatch>) {
    match format {
        Format::Arrow => {
            let reader = FileReader::try_new(File::open(path).unwrap(), None).unwrap();
            let schema = reader.schema();
            (schema, reader.collect::<Result<Vec<_>, _>>().unwrap())
        }
        Format::Parquet => {
            let builder = ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap()).unwrap();
            let schema = builder.schema().clone();
            (schema, builder.build().unwrap().collect::<Result<Vec<_>, _>>().unwrap())
        }
    }
}

/// `rows` rollout rows of `envs` envs starting at step `t0`, as the kernels return them.
fn synthetic_chunk(envs: usize, t0: usize, steps: usize, with_ids: bool, depth: usize) -> RowChunk {
    let rows = envs * steps;
    let (obs, act, params) = (3, 2, 2);
    let idx = |r: usize| (t0 + r / envs, r % envs);
    let mut columns = vec![
        RowColumn {
            name: "env".into(),
            width: None,
            data: ColumnData::I64((0..rows).map(|r| idx(r).1 as i64).collect()),
        },
        RowColumn {
            name: "t".into(),
            width: None,
            data: ColumnData::I64((0..rows).map(|r| idx(r).0 as i64).collect()),
        },
        RowColumn {
            name: "episode".into(),
            width: None,
            data: ColumnData::I64((0..rows).map(|r| (idx(r).0 / 4) as i64).collect()),
        },
        RowColumn {
            name: "observation".into(),
            width: Some(obs),
            data: ColumnData::F32((0..rows * obs).map(|i| i as f32 * 0.5).collect()),
        },
        RowColumn {
            name: "action".into(),
            width: Some(act),
            data: ColumnData::F32((0..rows * act).map(|i| -(i as f32)).collect()),
        },
        RowColumn {
            name: "reward".into(),
            width: None,
            data: ColumnData::F32((0..rows).map(|r| r as f32 / 10.0).collect()),
        },
        RowColumn {
            name: "done".into(),
            width: None,
            data: ColumnData::Bool((0..rows).map(|r| idx(r).0 % 4 == 3).collect()),
        },
        RowColumn {
            name: "success".into(),
            width: None,
            data: ColumnData::Bool((0..rows).map(|r| r % 3 == 0).collect()),
        },
        RowColumn {
            name: "randomized_parameters".into(),
            width: Some(params),
            data: ColumnData::F32(vec![1.0; rows * params]),
        },
    ];
    if with_ids {
        columns.push(RowColumn { name: "object_id".into(), width: None, data: ColumnData::I64(vec![7; rows]) });
        columns.push(RowColumn { name: "category_id".into(), width: None, data: ColumnData::I64(vec![2; rows]) });
    }
    if depth > 0 {
        columns.push(RowColumn {
            name: "depth".into(),
            width: Some(depth),
            data: ColumnData::F32(vec![0.25; rows * depth]),
        });
    }
    RowChunk { rows, columns }
}

fn constants() -> trajectories::Constants {
    trajectories::Constants { run_id: "r1".into(), phase: "base".into(), checkpoint: "best".into(), iteration: 4 }
}

#[test]
fn trajectory_batches_round_trip_in_both_formats() {
    for format in [Format::Arrow, Format::Parquet] {
        for (with_ids, depth) in [(false, 0), (true, 8)] {
            let dir = tempfile::tempdir().unwrap();
            let out = dir.path().join("sub").join("traj.out");
            let mut meta = HashMap::new();
            meta.insert(schema::META_RANDOMIZED_PARAMETERS.to_string(), "density,friction".to_string());
            let schema = schema::with_metadata(schema::trajectory_schema(depth > 0), meta);
            let mut w = ExportWriter::create(&out, format, schema.clone()).unwrap();
            let chunks = [synthetic_chunk(3, 0, 4, with_ids, depth), synthetic_chunk(3, 4, 2, with_ids, depth)];
            let written: Vec<RecordBatch> =
                chunks.iter().map(|c| trajectories::chunk_batch(&schema, c, &constants()).unwrap()).collect();
            for b in &written {
                w.write(b).unwrap();
            }
            assert!(!out.exists(), "written under a temporary name until finish");
            let stats = w.finish().unwrap();
            assert_eq!(stats, WriteStats { rows: 18, batches: 2 });
            assert!(!dir.path().join("sub").join(".traj.out.partial").exists());
            let (read_schema, batches) = read_back(&out, format);
            assert_eq!(read_schema.fields(), schema.fields(), "{format:?}");
            assert_eq!(
                read_schema.metadata().get(schema::META_RANDOMIZED_PARAMETERS).map(String::as_str),
                Some("density,friction")
            );
            let all = arrow_select_concat(&batches);
            let expected = arrow_select_concat(&written);
            assert_eq!(all.num_rows(), 18);
            for (i, field) in schema.fields().iter().enumerate() {
                assert_eq!(all.column(i).as_ref(), expected.column(i).as_ref(), "{format:?} column {}", field.name());
            }
            let t = all.column_by_name("t").unwrap().as_primitive::<Int32Type>();
            assert_eq!(t.value(17), 5);
            let obs = all.column_by_name("observation").unwrap().as_list::<i32>();
            assert_eq!(obs.value(1).as_primitive::<Float32Type>().values().to_vec(), vec![1.5, 2.0, 2.5]);
            let ids = all.column_by_name("object_id").unwrap();
            assert_eq!(ids.null_count(), if with_ids { 0 } else { 18 });
            assert_eq!(all.column_by_name("iteration").unwrap().as_primitive::<Int64Type>().value(0), 4);
        }
    }
}

fn arrow_select_concat(batches: &[RecordBatch]) -> RecordBatch {
    // Concatenate by rebuilding every column from its per-batch slices.
    let schema = batches[0].schema();
    let columns = (0..schema.fields().len())
        .map(|i| {
            let parts: Vec<&dyn Array> = batches.iter().map(|b| b.column(i).as_ref()).collect();
            arrow_select::concat::concat(&parts).unwrap()
        })
        .collect();
    RecordBatch::try_new(schema, columns).unwrap()
}

#[test]
fn chunk_columns_must_match_the_schema() {
    let schema = schema::trajectory_schema(false);
    let mut chunk = synthetic_chunk(2, 0, 1, false, 0);
    chunk.columns.push(RowColumn { name: "velocity".into(), width: None, data: ColumnData::F32(vec![0.0; 2]) });
    let err = trajectories::chunk_batch(&schema, &chunk, &constants()).unwrap_err();
    assert!(err.contains("`velocity`"), "{err}");
    let mut chunk = synthetic_chunk(2, 0, 1, false, 0);
    chunk.columns.retain(|c| c.name != "reward");
    let err = trajectories::chunk_batch(&schema, &chunk, &constants()).unwrap_err();
    assert!(err.contains("no column `reward`"), "{err}");
    let mut chunk = synthetic_chunk(2, 0, 1, false, 0);
    chunk.columns[3].data = ColumnData::F32(vec![0.0; 5]);
    let err = trajectories::chunk_batch(&schema, &chunk, &constants()).unwrap_err();
    assert!(err.contains("`observation` has 5 values for 2 rows of 3"), "{err}");
}

fn metrics_row(it: i64, extra: Option<(&str, Value)>) -> Row {
    let mut row: Row = vec![("iteration".into(), Value::I64(it)), ("loss".into(), Value::F64(it as f64 / 2.0))];
    row.extend(extra.map(|(k, v)| (k.to_string(), v)));
    row
}

#[test]
fn phase_tables_union_with_nulls_in_both_formats() {
    let phases = vec![
        ("pretrain".to_string(), vec![metrics_row(1, None), metrics_row(2, None)]),
        ("base".to_string(), vec![metrics_row(1, Some(("critic_loss", Value::F64(0.5))))]),
        (
            "adaptation".to_string(),
            vec![
                metrics_row(1, Some(("adaptation_loss", Value::F64(0.1)))),
                metrics_row(2, Some(("adaptation_loss", Value::F64(0.2)))),
            ],
        ),
    ];
    let (schema, batches) = tables::phase_batches("run-7", &phases, Path::new("run")).unwrap();
    let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
    assert_eq!(names, ["run_id", "phase", "iteration", "loss", "critic_loss", "adaptation_loss"]);
    assert!(schema.fields()[2..].iter().all(|f| f.is_nullable()));
    assert_eq!(schema.field(2).data_type(), &DataType::Int64);
    for format in [Format::Arrow, Format::Parquet] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("m");
        let mut w = ExportWriter::create(&out, format, schema.clone()).unwrap();
        for b in &batches {
            w.write(b).unwrap();
        }
        assert_eq!(w.finish().unwrap().rows, 5);
        let (read_schema, read) = read_back(&out, format);
        assert_eq!(read_schema.fields(), schema.fields());
        let all = arrow_select_concat(&read);
        let phase = all.column_by_name("phase").unwrap().as_string::<i32>();
        assert_eq!(
            (0..5).map(|i| phase.value(i)).collect::<Vec<_>>(),
            ["pretrain", "pretrain", "base", "adaptation", "adaptation"]
        );
        let critic = all.column_by_name("critic_loss").unwrap().as_primitive::<arrow_array::types::Float64Type>();
        assert_eq!(critic.null_count(), 4);
        assert_eq!(critic.value(2), 0.5);
        assert_eq!(all.column_by_name("run_id").unwrap().as_string::<i32>().value(4), "run-7");
    }
    // A column int64 in one phase and float64 in another widens to float64.
    let mixed = vec![
        ("base".to_string(), vec![vec![("x".to_string(), Value::I64(3))]]),
        ("adaptation".to_string(), vec![vec![("x".to_string(), Value::F64(0.5))]]),
    ];
    let (schema, _) = tables::phase_batches("r", &mixed, Path::new("run")).unwrap();
    assert_eq!(schema.field(2).data_type(), &DataType::Float64);
    let clash = vec![
        ("base".to_string(), vec![vec![("x".to_string(), Value::Str("a".into()))]]),
        ("adaptation".to_string(), vec![vec![("x".to_string(), Value::F64(0.5))]]),
    ];
    let err = tables::phase_batches("r", &clash, Path::new("run")).unwrap_err().to_string();
    assert!(err.contains("column `x` is Utf8 in one phase and Float64 in `adaptation`"), "{err}");
}

fn preference_row(i: i64) -> Row {
    let mut row = Row::new();
    for (name, t) in schema::preference_columns() {
        let v = match t {
            DataType::Int64 => Value::I64(i),
            DataType::Float64 => Value::F64(i as f64 * 1.5),
            DataType::Utf8 => Value::Str(format!("{name}-{i}")),
            DataType::Binary => Value::Bytes(vec![i as u8; 3]),
            DataType::Boolean => Value::Bool(i % 2 == 0),
            other => panic!("{other}"),
        };
        row.push((name.to_string(), v));
    }
    row
}

// -- the whole export over a synthetic run directory and a fake backend ------------------

struct FakeStream {
    envs: usize,
    steps: usize,
    chunk: usize,
    t: usize,
}

impl RowStream for FakeStream {
    fn info(&self) -> serde_json::Value {
        serde_json::json!({"steps": self.steps, "num_envs": self.envs, "randomized_parameters": ["density", "friction"], "rand_beta": 0.0})
    }
    fn next_chunk(&mut self) -> Result<Option<RowChunk>, KernelError> {
        if self.t >= self.steps {
            return Ok(None);
        }
        let k = self.chunk.min(self.steps - self.t);
        let chunk = synthetic_chunk(self.envs, self.t, k, false, 0);
        self.t += k;
        Ok(Some(chunk))
    }
}

#[derive(Default)]
struct FakeBackend {
    request: std::cell::RefCell<Option<serde_json::Value>>,
    stop_after: Option<usize>,
    polls: Cell<usize>,
}

impl Backend for FakeBackend {
    fn configure(&self, _: &str) -> Result<(), KernelError> {
        Ok(())
    }
    fn tasks(&self) -> Result<Vec<TaskInfo>, KernelError> {
        Ok(Vec::new())
    }
    fn device(&self) -> Result<String, KernelError> {
        Ok("fake".into())
    }
    fn new_trainer(&self, _: &str) -> Result<Box<dyn Trainer>, KernelError> {
        Err(KernelError::new("no trainer"))
    }
    fn new_adapter(&self, _: &str, _: &Path) -> Result<Box<dyn Trainer>, KernelError> {
        Err(KernelError::new("no adapter"))
    }
    fn bench(&self, _: &str, _: u32, _: bigrasp_orchestrator::BenchParts) -> Result<serde_json::Value, KernelError> {
        Ok(serde_json::Value::Null)
    }
    fn interrupted(&self) -> bool {
        self.polls.set(self.polls.get() + 1);
        self.stop_after.is_some_and(|n| self.polls.get() >= n)
    }
    fn export_trajectories(&self, request_json: &str) -> Result<Box<dyn RowStream>, KernelError> {
        let req: serde_json::Value = serde_json::from_str(request_json).unwrap();
        let envs = req["num_envs"].as_u64().unwrap() as usize;
        let steps = match req["steps"].as_u64().unwrap() {
            0 => 16,
            s => s as usize,
        };
        let chunk = match req["chunk_steps"].as_u64().unwrap() {
            0 => steps,
            c => c as usize,
        };
        *self.request.borrow_mut() = Some(req);
        Ok(Box::new(FakeStream { envs, steps, chunk, t: 0 }))
    }
}

fn synthetic_run(root: &Path) -> (RunDir, PipelineConfig) {
    let run = RunDir::create(root).unwrap();
    let cfg = bigrasp_config::default_for_task("two_robot_push_box");
    std::fs::write(run.config(), cfg.to_toml()).unwrap();
    for (file, n) in [("pretrain_metrics.arrow", 2), ("metrics.arrow", 3), ("adaptation_metrics.arrow", 1)] {
        let mut w = TableWriter::create(run.root.join(file));
        for i in 0..n {
            let extra = (file == "metrics.arrow").then_some(("critic_loss", Value::F64(1.0)));
            w.append(&metrics_row(i + 1, extra)).unwrap();
        }
        w.finish().unwrap();
    }
    let mut w = TableWriter::create(run.root.join("preferences.arrow"));
    for i in 0..4 {
        w.append(&preference_row(i)).unwrap();
    }
    w.finish().unwrap();
    for (name, it) in [("best", 2), ("latest", 3), ("adapter_latest", 1)] {
        publish_checkpoint(&run.checkpoint(name), &serde_json::json!({"iteration": it}), |_| Ok(())).unwrap();
    }
    (run, cfg)
}

fn options(what: What, format: Format, out: &Path) -> ExportOptions {
    ExportOptions {
        what,
        format,
        out: out.to_path_buf(),
        run_id: None,
        checkpoint: "best".into(),
        envs: Some(3),
        steps: Some(5),
        seed: 0,
        chunk_steps: Some(2),
        depth: false,
    }
}

#[test]
fn export_tables_of_a_run_directory() {
    let dir = tempfile::tempdir().unwrap();
    let (run, cfg) = synthetic_run(&dir.path().join("myrun"));
    let backend = FakeBackend::default();
    for format in [Format::Arrow, Format::Parquet] {
        let out = dir.path().join(format!("metrics.{format:?}"));
        let s = export(&backend, &cfg, &run, &options(What::Metrics, format, &out)).unwrap();
        assert_eq!((s.rows, s.batches), (6, 3));
        assert_eq!(s.phases, ["pretrain", "base", "adaptation"]);
        assert_eq!(s.run_id, "myrun");
        let (schema, batches) = read_back(&out, format);
        let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
        assert_eq!(names, ["run_id", "phase", "iteration", "loss", "critic_loss"]);
        assert_eq!(batches.iter().map(RecordBatch::num_rows).sum::<usize>(), 6);

        let out = dir.path().join(format!("prefs.{format:?}"));
        let mut opts = options(What::Preferences, format, &out);
        opts.run_id = Some("custom".into());
        let s = export(&backend, &cfg, &run, &opts).unwrap();
        assert_eq!(s.rows, 4);
        let (schema, batches) = read_back(&out, format);
        assert_eq!(schema.fields(), schema::preferences_schema(&[]).fields());
        let images = batches[0].column_by_name("second_image").unwrap().as_binary::<i32>();
        assert_eq!(images.value(3), &[3, 3, 3]);
        assert_eq!(batches[0].column_by_name("run_id").unwrap().as_string::<i32>().value(0), "custom");
    }
    // No evaluation table in this run: bad input naming the run directory.
    let out = dir.path().join("eval.arrow");
    let err = export(&backend, &cfg, &run, &options(What::Eval, Format::Arrow, &out)).unwrap_err();
    assert!(matches!(err, ExportError::BadInput(_)) && err.to_string().contains("myrun"), "{err}");
    assert!(!out.exists());
}

#[test]
fn export_trajectories_streams_chunks_and_checks_its_input() {
    let dir = tempfile::tempdir().unwrap();
    let (run, cfg) = synthetic_run(&dir.path().join("r"));
    let backend = FakeBackend::default();
    let out = dir.path().join("traj.parquet");
    let s = export(&backend, &cfg, &run, &options(What::Trajectories, Format::Parquet, &out)).unwrap();
    assert_eq!((s.rows, s.batches, s.iteration, s.steps), (15, 3, Some(2), Some(5)));
    let req = backend.request.borrow().clone().unwrap();
    assert_eq!(req["phase"], "base");
    assert!(req["base_checkpoint"].is_null());
    assert!(req["checkpoint"].as_str().unwrap().ends_with("checkpoints/best"));
    assert_eq!(req["config"]["task"]["name"], "two_robot_push_box");
    let (schema, batches) = read_back(&out, Format::Parquet);
    assert_eq!(schema.fields(), schema::trajectory_schema(false).fields());
    assert_eq!(schema.metadata()[schema::META_RANDOMIZED_PARAMETERS], "density,friction");
    assert_eq!(batches.iter().map(RecordBatch::num_rows).sum::<usize>(), 15);

    // An adapter checkpoint: phase adaptation, built on the base `best`.
    let out = dir.path().join("adapter.arrow");
    let mut opts = options(What::Trajectories, Format::Arrow, &out);
    opts.checkpoint = "adapter_latest".into();
    let s = export(&backend, &cfg, &run, &opts).unwrap();
    assert_eq!((s.phases[0].as_str(), s.iteration), ("adaptation", Some(1)));
    let req = backend.request.borrow().clone().unwrap();
    assert!(req["base_checkpoint"].as_str().unwrap().ends_with("checkpoints/best"));
    let (_, batches) = read_back(&out, Format::Arrow);
    assert_eq!(batches.len(), 3);
    assert_eq!(batches[0].column_by_name("phase").unwrap().as_string::<i32>().value(0), "adaptation");

    // A fine-tuning checkpoint: phase finetune, built on the base `best` and an adapter one.
    let out = dir.path().join("finetune.arrow");
    let mut opts = options(What::Trajectories, Format::Arrow, &out);
    opts.checkpoint = "finetune_latest".into();
    let err = export(&backend, &cfg, &run, &opts).unwrap_err().to_string();
    assert!(err.contains("no complete checkpoint `finetune_latest`"), "{err}");
    publish_checkpoint(&run.checkpoint("finetune_latest"), &serde_json::json!({"iteration": 4}), |_| Ok(())).unwrap();
    let s = export(&backend, &cfg, &run, &opts).unwrap();
    assert_eq!((s.phases[0].as_str(), s.iteration), ("finetune", Some(4)));
    let req = backend.request.borrow().clone().unwrap();
    assert!(req["base_checkpoint"].as_str().unwrap().ends_with("checkpoints/best"));
    assert!(req["adapter_checkpoint"].as_str().unwrap().ends_with("checkpoints/adapter_latest"));
    std::fs::remove_dir_all(run.checkpoint("finetune_latest")).unwrap();
    let mut opts = options(What::Trajectories, Format::Arrow, &dir.path().join("adapter.arrow"));
    opts.checkpoint = "adapter_latest".into();

    // Bad input, nothing written: output exists, unknown checkpoint, depth without cameras.
    let err = export(&backend, &cfg, &run, &opts).unwrap_err();
    assert!(matches!(err, ExportError::BadInput(_)) && err.to_string().contains("already exists"), "{err}");
    let out = dir.path().join("never.arrow");
    let mut opts = options(What::Trajectories, Format::Arrow, &out);
    opts.checkpoint = "nope".into();
    let err = export(&backend, &cfg, &run, &opts).unwrap_err().to_string();
    assert!(err.contains("no complete checkpoint `nope`") && err.contains("adapter_latest, best, latest"), "{err}");
    opts.checkpoint = "latest".into();
    opts.depth = true;
    let err = export(&backend, &cfg, &run, &opts).unwrap_err().to_string();
    assert!(err.contains("task.depth_cameras = false"), "{err}");
    assert!(!out.exists());

    // Interrupted after the first chunk: no output, no temporary file.
    let backend = FakeBackend { stop_after: Some(1), ..Default::default() };
    let opts = options(What::Trajectories, Format::Arrow, &out);
    let s = export(&backend, &cfg, &run, &opts).unwrap();
    assert!(s.interrupted);
    assert!(!out.exists() && !dir.path().join(".never.arrow.partial").exists());
}
