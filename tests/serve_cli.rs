#![allow(clippy::unwrap_used)]
//! `wmunit serve` itself, the command a user runs: it serves a checkpoint and, on SIGTERM, lets
//! the rollout in flight finish, ends open Interact sessions with UNAVAILABLE, refuses new work
//! and exits cleanly. (Its own test binary, since
//! the test sends SIGTERM to its own process, which the server's handler catches.)

mod serve_support;

use std::process::ExitCode;
use std::time::{Duration, Instant};

use serve_support::{Session, collect, request, session_messages};
use tonic::transport::Endpoint;
use wmunit_model::wm::{CondMode, tiny::write_tiny_checkpoint};
use wmunit_proto::v1 as pb;
use wmunit_proto::v1::world_model_client::WorldModelClient;

#[test]
fn serve_runs_until_sigterm_and_drains_in_flight_rollouts() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("tiny");
    write_tiny_checkpoint(&ckpt, CondMode::Unit, 0).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let addr = format!("127.0.0.1:{port}");
    let server = {
        let (ckpt, addr) = (ckpt.display().to_string(), addr.clone());
        std::thread::spawn(move || {
            wmunit_cli::main_with_args([
                "wmunit",
                "serve",
                "--checkpoint",
                &ckpt,
                "--addr",
                &addr,
                "--max-batch",
                "2",
                "--shutdown-grace-s",
                "20",
            ])
        })
    };
    let rt = tokio::runtime::Runtime::new().unwrap();
    let url = format!("http://{addr}");
    let mut client = rt.block_on(async {
        let t = Instant::now();
        loop {
            if let Ok(ch) = Endpoint::from_shared(url.clone()).unwrap().connect().await {
                let mut c = WorldModelClient::new(ch);
                if c.get_model_info(pb::GetModelInfoRequest {}).await.is_ok() {
                    return c;
                }
            }
            assert!(
                t.elapsed() < Duration::from_secs(60),
                "wmunit serve never answered"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    let info = rt
        .block_on(client.get_model_info(pb::GetModelInfoRequest {}))
        .unwrap()
        .into_inner();
    assert_eq!(info.max_batch, 2);
    // A rollout long enough to be in flight when SIGTERM arrives.
    let in_flight = {
        let mut c = client.clone();
        let req = request(&info, 6, 1, 40);
        rt.spawn(async move {
            let mut stream = c.rollout(req).await?.into_inner();
            let mut n = 0;
            while stream.message().await?.is_some() {
                n += 1;
            }
            Ok::<_, tonic::Status>(n)
        })
    };
    rt.block_on(async {
        let t = Instant::now();
        loop {
            let m = client
                .get_metrics(pb::GetMetricsRequest {})
                .await
                .unwrap()
                .into_inner();
            if m.chunks_generated > 0 {
                break;
            }
            assert!(t.elapsed() < Duration::from_secs(60));
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    });
    // An Interact session that has had one chunk and waits for the next when SIGTERM arrives.
    let messages = session_messages(&request(&info, 2, 3, 1));
    let mut session = rt.block_on(async {
        let mut s = Session::open(&mut client, messages[0].clone())
            .await
            .unwrap();
        s.send(messages[1].clone()).await;
        assert!(s.next().await.unwrap().is_some());
        s
    });
    let session_end = rt.spawn(async move { session.next().await });
    let kill = std::process::Command::new("kill")
        .args(["-TERM", &std::process::id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    // The rollout in flight runs to its end; the session is told the server is going away.
    assert_eq!(rt.block_on(in_flight).unwrap().unwrap(), 6);
    let e = rt.block_on(session_end).unwrap().err().unwrap();
    assert_eq!(e.code(), tonic::Code::Unavailable, "{e:?}");
    // The command returns success, and nothing listens any more.
    assert_eq!(server.join().unwrap(), ExitCode::SUCCESS);
    let refused = rt.block_on(async {
        match Endpoint::from_shared(url).unwrap().connect().await {
            Err(_) => true,
            Ok(ch) => collect(&mut WorldModelClient::new(ch), request(&info, 1, 2, 1))
                .await
                .is_err(),
        }
    });
    assert!(refused);
}
