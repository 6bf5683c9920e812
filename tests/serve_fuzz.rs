#![allow(clippy::unwrap_used)]
//! A bounded fuzz test of request decoding and validation: random bytes, mutated encodings of a
//! valid request and random field values go through prost decoding and the service's validation
//! (against the tiny checkpoint's real model info); none may panic, every refusal must name a
//! field, every acceptance must satisfy the engine's preconditions. Then a sample of them goes
//! through a real server, whose answer must agree with the local verdict and never be anything
//! but a complete stream or INVALID_ARGUMENT. The same for Interact messages: the opening and the
//! action chunks of a session.

mod serve_support;

use std::time::{Duration, Instant};

use prost::Message;
use serve_support::{Session, TestServer, collect, png, request, session_messages};
use wmunit_proto::v1 as pb;
use wmunit_server::convert::{Invalid, Limits, chunk_spec, rollout_spec, session_spec};
use wmunit_server::{Engine, EngineInfo, ServerConfig};

/// xorshift64*: a seeded, dependency-free generator.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
    fn chance(&mut self, p: f64) -> bool {
        ((self.next() >> 11) as f64) < p * (1u64 << 53) as f64
    }
    fn float(&mut self) -> f32 {
        match self.below(12) {
            0 => f32::NAN,
            1 => f32::INFINITY,
            2 => f32::NEG_INFINITY,
            3 => f32::MAX,
            4 => -0.0,
            _ => (self.next() as i64 as f64 / i64::MAX as f64 * 10.0) as f32,
        }
    }
}

/// One to five random byte edits of an encoding: a bit flipped, a byte dropped or one inserted.
fn flip_drop_insert(rng: &mut Rng, b: &mut Vec<u8>) {
    for _ in 0..=rng.below(4) {
        if b.is_empty() {
            return;
        }
        let i = rng.below(b.len() as u64) as usize;
        match rng.below(3) {
            0 => b[i] ^= 1 << rng.below(8),
            1 => {
                b.remove(i);
            }
            _ => b.insert(i, rng.next() as u8),
        }
    }
}

fn tiny_info() -> (EngineInfo, tempfile::TempDir) {
    use wmunit_model::wm::{CondMode, WorldModel, tiny::write_tiny_checkpoint};
    let dir = tempfile::tempdir().unwrap();
    write_tiny_checkpoint(&dir.path().join("m"), CondMode::Unit, 0).unwrap();
    let model = WorldModel::load(&dir.path().join("m"), &burn::tensor::Device::flex()).unwrap();
    (Engine::info(&model), dir)
}

fn mutate_fields(rng: &mut Rng, r: &mut pb::RolloutRequest, info: &pb::ModelInfo) {
    for _ in 0..=rng.below(3) {
        match rng.below(14) {
            0 => r.chunks = rng.below(12) as u32,
            1 => {
                r.steps = [None, Some(0), Some(1), Some(300), Some(rng.next() as u32)]
                    [rng.below(5) as usize]
            }
            2 => {
                r.guidance = if rng.chance(0.3) {
                    None
                } else {
                    Some(rng.float())
                }
            }
            3 => r.cond_mode = rng.below(6) as i32 - 1,
            4 => r.frame_encoding = rng.below(5) as i32 - 1,
            5 => {
                r.embodiment = match rng.below(4) {
                    0 => None,
                    1 => Some(pb::rollout_request::Embodiment::EmbodimentId(
                        rng.below(40) as u32
                    )),
                    2 => Some(pb::rollout_request::Embodiment::EmbodimentName(
                        "tabletop_human".into(),
                    )),
                    _ => Some(pb::rollout_request::Embodiment::EmbodimentName(
                        String::from_utf8_lossy(&rng.next().to_le_bytes()).into_owned(),
                    )),
                }
            }
            6 => {
                let n = rng.below(12) as usize;
                r.state = (0..n).map(|_| rng.float()).collect();
            }
            7 => {
                if let Some(a) = r.actions.as_mut() {
                    let n = rng.below(4) as usize;
                    a.shape = (0..n).map(|_| rng.below(10) as u32).collect();
                }
            }
            8 => {
                if let Some(a) = r.actions.as_mut()
                    && !a.data.is_empty()
                {
                    let i = rng.below(a.data.len() as u64) as usize;
                    a.data[i] = rng.float();
                }
            }
            9 => {
                if let Some(a) = r.actions.as_mut() {
                    let keep = rng.below(a.data.len() as u64 + 3) as usize;
                    a.data.resize(keep, 0.25);
                }
            }
            10 => r.actions = None,
            11 => {
                let (w, h) = (1 + rng.below(48) as u32, 1 + rng.below(48) as u32);
                let mut bytes = png(w, h);
                if rng.chance(0.5) {
                    let cut = rng.below(bytes.len() as u64) as usize;
                    bytes.truncate(cut);
                }
                r.observation = Some(pb::Image {
                    data: Some(pb::image::Data::Encoded(bytes)),
                });
            }
            12 => {
                let (w, h) = (rng.below(40) as u32, rng.below(40) as u32);
                let n = if rng.chance(0.5) {
                    (w * h * 3) as usize
                } else {
                    rng.below(5000) as usize
                };
                r.observation = Some(pb::Image {
                    data: Some(pb::image::Data::Raw(pb::RawImage {
                        height: h,
                        width: w,
                        rgb8: vec![9; n],
                    })),
                });
            }
            _ => {
                // Keep the shape consistent with a new chunk count (often valid).
                let k = 1 + rng.below(3) as u32;
                *r = request(info, k, rng.next(), 1);
            }
        }
    }
}

fn check(info: &EngineInfo, r: &pb::RolloutRequest) -> Result<(), Invalid> {
    match rollout_spec(r, info, &Limits::default()) {
        Ok((spec, _)) => {
            let e = info
                .embodiments
                .iter()
                .find(|e| e.name == spec.embodiment)
                .unwrap();
            assert_eq!(
                spec.observation.dimensions(),
                (info.width as u32, info.height as u32)
            );
            assert!((1..=info.max_chunks).contains(&spec.chunks));
            assert_eq!(
                spec.actions.len(),
                spec.chunks * info.horizon * e.action_dim
            );
            assert!(
                spec.state.len() == e.state_dim || spec.state.len() == spec.chunks * e.state_dim
            );
            assert!(
                spec.actions
                    .iter()
                    .chain(&spec.state)
                    .all(|v| v.is_finite())
            );
            Ok(())
        }
        Err(e) => {
            assert!(!e.field.is_empty() && !e.expected.is_empty(), "{e:?}");
            Err(e)
        }
    }
}

#[test]
fn decoding_and_validation_never_panic_and_always_name_the_field() {
    let (info, _dir) = tiny_info();
    let pinfo = wmunit_server::convert::model_info(
        &info,
        &Limits::default(),
        &wmunit_server::scheduler::SchedulerConfig::default(),
        1 << 20,
    );
    let valid = request(&pinfo, 2, 1, 1);
    let encoded = valid.encode_to_vec();
    let mut rng = Rng(0x5eed_1234_abcd_ef01);
    let budget = Duration::from_secs(3);
    let t = Instant::now();
    let (mut n, mut accepted, mut decoded) = (0usize, 0usize, 0usize);
    while t.elapsed() < budget && n < 150_000 {
        n += 1;
        let bytes: Vec<u8> = match rng.below(3) {
            // Random bytes.
            0 => (0..rng.below(200)).map(|_| rng.next() as u8).collect(),
            // A valid encoding with flipped, dropped or inserted bytes.
            1 => {
                let mut b = encoded.clone();
                flip_drop_insert(&mut rng, &mut b);
                if rng.chance(0.2) {
                    let cut = rng.below(b.len() as u64) as usize;
                    b.truncate(cut);
                }
                b
            }
            // Field-level mutations of a valid request.
            _ => {
                let mut r = valid.clone();
                mutate_fields(&mut rng, &mut r, &pinfo);
                r.encode_to_vec()
            }
        };
        if let Ok(r) = pb::RolloutRequest::decode(bytes.as_slice()) {
            decoded += 1;
            if check(&info, &r).is_ok() {
                accepted += 1;
            }
        }
    }
    eprintln!(
        "fuzzed {n} inputs in {:.1} s: {decoded} decoded, {accepted} valid",
        t.elapsed().as_secs_f64()
    );
    assert!(n >= 1000, "only {n} inputs in the time budget");
    assert!(
        accepted > 0 && accepted < decoded,
        "{accepted} of {decoded} valid: the mutations miss"
    );
}

#[test]
fn the_server_agrees_with_validation_on_mutated_requests() {
    let s = TestServer::start(ServerConfig {
        max_batch: 4,
        max_queue: 64,
        ..ServerConfig::default()
    });
    let pinfo = s.info();
    let info = {
        let (i, _d) = tiny_info();
        i
    };
    let mut rng = Rng(42);
    let mut c = s.client();
    let t = Instant::now();
    let (mut ok, mut invalid) = (0, 0);
    for i in 0..150 {
        if t.elapsed() > Duration::from_secs(60) {
            break;
        }
        let mut r = request(&pinfo, 1 + rng.below(2) as u32, i, 1);
        mutate_fields(&mut rng, &mut r, &pinfo);
        let local = check(&info, &r);
        if local.is_ok() {
            // Same verdict, cheaper to compute.
            r.steps = Some(1);
            r.chunks = r.chunks.min(2);
            if let Some(a) = r.actions.as_mut() {
                a.shape[0] = r.chunks;
                a.data
                    .truncate((r.chunks * a.shape[1] * a.shape[2]) as usize);
            }
            let e = info.embodiments.iter().find(|e| {
                matches!(&r.embodiment, Some(pb::rollout_request::Embodiment::EmbodimentName(n)) if *n == e.name)
                    || matches!(&r.embodiment, Some(pb::rollout_request::Embodiment::EmbodimentId(id)) if *id == e.id)
            });
            if let Some(e) = e {
                r.state.truncate(e.state_dim);
            }
        }
        let local = check(&info, &r);
        let answer = s.rt.block_on(async {
            tokio::time::timeout(Duration::from_secs(30), collect(&mut c, r.clone())).await
        });
        let answer = answer.unwrap_or_else(|_| panic!("request {i} hung: {r:?}"));
        match (local, answer) {
            (Ok(()), Ok(chunks)) => {
                assert_eq!(chunks.len(), r.chunks as usize);
                ok += 1;
            }
            (Err(e), Err(status)) => {
                assert_eq!(
                    status.code(),
                    tonic::Code::InvalidArgument,
                    "request {i}: {status:?}"
                );
                assert!(
                    status.message().starts_with(&e.field),
                    "request {i}: {} vs {e}",
                    status.message()
                );
                invalid += 1;
            }
            (Ok(()), Err(status)) => {
                // The engine may still refuse what the wire layer accepts; only as a bad request.
                assert_eq!(
                    status.code(),
                    tonic::Code::InvalidArgument,
                    "request {i}: {status:?}"
                );
                invalid += 1;
            }
            (Err(e), Ok(_)) => {
                panic!("request {i}: the server accepted what validation refused ({e})")
            }
        }
    }
    eprintln!("{ok} valid and {invalid} invalid requests answered as expected");
    assert!(ok > 0 && invalid > 0);
    let m = s.metrics();
    assert_eq!(m.rollouts_failed, 0, "{m:?}");
    s.shutdown();
}

/// Field-level mutations of a session's action chunk.
fn mutate_chunk(rng: &mut Rng, c: &mut pb::ActionChunk, state_dim: usize) {
    for _ in 0..=rng.below(2) {
        match rng.below(7) {
            0 => c.actions = None,
            1 => {
                if let Some(a) = c.actions.as_mut() {
                    let i = rng.below(a.shape.len() as u64 + 1) as usize;
                    if i < a.shape.len() {
                        a.shape[i] = rng.below(20) as u32;
                    } else {
                        a.shape.push(1);
                    }
                }
            }
            2 => {
                if let Some(a) = c.actions.as_mut() {
                    let n = rng.below(a.data.len() as u64 * 2) as usize;
                    a.data.resize(n, 0.1);
                }
            }
            3 => {
                if let Some(a) = c.actions.as_mut()
                    && !a.data.is_empty()
                {
                    let i = rng.below(a.data.len() as u64) as usize;
                    a.data[i] = rng.float();
                }
            }
            4 => c.state = (0..rng.below(state_dim as u64 * 2)).map(|_| 0.2).collect(),
            5 => c.state = (0..state_dim).map(|_| rng.float()).collect(),
            _ => c.state.clear(),
        }
    }
}

fn chunk_of(m: &pb::InteractRequest) -> pb::ActionChunk {
    match &m.message {
        Some(pb::interact_request::Message::Chunk(c)) => c.clone(),
        _ => panic!("not a chunk"),
    }
}

#[test]
fn session_messages_never_panic_and_always_name_the_field() {
    let (info, _dir) = tiny_info();
    let pinfo = wmunit_server::convert::model_info(
        &info,
        &Limits::default(),
        &wmunit_server::scheduler::SchedulerConfig::default(),
        1 << 20,
    );
    let valid = request(&pinfo, 1, 1, 1);
    let state_dim = valid.state.len();
    let messages = session_messages(&valid);
    let encoded: Vec<Vec<u8>> = messages.iter().map(|m| m.encode_to_vec()).collect();
    let mut rng = Rng(0xfeed_0bad_cafe_0001);
    let t = Instant::now();
    let (mut n, mut accepted, mut decoded) = (0usize, 0usize, 0usize);
    while t.elapsed() < Duration::from_secs(3) && n < 100_000 {
        n += 1;
        let bytes: Vec<u8> = match rng.below(3) {
            0 => (0..rng.below(200)).map(|_| rng.next() as u8).collect(),
            1 => {
                let mut b = encoded[rng.below(2) as usize].clone();
                flip_drop_insert(&mut rng, &mut b);
                b
            }
            _ => {
                let mut c = chunk_of(&messages[1]);
                mutate_chunk(&mut rng, &mut c, state_dim);
                pb::InteractRequest {
                    message: Some(pb::interact_request::Message::Chunk(c)),
                }
                .encode_to_vec()
            }
        };
        let Ok(m) = pb::InteractRequest::decode(bytes.as_slice()) else {
            continue;
        };
        decoded += 1;
        let verdict = match &m.message {
            Some(pb::interact_request::Message::Open(o)) => {
                session_spec(o, &info, &Limits::default()).map(|(spec, _)| {
                    assert_eq!(
                        spec.observation.dimensions(),
                        (info.width as u32, info.height as u32)
                    );
                    assert!(spec.state.iter().all(|v| v.is_finite()));
                })
            }
            Some(pb::interact_request::Message::Chunk(c)) => {
                chunk_spec(c, &info, "tabletop_humanoid").map(|spec| {
                    let e = info.embodiment(Some("tabletop_humanoid"), None).unwrap();
                    assert_eq!(spec.actions.len(), info.horizon * e.action_dim);
                    assert!(spec.state.as_ref().is_none_or(|s| s.len() == e.state_dim));
                    assert!(
                        spec.actions
                            .iter()
                            .chain(spec.state.iter().flatten())
                            .all(|v| v.is_finite())
                    );
                })
            }
            None => continue,
        };
        match verdict {
            Ok(()) => accepted += 1,
            Err(e) => assert!(!e.field.is_empty() && !e.expected.is_empty(), "{e:?}"),
        }
    }
    eprintln!("fuzzed {n} session messages: {decoded} decoded, {accepted} valid");
    assert!(n >= 1000, "only {n} inputs in the time budget");
    assert!(
        accepted > 0 && accepted < decoded,
        "{accepted} of {decoded} valid"
    );
}

#[test]
fn the_server_agrees_with_validation_on_mutated_session_chunks() {
    let s = TestServer::start(ServerConfig {
        max_batch: 4,
        max_sessions: 4,
        ..ServerConfig::default()
    });
    let pinfo = s.info();
    let (info, _dir) = tiny_info();
    let valid = request(&pinfo, 1, 3, 1);
    let state_dim = valid.state.len();
    let messages = session_messages(&valid);
    let mut rng = Rng(7);
    let mut c = s.client();
    let (mut ok, mut invalid) = (0, 0);
    for i in 0..60 {
        let mut chunk = chunk_of(&messages[1]);
        mutate_chunk(&mut rng, &mut chunk, state_dim);
        let local = chunk_spec(&chunk, &info, "tabletop_humanoid");
        let answer = s.rt.block_on(async {
            let mut session = Session::open(&mut c, messages[0].clone()).await.unwrap();
            // A good chunk first, so the bad one comes mid-session (message 2).
            session.send(messages[1].clone()).await;
            assert!(session.next().await.unwrap().is_some());
            session
                .send(pb::InteractRequest {
                    message: Some(pb::interact_request::Message::Chunk(chunk.clone())),
                })
                .await;
            let r = tokio::time::timeout(Duration::from_secs(30), session.next()).await;
            r.unwrap_or_else(|_| panic!("chunk {i} hung: {chunk:?}"))
        });
        match (local, answer) {
            (Ok(_), Ok(Some(reply))) => {
                assert_eq!(reply.index, 1);
                ok += 1;
            }
            (Err(e), Err(status)) => {
                assert_eq!(
                    status.code(),
                    tonic::Code::InvalidArgument,
                    "chunk {i}: {status:?}"
                );
                let want = format!("message 2: {}", e.field);
                assert!(
                    status.message().starts_with(&want),
                    "chunk {i}: {} vs {want}",
                    status.message()
                );
                invalid += 1;
            }
            (Ok(_), Err(status)) => {
                // The engine may still refuse what the wire layer accepts; only as a bad message.
                assert_eq!(
                    status.code(),
                    tonic::Code::InvalidArgument,
                    "chunk {i}: {status:?}"
                );
                assert!(
                    status.message().starts_with("message 2: "),
                    "{}",
                    status.message()
                );
                invalid += 1;
            }
            (l, a) => panic!("chunk {i}: local {l:?}, server {a:?}"),
        }
    }
    eprintln!("{ok} valid and {invalid} invalid session chunks answered as expected");
    assert!(ok > 0 && invalid > 0);
    let m = s.metrics();
    assert_eq!(m.sessions_failed, 0, "{m:?}");
}
