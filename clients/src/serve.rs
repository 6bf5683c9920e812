//! `wmunit serve`: the world-model gRPC service on a checkpoint.
//!
//! ```sh
//! wmunit serve --checkpoint ckpt/wm --addr 127.0.0.1:50051 [--max-batch 8] [--max-queue 32]
//! ```
//!
//! Stops on SIGTERM or ctrl-c: new rollouts and sessions are refused (UNAVAILABLE), running
//! rollouts finish within `--shutdown-grace-s`, open Interact sessions finish the chunks they were
//! given and end with UNAVAILABLE, the rest end with UNAVAILABLE.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Args;
use tracing::{info, warn};
use wmunit_model::wm::WorldModel;
use wmunit_server::{Auth, Limits, OpenService, ServerConfig, ServerTls};

#[derive(Args)]
pub struct ServeArgs {
    /// World-model checkpoint directory (config.json, model.safetensors, normalizers.json, ...).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Address to listen on (port 0 picks a free one).
    #[arg(long, default_value = "127.0.0.1:50051")]
    addr: SocketAddr,
    /// Compute device: `cpu` (burn Flex) or `wgpu` (needs a build with `--features wgpu`).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Rollouts advanced together in one forward pass.
    #[arg(long, default_value_t = 8)]
    max_batch: usize,
    /// Rollouts waiting for a batch slot before new ones get RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = 32)]
    max_queue: usize,
    /// Largest accepted request message, in MiB.
    #[arg(long, default_value_t = 4)]
    max_message_mib: usize,
    /// Most chunks per rollout (capped by the checkpoint's own limit).
    #[arg(long, default_value_t = 64)]
    max_chunks: usize,
    /// Most sampler steps per chunk a request may ask for.
    #[arg(long, default_value_t = 256)]
    max_steps: usize,
    /// Chunks buffered per stream for clients that read slowly.
    #[arg(long, default_value_t = 4)]
    stream_buffer: usize,
    /// Interact sessions open at once; more get RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = 16)]
    max_sessions: usize,
    /// Most chunks one Interact session may generate.
    #[arg(long, default_value_t = 10_000)]
    max_session_chunks: usize,
    /// Seconds an Interact session may wait for its next chunk before it is closed (its memory
    /// freed).
    #[arg(long, default_value_t = 60.0)]
    session_idle_timeout_s: f64,
    /// Seconds in-flight rollouts may run on after SIGTERM/ctrl-c before they are cancelled.
    #[arg(long, default_value_t = 30.0)]
    shutdown_grace_s: f64,
    /// Also serve Prometheus metrics (HTTP `GET /metrics`) on this address, e.g. 0.0.0.0:9090.
    #[arg(long)]
    metrics_addr: Option<SocketAddr>,
    /// Serve TLS with this PEM certificate chain (with --tls-key); clients use https://.
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Mutual TLS: refuse clients without a certificate signed by this PEM CA.
    #[arg(long, requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
    /// Require `authorization: Bearer <token>` with one of this file's tokens (one per line,
    /// `#` comments); others get UNAUTHENTICATED.
    #[arg(long)]
    auth_token_file: Option<PathBuf>,
    /// Services that answer without a token when --auth-token-file is given: `health`,
    /// `reflection` (comma-separated) or `none`.
    #[arg(
        long,
        default_value = "health,reflection",
        requires = "auth_token_file"
    )]
    auth_open: String,
}

pub fn load_model(checkpoint: &Path, device_name: &str) -> anyhow::Result<WorldModel> {
    let device = crate::device::device(device_name)?;
    WorldModel::load(checkpoint, &device)
        .with_context(|| format!("cannot load the world model from {}", checkpoint.display()))
}

/// Resolves on SIGTERM or ctrl-c.
async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => info!("ctrl-c received"),
        () = term => info!("SIGTERM received"),
    }
}

/// The TLS and token settings of the flags, every file read and checked.
fn security(args: &ServeArgs) -> anyhow::Result<(Option<ServerTls>, Option<Auth>)> {
    let tls = match (&args.tls_cert, &args.tls_key) {
        (Some(cert), Some(key)) => {
            let tls = ServerTls::from_files(cert, key, args.tls_client_ca.as_deref())?;
            tls.check().map_err(anyhow::Error::msg)?;
            Some(tls)
        }
        _ => None,
    };
    let auth = match &args.auth_token_file {
        Some(path) => {
            let open = OpenService::parse_list(&args.auth_open)
                .map_err(|e| anyhow::anyhow!("--auth-open {e}"))?;
            Some(Auth::from_file(path, open).map_err(anyhow::Error::msg)?)
        }
        None => None,
    };
    Ok((tls, auth))
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    if args.max_batch == 0 {
        bail!("--max-batch must be at least 1");
    }
    if !(args.shutdown_grace_s.is_finite() && args.shutdown_grace_s >= 0.0) {
        bail!("--shutdown-grace-s must be a non-negative number of seconds");
    }
    if !(args.session_idle_timeout_s.is_finite() && args.session_idle_timeout_s > 0.0) {
        bail!(
            "--session-idle-timeout-s must be a positive number of seconds, got {}",
            args.session_idle_timeout_s
        );
    }
    // Security files are checked before the model loads: a typo fails in a second, not a minute.
    let (tls, auth) = security(&args)?;
    let model = load_model(&args.checkpoint, &args.device)?;
    let i = model.info();
    info!(
        checkpoint = %args.checkpoint.display(),
        size = %format!("{}x{}", i.width, i.height),
        horizon = i.horizon,
        cond = %i.cond_mode,
        embodiments = i.embodiments.len(),
        device = %i.device,
        "world model loaded"
    );
    let config = ServerConfig {
        max_batch: args.max_batch,
        max_queue: args.max_queue,
        max_message_bytes: args.max_message_mib.max(1) << 20,
        stream_buffer: args.stream_buffer.max(1),
        max_sessions: args.max_sessions,
        max_session_chunks: args.max_session_chunks.max(1),
        session_idle_timeout: Duration::from_secs_f64(args.session_idle_timeout_s),
        limits: Limits {
            max_chunks: args.max_chunks.max(1),
            max_steps: args.max_steps.max(1),
            ..Limits::default()
        },
        shutdown_grace: Duration::from_secs_f64(args.shutdown_grace_s),
        metrics_addr: args.metrics_addr,
        tls,
        auth,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(args.addr)
            .await
            .with_context(|| format!("cannot listen on {}", args.addr))?;
        let addr = listener.local_addr()?;
        info!(
            %addr,
            max_batch = config.max_batch,
            max_queue = config.max_queue,
            tls = config.tls.as_ref().map_or("off", |t| if t.mutual() { "mutual" } else { "on" }),
            tokens = config.auth.is_some(),
            "serving wmunit.v1.WorldModel"
        );
        if !addr.ip().is_loopback() {
            let mutual = config.tls.as_ref().is_some_and(ServerTls::mutual);
            match (config.tls.is_some(), config.auth.is_some() || mutual) {
                (false, false) => warn!(%addr, "listening beyond this machine in plaintext and \
                    without authentication: anyone who reaches the port can use the service; \
                    give --tls-cert/--tls-key and --auth-token-file, or keep it behind a private \
                    network or a proxy that terminates TLS"),
                (false, true) => warn!(%addr, "listening beyond this machine without TLS: the \
                    bearer tokens cross the network in the clear; give --tls-cert/--tls-key"),
                (true, false) => warn!(%addr, "listening beyond this machine without \
                    authentication: anyone who reaches the port can use the service; give \
                    --auth-token-file or --tls-client-ca"),
                (true, true) => {}
            }
        }
        // Scripts read this line to find the port when --addr has port 0.
        eprintln!("listening on {addr}");
        wmunit_server::serve(model, config, listener, shutdown_signal()).await?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        serve: ServeArgs,
    }

    fn security_of(flags: &[&str]) -> anyhow::Result<(Option<ServerTls>, Option<Auth>)> {
        let args = ["serve", "--checkpoint", "unused"].iter().chain(flags);
        security(&Cli::try_parse_from(args)?.serve)
    }

    /// Each bad file is refused by `security`, which `run` calls before loading the model, with
    /// the flag and the file named.
    #[test]
    fn bad_security_files_are_refused_with_their_flag() {
        let dir = tempfile::tempdir().unwrap();
        let put = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p.display().to_string()
        };
        let cert = put(
            "cert.pem",
            "-----BEGIN CERTIFICATE-----\nbm90IGEgY2VydA==\n-----END CERTIFICATE-----\n",
        );
        let key = put(
            "key.pem",
            "-----BEGIN PRIVATE KEY-----\nbm90IGEga2V5\n-----END PRIVATE KEY-----\n",
        );
        let missing = dir.path().join("missing.pem").display().to_string();
        let err = |flags: &[&str]| format!("{:#}", security_of(flags).unwrap_err());

        let e = err(&["--tls-cert", &missing, "--tls-key", &key]);
        assert!(
            e.starts_with("--tls-cert ") && e.contains("missing.pem"),
            "{e}"
        );
        let e = err(&["--tls-cert", &key, "--tls-key", &key]);
        assert!(
            e.starts_with("--tls-cert ") && e.contains("CERTIFICATE"),
            "{e}"
        );
        let e = err(&["--tls-cert", &cert, "--tls-key", &cert]);
        assert!(e.starts_with("--tls-key "), "{e}");
        // Right labels, contents that are not a certificate and key.
        let e = err(&["--tls-cert", &cert, "--tls-key", &key]);
        assert!(e.starts_with("--tls-cert/--tls-key: "), "{e}");
        let empty = put("tokens.txt", "# none yet\n\n");
        let e = err(&["--auth-token-file", &empty]);
        assert!(
            e.starts_with("--auth-token-file ") && e.contains("no tokens"),
            "{e}"
        );
        let tokens = put("tokens2.txt", "abc\n");
        let e = err(&["--auth-token-file", &tokens, "--auth-open", "metrics"]);
        assert!(e.starts_with("--auth-open `metrics`"), "{e}");
        let (tls, auth) = security_of(&["--auth-token-file", &tokens]).unwrap();
        assert!(tls.is_none() && auth.is_some());
    }
}
