//! The real binary, started as an operator would: `slamd serve` on a free loopback port over a
//! scratch data directory, its log kept in a file the test can read.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use slamd::client::SlamClient;

use crate::support::TempDir;

/// The TLS test material: `ca.pem`, `server.pem`, `server.key`, `other-ca.pem` (gen.sh).
pub fn tls_data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/tls")
}

/// A free loopback port (bound, read and released).
pub fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    l.local_addr().expect("addr").port()
}

/// `slamd serve --addr 127.0.0.1:PORT --data-dir DIR/data ARGS…` with `RUST_LOG=slamd=info`.
fn serve_command(dir: &TempDir, port: u16, args: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_slamd"));
    cmd.args([
        "serve",
        "--addr",
        &format!("127.0.0.1:{port}"),
        "--data-dir",
    ])
    .arg(dir.path().join("data"))
    .args(args)
    .env("RUST_LOG", "slamd=info");
    cmd
}

/// A running `slamd serve`; killed on drop.
pub struct Slamd {
    pub child: Child,
    pub port: u16,
    pub client: SlamClient,
    /// `http://127.0.0.1:PORT`, or `https://localhost:PORT` for [`Slamd::start_tls`].
    base: String,
    log: PathBuf,
}

impl Slamd {
    /// `slamd serve --addr 127.0.0.1:PORT --data-dir DIR/data ARGS…`, waited for until
    /// `/healthz` answers. `args` may add `--no-persist`, `--tokens`, limits and so on.
    pub async fn start(dir: &TempDir, args: &[&str]) -> Slamd {
        Self::start_with_env(dir, args, &[]).await
    }

    /// [`Slamd::start`] with extra environment variables.
    pub async fn start_with_env(dir: &TempDir, args: &[&str], env: &[(&str, &str)]) -> Slamd {
        let http = reqwest::Client::builder()
            .timeout(Duration::from_secs(30))
            .build()
            .expect("client");
        Self::launch(dir, args, env, None, http).await
    }

    /// [`Slamd::start`] serving TLS with the test identity under `tests/data/tls` (a leaf for
    /// `localhost`, `127.0.0.1` and `::1` signed by `ca.pem`); `http` is the client its
    /// [`Slamd::client`] uses (it must trust that CA), at `https://localhost:PORT`.
    pub async fn start_tls(dir: &TempDir, args: &[&str], http: reqwest::Client) -> Slamd {
        Self::launch(dir, args, &[], Some("https://localhost"), http).await
    }

    async fn launch(
        dir: &TempDir,
        args: &[&str],
        env: &[(&str, &str)],
        tls_host: Option<&str>,
        http: reqwest::Client,
    ) -> Slamd {
        let port = free_port();
        let log = dir.path().join("slamd.log");
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .expect("log file");
        let mut cmd = serve_command(dir, port, args);
        let base = match tls_host {
            None => format!("http://127.0.0.1:{port}"),
            Some(host) => {
                let tls = tls_data();
                cmd.arg("--tls-cert")
                    .arg(tls.join("server.pem"))
                    .arg("--tls-key")
                    .arg(tls.join("server.key"));
                format!("{host}:{port}")
            }
        };
        // The log goes to stdout (tracing's default); panics to stderr: keep both.
        cmd.stdout(out.try_clone().expect("log file")).stderr(out);
        for (k, v) in env {
            cmd.env(k, v);
        }
        let child = cmd.spawn().expect("start slamd");
        let client = SlamClient::with_client(http, base.clone());
        let mut p = Slamd {
            child,
            port,
            client,
            base,
            log,
        };
        p.wait_healthy().await;
        p
    }

    /// Like [`Slamd::start`], but for a start that must fail: the exit status and the log.
    pub fn start_expecting_failure(
        dir: &TempDir,
        args: &[&str],
    ) -> (std::process::ExitStatus, String) {
        let port = free_port();
        let out = serve_command(dir, port, args).output().expect("run slamd");
        let text = String::from_utf8_lossy(&out.stderr).into_owned()
            + &String::from_utf8_lossy(&out.stdout);
        (out.status, text)
    }

    async fn wait_healthy(&mut self) {
        let t0 = Instant::now();
        loop {
            if self.client.health().await.is_ok() {
                return;
            }
            if let Ok(Some(status)) = self.child.try_wait() {
                panic!("slamd exited with {status} before serving:\n{}", self.log());
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "slamd did not come up:\n{}",
                self.log()
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    /// `http://127.0.0.1:PORT` (`https://localhost:PORT` with TLS).
    pub fn url(&self) -> String {
        self.base.clone()
    }

    /// Everything the server has logged so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// The log file's path.
    pub fn log_path(&self) -> &Path {
        &self.log
    }

    /// SIGKILL, as a crash or the OOM killer would.
    pub fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM, then waits up to `within` for a graceful exit; returns whether it exited.
    pub fn terminate(mut self, within: Duration) -> bool {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let t0 = Instant::now();
        while t0.elapsed() < within {
            if let Ok(Some(_)) = self.child.try_wait() {
                return true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }
}

impl Drop for Slamd {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Slamd {
    /// Like [`Slamd::start_expecting_failure`], but a server that starts serving instead of
    /// stopping is killed after `within`: `(None, log)`, so that a test of a start that must
    /// be refused fails instead of hanging on a build that does not refuse it.
    pub fn start_refused_within(
        dir: &TempDir,
        args: &[&str],
        within: Duration,
    ) -> (Option<std::process::ExitStatus>, String) {
        let port = free_port();
        let log = dir.path().join("refused.log");
        let out = std::fs::File::create(&log).expect("log file");
        let mut child = serve_command(dir, port, args)
            .stdout(out.try_clone().expect("log file"))
            .stderr(out)
            .spawn()
            .expect("run slamd");
        let t0 = Instant::now();
        let status = loop {
            if let Ok(Some(status)) = child.try_wait() {
                break Some(status);
            }
            if t0.elapsed() > within {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        (status, std::fs::read_to_string(&log).unwrap_or_default())
    }
}
