//! The HTTP teacher: [`VlmTeacher`] and its shareable [`VlmHandle`].

use std::collections::HashMap;
use std::fmt;
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use base64::Engine as _;
use bigrasp_teacher::{Label, LabelFuture, LabelRecord, OnAnswer, Query, Teacher, TeacherError};
use reqwest::header::{HeaderMap, HeaderValue, AUTHORIZATION, CONTENT_TYPE};
use serde_json::{json, Value};
use tokio::sync::Semaphore;

use crate::cache::{cache_key, Cache, CacheEntry, KeyInput};
use crate::config::{ApiKey, ApiKeyError, VlmConfigError, VlmTeacherConfig};
use crate::parse::parse_answer;
use crate::prompt::{PromptTemplates, RenderedPrompts};
use crate::stats::{QueryDetail, QueryOutcome, StatsState, VlmStats};

const PNG_SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
/// Longest server text kept in a reason (error bodies can be large).
const MAX_REASON: usize = 300;

/// Why the teacher could not be built.
#[derive(Debug, thiserror::Error)]
pub enum VlmError {
    #[error("[vlm_teacher]: {0}")]
    Config(#[from] VlmConfigError),
    #[error("[vlm_teacher]: {0}")]
    ApiKey(#[from] ApiKeyError),
    #[error("[vlm_teacher]: cannot build the HTTP client: {0}")]
    Http(String),
}

/// Failure classes of one HTTP attempt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Class {
    Timeout,
    Connection,
    RateLimited,
    ServerError,
    ClientError,
    Malformed,
}

impl Class {
    fn retryable(self) -> bool {
        matches!(self, Class::Timeout | Class::Connection | Class::RateLimited | Class::ServerError)
    }

    fn name(self) -> &'static str {
        match self {
            Class::Timeout => "timeout",
            Class::Connection => "connection error",
            Class::RateLimited => "rate limited (429)",
            Class::ServerError => "server error (5xx)",
            Class::ClientError => "client error",
            Class::Malformed => "malformed response",
        }
    }
}

struct AttemptError {
    class: Class,
    retry_after: Option<Duration>,
    message: String,
}

struct Reply {
    content: String,
    prompt_tokens: u64,
    completion_tokens: u64,
}

#[derive(Clone, Copy)]
enum Stage {
    One,
    Two,
}

impl Stage {
    fn n(self) -> u8 {
        match self {
            Stage::One => 1,
            Stage::Two => 2,
        }
    }
}

struct Shared {
    config: VlmTeacherConfig,
    name: String,
    endpoint: String,
    generation: String,
    prompts: PromptTemplates,
    key: ApiKey,
    http: reqwest::Client,
    request_timeout: Duration,
    permits: Semaphore,
    cache: Option<Cache>,
    stats: Mutex<StatsState>,
    hints: Mutex<HashMap<u64, String>>,
    details: Mutex<Vec<QueryDetail>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic elsewhere must not take the teacher down with it.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn truncate(mut s: String, n: usize) -> String {
    if s.len() > n {
        let mut cut = n;
        while !s.is_char_boundary(cut) {
            cut -= 1;
        }
        s.truncate(cut);
        s.push_str("...");
    }
    s
}

/// The error and its sources, `: `-joined (reqwest's Display alone hides the cause).
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(c) = src {
        let t = c.to_string();
        if !s.contains(&t) {
            s.push_str(": ");
            s.push_str(&t);
        }
        src = c.source();
    }
    s
}

/// Days since 1970-01-01 of a proleptic Gregorian date.
fn days_from_civil(y: i64, m: u32, d: u32) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m as i64 + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d as i64 - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// An IMF-fixdate (`Sun, 06 Nov 1994 08:49:37 GMT`) as Unix seconds.
fn parse_http_date(s: &str) -> Option<i64> {
    let parts: Vec<&str> = s.split_whitespace().collect();
    let [_, day, month, year, time, "GMT"] = parts.as_slice() else {
        return None;
    };
    const MONTHS: [&str; 12] = ["Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec"];
    let m = MONTHS.iter().position(|x| x == month)? as u32 + 1;
    let d: u32 = day.parse().ok().filter(|d| (1..=31).contains(d))?;
    let y: i64 = year.parse().ok()?;
    let hms: Vec<i64> = time.split(':').map(|x| x.parse().ok()).collect::<Option<_>>()?;
    let [h, mi, sec] = hms.as_slice() else {
        return None;
    };
    Some(days_from_civil(y, m, d) * 86_400 + h * 3600 + mi * 60 + sec)
}

/// `retry-after-ms` (milliseconds), else `retry-after`: delay-seconds (decimals
/// accepted) or an HTTP-date.
fn retry_after(headers: &HeaderMap) -> Option<Duration> {
    let text = |name: &str| headers.get(name).and_then(|v| v.to_str().ok()).map(str::trim);
    if let Some(ms) = text("retry-after-ms").and_then(|v| v.parse::<f64>().ok()) {
        if ms.is_finite() && ms >= 0.0 {
            return Some(Duration::from_secs_f64(ms / 1000.0));
        }
    }
    let v = text("retry-after")?;
    if let Ok(s) = v.parse::<f64>() {
        return (s.is_finite() && s >= 0.0).then(|| Duration::from_secs_f64(s.min(1e9)));
    }
    let at = parse_http_date(v)?;
    let now = SystemTime::now().duration_since(UNIX_EPOCH).ok()?.as_secs() as i64;
    Some(Duration::from_secs(at.saturating_sub(now).max(0) as u64))
}

/// `choices[0].message.content` (a string, or an array of text parts) and `usage`.
fn parse_completion(body: &[u8]) -> Result<(String, Option<(u64, u64)>), String> {
    let v: Value = serde_json::from_slice(body).map_err(|e| format!("response body is not JSON: {e}"))?;
    let message = v
        .get("choices")
        .and_then(|c| c.get(0))
        .and_then(|c| c.get("message"))
        .ok_or_else(|| "response has no choices[0].message".to_string())?;
    let content = match message.get("content") {
        Some(Value::String(s)) => s.clone(),
        Some(Value::Array(parts)) => {
            parts.iter().filter_map(|p| p.get("text").and_then(Value::as_str)).collect::<Vec<_>>().join("")
        }
        _ => {
            let refusal = message.get("refusal").and_then(Value::as_str).unwrap_or("");
            return Err(format!("response has no choices[0].message.content (refusal: {refusal:?})"));
        }
    };
    let usage =
        v.get("usage").and_then(|u| Some((u.get("prompt_tokens")?.as_u64()?, u.get("completion_tokens")?.as_u64()?)));
    Ok((content, usage))
}

impl Shared {
    fn redact(&self, s: impl AsRef<str>) -> String {
        self.key.redact(s.as_ref())
    }

    fn cost(&self, prompt: u64, completion: u64) -> f64 {
        (prompt as f64 * self.config.prompt_price_per_mtok + completion as f64 * self.config.completion_price_per_mtok)
            / 1e6
    }

    /// Exponential backoff with equal jitter, at least Retry-After, at most backoff_max_s.
    fn backoff(&self, retry: u32, retry_after: Option<Duration>) -> Duration {
        let c = &self.config;
        let d = (c.backoff_initial_s * 2f64.powi(retry.saturating_sub(1).min(60) as i32)).min(c.backoff_max_s);
        let jittered = d * (0.5 + 0.5 * fastrand::f64());
        let wait = retry_after.map_or(jittered, |ra| ra.as_secs_f64().max(jittered));
        Duration::from_secs_f64(wait.min(c.backoff_max_s).max(0.0))
    }

    /// Reserve one API query under the caps; Err(reason) when a cap is reached.
    fn admit(&self) -> Result<(), String> {
        let mut st = lock(&self.stats);
        if let Some(reason) = &st.stats.budget_exhausted {
            return Err(reason.clone());
        }
        let c = &self.config;
        let reason = if c.max_queries > 0 && st.stats.api_queries >= c.max_queries {
            Some(format!("query cap reached: vlm_teacher.max_queries = {}", c.max_queries))
        } else if c.max_tokens_per_run > 0 && st.stats.total_tokens() >= c.max_tokens_per_run {
            Some(format!(
                "token cap reached: vlm_teacher.max_tokens_per_run = {} ({} used)",
                c.max_tokens_per_run,
                st.stats.total_tokens()
            ))
        } else {
            None
        };
        match reason {
            Some(r) => {
                tracing::warn!(reason = %r, "vlm teacher: budget exhausted, remaining queries are labelled skip");
                st.stats.budget_exhausted = Some(r.clone());
                Err(r)
            }
            None => {
                st.stats.api_queries += 1;
                Ok(())
            }
        }
    }

    fn base_body(&self, messages: Vec<Value>) -> Value {
        let mut body = json!({ "model": self.config.model, "messages": messages });
        if self.config.send_temperature {
            body["temperature"] = json!(self.config.temperature);
        }
        if self.config.max_output_tokens > 0 {
            body["max_tokens"] = json!(self.config.max_output_tokens);
        }
        body
    }

    fn system_message(&self, prompts: &RenderedPrompts) -> Option<Value> {
        (!prompts.system.is_empty()).then(|| json!({ "role": "system", "content": prompts.system }))
    }

    /// Stage 1: one user message: text, image 1, text, image 2, question.
    fn stage1_body(&self, prompts: &RenderedPrompts, first: &[u8], second: &[u8]) -> Vec<u8> {
        let b64 = base64::engine::general_purpose::STANDARD;
        let image = |bytes: &[u8]| {
            let mut url = json!({ "url": format!("data:image/png;base64,{}", b64.encode(bytes)) });
            if !self.config.image_detail.is_empty() {
                url["detail"] = json!(self.config.image_detail);
            }
            json!({ "type": "image_url", "image_url": url })
        };
        let text = |t: &str| (!t.is_empty()).then(|| json!({ "type": "text", "text": t }));
        let content: Vec<Value> = [
            text(&prompts.before_first_image),
            Some(image(first)),
            text(&prompts.before_second_image),
            Some(image(second)),
            text(&prompts.question),
        ]
        .into_iter()
        .flatten()
        .collect();
        let mut messages: Vec<Value> = self.system_message(prompts).into_iter().collect();
        messages.push(json!({ "role": "user", "content": content }));
        serde_json::to_vec(&self.base_body(messages)).expect("a JSON value serialises")
    }

    /// Stage 2: one text-only user message starting with the stage-1 exchange.
    fn stage2_body(&self, prompts: &RenderedPrompts, stage1_answer: &str) -> Vec<u8> {
        let mut messages: Vec<Value> = self.system_message(prompts).into_iter().collect();
        messages.push(json!({ "role": "user", "content": prompts.stage2(stage1_answer) }));
        serde_json::to_vec(&self.base_body(messages)).expect("a JSON value serialises")
    }

    async fn attempt(&self, body: Vec<u8>) -> Result<Reply, AttemptError> {
        let fail = |class, message: String| AttemptError { class, retry_after: None, message };
        let mut req = self
            .http
            .post(&self.endpoint)
            .header(CONTENT_TYPE, "application/json")
            .timeout(self.request_timeout)
            .body(body);
        if let Some(key) = self.key.expose() {
            let mut value = HeaderValue::from_str(&format!("Bearer {key}"))
                .map_err(|_| fail(Class::ClientError, "the API key is not a valid header value".into()))?;
            value.set_sensitive(true);
            req = req.header(AUTHORIZATION, value);
        }
        let classify = |e: &reqwest::Error, what: &str| {
            let class = if e.is_timeout() { Class::Timeout } else { Class::Connection };
            fail(class, self.redact(format!("{what}: {}", error_chain(e))))
        };
        let resp = req.send().await.map_err(|e| classify(&e, "sending the request"))?;
        let status = resp.status();
        let after = retry_after(resp.headers());
        let bytes = resp.bytes().await.map_err(|e| classify(&e, "reading the response body"))?;
        let body_text = || truncate(self.redact(String::from_utf8_lossy(&bytes)), MAX_REASON);
        if !status.is_success() {
            let class = match status.as_u16() {
                429 => Class::RateLimited,
                500..=599 => Class::ServerError,
                _ => Class::ClientError,
            };
            return Err(AttemptError { class, retry_after: after, message: format!("HTTP {status}: {}", body_text()) });
        }
        match parse_completion(&bytes) {
            Ok((content, usage)) => {
                let (prompt_tokens, completion_tokens) = usage.unwrap_or_else(|| {
                    lock(&self.stats).stats.responses_without_usage += 1;
                    (0, 0)
                });
                Ok(Reply { content: self.redact(content), prompt_tokens, completion_tokens })
            }
            Err(m) => Err(fail(Class::Malformed, format!("{}; body: {}", self.redact(m), body_text()))),
        }
    }

    /// One stage call with retries; Err(reason) when it fails for good.
    async fn chat(
        &self,
        query_id: u64,
        stage: Stage,
        build: &(dyn Fn() -> Vec<u8> + Sync),
        detail: &mut QueryDetail,
    ) -> Result<Reply, String> {
        let mut retry = 0u32;
        loop {
            lock(&self.stats).stats.requests += 1;
            detail.attempts += 1;
            tracing::debug!(query_id, stage = stage.n(), attempt = retry + 1, "vlm request");
            // Built per attempt, under the query's permit: at most max_concurrency bodies live.
            let result = self.attempt(build()).await;
            let e = match result {
                Ok(reply) => {
                    let cost = self.cost(reply.prompt_tokens, reply.completion_tokens);
                    let mut st = lock(&self.stats);
                    st.stats.prompt_tokens += reply.prompt_tokens;
                    st.stats.completion_tokens += reply.completion_tokens;
                    st.stats.cost_usd += cost;
                    drop(st);
                    detail.prompt_tokens += reply.prompt_tokens;
                    detail.completion_tokens += reply.completion_tokens;
                    detail.cost_usd += cost;
                    return Ok(reply);
                }
                Err(e) => e,
            };
            let retryable = e.class.retryable();
            let give_up = !retryable || retry >= self.config.max_retries;
            {
                let mut st = lock(&self.stats);
                let s = &mut st.stats;
                match e.class {
                    Class::Timeout => s.timeouts += 1,
                    Class::Connection => s.connection_errors += 1,
                    Class::RateLimited => s.rate_limited += 1,
                    Class::ServerError => s.server_errors += 1,
                    Class::ClientError => s.client_errors += 1,
                    Class::Malformed => s.malformed_responses += 1,
                }
                if give_up && retryable {
                    s.retries_exhausted += 1;
                } else if !give_up {
                    s.retries += 1;
                }
            }
            if give_up {
                let why =
                    if retryable { format!("{}; gave up after {} attempts", e.message, retry + 1) } else { e.message };
                let reason = truncate(format!("stage {}: {}: {why}", stage.n(), e.class.name()), 2 * MAX_REASON);
                tracing::warn!(query_id, stage = stage.n(), reason = %reason, "vlm query failed");
                return Err(reason);
            }
            retry += 1;
            detail.retries += 1;
            let delay = self.backoff(retry, e.retry_after);
            tracing::warn!(
                query_id,
                stage = stage.n(),
                class = e.class.name(),
                retry,
                delay_ms = delay.as_millis() as u64,
                error = %e.message,
                "vlm request failed, retrying"
            );
            tokio::time::sleep(delay).await;
        }
    }

    fn finish(
        &self,
        q: &Query,
        label: Label,
        raw: (Option<String>, Option<String>),
        mut d: QueryDetail,
        start: Instant,
    ) -> (LabelRecord, QueryDetail) {
        d.latency_ms = start.elapsed().as_millis() as u64;
        lock(&self.stats).finish(&d);
        let mut rec = LabelRecord::new(q, label, self.name.clone());
        rec.raw_stage1 = raw.0;
        rec.raw_stage2 = raw.1;
        (rec, d)
    }

    /// Label from a stage-2 answer: 0 First, 1 Second, -1 or unparsed Skip.
    fn judge(raw_stage2: &str, d: &mut QueryDetail) -> Label {
        let parsed = parse_answer(raw_stage2);
        d.vlm_answer = parsed.value;
        d.parse_rule = parsed.rule;
        let (outcome, label) = match parsed.value {
            Some(0) => (QueryOutcome::Preference, Label::First),
            Some(1) => (QueryOutcome::Preference, Label::Second),
            Some(_) => (QueryOutcome::NoPreference, Label::Skip),
            None => (QueryOutcome::Unparsed, Label::Skip),
        };
        d.outcome = outcome;
        label
    }

    async fn label_one(&self, q: &Query, facts: Option<String>) -> (LabelRecord, QueryDetail) {
        let mut start = Instant::now();
        let mut d = QueryDetail::new(q.query_id);
        let skip = |mut d: QueryDetail, outcome, reason: String, raw, start| {
            d.outcome = outcome;
            d.reason = Some(reason);
            self.finish(q, Label::Skip, raw, d, start)
        };
        let Some(images) = &q.images else {
            return skip(d, QueryOutcome::NoImages, "the query has no images".into(), (None, None), start);
        };
        for (which, bytes) in [("first", &images.first), ("second", &images.second)] {
            if !bytes.starts_with(PNG_SIGNATURE) {
                return skip(
                    d,
                    QueryOutcome::Failed,
                    format!("the {which} image is not PNG data"),
                    (None, None),
                    start,
                );
            }
        }
        d.hint = facts.is_some();
        let prompts = self.prompts.render(&q.task, facts.as_deref());
        let key = cache_key(&KeyInput {
            endpoint: &self.endpoint,
            model: &self.config.model,
            generation: &self.generation,
            prompts: &prompts,
            first_image: &images.first,
            second_image: &images.second,
        });
        d.cache_key = Some(key.clone());
        if let Some(entry) = self.cache.as_ref().and_then(|c| c.get(&key)) {
            d.cache_hit = true;
            let label = Self::judge(&entry.raw_stage2, &mut d);
            tracing::debug!(query_id = q.query_id, key, "vlm cache hit");
            return self.finish(q, label, (Some(entry.raw_stage1), Some(entry.raw_stage2)), d, start);
        }
        // One permit per query in flight (both stages, retries and backoff included).
        let Ok(_permit) = self.permits.acquire().await else {
            return skip(d, QueryOutcome::Failed, "the teacher is shutting down".into(), (None, None), start);
        };
        // Latency counts from here: the wait for a permit is not the endpoint's.
        start = Instant::now();
        // Caps are checked here, in admission order; an admitted query finishes.
        if let Err(reason) = self.admit() {
            return skip(d, QueryOutcome::BudgetExhausted, reason, (None, None), start);
        }
        let build1 = || self.stage1_body(&prompts, &images.first, &images.second);
        let s1 = match self.chat(q.query_id, Stage::One, &build1, &mut d).await {
            Ok(r) => r,
            Err(reason) => return skip(d, QueryOutcome::Failed, reason, (None, None), start),
        };
        let build2 = || self.stage2_body(&prompts, &s1.content);
        let s2 = match self.chat(q.query_id, Stage::Two, &build2, &mut d).await {
            Ok(r) => r,
            Err(reason) => return skip(d, QueryOutcome::Failed, reason, (Some(s1.content), None), start),
        };
        let label = Self::judge(&s2.content, &mut d);
        if let Some(cache) = &self.cache {
            let entry = CacheEntry {
                format: 1,
                key,
                endpoint: self.endpoint.clone(),
                model: self.config.model.clone(),
                raw_stage1: s1.content.clone(),
                raw_stage2: s2.content.clone(),
                prompt_tokens: d.prompt_tokens,
                completion_tokens: d.completion_tokens,
                created_unix_s: SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |t| t.as_secs()),
            };
            if let Err(e) = cache.put(&entry) {
                tracing::warn!(query_id = q.query_id, dir = %cache.dir().display(), error = %e, "vlm cache: cannot write an entry");
            }
        }
        self.finish(q, label, (Some(s1.content), Some(s2.content)), d, start)
    }

    /// Label `queries` concurrently; `on_each` sees every answer as it completes.
    async fn label_detailed(
        &self,
        queries: &[Query],
        on_each: &(dyn Fn(&LabelRecord, &QueryDetail) + Send + Sync),
    ) -> Result<Vec<(LabelRecord, QueryDetail)>, TeacherError> {
        for q in queries {
            q.validate()?;
        }
        let facts: Vec<Option<String>> = {
            let mut hints = lock(&self.hints);
            queries.iter().map(|q| hints.remove(&q.query_id).filter(|_| self.config.privileged_hint)).collect()
        };
        let jobs = queries.iter().zip(facts).map(|(q, f)| async move {
            let (record, detail) = self.label_one(q, f).await;
            on_each(&record, &detail);
            (record, detail)
        });
        Ok(futures_util::future::join_all(jobs).await)
    }
}

/// The VLM teacher: RL-VLM-F's two-stage query (report 5.3.2) over an
/// OpenAI-compatible chat-completions endpoint.
///
/// Build it with [`VlmTeacher::new`]; use it as a [`Teacher`] (`label` answers one
/// record per query, in order, never `Err` except for invalid queries) or call
/// [`VlmTeacher::label_detailed`] for records with their [`QueryDetail`]s. Keep a
/// [`VlmHandle`] ([`VlmTeacher::handle`]) to read stats, take details and set hints
/// while the teacher itself is boxed inside a task.
pub struct VlmTeacher {
    shared: Arc<Shared>,
}

/// A cheap, cloneable view of a [`VlmTeacher`]'s counters, details and hints.
#[derive(Clone)]
pub struct VlmHandle {
    shared: Arc<Shared>,
}

impl VlmTeacher {
    /// Validate `config`, load its prompt file, read the API key from the
    /// environment variable it names, build the HTTP client. Relative paths in the
    /// config are resolved against `base_dir`. Nothing is written to disk.
    pub fn new(config: &VlmTeacherConfig, base_dir: &Path) -> Result<Self, VlmError> {
        config.validate()?;
        let prompt_file = VlmTeacherConfig::resolve(base_dir, &config.prompt_file);
        let prompts = PromptTemplates::load(&prompt_file)?;
        if config.privileged_hint && !prompts.uses_hint() {
            return Err(VlmConfigError::Prompt {
                file: prompt_file,
                message: "vlm_teacher.privileged_hint is on but no prompt text contains `{hint}`".into(),
            }
            .into());
        }
        let key = ApiKey::from_env(&config.api_key_env)?;
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs_f64(config.connect_timeout_s))
            .pool_max_idle_per_host(config.max_concurrency as usize)
            .user_agent(concat!("bigrasp-vlm/", env!("CARGO_PKG_VERSION")))
            .build()
            .map_err(|e| VlmError::Http(key.redact(&error_chain(&e))))?;
        let generation = format!(
            "temperature={};max_tokens={};detail={}",
            if config.send_temperature { config.temperature.to_string() } else { "unset".into() },
            config.max_output_tokens,
            config.image_detail
        );
        let cache = config.cache.then(|| Cache::new(VlmTeacherConfig::resolve(base_dir, &config.cache_dir)));
        Ok(Self {
            shared: Arc::new(Shared {
                name: config.teacher_name(),
                endpoint: config.endpoint(),
                generation,
                prompts,
                key,
                http,
                request_timeout: Duration::from_secs_f64(config.request_timeout_s),
                permits: Semaphore::new(config.max_concurrency as usize),
                cache,
                stats: Mutex::new(StatsState::default()),
                hints: Mutex::new(HashMap::new()),
                details: Mutex::new(Vec::new()),
                config: config.clone(),
            }),
        })
    }

    /// A handle on this teacher's stats, details and hints.
    pub fn handle(&self) -> VlmHandle {
        VlmHandle { shared: Arc::clone(&self.shared) }
    }

    /// Label `queries` (concurrently, at most `max_concurrency` requests in flight)
    /// and return each record with its metadata, in the queries' order. Unlike
    /// [`Teacher::label`], the details are not kept for [`VlmHandle::take_details`].
    pub async fn label_detailed(&self, queries: &[Query]) -> Result<Vec<(LabelRecord, QueryDetail)>, TeacherError> {
        self.shared.label_detailed(queries, &|_, _| {}).await
    }

    pub fn stats(&self) -> VlmStats {
        self.handle().stats()
    }

    pub fn take_details(&self) -> Vec<QueryDetail> {
        self.handle().take_details()
    }

    pub fn set_hints(&self, hints: HashMap<u64, String>) {
        self.handle().set_hints(hints)
    }

    pub fn add_hint(&self, query_id: u64, hint: impl Into<String>) {
        self.handle().add_hint(query_id, hint)
    }

    pub fn config(&self) -> &VlmTeacherConfig {
        &self.shared.config
    }
}

impl VlmHandle {
    /// A snapshot of the run's counters.
    pub fn stats(&self) -> VlmStats {
        lock(&self.shared.stats).snapshot()
    }

    /// The details of the queries labelled through [`Teacher::label`] since the
    /// last call, by query id (they are kept as answers arrive, in any order).
    pub fn take_details(&self) -> Vec<QueryDetail> {
        let mut details = std::mem::take(&mut *lock(&self.shared.details));
        details.sort_by_key(|d| d.query_id);
        details
    }

    /// The detail of one query labelled through [`Teacher::label_streaming`] or
    /// [`Teacher::label`] and not taken yet (an `on_answer` callback takes its own).
    pub fn take_detail(&self, query_id: u64) -> Option<QueryDetail> {
        let mut details = lock(&self.shared.details);
        let at = details.iter().position(|d| d.query_id == query_id)?;
        Some(details.remove(at))
    }

    /// Privileged hints (report 6.2), keyed by `Query::query_id`: replaces the
    /// pending hints. A hint is used (and removed) by the next labelling of the
    /// query with that id; it reaches the prompt only when
    /// `vlm_teacher.privileged_hint` is on (else it is dropped unused).
    pub fn set_hints(&self, hints: HashMap<u64, String>) {
        *lock(&self.shared.hints) = hints;
    }

    /// Add or replace one pending hint (see [`VlmHandle::set_hints`]).
    pub fn add_hint(&self, query_id: u64, hint: impl Into<String>) {
        lock(&self.shared.hints).insert(query_id, hint.into());
    }
}

impl Teacher for VlmTeacher {
    fn name(&self) -> &str {
        &self.shared.name
    }

    fn label<'a>(&'a mut self, queries: &'a [Query]) -> LabelFuture<'a> {
        self.label_streaming(queries, &|_| {})
    }

    /// Each answer's detail is kept (for [`VlmHandle::take_detail`]) before
    /// `on_answer` sees its record.
    fn label_streaming<'a>(&'a mut self, queries: &'a [Query], on_answer: &'a OnAnswer<'a>) -> LabelFuture<'a> {
        Box::pin(async move {
            let shared = &self.shared;
            let on_each = |record: &LabelRecord, detail: &QueryDetail| {
                lock(&shared.details).push(detail.clone());
                on_answer(record);
            };
            let pairs = shared.label_detailed(queries, &on_each).await?;
            Ok(pairs.into_iter().map(|(record, _)| record).collect())
        })
    }
}

impl fmt::Debug for Shared {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("VlmTeacher")
            .field("name", &self.name)
            .field("endpoint", &self.endpoint)
            .field("api_key_env", &self.config.api_key_env)
            .field("api_key", &self.key)
            .field("prompt_file", &self.prompts.file())
            .field("cache_dir", &self.cache.as_ref().map(|c| c.dir()))
            .field("max_concurrency", &self.config.max_concurrency)
            .finish_non_exhaustive()
    }
}

impl fmt::Debug for VlmTeacher {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.shared.fmt(f)
    }
}

impl fmt::Debug for VlmHandle {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_tuple("VlmHandle").field(&self.shared.name).finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn http_dates_and_retry_after() {
        assert_eq!(parse_http_date("Sun, 06 Nov 1994 08:49:37 GMT"), Some(784_111_777));
        assert_eq!(parse_http_date("Thu, 01 Jan 1970 00:00:00 GMT"), Some(0));
        assert_eq!(parse_http_date("Sunday, 06-Nov-94 08:49:37 GMT"), None);
        let mut h = HeaderMap::new();
        h.insert("retry-after", HeaderValue::from_static("3"));
        assert_eq!(retry_after(&h), Some(Duration::from_secs(3)));
        h.insert("retry-after", HeaderValue::from_static("0.25"));
        assert_eq!(retry_after(&h), Some(Duration::from_millis(250)));
        h.insert("retry-after", HeaderValue::from_static("Thu, 01 Jan 1970 00:00:00 GMT"));
        assert_eq!(retry_after(&h), Some(Duration::ZERO));
        h.insert("retry-after-ms", HeaderValue::from_static("1500"));
        assert_eq!(retry_after(&h), Some(Duration::from_millis(1500)));
        h.clear();
        h.insert("retry-after", HeaderValue::from_static("soon"));
        assert_eq!(retry_after(&h), None);
    }

    #[test]
    fn completion_bodies() {
        let ok = br#"{"choices":[{"message":{"role":"assistant","content":"1"}}],"usage":{"prompt_tokens":5,"completion_tokens":1}}"#;
        assert_eq!(parse_completion(ok).unwrap(), ("1".into(), Some((5, 1))));
        let parts =
            br#"{"choices":[{"message":{"content":[{"type":"text","text":"Answer: "},{"type":"text","text":"0"}]}}]}"#;
        assert_eq!(parse_completion(parts).unwrap(), ("Answer: 0".into(), None));
        assert!(parse_completion(b"{\"choices\": [").is_err());
        assert!(parse_completion(br#"{"choices":[]}"#).is_err());
        assert!(parse_completion(br#"{"choices":[{"message":{"content":null,"refusal":"no"}}]}"#).is_err());
    }
}
