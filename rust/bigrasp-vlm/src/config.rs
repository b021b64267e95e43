//! `[vlm_teacher]`: the endpoint, the model, the prompt file, limits and prices.
//!
//! Every default lives in [`VlmTeacherConfig::default`]. The API key is never part
//! of the config: the config names the environment variable that holds it
//! (`api_key_env`), and the key is read from the environment when the teacher is
//! built ([`ApiKey::from_env`]).

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The VLM teacher's settings (a pipeline's `[vlm_teacher]` section).
///
/// Relative paths (`prompt_file`, `cache_dir`) are resolved against the base
/// directory given to the teacher's constructor (the working directory of the run,
/// normally the repository root).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VlmTeacherConfig {
    /// Base URL of the OpenAI-compatible API including its version path; requests go
    /// to `{base_url}/chat/completions`. E.g. `https://api.openai.com/v1`,
    /// `http://localhost:8000/v1` (vLLM), `http://localhost:11434/v1` (Ollama).
    pub base_url: String,
    /// Model name sent in every request; the teacher is named `vlm:<model>`.
    pub model: String,
    /// Name of the environment variable holding the API key (sent as
    /// `Authorization: Bearer <key>`). Empty: no key is sent (local servers).
    pub api_key_env: String,
    /// The prompt-template file (TOML, see [`crate::PromptTemplates`]).
    pub prompt_file: PathBuf,
    /// Sampling temperature (RL-VLM-F: 0).
    pub temperature: f64,
    /// Send `temperature` at all. OpenAI's o-series reasoning models (the report's
    /// o4-mini) reject any temperature but their default: set false for them.
    pub send_temperature: bool,
    /// `max_tokens` of each request; 0: not sent (the server's default).
    pub max_output_tokens: u32,
    /// `detail` of the image parts ("low", "high", "auto"); empty: not sent.
    pub image_detail: String,
    /// Append the caller's privileged simulator facts to the prompts (report 6.2),
    /// through the template's `{hint}` placeholder and `[hint]` block.
    pub privileged_hint: bool,
    /// Queries in flight at once (a tokio semaphore; a query holds its permit over
    /// both stages, retries and backoff, so this also bounds requests in flight).
    pub max_concurrency: u32,
    /// Whole-request timeout (connect, send, wait, read the body), seconds.
    pub request_timeout_s: f64,
    /// TCP/TLS connect timeout, seconds.
    pub connect_timeout_s: f64,
    /// Retries of one request after a timeout, a connection error, 429 or 5xx.
    pub max_retries: u32,
    /// First backoff delay, seconds; doubles per retry (jittered to [d/2, d]).
    pub backoff_initial_s: f64,
    /// Largest delay between attempts, seconds, Retry-After included.
    pub backoff_max_s: f64,
    /// Queries sent to the API over the run (cache hits are free); 0: no cap.
    /// Both caps are checked when a query gets its permit; a query admitted under
    /// them runs to the end, so the token cap may be overshot by at most
    /// `max_concurrency` queries' tokens. Once a cap is reached every later cache
    /// miss is labelled Skip (outcome `budget_exhausted`, with the reason).
    pub max_queries: u64,
    /// Prompt + completion tokens over the run (from `usage`); 0: no cap.
    pub max_tokens_per_run: u64,
    /// USD per 1M prompt tokens, for the cost counter.
    pub prompt_price_per_mtok: f64,
    /// USD per 1M completion tokens, for the cost counter.
    pub completion_price_per_mtok: f64,
    /// Use the on-disk answer cache.
    pub cache: bool,
    /// Directory of the content-addressed cache (one JSON file per query).
    pub cache_dir: PathBuf,
}

impl Default for VlmTeacherConfig {
    fn default() -> Self {
        Self {
            base_url: "https://api.openai.com/v1".into(),
            model: "gpt-4.1-mini".into(),
            api_key_env: "OPENAI_API_KEY".into(),
            prompt_file: PathBuf::from("pipelines/prompts/rl_vlm_f.toml"),
            temperature: 0.0,
            send_temperature: true,
            max_output_tokens: 0,
            image_detail: String::new(),
            privileged_hint: false,
            max_concurrency: 8,
            request_timeout_s: 120.0,
            connect_timeout_s: 10.0,
            max_retries: 6,
            backoff_initial_s: 1.0,
            backoff_max_s: 60.0,
            max_queries: 0,
            max_tokens_per_run: 0,
            prompt_price_per_mtok: 0.0,
            completion_price_per_mtok: 0.0,
            cache: true,
            cache_dir: PathBuf::from("runs/vlm_cache"),
        }
    }
}

/// A `[vlm_teacher]` value that is out of range, or a prompt file that is not valid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VlmConfigError {
    #[error("key `{key}` = {value} is out of range; allowed: {allowed}")]
    Range { key: &'static str, value: String, allowed: &'static str },
    /// The prompt file: unreadable, not TOML, an unknown key, a bad placeholder.
    #[error("prompt file {file}: {message}")]
    Prompt { file: PathBuf, message: String },
}

impl VlmConfigError {
    /// The offending key of `[vlm_teacher]` (`prompt_file` for prompt-file errors).
    pub fn key(&self) -> &'static str {
        match self {
            VlmConfigError::Range { key, .. } => key,
            VlmConfigError::Prompt { .. } => "prompt_file",
        }
    }
}

fn valid_env_name(name: &str) -> bool {
    name.len() <= 256
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        && !name.starts_with(|c: char| c.is_ascii_digit())
}

impl VlmTeacherConfig {
    /// Range checks that serde's types cannot express. Each error names the key.
    pub fn validate(&self) -> Result<(), VlmConfigError> {
        fn check<T: fmt::Display>(
            key: &'static str,
            v: T,
            ok: bool,
            allowed: &'static str,
        ) -> Result<(), VlmConfigError> {
            if ok {
                Ok(())
            } else {
                Err(VlmConfigError::Range { key, value: format!("{v}"), allowed })
            }
        }
        let url = self.base_url.trim_end_matches('/');
        check(
            "base_url",
            format!("\"{}\"", self.base_url),
            (url.starts_with("http://") || url.starts_with("https://"))
                && url.len() > "https://".len()
                && !url.contains(char::is_whitespace)
                && !url.ends_with("/chat/completions"),
            "an http:// or https:// URL up to the API version, e.g. https://api.openai.com/v1 (without /chat/completions)",
        )?;
        check(
            "model",
            format!("\"{}\"", self.model),
            !self.model.trim().is_empty() && self.model.len() <= 256,
            "a non-empty model name",
        )?;
        check(
            "api_key_env",
            format!("\"{}\"", self.api_key_env),
            valid_env_name(&self.api_key_env),
            "the name of an environment variable (letters, digits, '_'), or \"\" for no key",
        )?;
        check(
            "prompt_file",
            format!("\"{}\"", self.prompt_file.display()),
            !self.prompt_file.as_os_str().is_empty(),
            "a path to a prompt-template TOML file",
        )?;
        check("temperature", self.temperature, (0.0..=2.0).contains(&self.temperature), "0 to 2")?;
        check(
            "image_detail",
            format!("\"{}\"", self.image_detail),
            ["", "low", "high", "auto"].contains(&self.image_detail.as_str()),
            "\"\", \"low\", \"high\" or \"auto\"",
        )?;
        check("max_concurrency", self.max_concurrency, (1..=1024).contains(&self.max_concurrency), "1 to 1024")?;
        let seconds = |v: f64| v.is_finite() && v > 0.0 && v <= 86_400.0;
        check(
            "request_timeout_s",
            self.request_timeout_s,
            seconds(self.request_timeout_s),
            "greater than 0, at most 86400",
        )?;
        check(
            "connect_timeout_s",
            self.connect_timeout_s,
            seconds(self.connect_timeout_s),
            "greater than 0, at most 86400",
        )?;
        check("max_retries", self.max_retries, self.max_retries <= 100, "0 to 100")?;
        check(
            "backoff_initial_s",
            self.backoff_initial_s,
            self.backoff_initial_s.is_finite() && (0.0..=3600.0).contains(&self.backoff_initial_s),
            "0 to 3600",
        )?;
        check(
            "backoff_max_s",
            self.backoff_max_s,
            self.backoff_max_s.is_finite()
                && self.backoff_max_s >= self.backoff_initial_s
                && self.backoff_max_s <= 3600.0,
            "backoff_initial_s to 3600",
        )?;
        let price = |v: f64| v.is_finite() && v >= 0.0;
        check(
            "prompt_price_per_mtok",
            self.prompt_price_per_mtok,
            price(self.prompt_price_per_mtok),
            "0 or more (USD per 1M tokens)",
        )?;
        check(
            "completion_price_per_mtok",
            self.completion_price_per_mtok,
            price(self.completion_price_per_mtok),
            "0 or more (USD per 1M tokens)",
        )?;
        check(
            "cache_dir",
            format!("\"{}\"", self.cache_dir.display()),
            !self.cache || !self.cache_dir.as_os_str().is_empty(),
            "a directory path (or cache = false)",
        )?;
        Ok(())
    }

    /// `{base_url}/chat/completions`.
    pub fn endpoint(&self) -> String {
        format!("{}/chat/completions", self.base_url.trim_end_matches('/'))
    }

    /// `vlm:<model>`, stored in every record.
    pub fn teacher_name(&self) -> String {
        format!("vlm:{}", self.model)
    }

    /// `path` resolved against `base` unless absolute.
    pub fn resolve(base: &Path, path: &Path) -> PathBuf {
        if path.is_absolute() {
            path.to_path_buf()
        } else {
            base.join(path)
        }
    }
}

/// The API key, read from the environment. It has no `Display`, no `Serialize`, and
/// its `Debug` prints `ApiKey(<redacted>)`; [`ApiKey::redact`] scrubs it from any
/// text (server error bodies may echo it) before that text reaches an error, a log
/// line, a detail record or the cache.
#[derive(Clone, Default)]
pub struct ApiKey(Option<String>);

/// Why the key could not be read. Names the variable, never the value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ApiKeyError {
    #[error("environment variable `{var}` (vlm_teacher.api_key_env) is not set or empty")]
    Missing { var: String },
    #[error(
        "environment variable `{var}` (vlm_teacher.api_key_env) is not valid UTF-8 or contains control characters"
    )]
    Invalid { var: String },
}

impl ApiKey {
    /// No key (for `api_key_env = ""`).
    pub fn none() -> Self {
        ApiKey(None)
    }

    /// The key in environment variable `var`; `var` empty gives [`ApiKey::none`].
    pub fn from_env(var: &str) -> Result<Self, ApiKeyError> {
        if var.is_empty() {
            return Ok(ApiKey(None));
        }
        match std::env::var(var) {
            Ok(v) if v.trim().is_empty() => Err(ApiKeyError::Missing { var: var.into() }),
            Ok(v) if v.trim().chars().any(|c| c.is_control()) => Err(ApiKeyError::Invalid { var: var.into() }),
            Ok(v) => Ok(ApiKey(Some(v.trim().to_string()))),
            Err(std::env::VarError::NotPresent) => Err(ApiKeyError::Missing { var: var.into() }),
            Err(std::env::VarError::NotUnicode(_)) => Err(ApiKeyError::Invalid { var: var.into() }),
        }
    }

    pub fn is_set(&self) -> bool {
        self.0.is_some()
    }

    /// The secret itself, for the Authorization header only.
    #[cfg_attr(not(feature = "client"), allow(dead_code))]
    pub(crate) fn expose(&self) -> Option<&str> {
        self.0.as_deref()
    }

    /// `text` with every occurrence of the key, and of any prefix or suffix of it of
    /// 8 or more characters (servers echo keys partly masked, "sk-abc...wxyz"),
    /// replaced by `<redacted>`. Keys shorter than 16 characters are only redacted
    /// whole.
    pub fn redact(&self, text: &str) -> String {
        let Some(key) = self.0.as_deref() else {
            return text.to_string();
        };
        let mut out = text.replace(key, "<redacted>");
        // Partial echoes: any 8+ character prefix or suffix of the key.
        if key.len() >= 16 {
            for n in (8..key.len()).rev() {
                let prefix = key.is_char_boundary(n).then(|| &key[..n]);
                let cut = key.len() - n;
                let suffix = key.is_char_boundary(cut).then(|| &key[cut..]);
                for part in [prefix, suffix].into_iter().flatten() {
                    if out.contains(part) {
                        out = out.replace(part, "<redacted>");
                    }
                }
            }
        }
        out
    }
}

impl fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            Some(_) => f.write_str("ApiKey(<redacted>)"),
            None => f.write_str("ApiKey(none)"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_errors_name_the_key() {
        VlmTeacherConfig::default().validate().unwrap();
        let c = VlmTeacherConfig { max_concurrency: 0, ..Default::default() };
        let e = c.validate().unwrap_err();
        assert_eq!(e.key(), "max_concurrency");
        assert!(e.to_string().contains("max_concurrency"), "{e}");
        let c = VlmTeacherConfig { base_url: "https://x/v1/chat/completions".into(), ..Default::default() };
        assert_eq!(c.validate().unwrap_err().key(), "base_url");
        let c = VlmTeacherConfig { api_key_env: "MY KEY".into(), ..Default::default() };
        assert_eq!(c.validate().unwrap_err().key(), "api_key_env");
        let c = VlmTeacherConfig { backoff_max_s: 0.5, ..Default::default() };
        assert_eq!(c.validate().unwrap_err().key(), "backoff_max_s");
    }

    #[test]
    fn unknown_keys_are_rejected() {
        let e = toml::from_str::<VlmTeacherConfig>("modle = \"x\"").unwrap_err();
        assert!(e.to_string().contains("modle"), "{e}");
        let c: VlmTeacherConfig = toml::from_str("model = \"o4-mini\"\nsend_temperature = false").unwrap();
        assert_eq!(c.model, "o4-mini");
        assert_eq!(c.teacher_name(), "vlm:o4-mini");
        assert_eq!(c.endpoint(), "https://api.openai.com/v1/chat/completions");
    }

    #[test]
    fn key_debug_and_redaction() {
        let k = ApiKey(Some("sk-test-0123456789abcdefXYZ".into()));
        assert_eq!(format!("{k:?}"), "ApiKey(<redacted>)");
        let r = k.redact("bad key sk-test-0123456789abcdefXYZ and sk-test-01...defXYZ and 89abcdefXYZ");
        assert!(!r.contains("0123456789abcdefXYZ"), "{r}");
        assert!(!r.contains("89abcdefXYZ"), "{r}");
    }
}
