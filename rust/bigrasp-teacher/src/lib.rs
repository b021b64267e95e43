//! Preference teachers for reward learning (report sections 5.1-5.3, FACTS section 6).
//!
//! A teacher receives [`Query`]s, each a pair of segments sampled from the agent's
//! rollouts, and answers one [`LabelRecord`] per query with a [`Label`]: the first
//! segment preferred (0), the second (1), no preference (-1, [`Label::Equal`]) or no
//! answer at all (-1 too, [`Label::Skip`]; the learner drops it). The records keep the
//! ground-truth returns, so a teacher's accuracy can be measured whatever it is.
//!
//! Two teachers are planned: [`ScriptedTeacher`] here, BPref's noisy scripted teacher
//! over the ground-truth rewards, and a VLM teacher (RL-VLM-F's two-stage query over
//! the segments' images, HTTP and async) in a later crate. Both sit behind the
//! object-safe, async [`Teacher`] trait.

use std::fmt;
use std::future::Future;
use std::pin::Pin;

use serde::{Deserialize, Serialize};

mod rng;
pub mod scripted;

pub use scripted::{
    bpref_margin, discounted_return, myopic_weights, NoiseModel, Preset, ScriptedTeacher, ScriptedTeacherConfig,
    TeacherConfigError,
};

/// A teacher's answer to one query.
///
/// `First` and `Second` are preferences; `Equal` says both segments are equally
/// good (BPref's scripted "equal" label, RL-VLM-F's "no difference"); `Skip` says the
/// query was not labelled at all (BPref's skip teacher; a VLM answer that could not
/// be parsed) and must be dropped. Equal and Skip both read -1 for the learner
/// ([`Label::as_i8`]); the record keeps them apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Label {
    First,
    Second,
    Equal,
    Skip,
}

impl Label {
    /// The learner's label: 0 first preferred, 1 second preferred, -1 otherwise.
    pub fn as_i8(self) -> i8 {
        match self {
            Label::First => 0,
            Label::Second => 1,
            Label::Equal | Label::Skip => -1,
        }
    }

    /// First or Second.
    pub fn is_preference(self) -> bool {
        matches!(self, Label::First | Label::Second)
    }

    /// The other preference; Equal and Skip stay as they are.
    pub fn flipped(self) -> Label {
        match self {
            Label::First => Label::Second,
            Label::Second => Label::First,
            other => other,
        }
    }

    /// The ground truth of a pair: the segment with the larger undiscounted return,
    /// `Equal` when the returns are exactly equal. Never `Skip`.
    pub fn ground_truth(first_return: f64, second_return: f64) -> Label {
        if first_return > second_return {
            Label::First
        } else if second_return > first_return {
            Label::Second
        } else {
            Label::Equal
        }
    }

    /// Whether this label agrees with `ground_truth` (see [`LabelRecord::agrees`]).
    pub fn agrees_with(self, ground_truth: Label) -> Option<bool> {
        if self.is_preference() && ground_truth.is_preference() {
            Some(self == ground_truth)
        } else {
            None
        }
    }
}

impl fmt::Display for Label {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Label::First => "first",
            Label::Second => "second",
            Label::Equal => "equal",
            Label::Skip => "skip",
        })
    }
}

/// The two segments' images, encoded (e.g. PNG), for the VLM teacher. RL-VLM-F's
/// segments are single frames, so one image per segment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct QueryImages {
    pub first: Vec<u8>,
    pub second: Vec<u8>,
}

/// One preference query: two segments of equal length L >= 1.
#[derive(Debug, Clone, PartialEq)]
pub struct Query {
    /// Unique id of the query (carried into the record).
    pub query_id: u64,
    /// Index of the first segment (sigma^0) in the caller's segment store.
    pub first_index: u64,
    /// Index of the second segment (sigma^1).
    pub second_index: u64,
    /// Ground-truth per-step rewards of the first segment, oldest step first.
    pub first_rewards: Vec<f32>,
    /// Ground-truth per-step rewards of the second segment, same length.
    pub second_rewards: Vec<f32>,
    /// Images of both segments, for teachers that look (the VLM teacher).
    pub images: Option<QueryImages>,
    /// The text description of the task goal.
    pub task: String,
}

impl Query {
    /// A query without images.
    pub fn new(
        query_id: u64,
        first_index: u64,
        second_index: u64,
        first_rewards: Vec<f32>,
        second_rewards: Vec<f32>,
        task: impl Into<String>,
    ) -> Self {
        Self { query_id, first_index, second_index, first_rewards, second_rewards, images: None, task: task.into() }
    }

    /// Attach both segments' encoded images.
    pub fn with_images(mut self, first: Vec<u8>, second: Vec<u8>) -> Self {
        self.images = Some(QueryImages { first, second });
        self
    }

    /// Segment length L.
    pub fn segment_len(&self) -> usize {
        self.first_rewards.len()
    }

    /// Undiscounted ground-truth return of the first segment (summed in f64).
    pub fn first_return(&self) -> f64 {
        self.first_rewards.iter().map(|&r| f64::from(r)).sum()
    }

    /// Undiscounted ground-truth return of the second segment (summed in f64).
    pub fn second_return(&self) -> f64 {
        self.second_rewards.iter().map(|&r| f64::from(r)).sum()
    }

    /// Both segments non-empty, of equal length, with finite rewards.
    pub fn validate(&self) -> Result<(), TeacherError> {
        let invalid = |reason: String| TeacherError::InvalidQuery { query_id: self.query_id, reason };
        if self.first_rewards.is_empty() || self.second_rewards.is_empty() {
            return Err(invalid("a segment has no reward steps (need L >= 1)".into()));
        }
        if self.first_rewards.len() != self.second_rewards.len() {
            return Err(invalid(format!(
                "segment lengths differ: {} and {}",
                self.first_rewards.len(),
                self.second_rewards.len()
            )));
        }
        let bad = |rs: &[f32]| rs.iter().position(|r| !r.is_finite());
        if let Some(t) = bad(&self.first_rewards) {
            return Err(invalid(format!("first segment reward at step {t} is not finite")));
        }
        if let Some(t) = bad(&self.second_rewards) {
            return Err(invalid(format!("second segment reward at step {t} is not finite")));
        }
        Ok(())
    }
}

/// A labelled query, as stored in the preference buffer and the run's records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelRecord {
    pub query_id: u64,
    pub first_index: u64,
    pub second_index: u64,
    /// Undiscounted ground-truth return (plain sum) of the first segment.
    pub first_return: f64,
    /// Undiscounted ground-truth return of the second segment.
    pub second_return: f64,
    /// The teacher's answer.
    pub label: Label,
    /// Which teacher answered, e.g. "scripted:mistake".
    pub teacher: String,
    /// [`Label::ground_truth`] of the two returns: First, Second or (tie) Equal.
    pub ground_truth: Label,
    /// `Some(label == ground_truth)` when both the label and the ground truth are
    /// preferences (First/Second). `None` when the label is Skip or Equal (the
    /// teacher stated no preference) or the returns tie (there is none to agree
    /// with; common with sparse rewards, where the rational teacher answers First).
    pub agrees: Option<bool>,
    /// Raw text of the VLM's first-stage answer (None for the scripted teacher).
    #[serde(default)]
    pub raw_stage1: Option<String>,
    /// Raw text of the VLM's second-stage answer, the one parsed into the label.
    #[serde(default)]
    pub raw_stage2: Option<String>,
}

impl LabelRecord {
    /// The record of `label` for `query`, returns and agreement filled in, no raw text.
    pub fn new(query: &Query, label: Label, teacher: impl Into<String>) -> Self {
        let first_return = query.first_return();
        let second_return = query.second_return();
        let ground_truth = Label::ground_truth(first_return, second_return);
        Self {
            query_id: query.query_id,
            first_index: query.first_index,
            second_index: query.second_index,
            first_return,
            second_return,
            label,
            teacher: teacher.into(),
            ground_truth,
            agrees: label.agrees_with(ground_truth),
            raw_stage1: None,
            raw_stage2: None,
        }
    }
}

/// Why a teacher could not label a batch.
#[derive(Debug, thiserror::Error)]
pub enum TeacherError {
    #[error("query {query_id}: {reason}")]
    InvalidQuery { query_id: u64, reason: String },
    #[error("teacher `{teacher}`: `{key}` > 0 needs a return margin; call set_margin before labelling")]
    MarginNotSet { teacher: String, key: &'static str },
    #[error("return margin {value} is not finite")]
    InvalidMargin { value: f64 },
    #[error(transparent)]
    Config(#[from] TeacherConfigError),
    /// A teacher's backend failed (the VLM teacher's HTTP calls, for instance).
    #[error("teacher `{teacher}`: {message}")]
    Backend { teacher: String, message: String },
}

/// The future a [`Teacher`] returns: boxed, `Send`, borrowing the teacher and queries.
pub type LabelFuture<'a> = Pin<Box<dyn Future<Output = Result<Vec<LabelRecord>, TeacherError>> + Send + 'a>>;

/// Something that labels preference queries.
///
/// Contract: `label` answers exactly one record per query, in the queries' order,
/// Skip records included; an `Err` means the whole batch failed.
///
/// The method returns a boxed future ([`LabelFuture`]) instead of being an
/// `async fn`: native `async fn` in traits is not object-safe, and the orchestrator
/// holds its teacher as a `Box<dyn Teacher>` chosen from the config. Writing the box
/// by hand gives what the `async-trait` crate would generate (and pins the `Send`
/// bound that `tokio::spawn` needs) without a proc-macro dependency. `Send` is a
/// supertrait so a `Box<dyn Teacher>` can move into a tokio task.
pub trait Teacher: Send {
    /// Name stored in every record, e.g. "scripted:oracle".
    fn name(&self) -> &str;

    /// The return scale that BPref's skip and equal thresholds are fractions of
    /// ([`bpref_margin`]); the orchestrator sets it before each labelling session.
    /// Teachers without such thresholds ignore it.
    fn set_margin(&mut self, margin: f64) -> Result<(), TeacherError> {
        let _ = margin;
        Ok(())
    }

    /// The teacher's own state (a random stream), saved with every checkpoint so a
    /// resumed run labels as the uninterrupted one would. Stateless teachers: empty.
    fn save_state(&self) -> Vec<u64> {
        Vec::new()
    }

    /// Restore what [`Teacher::save_state`] gave.
    fn load_state(&mut self, state: &[u64]) -> Result<(), TeacherError> {
        let _ = state;
        Ok(())
    }

    /// Label a batch of queries.
    fn label<'a>(&'a mut self, queries: &'a [Query]) -> LabelFuture<'a>;

    /// [`Teacher::label`], also handing each record to `on_answer` as soon as it is
    /// known (in any order), so a caller can store answers that cost money before the
    /// whole batch is done. The default calls it once the batch is labelled.
    fn label_streaming<'a>(&'a mut self, queries: &'a [Query], on_answer: &'a OnAnswer<'a>) -> LabelFuture<'a> {
        Box::pin(async move {
            let records = self.label(queries).await?;
            records.iter().for_each(on_answer);
            Ok(records)
        })
    }
}

/// The callback of [`Teacher::label_streaming`].
pub type OnAnswer<'a> = dyn Fn(&LabelRecord) + Send + Sync + 'a;
