//! A client of the world-model service (`wmunit.v1.WorldModel`), shared by `wmunit rollout`,
//! `wmunit eval --server` and `wmunit bench serve`.

use std::io::Cursor;

use anyhow::{Context, bail};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use wmunit_model::wm::SceneState;
use wmunit_proto::v1 as pb;
use wmunit_proto::v1::world_model_client::WorldModelClient;
use wmunit_server::convert::decode_frames;
use wmunit_video::Frame;

use crate::connect::{BearerToken, Connect};

/// A connection to a server and the model it serves.
#[derive(Clone)]
pub struct Remote {
    pub client: WorldModelClient<InterceptedService<Channel, BearerToken>>,
    pub info: pb::ModelInfo,
}

/// What to roll out: the observation, the embodiment and its raw state and actions.
#[derive(Debug, Clone)]
pub struct RolloutInput {
    pub observation: Observation,
    /// Name, numeric id, or a unique suffix of a name (`humanoid` for `tabletop_humanoid`).
    pub embodiment: String,
    /// `[state_dim]`, or `[chunks, state_dim]`.
    pub state: Vec<f32>,
    /// `[chunks * horizon, action_dim]` rows, row-major.
    pub actions: Vec<f32>,
    pub chunks: usize,
    pub steps: Option<u32>,
    pub guidance: Option<f32>,
    pub seed: u64,
    pub raw_frames: bool,
    /// The body in the observation, when the actions are another embodiment's.
    pub scene: Option<SceneState>,
}

/// The first frame, as a file's bytes (sent as they are; the server decodes them) or pixels.
#[derive(Debug, Clone)]
pub enum Observation {
    Encoded(Vec<u8>),
    Frame(Frame),
}

impl Observation {
    fn to_pb(&self) -> pb::Image {
        pb::Image {
            data: Some(match self {
                Observation::Encoded(b) => pb::image::Data::Encoded(b.clone()),
                Observation::Frame(f) => pb::image::Data::Raw(pb::RawImage {
                    height: f.height(),
                    width: f.width(),
                    rgb8: f.as_raw().clone(),
                }),
            }),
        }
    }

    /// The pixels (decodes encoded bytes).
    pub fn frame(&self) -> anyhow::Result<Frame> {
        match self {
            Observation::Frame(f) => Ok(f.clone()),
            Observation::Encoded(b) => Ok(image::ImageReader::new(Cursor::new(b))
                .with_guessed_format()?
                .decode()
                .context("cannot decode the observation image")?
                .to_rgb8()),
        }
    }
}

/// A streamed chunk, decoded.
pub struct Chunk {
    pub index: usize,
    pub total: usize,
    pub frames: Vec<Frame>,
    pub timing: pb::ChunkTiming,
}

impl Remote {
    /// Connects to `url` (`http://host:port`, `https://host:port`, or `dns:///host:port` to
    /// balance over every address of a name, see [`crate::target`]) with `connect`'s TLS and
    /// token, and asks for the model's info.
    pub async fn connect(url: &str, connect: &Connect) -> anyhow::Result<Remote> {
        let channel = crate::target::channel(url, connect).await?;
        let mut client = WorldModelClient::with_interceptor(channel, connect.bearer()?)
            .max_decoding_message_size(256 << 20)
            .max_encoding_message_size(256 << 20);
        let info = client
            .get_model_info(pb::GetModelInfoRequest {})
            .await
            .map_err(|s| status_error(url, &s))?
            .into_inner();
        Ok(Remote { client, info })
    }

    /// The embodiment the user named: exact name, numeric id, or unique name suffix.
    pub fn embodiment(&self, name: &str) -> anyhow::Result<&pb::EmbodimentInfo> {
        let es = &self.info.embodiments;
        if let Some(e) = es.iter().find(|e| e.name == name) {
            return Ok(e);
        }
        if let Ok(id) = name.parse::<u32>()
            && let Some(e) = es.iter().find(|e| e.id == id)
        {
            return Ok(e);
        }
        let suffix = format!("_{name}");
        let matches: Vec<_> = es.iter().filter(|e| e.name.ends_with(&suffix)).collect();
        match matches.as_slice() {
            [e] => Ok(e),
            _ => bail!(
                "embodiment `{name}`: the server's model serves {}",
                es.iter()
                    .map(|e| format!("`{}` (id {})", e.name, e.id))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }
    }

    /// The request for `input`.
    pub fn request(&self, input: &RolloutInput) -> anyhow::Result<pb::RolloutRequest> {
        let e = self.embodiment(&input.embodiment)?;
        let horizon = self.info.horizon;
        Ok(pb::RolloutRequest {
            observation: Some(input.observation.to_pb()),
            embodiment: Some(pb::rollout_request::Embodiment::EmbodimentName(
                e.name.clone(),
            )),
            state: input.state.clone(),
            actions: Some(pb::FloatTensor {
                shape: vec![
                    u32::try_from(input.chunks).unwrap_or(u32::MAX),
                    horizon,
                    e.action_dim,
                ],
                data: input.actions.clone(),
            }),
            chunks: u32::try_from(input.chunks).unwrap_or(u32::MAX),
            steps: input.steps,
            guidance: input.guidance,
            seed: input.seed,
            cond_mode: pb::CondMode::Unspecified as i32,
            frame_encoding: if input.raw_frames {
                pb::FrameEncoding::RawRgb8
            } else {
                pb::FrameEncoding::Png
            } as i32,
            scene: match &input.scene {
                Some(scene) => Some(pb::SceneBody {
                    embodiment: Some(pb::scene_body::Embodiment::EmbodimentName(
                        self.embodiment(&scene.embodiment)?.name.clone(),
                    )),
                    state: scene.state.clone(),
                }),
                None => None,
            },
        })
    }

    /// Runs one rollout, calling `on_chunk` as each chunk arrives; returns the generated frames
    /// (without the observation).
    pub async fn rollout(
        &mut self,
        request: pb::RolloutRequest,
        mut on_chunk: impl FnMut(&Chunk),
    ) -> anyhow::Result<Vec<Frame>> {
        let total = request.chunks as usize;
        let mut stream = self
            .client
            .rollout(request)
            .await
            .map_err(|s| anyhow::anyhow!("rollout refused: {}", describe(&s)))?
            .into_inner();
        let mut frames = Vec::new();
        let mut next = 0usize;
        while let Some(chunk) = stream
            .message()
            .await
            .map_err(|s| anyhow::anyhow!("rollout failed at chunk {next}: {}", describe(&s)))?
        {
            if chunk.index as usize != next {
                bail!("the server sent chunk {} where {next} was due", chunk.index);
            }
            let decoded = decode_frames(&chunk).map_err(anyhow::Error::msg)?;
            let c = Chunk {
                index: next,
                total: chunk.chunks_total as usize,
                frames: decoded,
                timing: chunk.timing.unwrap_or_default(),
            };
            on_chunk(&c);
            frames.extend(c.frames);
            next += 1;
        }
        if next != total {
            bail!("the stream ended after {next} of {total} chunks");
        }
        Ok(frames)
    }
}

/// The client's side of one Interact session: one chunk of actions in, that chunk's frames out.
pub struct RemoteSession {
    tx: Option<tokio::sync::mpsc::Sender<pb::InteractRequest>>,
    replies: tonic::Streaming<pb::InteractResponse>,
    next: usize,
    horizon: u32,
    action_dim: u32,
}

impl Remote {
    /// The opening message of a session from `input`'s observation, embodiment, first state,
    /// steps, guidance and seed (its actions and chunks are not used).
    pub fn session_open(&self, input: &RolloutInput) -> anyhow::Result<pb::SessionOpen> {
        if input.scene.is_some() {
            bail!("an Interact session has no scene body: it draws the embodiment it is driven by");
        }
        let e = self.embodiment(&input.embodiment)?;
        Ok(pb::SessionOpen {
            observation: Some(input.observation.to_pb()),
            embodiment: Some(pb::session_open::Embodiment::EmbodimentName(e.name.clone())),
            state: input.state.clone(),
            steps: input.steps,
            guidance: input.guidance,
            seed: input.seed,
            cond_mode: pb::CondMode::Unspecified as i32,
            frame_encoding: if input.raw_frames {
                pb::FrameEncoding::RawRgb8
            } else {
                pb::FrameEncoding::Png
            } as i32,
        })
    }

    /// Opens an Interact session.
    pub async fn interact(&mut self, open: pb::SessionOpen) -> anyhow::Result<RemoteSession> {
        let action_dim = match &open.embodiment {
            Some(pb::session_open::Embodiment::EmbodimentName(n)) => self.embodiment(n)?.action_dim,
            Some(pb::session_open::Embodiment::EmbodimentId(i)) => {
                self.embodiment(&i.to_string())?.action_dim
            }
            None => bail!("the session's opening names no embodiment"),
        };
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tx.send(pb::InteractRequest {
            message: Some(pb::interact_request::Message::Open(open)),
        })
        .await
        .map_err(|_| anyhow::anyhow!("the session's request stream closed at once"))?;
        let replies = self
            .client
            .interact(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .map_err(|s| anyhow::anyhow!("session refused: {}", describe(&s)))?
            .into_inner();
        Ok(RemoteSession {
            tx: Some(tx),
            replies,
            next: 0,
            horizon: self.info.horizon,
            action_dim,
        })
    }
}

impl RemoteSession {
    /// Sends the next chunk's raw actions (`[horizon, action_dim]` rows; with the state at its
    /// start when known) and waits for its frames.
    pub async fn chunk(&mut self, actions: &[f32], state: Option<&[f32]>) -> anyhow::Result<Chunk> {
        let k = self.next;
        let tx = self
            .tx
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("the session is closed"))?;
        let message = pb::InteractRequest {
            message: Some(pb::interact_request::Message::Chunk(pb::ActionChunk {
                actions: Some(pb::FloatTensor {
                    shape: vec![self.horizon, self.action_dim],
                    data: actions.to_vec(),
                }),
                state: state.map(<[f32]>::to_vec).unwrap_or_default(),
            })),
        };
        // A failed send means the call ended; the reply stream says why.
        let _ = tx.send(message).await;
        let reply = self
            .replies
            .message()
            .await
            .map_err(|s| anyhow::anyhow!("session failed at chunk {k}: {}", describe(&s)))?
            .ok_or_else(|| anyhow::anyhow!("the session ended before chunk {k}"))?;
        if reply.index as usize != k {
            bail!("the server sent chunk {} where {k} was due", reply.index);
        }
        let timing = reply.timing.unwrap_or_default();
        let frames = decode_frames(&pb::RolloutChunk {
            index: reply.index,
            chunks_total: reply.index + 1,
            frames: reply.frames,
            encoding: reply.encoding,
            height: reply.height,
            width: reply.width,
            timing: None,
        })
        .map_err(anyhow::Error::msg)?;
        self.next += 1;
        Ok(Chunk {
            index: k,
            total: k + 1,
            frames,
            timing,
        })
    }

    /// Closes the session and waits for the server to end it with OK.
    pub async fn close(mut self) -> anyhow::Result<()> {
        self.tx = None;
        match self.replies.message().await {
            Ok(None) => Ok(()),
            Ok(Some(r)) => bail!("the server sent chunk {} after the session closed", r.index),
            Err(s) => bail!("the session ended with {}", describe(&s)),
        }
    }
}

/// `CODE: message` of a gRPC status.
pub fn describe(s: &tonic::Status) -> String {
    format!("{:?}: {}", s.code(), s.message())
}

fn status_error(url: &str, s: &tonic::Status) -> anyhow::Error {
    anyhow::anyhow!("{url}: GetModelInfo failed: {}", describe(s))
}
