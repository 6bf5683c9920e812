#![allow(clippy::unwrap_used)]
//! End to end: a real `wmunit-server` on 127.0.0.1 serving a tiny random checkpoint, driven by a
//! tonic client and by the real `wmunit rollout` / `wmunit eval --server` commands.

mod serve_support;

use std::time::Duration;

use serve_support::{TestServer, collect, png, request};
use tonic::Code;
use wmunit_proto::v1 as pb;
use wmunit_server::ServerConfig;
use wmunit_server::convert::{Limits, decode_frames};

fn config(max_batch: usize, max_queue: usize) -> ServerConfig {
    ServerConfig {
        max_batch,
        max_queue,
        max_message_bytes: 256 << 10,
        shutdown_grace: Duration::from_secs(10),
        limits: Limits {
            max_steps: SLOW_STEPS as usize,
            ..Limits::default()
        },
        ..ServerConfig::default()
    }
}

/// Steps that make a chunk of the tiny model take a noticeable time (a few tenths of a second on
/// the CPU kernel; 100 steps finished 8 chunks inside the deadline test's 300 ms). Above the
/// server's default limit, so these tests raise it.
const SLOW_STEPS: u32 = 1000;

#[test]
fn chunks_stream_in_order_and_a_seed_fixes_the_frames() {
    let s = TestServer::start(config(8, 8));
    let info = s.info();
    assert_eq!((info.width, info.height), (32, 32));
    assert_eq!(info.frames_per_chunk, info.horizon);
    let mut c = s.client();
    let chunks =
        s.rt.block_on(collect(&mut c, request(&info, 3, 7, 1)))
            .unwrap();
    assert_eq!(chunks.len(), 3);
    for (i, ch) in chunks.iter().enumerate() {
        assert_eq!(ch.index as usize, i);
        assert_eq!(ch.chunks_total, 3);
        assert_eq!(ch.frames.len(), info.frames_per_chunk as usize);
        assert_eq!((ch.width, ch.height), (32, 32));
        let t = ch.timing.unwrap();
        assert!(t.batch_size >= 1 && t.since_request_ms > 0.0);
    }
    let frames = |cs: &[pb::RolloutChunk]| -> Vec<_> {
        cs.iter().flat_map(|c| decode_frames(c).unwrap()).collect()
    };
    let first = frames(&chunks);
    // Same seed: same frames, also when batched with other rollouts.
    let again =
        s.rt.block_on(collect(&mut c, request(&info, 3, 7, 1)))
            .unwrap();
    assert_eq!(frames(&again), first);
    let concurrent = s.rt.block_on(async {
        let reqs = [7, 8, 7].map(|seed| {
            let mut c = c.clone();
            let r = request(&info, 3, seed, 1);
            tokio::spawn(async move { collect(&mut c, r).await })
        });
        let mut out = Vec::new();
        for r in reqs {
            out.push(r.await.unwrap().unwrap());
        }
        out
    });
    assert_eq!(frames(&concurrent[0]), first);
    assert_eq!(frames(&concurrent[2]), first);
    assert_ne!(
        frames(&concurrent[1]),
        first,
        "another seed gave the same frames"
    );
    // PNG frames decode to the same pixels as raw ones.
    let mut req = request(&info, 3, 7, 1);
    req.frame_encoding = pb::FrameEncoding::Png as i32;
    let png_chunks = s.rt.block_on(collect(&mut c, req)).unwrap();
    assert_eq!(png_chunks[0].encoding, pb::FrameEncoding::Png as i32);
    assert_eq!(frames(&png_chunks), first);
    // A rollout counts as completed once its last chunk is handed to the stream, so the client
    // can read that chunk before the counter moves: wait for it rather than race it.
    s.wait_for(10, "6 completed rollouts", |m| m.rollouts_completed == 6);
    let m = s.metrics();
    assert_eq!(m.rollouts_completed, 6);
    assert_eq!(m.chunks_generated, 18);
    assert_eq!(m.time_to_first_chunk_ms.unwrap().count, 6);
    s.shutdown();
}

/// A cross-embodiment request's scene body reaches the model: the body of the actions' own
/// embodiment at their own state gives the frames of a request without one, another body's state
/// other frames, and a bad scene is refused naming `scene.state`. (The tiny `raw` model reads the
/// state in its DiT, so the test can tell.)
#[test]
fn a_scene_body_travels_over_the_wire() {
    let s = TestServer::start_with(config(4, 4), wmunit_model::wm::CondMode::Raw);
    let info = s.info();
    let mut c = s.client();
    let human = info
        .embodiments
        .iter()
        .find(|e| e.name == "tabletop_human")
        .unwrap()
        .clone();
    let frames = |req: pb::RolloutRequest| -> Result<Vec<_>, tonic::Status> {
        let mut c = c.clone();
        let chunks = s.rt.block_on(collect(&mut c, req))?;
        Ok(chunks
            .iter()
            .flat_map(|ch| decode_frames(ch).unwrap())
            .collect())
    };
    let plain = request(&info, 1, 5, 1);
    let with = |embodiment: &str, state: Vec<f32>| {
        let mut r = plain.clone();
        r.scene = Some(pb::SceneBody {
            embodiment: Some(pb::scene_body::Embodiment::EmbodimentName(
                embodiment.into(),
            )),
            state,
        });
        r
    };
    let first = frames(plain.clone()).unwrap();
    let own = with("tabletop_humanoid", plain.state.clone());
    assert_eq!(frames(own).unwrap(), first);
    let cross = frames(with("tabletop_human", vec![0.4; human.state_dim as usize])).unwrap();
    assert_ne!(cross, first, "the scene's state must reach the model");
    let bad = with("tabletop_human", vec![0.4; human.state_dim as usize + 1]);
    let err = s.rt.block_on(collect(&mut c, bad)).unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("scene.state"), "{}", err.message());
    s.shutdown();
}

#[test]
fn every_bad_request_is_invalid_argument_naming_the_field() {
    let s = TestServer::start(config(2, 2));
    let info = s.info();
    let mut c = s.client();
    let humanoid = info
        .embodiments
        .iter()
        .find(|e| e.name == "tabletop_humanoid")
        .unwrap()
        .clone();
    type Edit = Box<dyn Fn(&mut pb::RolloutRequest)>;
    let cases: Vec<(&str, Edit)> = vec![
        ("observation", Box::new(|r| r.observation = None)),
        (
            "observation.encoded",
            Box::new(|r| {
                r.observation = Some(pb::Image {
                    data: Some(pb::image::Data::Encoded(b"GIF89a not really".to_vec())),
                });
            }),
        ),
        (
            "observation.encoded",
            Box::new(|r| {
                let mut bytes = png(32, 32);
                bytes.truncate(40);
                r.observation = Some(pb::Image {
                    data: Some(pb::image::Data::Encoded(bytes)),
                });
            }),
        ),
        (
            "observation.encoded: expected a 32x32 image",
            Box::new(|r| {
                r.observation = Some(pb::Image {
                    data: Some(pb::image::Data::Encoded(png(64, 32))),
                });
            }),
        ),
        (
            "observation.raw",
            Box::new(|r| {
                r.observation = Some(pb::Image {
                    data: Some(pb::image::Data::Raw(pb::RawImage {
                        height: 32,
                        width: 31,
                        rgb8: vec![0; 31 * 32 * 3],
                    })),
                });
            }),
        ),
        (
            "observation.raw.rgb8",
            Box::new(|r| {
                r.observation = Some(pb::Image {
                    data: Some(pb::image::Data::Raw(pb::RawImage {
                        height: 32,
                        width: 32,
                        rgb8: vec![0; 100],
                    })),
                });
            }),
        ),
        (
            "embodiment: expected one of",
            Box::new(|r| {
                r.embodiment = Some(pb::rollout_request::Embodiment::EmbodimentName(
                    "octopus".into(),
                ));
            }),
        ),
        (
            "embodiment",
            Box::new(|r| {
                r.embodiment = Some(pb::rollout_request::Embodiment::EmbodimentId(29));
            }),
        ),
        ("embodiment", Box::new(|r| r.embodiment = None)),
        ("state", Box::new(|r| r.state.push(0.0))),
        ("state[1]", Box::new(|r| r.state[1] = f32::NAN)),
        ("actions", Box::new(|r| r.actions = None)),
        (
            "actions.shape",
            Box::new(|r| r.actions.as_mut().unwrap().shape = vec![2, 4]),
        ),
        (
            "actions.data",
            Box::new(|r| {
                r.actions.as_mut().unwrap().data.pop();
            }),
        ),
        (
            "actions.data[5]",
            Box::new(|r| r.actions.as_mut().unwrap().data[5] = f32::INFINITY),
        ),
        ("chunks: expected 1 to 8, got 0", Box::new(|r| r.chunks = 0)),
        ("chunks: expected 1 to 8, got 9", Box::new(|r| r.chunks = 9)),
        ("steps", Box::new(|r| r.steps = Some(0))),
        ("steps", Box::new(|r| r.steps = Some(100_000))),
        ("guidance", Box::new(|r| r.guidance = Some(f32::NAN))),
        ("guidance", Box::new(|r| r.guidance = Some(-1.0))),
        (
            "cond_mode",
            Box::new(|r| r.cond_mode = pb::CondMode::Raw as i32),
        ),
        ("cond_mode", Box::new(|r| r.cond_mode = 17)),
        ("frame_encoding", Box::new(|r| r.frame_encoding = 9)),
        (
            "request: expected a message of at most 262144 bytes",
            Box::new(|r| {
                r.observation = Some(pb::Image {
                    data: Some(pb::image::Data::Encoded(vec![7; 300 << 10])),
                });
            }),
        ),
    ];
    for (i, (want, edit)) in cases.iter().enumerate() {
        let mut req = request(&info, 2, 1, 1);
        edit(&mut req);
        let err =
            s.rt.block_on(collect(&mut c, req))
                .expect_err(&format!("case {i} ({want}) was accepted"));
        assert_eq!(err.code(), Code::InvalidArgument, "case {i}: {err:?}");
        assert!(
            err.message().starts_with(want),
            "case {i}: expected a message starting `{want}`, got `{}`",
            err.message()
        );
    }
    // Nothing was computed for any of them, and the server still serves.
    let m = s.metrics();
    assert_eq!(m.chunks_generated, 0);
    assert_eq!(m.rollouts_invalid as usize, cases.len() - 1, "{m:?}");
    let ok =
        s.rt.block_on(collect(&mut c, request(&info, 1, 1, 1)))
            .unwrap();
    assert_eq!(ok.len(), 1);
    // The embodiment by id works as well as by name.
    let mut by_id = request(&info, 1, 1, 1);
    by_id.embodiment = Some(pb::rollout_request::Embodiment::EmbodimentId(humanoid.id));
    assert_eq!(s.rt.block_on(collect(&mut c, by_id)).unwrap().len(), 1);
    // EncodeActions validates the same way.
    let bad = pb::EncodeActionsRequest {
        embodiment: Some(pb::encode_actions_request::Embodiment::EmbodimentName(
            humanoid.name.clone(),
        )),
        state: vec![0.0; humanoid.state_dim as usize],
        actions: Some(pb::FloatTensor {
            shape: vec![info.horizon, humanoid.action_dim + 1],
            data: vec![0.0; (info.horizon * (humanoid.action_dim + 1)) as usize],
        }),
    };
    let err = s.rt.block_on(c.encode_actions(bad)).unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("actions.shape"),
        "{}",
        err.message()
    );
    s.shutdown();
}

#[test]
fn a_dropped_stream_frees_its_slot_within_a_chunk() {
    let s = TestServer::start(config(1, 0));
    let info = s.info();
    let mut c = s.client();
    s.rt.block_on(async {
        let mut stream = c
            .rollout(request(&info, 8, 1, SLOW_STEPS))
            .await
            .unwrap()
            .into_inner();
        let first = stream.message().await.unwrap().unwrap();
        assert_eq!(first.index, 0);
        // The only slot is taken.
        let busy = collect(&mut c.clone(), request(&info, 1, 2, 1))
            .await
            .unwrap_err();
        assert_eq!(busy.code(), Code::ResourceExhausted, "{busy:?}");
        drop(stream);
    });
    s.wait_for(30, "the cancelled rollout leaves the batch", |m| {
        m.rollouts_cancelled == 1 && m.active == 0
    });
    let m = s.metrics();
    assert_eq!(
        m.rollouts_completed, 0,
        "the rollout ran to its end instead"
    );
    assert!(m.chunks_generated < 8, "{m:?}");
    let ok =
        s.rt.block_on(collect(&mut c, request(&info, 1, 3, 1)))
            .unwrap();
    assert_eq!(ok.len(), 1);
    s.shutdown();
}

#[test]
fn a_full_queue_answers_resource_exhausted() {
    let s = TestServer::start(config(1, 1));
    let info = s.info();
    let mut c = s.client();
    s.rt.block_on(async {
        let mut running = c
            .rollout(request(&info, 8, 1, SLOW_STEPS))
            .await
            .unwrap()
            .into_inner();
        running.message().await.unwrap().unwrap();
        let queued = c.rollout(request(&info, 8, 2, SLOW_STEPS)).await.unwrap();
        let err = collect(&mut c.clone(), request(&info, 1, 3, 1))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
        assert!(err.message().contains("busy"), "{}", err.message());
        drop(queued);
        drop(running);
    });
    s.wait_for(30, "both rollouts cancelled", |m| {
        m.rollouts_cancelled == 2 && m.active == 0 && m.queue_depth == 0
    });
    assert_eq!(s.metrics().rollouts_rejected_busy, 1);
    s.shutdown();
}

#[test]
fn a_passed_deadline_ends_the_rollout() {
    let s = TestServer::start(config(1, 0));
    let info = s.info();
    let mut c = s.client();
    let mut req = tonic::Request::new(request(&info, 8, 1, SLOW_STEPS));
    req.set_timeout(Duration::from_millis(300));
    let err =
        s.rt.block_on(async {
            let mut stream = c.rollout(req).await?.into_inner();
            while stream.message().await?.is_some() {}
            Ok::<_, tonic::Status>(())
        })
        .unwrap_err();
    assert_eq!(err.code(), Code::DeadlineExceeded, "{err:?}");
    s.wait_for(30, "the slot is free", |m| {
        m.rollouts_deadline_exceeded == 1 && m.active == 0
    });
    s.shutdown();
}

#[test]
fn health_reflection_model_info_and_encode_actions_answer() {
    use tonic_health::pb::{
        HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient,
    };
    use tonic_reflection::pb::{v1, v1alpha};

    let s = TestServer::start(config(2, 2));
    let ch = s.channel();
    s.rt.block_on(async {
        let mut health = HealthClient::new(ch.clone());
        for service in ["", "wmunit.v1.WorldModel"] {
            let r = health
                .check(HealthCheckRequest {
                    service: service.into(),
                })
                .await
                .unwrap()
                .into_inner();
            assert_eq!(r.status, ServingStatus::Serving as i32, "`{service}`");
        }

        let mut r1 = v1::server_reflection_client::ServerReflectionClient::new(ch.clone());
        let req = v1::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(v1::server_reflection_request::MessageRequest::ListServices(
                String::new(),
            )),
        };
        let mut stream = r1
            .server_reflection_info(tokio_stream::iter([req]))
            .await
            .unwrap()
            .into_inner();
        let resp = stream.message().await.unwrap().unwrap();
        let Some(v1::server_reflection_response::MessageResponse::ListServicesResponse(list)) =
            resp.message_response
        else {
            panic!("unexpected reflection answer {resp:?}");
        };
        let names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
        assert!(names.contains(&"wmunit.v1.WorldModel"), "{names:?}");
        assert!(names.contains(&"grpc.health.v1.Health"), "{names:?}");

        let mut ra = v1alpha::server_reflection_client::ServerReflectionClient::new(ch.clone());
        let req = v1alpha::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(
                v1alpha::server_reflection_request::MessageRequest::FileContainingSymbol(
                    "wmunit.v1.WorldModel".into(),
                ),
            ),
        };
        let mut stream = ra
            .server_reflection_info(tokio_stream::iter([req]))
            .await
            .unwrap()
            .into_inner();
        let resp = stream.message().await.unwrap().unwrap();
        assert!(
            matches!(
                resp.message_response,
                Some(v1alpha::server_reflection_response::MessageResponse::FileDescriptorResponse(ref f))
                    if !f.file_descriptor_proto.is_empty()
            ),
            "{resp:?}"
        );
    });

    let info = s.info();
    assert_eq!(info.cond_mode, pb::CondMode::Unit as i32);
    assert_eq!(info.max_chunks, 8);
    assert_eq!(info.max_batch, 2);
    assert_eq!(info.max_message_bytes, 256 << 10);
    assert!(info.embodiments.iter().any(|e| e.name == "tabletop_human"));
    let e = info.embodiments[0].clone();
    let mut c = s.client();
    let enc =
        s.rt.block_on(c.encode_actions(pb::EncodeActionsRequest {
            embodiment: Some(pb::encode_actions_request::Embodiment::EmbodimentId(e.id)),
            state: vec![0.0; e.state_dim as usize],
            actions: Some(pb::FloatTensor {
                shape: vec![info.horizon, e.action_dim],
                data: vec![0.05; (info.horizon * e.action_dim) as usize],
            }),
        }))
        .unwrap()
        .into_inner();
    let f = enc.features.unwrap();
    assert_eq!(f.shape, vec![info.unit_queries, info.unit_dim]);
    assert_eq!(f.data.len(), (info.unit_queries * info.unit_dim) as usize);
    assert!(f.data.iter().all(|v| v.is_finite()));
    let idx = enc.indices.unwrap();
    assert_eq!(idx.shape, vec![info.unit_queries, info.code_levels]);
    assert_eq!(
        idx.data.len(),
        (info.unit_queries * info.code_levels) as usize
    );
    s.shutdown();
}

#[test]
fn shutdown_finishes_running_rollouts_and_refuses_new_ones() {
    let mut s = TestServer::start(config(1, 4));
    let info = s.info();
    let mut c = s.client();
    let running = {
        let mut c = c.clone();
        let req = request(&info, 4, 1, 20);
        s.rt.spawn(async move { collect(&mut c, req).await })
    };
    s.wait_for(30, "the rollout runs", |m| {
        m.active == 1 || m.rollouts_completed == 1
    });
    let url = s.url.clone();
    // `stop` keeps the runtime: dropping it (as `shutdown` does) would cancel the client task
    // before it has read the rollout's last chunks.
    s.stop();
    let rt_handle = s.rt.handle().clone();
    // The in-flight rollout ran to its end.
    let chunks = rt_handle.block_on(running).unwrap().unwrap();
    assert_eq!(chunks.len(), 4);
    // Nothing listens any more.
    let after = rt_handle.block_on(async {
        match tonic::transport::Endpoint::from_shared(url)
            .unwrap()
            .connect()
            .await
        {
            Err(_) => true,
            Ok(ch) => wmunit_proto::v1::world_model_client::WorldModelClient::new(ch)
                .get_model_info(pb::GetModelInfoRequest {})
                .await
                .is_err(),
        }
    });
    assert!(after, "the server still answers after shutdown");
    let _ = &mut c;
}

#[test]
fn wmunit_rollout_writes_the_video() {
    let s = TestServer::start(config(4, 4));
    let dir = s.dir.path();
    std::fs::write(dir.join("obs.png"), png(32, 32)).unwrap();
    let rows: Vec<Vec<f32>> = (0..9).map(|i| vec![0.01 * i as f32; 5]).collect();
    std::fs::write(
        dir.join("actions.json"),
        serde_json::json!({ "state": [0.0, 0.1, 0.2, 0.3, 0.4], "actions": rows }).to_string(),
    )
    .unwrap();
    let run = |out: &str, extra: &[&str]| {
        let mut args = vec![
            "wmunit".to_string(),
            "rollout".into(),
            "--server".into(),
            s.url.clone(),
            "--obs".into(),
            dir.join("obs.png").display().to_string(),
            "--actions".into(),
            dir.join("actions.json").display().to_string(),
            "--embodiment".into(),
            "humanoid".into(),
            "--steps".into(),
            "1".into(),
            "--out".into(),
            dir.join(out).display().to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        wmunit_cli::main_with_args(args)
    };
    // 9 action rows hold 2 whole chunks of 4.
    assert_eq!(run("out.gif", &[]), std::process::ExitCode::SUCCESS);
    let v = wmunit_video::read_video(&dir.join("out.gif")).unwrap();
    assert_eq!(v.len(), 1 + 2 * 4);
    assert_eq!(
        run("frames", &["--chunks", "1", "--raw-frames"]),
        std::process::ExitCode::SUCCESS
    );
    assert_eq!(
        wmunit_video::read_video(&dir.join("frames")).unwrap().len(),
        5
    );
    assert_eq!(
        run("strip.png", &["--chunks", "1"]),
        std::process::ExitCode::SUCCESS
    );
    let strip = image::open(dir.join("strip.png")).unwrap();
    assert_eq!((strip.width(), strip.height()), (5 * 32, 32));
    // Too many chunks for the actions given, and a wrong-size observation: errors, no output.
    assert_ne!(
        run("bad.gif", &["--chunks", "3"]),
        std::process::ExitCode::SUCCESS
    );
    std::fs::write(dir.join("obs.png"), png(16, 16)).unwrap();
    assert_ne!(run("bad.gif", &[]), std::process::ExitCode::SUCCESS);
    assert!(!dir.join("bad.gif").exists());
    s.shutdown();
}

/// Two 32×32 humanoid episodes (seed 0) written by `wmunit data gen` into `data`.
fn gen_humanoid(data: &std::path::Path) {
    let gen_args = [
        "wmunit",
        "data",
        "gen",
        "--out",
        data.to_str().unwrap(),
        "--embodiment",
        "humanoid",
        "--episodes",
        "2",
        "--seed",
        "0",
        "--size",
        "32x32",
    ];
    assert_eq!(
        wmunit_cli::main_with_args(gen_args),
        std::process::ExitCode::SUCCESS
    );
}

/// `--obs` and `--actions` given a LeRobot dataset directory (v3.0, episodes in shared files)
/// take the episodes asked for: frame 0 of the output is episode 1's first frame.
#[test]
fn wmunit_rollout_reads_a_dataset_directory() {
    let s = TestServer::start(config(4, 4));
    let dir = s.dir.path();
    let data = dir.join("humanoid");
    gen_humanoid(&data);
    let run = |out: &str, episode: &str| {
        let data = data.to_str().unwrap();
        let out = dir.join(out).display().to_string();
        let args = [
            "wmunit",
            "rollout",
            "--server",
            &s.url,
            "--obs",
            data,
            "--obs-episode",
            "1",
            "--actions",
            data,
            "--episode",
            episode,
            "--embodiment",
            "humanoid",
            "--steps",
            "1",
            "--chunks",
            "1",
            "--out",
            &out,
        ];
        wmunit_cli::main_with_args(args)
    };
    assert_eq!(run("frames", "0"), std::process::ExitCode::SUCCESS);
    let got = wmunit_video::read_video(&dir.join("frames")).unwrap();
    assert_eq!(got.len(), 5);
    let ds = wmunit_data::LeRobotDataset::open(&data).unwrap();
    let first = ds
        .frames(&ds.episode(1).unwrap(), &ds.first_video_key().unwrap())
        .unwrap();
    assert_eq!(
        got.frames()[0],
        first[0],
        "frame 0 is episode 1's first frame"
    );
    let other = ds
        .frames(&ds.episode(0).unwrap(), &ds.first_video_key().unwrap())
        .unwrap();
    assert_ne!(got.frames()[0], other[0]);
    // An episode the dataset does not hold: an error, no output.
    assert_ne!(run("missing", "7"), std::process::ExitCode::SUCCESS);
    assert!(!dir.join("missing").exists());
    s.shutdown();
}

#[test]
fn wmunit_eval_scores_rollouts_from_the_server() {
    let s = TestServer::start(config(4, 4));
    let dir = s.dir.path();
    let data = dir.join("humanoid");
    gen_humanoid(&data);
    let report = dir.join("report.json");
    let keep = dir.join("videos");
    let args = [
        "wmunit",
        "eval",
        "--server",
        &s.url,
        "--data",
        data.to_str().unwrap(),
        "--chunks",
        "2",
        "--steps",
        "1",
        "--metrics",
        "psnr,ssim",
        "--skip-first",
        "1",
        "--keep",
        keep.to_str().unwrap(),
        "--out",
        report.to_str().unwrap(),
    ];
    assert_eq!(
        wmunit_cli::main_with_args(args),
        std::process::ExitCode::SUCCESS
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["videos"], 2, "{r}");
    let pred = wmunit_video::read_video(&keep.join("pred/episode_000000")).unwrap();
    let reference = wmunit_video::read_video(&keep.join("ref/episode_000000")).unwrap();
    assert_eq!(pred.len(), 9);
    assert_eq!(reference.len(), 9);
    assert_eq!(
        pred.frames()[0],
        reference.frames()[0],
        "both start at the observation"
    );
    s.shutdown();
}
