//! The Prometheus endpoint (`wmunit serve --metrics-addr`, HTTP `GET /metrics`).
//!
//! It exposes the same numbers as the `GetMetrics` RPC, read from [`Metrics`] at each scrape
//! (one source of truth) and written in the OpenMetrics text format by the official client's
//! encoder. Latencies are in seconds,
//! as Prometheus names them; counters end in `_total`.

use std::net::SocketAddr;
use std::sync::Arc;

use axum::Router;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric, NoLabelSet};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Registry;
use tokio::net::TcpListener;
use wmunit_proto::v1 as pb;

use crate::metrics::Metrics;

/// The encoder writes the OpenMetrics text format (Prometheus scrapes it natively).
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

#[derive(Debug)]
struct ServerCollector(Arc<Metrics>);

fn counter(e: &mut DescriptorEncoder, name: &str, help: &str, v: u64) -> std::fmt::Result {
    let c = ConstCounter::new(v);
    c.encode(e.encode_descriptor(name, help, None, c.metric_type())?)
}

fn gauge(e: &mut DescriptorEncoder, name: &str, help: &str, v: f64) -> std::fmt::Result {
    let g = ConstGauge::new(v);
    g.encode(e.encode_descriptor(name, help, None, g.metric_type())?)
}

/// A histogram of the service; values are divided by `per_unit` (1000: ms → s).
fn histogram(
    e: &mut DescriptorEncoder,
    name: &str,
    help: &str,
    h: Option<&pb::Histogram>,
    per_unit: f64,
) -> std::fmt::Result {
    let Some(h) = h else { return Ok(()) };
    // `counts` has one more entry than `bounds`: the values above the last bound.
    let buckets: Vec<(f64, u64)> = h
        .counts
        .iter()
        .enumerate()
        .map(|(i, &c)| (h.bounds.get(i).map_or(f64::INFINITY, |b| b / per_unit), c))
        .collect();
    e.encode_descriptor(name, help, None, MetricType::Histogram)?
        .encode_histogram::<NoLabelSet>(h.sum / per_unit, h.count, &buckets, None)
}

impl Collector for ServerCollector {
    fn encode(&self, mut e: DescriptorEncoder) -> std::fmt::Result {
        let m = self.0.to_pb();
        let outcomes = [
            ("completed", m.rollouts_completed),
            ("invalid", m.rollouts_invalid),
            ("rejected_busy", m.rollouts_rejected_busy),
            ("cancelled", m.rollouts_cancelled),
            ("deadline_exceeded", m.rollouts_deadline_exceeded),
            ("failed", m.rollouts_failed),
        ];
        {
            let mut family = e.encode_descriptor(
                "wmunit_rollouts_finished",
                "Rollouts that ended, by outcome.",
                None,
                MetricType::Counter,
            )?;
            for (outcome, v) in outcomes {
                let labels = [("outcome", outcome)];
                ConstCounter::new(v).encode(family.encode_family(&labels)?)?;
            }
        }
        let session_outcomes = [
            ("refused", m.sessions_refused),
            ("completed", m.sessions_completed),
            ("cancelled", m.sessions_cancelled),
            ("timed_out", m.sessions_timed_out),
            ("invalid", m.sessions_invalid),
            ("failed", m.sessions_failed),
        ];
        {
            let mut family = e.encode_descriptor(
                "wmunit_sessions_finished",
                "Interact sessions that ended (or were refused), by outcome.",
                None,
                MetricType::Counter,
            )?;
            for (outcome, v) in session_outcomes {
                let labels = [("outcome", outcome)];
                ConstCounter::new(v).encode(family.encode_family(&labels)?)?;
            }
        }
        counter(
            &mut e,
            "wmunit_sessions_opened",
            "Interact sessions admitted.",
            m.sessions_opened,
        )?;
        gauge(
            &mut e,
            "wmunit_sessions_open",
            "Interact sessions open now.",
            f64::from(m.sessions_open),
        )?;
        counter(
            &mut e,
            "wmunit_rollouts_received",
            "Rollout requests received.",
            m.rollouts_received,
        )?;
        counter(
            &mut e,
            "wmunit_encode_actions_requests",
            "EncodeActions requests.",
            m.encode_actions_requests,
        )?;
        counter(
            &mut e,
            "wmunit_model_info_requests",
            "GetModelInfo requests.",
            m.model_info_requests,
        )?;
        counter(
            &mut e,
            "wmunit_chunks_generated",
            "Chunks generated (one per rollout per batch step).",
            m.chunks_generated,
        )?;
        counter(
            &mut e,
            "wmunit_frames_generated",
            "Frames generated.",
            m.frames_generated,
        )?;
        gauge(
            &mut e,
            "wmunit_queue_depth",
            "Rollouts waiting for a batch slot.",
            f64::from(m.queue_depth),
        )?;
        gauge(
            &mut e,
            "wmunit_active_rollouts",
            "Rollouts in the running batch.",
            f64::from(m.active),
        )?;
        gauge(
            &mut e,
            "wmunit_uptime_seconds",
            "Seconds since the server started.",
            m.uptime_s,
        )?;
        histogram(
            &mut e,
            "wmunit_time_to_first_chunk_seconds",
            "From a rollout's arrival to its first chunk.",
            m.time_to_first_chunk_ms.as_ref(),
            1000.0,
        )?;
        histogram(
            &mut e,
            "wmunit_chunk_step_seconds",
            "One batch step (a chunk for every rollout in the batch).",
            m.step_ms.as_ref(),
            1000.0,
        )?;
        histogram(
            &mut e,
            "wmunit_batch_size",
            "Rollouts advanced together per step.",
            m.batch_size.as_ref(),
            1.0,
        )?;
        histogram(
            &mut e,
            "wmunit_rollout_seconds",
            "From a rollout's arrival to its last chunk.",
            m.rollout_ms.as_ref(),
            1000.0,
        )?;
        histogram(
            &mut e,
            "wmunit_session_chunk_seconds",
            "From an Interact chunk message's arrival to its frames being sent.",
            m.session_chunk_ms.as_ref(),
            1000.0,
        )
    }
}

/// A registry whose one collector reads `metrics` at each scrape.
pub fn registry(metrics: Arc<Metrics>) -> Registry {
    let mut registry = Registry::default();
    registry.register_collector(Box::new(ServerCollector(metrics)));
    registry
}

/// The scrape body of `registry`.
pub fn render(registry: &Registry) -> Result<String, std::fmt::Error> {
    let mut text = String::new();
    prometheus_client::encoding::text::encode(&mut text, registry)?;
    Ok(text)
}

/// Serves `GET /metrics` on `listener` until the task is dropped or aborted.
pub async fn serve_metrics(listener: TcpListener, registry: Registry) -> std::io::Result<()> {
    let registry = Arc::new(registry);
    let app = Router::new().route(
        "/metrics",
        get(move || {
            let registry = registry.clone();
            async move {
                match render(&registry) {
                    Ok(text) => (StatusCode::OK, [(header::CONTENT_TYPE, CONTENT_TYPE)], text)
                        .into_response(),
                    Err(_) => (
                        StatusCode::INTERNAL_SERVER_ERROR,
                        "cannot encode the metrics",
                    )
                        .into_response(),
                }
            }
        }),
    );
    axum::serve(listener, app).await
}

/// Binds `addr` for [`serve_metrics`]; the address actually bound (port 0 picks one).
pub async fn bind(addr: SocketAddr) -> std::io::Result<(TcpListener, SocketAddr)> {
    let listener = TcpListener::bind(addr).await?;
    let bound = listener.local_addr()?;
    Ok((listener, bound))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scrape_holds_every_counter_and_cumulative_buckets() {
        let metrics = Arc::new(Metrics::new());
        metrics.received();
        metrics.count(&metrics.rollouts_completed);
        metrics.step(3.0, 2, 8);
        metrics.step(70.0, 1, 4);
        let text = render(&registry(metrics)).unwrap();
        assert!(text.contains("wmunit_rollouts_finished_total{outcome=\"completed\"} 1"));
        assert!(text.contains("wmunit_rollouts_finished_total{outcome=\"failed\"} 0"));
        assert!(text.contains("wmunit_frames_generated_total 12"));
        // 3 ms and 70 ms: the 0.005 s bucket holds one, the 0.1 s bucket both (cumulative).
        assert!(
            text.contains("wmunit_chunk_step_seconds_bucket{le=\"0.005\"} 1"),
            "{text}"
        );
        assert!(text.contains("wmunit_chunk_step_seconds_bucket{le=\"0.1\"} 2"));
        assert!(text.contains("wmunit_chunk_step_seconds_bucket{le=\"+Inf\"} 2"));
        assert!(text.contains("wmunit_chunk_step_seconds_count 2"));
        assert!(text.contains("wmunit_sessions_finished_total{outcome=\"timed_out\"} 0"));
        assert!(text.contains("wmunit_sessions_open 0"));
    }
}
