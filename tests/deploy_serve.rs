//! The Deployment's `wmunit serve` line, run as written (checkpoint and ports substituted): the
//! gRPC health service answers the probes' queries, a rollout goes through, `/metrics` parses as
//! Prometheus text and counts it, and SIGTERM ends the server cleanly. (Its own test binary: the
//! test sends SIGTERM to its own process.)

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

mod serve_support;

use std::io::{Read, Write};
use std::path::Path;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use serve_support::{collect, request};
use tonic::transport::Endpoint;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use wmunit_model::wm::{CondMode, tiny::write_tiny_checkpoint};
use wmunit_proto::v1 as pb;
use wmunit_proto::v1::world_model_client::WorldModelClient;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The Deployment's container args.
fn deployment_args() -> Vec<String> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/k8s/deployment.yaml");
    let text = std::fs::read_to_string(path).unwrap();
    let line = text
        .lines()
        .find_map(|l| l.trim().strip_prefix("args: "))
        .expect("deployment.yaml has an args line");
    serde_json::from_str(line).unwrap()
}

fn scrape(addr: &str) -> String {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(
        s,
        "GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    let (head, body) = text.split_once("\r\n\r\n").unwrap();
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(
        head.to_ascii_lowercase()
            .contains("content-type: application/openmetrics-text"),
        "{head}"
    );
    body.to_string()
}

#[test]
fn the_deployments_serve_line_answers_probes_rollouts_and_scrapes() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("tiny");
    write_tiny_checkpoint(&ckpt, CondMode::Unit, 0).unwrap();
    let (grpc, metrics) = (
        format!("127.0.0.1:{}", free_port()),
        format!("127.0.0.1:{}", free_port()),
    );
    let mut args = deployment_args();
    assert_eq!(args[0], "serve");
    for a in &mut args {
        *a = a
            .replace(
                "/usr/local/share/wmunit/weights/wm-unit-tabletop",
                ckpt.to_str().unwrap(),
            )
            .replace("0.0.0.0:50051", &grpc)
            .replace("0.0.0.0:9090", &metrics);
    }
    assert!(args.contains(&grpc) && args.contains(&metrics), "{args:?}");
    let server = std::thread::spawn(move || {
        wmunit_cli::main_with_args(std::iter::once("wmunit".to_string()).chain(args))
    });

    let rt = tokio::runtime::Runtime::new().unwrap();
    let url = format!("http://{grpc}");
    let channel = rt.block_on(async {
        let t = Instant::now();
        loop {
            if let Ok(ch) = Endpoint::from_shared(url.clone()).unwrap().connect().await {
                return ch;
            }
            assert!(
                t.elapsed() < Duration::from_secs(60),
                "serve never listened"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    // The probes: the server as a whole (startup, liveness) and the world model (readiness).
    let mut health = HealthClient::new(channel.clone());
    for service in ["", "wmunit.v1.WorldModel"] {
        let status = rt
            .block_on(health.check(HealthCheckRequest {
                service: service.into(),
            }))
            .unwrap()
            .into_inner()
            .status;
        assert_eq!(status, ServingStatus::Serving as i32, "service `{service}`");
    }
    let mut client = WorldModelClient::new(channel);
    let info = rt
        .block_on(client.get_model_info(pb::GetModelInfoRequest {}))
        .unwrap()
        .into_inner();
    let chunks = rt
        .block_on(collect(&mut client, request(&info, 2, 1, 2)))
        .unwrap();
    assert_eq!(chunks.len(), 2);

    // The server counts a rollout as completed after its last chunk went out.
    let t = Instant::now();
    let body = loop {
        let body = scrape(&metrics);
        if body.contains("wmunit_rollouts_finished_total{outcome=\"completed\"} 1")
            || t.elapsed() > Duration::from_secs(10)
        {
            break body;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let lines = body.lines().map(|l| Ok(l.to_string()));
    let scrape = prometheus_parse::Scrape::parse(lines).unwrap();
    let value = |name: &str, label: Option<(&str, &str)>| {
        scrape
            .samples
            .iter()
            .find(|s| s.metric == name && label.is_none_or(|(k, v)| s.labels.get(k) == Some(v)))
            .map(|s| s.value.clone())
            .unwrap_or_else(|| panic!("no sample `{name}` {label:?} in\n{body}"))
    };
    // OpenMetrics names a counter family without its `_total` samples' suffix, which this
    // (Prometheus-format) parser does not join up: it reads the samples as untyped.
    assert!(
        body.contains("# TYPE wmunit_rollouts_finished counter"),
        "{body}"
    );
    assert!(matches!(
        value("wmunit_rollouts_finished_total", Some(("outcome", "completed"))),
        prometheus_parse::Value::Counter(v) | prometheus_parse::Value::Untyped(v) if v == 1.0
    ));
    assert!(matches!(
        value("wmunit_queue_depth", None),
        prometheus_parse::Value::Gauge(v) if v == 0.0
    ));
    // Interact sessions are counted the same way (none opened here).
    assert!(matches!(
        value("wmunit_sessions_open", None),
        prometheus_parse::Value::Gauge(v) if v == 0.0
    ));
    assert!(matches!(
        value("wmunit_sessions_finished_total", Some(("outcome", "timed_out"))),
        prometheus_parse::Value::Counter(v) | prometheus_parse::Value::Untyped(v) if v == 0.0
    ));
    match value("wmunit_chunk_step_seconds", None) {
        prometheus_parse::Value::Histogram(buckets) => {
            let last = buckets.last().unwrap();
            assert!(
                last.less_than.is_infinite() && last.count >= 1.0,
                "{buckets:?}"
            );
        }
        v => panic!("wmunit_chunk_step_seconds is {v:?}"),
    }

    let kill = std::process::Command::new("kill")
        .args(["-TERM", &std::process::id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    assert_eq!(server.join().unwrap(), ExitCode::SUCCESS);
}
