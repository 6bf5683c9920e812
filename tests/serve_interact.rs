#![allow(clippy::unwrap_used)]
//! End to end: Interact sessions through a real `wmunit-server` on 127.0.0.1 serving a tiny
//! random checkpoint — a session equals the rollout with the same inputs, bad messages, the
//! session cap, idle sessions, clients that go away, and shutdown.

mod serve_support;

use std::time::Duration;

use serve_support::{Session, TestServer, collect, request, session_messages};
use tonic::Code;
use wmunit_proto::v1 as pb;
use wmunit_server::ServerConfig;

fn config(max_sessions: usize, idle: Duration) -> ServerConfig {
    ServerConfig {
        max_batch: 4,
        max_queue: 4,
        max_sessions,
        session_idle_timeout: idle,
        shutdown_grace: Duration::from_secs(10),
        ..ServerConfig::default()
    }
}

fn chunk_with(actions: pb::FloatTensor, state: Vec<f32>) -> pb::InteractRequest {
    pb::InteractRequest {
        message: Some(pb::interact_request::Message::Chunk(pb::ActionChunk {
            actions: Some(actions),
            state,
        })),
    }
}

#[test]
fn a_session_returns_the_frames_of_the_rollout_with_the_same_inputs() {
    let s = TestServer::start(config(4, Duration::from_secs(30)));
    let info = s.info();
    assert_eq!(info.max_sessions, 4);
    assert_eq!(info.session_idle_timeout_s, 30.0);
    assert!(info.max_session_chunks > 0);
    let req = request(&info, 3, 11, 2);
    let mut c = s.client();
    let rollout = s.rt.block_on(collect(&mut c, req.clone())).unwrap();
    let mut messages = session_messages(&req).into_iter();
    let replies = s.rt.block_on(async {
        let mut session = Session::open(&mut c, messages.next().unwrap())
            .await
            .unwrap();
        let mut replies = Vec::new();
        // One chunk at a time: each reply comes before the next chunk is sent, as a policy does.
        for m in messages {
            session.send(m).await;
            replies.push(session.next().await.unwrap().unwrap());
        }
        session.close();
        assert!(session.next().await.unwrap().is_none(), "not ended with OK");
        replies
    });
    assert_eq!(replies.len(), 3);
    for (k, (r, c)) in replies.iter().zip(&rollout).enumerate() {
        assert_eq!(r.index as usize, k);
        assert_eq!((r.width, r.height), (c.width, c.height));
        assert_eq!(r.encoding, pb::FrameEncoding::RawRgb8 as i32);
        assert_eq!(r.frames, c.frames, "chunk {k} differs from the rollout's");
        let t = r.timing.unwrap();
        assert!(t.since_request_ms >= t.compute_ms && t.batch_size >= 1);
    }
    s.wait_for(10, "the session counted as completed", |m| {
        m.sessions_opened == 1 && m.sessions_completed == 1 && m.sessions_open == 0
    });
    let m = s.metrics();
    assert_eq!(m.session_chunk_ms.unwrap().count, 3);
}

#[test]
fn bad_messages_are_invalid_argument_naming_the_message_and_end_only_their_session() {
    let s = TestServer::start(config(8, Duration::from_secs(30)));
    let info = s.info();
    let req = request(&info, 3, 5, 1);
    let messages = session_messages(&req);
    let mut c = s.client();
    s.rt.block_on(async {
        // A bad opening is refused at once.
        let mut open = messages[0].clone();
        if let Some(pb::interact_request::Message::Open(o)) = &mut open.message {
            o.state.pop();
        }
        let e = Session::open(&mut c, open).await.err().unwrap();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(
            e.message().starts_with("message 0: open.state"),
            "{}",
            e.message()
        );
        // So is a session that starts with a chunk.
        let e = Session::open(&mut c, messages[1].clone())
            .await
            .err()
            .unwrap();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(
            e.message().contains("message 0: expected `open`"),
            "{}",
            e.message()
        );

        // Mid-session: a good chunk, then a chunk of the wrong shape, while another session
        // runs next to it.
        let mut bad = Session::open(&mut c, messages[0].clone()).await.unwrap();
        let mut good = Session::open(&mut c, messages[0].clone()).await.unwrap();
        bad.send(messages[1].clone()).await;
        assert_eq!(bad.next().await.unwrap().unwrap().index, 0);
        let mut wrong = req.actions.clone().unwrap();
        wrong.shape = vec![info.horizon, wrong.shape[2] - 1];
        wrong
            .data
            .truncate((info.horizon * wrong.shape[1]) as usize);
        bad.send(chunk_with(wrong, vec![])).await;
        let e = bad.next().await.err().unwrap();
        assert_eq!(e.code(), Code::InvalidArgument);
        assert!(
            e.message().starts_with("message 2: chunk.actions.shape"),
            "{}",
            e.message()
        );
        for m in &messages[1..] {
            good.send(m.clone()).await;
            assert!(good.next().await.unwrap().is_some());
        }
        good.close();
        assert!(good.next().await.unwrap().is_none());

        // A second opening, a non-finite state and an empty message.
        let one_chunk = match &messages[1].message {
            Some(pb::interact_request::Message::Chunk(ch)) => ch.actions.clone().unwrap(),
            _ => unreachable!(),
        };
        let state_dim = req.state.len();
        let cases: Vec<(pb::InteractRequest, &str)> = vec![
            (messages[0].clone(), "message 1: expected `chunk`"),
            (
                chunk_with(one_chunk.clone(), vec![f32::NAN; state_dim]),
                "message 1: chunk.state[0]",
            ),
            (
                chunk_with(one_chunk.clone(), vec![0.0; state_dim + 1]),
                "message 1: chunk.state",
            ),
            (
                pb::InteractRequest { message: None },
                "message 1: expected `chunk`",
            ),
        ];
        for (m, want) in cases {
            let mut session = Session::open(&mut c, messages[0].clone()).await.unwrap();
            session.send(m).await;
            let e = session.next().await.err().unwrap();
            assert_eq!(e.code(), Code::InvalidArgument, "{want}");
            assert!(e.message().starts_with(want), "{want}: {}", e.message());
        }
    });
    s.wait_for(10, "every session closed", |m| {
        m.sessions_open == 0 && m.sessions_invalid == 7 && m.sessions_completed == 1
    });
}

#[test]
fn the_session_cap_refuses_and_an_idle_session_is_closed() {
    let s = TestServer::start(config(1, Duration::from_millis(400)));
    let info = s.info();
    let messages = session_messages(&request(&info, 1, 5, 1));
    let mut c = s.client();
    s.rt.block_on(async {
        let mut first = Session::open(&mut c, messages[0].clone()).await.unwrap();
        let e = Session::open(&mut c, messages[0].clone())
            .await
            .err()
            .unwrap();
        assert_eq!(e.code(), Code::ResourceExhausted);
        assert!(e.message().contains("sessions open"), "{}", e.message());
        // The first session gets one chunk, then its client thinks for too long.
        first.send(messages[1].clone()).await;
        assert!(first.next().await.unwrap().is_some());
        let t = std::time::Instant::now();
        let e = first.next().await.err().unwrap();
        assert_eq!(e.code(), Code::DeadlineExceeded);
        assert!(e.message().contains("idle timeout"), "{}", e.message());
        assert!(
            t.elapsed() >= Duration::from_millis(300),
            "{:?}",
            t.elapsed()
        );
        // Its place is free again.
        let mut next = Session::open(&mut c, messages[0].clone()).await.unwrap();
        next.send(messages[1].clone()).await;
        assert!(next.next().await.unwrap().is_some());
    });
    let m = s.metrics();
    assert_eq!((m.sessions_refused, m.sessions_timed_out), (1, 1));
}

#[test]
fn a_client_that_goes_away_frees_its_session() {
    let s = TestServer::start(config(1, Duration::from_secs(60)));
    let info = s.info();
    // Slow chunks, so the client leaves while its chunk is being made.
    let messages = session_messages(&request(&info, 2, 5, 200));
    let mut c = s.client();
    s.rt.block_on(async {
        let session = Session::open(&mut c, messages[0].clone()).await.unwrap();
        session.send(messages[1].clone()).await;
        drop(session);
    });
    s.wait_for(20, "the session freed", |m| m.sessions_open == 0);
    let m = s.metrics();
    assert_eq!(m.sessions_cancelled + m.sessions_completed, 1, "{m:?}");
    // The one place is free for the next client.
    s.rt.block_on(async {
        let mut next = Session::open(&mut c, messages[0].clone()).await.unwrap();
        next.close();
        assert!(next.next().await.unwrap().is_none());
    });
}

#[test]
fn shutdown_ends_an_open_session_unavailable_after_its_chunks() {
    let mut s = TestServer::start(config(4, Duration::from_secs(60)));
    let info = s.info();
    let messages = session_messages(&request(&info, 2, 5, 1));
    let mut c = s.client();
    let mut session = s.rt.block_on(async {
        let mut session = Session::open(&mut c, messages[0].clone()).await.unwrap();
        session.send(messages[1].clone()).await;
        assert!(session.next().await.unwrap().is_some());
        session
    });
    let waiting = s.rt.spawn(async move { session.next().await });
    s.stop();
    let e = s.rt.block_on(waiting).unwrap().err().unwrap();
    assert_eq!(e.code(), Code::Unavailable);
    assert!(e.message().contains("after 1 chunks"), "{}", e.message());
}

#[test]
fn bench_serve_runs_interactive_clients() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let args = [
        "wmunit",
        "bench",
        "serve",
        "--sessions",
        "--clients",
        "3",
        "--duration-s",
        "1",
        "--max-batch",
        "2",
        "--chunks",
        "2",
        "--steps",
        "1",
        "--json",
        json.to_str().unwrap(),
    ];
    assert_eq!(
        wmunit_cli::main_with_args(args),
        std::process::ExitCode::SUCCESS
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let run = &r["runs"][0];
    assert_eq!(run["errors"], 0, "{r}");
    let sessions = run["sessions"].as_u64().unwrap();
    assert!(sessions >= 3, "{r}");
    assert_eq!(run["chunks"].as_u64().unwrap(), 2 * sessions);
    let (p50, p99) = (
        run["chunk_p50_ms"].as_f64().unwrap(),
        run["chunk_p99_ms"].as_f64().unwrap(),
    );
    assert!(p50 > 0.0 && p99 >= p50, "{r}");
}

#[test]
fn a_session_past_its_deadline_ends_with_deadline_exceeded() {
    let s = TestServer::start(config(2, Duration::from_secs(60)));
    let info = s.info();
    let messages = session_messages(&request(&info, 1, 5, 1));
    let mut c = s.client();
    let e = s.rt.block_on(async {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tx.send(messages[0].clone()).await.unwrap();
        let mut req = tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx));
        req.set_timeout(Duration::from_millis(300));
        let mut replies = c.interact(req).await.unwrap().into_inner();
        tx.send(messages[1].clone()).await.unwrap();
        assert!(replies.message().await.unwrap().is_some());
        // The client keeps the session open past the call's deadline.
        replies.message().await.err().unwrap()
    });
    assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
    s.wait_for(10, "the session freed", |m| {
        m.sessions_open == 0 && m.sessions_timed_out == 1
    });
}

#[test]
fn a_session_that_never_opens_is_refused_after_the_idle_time() {
    let s = TestServer::start(config(2, Duration::from_millis(300)));
    let mut c = s.client();
    let e = s.rt.block_on(async {
        let (tx, rx) = tokio::sync::mpsc::channel::<pb::InteractRequest>(1);
        let r = c
            .interact(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await;
        drop(tx);
        r.err().unwrap()
    });
    assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
    assert!(
        e.message().starts_with("message 0: no `open`"),
        "{}",
        e.message()
    );
    assert_eq!(s.metrics().sessions_timed_out, 1);
}
