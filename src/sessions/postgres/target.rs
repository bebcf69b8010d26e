//! Where the PostgreSQL store connects, and how: the `postgres://` URL (its `sslmode` read
//! here, since the driver knows only `disable`, `prefer` and `require`), TLS through rustls
//! (ring), and `--store-ca` for a private certificate authority.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use rustls::crypto::CryptoProvider;
use rustls::pki_types::{CertificateDer, ServerName, UnixTime};
use rustls::{DigitallySignedStruct, SignatureScheme};

/// How the connection to the database is protected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TlsMode {
    /// No TLS (`sslmode` absent, `disable` or `prefer`): for a database on loopback or a
    /// private network only.
    Off,
    /// `sslmode=require`: encrypted; the server's certificate is checked only when
    /// `--store-ca` names the authority (libpq's `require` does not check it either).
    Require,
    /// `sslmode=verify-ca` or `verify-full`: encrypted, and the server's certificate must
    /// chain to `--store-ca` and name the host.
    Verify,
}

/// A parsed `--store` target.
#[derive(Clone)]
pub struct Target {
    /// The driver's configuration (its `sslmode` already mapped).
    pub config: tokio_postgres::Config,
    /// The TLS mode the URL asked for.
    pub tls: TlsMode,
    /// The rustls client configuration, when TLS is on.
    pub client: Option<Arc<rustls::ClientConfig>>,
    /// The URL without its password, for messages.
    pub shown: String,
}

impl std::fmt::Debug for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Target")
            .field("url", &self.shown)
            .field("tls", &self.tls)
            .finish_non_exhaustive()
    }
}

/// Why a `--store` URL or `--store-ca` file is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TargetError {
    /// The URL does not parse.
    #[error("--store: {0}")]
    Url(String),
    /// `sslmode=verify-*` without an authority to verify against.
    #[error("--store: sslmode={0} needs --store-ca FILE (the PEM certificate of the database's certificate authority)")]
    NoAuthority(String),
    /// The authority file cannot be used.
    #[error("--store-ca {path}: {reason}")]
    Authority {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
}

/// The URL with its password replaced, for logs and messages.
fn without_password(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let (auth, host) = match rest.split_once('@') {
        Some((auth, host)) => (Some(auth), host),
        None => (None, rest),
    };
    match auth {
        Some(auth) => {
            let user = auth.split(':').next().unwrap_or("");
            format!("{scheme}://{user}@{host}")
        }
        None => format!("{scheme}://{host}"),
    }
}

/// Takes `sslmode` out of the URL's query: the mode, and the URL the driver is given
/// (`require` for every TLS mode; the checking is rustls's, configured here).
fn split_sslmode(url: &str) -> Result<(TlsMode, Option<String>, String), TargetError> {
    let (base, query) = match url.split_once('?') {
        Some((b, q)) => (b, q),
        None => (url, ""),
    };
    let mut mode = TlsMode::Off;
    let mut named = None;
    let mut kept = Vec::new();
    for pair in query.split('&').filter(|p| !p.is_empty()) {
        match pair.split_once('=') {
            Some(("sslmode", v)) => {
                mode = match v {
                    "disable" | "allow" | "prefer" => TlsMode::Off,
                    "require" => TlsMode::Require,
                    "verify-ca" | "verify-full" => TlsMode::Verify,
                    other => return Err(TargetError::Url(format!("unknown sslmode `{other}`"))),
                };
                named = Some(v.to_string());
            }
            _ => kept.push(pair),
        }
    }
    let mut driver = base.to_string();
    if !kept.is_empty() {
        driver.push('?');
        driver.push_str(&kept.join("&"));
    }
    Ok((mode, named, driver))
}

impl Target {
    /// Parses `url` (`postgres://user:password@host:port/db?sslmode=…`) with `ca`, the
    /// authority of `--store-ca`.
    pub fn parse(url: &str, ca: Option<&Path>) -> Result<Self, TargetError> {
        let (tls, named, driver) = split_sslmode(url)?;
        let mut config: tokio_postgres::Config = driver
            .parse()
            .map_err(|e: tokio_postgres::Error| TargetError::Url(e.to_string()))?;
        config.ssl_mode(match tls {
            TlsMode::Off => tokio_postgres::config::SslMode::Disable,
            TlsMode::Require | TlsMode::Verify => tokio_postgres::config::SslMode::Require,
        });
        if config.get_connect_timeout().is_none() {
            config.connect_timeout(std::time::Duration::from_secs(3));
        }
        config.keepalives(true);
        config.keepalives_idle(std::time::Duration::from_secs(10));
        if config.get_application_name().is_none() {
            config.application_name("slamd");
        }
        let roots = ca.map(authority).transpose()?;
        let client = match (tls, roots) {
            (TlsMode::Off, _) => None,
            (TlsMode::Verify, None) => {
                return Err(TargetError::NoAuthority(named.unwrap_or_default()));
            }
            (_, Some(roots)) => Some(verified(roots)),
            (TlsMode::Require, None) => {
                tracing::warn!("--store with sslmode=require and no --store-ca: the connection is encrypted but the database's certificate is not checked (use sslmode=verify-full --store-ca FILE)");
                Some(encrypted_only())
            }
        };
        Ok(Self {
            config,
            tls,
            client: client.map(Arc::new),
            shown: without_password(url),
        })
    }
}

fn provider() -> Arc<CryptoProvider> {
    crate::server::tls::provider()
}

fn authority(path: &Path) -> Result<rustls::RootCertStore, TargetError> {
    let fail = |reason: String| TargetError::Authority {
        path: path.to_path_buf(),
        reason,
    };
    let certs = crate::server::tls::read_certificates(path).map_err(|e| fail(e.to_string()))?;
    let mut roots = rustls::RootCertStore::empty();
    for c in certs {
        roots.add(c).map_err(|e| fail(e.to_string()))?;
    }
    Ok(roots)
}

fn builder() -> rustls::ConfigBuilder<rustls::ClientConfig, rustls::WantsVerifier> {
    rustls::ClientConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .expect("the ring provider supports the default protocol versions")
}

fn verified(roots: rustls::RootCertStore) -> rustls::ClientConfig {
    builder()
        .with_root_certificates(roots)
        .with_no_client_auth()
}

fn encrypted_only() -> rustls::ClientConfig {
    builder()
        .dangerous()
        .with_custom_certificate_verifier(Arc::new(Unchecked(provider())))
        .with_no_client_auth()
}

/// `sslmode=require` without an authority: any certificate (its handshake signature is
/// still checked, so the key is the certificate's).
#[derive(Debug)]
struct Unchecked(Arc<CryptoProvider>);

impl ServerCertVerifier for Unchecked {
    fn verify_server_cert(
        &self,
        _end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp_response: &[u8],
        _now: UnixTime,
    ) -> Result<ServerCertVerified, rustls::Error> {
        Ok(ServerCertVerified::assertion())
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls12_signature(
            message,
            cert,
            dss,
            &self.0.signature_verification_algorithms,
        )
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls13_signature(
            message,
            cert,
            dss,
            &self.0.signature_verification_algorithms,
        )
    }

    fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
        self.0.signature_verification_algorithms.supported_schemes()
    }
}

/// Opens one connection to `target` and drives it on the current runtime. `ttl` is the lease
/// TTL: the longest this connection may sit in an open transaction or wait for a row lock.
pub async fn connect(
    target: &Target,
    ttl: std::time::Duration,
) -> Result<tokio_postgres::Client, tokio_postgres::Error> {
    let client = match &target.client {
        None => {
            let (client, conn) = target.config.connect(tokio_postgres::NoTls).await?;
            tokio::spawn(async move {
                if let Err(e) = conn.await {
                    tracing::warn!(error = %e, "PostgreSQL connection ended");
                }
            });
            client
        }
        Some(tls) => {
            let tls = tokio_postgres_rustls::MakeRustlsConnect::new((**tls).clone());
            let (client, conn) = target.config.connect(tls).await?;
            tokio::spawn(async move {
                if let Err(e) = conn.await {
                    tracing::warn!(error = %e, "PostgreSQL connection ended");
                }
            });
            client
        }
    };
    // An acknowledged batch is committed on the server's disk (and on its synchronous
    // standbys, when it has them) before its 2xx.
    client.batch_execute("SET synchronous_commit = on").await?;
    // A node paused (SIGSTOP, a VM freeze) inside a write transaction holds its lease row's
    // lock: without a bound, the node taking the session over would wait on that lock for as
    // long as the pause lasts. The server ends such a transaction once it has been idle for a
    // lease TTL (its writes never commit, which fencing requires anyway), and no statement
    // waits longer than that for a lock (the caller gets a retryable failure instead).
    let ms = ttl.as_millis().max(1);
    client
        .batch_execute(&format!(
            "SET idle_in_transaction_session_timeout = {ms}; SET lock_timeout = {ms}"
        ))
        .await?;
    Ok(client)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sslmode_is_read_and_the_password_never_shown() {
        let t = Target::parse("postgres://u:secret@db:5433/s?sslmode=require", None).unwrap();
        assert_eq!(t.tls, TlsMode::Require);
        assert!(t.client.is_some());
        assert_eq!(t.shown, "postgres://u@db:5433/s?sslmode=require");
        assert!(!format!("{t:?}").contains("secret"));
        let t = Target::parse("postgres://u@db/s", None).unwrap();
        assert_eq!(t.tls, TlsMode::Off);
        assert!(t.client.is_none());
        let e = Target::parse("postgres://u@db/s?sslmode=verify-full", None).unwrap_err();
        assert!(matches!(e, TargetError::NoAuthority(_)), "{e}");
        let e = Target::parse("postgres://u@db/s?sslmode=sometimes", None).unwrap_err();
        assert!(e.to_string().contains("sometimes"), "{e}");
    }
}
