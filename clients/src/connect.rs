//! How a client reaches a secured server: `https://` URLs with the CA that signed the server's
//! certificate (`--tls-ca`), a client certificate for mutual TLS (`--tls-cert`, `--tls-key`), and
//! a bearer token (`--token-file`). The flags are shared by every command that takes `--server`.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::transport::{Certificate, ClientTlsConfig, Identity};
use wmunit_server::tls::read_pem;

#[derive(Args, Debug, Clone, Default)]
pub struct ConnectArgs {
    /// PEM CA certificate(s) that signed the server's certificate (needed by `https://` URLs).
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// PEM client certificate chain, for servers that require mutual TLS (with --tls-key).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// File whose first non-empty, non-`#` line is the bearer token to send.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
}

/// What the flags resolve to, read once.
#[derive(Debug, Clone, Default)]
pub struct Connect {
    ca: Option<Vec<u8>>,
    identity: Option<(Vec<u8>, Vec<u8>)>,
    token: Option<String>,
}

impl ConnectArgs {
    pub fn resolve(&self) -> anyhow::Result<Connect> {
        let ca = self
            .tls_ca
            .as_deref()
            .map(|p| read_pem("--tls-ca", p, "CERTIFICATE"))
            .transpose()?;
        let identity = match (&self.tls_cert, &self.tls_key) {
            (Some(c), Some(k)) => Some((
                read_pem("--tls-cert", c, "CERTIFICATE")?,
                read_pem("--tls-key", k, "PRIVATE KEY")?,
            )),
            _ => None,
        };
        let token = self.token_file.as_deref().map(read_token).transpose()?;
        Ok(Connect {
            ca,
            identity,
            token,
        })
    }
}

fn read_token(path: &Path) -> anyhow::Result<String> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("--token-file {}: cannot read it", path.display()))?;
    let Some(token) = text
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty() && !l.starts_with('#'))
    else {
        bail!("--token-file {}: expected a token line", path.display());
    };
    Ok(token.to_string())
}

impl Connect {
    /// A plain connection (no TLS, no token).
    pub fn plain() -> Connect {
        Connect::default()
    }

    /// The TLS settings for `url` (`https://host:port`, or a `dns:///` target when a CA is
    /// given), verifying the server as `host`; `None` for plain `http://`.
    pub fn tls_for(&self, url: &str, host: &str) -> anyhow::Result<Option<ClientTlsConfig>> {
        let https = url.starts_with("https://");
        let Some(ca) = &self.ca else {
            if https {
                bail!(
                    "`{url}`: an https:// server needs --tls-ca (the CA certificate that signed it)"
                );
            }
            if self.identity.is_some() {
                bail!("--tls-cert is for TLS servers: use an https:// URL and --tls-ca");
            }
            return Ok(None);
        };
        if url.starts_with("http://") {
            bail!("`{url}`: --tls-ca is given, so use https://");
        }
        let mut tls = ClientTlsConfig::new()
            .ca_certificate(Certificate::from_pem(ca))
            .domain_name(host.to_string());
        if let Some((cert, key)) = &self.identity {
            tls = tls.identity(Identity::from_pem(cert, key));
        }
        Ok(Some(tls))
    }

    /// The interceptor that adds the token to every request.
    pub fn bearer(&self) -> anyhow::Result<BearerToken> {
        match &self.token {
            None => Ok(BearerToken(None)),
            Some(t) => Ok(BearerToken(Some(format!("Bearer {t}").parse().context(
                "the token is not a valid header value (printable ASCII)",
            )?))),
        }
    }
}

/// Adds `authorization: Bearer <token>` when there is a token.
#[derive(Debug, Clone)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl Interceptor for BearerToken {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}
