//! See the crate docs of `tests/hostile/main.rs`: metrics labels (item 7), browsers on other
//! origins and rebound names (item 9), connections after a refusal (item 10), tokens in logs
//! (item 11) and small protocol edges (item 13).

use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::time::Duration;

use futures_util::StreamExt;
use reqwest::{header, Method, StatusCode};
use serde_json::{json, Value};

#[allow(unused_imports)]
use crate::bin::*;
use crate::support::TempDir;

const ADMIN: &str = "admin-token-0123456789abcdef";
const WRITER: &str = "write-token-0123456789abcdef";

/// A tokens file with an admin and a writer.
fn tokens_file(dir: &TempDir) -> PathBuf {
    let p = dir.path().join("tokens.json");
    let doc = json!({"tokens": [
        {"token": ADMIN, "role": "admin", "owner": "ops"},
        {"token": WRITER, "role": "write", "owner": "lab"},
    ]});
    std::fs::write(&p, doc.to_string()).expect("tokens file");
    p
}

/// A response read off a raw socket.
#[derive(Debug)]
struct Raw {
    status: u16,
    /// Header names lowercased.
    headers: Vec<(String, String)>,
    body: Vec<u8>,
}

impl Raw {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_str())
    }

    fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or(Value::Null)
    }
}

/// Reads one response (head, then a `Content-Length` body) from `s`; `None` when the
/// connection ends or fails first.
fn read_response(s: &mut TcpStream) -> Option<Raw> {
    let mut buf = Vec::new();
    let mut byte = [0u8; 4096];
    let head_end = loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break i + 4;
        }
        match s.read(&mut byte) {
            Ok(0) | Err(_) => return None,
            Ok(n) => buf.extend_from_slice(&byte[..n]),
        }
    };
    let head = String::from_utf8_lossy(&buf[..head_end]).into_owned();
    let mut lines = head.split("\r\n");
    let status = lines.next()?.split(' ').nth(1)?.parse().ok()?;
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(n, v)| (n.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    let len: usize = headers
        .iter()
        .find(|(n, _)| n == "content-length")
        .and_then(|(_, v)| v.parse().ok())
        .unwrap_or(0);
    let mut body = buf[head_end..].to_vec();
    while body.len() < len {
        match s.read(&mut byte) {
            Ok(0) | Err(_) => return None,
            Ok(n) => body.extend_from_slice(&byte[..n]),
        }
    }
    body.truncate(len);
    Some(Raw {
        status,
        headers,
        body,
    })
}

fn connect(port: u16) -> TcpStream {
    let s = TcpStream::connect(("127.0.0.1", port)).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    s.set_write_timeout(Some(Duration::from_secs(30))).unwrap();
    s
}

/// One request on a fresh connection, written whole, then its response.
fn raw(port: u16, request: &[u8]) -> Raw {
    let mut s = connect(port);
    s.write_all(request).expect("write");
    read_response(&mut s).expect("a response")
}

/// The values of label `label` in a Prometheus exposition.
fn label_values(text: &str, label: &str) -> BTreeSet<String> {
    let key = format!("{label}=\"");
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let i = l.find(&key)? + key.len();
            Some(l[i..].split('"').next()?.to_string())
        })
        .collect()
}

/// Item 7: thousands of made-up methods (and paths), with and without tokens and a rate
/// limit, leave `/metrics` small: every `method` label is a standard method or `other`, every
/// `route` a template or `unmatched`.
#[tokio::test]
async fn item7_made_up_methods_do_not_grow_the_metrics() {
    for secured in [false, true] {
        let dir = TempDir::new("hostile-http-7");
        let tokens = tokens_file(&dir);
        let tokens = tokens.to_str().unwrap();
        let mut args = vec!["--no-persist"];
        if secured {
            args.extend(["--tokens", tokens, "--rate-limit", "50"]);
        }
        let s = Slamd::start(&dir, &args).await;
        let http = reqwest::Client::new();
        let url = s.url();
        let sent = futures_util::stream::iter(0..3000u64)
            .map(|i| {
                let http = http.clone();
                let url = url.clone();
                async move {
                    // Distinct tokens every time, as an attacker would make them up.
                    let m = format!("M{:X}", i.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 20);
                    let method = Method::from_bytes(m.as_bytes()).unwrap();
                    let path = match i % 3 {
                        0 => "/v1/sessions".to_string(),
                        1 => format!("/v1/sessions/{i}/pose"),
                        _ => format!("/no/such/route/{i}"),
                    };
                    let mut req = http.request(method, format!("{url}{path}"));
                    if i % 2 == 0 {
                        req = req.bearer_auth(WRITER);
                    }
                    req.send().await.map(|r| r.status()).ok()
                }
            })
            .buffer_unordered(8)
            .collect::<Vec<_>>()
            .await;
        assert!(
            sent.iter().filter(|r| r.is_some()).count() > 2900,
            "requests failed"
        );
        let text = http
            .get(format!("{url}/metrics"))
            .bearer_auth(ADMIN)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        let methods = label_values(&text, "method");
        let known: BTreeSet<String> = [
            "GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "CONNECT", "TRACE", "other",
        ]
        .iter()
        .map(|m| m.to_string())
        .collect();
        let unknown: Vec<&String> = methods.difference(&known).collect();
        assert!(
            unknown.is_empty() && methods.contains("other"),
            "{} method labels outside the closed set, e.g. {:?}",
            unknown.len(),
            &unknown[..unknown.len().min(5)]
        );
        let routes = label_values(&text, "route");
        assert!(
            routes
                .iter()
                .all(|r| r == "unmatched" || r.starts_with('/'))
                && !routes.iter().any(|r| r.contains("such")),
            "route labels {routes:?}"
        );
        assert!(
            text.len() < 64 * 1024,
            "/metrics is {} bytes after made-up methods (secured: {secured})",
            text.len()
        );
    }
}

/// Item 9: a page on another origin cannot change anything on an open server, neither with a
/// preflighted `DELETE` nor with a "simple" `text/plain` POST; the same origin can.
#[tokio::test]
async fn item9_a_foreign_page_cannot_write() {
    let dir = TempDir::new("hostile-http-9a");
    let s = Slamd::start(&dir, &["--no-persist"]).await;
    let id = s
        .client
        .create_session(&Default::default())
        .await
        .expect("create")
        .id;
    let http = reqwest::Client::new();
    let url = s.url();
    for origin in ["http://evil.example", "null", "http://127.0.0.1:1"] {
        let r = http
            .delete(format!("{url}/v1/sessions/{id}"))
            .header(header::ORIGIN, origin)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::FORBIDDEN, "DELETE from {origin}");
        let p: Value = r.json().await.unwrap();
        assert_eq!(p["code"], "origin_not_allowed");
        let r = http
            .post(format!("{url}/v1/sessions"))
            .header(header::ORIGIN, origin)
            .header(header::CONTENT_TYPE, "text/plain")
            .body("{}")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::FORBIDDEN, "POST from {origin}");
    }
    let list = s.client.list_sessions().await.unwrap();
    assert_eq!(list.count, 1, "a refused page changed the sessions");
    // The server's own pages (the dashboard) may.
    let r = http
        .delete(format!("{url}/v1/sessions/{id}"))
        .header(header::ORIGIN, url.as_str())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::NO_CONTENT);
}

/// Item 9: no CORS headers for a foreign page, on a preflight or on a read.
#[tokio::test]
async fn item9_no_cors_for_a_foreign_origin() {
    let dir = TempDir::new("hostile-http-9b");
    let s = Slamd::start(&dir, &["--no-persist"]).await;
    let http = reqwest::Client::new();
    let url = s.url();
    let pre = http
        .request(Method::OPTIONS, format!("{url}/v1/sessions/x"))
        .header(header::ORIGIN, "http://evil.example")
        .header(header::ACCESS_CONTROL_REQUEST_METHOD, "DELETE")
        .send()
        .await
        .unwrap();
    assert!(
        pre.headers()
            .get(header::ACCESS_CONTROL_ALLOW_ORIGIN)
            .is_none(),
        "preflight from a foreign origin allowed: {:?}",
        pre.headers()
    );
    let get = http
        .get(format!("{url}/v1/sessions"))
        .header(header::ORIGIN, "http://evil.example")
        .send()
        .await
        .unwrap();
    assert!(get
        .headers()
        .get(header::ACCESS_CONTROL_ALLOW_ORIGIN)
        .is_none());
}

/// Item 9: DNS rebinding: a server without tokens answers loopback names only; with tokens
/// any name is served.
#[tokio::test]
async fn item9_rebound_host_refused_without_tokens() {
    let dir = TempDir::new("hostile-http-9c");
    let s = Slamd::start(&dir, &["--no-persist"]).await;
    let req = |host: &str| format!("GET /v1/sessions HTTP/1.1\r\nHost: {host}\r\n\r\n");
    let port = s.port;
    for host in [format!("evil.example:{port}"), "evil.example".into()] {
        let r = raw(port, req(&host).as_bytes());
        assert_eq!(r.status, 403, "Host {host}");
        assert_eq!(r.header("content-type"), Some("application/problem+json"));
        assert_eq!(r.json()["code"], "host_not_allowed");
    }
    for host in [
        format!("localhost:{port}"),
        format!("127.0.0.1:{port}"),
        format!("[::1]:{port}"),
    ] {
        assert_eq!(raw(port, req(&host).as_bytes()).status, 200, "Host {host}");
    }
    drop(s);

    let dir = TempDir::new("hostile-http-9c-tokens");
    let tokens = tokens_file(&dir);
    let s = Slamd::start(
        &dir,
        &["--no-persist", "--tokens", tokens.to_str().unwrap()],
    )
    .await;
    let r = raw(
        s.port,
        format!(
            "GET /v1/sessions HTTP/1.1\r\nHost: slam.lab.example\r\nAuthorization: Bearer {WRITER}\r\n\r\n"
        )
        .as_bytes(),
    );
    assert_eq!(r.status, 200);
}

/// Item 9: an origin given with `--cors-origin` (or `SLAMD_CORS_ORIGINS`) gets CORS headers
/// and may write; others still get none.
#[tokio::test]
async fn item9_listed_origins_get_cors() {
    let dash = "http://dash.example:3000";
    let dir = TempDir::new("hostile-http-9d");
    let by_flag = Slamd::start(&dir, &["--no-persist", "--cors-origin", dash]).await;
    let dir2 = TempDir::new("hostile-http-9d-env");
    let by_env = Slamd::start_with_env(
        &dir2,
        &["--no-persist"],
        &[(
            "SLAMD_CORS_ORIGINS",
            "https://other.example,http://dash.example:3000",
        )],
    )
    .await;
    let http = reqwest::Client::new();
    for s in [&by_flag, &by_env] {
        let url = s.url();
        let id = s
            .client
            .create_session(&Default::default())
            .await
            .unwrap()
            .id;
        let pre = http
            .request(Method::OPTIONS, format!("{url}/v1/sessions/{id}"))
            .header(header::ORIGIN, dash)
            .header(header::ACCESS_CONTROL_REQUEST_METHOD, "DELETE")
            .header(header::ACCESS_CONTROL_REQUEST_HEADERS, "authorization")
            .send()
            .await
            .unwrap();
        let h = pre.headers();
        assert_eq!(
            h.get(header::ACCESS_CONTROL_ALLOW_ORIGIN)
                .and_then(|v| v.to_str().ok()),
            Some(dash)
        );
        let methods = h
            .get(header::ACCESS_CONTROL_ALLOW_METHODS)
            .and_then(|v| v.to_str().ok())
            .unwrap_or_default();
        assert!(methods.contains("DELETE"), "{methods}");
        let pre = http
            .request(Method::OPTIONS, format!("{url}/v1/sessions/{id}"))
            .header(header::ORIGIN, "http://evil.example")
            .header(header::ACCESS_CONTROL_REQUEST_METHOD, "DELETE")
            .send()
            .await
            .unwrap();
        assert!(pre
            .headers()
            .get(header::ACCESS_CONTROL_ALLOW_ORIGIN)
            .is_none());
        let del = http
            .delete(format!("{url}/v1/sessions/{id}"))
            .header(header::ORIGIN, dash)
            .send()
            .await
            .unwrap();
        assert_eq!(del.status(), StatusCode::NO_CONTENT);
        assert_eq!(
            del.headers()
                .get(header::ACCESS_CONTROL_ALLOW_ORIGIN)
                .and_then(|v| v.to_str().ok()),
            Some(dash)
        );
    }
    let (status, log) =
        Slamd::start_expecting_failure(&dir, &["--no-persist", "--cors-origin", "*"]);
    assert!(!status.success() && log.contains("--cors-origin"), "{log}");
}

/// Sends `head` announcing a `body_len`-byte body on a keep-alive connection, expects an
/// early refusal `status`, then: either the refusal said `Connection: close` (and the server
/// closes), or a second request on the same connection is answered.
fn refusal_then_reuse(port: u16, head: &str, body_len: usize, status: u16) {
    let mut s = connect(port);
    let mut w = s.try_clone().unwrap();
    let request = format!("{head}Content-Length: {body_len}\r\n\r\n");
    // The body is written beside the read: a server that refuses early stops reading it.
    let writer = std::thread::spawn(move || {
        let _ = w.write_all(request.as_bytes());
        let _ = w.write_all(&vec![b' '; body_len]);
    });
    let r = read_response(&mut s).expect("a response to the first request");
    assert_eq!(
        r.status,
        status,
        "{head}: {:?}",
        String::from_utf8_lossy(&r.body)
    );
    let _ = writer.join();
    if r.header("connection") == Some("close") {
        let mut rest = Vec::new();
        let _ = s.read_to_end(&mut rest);
        return;
    }
    let again = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n";
    let second = s.write_all(again).ok().and_then(|()| read_response(&mut s));
    assert!(
        second.is_some_and(|r| r.status == 200),
        "{head}: answered {status} without `Connection: close`, then dropped the connection"
    );
}

/// Item 10: refusals before the body is read (401, 403, 429, 413) leave no half-dead
/// keep-alive connection behind.
#[tokio::test]
async fn item10_refusals_of_unread_bodies_say_connection_close() {
    let dir = TempDir::new("hostile-http-10");
    let tokens = tokens_file(&dir);
    let s = Slamd::start(
        &dir,
        &[
            "--no-persist",
            "--tokens",
            tokens.to_str().unwrap(),
            "--max-body-bytes",
            "1000000",
        ],
    )
    .await;
    let port = s.port;
    let host = "Host: 127.0.0.1\r\n";
    tokio::task::spawn_blocking(move || {
        let post = format!("POST /v1/sessions HTTP/1.1\r\n{host}");
        refusal_then_reuse(port, &post, 100_000, 401);
        refusal_then_reuse(
            port,
            &format!("{post}Authorization: Bearer nope-nope-nope-nope\r\n"),
            100_000,
            401,
        );
        let metrics = format!("POST /metrics HTTP/1.1\r\n{host}Authorization: Bearer {WRITER}\r\n");
        refusal_then_reuse(port, &metrics, 100_000, 403);
        let auth = format!("{post}Authorization: Bearer {WRITER}\r\n");
        refusal_then_reuse(port, &auth, 2_000_000, 413);
        let foreign = format!("{auth}Origin: http://evil.example\r\n");
        refusal_then_reuse(port, &foreign, 100_000, 403);
        // A small body, read or drained: the connection is reused either way.
        refusal_then_reuse(port, &post, 10, 401);
    })
    .await
    .unwrap();
    drop(s);

    // And a rate limit's 429.
    let dir = TempDir::new("hostile-http-10-rate");
    let s = Slamd::start(
        &dir,
        &["--no-persist", "--rate-limit", "1", "--rate-burst", "1"],
    )
    .await;
    let port = s.port;
    tokio::task::spawn_blocking(move || {
        let post = "POST /v1/sessions HTTP/1.1\r\nHost: 127.0.0.1\r\n";
        // The first may pass (the health checks of the start may have used the burst).
        let _ = raw(
            port,
            format!("{post}Content-Length: 2\r\n\r\n{{}}").as_bytes(),
        );
        refusal_then_reuse(port, post, 100_000, 429);
    })
    .await
    .unwrap();
}

/// Item 11: a token under another spelling of `access_token` is taken off the URI before
/// anything logs it, even at DEBUG with request traces on.
#[tokio::test]
async fn item11_token_spellings_never_reach_the_log() {
    let dir = TempDir::new("hostile-http-11");
    let tokens = tokens_file(&dir);
    let s = Slamd::start_with_env(
        &dir,
        &["--no-persist", "--tokens", tokens.to_str().unwrap()],
        &[("RUST_LOG", "slamd=debug,tower_http=debug")],
    )
    .await;
    let spellings = [
        "access_token",
        "ACCESS_TOKEN",
        "Access_Token",
        "access_token[]",
        "access_token%5B%5D",
        "access%5Ftoken",
        "%61ccess_token",
        "access_token[0]",
    ];
    let mut secrets = Vec::new();
    for (i, name) in spellings.iter().enumerate() {
        for (j, (method, path)) in [
            ("GET", "/v1/sessions"),
            ("POST", "/v1/sessions"),
            ("GET", "/no/such/route"),
            ("BREW", "/v1/sessions"),
        ]
        .iter()
        .enumerate()
        {
            let secret = format!("S3cr3tValue{i}x{j}zz");
            let req = format!(
                "{method} {path}?x=1&{name}={secret} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 0\r\n\r\n"
            );
            let r = raw(s.port, req.as_bytes());
            assert!(r.status >= 400, "{name} on {method} {path}: {}", r.status);
            secrets.push(secret);
        }
    }
    // The exact spelling still works as a token.
    let r = raw(
        s.port,
        format!("GET /v1/sessions?access_token={WRITER} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            .as_bytes(),
    );
    assert_eq!(r.status, 200);
    secrets.push(WRITER.to_string());
    tokio::time::sleep(Duration::from_millis(300)).await;
    let log = s.log();
    assert!(
        log.contains("/v1/sessions?x=1"),
        "the requests were not traced; the test would prove nothing:\n{log}"
    );
    for secret in &secrets {
        assert!(!log.contains(secret.as_str()), "{secret} is in the log");
    }
}

/// Item 13: `/map` and `/stats` (and every other route without parameters) refuse unknown
/// query parameters as the routes with parameters do; a query token is still fine.
#[tokio::test]
async fn item13_routes_without_parameters_refuse_unknown_ones() {
    let dir = TempDir::new("hostile-http-13b");
    let s = Slamd::start(&dir, &["--no-persist"]).await;
    let id = s
        .client
        .create_session(&Default::default())
        .await
        .unwrap()
        .id;
    let http = reqwest::Client::new();
    let url = s.url();
    for path in [
        format!("/v1/sessions/{id}/map"),
        format!("/v1/sessions/{id}/stats"),
        format!("/v1/sessions/{id}"),
        format!("/v1/sessions/{id}/export"),
        "/v1/sessions".to_string(),
    ] {
        let r = http
            .get(format!("{url}{path}?bogus=1"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::BAD_REQUEST, "{path}?bogus=1");
        let p: Value = r.json().await.unwrap();
        assert_eq!(p["code"], "invalid_query", "{path}");
        let r = http
            .get(format!(
                "{url}{path}?access_token=ignored-on-an-open-server"
            ))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK, "{path}?access_token=");
    }
}

/// Item 13: landmark names are limited in characters, as the message says, not bytes.
#[tokio::test]
async fn item13_landmark_names_are_counted_in_characters() {
    let dir = TempDir::new("hostile-http-13c");
    let s = Slamd::start(&dir, &["--no-persist"]).await;
    let id = s
        .client
        .create_session(&Default::default())
        .await
        .unwrap()
        .id;
    let post = |name: String| {
        let http = reqwest::Client::new();
        let url = format!("{}/v1/sessions/{id}/steps", s.url());
        async move {
            let body = json!({"steps": [{"observations": [
                {"range": 5.0, "bearing": 0.1, "landmark": name}
            ]}]});
            let r = http.post(url).json(&body).send().await.unwrap();
            let status = r.status();
            (status, r.json::<Value>().await.unwrap())
        }
    };
    // 128 characters of two bytes each: 256 bytes.
    let (status, body) = post("é".repeat(128)).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    let (status, body) = post("é".repeat(129)).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert_eq!(body["code"], "invalid_landmark_name");
    assert!(body["detail"].as_str().unwrap().contains("characters"));
}

/// Item 13: a problem's `detail` does not echo an 8 MiB field name.
#[tokio::test]
async fn item13_details_do_not_echo_huge_input() {
    let dir = TempDir::new("hostile-http-13d");
    let s = Slamd::start(&dir, &["--no-persist"]).await;
    let huge = "F".repeat(8 << 20);
    let http = reqwest::Client::new();
    for body in [
        format!("{{\"{huge}\": 1}}"),
        format!("{{\"motion\": {{\"{huge}\": 1}}}}"),
    ] {
        let r = http
            .post(format!("{}/v1/sessions", s.url()))
            .header(header::CONTENT_TYPE, "application/json")
            .body(body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let text = r.text().await.unwrap();
        assert!(text.len() < 4096, "a {}-byte problem", text.len());
        let p: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(p["code"], "invalid_body");
        assert!(p["detail"].as_str().unwrap().contains("expected"), "{p}");
    }
    assert_eq!(s.client.list_sessions().await.unwrap().count, 0);
}

/// Item 13: `{"steps": []}` is refused (422 `empty_batch`): it is not counted as a batch and
/// leaves no journal record, so the session is the same before and after a restart.
#[tokio::test]
async fn item13_an_empty_batch_is_refused() {
    let dir = TempDir::new("hostile-http-13e");
    let s = Slamd::start(&dir, &[]).await;
    let id = s
        .client
        .create_session(&Default::default())
        .await
        .unwrap()
        .id;
    let http = reqwest::Client::new();
    let r = http
        .post(format!("{}/v1/sessions/{id}/steps", s.url()))
        .json(&json!({"steps": []}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["code"], "empty_batch");
    let stats = s.client.get_stats(&id).await.unwrap();
    assert_eq!((stats.batches, stats.version), (0, 0), "{stats:?}");
    let metrics = s.client.metrics().await.unwrap();
    assert!(metrics.contains("\nslamd_batches_total 0\n"), "{metrics}");
    s.kill();
    let s = Slamd::start(&dir, &[]).await;
    assert_eq!(s.client.get_stats(&id).await.unwrap().batches, 0);
}

/// Item 13: a request head hyper cannot parse (a 1 MiB path: 431; a malformed request line:
/// 400) is answered with problem+json too, not an empty body.
#[tokio::test]
async fn item13_unparsable_heads_get_problem_json() {
    let dir = TempDir::new("hostile-http-13a");
    let s = Slamd::start(&dir, &["--no-persist"]).await;
    let port = s.port;
    tokio::task::spawn_blocking(move || {
        for (request, status, code) in [
            (
                format!(
                    "GET /{} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n",
                    "a".repeat(1 << 20)
                ),
                431,
                "headers_too_large",
            ),
            (
                "GET /v1/sessions HTTP/1.1\r\nHost: 127.0.0.1\r\nBad Header\r\n\r\n".to_string(),
                400,
                "bad_request",
            ),
        ] {
            let mut sock = connect(port);
            let mut w = sock.try_clone().unwrap();
            let writer = std::thread::spawn(move || {
                let _ = w.write_all(request.as_bytes());
            });
            let r = read_response(&mut sock).expect("an answer");
            let _ = writer.join();
            assert_eq!(r.status, status);
            assert_eq!(r.header("content-type"), Some("application/problem+json"));
            assert_eq!(
                r.json()["code"],
                code,
                "{:?}",
                String::from_utf8_lossy(&r.body)
            );
        }
    })
    .await
    .unwrap();
    // The server still serves.
    s.client.health().await.expect("healthy");
}
