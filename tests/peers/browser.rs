//! The harness of the browser tests ([`super::dashboard`], [`super::dashboard_window`]): a
//! real server on 127.0.0.1 and headless Chromium driven over the W3C WebDriver protocol
//! (chromedriver, spoken to directly with reqwest).
//!
//! Needs Debian's `chromium` and `chromium-driver` (`apt-get install -y chromium
//! chromium-driver`); a browser test fails when they are missing, unless
//! `SLAMD_SKIP_BROWSER=1` is set, in which case it says loudly that it skipped. Other paths:
//! `SLAMD_CHROMIUM`, `SLAMD_CHROMEDRIVER`. Screenshots go to `target/dashboard*.png`.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use slamd::client::SlamClient;
use slamd::server::{serve_state, ServerConfig};
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

pub(super) const WAIT: Duration = Duration::from_secs(30);

// ---------------------------------------------------------------------------- the server

pub(super) struct Server {
    pub(super) addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    handle: JoinHandle<std::io::Result<()>>,
}

/// Binds `addr` (retrying while a just-stopped server still holds it) and serves on it.
pub(super) async fn start_server(addr: SocketAddr) -> Server {
    start_server_with(addr, ServerConfig::default()).await
}

pub(super) async fn start_server_with(addr: SocketAddr, config: ServerConfig) -> Server {
    let deadline = Instant::now() + Duration::from_secs(10);
    let listener = loop {
        match TcpListener::bind(addr).await {
            Ok(l) => break l,
            Err(e) if Instant::now() < deadline => {
                eprintln!("rebinding {addr}: {e}; retrying");
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("bind {addr}: {e}"),
        }
    };
    let addr = listener.local_addr().expect("addr");
    let state = config.app_state();
    let (tx, rx) = oneshot::channel::<()>();
    let handle = tokio::spawn(serve_state(listener, state, async {
        let _ = rx.await;
    }));
    Server {
        addr,
        stop: Some(tx),
        handle,
    }
}

impl Server {
    pub(super) fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    pub(super) async fn stop(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if tokio::time::timeout(Duration::from_secs(15), &mut self.handle)
            .await
            .is_err()
        {
            eprintln!("server did not stop gracefully within 15 s; aborting it");
            self.handle.abort();
            let _ = (&mut self.handle).await;
        }
    }
}

pub(super) fn http() -> reqwest::Client {
    reqwest::Client::builder()
        .no_proxy()
        .timeout(Duration::from_secs(60))
        .build()
        .expect("reqwest client")
}

pub(super) fn client(server: &Server) -> SlamClient {
    SlamClient::with_client(http(), server.url())
}

// ---------------------------------------------------------------------------- WebDriver

/// Where screenshots go: the cargo target directory.
pub(super) fn target_dir() -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("target"))
}

/// The browser binaries, or `None` when the test is explicitly skipped.
pub(super) fn browser_binaries() -> Option<(PathBuf, PathBuf)> {
    if std::env::var("SLAMD_SKIP_BROWSER").is_ok_and(|v| v == "1") {
        // Straight to the process's stderr: the test harness captures `eprintln!` of passing
        // tests, and a skip must not go unnoticed.
        let bar = "!".repeat(78);
        let _ = writeln!(
            std::io::stderr(),
            "\n{bar}\n!! SKIPPED: the dashboard browser test (SLAMD_SKIP_BROWSER=1).\n\
             !! The dashboard was NOT checked in a browser. Unset SLAMD_SKIP_BROWSER and\n\
             !! install chromium and chromium-driver to run it.\n{bar}\n"
        );
        return None;
    }
    let chromium = PathBuf::from(
        std::env::var("SLAMD_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into()),
    );
    let driver = PathBuf::from(
        std::env::var("SLAMD_CHROMEDRIVER").unwrap_or_else(|_| "/usr/bin/chromedriver".into()),
    );
    let missing: Vec<String> = [&chromium, &driver]
        .iter()
        .filter(|p| !p.is_file())
        .map(|p| p.display().to_string())
        .collect();
    assert!(
        missing.is_empty(),
        "the dashboard browser test needs headless Chromium and chromedriver, but {} not found.\n\
         Install them with:  apt-get update && apt-get install -y chromium chromium-driver\n\
         (or point SLAMD_CHROMIUM / SLAMD_CHROMEDRIVER at them; SLAMD_SKIP_BROWSER=1 skips this \
         test, loudly).",
        missing.join(" and ")
    );
    Some((chromium, driver))
}

pub(super) fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("free port")
        .port()
}

/// chromedriver and its browser session; both are ended on drop, even when a check panics.
struct Driver {
    child: Child,
    port: u16,
    session: Option<String>,
    profile: PathBuf,
}

impl Drop for Driver {
    fn drop(&mut self) {
        if let Some(s) = self.session.take() {
            // Blocking, dependency-free DELETE: this also runs while unwinding from a panic.
            if let Ok(mut sock) = TcpStream::connect(("127.0.0.1", self.port)) {
                let _ = sock.set_read_timeout(Some(Duration::from_secs(10)));
                let _ = write!(
                    sock,
                    "DELETE /session/{s} HTTP/1.1\r\nHost: 127.0.0.1:{}\r\nConnection: close\r\nContent-Length: 0\r\n\r\n",
                    self.port
                );
                let _ = sock.read_to_end(&mut Vec::new());
            }
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.profile);
    }
}

pub(super) struct Browser {
    http: reqwest::Client,
    base: String,
    session: String,
    driver: Driver,
}

const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

impl Browser {
    pub(super) async fn launch(chromium: &Path, chromedriver: &Path) -> Browser {
        let port = free_port();
        let log = std::fs::File::create(target_dir().join("dashboard-chromedriver.log"))
            .expect("log file");
        let child = Command::new(chromedriver)
            .arg(format!("--port={port}"))
            .stdin(Stdio::null())
            .stdout(log.try_clone().expect("log"))
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("start {}: {e}", chromedriver.display()));
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let profile =
            std::env::temp_dir().join(format!("slamd-dashboard-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&profile).expect("profile dir");
        let mut driver = Driver {
            child,
            port,
            session: None,
            profile,
        };
        let http = http();
        let base = format!("http://127.0.0.1:{port}");

        let deadline = Instant::now() + WAIT;
        loop {
            let ready = match http.get(format!("{base}/status")).send().await {
                Ok(r) => r
                    .json::<Value>()
                    .await
                    .ok()
                    .and_then(|v| v["value"]["ready"].as_bool()),
                Err(_) => None,
            };
            if ready == Some(true) {
                break;
            }
            if let Ok(Some(status)) = driver.child.try_wait() {
                panic!("chromedriver exited with {status}; see target/dashboard-chromedriver.log");
            }
            assert!(
                Instant::now() < deadline,
                "chromedriver did not become ready on port {port}"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }

        let args = [
            "--headless=new".to_string(),
            "--no-sandbox".into(),
            "--disable-gpu".into(),
            "--disable-dev-shm-usage".into(),
            "--disable-quic".into(),
            "--no-first-run".into(),
            "--disable-background-networking".into(),
            "--disable-component-update".into(),
            "--disable-sync".into(),
            "--no-proxy-server".into(),
            "--window-size=1440,900".into(),
            "--force-device-scale-factor=1".into(),
            format!("--user-data-dir={}", driver.profile.display()),
        ];
        let caps = json!({
            "capabilities": {
                "alwaysMatch": {
                    "browserName": "chrome",
                    "goog:chromeOptions": { "binary": chromium, "args": args }
                }
            }
        });
        let res: Value = http
            .post(format!("{base}/session"))
            .json(&caps)
            .send()
            .await
            .expect("new session")
            .json()
            .await
            .expect("new session json");
        let session = res["value"]["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("chromedriver refused a session: {res}"))
            .to_string();
        driver.session = Some(session.clone());
        Browser {
            http,
            base,
            session,
            driver,
        }
    }

    pub(super) async fn call(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<Value>,
    ) -> Value {
        let url = format!("{}/session/{}{path}", self.base, self.session);
        let mut rb = self.http.request(method.clone(), &url);
        if let Some(b) = body {
            rb = rb.json(&b);
        }
        let res = rb
            .send()
            .await
            .unwrap_or_else(|e| panic!("{method} {path}: {e}"));
        let status = res.status();
        let v: Value = res
            .json()
            .await
            .unwrap_or_else(|e| panic!("{method} {path}: {e}"));
        assert!(
            status.is_success(),
            "WebDriver {method} {path}: {status} {v}"
        );
        v["value"].clone()
    }

    pub(super) async fn goto(&self, url: &str) {
        self.call(reqwest::Method::POST, "/url", Some(json!({ "url": url })))
            .await;
    }

    pub(super) async fn js(&self, script: &str) -> Value {
        self.call(
            reqwest::Method::POST,
            "/execute/sync",
            Some(json!({ "script": script, "args": [] })),
        )
        .await
    }

    pub(super) async fn find(&self, css: &str) -> String {
        let v = self
            .call(
                reqwest::Method::POST,
                "/element",
                Some(json!({ "using": "css selector", "value": css })),
            )
            .await;
        v[ELEMENT]
            .as_str()
            .unwrap_or_else(|| panic!("no element {css}: {v}"))
            .to_string()
    }

    pub(super) async fn click(&self, css: &str) {
        let e = self.find(css).await;
        self.call(
            reqwest::Method::POST,
            &format!("/element/{e}/click"),
            Some(json!({})),
        )
        .await;
    }

    /// Clicks a session's name in the list, once the list shows it.
    pub(super) async fn open_session(&self, id: &str) {
        let css = format!("[data-session-id=\"{id}\"] .name");
        self.wait_for(
            &format!("session {id} listed"),
            &format!(
                "return !!document.querySelector('{}');",
                css.replace('\'', "\\'")
            ),
        )
        .await;
        self.click(&css).await;
    }

    /// Types `text` into the element `css`, key by key, as a person would.
    pub(super) async fn type_into(&self, css: &str, text: &str) {
        let e = self.find(css).await;
        self.call(
            reqwest::Method::POST,
            &format!("/element/{e}/value"),
            Some(json!({ "text": text })),
        )
        .await;
    }

    pub(super) async fn text(&self, css: &str) -> String {
        let e = self.find(css).await;
        let v = self
            .call(reqwest::Method::GET, &format!("/element/{e}/text"), None)
            .await;
        v.as_str().unwrap_or_default().to_string()
    }

    /// Waits until the text of `css` is `expected`, or fails with the text it last had. The
    /// page writes its texts once per animation frame (`markUi`), so a text read right after
    /// the state it shows was seen in `slamdDebug` can still be the previous frame's.
    pub(super) async fn assert_text(&self, css: &str, expected: &str) {
        let deadline = Instant::now() + WAIT;
        loop {
            let text = self.text(css).await;
            if text == expected {
                return;
            }
            if Instant::now() > deadline {
                let dbg = self.debug().await;
                panic!("{css}: text {text:?}, expected {expected:?}\nslamdDebug: {dbg}");
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Drags the mouse from the centre of `css` by (dx, dy), then turns the wheel there.
    pub(super) async fn drag_and_wheel(&self, css: &str, dx: i64, dy: i64, wheel: i64) {
        let e = self.find(css).await;
        let origin = json!({ ELEMENT: e });
        let drag = json!({ "actions": [{
            "type": "pointer", "id": "mouse", "parameters": { "pointerType": "mouse" },
            "actions": [
                { "type": "pointerMove", "duration": 0, "origin": origin, "x": 0, "y": 0 },
                { "type": "pointerDown", "button": 0 },
                { "type": "pointerMove", "duration": 150, "origin": "pointer", "x": dx, "y": dy },
                { "type": "pointerUp", "button": 0 }
            ]
        }]});
        self.call(reqwest::Method::POST, "/actions", Some(drag))
            .await;
        if wheel != 0 {
            let scroll = json!({ "actions": [{
                "type": "wheel", "id": "wheel",
                "actions": [{ "type": "scroll", "origin": origin, "x": 0, "y": 0, "deltaX": 0, "deltaY": wheel, "duration": 0 }]
            }]});
            self.call(reqwest::Method::POST, "/actions", Some(scroll))
                .await;
        }
        self.call(reqwest::Method::DELETE, "/actions", None).await;
    }

    pub(super) async fn debug(&self) -> Value {
        self.js("return JSON.parse(JSON.stringify(window.slamdDebug || null));")
            .await
    }

    pub(super) async fn screenshot(&self, name: &str) -> PathBuf {
        let v = self.call(reqwest::Method::GET, "/screenshot", None).await;
        let png = base64_decode(v.as_str().expect("base64 screenshot"));
        assert!(png.starts_with(b"\x89PNG"), "screenshot is not a PNG");
        let path = target_dir().join(name);
        std::fs::write(&path, png).expect("write screenshot");
        eprintln!("screenshot: {}", path.display());
        path
    }

    /// Runs `script` until it returns something truthy, or fails with the page's state.
    pub(super) async fn wait_for(&self, what: &str, script: &str) -> Value {
        let deadline = Instant::now() + WAIT;
        loop {
            let v = self.js(script).await;
            let truthy = match &v {
                Value::Null => false,
                Value::Bool(b) => *b,
                Value::Number(n) => n.as_f64() != Some(0.0),
                Value::String(s) => !s.is_empty(),
                _ => true,
            };
            if truthy {
                return v;
            }
            if Instant::now() > deadline {
                let dbg = self.debug().await;
                let _ = self.screenshot("dashboard-failure.png").await;
                panic!("timed out waiting for: {what}\nlast value: {v}\nslamdDebug: {dbg}");
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    pub(super) async fn quit(mut self) {
        let _ = self.call(reqwest::Method::DELETE, "", None).await;
        self.driver.session = None;
    }
}

/// The page's `slamdDebug` (see [`Browser::debug`]) recorded no script error.
pub(super) fn assert_no_page_errors(debug: &Value) {
    assert!(
        debug["errors"].as_array().is_some_and(|e| e.is_empty()),
        "page errors: {}",
        debug["errors"]
    );
}

pub(super) fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| -> Option<u32> {
        Some(match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return None,
        } as u32)
    };
    let mut out = Vec::with_capacity(s.len() * 3 / 4);
    let (mut acc, mut bits) = (0u32, 0u32);
    for v in s.bytes().filter_map(val) {
        acc = (acc << 6) | v;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    out
}
