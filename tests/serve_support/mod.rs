//! Shared by the `serve_*` end-to-end tests: a real server on 127.0.0.1 (port 0) serving a tiny
//! random checkpoint, and requests for it.
#![allow(dead_code, clippy::unwrap_used)]

pub mod pki;

use std::io::Cursor;
use std::time::Duration;

use tonic::transport::{Channel, Endpoint};
use wmunit_model::wm::{CondMode, WorldModel, tiny::write_tiny_checkpoint};
use wmunit_proto::v1 as pb;
use wmunit_proto::v1::world_model_client::WorldModelClient;
use wmunit_server::{RunningServer, ServerConfig};

pub struct TestServer {
    pub rt: tokio::runtime::Runtime,
    server: Option<RunningServer>,
    pub url: String,
    pub dir: tempfile::TempDir,
}

impl TestServer {
    pub fn start(config: ServerConfig) -> TestServer {
        TestServer::start_with(config, CondMode::Unit)
    }

    /// [`TestServer::start`] serving a tiny checkpoint of `cond`.
    pub fn start_with(config: ServerConfig, cond: CondMode) -> TestServer {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = dir.path().join("tiny");
        write_tiny_checkpoint(&ckpt, cond, 0).unwrap();
        let model = WorldModel::load(&ckpt, &burn::tensor::Device::flex()).unwrap();
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let server = rt
            .block_on(RunningServer::start(
                model,
                config,
                "127.0.0.1:0".parse().unwrap(),
            ))
            .unwrap();
        let url = server.url();
        TestServer {
            rt,
            server: Some(server),
            url,
            dir,
        }
    }

    pub fn channel(&self) -> Channel {
        self.rt
            .block_on(Endpoint::from_shared(self.url.clone()).unwrap().connect())
            .unwrap()
    }

    pub fn client(&self) -> WorldModelClient<Channel> {
        WorldModelClient::new(self.channel())
    }

    pub fn info(&self) -> pb::ModelInfo {
        let mut c = self.client();
        self.rt
            .block_on(c.get_model_info(pb::GetModelInfoRequest {}))
            .unwrap()
            .into_inner()
    }

    pub fn metrics(&self) -> pb::ServerMetrics {
        let mut c = self.client();
        self.rt
            .block_on(c.get_metrics(pb::GetMetricsRequest {}))
            .unwrap()
            .into_inner()
    }

    /// Polls the metrics until `pred` holds (at most `secs` seconds).
    pub fn wait_for(&self, secs: u64, what: &str, pred: impl Fn(&pb::ServerMetrics) -> bool) {
        let t = std::time::Instant::now();
        loop {
            let m = self.metrics();
            if pred(&m) {
                return;
            }
            assert!(
                t.elapsed() < Duration::from_secs(secs),
                "{what}: never happened; metrics {m:?}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Shuts the server down gracefully and keeps the runtime, so tasks spawned on it (clients
    /// of in-flight rollouts) can still be awaited.
    pub fn stop(&mut self) {
        if let Some(s) = self.server.take() {
            self.rt.block_on(s.shutdown()).unwrap();
        }
    }

    pub fn shutdown(mut self) {
        self.stop();
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(s) = self.server.take() {
            let _ = self.rt.block_on(s.shutdown());
        }
    }
}

/// A `w x h` PNG with a gradient.
pub fn png(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 8) as u8, (y * 8) as u8, 90]));
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

/// A valid request for the humanoid: `chunks` chunks of smooth actions.
pub fn request(info: &pb::ModelInfo, chunks: u32, seed: u64, steps: u32) -> pb::RolloutRequest {
    let e = info
        .embodiments
        .iter()
        .find(|e| e.name == "tabletop_humanoid")
        .unwrap();
    let n = (chunks * info.horizon * e.action_dim) as usize;
    pb::RolloutRequest {
        observation: Some(pb::Image {
            data: Some(pb::image::Data::Encoded(png(info.width, info.height))),
        }),
        embodiment: Some(pb::rollout_request::Embodiment::EmbodimentName(
            e.name.clone(),
        )),
        state: vec![0.1; e.state_dim as usize],
        actions: Some(pb::FloatTensor {
            shape: vec![chunks, info.horizon, e.action_dim],
            data: (0..n).map(|i| (i as f32 * 0.3).sin() * 0.2).collect(),
        }),
        chunks,
        steps: Some(steps),
        guidance: None,
        seed,
        cond_mode: 0,
        frame_encoding: pb::FrameEncoding::RawRgb8 as i32,
        scene: None,
    }
}

/// Every chunk of a rollout, or the status that ended it.
pub async fn collect(
    client: &mut WorldModelClient<Channel>,
    req: pb::RolloutRequest,
) -> Result<Vec<pb::RolloutChunk>, tonic::Status> {
    let mut stream = client.rollout(req).await?.into_inner();
    let mut out = Vec::new();
    while let Some(c) = stream.message().await? {
        out.push(c);
    }
    Ok(out)
}

/// The Interact messages equivalent to a rollout request: the opening (observation, embodiment,
/// state, steps, guidance, seed, encoding), then one ActionChunk per chunk of its actions.
pub fn session_messages(req: &pb::RolloutRequest) -> Vec<pb::InteractRequest> {
    let embodiment = req.embodiment.clone().map(|e| match e {
        pb::rollout_request::Embodiment::EmbodimentName(n) => {
            pb::session_open::Embodiment::EmbodimentName(n)
        }
        pb::rollout_request::Embodiment::EmbodimentId(i) => {
            pb::session_open::Embodiment::EmbodimentId(i)
        }
    });
    let open = pb::SessionOpen {
        observation: req.observation.clone(),
        embodiment,
        state: req.state.clone(),
        steps: req.steps,
        guidance: req.guidance,
        seed: req.seed,
        cond_mode: req.cond_mode,
        frame_encoding: req.frame_encoding,
    };
    let actions = req.actions.as_ref().unwrap();
    let (h, a) = (actions.shape[1], actions.shape[2]);
    let per = (h * a) as usize;
    let mut out = vec![pb::InteractRequest {
        message: Some(pb::interact_request::Message::Open(open)),
    }];
    out.extend(actions.data.chunks_exact(per).map(|c| pb::InteractRequest {
        message: Some(pb::interact_request::Message::Chunk(pb::ActionChunk {
            actions: Some(pb::FloatTensor {
                shape: vec![h, a],
                data: c.to_vec(),
            }),
            state: vec![],
        })),
    }));
    out
}

/// A client's side of one Interact session: messages go in one at a time, replies come back.
pub struct Session {
    pub tx: Option<tokio::sync::mpsc::Sender<pb::InteractRequest>>,
    pub replies: tonic::Streaming<pb::InteractResponse>,
}

impl Session {
    /// Opens a session with `open` (message 0).
    pub async fn open(
        client: &mut WorldModelClient<Channel>,
        open: pb::InteractRequest,
    ) -> Result<Session, tonic::Status> {
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        tx.send(open).await.unwrap();
        let replies = client
            .interact(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await?
            .into_inner();
        Ok(Session {
            tx: Some(tx),
            replies,
        })
    }

    pub async fn send(&self, m: pb::InteractRequest) {
        // A send fails only once the call ended; the reply stream then says why.
        let _ = self.tx.as_ref().unwrap().send(m).await;
    }

    /// The next reply, or the status that ended the session (`Ok(None)`: ended with OK).
    pub async fn next(&mut self) -> Result<Option<pb::InteractResponse>, tonic::Status> {
        self.replies.message().await
    }

    /// Closes the request stream (the session ends after the chunks given).
    pub fn close(&mut self) {
        self.tx = None;
    }
}
