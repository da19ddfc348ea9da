//! Limits that keep one server up under load and hostile clients: request timeouts, slow and idle
//! connections, bodies in flight, oversized bodies and heads, the listen backlog.

use super::*;

/// The request timeout (`request_timeout`, `HEATCORR_REQUEST_TIMEOUT_S`): a correspondence that runs
/// past it answers 503 problem+json "the request timed out" at the timeout, not when the computation
/// ends; the computation still finishes in the background, keeping its correspondence slot until then
/// (all slots free only once its features are cached), and the server serves on.
#[test]
fn a_request_past_the_timeout_answers_503_problem_json() {
    let models = crate::common::shipped_models();
    const TIMEOUT: Duration = Duration::from_millis(200);
    let data = temp_dir("timeout-data");
    let srv = default_model_server(&data, &models, |s| {
        s.request_timeout = TIMEOUT;
        s.max_concurrent_matches = 2;
    });
    let c = client();
    // meshes whose cold correspondence (model load, two network passes, ZoomOut) takes well over
    // the timeout
    let a = lumpy(4);
    let b = heatcorr::mesh::generate::bend(&a, -0.8);
    let (ma, mb) = (
        upload_ready(&c, &srv, off_text(&a)),
        upload_ready(&c, &srv, off_text(&b)),
    );
    let app = srv.server.as_ref().unwrap().app().clone();
    let done = || {
        app.match_cache.features(&ma, "default").is_some()
            && app.match_cache.features(&mb, "default").is_some()
    };
    assert!(!done(), "a cold cache");
    let cancelled = || {
        let m = c.get(srv.url("/metrics")).send().unwrap().text().unwrap();
        m.lines()
            .find_map(|l| l.strip_prefix("heatcorr_correspondences_cancelled_total "))
            .map_or(0.0, |v| v.trim().parse::<f64>().unwrap())
    };
    let cancelled_before = cancelled();
    let sent = Instant::now();
    let r = c
        .post(srv.url("/v1/correspondences"))
        .header("x-request-id", "slow-1")
        .json(&json!({"source": ma, "target": mb, "refine": "zoomout"}))
        .send()
        .unwrap();
    let answered = sent.elapsed();
    // read the slots before the cache: all slots free must mean the computation has ended
    let free_slots = app.match_slots.available_permits();
    let finished = done();
    assert_eq!(r.headers()["x-request-id"], "slow-1");
    let p = problem(r, 503);
    assert_eq!(p["detail"], "the request timed out", "{p}");
    assert_eq!(p["request_id"], "slow-1");
    assert_eq!(p["instance"], "/v1/correspondences");
    assert!(
        answered >= TIMEOUT && answered < TIMEOUT + Duration::from_secs(5),
        "answered after {answered:?}"
    );
    assert!(
        finished || free_slots < 2,
        "the timed-out computation still runs but gave its slot back"
    );
    // the features (shared through the cache) are finished in the background and cached; the
    // request's own part (the functional map, ZoomOut) is cancelled, and every slot is free again
    let start = Instant::now();
    while !(done() && app.match_slots.available_permits() == 2) {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the background computation did not finish"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        cancelled() - cancelled_before,
        1.0,
        "the timed-out request's computation was not cancelled"
    );
    eprintln!(
        "answered 503 after {answered:?}; the computation ended by {:?} after the request (still running when answered: {})",
        sent.elapsed(),
        !finished
    );
    ok_json(c.get(srv.url("/healthz")).send().unwrap(), 200, "Health");
    srv.stop();
    std::fs::remove_dir_all(data).ok();
}

// ---- connections and memory (issue 29 #8) ----

#[test]
fn slow_and_idle_connections_are_closed_and_counted() {
    use std::io::{Read, Write};
    let (data, models) = (temp_dir("conn-data"), temp_dir("conn-models"));
    let mut s = settings(&data, &models);
    s.header_read_timeout = Duration::from_secs(1);
    s.max_connections = 8;
    let srv = TestServer::start(s);
    let addr = srv.base.trim_start_matches("http://").to_string();
    // eight connections take every slot: four silent, four sending half a request head
    let mut held: Vec<std::net::TcpStream> = (0..8)
        .map(|i| {
            let mut t = std::net::TcpStream::connect(&addr).unwrap();
            if i % 2 == 1 {
                t.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
                    .unwrap();
            }
            t
        })
        .collect();
    std::thread::sleep(Duration::from_millis(200));
    // a ninth client waits in the backlog until the server has closed the held ones
    let start = Instant::now();
    let r = client().get(srv.url("/healthz")).send().unwrap();
    let waited = start.elapsed();
    assert_eq!(r.status(), 200);
    assert!(
        waited >= Duration::from_millis(500),
        "the ninth connection was served at once ({waited:?}): no connection limit"
    );
    assert!(waited < Duration::from_secs(5), "{waited:?}");
    for t in &mut held {
        t.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut buf = [0u8; 512];
        // closed by the server: end of stream (or a 408 answer, then the end)
        let n = t.read(&mut buf).unwrap_or(0);
        let text = String::from_utf8_lossy(&buf[..n]);
        assert!(n == 0 || text.starts_with("HTTP/1.1 408"), "{text}");
    }
    srv.stop();
}

#[test]
fn request_bodies_in_flight_are_bounded() {
    use std::io::Write;
    let (data, models) = (temp_dir("inflight-data"), temp_dir("inflight-models"));
    let mut s = settings(&data, &models);
    s.max_body_bytes = 64 * 1024;
    s.max_body_bytes_in_flight = 128 * 1024;
    let srv = TestServer::start(s);
    let addr = srv.base.trim_start_matches("http://").to_string();
    // two uploads that declare the largest body and send a little of it hold the whole budget
    let open_upload = || {
        let mut t = std::net::TcpStream::connect(&addr).unwrap();
        t.write_all(
            format!(
                "POST /v1/meshes HTTP/1.1\r\nHost: x\r\nContent-Length: {}\r\n\r\nOFF\n",
                64 * 1024
            )
            .as_bytes(),
        )
        .unwrap();
        t
    };
    let held = vec![open_upload(), open_upload()];
    std::thread::sleep(Duration::from_millis(300));
    let c = client();
    let r = c
        .post(srv.url("/v1/meshes"))
        .body(icosphere_off(1))
        .send()
        .unwrap();
    assert!(r.headers().contains_key("retry-after"));
    let p = problem(r, 503);
    assert!(
        p["detail"].as_str().unwrap().contains("request bodies"),
        "{p}"
    );
    // reads are not bounded by it
    assert_eq!(c.get(srv.url("/v1/meshes")).send().unwrap().status(), 200);
    drop(held);
    let start = Instant::now();
    loop {
        let r = c
            .post(srv.url("/v1/meshes"))
            .body(icosphere_off(1))
            .send()
            .unwrap();
        if r.status() == 201 {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "{}", r.status());
        std::thread::sleep(Duration::from_millis(50));
    }
    srv.stop();
}

#[test]
fn oversized_multipart_is_413_and_echoed_input_is_cut() {
    let (data, models) = (temp_dir("big-data"), temp_dir("big-models"));
    let mut s = settings(&data, &models);
    s.max_body_bytes = 2 << 20;
    let srv = TestServer::start(s);
    let c = client();
    // a chunked multipart body (no Content-Length, so the limit is met while the handler reads it)
    let mut body = Vec::new();
    body.extend_from_slice(
        b"--b\r\nContent-Disposition: form-data; name=\"source\"; filename=\"a.off\"\r\n\r\n",
    );
    body.extend(std::iter::repeat_n(b' ', 3 << 20));
    body.extend_from_slice(b"\r\n--b--\r\n");
    let mut request = b"POST /v1/correspondences HTTP/1.1\r\nHost: x\r\n\
        Content-Type: multipart/form-data; boundary=b\r\nTransfer-Encoding: chunked\r\n\r\n"
        .to_vec();
    for chunk in body.chunks(64 * 1024) {
        request.extend_from_slice(format!("{:x}\r\n", chunk.len()).as_bytes());
        request.extend_from_slice(chunk);
        request.extend_from_slice(b"\r\n");
    }
    request.extend_from_slice(b"0\r\n\r\n");
    let text = {
        use std::io::{Read, Write};
        let mut t = std::net::TcpStream::connect(srv.base.trim_start_matches("http://")).unwrap();
        t.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        // the server may answer and stop reading before the body has all been sent
        let _ = t.write_all(&request);
        let mut buf = Vec::new();
        let _ = t.read_to_end(&mut buf);
        String::from_utf8_lossy(&buf).to_string()
    };
    assert!(
        text.starts_with("HTTP/1.1 413"),
        "{}",
        &text[..text.len().min(400)]
    );
    assert!(text.contains("application/problem+json"), "{text}");
    // a one-megabyte id is echoed cut, and the answer keeps its problem fields
    let long = "x".repeat(1 << 20);
    let p = problem(
        c.post(srv.url("/v1/correspondences"))
            .json(&json!({"source": long, "target": "y"}))
            .send()
            .unwrap(),
        422,
    );
    assert!(p["detail"].as_str().unwrap().len() < 4096, "detail not cut");
    assert!(
        p["instance"].is_string() && p["request_id"].is_string(),
        "{p}"
    );
    srv.stop();
}

#[test]
fn oversized_request_heads_answer_414_and_431_problem_json() {
    let (data, models) = (temp_dir("head-data"), temp_dir("head-models"));
    let srv = TestServer::start(settings(&data, &models));
    let body_of = |text: &str| -> Value {
        let (head, body) = text.split_once("\r\n\r\n").expect("a head and a body");
        assert!(
            head.to_ascii_lowercase()
                .contains("content-type: application/problem+json"),
            "{head}"
        );
        serde_json::from_str(body).unwrap_or_else(|e| panic!("{e}: {body}"))
    };
    // a request target over the limit
    let long = format!(
        "GET /v1/meshes/{} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        "a".repeat(heatcorr::service::app::MAX_URI_BYTES)
    );
    let (status, text) = raw_http(&srv, long.as_bytes());
    assert_eq!(status, 414, "{text}");
    let p = body_of(&text);
    assert_eq!(p["status"], 414, "{p}");
    assert!(
        p["detail"].as_str().unwrap().contains("request target"),
        "{p}"
    );
    // too many header fields
    let mut many = String::from("GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n");
    for i in 0..=heatcorr::service::app::MAX_HEADER_FIELDS {
        many.push_str(&format!("x-h{i}: v\r\n"));
    }
    many.push_str("\r\n");
    let (status, text) = raw_http(&srv, many.as_bytes());
    assert_eq!(status, 431, "{text}");
    assert_eq!(body_of(&text)["status"], 431);
    // few fields, too many bytes
    let big = format!(
        "GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\nx-a: {}\r\nx-b: {}\r\n\r\n",
        "v".repeat(heatcorr::service::app::MAX_HEADER_BYTES / 2),
        "v".repeat(heatcorr::service::app::MAX_HEADER_BYTES / 2),
    );
    let (status, text) = raw_http(&srv, big.as_bytes());
    assert_eq!(status, 431, "{text}");
    assert!(body_of(&text)["detail"].as_str().unwrap().contains("bytes"));
    // just under every limit: served
    let fine = format!(
        "GET /healthz?{} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        "q".repeat(heatcorr::service::app::MAX_URI_BYTES - 20)
    );
    assert_eq!(raw_http(&srv, fine.as_bytes()).0, 200);
    srv.stop();
}

/// The listen backlog is `max_connections` (the kernel's default 128 drops SYNs in a burst of new
/// connections, whose clients then wait a second to retry), read back with `ss` (iproute2).
#[test]
fn the_listen_backlog_holds_max_connections() {
    let (data, models) = (temp_dir("backlog-data"), temp_dir("backlog-models"));
    let mut s = settings(&data, &models);
    s.max_connections = 1000;
    let srv = TestServer::start(s);
    let port = srv.base.rsplit(':').next().unwrap().to_string();
    let out = match std::process::Command::new("ss")
        .args(["-ltnH", &format!("sport = :{port}")])
        .output()
    {
        Ok(o) => String::from_utf8_lossy(&o.stdout).to_string(),
        Err(e) => {
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "ss (iproute2) is needed under CI: {e}"
            );
            crate::common::skip(&format!("ss (iproute2) is not installed: {e}"));
            return;
        }
    };
    // State Recv-Q Send-Q ...: a listening socket's Send-Q is its backlog
    let backlog: u32 = out
        .split_whitespace()
        .nth(2)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no listening socket on {port}: {out:?}"));
    let somaxconn: u32 = std::fs::read_to_string("/proc/sys/net/core/somaxconn")
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(4096);
    assert_eq!(backlog, 1000.min(somaxconn), "{out}");
    srv.stop();
}
