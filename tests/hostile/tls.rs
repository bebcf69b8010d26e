//! Tokens crossing Wi-Fi (issue #18): `serve --tls-cert --tls-key` serves HTTPS that a
//! client trusting only the test CA verifies by the book (rustls's WebPKI verifier, not
//! slamd's pin); a client trusting another CA, a plain-HTTP client and a silent one get
//! nothing and leave the server serving; `slamd healthcheck` speaks TLS with the same
//! certificate file; a key that is not the certificate's stops the start with a message.

use std::io::Read;
use std::net::TcpStream;
use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant};

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::CertificateDer;
use slamd::client::SlamClient;

use crate::bin::{tls_data, Slamd};
use crate::support::TempDir;

/// A reqwest client whose only trust anchor is the CA in `tests/data/tls/<ca>`.
fn client_trusting(ca: &str) -> reqwest::Client {
    let mut roots = rustls::RootCertStore::empty();
    for cert in CertificateDer::pem_file_iter(tls_data().join(ca)).expect("CA file") {
        roots.add(cert.expect("CA certificate")).expect("a CA");
    }
    #[allow(deprecated)] // slamd serves with the same provider.
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .expect("versions")
        .with_root_certificates(roots)
        .with_no_client_auth();
    reqwest::Client::builder()
        .use_preconfigured_tls(config)
        .timeout(Duration::from_secs(30))
        .build()
        .expect("client")
}

#[tokio::test]
async fn https_serves_a_client_that_trusts_the_ca_and_nobody_else() {
    let dir = TempDir::new("tls-serve");
    let s = Slamd::start_tls(&dir, &["--no-persist"], client_trusting("ca.pem")).await;
    assert!(s.url().starts_with("https://localhost:"), "{}", s.url());

    // The whole API over TLS: create, post a step, read the pose back.
    let session = s
        .client
        .create_session(&Default::default())
        .await
        .expect("create");
    let body = serde_json::json!({"steps": [{"control": {"v": 1.0, "w": 0.0, "dt": 1.0}}]});
    let res = client_trusting("ca.pem")
        .post(format!("{}/v1/sessions/{}/steps", s.url(), session.id))
        .json(&body)
        .send()
        .await
        .expect("steps over https");
    assert_eq!(
        res.status(),
        200,
        "{}",
        res.text().await.unwrap_or_default()
    );
    let pose = s.client.get_pose(&session.id).await.expect("pose");
    assert!((pose.x - 1.0).abs() < 1e-12, "{pose:?}");

    // The same name over 127.0.0.1 (in the certificate's names) verifies too.
    let by_ip = SlamClient::with_client(
        client_trusting("ca.pem"),
        format!("https://127.0.0.1:{}", s.port),
    );
    by_ip.health().await.expect("health by IP");

    // A client that trusts another CA refuses the server's certificate.
    let stranger = SlamClient::with_client(client_trusting("other-ca.pem"), s.url());
    let e = stranger.health().await.expect_err("untrusted certificate");
    assert!(
        format!("{e:?}").to_lowercase().contains("certificate"),
        "not a certificate error: {e:?}"
    );

    // Plain HTTP to the TLS port is no HTTP answer, and the server keeps serving.
    let plain = SlamClient::new(format!("http://127.0.0.1:{}", s.port));
    assert!(
        plain.health().await.is_err(),
        "plain HTTP answered on the TLS port"
    );
    s.client
        .health()
        .await
        .expect("still serving after the plain client");
}

#[tokio::test]
async fn a_client_that_never_says_hello_is_closed_by_the_header_timeout() {
    let dir = TempDir::new("tls-silent");
    let s = Slamd::start_tls(
        &dir,
        &["--no-persist", "--header-timeout", "1"],
        client_trusting("ca.pem"),
    )
    .await;
    let port = s.port;
    let closed_after = tokio::task::spawn_blocking(move || {
        let mut socket = TcpStream::connect(("127.0.0.1", port)).expect("connect");
        socket
            .set_read_timeout(Some(Duration::from_secs(20)))
            .unwrap();
        let t0 = Instant::now();
        let mut buf = [0u8; 64];
        // No ClientHello: the server must give up on the handshake and close.
        let n = socket.read(&mut buf).unwrap_or(0);
        (n, t0.elapsed())
    })
    .await
    .unwrap();
    assert_eq!(
        closed_after.0, 0,
        "the server sent bytes to a silent client"
    );
    assert!(
        closed_after.1 < Duration::from_secs(10),
        "a silent TLS client held its connection for {:?}",
        closed_after.1
    );
    s.client.health().await.expect("still serving");
}

#[tokio::test]
async fn healthcheck_speaks_tls_with_the_served_certificate() {
    let dir = TempDir::new("tls-healthcheck");
    let s = Slamd::start_tls(&dir, &["--no-persist"], client_trusting("ca.pem")).await;
    let healthcheck = |with_cert: bool| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_slamd"));
        cmd.args(["healthcheck", "--addr", &format!("0.0.0.0:{}", s.port)])
            .env_remove("SLAMD_TLS_CERT");
        if with_cert {
            cmd.arg("--tls-cert").arg(tls_data().join("server.pem"));
        }
        cmd.output().expect("run healthcheck")
    };
    let ok = healthcheck(true);
    assert!(
        ok.status.success(),
        "healthcheck over TLS failed: {}",
        String::from_utf8_lossy(&ok.stderr)
    );
    // Without the certificate it speaks plain HTTP, which the TLS port does not answer.
    assert!(!healthcheck(false).status.success());
}

#[test]
fn a_key_that_is_not_the_certificates_stops_the_start() {
    let dir = TempDir::new("tls-mismatch");
    let tls = tls_data();
    let cert = tls.join("ca.pem");
    let key = tls.join("server.key");
    let (status, log) = Slamd::start_expecting_failure(
        &dir,
        &[
            "--no-persist",
            "--tls-cert",
            cert.to_str().unwrap(),
            "--tls-key",
            key.to_str().unwrap(),
        ],
    );
    assert!(!status.success());
    assert!(log.contains("--tls-cert/--tls-key"), "{log}");

    let (status, log) = Slamd::start_expecting_failure(
        &dir,
        &["--no-persist", "--tls-cert", cert.to_str().unwrap()],
    );
    assert!(!status.success());
    assert!(
        log.contains("--tls-key"),
        "a certificate without a key: {log}"
    );
}
