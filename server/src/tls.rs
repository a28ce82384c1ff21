//! Optional TLS for both transports (rustls with the ring provider), for
//! vehicles on public networks: a PEM certificate chain and private key
//! named in the settings (`tls_cert`, `tls_key`). gRPC gets it from tonic;
//! HTTP gets it in the accept loop (`http_serve.rs`), the same loop as the
//! plain server's.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context};
use tokio_rustls::rustls;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::TlsAcceptor;

/// A certificate chain and its key, read and checked once: the PEM text for
/// tonic, the parsed server configuration for the HTTPS loop.
#[derive(Clone)]
pub struct TlsFiles {
    cert_pem: Vec<u8>,
    key_pem: Vec<u8>,
    config: Arc<rustls::ServerConfig>,
}

impl TlsFiles {
    /// Reads and checks `cert` (PEM chain) and `key` (PEM private key).
    ///
    /// # Errors
    /// A file that cannot be read, holds no certificate / key, or a key that
    /// does not fit the certificate — each naming the file.
    pub fn load(cert: &Path, key: &Path) -> anyhow::Result<TlsFiles> {
        let cert_pem = std::fs::read(cert).with_context(|| format!("TLS certificate {}", cert.display()))?;
        let key_pem = std::fs::read(key).with_context(|| format!("TLS key {}", key.display()))?;
        let chain: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(&cert_pem)
            .collect::<Result<_, _>>()
            .with_context(|| format!("TLS certificate {}", cert.display()))?;
        if chain.is_empty() {
            bail!("TLS certificate {}: no PEM certificate in it", cert.display());
        }
        let key_der = PrivateKeyDer::from_pem_slice(&key_pem)
            .with_context(|| format!("TLS key {}: no PEM private key in it", key.display()))?;
        let config = server_config(chain, key_der)
            .with_context(|| format!("TLS key {} does not fit {}", key.display(), cert.display()))?;
        Ok(TlsFiles { cert_pem, key_pem, config: Arc::new(config) })
    }

    /// tonic's server TLS settings.
    pub fn grpc(&self) -> tonic::transport::ServerTlsConfig {
        tonic::transport::ServerTlsConfig::new()
            .identity(tonic::transport::Identity::from_pem(&self.cert_pem, &self.key_pem))
    }

    /// The acceptor of the HTTPS loop.
    pub fn acceptor(&self) -> TlsAcceptor {
        TlsAcceptor::from(Arc::clone(&self.config))
    }
}

fn server_config(
    chain: Vec<CertificateDer<'static>>,
    key: PrivateKeyDer<'static>,
) -> anyhow::Result<rustls::ServerConfig> {
    // ring, as tonic's `tls-ring` uses; rustls marks it deprecated as it has
    // no post-quantum key exchange (aws-lc-rs would need a C toolchain build).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()?
        .with_no_client_auth()
        .with_single_cert(chain, key)?;
    config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(config)
}
