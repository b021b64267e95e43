//! Run-wide counters ([`VlmStats`]) and per-query metadata ([`QueryDetail`]).

use serde::{Deserialize, Serialize};

use crate::parse::ParseRule;

/// How one query ended. Every outcome but `Preference` gives [`bigrasp_teacher::Label::Skip`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueryOutcome {
    /// The VLM answered 0 (First) or 1 (Second).
    Preference,
    /// The VLM answered -1: no difference / unsure (RL-VLM-F drops the pair).
    NoPreference,
    /// The stage-2 answer matched no parser rule.
    Unparsed,
    /// A request failed for good: retries exhausted, a non-retryable HTTP status, a
    /// malformed response, or images that are not PNG.
    Failed,
    /// The query or token cap of the run was reached; the query was not asked.
    BudgetExhausted,
    /// The query carried no images.
    NoImages,
}

/// Per-query metadata, returned alongside each [`bigrasp_teacher::LabelRecord`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QueryDetail {
    pub query_id: u64,
    pub outcome: QueryOutcome,
    /// The parsed stage-2 answer: 0, 1 or -1 (None: unparsed or not asked).
    pub vlm_answer: Option<i8>,
    /// The parser rule that accepted the answer.
    pub parse_rule: Option<ParseRule>,
    /// Why the query failed or was skipped (redacted, at most a few hundred bytes).
    pub reason: Option<String>,
    /// Answered from the on-disk cache (no request made).
    pub cache_hit: bool,
    /// The query's cache key (None when it was never computed: no or bad images).
    pub cache_key: Option<String>,
    /// HTTP attempts over both stages (0 on a cache hit).
    pub attempts: u32,
    /// Attempts that were retries.
    pub retries: u32,
    /// Wall time of the query from the moment it held a concurrency permit (the
    /// wait for one excluded): both stages, retries and backoff included.
    pub latency_ms: u64,
    /// Tokens this run paid for the query (0 on a cache hit), from `usage`.
    pub prompt_tokens: u64,
    pub completion_tokens: u64,
    pub cost_usd: f64,
    /// A privileged hint was part of the prompt.
    pub hint: bool,
}

impl QueryDetail {
    #[cfg_attr(not(feature = "client"), allow(dead_code))]
    pub(crate) fn new(query_id: u64) -> Self {
        Self {
            query_id,
            outcome: QueryOutcome::Failed,
            vlm_answer: None,
            parse_rule: None,
            reason: None,
            cache_hit: false,
            cache_key: None,
            attempts: 0,
            retries: 0,
            latency_ms: 0,
            prompt_tokens: 0,
            completion_tokens: 0,
            cost_usd: 0.0,
            hint: false,
        }
    }
}

/// A snapshot of the teacher's counters over the run (since it was built).
///
/// Identities: `queries` = `first + second + no_preference + unparsed + failed +
/// budget_skipped + no_images`; `requests` = stage calls + `retries`; the
/// retryable failure classes `timeouts + connection_errors + rate_limited +
/// server_errors` = `retries + retries_exhausted`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VlmStats {
    /// Records produced.
    pub queries: u64,
    /// Queries answered from the cache.
    pub cache_hits: u64,
    /// Queries sent to the API (counted against `max_queries`).
    pub api_queries: u64,
    /// HTTP attempts, both stages, retries included.
    pub requests: u64,
    /// Attempts that repeated a failed one.
    pub retries: u64,
    /// Stage calls that failed after `max_retries` retries.
    pub retries_exhausted: u64,
    /// Failed attempts by class. Retried: timeouts, connection errors (truncated
    /// bodies included), 429, 5xx. Not retried: other statuses, malformed bodies.
    pub timeouts: u64,
    pub connection_errors: u64,
    pub rate_limited: u64,
    pub server_errors: u64,
    pub client_errors: u64,
    pub malformed_responses: u64,
    /// Outcomes (cache hits included).
    pub first: u64,
    pub second: u64,
    pub no_preference: u64,
    pub unparsed: u64,
    pub failed: u64,
    pub budget_skipped: u64,
    pub no_images: u64,
    /// Tokens from the responses' `usage` (cache hits add nothing).
    pub prompt_tokens: u64,
    pub completion_tokens: u64,
    /// Successful responses without a usable `usage` field (their tokens count 0).
    pub responses_without_usage: u64,
    /// USD, from the configured per-1M-token prices.
    pub cost_usd: f64,
    /// Latency of the queries sent to the API (cache hits and skips excluded), ms.
    pub latency_ms_mean: f64,
    pub latency_ms_p50: u64,
    pub latency_ms_p95: u64,
    pub latency_ms_max: u64,
    /// Set once a cap was reached: which one. Later cache misses are skipped.
    pub budget_exhausted: Option<String>,
}

impl VlmStats {
    /// Prompt plus completion tokens.
    pub fn total_tokens(&self) -> u64 {
        self.prompt_tokens + self.completion_tokens
    }
}

/// The mutable state behind [`VlmStats`].
#[derive(Debug, Default)]
#[cfg_attr(not(feature = "client"), allow(dead_code))]
pub(crate) struct StatsState {
    pub stats: VlmStats,
    pub latencies_ms: Vec<u64>,
}

#[cfg_attr(not(feature = "client"), allow(dead_code))]
impl StatsState {
    pub fn snapshot(&self) -> VlmStats {
        let mut s = self.stats.clone();
        if !self.latencies_ms.is_empty() {
            let mut l = self.latencies_ms.clone();
            l.sort_unstable();
            let pct = |p: f64| l[((p * (l.len() - 1) as f64).round() as usize).min(l.len() - 1)];
            s.latency_ms_mean = l.iter().sum::<u64>() as f64 / l.len() as f64;
            s.latency_ms_p50 = pct(0.5);
            s.latency_ms_p95 = pct(0.95);
            s.latency_ms_max = *l.last().unwrap();
        }
        s
    }

    /// Count one finished query.
    pub fn finish(&mut self, d: &QueryDetail) {
        let s = &mut self.stats;
        s.queries += 1;
        match d.outcome {
            QueryOutcome::Preference => match d.vlm_answer {
                Some(0) => s.first += 1,
                _ => s.second += 1,
            },
            QueryOutcome::NoPreference => s.no_preference += 1,
            QueryOutcome::Unparsed => s.unparsed += 1,
            QueryOutcome::Failed => s.failed += 1,
            QueryOutcome::BudgetExhausted => s.budget_skipped += 1,
            QueryOutcome::NoImages => s.no_images += 1,
        }
        if d.cache_hit {
            s.cache_hits += 1;
        } else if d.attempts > 0 {
            self.latencies_ms.push(d.latency_ms);
        }
    }
}
