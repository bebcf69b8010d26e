//! TLS on slamd's listener: `--tls-cert FILE --tls-key FILE` (PEM), served by rustls with
//! the *ring* provider, TLS 1.2 and 1.3, HTTP/1.1 by ALPN.
//!
//! Bearer tokens in clear cross every network between a robot and the server; with an
//! identity loaded here the whole connection is encrypted, the token included. The handshake
//! runs under the connection's header timeout (a client that opens a socket and never says
//! hello is closed like one that never sends its headers).
//!
//! slamd's own clients of its own server (the demo's robots, `slamd healthcheck`) connect to
//! an address on this machine, for which the certificate may not be issued (a certificate for
//! `robots.example.org` served on `0.0.0.0`), so they *pin* it instead: they accept exactly
//! the leaf certificate the server serves, byte for byte, and nothing else
//! ([`TlsIdentity::pinned_client_config`]).

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use rustls::crypto::CryptoProvider;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer, ServerName, UnixTime};
use rustls::{DigitallySignedStruct, SignatureScheme};

/// Why a TLS identity could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// The certificate file could not be read or holds no PEM certificate.
    #[error("--tls-cert {path}: {reason}")]
    Certificate {
        /// The file.
        path: PathBuf,
        /// What was wrong with it.
        reason: String,
    },
    /// The key file could not be read or holds no PEM private key.
    #[error("--tls-key {path}: {reason}")]
    Key {
        /// The file.
        path: PathBuf,
        /// What was wrong with it.
        reason: String,
    },
    /// rustls refused the pair (the key does not match the certificate, an unsupported key).
    #[error("--tls-cert/--tls-key: {0}")]
    Refused(#[from] rustls::Error),
}

/// A certificate chain and its private key, ready to serve.
#[derive(Clone)]
pub struct TlsIdentity {
    server: Arc<rustls::ServerConfig>,
    chain: Vec<CertificateDer<'static>>,
    cert_path: PathBuf,
}

impl fmt::Debug for TlsIdentity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TlsIdentity")
            .field("cert", &self.cert_path)
            .field("chain", &self.chain.len())
            .finish_non_exhaustive()
    }
}

/// The same identity: the same certificates (the key goes with them).
impl PartialEq for TlsIdentity {
    fn eq(&self, other: &Self) -> bool {
        self.chain == other.chain
    }
}

impl Eq for TlsIdentity {}

/// rustls's *ring* provider: X25519 and the NIST curves, AES-GCM and ChaCha20-Poly1305.
/// rustls deprecated it (0.23.48) for lacking post-quantum key exchange, which only its
/// aws-lc-rs provider has; that one is a large C build, more than a robot's link to its map
/// server needs today. Moving is a change of this one function.
#[allow(deprecated)]
pub(crate) fn provider() -> Arc<CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// The certificates of a PEM file, leaf first.
pub fn read_certificates(path: &Path) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let fail = |reason: String| TlsError::Certificate {
        path: path.to_path_buf(),
        reason,
    };
    let chain = CertificateDer::pem_file_iter(path)
        .map_err(|e| fail(e.to_string()))?
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| fail(e.to_string()))?;
    if chain.is_empty() {
        return Err(fail(
            "no PEM certificate (-----BEGIN CERTIFICATE-----) in the file".into(),
        ));
    }
    Ok(chain)
}

impl TlsIdentity {
    /// Reads a PEM certificate chain (leaf first) and its PEM private key (PKCS#8, PKCS#1 or
    /// SEC1), and checks that they go together.
    pub fn load(cert: &Path, key: &Path) -> Result<Self, TlsError> {
        let chain = read_certificates(cert)?;
        let key_der = PrivateKeyDer::from_pem_file(key).map_err(|e| TlsError::Key {
            path: key.to_path_buf(),
            reason: match e {
                rustls::pki_types::pem::Error::NoItemsFound => {
                    "no PEM private key (-----BEGIN PRIVATE KEY-----) in the file".into()
                }
                e => e.to_string(),
            },
        })?;
        let mut server = rustls::ServerConfig::builder_with_provider(provider())
            .with_safe_default_protocol_versions()?
            .with_no_client_auth()
            .with_single_cert(chain.clone(), key_der)?;
        server.alpn_protocols = vec![b"http/1.1".to_vec()];
        Ok(Self {
            server: Arc::new(server),
            chain,
            cert_path: cert.to_path_buf(),
        })
    }

    /// What a listener accepts connections with.
    pub fn acceptor(&self) -> tokio_rustls::TlsAcceptor {
        tokio_rustls::TlsAcceptor::from(self.server.clone())
    }

    /// A client configuration that trusts exactly this identity's leaf certificate, whatever
    /// name or address it is reached by (slamd's clients of its own server).
    pub fn pinned_client_config(&self) -> rustls::ClientConfig {
        pinned_client_config(self.chain[0].clone())
    }
}

/// A client configuration that accepts exactly the server certificate `leaf`.
pub fn pinned_client_config(leaf: CertificateDer<'static>) -> rustls::ClientConfig {
    let provider = provider();
    let verifier = Arc::new(Pinned {
        leaf,
        provider: provider.clone(),
    });
    let mut config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .expect("the ring provider supports the default protocol versions")
        .dangerous()
        .with_custom_certificate_verifier(verifier)
        .with_no_client_auth();
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    config
}

/// Accepts one certificate, byte for byte; signatures are still checked with it.
#[derive(Debug)]
struct Pinned {
    leaf: CertificateDer<'static>,
    provider: Arc<CryptoProvider>,
}

impl ServerCertVerifier for Pinned {
    fn verify_server_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp_response: &[u8],
        _now: UnixTime,
    ) -> Result<ServerCertVerified, rustls::Error> {
        if end_entity.as_ref() == self.leaf.as_ref() {
            Ok(ServerCertVerified::assertion())
        } else {
            Err(rustls::Error::InvalidCertificate(
                rustls::CertificateError::ApplicationVerificationFailure,
            ))
        }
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
            &self.provider.signature_verification_algorithms,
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
            &self.provider.signature_verification_algorithms,
        )
    }

    fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
        self.provider
            .signature_verification_algorithms
            .supported_schemes()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/tls")
            .join(name)
    }

    #[test]
    fn loads_the_test_identity_and_refuses_mismatched_or_missing_files() {
        let id = TlsIdentity::load(&data("server.pem"), &data("server.key")).unwrap();
        assert_eq!(id.chain.len(), 1);
        assert_eq!(id.server.alpn_protocols, vec![b"http/1.1".to_vec()]);

        // A certificate file given as the key: no key in it.
        let e = TlsIdentity::load(&data("server.pem"), &data("ca.pem")).unwrap_err();
        assert!(matches!(e, TlsError::Key { .. }), "{e}");
        assert!(e.to_string().contains("no PEM private key"), "{e}");
        // A key file given as the certificate.
        let e = TlsIdentity::load(&data("server.key"), &data("server.key")).unwrap_err();
        assert!(matches!(e, TlsError::Certificate { .. }), "{e}");
        // A key that is not the certificate's.
        let e = TlsIdentity::load(&data("ca.pem"), &data("server.key")).unwrap_err();
        assert!(matches!(e, TlsError::Refused(_)), "{e}");
        // A missing file names itself.
        let e = TlsIdentity::load(&data("nope.pem"), &data("server.key")).unwrap_err();
        assert!(e.to_string().contains("nope.pem"), "{e}");
    }
}
