//! TLS for the gRPC port (tonic's rustls): the server's certificate chain and key, and with a
//! client CA, mutual TLS (connections without a certificate that CA signed are refused in the
//! handshake).

use std::path::{Path, PathBuf};
use std::time::Duration;

use tonic::transport::{Certificate, Identity, ServerTlsConfig};

/// How long a TLS handshake may take.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// PEM files as read from disk, checked to hold what their flag names.
#[derive(Debug, Clone)]
pub struct ServerTls {
    cert: Vec<u8>,
    key: Vec<u8>,
    client_ca: Option<Vec<u8>>,
}

#[derive(Debug, thiserror::Error)]
#[error("{flag} {}: {why}", path.display())]
pub struct TlsFileError {
    pub flag: &'static str,
    pub path: PathBuf,
    pub why: String,
}

/// The file's bytes, which must hold a PEM block whose label contains `label`.
pub fn read_pem(flag: &'static str, path: &Path, label: &str) -> Result<Vec<u8>, TlsFileError> {
    let err = |why: String| TlsFileError {
        flag,
        path: path.to_path_buf(),
        why,
    };
    let bytes = std::fs::read(path).map_err(|e| err(format!("cannot read it: {e}")))?;
    let text = String::from_utf8_lossy(&bytes);
    let found = text
        .lines()
        .filter_map(|l| l.trim().strip_prefix("-----BEGIN "))
        .any(|l| l.contains(label));
    if !found {
        return Err(err(format!(
            "expected a PEM file with a `-----BEGIN …{label}…-----` block"
        )));
    }
    Ok(bytes)
}

impl ServerTls {
    /// `--tls-cert` (PEM chain), `--tls-key` (PEM private key), optional `--tls-client-ca`.
    pub fn from_files(
        cert: &Path,
        key: &Path,
        client_ca: Option<&Path>,
    ) -> Result<ServerTls, TlsFileError> {
        Ok(ServerTls {
            cert: read_pem("--tls-cert", cert, "CERTIFICATE")?,
            key: read_pem("--tls-key", key, "PRIVATE KEY")?,
            client_ca: client_ca
                .map(|p| read_pem("--tls-client-ca", p, "CERTIFICATE"))
                .transpose()?,
        })
    }

    /// From PEM bytes already in memory (tests).
    pub fn from_pem(cert: Vec<u8>, key: Vec<u8>, client_ca: Option<Vec<u8>>) -> ServerTls {
        ServerTls {
            cert,
            key,
            client_ca,
        }
    }

    /// Parses the certificate and key as the server will (a key that does not match, an
    /// encrypted key or a damaged file fails here, at start-up, not when serving begins).
    pub fn check(&self) -> Result<(), String> {
        tonic::transport::Server::builder()
            .tls_config(self.config())
            .map(|_| ())
            .map_err(|e| {
                let source =
                    std::error::Error::source(&e).map_or(String::new(), |s| format!(": {s}"));
                format!(
                    "--tls-cert/--tls-key: the certificate and key are not usable ({e}{source})"
                )
            })
    }

    pub fn mutual(&self) -> bool {
        self.client_ca.is_some()
    }

    pub fn config(&self) -> ServerTlsConfig {
        // A peer that opens the connection and never finishes the handshake is dropped.
        let config = ServerTlsConfig::new()
            .identity(Identity::from_pem(&self.cert, &self.key))
            .timeout(HANDSHAKE_TIMEOUT);
        match &self.client_ca {
            Some(ca) => config.client_ca_root(Certificate::from_pem(ca)),
            None => config,
        }
    }
}
