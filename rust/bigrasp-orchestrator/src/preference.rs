//! Bi-GRASP's preference loop (report Algorithm 4): every `query_every` SAC iterations
//! the kernels draw M query pairs from the replay buffer, a teacher labels them, the
//! labels go back to the kernels, which train the reward ensemble and relabel the
//! whole buffer.
//!
//! The teacher runs on a tokio runtime. In synchronous mode (the report's) training
//! waits for each round's labels. In asynchronous mode the round is spawned and
//! training goes on; finished rounds are folded in after the next iteration, and a
//! round that falls due while one is still out is deferred, never stacked.
//! Every answer is appended to `preferences.arrow` (flushed) the moment the teacher
//! gives it, from the teacher's task, so a killed run keeps every label it paid for.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};

use bigrasp_config::PipelineConfig;
use bigrasp_store::StoreError;
use bigrasp_store::{Row, TableWriter, Value};
use bigrasp_teacher::scripted::{bpref_margin, ScriptedTeacher};
use bigrasp_teacher::{Label, LabelRecord, Query, Teacher, TeacherError};
use bigrasp_vlm::{QueryDetail, QueryOutcome, VlmHandle, VlmTeacher};
use serde::{Deserialize, Serialize};
use tokio::runtime::Runtime;
use tokio::task::JoinHandle;

use crate::{KernelError, KernelOutput, KernelValue, OrchestratorError, Trainer};

type RoundResult = (Box<dyn Teacher>, Vec<Query>, Result<Vec<LabelRecord>, TeacherError>, RoundLog);

/// The loop's counters and the teacher's state, saved with every base checkpoint.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PreferenceState {
    pub next_query_id: u64,
    pub queries_total: u64,
    pub labels_total: u64,
    /// Preferences that agree with ground truth, of `judged` that could.
    pub agreeing: u64,
    pub judged: u64,
    pub rounds_deferred: u64,
    /// The last reward-model update's metrics. Non-finite ones (e.g. the diagnostics of
    /// a fit with no bad step, NaN) are saved as JSON null and read back as NaN.
    #[serde(with = "nan_as_null")]
    pub last_reward: Vec<(String, f64)>,
    /// [`Teacher::save_state`].
    pub teacher: Vec<u64>,
}

/// `Vec<(String, f64)>` with non-finite <-> null: serde_json writes NaN and inf as null
/// and then cannot read null back as an f64, which made such a checkpoint unresumable.
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(values: &[(String, f64)], s: S) -> Result<S::Ok, S::Error> {
        let v: Vec<(&str, Option<f64>)> =
            values.iter().map(|(k, x)| (k.as_str(), x.is_finite().then_some(*x))).collect();
        v.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<(String, f64)>, D::Error> {
        let v: Vec<(String, Option<f64>)> = Vec::deserialize(d)?;
        Ok(v.into_iter().map(|(k, x)| (k, x.unwrap_or(f64::NAN))).collect())
    }
}

impl PreferenceState {
    /// The teacher's agreement with ground truth so far (NaN before any preference).
    pub fn teacher_accuracy(&self) -> f64 {
        if self.judged > 0 {
            self.agreeing as f64 / self.judged as f64
        } else {
            f64::NAN
        }
    }
}

/// What the teacher's task learned while storing one round's answers.
#[derive(Default)]
struct RoundLog {
    /// Queries sent to the teacher (the others were answered before a resume).
    asked: usize,
    /// VLM answers whose query failed (HTTP, parse of the response, caps).
    failed: usize,
    first_failure: Option<String>,
    store_error: Option<StoreError>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic in the teacher's task must not hide the rows it already wrote.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The metrics columns the loop adds to every base-phase row (always all of them,
/// so the Arrow schema stays fixed; NaN where nothing is known yet).
pub const COLUMNS: [&str; 9] = [
    "queries_total",
    "labels_total",
    "teacher_accuracy",
    "rounds_deferred",
    "labels_pending",
    "reward_loss",
    "reward_accuracy",
    "reward_epochs_run",
    "labelled_pairs",
];

/// The kernels discard a reward-model fit that went non-finite (keeping the previous
/// model); say so, with where it broke, since the run goes on with a stale reward.
fn warn_if_discarded(metrics: &[(String, f64)]) {
    if metrics.iter().any(|(k, v)| k == "reward_update_finite" && *v == 0.0) {
        let details = metrics
            .iter()
            .filter(|(k, _)| k.starts_with("reward_bad") || k.ends_with("absmax") || k == "reward_grad_norm_max")
            .map(|(k, v)| format!("{k}={v}"))
            .collect::<Vec<_>>()
            .join(" ");
        tracing::warn!(
            "the reward-model fit went non-finite and was discarded (the previous model is kept): {details}"
        );
    }
}

/// Per-iteration columns of a VLM teacher's counters (only in VLM runs).
pub const VLM_COLUMNS: [&str; 9] = [
    "vlm_requests",
    "vlm_retries",
    "vlm_cache_hits",
    "vlm_unparsed",
    "vlm_no_preference",
    "vlm_failed",
    "vlm_tokens",
    "vlm_cost_usd",
    "vlm_latency_ms_mean",
];

pub struct PreferenceLoop {
    teacher: Option<Box<dyn Teacher>>,
    /// The VLM teacher's counters and per-query details (None: a scripted teacher).
    vlm: Option<VlmHandle>,
    /// Side of the query images, when the teacher looks at them.
    image_size: Option<u32>,
    /// Append simulator facts to each VLM prompt (report 6.2).
    privileged_hint: bool,
    runtime: Runtime,
    pending: Option<JoinHandle<RoundResult>>,
    /// Shared with the teacher's task, which appends each answer as it arrives.
    store: Arc<Mutex<TableWriter>>,
    task: String,
    query_every: u64,
    per_round: u32,
    max_queries: u32,
    asynchronous: bool,
    counts: PreferenceState,
    /// Answers stored after the checkpoint a run resumed from, by query id: when the
    /// resumed run asks the same pair again it gets the stored answer, not a new bill.
    prepaid: HashMap<u64, (Row, LabelRecord)>,
}

fn teacher_error(e: TeacherError) -> OrchestratorError {
    OrchestratorError::Teacher(format!("teacher failed: {e}"))
}

fn values(out: &KernelOutput, name: &str) -> Result<Vec<f64>, KernelError> {
    match out.iter().find(|(k, _)| k == name).map(|(_, v)| v) {
        Some(KernelValue::PerEnv(xs)) => Ok(xs.clone()),
        Some(KernelValue::F64(x)) => Ok(vec![*x]),
        Some(KernelValue::I64(x)) => Ok(vec![*x as f64]),
        _ => Err(KernelError::new(format!("sample_queries returned no `{name}`"))),
    }
}

fn scalar(out: &KernelOutput, name: &str) -> Result<f64, KernelError> {
    values(out, name)?.first().copied().ok_or_else(|| KernelError::new(format!("`{name}` is empty")))
}

/// The kernels' query arrays -> teacher queries with fresh ids.
fn queries_from(out: &KernelOutput, first_id: u64, task: &str) -> Result<Vec<Query>, KernelError> {
    let first = values(out, "first_index")?;
    let second = values(out, "second_index")?;
    let first_rewards = values(out, "first_rewards")?;
    let second_rewards = values(out, "second_rewards")?;
    let len = scalar(out, "segment_length")? as usize;
    if len == 0
        || second.len() != first.len()
        || first_rewards.len() != first.len() * len
        || second_rewards.len() != first_rewards.len()
    {
        return Err(KernelError::new(format!(
            "sample_queries returned inconsistent shapes: {} / {} pairs, {} / {} rewards for segments of {len}",
            first.len(),
            second.len(),
            first_rewards.len(),
            second_rewards.len()
        )));
    }
    let seg = |xs: &[f64], i: usize| xs[i * len..(i + 1) * len].iter().map(|&r| r as f32).collect::<Vec<f32>>();
    Ok((0..first.len())
        .map(|i| {
            Query::new(
                first_id + i as u64,
                first[i] as u64,
                second[i] as u64,
                seg(&first_rewards, i),
                seg(&second_rewards, i),
                task,
            )
        })
        .collect())
}

/// The privileged hint of each pair from the kernels' `first_facts` / `second_facts`
/// (per shown state: object height above the table and distance to the goal, m).
fn hints_from(out: &KernelOutput) -> Result<Vec<String>, KernelError> {
    let (a, b) = (values(out, "first_facts")?, values(out, "second_facts")?);
    if a.len() != b.len() || a.len() % 2 != 0 {
        return Err(KernelError::new(format!("sample_queries returned {} / {} facts", a.len(), b.len())));
    }
    let state = |f: &[f64]| format!("object centre {:.3} m above the table, {:.3} m from the goal", f[0], f[1]);
    Ok(a.chunks(2)
        .zip(b.chunks(2))
        .map(|(fa, fb)| format!("in Image 1 the {}; in Image 2 the {}.", state(fa), state(fb)))
        .collect())
}

/// The learner's target for a label: 0 (first preferred), 1 (second), 0.5 (equal); None: dropped.
fn target(label: Label) -> Option<f64> {
    match label {
        Label::First => Some(0.0),
        Label::Second => Some(1.0),
        Label::Equal => Some(0.5),
        Label::Skip => None,
    }
}

impl PreferenceLoop {
    /// `resume`: the state of the checkpoint a run goes on from; `preferences.arrow`
    /// keeps the answers to its queries and hands the later ones to `prepaid`.
    pub fn new(
        cfg: &PipelineConfig,
        preferences: PathBuf,
        task_description: String,
        resume: Option<PreferenceState>,
    ) -> Result<Self, OrchestratorError> {
        let (mut teacher, vlm, image_size): (Box<dyn Teacher>, _, _) = match cfg.preference.teacher {
            bigrasp_config::TeacherKind::Scripted => (
                Box::new(
                    ScriptedTeacher::new(&cfg.scripted_teacher)
                        .map_err(|e| OrchestratorError::Invalid(format!("[scripted_teacher]: {e}")))?,
                ),
                None,
                None,
            ),
            bigrasp_config::TeacherKind::Vlm => {
                let teacher = new_vlm_teacher(cfg)?;
                let handle = teacher.handle();
                (Box::new(teacher), Some(handle), Some(cfg.preference.image_size))
            }
        };
        let (store, counts, prepaid) = match resume {
            None => (TableWriter::create(preferences), PreferenceState::default(), HashMap::new()),
            Some(counts) => {
                let asked_before = |row: &Row| query_id(row).is_some_and(|id| id < counts.next_query_id);
                let (store, later) = TableWriter::reopen(preferences, asked_before)?;
                // Only a paying teacher's answers are reused: the scripted teacher, its
                // random stream restored, answers a repeated query exactly as before.
                let prepaid = if vlm.is_some() {
                    later
                        .into_iter()
                        .filter_map(|row| Some((query_id(&row)?, (record_from_row(&row)?, row))))
                        .map(|(id, (rec, row))| (id, (row, rec)))
                        .collect()
                } else {
                    HashMap::new()
                };
                if !counts.teacher.is_empty() {
                    teacher.load_state(&counts.teacher).map_err(teacher_error)?;
                }
                (store, counts, prepaid)
            }
        };
        // Two workers: labelling (HTTP for the VLM teacher) progresses while Python trains.
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("bigrasp-teacher")
            .enable_all()
            .build()
            .map_err(|e| OrchestratorError::Invalid(format!("cannot start the teacher runtime: {e}")))?;
        Ok(Self {
            teacher: Some(teacher),
            vlm,
            image_size,
            privileged_hint: cfg.vlm_teacher.privileged_hint,
            runtime,
            pending: None,
            store: Arc::new(Mutex::new(store)),
            task: task_description,
            query_every: u64::from(cfg.preference.query_every),
            per_round: cfg.preference.queries_per_round,
            max_queries: cfg.preference.max_queries,
            asynchronous: cfg.preference.asynchronous,
            counts,
            prepaid,
        })
    }

    /// Fold in a round still out and return the state to checkpoint.
    pub fn settle(&mut self, trainer: &mut dyn Trainer) -> Result<PreferenceState, OrchestratorError> {
        if self.pending.is_some() {
            self.collect_pending(trainer)?;
        }
        let mut state = self.counts.clone();
        state.teacher = self.teacher.as_ref().map(|t| t.save_state()).unwrap_or_default();
        Ok(state)
    }

    /// The first round, right after pretraining (PEBBLE: fit the reward on uniform
    /// queries, relabel, then train the policy on it); always synchronous.
    pub fn initial_round(&mut self, trainer: &mut dyn Trainer) -> Result<(), OrchestratorError> {
        if let Some(handle) = self.start_round(trainer)? {
            let result = self
                .runtime
                .block_on(handle)
                .map_err(|e| OrchestratorError::Teacher(format!("teacher task panicked: {e}")))?;
            self.fold_in(trainer, result)?;
        }
        Ok(())
    }

    /// After base iteration `iteration`: fold in finished labels, start a round when due.
    /// Returns the loop's metrics columns for this iteration's row.
    pub fn after_iteration(
        &mut self,
        trainer: &mut dyn Trainer,
        iteration: u64,
    ) -> Result<Vec<(String, Value)>, OrchestratorError> {
        if self.pending.as_ref().is_some_and(|h| h.is_finished()) {
            self.collect_pending(trainer)?;
        }
        if iteration.is_multiple_of(self.query_every) {
            if self.pending.is_some() {
                self.counts.rounds_deferred += 1;
            } else if let Some(handle) = self.start_round(trainer)? {
                if self.asynchronous {
                    self.pending = Some(handle);
                } else {
                    let result = self
                        .runtime
                        .block_on(handle)
                        .map_err(|e| OrchestratorError::Teacher(format!("teacher task panicked: {e}")))?;
                    self.fold_in(trainer, result)?;
                }
            }
        }
        Ok(self.columns())
    }

    /// Wait for a round still out (end of the phase, or before a checkpoint).
    pub fn finish(&mut self, trainer: &mut dyn Trainer) -> Result<(), OrchestratorError> {
        if self.pending.is_some() {
            self.collect_pending(trainer)?;
        }
        lock(&self.store).finish()?;
        Ok(())
    }

    fn collect_pending(&mut self, trainer: &mut dyn Trainer) -> Result<(), OrchestratorError> {
        let handle = self.pending.take().expect("caller checked");
        let result = self
            .runtime
            .block_on(handle)
            .map_err(|e| OrchestratorError::Teacher(format!("teacher task panicked: {e}")))?;
        self.fold_in(trainer, result)
    }

    /// Sample queries and spawn the teacher on them; None once the query cap is spent.
    fn start_round(&mut self, trainer: &mut dyn Trainer) -> Result<Option<JoinHandle<RoundResult>>, OrchestratorError> {
        let left = u64::from(self.max_queries).saturating_sub(self.counts.queries_total);
        let count = left.min(u64::from(self.per_round)) as u32;
        if count == 0 {
            return Ok(None);
        }
        let out = trainer.sample_queries(count)?;
        let mut queries = queries_from(&out, self.counts.next_query_id, &self.task)?;
        if let Some(size) = self.image_size {
            let images = trainer.query_images(size, size)?;
            if images.len() != queries.len() {
                return Err(OrchestratorError::Invalid(format!(
                    "query_images gave {} pairs for {} queries",
                    images.len(),
                    queries.len()
                )));
            }
            queries = queries.into_iter().zip(images).map(|(q, (a, b))| q.with_images(a, b)).collect();
        }
        // Answers stored before a resume, for the same pair under the same id, are reused.
        let mut reused = Vec::new();
        for q in &queries {
            let same_pair =
                |(_, r): &(Row, LabelRecord)| r.first_index == q.first_index && r.second_index == q.second_index;
            if let Some((row, record)) = self.prepaid.remove(&q.query_id).filter(same_pair) {
                lock(&self.store).append(&row)?;
                reused.push(record);
            }
        }
        let ask: Vec<Query> =
            queries.iter().filter(|q| !reused.iter().any(|r| r.query_id == q.query_id)).cloned().collect();
        if let (true, Some(vlm)) = (self.privileged_hint, &self.vlm) {
            for (query, hint) in queries.iter().zip(hints_from(&out)?) {
                if ask.iter().any(|a| a.query_id == query.query_id) {
                    vlm.add_hint(query.query_id, hint);
                }
            }
        }
        self.counts.next_query_id += queries.len() as u64;
        self.counts.queries_total += queries.len() as u64;
        let mut teacher = self.teacher.take().expect("one round at a time");
        let episode_return = scalar(&out, "recent_episode_return")?;
        let episode_length = scalar(&out, "episode_length")? as usize;
        let segment_length = queries.first().map_or(1, |q| q.segment_len());
        if let Some(margin) = bpref_margin(&[episode_return], segment_length, episode_length).filter(|m| m.is_finite())
        {
            teacher.set_margin(margin).map_err(teacher_error)?;
        }
        let (store, vlm) = (Arc::clone(&self.store), self.vlm.clone());
        Ok(Some(self.runtime.spawn(async move {
            let log = Mutex::new(RoundLog { asked: ask.len(), ..RoundLog::default() });
            let on_answer = |r: &LabelRecord| {
                let detail = vlm.as_ref().and_then(|v| v.take_detail(r.query_id));
                let mut log = lock(&log);
                if let Some(d) = detail.as_ref().filter(|d| d.outcome == QueryOutcome::Failed) {
                    log.failed += 1;
                    log.first_failure = log.first_failure.take().or_else(|| d.reason.clone());
                }
                let Some(q) = ask.iter().find(|q| q.query_id == r.query_id) else { return };
                if log.store_error.is_none() {
                    log.store_error = lock(&store).append(&record_row(r, q, detail.as_ref())).err();
                }
            };
            let result = if ask.is_empty() { Ok(Vec::new()) } else { teacher.label_streaming(&ask, &on_answer).await };
            // In the queries' order, the reused answers in their places.
            let result = result.map(|asked| {
                let mut all: Vec<LabelRecord> = asked.into_iter().chain(reused).collect();
                all.sort_by_key(|r| queries.iter().position(|q| q.query_id == r.query_id));
                all
            });
            let log = log.into_inner().unwrap_or_else(|e| e.into_inner());
            (teacher, queries, result, log)
        })))
    }

    /// Count a round's stored records, hand its labels to the kernels, train the reward model.
    fn fold_in(
        &mut self,
        trainer: &mut dyn Trainer,
        (teacher, queries, result, log): RoundResult,
    ) -> Result<(), OrchestratorError> {
        self.teacher = Some(teacher);
        if let Some(e) = log.store_error {
            return Err(e.into());
        }
        let records = result.map_err(teacher_error)?;
        if records.len() != queries.len() {
            return Err(OrchestratorError::Teacher(format!(
                "teacher answered {} of {} queries",
                records.len(),
                queries.len()
            )));
        }
        if self.vlm.is_some() && log.asked > 0 && log.failed == log.asked {
            let reason = log.first_failure.unwrap_or_else(|| "no reason given".into());
            return Err(OrchestratorError::Teacher(format!(
                "the VLM teacher failed on all {} queries of this round (check [vlm_teacher] and the endpoint, \
                 e.g. with `bigrasp-pipeline vlm-check`): {reason}",
                log.asked
            )));
        }
        let (mut first, mut second, mut labels) = (Vec::new(), Vec::new(), Vec::new());
        for r in &records {
            if let Some(agrees) = r.agrees {
                self.counts.judged += 1;
                self.counts.agreeing += u64::from(agrees);
            }
            if let Some(t) = target(r.label) {
                first.push(r.first_index as i64);
                second.push(r.second_index as i64);
                labels.push(t);
            }
        }
        self.counts.labels_total += labels.len() as u64;
        if !labels.is_empty() {
            trainer.add_preferences(&first, &second, &labels)?;
            let out = trainer.train_reward()?;
            self.counts.last_reward =
                out.iter().filter_map(|(k, v)| Some((k.clone(), crate::scalar(v).as_f64()?))).collect();
            warn_if_discarded(&self.counts.last_reward);
        }
        Ok(())
    }

    fn columns(&self) -> Vec<(String, Value)> {
        let reward = |name: &str| self.counts.last_reward.iter().find(|(k, _)| k == name).map_or(f64::NAN, |(_, v)| *v);
        let mut columns = vec![
            ("queries_total".into(), Value::I64(self.counts.queries_total as i64)),
            ("labels_total".into(), Value::I64(self.counts.labels_total as i64)),
            ("teacher_accuracy".into(), Value::F64(self.teacher_accuracy())),
            ("rounds_deferred".into(), Value::I64(self.counts.rounds_deferred as i64)),
            ("labels_pending".into(), Value::Bool(self.pending.is_some())),
            ("reward_loss".into(), Value::F64(reward("reward_loss"))),
            ("reward_accuracy".into(), Value::F64(reward("reward_accuracy"))),
            ("reward_epochs_run".into(), Value::F64(reward("reward_epochs_run"))),
            ("labelled_pairs".into(), Value::F64(reward("labelled_pairs"))),
        ];
        if let Some(vlm) = &self.vlm {
            let s = vlm.stats();
            let counts = [
                s.requests,
                s.retries,
                s.cache_hits,
                s.unparsed,
                s.no_preference,
                s.failed,
                s.prompt_tokens + s.completion_tokens,
            ];
            columns.extend(VLM_COLUMNS.iter().zip(counts).map(|(k, v)| (k.to_string(), Value::I64(v as i64))));
            columns.push((VLM_COLUMNS[7].into(), Value::F64(s.cost_usd)));
            columns.push((VLM_COLUMNS[8].into(), Value::F64(s.latency_ms_mean)));
        }
        columns
    }

    /// The VLM teacher's counters (None for a scripted teacher).
    pub fn vlm_stats(&self) -> Option<bigrasp_vlm::VlmStats> {
        self.vlm.as_ref().map(VlmHandle::stats)
    }

    /// The teacher's agreement with ground truth so far (NaN before any preference).
    pub fn teacher_accuracy(&self) -> f64 {
        self.counts.teacher_accuracy()
    }

    pub fn queries_total(&self) -> u64 {
        self.counts.queries_total
    }
}

/// The VLM teacher of `[vlm_teacher]`; relative paths resolve against the working directory.
pub fn new_vlm_teacher(cfg: &PipelineConfig) -> Result<VlmTeacher, OrchestratorError> {
    let cwd = std::env::current_dir().map_err(|e| OrchestratorError::Invalid(format!("no working directory: {e}")))?;
    VlmTeacher::new(&cfg.vlm_teacher, &cwd).map_err(|e| OrchestratorError::Invalid(format!("[vlm_teacher]: {e}")))
}

fn outcome_name(o: QueryOutcome) -> &'static str {
    match o {
        QueryOutcome::Preference => "preference",
        QueryOutcome::NoPreference => "no_preference",
        QueryOutcome::Unparsed => "unparsed",
        QueryOutcome::Failed => "failed",
        QueryOutcome::BudgetExhausted => "budget_exhausted",
        QueryOutcome::NoImages => "no_images",
    }
}

/// One `preferences.arrow` row: the record, both images (empty for a scripted teacher)
/// and the VLM's per-query details (defaults for a scripted teacher).
fn query_id(row: &Row) -> Option<u64> {
    row.iter().find(|(k, _)| k == "query_id").and_then(|(_, v)| {
        if let Value::I64(i) = v {
            u64::try_from(*i).ok()
        } else {
            None
        }
    })
}

/// The label record a stored row ([`record_row`]) was written from.
fn record_from_row(row: &Row) -> Option<LabelRecord> {
    let get = |name: &str| row.iter().find(|(k, _)| k == name).map(|(_, v)| v);
    let int = |name: &str| if let Some(Value::I64(i)) = get(name) { Some(*i) } else { None };
    let float = |name: &str| if let Some(Value::F64(x)) = get(name) { Some(*x) } else { None };
    let text = |name: &str| if let Some(Value::Str(t)) = get(name) { Some(t.clone()) } else { None };
    let label = |i: i64| match i {
        0 => Some(Label::First),
        1 => Some(Label::Second),
        -1 => Some(Label::Skip),
        _ => None,
    };
    let kind = text("label_kind")?;
    let stored = if kind == "equal" { Label::Equal } else { label(int("label")?)? };
    let ground_truth = match int("ground_truth")? {
        0 => Label::First,
        1 => Label::Second,
        _ => Label::Equal,
    };
    let raw = |name: &str| text(name).filter(|t| !t.is_empty());
    Some(LabelRecord {
        query_id: u64::try_from(int("query_id")?).ok()?,
        first_index: u64::try_from(int("first_index")?).ok()?,
        second_index: u64::try_from(int("second_index")?).ok()?,
        first_return: float("first_return")?,
        second_return: float("second_return")?,
        label: stored,
        teacher: text("teacher")?,
        ground_truth,
        agrees: match int("agrees")? {
            1 => Some(true),
            0 => Some(false),
            _ => None,
        },
        raw_stage1: raw("raw_stage1"),
        raw_stage2: raw("raw_stage2"),
    })
}

fn record_row(r: &LabelRecord, q: &Query, detail: Option<&QueryDetail>) -> Vec<(String, Value)> {
    let label = match r.label {
        Label::First => "first",
        Label::Second => "second",
        Label::Equal => "equal",
        Label::Skip => "skip",
    };
    vec![
        ("query_id".into(), Value::I64(r.query_id as i64)),
        ("first_index".into(), Value::I64(r.first_index as i64)),
        ("second_index".into(), Value::I64(r.second_index as i64)),
        ("first_return".into(), Value::F64(r.first_return)),
        ("second_return".into(), Value::F64(r.second_return)),
        ("label".into(), Value::I64(i64::from(r.label.as_i8()))),
        ("label_kind".into(), Value::Str(label.into())),
        ("teacher".into(), Value::Str(r.teacher.clone())),
        ("ground_truth".into(), Value::I64(i64::from(r.ground_truth.as_i8()))),
        // -1: no verdict (skip, equal, or tied returns).
        ("agrees".into(), Value::I64(r.agrees.map_or(-1, i64::from))),
        ("raw_stage1".into(), Value::Str(r.raw_stage1.clone().unwrap_or_default())),
        ("raw_stage2".into(), Value::Str(r.raw_stage2.clone().unwrap_or_default())),
        ("first_image".into(), Value::Bytes(q.images.as_ref().map(|i| i.first.clone()).unwrap_or_default())),
        ("second_image".into(), Value::Bytes(q.images.as_ref().map(|i| i.second.clone()).unwrap_or_default())),
        ("outcome".into(), Value::Str(detail.map_or("scripted", |d| outcome_name(d.outcome)).into())),
        ("reason".into(), Value::Str(detail.and_then(|d| d.reason.clone()).unwrap_or_default())),
        ("latency_ms".into(), Value::I64(detail.map_or(0, |d| d.latency_ms as i64))),
        ("attempts".into(), Value::I64(detail.map_or(0, |d| i64::from(d.attempts)))),
        ("cache_hit".into(), Value::Bool(detail.is_some_and(|d| d.cache_hit))),
        ("tokens".into(), Value::I64(detail.map_or(0, |d| (d.prompt_tokens + d.completion_tokens) as i64))),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn out(pairs: &[(&str, KernelValue)]) -> KernelOutput {
        pairs.iter().map(|(k, v)| (k.to_string(), v.clone())).collect()
    }

    #[test]
    fn saved_state_with_non_finite_reward_metrics_reads_back() {
        let state = PreferenceState {
            labels_total: 350,
            last_reward: vec![
                ("reward_loss".into(), 0.61),
                ("reward_bad_loss".into(), f64::NAN),
                ("absmax".into(), f64::INFINITY),
            ],
            ..Default::default()
        };
        let json = serde_json::to_string(&state).unwrap();
        assert!(json.contains(r#"["reward_bad_loss",null]"#), "{json}");
        let back: PreferenceState = serde_json::from_str(&json).unwrap();
        assert_eq!(back.labels_total, 350);
        assert_eq!(back.last_reward[0], ("reward_loss".to_string(), 0.61));
        assert!(back.last_reward[1].1.is_nan() && back.last_reward[2].1.is_nan());
        // A checkpoint manifest written before this fix (null in place of NaN) resumes too.
        let old = r#"{"next_query_id":0,"queries_total":0,"labels_total":0,"agreeing":0,"judged":0,
            "rounds_deferred":0,"last_reward":[["reward_bad_step",-1.0],["reward_bad_loss",null]],"teacher":[]}"#;
        let back: PreferenceState = serde_json::from_str(old).unwrap();
        assert_eq!(back.last_reward[0].1, -1.0);
        assert!(back.last_reward[1].1.is_nan());
    }

    #[test]
    fn queries_are_cut_into_segments_with_fresh_ids() {
        let o = out(&[
            ("first_index", KernelValue::PerEnv(vec![3.0, 7.0])),
            ("second_index", KernelValue::PerEnv(vec![4.0, 9.0])),
            ("first_rewards", KernelValue::PerEnv(vec![1.0, 2.0, 3.0, 4.0])),
            ("second_rewards", KernelValue::PerEnv(vec![0.5, 0.5, 9.0, 9.0])),
            ("segment_length", KernelValue::I64(2)),
        ]);
        let q = queries_from(&o, 10, "lift").unwrap();
        assert_eq!(q.len(), 2);
        assert_eq!((q[1].query_id, q[1].first_index, q[1].second_index), (11, 7, 9));
        assert_eq!(q[1].first_rewards, vec![3.0, 4.0]);
        assert_eq!(q[0].second_rewards, vec![0.5, 0.5]);
        let bad = out(&[
            ("first_index", KernelValue::PerEnv(vec![3.0])),
            ("second_index", KernelValue::PerEnv(vec![4.0])),
            ("first_rewards", KernelValue::PerEnv(vec![1.0])),
            ("second_rewards", KernelValue::PerEnv(vec![1.0])),
            ("segment_length", KernelValue::I64(2)),
        ]);
        assert!(queries_from(&bad, 0, "lift").unwrap_err().message.contains("inconsistent shapes"));
    }

    #[test]
    fn labels_map_to_learner_targets() {
        assert_eq!(target(Label::First), Some(0.0));
        assert_eq!(target(Label::Second), Some(1.0));
        assert_eq!(target(Label::Equal), Some(0.5));
        assert_eq!(target(Label::Skip), None);
    }
}
