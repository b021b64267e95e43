//! The VLM preference teacher (report 5.2-5.3.3, FACTS section 6): RL-VLM-F's
//! two-stage query over any OpenAI-compatible chat-completions endpoint (OpenAI,
//! a local vLLM or Ollama server, other providers' compatible endpoints).
//!
//! Per query ([`bigrasp_teacher::Query`] with PNG bytes in `images`):
//!
//! 1. **Stage 1** sends one user message: the template's text, image 1 (the first
//!    segment, sigma^0) as a `data:image/png;base64,...` URL, text, image 2, then
//!    the question with the task description. The model answers freely.
//! 2. **Stage 2** sends one text-only user message that starts with the stage-1
//!    question and the model's stage-1 answer, and asks for exactly one label:
//!    0 (image 1 better), 1 (image 2 better) or -1 (no difference).
//! 3. The stage-2 text is parsed ([`parse_answer`], rules in [`parse`]): 0 gives
//!    [`Label::First`](bigrasp_teacher::Label), 1 `Second`, -1 `Skip` (RL-VLM-F drops
//!    the pair; counted as `no_preference`), an unparseable answer `Skip` too
//!    (counted as `unparsed`).
//!
//! Temperature 0 by default. Prompts come from a TOML file ([`PromptTemplates`],
//! default `pipelines/prompts/rl_vlm_f.toml`). Requests run concurrently under a
//! semaphore, each with a timeout, retried with jittered exponential backoff on
//! timeouts, connection errors, 429 and 5xx (Retry-After honoured). Caps on API
//! queries and tokens per run turn the remaining queries into `Skip` records with
//! a reason. A content-addressed cache on disk ([`cache`]) answers repeated
//! queries for free. [`VlmStats`] counts everything; [`QueryDetail`] describes each
//! query.
//!
//! ```no_run
//! use std::path::Path;
//! use bigrasp_teacher::{Query, Teacher};
//! use bigrasp_vlm::{VlmTeacher, VlmTeacherConfig};
//!
//! # async fn run(queries: Vec<Query>) -> Result<(), Box<dyn std::error::Error>> {
//! // A pipeline's [vlm_teacher] section; the key is read from $OPENAI_API_KEY.
//! let config: VlmTeacherConfig = toml::from_str(r#"model = "gpt-4.1-mini""#)?;
//! config.validate()?;
//! let mut teacher = VlmTeacher::new(&config, Path::new("."))?;
//! let handle = teacher.handle(); // stays usable once the teacher is boxed
//! handle.add_hint(queries[0].query_id, "box 3 cm left of the target"); // if privileged_hint
//! let records = teacher.label(&queries).await?; // one record per query, in order
//! let details = handle.take_details(); // latency, tokens, cache hit, attempts, outcome
//! let stats = handle.stats();
//! # Ok(()) }
//! ```
//!
//! # Retry policy
//!
//! A stage call is retried, up to `max_retries` times, after a timeout
//! (`request_timeout_s` over the whole request), a connection error (refused,
//! reset, closed without an answer, a body shorter than its Content-Length), HTTP
//! 429 or any 5xx. Retry `n` (1, 2, ...) waits `d = min(backoff_max_s,
//! backoff_initial_s * 2^(n-1))` jittered uniformly to `[d/2, d]`, or the server's
//! `Retry-After` (delay-seconds, decimals accepted, or an HTTP-date;
//! `retry-after-ms` first) when that is longer, never more than `backoff_max_s`.
//! Other statuses (400, 401, 404, ...) and 2xx bodies that are not a chat
//! completion are not retried. A stage that fails for good ends the query: Skip,
//! outcome `failed`, with the reason. Each failed attempt is counted by class in
//! [`VlmStats`].
//!
//! The API key is read from the environment variable that `api_key_env` names. It
//! is never stored in the config, the cache, a record, a detail, an error or a log
//! line, and every text that comes back from the server is scrubbed of it.
//!
//! Without the default `client` feature the crate is the config, the prompt
//! templates, the parser and the cache format only (no HTTP dependencies).

pub mod cache;
pub mod config;
pub mod parse;
pub mod prompt;
pub mod stats;

#[cfg(feature = "client")]
mod client;

pub use config::{ApiKey, ApiKeyError, VlmConfigError, VlmTeacherConfig};
pub use parse::{parse_answer, ParseRule, ParsedAnswer};
pub use prompt::{PromptTemplates, RenderedPrompts};
pub use stats::{QueryDetail, QueryOutcome, VlmStats};

#[cfg(feature = "client")]
pub use client::{VlmError, VlmHandle, VlmTeacher};
