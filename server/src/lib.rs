//! The WM-UniT gRPC service (`wmunit.v1.WorldModel`, see `proto/wmunit/v1/world_model.proto`),
//! with the standard health service and server reflection (v1 and v1alpha).
//!
//! Layers, from the wire inwards:
//! - [`service`]: thin tonic handlers;
//! - [`convert`]: protobuf ↔ domain conversion and every request check (INVALID_ARGUMENT naming the
//!   field and what was expected, before any work is done);
//! - [`scheduler`]: the thread that owns the model, batches concurrent rollouts chunk by chunk,
//!   bounds the queue and drops cancelled or expired rollouts within one chunk;
//! - [`engine`]: the plain Rust API of a world model the scheduler drives ([`Engine`]),
//!   implemented for `wmunit_model::wm::WorldModel` ([`world_model`]) and by
//!   [`fake::FakeEngine`] for tests.

pub mod auth;
pub mod convert;
pub mod engine;
pub mod fake;
pub mod layers;
pub mod metrics;
pub mod prometheus;
pub mod scheduler;
pub mod service;
pub mod tls;
pub mod world_model;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tokio_stream::wrappers::TcpListenerStream;
use tracing::{info, warn};
use wmunit_proto::v1::world_model_server::WorldModelServer;

pub use auth::{Auth, OpenService};
pub use convert::Limits;
pub use engine::{Engine, EngineError, EngineInfo, RolloutSpec, RolloutState};
use metrics::Metrics;
use scheduler::{Scheduler, SchedulerConfig};
use service::WorldModelService;
pub use tls::ServerTls;

/// Server settings (the `wmunit serve` flags).
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Rollouts advanced together in one forward pass.
    pub max_batch: usize,
    /// Rollouts waiting for a batch slot before new ones get RESOURCE_EXHAUSTED.
    pub max_queue: usize,
    /// Largest accepted request message in bytes (larger ones get a gRPC error before decoding).
    pub max_message_bytes: usize,
    /// Chunks buffered per stream for a client that reads slowly.
    pub stream_buffer: usize,
    /// Interact sessions open at once before new ones get RESOURCE_EXHAUSTED.
    pub max_sessions: usize,
    /// Chunks one Interact session may generate.
    pub max_session_chunks: usize,
    /// How long an Interact session may wait for its next chunk before it is closed.
    pub session_idle_timeout: Duration,
    pub limits: Limits,
    /// On shutdown, how long in-flight rollouts may run on before they are cancelled.
    pub shutdown_grace: Duration,
    /// Where to serve the Prometheus text endpoint (`GET /metrics`); none by default.
    pub metrics_addr: Option<SocketAddr>,
    /// TLS on the gRPC port (mutual with a client CA); plain HTTP/2 without.
    pub tls: Option<ServerTls>,
    /// Bearer tokens every request must carry (except open services); none by default.
    pub auth: Option<Auth>,
}

impl Default for ServerConfig {
    fn default() -> ServerConfig {
        ServerConfig {
            max_batch: 8,
            max_queue: 32,
            max_message_bytes: 4 << 20,
            stream_buffer: 4,
            max_sessions: 16,
            max_session_chunks: 10_000,
            session_idle_timeout: Duration::from_secs(60),
            limits: Limits::default(),
            shutdown_grace: Duration::from_secs(30),
            metrics_addr: None,
            tls: None,
            auth: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("cannot start the engine thread: {0}")]
    Thread(std::io::Error),
    #[error("server reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error("gRPC transport: {0}")]
    Transport(#[from] tonic::transport::Error),
}

/// Serves `engine` on `listener` until `shutdown` resolves, then stops taking rollouts, lets the
/// running ones finish for up to `shutdown_grace`, cancels the rest with UNAVAILABLE, and returns.
pub async fn serve<E: Engine>(
    engine: E,
    config: ServerConfig,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), ServeError> {
    let info = engine.info();
    let metrics = Arc::new(Metrics::new());
    let limits = Limits {
        max_chunks: config.limits.max_chunks.min(info.max_chunks),
        ..config.limits.clone()
    };
    let scheduler_config = SchedulerConfig {
        max_batch: config.max_batch,
        max_queue: config.max_queue,
        stream_buffer: config.stream_buffer,
        max_sessions: config.max_sessions,
        max_session_chunks: config.max_session_chunks,
        session_idle: config.session_idle_timeout,
    };
    let scheduler =
        Scheduler::start(engine, scheduler_config, metrics.clone()).map_err(ServeError::Thread)?;
    let service = WorldModelService {
        model_info: convert::model_info(
            &info,
            &limits,
            &scheduler_config,
            config.max_message_bytes,
        ),
        info: Arc::new(info),
        limits,
        scheduler: scheduler.clone(),
        metrics: metrics.clone(),
        stream_buffer: config.stream_buffer,
        next_id: AtomicU64::new(0),
        session_idle: config.session_idle_timeout,
    };
    // Dropped (and so stopped) when `serve` returns.
    let _metrics_task = match config.metrics_addr {
        Some(addr) => {
            let (listener, bound) = prometheus::bind(addr)
                .await
                .map_err(|source| ServeError::Bind { addr, source })?;
            info!(addr = %bound, "serving Prometheus metrics on /metrics");
            eprintln!("metrics on {bound}");
            let registry = prometheus::registry(metrics.clone());
            Some(AbortOnDrop(tokio::spawn(async move {
                if let Err(e) = prometheus::serve_metrics(listener, registry).await {
                    warn!("the metrics endpoint stopped: {e}");
                }
            })))
        }
        None => None,
    };
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter
        .set_serving::<WorldModelServer<WorldModelService>>()
        .await;
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(wmunit_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;

    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let max_message_bytes = config.max_message_bytes;
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = &config.tls {
        builder = builder.tls_config(tls.config())?;
    }
    let server = builder
        .trace_fn(|req| tracing::info_span!("grpc", method = %req.uri().path()))
        .layer(tower::util::MapResponseLayer::new(move |res| {
            layers::oversize_is_invalid_argument(res, max_message_bytes)
        }))
        .layer(auth::AuthLayer::new(config.auth.clone()))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(
            WorldModelServer::new(service).max_decoding_message_size(config.max_message_bytes),
        )
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), async {
            let _ = stop_rx.await;
        });
    tokio::pin!(server);
    tokio::pin!(shutdown);
    tokio::select! {
        r = &mut server => {
            scheduler.cancel_all();
            join(&scheduler).await;
            return r.map_err(ServeError::from);
        }
        () = &mut shutdown => {}
    }
    info!(
        grace_s = config.shutdown_grace.as_secs_f64(),
        "shutting down: finishing in-flight rollouts"
    );
    health_reporter
        .set_not_serving::<WorldModelServer<WorldModelService>>()
        .await;
    scheduler.begin_shutdown();
    let _ = stop_tx.send(());
    let result = match tokio::time::timeout(config.shutdown_grace, &mut server).await {
        Ok(r) => r,
        Err(_) => {
            warn!("grace period over: cancelling the remaining rollouts");
            scheduler.cancel_all();
            match tokio::time::timeout(Duration::from_secs(5), &mut server).await {
                Ok(r) => r,
                Err(_) => {
                    warn!("clients did not close their streams; dropping the connections");
                    Ok(())
                }
            }
        }
    };
    scheduler.cancel_all();
    join(&scheduler).await;
    info!("server stopped");
    result.map_err(ServeError::from)
}

/// Aborts a background task when dropped.
struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

async fn join(scheduler: &Scheduler) {
    let s = scheduler.clone();
    if tokio::task::spawn_blocking(move || s.join()).await.is_err() {
        warn!("could not join the engine thread");
    }
}

/// A server running on the current tokio runtime (tests, benchmarks, the in-process demo).
pub struct RunningServer {
    pub addr: SocketAddr,
    tls: bool,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), ServeError>>,
}

impl RunningServer {
    /// Binds `addr` (port 0 picks a free port) and serves `engine` in a background task.
    pub async fn start<E: Engine>(
        engine: E,
        config: ServerConfig,
        addr: SocketAddr,
    ) -> Result<RunningServer, ServeError> {
        let listener = TcpListener::bind(addr)
            .await
            .map_err(|source| ServeError::Bind { addr, source })?;
        let addr = listener
            .local_addr()
            .map_err(|source| ServeError::Bind { addr, source })?;
        let tls = config.tls.is_some();
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(serve(engine, config, listener, async {
            let _ = stopped.await;
        }));
        Ok(RunningServer {
            addr,
            tls,
            stop: Some(stop),
            task,
        })
    }

    /// `http://ADDR`, or `https://ADDR` with TLS, for clients.
    pub fn url(&self) -> String {
        let scheme = if self.tls { "https" } else { "http" };
        format!("{scheme}://{}", self.addr)
    }

    /// Shuts down gracefully (as on SIGTERM) and waits for the server to end.
    pub async fn shutdown(mut self) -> Result<(), ServeError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        match (&mut self.task).await {
            Ok(r) => r,
            Err(e) => Err(ServeError::Thread(std::io::Error::other(e.to_string()))),
        }
    }
}
