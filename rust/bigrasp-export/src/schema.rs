//! The column names and types of every `bigrasp-pipeline export` (README.md, "export").
//!
//! - `metrics` / `eval`: `run_id`, `phase`, then the union of the phases' table columns
//!   (nullable: a column a phase does not write is null in its rows).
//! - `preferences`: `run_id`, then `preferences.arrow`'s columns as stored.
//! - `trajectories`: one row per env step of a checkpoint's rollout, [`trajectory_schema`].

use std::collections::HashMap;
use std::sync::Arc;

use arrow_schema::{DataType, Field, Schema, SchemaRef};

pub const RUN_ID: &str = "run_id";
pub const PHASE: &str = "phase";

/// The phases of a run, in the order it makes them, and the tables each writes.
pub const PHASE_PRETRAIN: &str = "pretrain";
pub const PHASE_BASE: &str = "base";
pub const PHASE_ADAPTATION: &str = "adaptation";
pub const PHASE_FINETUNE: &str = "finetune";

/// (phase, file) of the per-iteration metrics tables.
pub const METRICS_TABLES: [(&str, &str); 4] = [
    (PHASE_PRETRAIN, "pretrain_metrics.arrow"),
    (PHASE_BASE, "metrics.arrow"),
    (PHASE_ADAPTATION, "adaptation_metrics.arrow"),
    (PHASE_FINETUNE, "finetune_metrics.arrow"),
];

/// (phase, file) of the evaluation tables.
pub const EVAL_TABLES: [(&str, &str); 4] = [
    (PHASE_PRETRAIN, "pretrain_eval.arrow"),
    (PHASE_BASE, "eval.arrow"),
    (PHASE_ADAPTATION, "adaptation_eval.arrow"),
    (PHASE_FINETUNE, "finetune_eval.arrow"),
];

pub const PREFERENCES_TABLE: &str = "preferences.arrow";

/// The phase a checkpoint belongs to, from its name (`pretrain_latest`, `adapter_best`, `best`, ...).
pub fn checkpoint_phase(name: &str) -> &'static str {
    if name.starts_with("pretrain_") {
        PHASE_PRETRAIN
    } else if name.starts_with("adapter_") {
        PHASE_ADAPTATION
    } else if name.starts_with("finetune_") {
        PHASE_FINETUNE
    } else {
        PHASE_BASE
    }
}

/// `preferences.arrow`'s columns as the orchestrator writes them (all non-null).
pub fn preference_columns() -> Vec<(&'static str, DataType)> {
    use DataType::*;
    vec![
        ("query_id", Int64),
        ("first_index", Int64),
        ("second_index", Int64),
        ("first_return", Float64),
        ("second_return", Float64),
        ("label", Int64),
        ("label_kind", Utf8),
        ("teacher", Utf8),
        ("ground_truth", Int64),
        ("agrees", Int64),
        ("raw_stage1", Utf8),
        ("raw_stage2", Utf8),
        ("first_image", Binary),
        ("second_image", Binary),
        ("outcome", Utf8),
        ("reason", Utf8),
        ("latency_ms", Int64),
        ("attempts", Int64),
        ("cache_hit", Boolean),
        ("tokens", Int64),
    ]
}

/// The preferences export: `run_id`, the documented columns, then any further column
/// the run's file holds (`extra`, in its order).
pub fn preferences_schema(extra: &[(String, DataType)]) -> SchemaRef {
    let mut fields = vec![Field::new(RUN_ID, DataType::Utf8, false)];
    fields.extend(preference_columns().into_iter().map(|(name, t)| Field::new(name, t, false)));
    fields.extend(extra.iter().map(|(name, t)| Field::new(name, t.clone(), false)));
    Arc::new(Schema::new(fields))
}

/// The metrics or eval export: `run_id`, `phase`, then `columns` (the union of the
/// phases' tables, in order of first appearance), nullable.
pub fn table_schema(columns: &[(String, DataType)]) -> SchemaRef {
    let mut fields = vec![Field::new(RUN_ID, DataType::Utf8, false), Field::new(PHASE, DataType::Utf8, false)];
    fields.extend(columns.iter().map(|(name, t)| Field::new(name, t.clone(), true)));
    Arc::new(Schema::new(fields))
}

/// A column type shared by two phases' tables: equal, or int64 with float64 -> float64.
pub fn unify(a: &DataType, b: &DataType) -> Option<DataType> {
    match (a, b) {
        _ if a == b => Some(a.clone()),
        (DataType::Int64, DataType::Float64) | (DataType::Float64, DataType::Int64) => Some(DataType::Float64),
        _ => None,
    }
}

/// `list<float32>` (items nullable, as pyarrow's `pa.list_(pa.float32())`).
pub fn f32_list() -> DataType {
    DataType::List(Arc::new(Field::new_list_field(DataType::Float32, true)))
}

// Trajectory columns.
pub const CHECKPOINT: &str = "checkpoint";
pub const ITERATION: &str = "iteration";
pub const ENV: &str = "env";
pub const T: &str = "t";
pub const EPISODE: &str = "episode";
pub const OBSERVATION: &str = "observation";
pub const ACTION: &str = "action";
pub const REWARD: &str = "reward";
pub const DONE: &str = "done";
pub const SUCCESS: &str = "success";
pub const OBJECT_ID: &str = "object_id";
pub const CATEGORY_ID: &str = "category_id";
pub const RANDOMIZED_PARAMETERS: &str = "randomized_parameters";
pub const DEPTH: &str = "depth";

/// Columns the writer fills itself (the same value in every row of an export).
pub const TRAJECTORY_CONSTANT_COLUMNS: [&str; 4] = [RUN_ID, PHASE, CHECKPOINT, ITERATION];

/// One row per env step, rows ordered by `t`, then `env`:
///
/// | column | type | |
/// |---|---|---|
/// | run_id, phase, checkpoint | utf8 | |
/// | iteration | int64 | the checkpoint manifest's iteration |
/// | env, t, episode | int32 | env index, step since the rollout began, episodes the env finished before |
/// | observation, action | list<float32> | what the policy saw at t, what it did |
/// | reward | float32 | of that step |
/// | done, success | bool | the step ended the episode / the state it reached is a success |
/// | object_id, category_id | int32, nullable | the episode's object (null: the task has none) |
/// | randomized_parameters | list<float32> | the episode's physical parameters (names in the schema metadata) |
/// | depth | list<float32> | with `depth`: both wrist depth images (2, D, D) at t, row-major |
pub fn trajectory_schema(depth: bool) -> SchemaRef {
    let mut fields = vec![
        Field::new(RUN_ID, DataType::Utf8, false),
        Field::new(PHASE, DataType::Utf8, false),
        Field::new(CHECKPOINT, DataType::Utf8, false),
        Field::new(ITERATION, DataType::Int64, false),
        Field::new(ENV, DataType::Int32, false),
        Field::new(T, DataType::Int32, false),
        Field::new(EPISODE, DataType::Int32, false),
        Field::new(OBSERVATION, f32_list(), false),
        Field::new(ACTION, f32_list(), false),
        Field::new(REWARD, DataType::Float32, false),
        Field::new(DONE, DataType::Boolean, false),
        Field::new(SUCCESS, DataType::Boolean, false),
        Field::new(OBJECT_ID, DataType::Int32, true),
        Field::new(CATEGORY_ID, DataType::Int32, true),
        Field::new(RANDOMIZED_PARAMETERS, f32_list(), false),
    ];
    if depth {
        fields.push(Field::new(DEPTH, f32_list(), false));
    }
    Arc::new(Schema::new(fields))
}

/// Schema-level metadata keys of the trajectory export (values are strings).
pub const META_TASK: &str = "bigrasp.task";
pub const META_RANDOMIZED_PARAMETERS: &str = "bigrasp.randomized_parameters";
pub const META_SEED: &str = "bigrasp.seed";
pub const META_RAND_BETA: &str = "bigrasp.rand_beta";
pub const META_DEPTH_SHAPE: &str = "bigrasp.depth_shape";

/// The trajectory schema with its metadata: the task, the comma-separated names of the
/// `randomized_parameters` entries, the reset seed, the randomisation ramp factor and the
/// depth images' shape.
pub fn with_metadata(schema: SchemaRef, metadata: HashMap<String, String>) -> SchemaRef {
    Arc::new(Schema::new_with_metadata(schema.fields().clone(), metadata))
}
