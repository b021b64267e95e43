//! The VLM teacher against a real HTTP/1.1 server on 127.0.0.1 (tests/common).

mod common;

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use base64::Engine as _;
use bigrasp_teacher::{Label, Query, Teacher};
use bigrasp_vlm::{QueryOutcome, VlmTeacher, VlmTeacherConfig};
use common::*;

fn config(server: &Server, cache_dir: &Path) -> VlmTeacherConfig {
    VlmTeacherConfig {
        base_url: server.base_url(),
        model: "test-model".into(),
        api_key_env: KEY_VAR.into(),
        prompt_file: prompt_file(),
        max_concurrency: 16,
        request_timeout_s: 0.5,
        connect_timeout_s: 1.0,
        max_retries: 2,
        backoff_initial_s: 0.01,
        backoff_max_s: 0.05,
        prompt_price_per_mtok: 2.0,
        completion_price_per_mtok: 8.0,
        cache_dir: cache_dir.to_path_buf(),
        ..Default::default()
    }
}

fn query(id: u64, fault: &str) -> Query {
    Query::new(
        id,
        2 * id,
        2 * id + 1,
        vec![1.0],
        vec![2.0],
        format!("push red box down towards blue rectangle area [[q:{id}]] [[fault:{fault}]]"),
    )
    .with_images(png(&format!("first-{id}")), png(&format!("second-{id}")))
}

/// The documented result of each fault class (max_retries = 2).
struct Expect {
    fault: &'static str,
    outcome: QueryOutcome,
    label: Label,
    answer: Option<i8>,
    attempts: u32,
    retries: u32,
    /// Replies with usage (100 prompt + 10 completion tokens each).
    usage_replies: u64,
    stage1_text: bool,
    stage2_text: bool,
    reason: Option<&'static str>,
}

const fn e(
    fault: &'static str,
    outcome: QueryOutcome,
    label: Label,
    answer: Option<i8>,
    attempts: u32,
    retries: u32,
    usage_replies: u64,
) -> Expect {
    let done = matches!(outcome, QueryOutcome::Preference | QueryOutcome::NoPreference | QueryOutcome::Unparsed);
    Expect {
        fault,
        outcome,
        label,
        answer,
        attempts,
        retries,
        usage_replies,
        stage1_text: done,
        stage2_text: done,
        reason: None,
    }
}

fn table() -> Vec<Expect> {
    use Label::*;
    use QueryOutcome::*;
    vec![
        e("ok0", Preference, First, Some(0), 2, 0, 2),
        e("ok1", Preference, Second, Some(1), 2, 0, 2),
        e("okm1", NoPreference, Skip, Some(-1), 2, 0, 2),
        e("json", Preference, Second, Some(1), 2, 0, 2),
        e("bold", Preference, Second, Some(1), 2, 0, 2),
        e("image1", Preference, First, Some(0), 2, 0, 2),
        e("prose", Unparsed, Skip, None, 2, 0, 2),
        e("nousage", NoPreference, Skip, Some(-1), 2, 0, 1),
        e("r429x2", Preference, Second, Some(1), 4, 2, 2),
        e("r500x1", Preference, First, Some(0), 3, 1, 2),
        Expect { reason: Some("server error (5xx)"), ..e("r503all", Failed, Skip, None, 3, 2, 0) },
        e("slow1", Preference, First, Some(0), 3, 1, 2),
        Expect { reason: Some("timeout"), ..e("slowall", Failed, Skip, None, 3, 2, 0) },
        Expect { reason: Some("malformed response"), ..e("malformed", Failed, Skip, None, 1, 0, 0) },
        e("trunc1", Preference, Second, Some(1), 3, 1, 2),
        Expect { reason: Some("connection error"), ..e("truncall", Failed, Skip, None, 3, 2, 0) },
        e("drop1", Preference, First, Some(0), 3, 1, 2),
        e("s2r500x1", Preference, First, Some(0), 3, 1, 2),
        Expect { reason: Some("HTTP 401"), ..e("c401", Failed, Skip, None, 1, 0, 0) },
        Expect { reason: Some("no images"), ..e("noimg", NoImages, Skip, None, 0, 0, 0) },
    ]
}

#[tokio::test]
async fn mixed_faults_over_many_queries() {
    init_env();
    let (logs, _guard) = capture_logs();
    let server = Server::start().await;
    let dir = tempfile::tempdir().unwrap();
    let mut teacher = VlmTeacher::new(&config(&server, &dir.path().join("cache")), Path::new("/")).unwrap();
    let handle = teacher.handle();
    let table = table();
    let n = 300u64;
    let queries: Vec<Query> = (0..n)
        .map(|i| {
            let ex = &table[i as usize % table.len()];
            let mut q = query(i, ex.fault);
            if ex.fault == "noimg" {
                q.images = None;
            }
            q
        })
        .collect();
    let start = Instant::now();
    let records = teacher.label(&queries).await.unwrap();
    let elapsed = start.elapsed();
    let details = handle.take_details();
    assert!(handle.take_details().is_empty());
    assert_eq!(records.len(), n as usize, "one record per query");
    assert_eq!(details.len(), n as usize);

    let mut want_requests = 0u64;
    let mut want_usage = 0u64;
    for (i, (r, d)) in records.iter().zip(&details).enumerate() {
        let ex = &table[i % table.len()];
        let ctx = format!("query {i} fault {}: {r:?} {d:?}", ex.fault);
        assert_eq!(r.query_id, i as u64, "{ctx}");
        assert_eq!(d.query_id, i as u64, "{ctx}");
        assert_eq!(r.teacher, "vlm:test-model", "{ctx}");
        assert_eq!(r.label, ex.label, "{ctx}");
        assert_eq!(d.outcome, ex.outcome, "{ctx}");
        assert_eq!(d.vlm_answer, ex.answer, "{ctx}");
        assert_eq!(d.attempts, ex.attempts, "{ctx}");
        assert_eq!(d.retries, ex.retries, "{ctx}");
        assert_eq!(r.raw_stage1.is_some(), ex.stage1_text, "{ctx}");
        assert_eq!(r.raw_stage2.is_some(), ex.stage2_text, "{ctx}");
        assert_eq!(d.prompt_tokens, 100 * ex.usage_replies, "{ctx}");
        assert_eq!(d.completion_tokens, 10 * ex.usage_replies, "{ctx}");
        assert!(!d.cache_hit, "{ctx}");
        match ex.reason {
            Some(why) => assert!(d.reason.as_deref().unwrap_or("").contains(why), "{ctx}"),
            None => assert_eq!(d.reason, None, "{ctx}"),
        }
        if ex.fault == "c401" {
            assert!(d.reason.as_deref().unwrap().contains("<redacted>"), "{ctx}");
        }
        if ex.retries == 2 && ex.outcome == QueryOutcome::Failed {
            assert!(d.reason.as_deref().unwrap().contains("gave up after 3 attempts"), "{ctx}");
        }
        want_requests += u64::from(ex.attempts);
        want_usage += ex.usage_replies;
    }

    let s = handle.stats();
    let count = |f: &dyn Fn(&Expect) -> bool| (0..n as usize).filter(|i| f(&table[i % table.len()])).count() as u64;
    let of = |fault: &str| count(&|e: &Expect| e.fault == fault);
    assert_eq!(s.queries, n);
    assert_eq!(s.requests, want_requests);
    assert_eq!(server.requests() as u64, s.requests, "every request the server saw is counted");
    assert_eq!(s.api_queries, n - of("noimg"));
    assert_eq!(s.first, count(&|e| e.label == Label::First));
    assert_eq!(s.second, count(&|e| e.label == Label::Second));
    assert_eq!(s.no_preference, count(&|e| e.outcome == QueryOutcome::NoPreference));
    assert_eq!(s.unparsed, of("prose"));
    assert_eq!(s.failed, count(&|e| e.outcome == QueryOutcome::Failed));
    assert_eq!(s.no_images, of("noimg"));
    assert_eq!(s.budget_skipped, 0);
    assert_eq!(s.cache_hits, 0);
    assert_eq!(
        s.first + s.second + s.no_preference + s.unparsed + s.failed + s.budget_skipped + s.no_images,
        s.queries
    );
    // Every retry accounted, by class.
    assert_eq!(s.rate_limited, 2 * of("r429x2"));
    assert_eq!(s.server_errors, of("r500x1") + 3 * of("r503all") + of("s2r500x1"));
    assert_eq!(s.timeouts, of("slow1") + 3 * of("slowall"));
    assert_eq!(s.connection_errors, of("trunc1") + 3 * of("truncall") + of("drop1"));
    assert_eq!(s.malformed_responses, of("malformed"));
    assert_eq!(s.client_errors, of("c401"));
    assert_eq!(s.retries, details.iter().map(|d| u64::from(d.retries)).sum::<u64>());
    assert_eq!(s.retries_exhausted, of("r503all") + of("slowall") + of("truncall"));
    assert_eq!(s.timeouts + s.connection_errors + s.rate_limited + s.server_errors, s.retries + s.retries_exhausted);
    let stage_calls: u64 = details.iter().map(|d| u64::from(d.attempts - d.retries)).sum();
    assert_eq!(s.requests, stage_calls + s.retries);
    // Tokens and cost.
    assert_eq!(s.prompt_tokens, 100 * want_usage);
    assert_eq!(s.completion_tokens, 10 * want_usage);
    assert_eq!(s.responses_without_usage, of("nousage"));
    let cost = (s.prompt_tokens as f64 * 2.0 + s.completion_tokens as f64 * 8.0) / 1e6;
    assert!((s.cost_usd - cost).abs() < 1e-12, "{} vs {cost}", s.cost_usd);
    assert!((details.iter().map(|d| d.cost_usd).sum::<f64>() - cost).abs() < 1e-9);
    // Latency: the slow-forever queries took three timeouts.
    assert!(s.latency_ms_max >= 1500, "{s:?}");
    assert!(s.latency_ms_p50 <= s.latency_ms_p95 && s.latency_ms_p95 <= s.latency_ms_max);
    assert!(elapsed < Duration::from_secs(20), "{elapsed:?}");

    let logs = logs.text();
    assert!(logs.contains("retrying"), "the retries are logged");
    assert!(!logs.contains(SECRET), "the key leaked into the logs");
    assert!(!logs.contains(&SECRET[SECRET.len() - 12..]), "a part of the key leaked into the logs");
    for d in &details {
        assert!(!serde_json::to_string(d).unwrap().contains(&SECRET[8..]), "{d:?}");
    }
    assert!(!serde_json::to_string(&s).unwrap().contains(&SECRET[8..]));
    // The key was sent, and only in the Authorization header.
    for r in server.received() {
        assert_eq!(r.headers["authorization"], format!("Bearer {SECRET}"));
        assert!(!r.raw.contains(SECRET));
    }
    assert!(!read_all(dir.path()).contains(&SECRET[8..]), "the key leaked into the cache");
}

#[tokio::test]
async fn request_body_carries_images_and_task_in_order() {
    init_env();
    let server = Server::start().await;
    let dir = tempfile::tempdir().unwrap();
    let teacher = VlmTeacher::new(&config(&server, dir.path()), Path::new("/")).unwrap();
    let q = query(7, "ok1");
    let out = teacher.label_detailed(std::slice::from_ref(&q)).await.unwrap();
    assert_eq!(out[0].0.label, Label::Second);
    let got = server.received();
    assert_eq!(got.len(), 2);
    let b64 = base64::engine::general_purpose::STANDARD;

    let s1 = &got[0];
    assert_eq!(s1.stage(), 1);
    assert_eq!(s1.headers["content-type"], "application/json");
    assert_eq!(s1.body["model"], "test-model");
    assert_eq!(s1.body["temperature"], 0.0);
    let messages = s1.body["messages"].as_array().unwrap();
    assert_eq!(messages.len(), 1, "no system message by default");
    assert_eq!(messages[0]["role"], "user");
    let parts = messages[0]["content"].as_array().unwrap();
    let kinds: Vec<&str> = parts.iter().map(|p| p["type"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["text", "image_url", "text", "image_url", "text"]);
    assert_eq!(parts[0]["text"], "Consider the following two images:\nImage 1:");
    let first = q.images.as_ref().unwrap().first.clone();
    let second = q.images.as_ref().unwrap().second.clone();
    assert_eq!(parts[1]["image_url"]["url"], format!("data:image/png;base64,{}", b64.encode(&first)));
    assert_eq!(parts[2]["text"], "Image 2:");
    assert_eq!(parts[3]["image_url"]["url"], format!("data:image/png;base64,{}", b64.encode(&second)));
    let question = parts[4]["text"].as_str().unwrap();
    assert!(question.contains(&format!("The task goal is: \"{}\".", q.task)), "{question}");
    assert!(!question.contains("Privileged"), "no hint unless enabled");

    let s2 = &got[1];
    assert_eq!(s2.stage(), 2);
    assert_eq!(s2.body["temperature"], 0.0);
    assert!(!s2.raw.contains("image_url"), "stage 2 is text only");
    let text = s2.body["messages"][0]["content"].as_str().unwrap();
    let stage1_answer = out[0].0.raw_stage1.as_deref().unwrap();
    assert_eq!(stage1_answer, "Image 2 looks closer to the task goal than Image 1.");
    let at = |needle: &str| text.find(needle).unwrap_or_else(|| panic!("{needle:?} not in {text:?}"));
    assert!(text.starts_with("Based on the text below to the questions:\n"), "{text}");
    assert!(at(question) < at(stage1_answer));
    assert!(at(stage1_answer) < at("Is the task goal better achieved in Image 1 or Image 2?"));
    assert!(text.contains("Reply -1 if"));
    assert_eq!(out[0].0.raw_stage2.as_deref(), Some("Answer: 1"));
    assert_eq!(out[0].1.parse_rule, Some(bigrasp_vlm::ParseRule::Marker));
}

#[tokio::test]
async fn hints_reach_the_prompt_only_when_enabled() {
    init_env();
    let server = Server::start().await;
    let dir = tempfile::tempdir().unwrap();
    let cfg = VlmTeacherConfig { privileged_hint: true, cache: false, ..config(&server, dir.path()) };
    let teacher = VlmTeacher::new(&cfg, Path::new("/")).unwrap();
    teacher.set_hints(HashMap::from([(1, "box 3 cm from the target".to_string())]));
    let out = teacher.label_detailed(&[query(0, "ok0"), query(1, "ok0")]).await.unwrap();
    assert!(!out[0].1.hint && out[1].1.hint);
    let got = server.received();
    let with_hint = |id: u64, stage: u8| {
        got.iter()
            .find(|r| r.stage() == stage && r.raw.contains(&format!("[[q:{id}]]")))
            .unwrap()
            .raw
            .contains("Privileged information from the simulator (exact; use it together with the images): box 3 cm from the target")
    };
    assert!(!with_hint(0, 1) && !with_hint(0, 2));
    assert!(with_hint(1, 1) && with_hint(1, 2), "stage 2 repeats the stage-1 question");
    // Hints are consumed.
    let again = teacher.label_detailed(&[query(1, "ok0")]).await.unwrap();
    assert!(!again[0].1.hint);

    // Disabled: the hint is dropped.
    let server = Server::start().await;
    let teacher =
        VlmTeacher::new(&VlmTeacherConfig { cache: false, ..config(&server, dir.path()) }, Path::new("/")).unwrap();
    teacher.add_hint(0, "box 3 cm from the target");
    let out = teacher.label_detailed(&[query(0, "ok0")]).await.unwrap();
    assert!(!out[0].1.hint);
    assert!(server.received().iter().all(|r| !r.raw.contains("Privileged")));
}

#[tokio::test]
async fn cache_second_identical_run_makes_no_requests() {
    init_env();
    let server = Server::start().await;
    let dir = tempfile::tempdir().unwrap();
    let cache_dir = dir.path().join("cache");
    let faults = ["ok0", "ok1", "okm1", "prose", "json", "r500x1"];
    let queries: Vec<Query> = (0..24).map(|i| query(i, faults[i as usize % faults.len()])).collect();
    let cfg = config(&server, &cache_dir);

    let mut first = VlmTeacher::new(&cfg, Path::new("/")).unwrap();
    let r1 = first.label(&queries).await.unwrap();
    let paid = server.requests();
    assert_eq!(paid, 24 * 2 + 4, "two stages each, plus the r500x1 retries");
    let s1 = first.stats();
    assert_eq!(s1.cache_hits, 0);
    let files: Vec<String> =
        std::fs::read_dir(&cache_dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    assert_eq!(files.len(), 24, "one file per query: {files:?}");
    assert!(files.iter().all(|f| f.len() == 64 + 5 && f.ends_with(".json")), "no temporary files: {files:?}");

    // A second teacher (a resumed or repeated run) pays nothing.
    let mut second = VlmTeacher::new(&cfg, Path::new("/")).unwrap();
    let r2 = second.label(&queries).await.unwrap();
    assert_eq!(server.requests(), paid, "the second run made requests");
    assert_eq!(r1, r2, "same records, raw texts included");
    let s2 = second.stats();
    assert_eq!(s2.cache_hits, 24);
    assert_eq!((s2.requests, s2.api_queries, s2.prompt_tokens, s2.cost_usd), (0, 0, 0, 0.0));
    assert_eq!(
        (s2.first, s2.second, s2.no_preference, s2.unparsed),
        (s1.first, s1.second, s1.no_preference, s1.unparsed)
    );
    let details = second.take_details();
    assert!(details.iter().all(|d| d.cache_hit && d.attempts == 0));
    let d1 = first.take_details();
    assert_eq!(
        d1.iter().map(|d| d.cache_key.clone()).collect::<Vec<_>>(),
        details.iter().map(|d| d.cache_key.clone()).collect::<Vec<_>>()
    );

    // Another model, or other images, miss.
    let other =
        VlmTeacher::new(&VlmTeacherConfig { model: "other-model".into(), ..cfg.clone() }, Path::new("/")).unwrap();
    other.label_detailed(&queries[..1]).await.unwrap();
    assert_eq!(server.requests(), paid + 2);
    let mut q = queries[0].clone();
    q.images.as_mut().unwrap().second.push(0);
    let out = second.label_detailed(&[q]).await.unwrap();
    assert!(!out[0].1.cache_hit);
    assert!(!read_all(&cache_dir).contains(&SECRET[8..]));
}

#[tokio::test]
async fn failures_are_not_cached() {
    init_env();
    let server = Server::start().await;
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(&server, dir.path());
    let t = VlmTeacher::new(&cfg, Path::new("/")).unwrap();
    let out = t.label_detailed(&[query(0, "malformed")]).await.unwrap();
    assert_eq!(out[0].1.outcome, QueryOutcome::Failed);
    let t = VlmTeacher::new(&cfg, Path::new("/")).unwrap();
    let out = t.label_detailed(&[query(0, "malformed")]).await.unwrap();
    assert!(!out[0].1.cache_hit);
    assert_eq!(server.requests(), 2);
}

#[tokio::test]
async fn retry_after_is_honoured() {
    init_env();
    let plan: Arc<Plan> = Arc::new(|fault: &str, stage: u8, attempt: u32, r: &Received| {
        if stage == 1 && attempt == 1 {
            Reply::Status { code: 429, retry_after: Some("1".into()), body: "{}".into() }
        } else {
            common::plan(fault, stage, attempt, r)
        }
    });
    let server = Server::with_plan(plan).await;
    let dir = tempfile::tempdir().unwrap();
    let cfg = VlmTeacherConfig { backoff_initial_s: 0.001, backoff_max_s: 5.0, ..config(&server, dir.path()) };
    let t = VlmTeacher::new(&cfg, Path::new("/")).unwrap();
    let out = t.label_detailed(&[query(0, "ok0")]).await.unwrap();
    let d = &out[0].1;
    assert_eq!(d.outcome, QueryOutcome::Preference);
    assert_eq!((d.attempts, d.retries), (3, 1));
    assert!(d.latency_ms >= 1000 && d.latency_ms < 3000, "{d:?}");
    assert_eq!(t.stats().rate_limited, 1);
}

#[tokio::test]
async fn caps_stop_asking_and_skip_the_rest() {
    init_env();
    let server = Server::start().await;
    let dir = tempfile::tempdir().unwrap();
    let queries: Vec<Query> = (0..12).map(|i| query(i, "ok0")).collect();
    let cfg = VlmTeacherConfig { max_concurrency: 1, max_queries: 5, cache: false, ..config(&server, dir.path()) };
    let mut t = VlmTeacher::new(&cfg, Path::new("/")).unwrap();
    let records = t.label(&queries).await.unwrap();
    assert_eq!(records.len(), 12);
    let details = t.take_details();
    assert!(records[..5].iter().all(|r| r.label == Label::First));
    assert!(records[5..].iter().all(|r| r.label == Label::Skip && r.raw_stage1.is_none()));
    assert!(details[5..].iter().all(|d| d.outcome == QueryOutcome::BudgetExhausted
        && d.reason.as_deref().unwrap().contains("vlm_teacher.max_queries = 5")));
    let s = t.stats();
    assert_eq!((s.api_queries, s.budget_skipped, s.requests), (5, 7, 10));
    assert!(s.budget_exhausted.as_deref().unwrap().contains("max_queries"));
    // Later batches are skipped too, never a panic or an error.
    let more = t.label(&queries[..2]).await.unwrap();
    assert!(more.iter().all(|r| r.label == Label::Skip));
    assert_eq!(server.requests(), 10);

    // Token cap 250 with 110 tokens per stage: query 0 (220), query 1 admitted at
    // 220 < 250 finishes (440), then nothing is asked.
    let server = Server::start().await;
    let cfg =
        VlmTeacherConfig { max_concurrency: 1, max_tokens_per_run: 250, cache: false, ..config(&server, dir.path()) };
    let t = VlmTeacher::new(&cfg, Path::new("/")).unwrap();
    let out = t.label_detailed(&queries).await.unwrap();
    let outcomes: Vec<QueryOutcome> = out.iter().map(|o| o.1.outcome).collect();
    assert_eq!(&outcomes[..2], [QueryOutcome::Preference; 2]);
    assert!(outcomes[2..].iter().all(|o| *o == QueryOutcome::BudgetExhausted));
    assert!(out[2].1.reason.as_deref().unwrap().contains("max_tokens_per_run = 250"));
    let s = t.stats();
    assert_eq!((s.requests, s.total_tokens(), s.budget_skipped), (4, 440, 10));
}

#[tokio::test]
async fn no_images_and_non_png_are_skipped_without_requests() {
    init_env();
    let server = Server::start().await;
    let dir = tempfile::tempdir().unwrap();
    let t = VlmTeacher::new(&config(&server, dir.path()), Path::new("/")).unwrap();
    let mut jpeg = query(1, "ok0");
    jpeg.images.as_mut().unwrap().first = b"\xff\xd8\xff\xe0 jpeg".to_vec();
    let out = t.label_detailed(&[Query::new(0, 0, 1, vec![0.0], vec![1.0], "t"), jpeg]).await.unwrap();
    assert_eq!(out[0].1.outcome, QueryOutcome::NoImages);
    assert_eq!(out[1].1.outcome, QueryOutcome::Failed);
    assert!(out[1].1.reason.as_deref().unwrap().contains("first image is not PNG"));
    assert!(out.iter().all(|o| o.0.label == Label::Skip));
    assert_eq!(server.requests(), 0);
    // An invalid query fails the batch (the Teacher contract), before any request.
    let bad = Query::new(2, 0, 1, vec![], vec![], "t").with_images(png("a"), png("b"));
    assert!(t.label_detailed(&[bad]).await.is_err());
}

#[tokio::test]
async fn api_key_stays_out_of_debug_errors_and_logs() {
    init_env();
    let (logs, _guard) = capture_logs();
    let server = Server::start().await;
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(&server, dir.path());
    let t = VlmTeacher::new(&cfg, Path::new("/")).unwrap();
    for text in [format!("{cfg:?}"), format!("{t:?}"), format!("{:?}", t.handle())] {
        assert!(!text.contains(SECRET) && !text.contains(&SECRET[8..]), "{text}");
    }
    assert!(format!("{t:?}").contains("ApiKey(<redacted>)"));
    // The server echoes the Authorization header in its 401 body.
    let out = t.label_detailed(&[query(0, "c401")]).await.unwrap();
    let reason = out[0].1.reason.clone().unwrap();
    assert!(reason.contains("Incorrect API key provided: Bearer <redacted>"), "{reason}");
    assert!(!logs.text().contains(&SECRET[8..]), "{}", logs.text());
    assert!(logs.text().contains("<redacted>"));

    // A missing variable is an error naming the variable.
    let missing = VlmTeacherConfig { api_key_env: "BIGRASP_VLM_TEST_UNSET_9C2D".into(), ..cfg.clone() };
    let err = VlmTeacher::new(&missing, Path::new("/")).unwrap_err().to_string();
    assert!(err.contains("BIGRASP_VLM_TEST_UNSET_9C2D") && err.contains("api_key_env"), "{err}");
    // No key: no Authorization header (local servers).
    let none =
        VlmTeacher::new(&VlmTeacherConfig { api_key_env: String::new(), cache: false, ..cfg.clone() }, Path::new("/"))
            .unwrap();
    let before = server.requests();
    none.label_detailed(&[query(1, "ok0")]).await.unwrap();
    assert!(server.received()[before..].iter().all(|r| !r.headers.contains_key("authorization")));
}

#[tokio::test]
async fn bad_config_and_prompt_file_name_the_key() {
    init_env();
    let server = Server::start().await;
    let dir = tempfile::tempdir().unwrap();
    let cfg = VlmTeacherConfig { request_timeout_s: 0.0, ..config(&server, dir.path()) };
    let err = VlmTeacher::new(&cfg, Path::new("/")).unwrap_err().to_string();
    assert!(err.contains("request_timeout_s"), "{err}");
    let cfg = VlmTeacherConfig { prompt_file: "nope.toml".into(), ..config(&server, dir.path()) };
    let err = VlmTeacher::new(&cfg, dir.path()).unwrap_err().to_string();
    assert!(err.contains("nope.toml"), "{err}");
    // Relative prompt paths resolve against the base directory.
    let cfg = VlmTeacherConfig { prompt_file: "pipelines/prompts/rl_vlm_f.toml".into(), ..config(&server, dir.path()) };
    VlmTeacher::new(&cfg, &Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")).unwrap();
    let file = dir.path().join("p.toml");
    std::fs::write(&file, "format = 1\n[stage1]\nquestion = \"{task}\"\n[stage2]\ntext = \"{stage1_answer}\"\n[hint]\ntext = \"{facts}\"\n").unwrap();
    let cfg = VlmTeacherConfig { prompt_file: file, privileged_hint: true, ..config(&server, dir.path()) };
    let err = VlmTeacher::new(&cfg, Path::new("/")).unwrap_err().to_string();
    assert!(err.contains("privileged_hint") && err.contains("{hint}"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn boxed_teacher_runs_in_a_spawned_task() {
    init_env();
    let server = Server::start().await;
    let dir = tempfile::tempdir().unwrap();
    let teacher = VlmTeacher::new(&config(&server, dir.path()), Path::new("/")).unwrap();
    let handle = teacher.handle();
    let mut boxed: Box<dyn Teacher> = Box::new(teacher);
    assert_eq!(boxed.name(), "vlm:test-model");
    let queries: Vec<Query> = (0..40).map(|i| query(i, if i % 2 == 0 { "ok0" } else { "r500x1" })).collect();
    let records = tokio::spawn(async move { boxed.label(&queries).await.unwrap() }).await.unwrap();
    assert_eq!(records.len(), 40);
    assert!(records.iter().all(|r| r.label == Label::First));
    let s = handle.stats();
    assert_eq!((s.first, s.server_errors, s.retries, s.requests), (40, 20, 20, 100));
    assert_eq!(handle.take_details().len(), 40);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streaming_hands_each_answer_over_before_the_batch_ends() {
    init_env();
    let server = Server::start().await;
    let dir = tempfile::tempdir().unwrap();
    let mut teacher = VlmTeacher::new(&config(&server, dir.path()), Path::new("/")).unwrap();
    let handle = teacher.handle();
    // The fast query answers at once; the slow one times out three times (0.5 s each).
    let queries = vec![query(0, "ok0"), query(1, "slowall")];
    let start = Instant::now();
    let seen = std::sync::Mutex::new(Vec::new());
    let on_answer = |r: &bigrasp_teacher::LabelRecord| {
        let detail = handle.take_detail(r.query_id).expect("detail kept before the callback");
        seen.lock().unwrap().push((r.query_id, detail.outcome, start.elapsed()));
    };
    let records = teacher.label_streaming(&queries, &on_answer).await.unwrap();
    let batch = start.elapsed();
    let seen = seen.into_inner().unwrap();
    assert_eq!(records.iter().map(|r| r.query_id).collect::<Vec<_>>(), vec![0, 1], "records in query order");
    assert_eq!(seen.len(), 2, "one callback per answer: {seen:?}");
    assert_eq!((seen[0].0, seen[0].1), (0, QueryOutcome::Preference), "the fast answer comes first");
    assert_eq!((seen[1].0, seen[1].1), (1, QueryOutcome::Failed));
    assert!(batch >= Duration::from_millis(1400), "the slow query took {batch:?}");
    assert!(seen[0].2 + Duration::from_millis(1000) < batch, "fast answer at {:?}, batch done at {batch:?}", seen[0].2);
    assert!(handle.take_details().is_empty(), "the callback took every detail");
}
