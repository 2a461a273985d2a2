//! TLS for both listeners (`--tls-cert`, `--tls-key`: PEM files), so that tokens do not
//! cross the network in clear. rustls with the ring provider, named explicitly: a process
//! with two providers compiled in (a dependency's aws-lc) must not panic choosing one.

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use tokio_rustls::rustls;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};

/// A certificate chain and its key, read and checked at start-up.
pub struct Tls {
    cert_pem: Vec<u8>,
    key_pem: Vec<u8>,
    config: Arc<rustls::ServerConfig>,
}

impl Tls {
    /// Reads the PEM files; a missing file, an empty chain or a key that does not fit the
    /// certificate stops the server with the flag named.
    pub fn load(cert: &Path, key: &Path) -> anyhow::Result<Tls> {
        let cert_pem = std::fs::read(cert)
            .with_context(|| format!("--tls-cert: cannot read {}", cert.display()))?;
        let key_pem = std::fs::read(key)
            .with_context(|| format!("--tls-key: cannot read {}", key.display()))?;
        let chain: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(&cert_pem)
            .collect::<Result<_, _>>()
            .map_err(|e| anyhow::anyhow!("--tls-cert {}: {e}", cert.display()))?;
        if chain.is_empty() {
            anyhow::bail!("--tls-cert {}: no certificate in the file", cert.display());
        }
        let private = PrivateKeyDer::from_pem_slice(&key_pem)
            .map_err(|e| anyhow::anyhow!("--tls-key {}: {e}", key.display()))?;
        // ring, not aws-lc-rs: no C toolchain beyond cc, and a fraction of the build time.
        // rustls marks ring's provider deprecated for lacking post-quantum key exchange;
        // classical ECDHE is what the plant's clients (curl, grpcio, browsers) all offer.
        #[allow(deprecated)]
        let provider = rustls::crypto::ring::default_provider();
        let mut config = rustls::ServerConfig::builder_with_provider(Arc::new(provider))
            .with_safe_default_protocol_versions()?
            .with_no_client_auth()
            .with_single_cert(chain, private)
            .context("--tls-cert / --tls-key: the key does not fit the certificate")?;
        config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
        Ok(Tls {
            cert_pem,
            key_pem,
            config: Arc::new(config),
        })
    }

    /// The HTTP listener's handshake.
    pub fn acceptor(&self) -> tokio_rustls::TlsAcceptor {
        tokio_rustls::TlsAcceptor::from(self.config.clone())
    }

    /// The gRPC listener's configuration (tonic's own TLS, the same files).
    pub fn grpc(&self) -> tonic::transport::ServerTlsConfig {
        tonic::transport::ServerTlsConfig::new().identity(tonic::transport::Identity::from_pem(
            &self.cert_pem,
            &self.key_pem,
        ))
    }
}
