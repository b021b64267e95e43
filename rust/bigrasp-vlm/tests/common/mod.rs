//! A scripted chat-completions server on 127.0.0.1 (HTTP/1.1 over a tokio
//! TcpListener, one request per connection, `Connection: close`).
//!
//! The fault plan is keyed on markers in the prompt: `[[q:<id>]]` names the query
//! and `[[fault:<name>]]` the fault (see [`plan`]); the server counts the attempts
//! per (query, stage) so a fault can fail the first N attempts and then answer.
//! Stage 1 is recognised by its image parts, stage 2 by its text-only content.

#![allow(dead_code)]

use std::collections::HashMap;
use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, Once};
use std::time::Duration;

use serde_json::{json, Value};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::{TcpListener, TcpStream};

pub const PNG: &[u8] = b"\x89PNG\r\n\x1a\n";
/// How long a "slow" response sleeps (well beyond the tests' request timeout).
pub const SLOW: Duration = Duration::from_secs(3);

/// Environment variables holding the tests' secret keys, set once for all tests.
pub const KEY_VAR: &str = "BIGRASP_VLM_TEST_KEY_4F1E";
pub const SECRET: &str = "sk-bigrasp-TESTKEY-7f3a9c2e4b1d8f60a5c3e9b7d2f4a6c8";

pub fn init_env() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| std::env::set_var(KEY_VAR, SECRET));
}

pub fn png(tag: &str) -> Vec<u8> {
    let mut v = PNG.to_vec();
    v.extend_from_slice(tag.as_bytes());
    v
}

/// What the server received in one request.
#[derive(Debug, Clone)]
pub struct Received {
    pub headers: HashMap<String, String>,
    pub body: Value,
    pub raw: String,
}

impl Received {
    pub fn stage(&self) -> u8 {
        let content = &self.body["messages"].as_array().unwrap().last().unwrap()["content"];
        if content.is_array() {
            1
        } else {
            2
        }
    }

    fn marker(&self, name: &str) -> Option<String> {
        let open = format!("[[{name}:");
        let start = self.raw.find(&open)? + open.len();
        let end = self.raw[start..].find("]]")? + start;
        Some(self.raw[start..end].to_string())
    }
}

pub enum Reply {
    Ok {
        content: String,
        usage: Option<(u64, u64)>,
    },
    Status {
        code: u16,
        retry_after: Option<String>,
        body: String,
    },
    /// 200 whose body is not JSON.
    Malformed,
    /// 200 with a Content-Length longer than the body sent, then close.
    Truncated,
    /// Sleep [`SLOW`], then answer "0".
    Slow,
    /// Close the connection without answering.
    Drop,
}

pub fn ok(content: &str) -> Reply {
    Reply::Ok { content: content.into(), usage: Some((100, 10)) }
}

/// The fault plan: (fault name, stage, attempt of that stage starting at 1,
/// received request) -> reply. Stage-1 answers are prose; stage 2 answers the label.
pub fn plan(fault: &str, stage: u8, attempt: u32, r: &Received) -> Reply {
    let s1 = || ok("Image 2 looks closer to the task goal than Image 1.");
    match (fault, stage) {
        (_, 1) if fault == "r429x2" && attempt <= 2 => {
            Reply::Status { code: 429, retry_after: Some("0".into()), body: "{\"error\":\"slow down\"}".into() }
        }
        (_, 1) if fault == "r500x1" && attempt == 1 => {
            Reply::Status { code: 500, retry_after: None, body: "oops".into() }
        }
        ("r503all", 1) => Reply::Status { code: 503, retry_after: None, body: "unavailable".into() },
        (_, 1) if fault == "slow1" && attempt == 1 => Reply::Slow,
        ("slowall", 1) => Reply::Slow,
        ("malformed", 1) => Reply::Malformed,
        (_, 1) if fault == "trunc1" && attempt == 1 => Reply::Truncated,
        ("truncall", 1) => Reply::Truncated,
        (_, 1) if fault == "drop1" && attempt == 1 => Reply::Drop,
        ("c401", 1) => Reply::Status {
            code: 401,
            retry_after: None,
            body: format!(
                "{{\"error\":{{\"message\":\"Incorrect API key provided: {}\"}}}}",
                r.headers.get("authorization").cloned().unwrap_or_default()
            ),
        },
        (_, 1) => s1(),
        (_, 2) if fault == "s2r500x1" && attempt == 1 => {
            Reply::Status { code: 502, retry_after: None, body: "bad gateway".into() }
        }
        ("ok0", 2) | ("slow1", 2) | ("s2r500x1", 2) => ok("0"),
        ("ok1", 2) | ("r429x2", 2) => ok("Answer: 1"),
        ("okm1", 2) => ok("-1"),
        ("json", 2) => ok("{\"label\": 1}"),
        ("bold", 2) | ("trunc1", 2) => ok("**1**"),
        ("image1", 2) | ("r500x1", 2) | ("drop1", 2) => ok("Image 1"),
        ("prose", 2) => ok("I cannot decide from this description."),
        ("nousage", 2) => Reply::Ok { content: "The answer is -1.".into(), usage: None },
        (_, 2) => ok("1"),
        _ => unreachable!(),
    }
}

pub type Plan = dyn Fn(&str, u8, u32, &Received) -> Reply + Send + Sync;

#[derive(Clone)]
pub struct Server {
    pub addr: SocketAddr,
    pub received: Arc<Mutex<Vec<Received>>>,
    attempts: Arc<Mutex<HashMap<(String, u8), u32>>>,
    plan: Arc<Plan>,
}

impl Server {
    pub async fn start() -> Server {
        Self::with_plan(Arc::new(plan)).await
    }

    pub async fn with_plan(plan: Arc<Plan>) -> Server {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let server =
            Server { addr: listener.local_addr().unwrap(), received: Arc::default(), attempts: Arc::default(), plan };
        let s = server.clone();
        tokio::spawn(async move {
            loop {
                let Ok((sock, _)) = listener.accept().await else {
                    return;
                };
                let s = s.clone();
                tokio::spawn(async move {
                    let _ = s.handle(sock).await;
                });
            }
        });
        server
    }

    pub fn base_url(&self) -> String {
        format!("http://{}/v1", self.addr)
    }

    pub fn requests(&self) -> usize {
        self.received.lock().unwrap().len()
    }

    pub fn received(&self) -> Vec<Received> {
        self.received.lock().unwrap().clone()
    }

    async fn handle(&self, sock: TcpStream) -> std::io::Result<()> {
        let mut reader = BufReader::new(sock);
        let mut request_line = String::new();
        reader.read_line(&mut request_line).await?;
        assert!(request_line.starts_with("POST /v1/chat/completions "), "{request_line}");
        let mut headers = HashMap::new();
        loop {
            let mut line = String::new();
            reader.read_line(&mut line).await?;
            let line = line.trim_end();
            if line.is_empty() {
                break;
            }
            let (k, v) = line.split_once(':').unwrap();
            headers.insert(k.trim().to_lowercase(), v.trim().to_string());
        }
        let len: usize = headers["content-length"].parse().unwrap();
        let mut body = vec![0; len];
        reader.read_exact(&mut body).await?;
        let raw = String::from_utf8(body).unwrap();
        let r = Received { headers, body: serde_json::from_str(&raw).unwrap(), raw };
        self.received.lock().unwrap().push(r.clone());
        let stage = r.stage();
        let fault = r.marker("fault").unwrap_or_else(|| "ok1".into());
        let attempt = {
            let id = r.marker("q").unwrap_or_default();
            let mut a = self.attempts.lock().unwrap();
            let n = a.entry((id, stage)).or_insert(0);
            *n += 1;
            *n
        };
        let reply = (self.plan)(&fault, stage, attempt, &r);
        let mut sock = reader.into_inner();
        let respond = |code: u16, extra: &str, body: &str, claimed: usize| {
            format!(
                "HTTP/1.1 {code} X\r\nContent-Type: application/json\r\nContent-Length: {claimed}\r\nConnection: close\r\n{extra}\r\n{body}"
            )
        };
        let completion = |content: &str, usage: Option<(u64, u64)>| {
            let mut v = json!({
                "id": "chatcmpl-test",
                "object": "chat.completion",
                "model": r.body["model"],
                "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
            });
            if let Some((p, c)) = usage {
                v["usage"] = json!({"prompt_tokens": p, "completion_tokens": c, "total_tokens": p + c});
            }
            v.to_string()
        };
        let text = match reply {
            Reply::Ok { content, usage } => {
                let b = completion(&content, usage);
                respond(200, "", &b, b.len())
            }
            Reply::Status { code, retry_after, body } => {
                let extra = retry_after.map(|v| format!("Retry-After: {v}\r\n")).unwrap_or_default();
                respond(code, &extra, &body, body.len())
            }
            Reply::Malformed => {
                let b = "{\"choices\": [{\"message\": ";
                respond(200, "", b, b.len())
            }
            Reply::Truncated => {
                let b = completion("0", Some((100, 10)));
                respond(200, "", &b[..b.len() / 2], b.len())
            }
            Reply::Slow => {
                tokio::time::sleep(SLOW).await;
                let b = completion("0", Some((100, 10)));
                respond(200, "", &b, b.len())
            }
            Reply::Drop => return Ok(()),
        };
        sock.write_all(text.as_bytes()).await?;
        sock.flush().await?;
        sock.shutdown().await
    }
}

/// A `tracing` writer into a shared buffer.
#[derive(Clone, Default)]
pub struct Captured(pub Arc<Mutex<Vec<u8>>>);

impl Captured {
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.0.lock().unwrap()).into_owned()
    }
}

impl Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for Captured {
    type Writer = Captured;

    fn make_writer(&'a self) -> Self::Writer {
        self.clone()
    }
}

/// Capture every tracing event of the current thread (the tests' runtimes are
/// current-thread) until the guard drops.
pub fn capture_logs() -> (Captured, tracing::subscriber::DefaultGuard) {
    let cap = Captured::default();
    let sub = tracing_subscriber::fmt()
        .with_max_level(tracing::Level::TRACE)
        .with_ansi(false)
        .with_writer(cap.clone())
        .finish();
    let guard = tracing::subscriber::set_default(sub);
    (cap, guard)
}

pub fn prompt_file() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../pipelines/prompts/rl_vlm_f.toml")
}

/// Every file under `dir`, concatenated.
pub fn read_all(dir: &Path) -> String {
    let mut out = String::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd {
            let p = e.unwrap().path();
            if p.is_dir() {
                out.push_str(&read_all(&p));
            } else {
                out.push_str(&std::fs::read_to_string(&p).unwrap_or_default());
            }
        }
    }
    out
}
