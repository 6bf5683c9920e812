//! Where a demo's rollouts come from: a checkpoint loaded in-process, or a world-model server.
//! Both take the engine's `RolloutSpec`s and return the generated frames (without the
//! observation), so a demo is written once for either.

use anyhow::bail;
use wmunit_model::wm::{self, RolloutSpec, SessionSpec, WorldModel};
use wmunit_proto::v1 as pb;
use wmunit_server::convert::cond_mode_from_pb;
use wmunit_video::Frame;

use crate::connect::Connect;
use crate::remote::{Observation, Remote, RemoteSession, RolloutInput};

/// What a demo needs to know about the model behind a generator.
#[derive(Debug, Clone, PartialEq)]
pub struct GeneratorInfo {
    /// `unit`, `raw` or `action-tokenizer`.
    pub cond_mode: String,
    pub height: usize,
    pub width: usize,
    pub horizon: usize,
    pub fps: f64,
}

// A demo makes two generators, so boxing both variants costs nothing and keeps the enum small.
pub enum Generator {
    Local(Box<WorldModel>),
    Remote(Box<Connection>),
}

/// A server connection and the runtime that drives it from synchronous code.
pub struct Connection {
    remote: Remote,
    rt: tokio::runtime::Runtime,
}

impl Generator {
    /// Connects to the server at `url` (TLS and token from `connect`).
    pub fn remote(url: &str, connect: &Connect) -> anyhow::Result<Generator> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let remote = rt.block_on(Remote::connect(url, connect))?;
        Ok(Generator::Remote(Box::new(Connection { remote, rt })))
    }

    pub fn info(&self) -> anyhow::Result<GeneratorInfo> {
        Ok(match self {
            Generator::Local(wm) => {
                let i = wm.info();
                GeneratorInfo {
                    cond_mode: i.cond_mode.to_string(),
                    height: i.height,
                    width: i.width,
                    horizon: i.horizon,
                    fps: i.fps,
                }
            }
            Generator::Remote(c) => {
                let i = &c.remote.info;
                let Some(cond_mode) = pb::CondMode::try_from(i.cond_mode)
                    .ok()
                    .and_then(cond_mode_from_pb)
                else {
                    bail!(
                        "the server reports an unknown condition mode {}",
                        i.cond_mode
                    );
                };
                GeneratorInfo {
                    cond_mode: cond_mode.as_str().into(),
                    height: i.height as usize,
                    width: i.width as usize,
                    horizon: i.horizon as usize,
                    fps: i.fps,
                }
            }
        })
    }

    /// `(state_dim, action_dim)` of an embodiment the model serves; an error names those it
    /// serves otherwise.
    pub fn embodiment(&self, name: &str) -> anyhow::Result<(usize, usize)> {
        match self {
            Generator::Local(wm) => {
                let id = wm.normalizer(name)?.embodiment_id;
                let e = wm
                    .info()
                    .embodiments
                    .iter()
                    .find(|e| e.id == id)
                    .ok_or_else(|| anyhow::anyhow!("no info for embodiment {name}"))?;
                Ok((e.state_dim, e.action_dim))
            }
            Generator::Remote(c) => {
                let e = c.remote.embodiment(name)?;
                Ok((e.state_dim as usize, e.action_dim as usize))
            }
        }
    }

    /// Generates every spec's frames. In-process they share one batched rollout; against a
    /// server they go as concurrent requests, at most the server's `max_batch` at a time, so
    /// its scheduler batches them without filling its queue.
    pub fn rollout(&mut self, specs: Vec<RolloutSpec>) -> anyhow::Result<Vec<Vec<Frame>>> {
        match self {
            Generator::Local(wm) => Ok(wm.rollout(specs, |_, _, _| {})?),
            Generator::Remote(c) => {
                let Connection { remote, rt } = &mut **c;
                let requests = specs
                    .into_iter()
                    .map(|s| remote.request(&input(s)))
                    .collect::<anyhow::Result<Vec<_>>>()?;
                let group = (remote.info.max_batch as usize).max(1);
                let mut out = Vec::with_capacity(requests.len());
                for batch in requests.chunks(group) {
                    let done = rt.block_on(async {
                        let mut tasks = tokio::task::JoinSet::new();
                        for (k, request) in batch.iter().cloned().enumerate() {
                            let mut r = remote.clone();
                            tasks.spawn(async move { (k, r.rollout(request, |_| {}).await) });
                        }
                        let mut done = vec![Vec::new(); batch.len()];
                        while let Some(joined) = tasks.join_next().await {
                            let (k, frames) = joined?;
                            done[k] = frames?;
                        }
                        anyhow::Ok(done)
                    })?;
                    out.extend(done);
                }
                Ok(out)
            }
        }
    }
}

/// Interactive sessions opened on a generator, stepped together: each step gives every session
/// its next chunk of actions and returns every session's frames. In-process the chunks share one
/// batched step; against a server each session is an `Interact` call and the chunks go
/// concurrently, so the server's scheduler batches them.
pub enum Sessions<'g> {
    Local {
        wm: &'g WorldModel,
        open: Vec<wm::Rollout>,
    },
    Remote {
        rt: &'g tokio::runtime::Runtime,
        open: Vec<RemoteSession>,
    },
}

impl Generator {
    /// Opens one session per spec (against a server, at most its `max_sessions` at once).
    pub fn sessions(&mut self, specs: Vec<SessionSpec>) -> anyhow::Result<Sessions<'_>> {
        match self {
            Generator::Local(wm) => {
                let open = specs
                    .into_iter()
                    .map(|s| wm.open(s))
                    .collect::<Result<Vec<_>, _>>()?;
                Ok(Sessions::Local { wm, open })
            }
            Generator::Remote(c) => {
                let Connection { remote, rt } = &mut **c;
                let cap = remote.info.max_sessions as usize;
                if specs.len() > cap {
                    bail!(
                        "{} sessions asked for at once; the server takes {cap}",
                        specs.len()
                    );
                }
                let opens = specs
                    .into_iter()
                    .map(|s| remote.session_open(&session_input(s)))
                    .collect::<anyhow::Result<Vec<_>>>()?;
                let open = rt.block_on(async {
                    let mut out = Vec::with_capacity(opens.len());
                    for o in opens {
                        out.push(remote.interact(o).await?);
                    }
                    anyhow::Ok(out)
                })?;
                Ok(Sessions::Remote { rt, open })
            }
        }
    }

    /// How many sessions may be open at once (unbounded in-process; the server's limit).
    pub fn max_sessions(&self) -> usize {
        match self {
            Generator::Local(_) => usize::MAX,
            Generator::Remote(c) => c.remote.info.max_sessions as usize,
        }
    }
}

impl Sessions<'_> {
    pub fn len(&self) -> usize {
        match self {
            Sessions::Local { open, .. } => open.len(),
            Sessions::Remote { open, .. } => open.len(),
        }
    }

    /// Gives session `i` the raw actions `chunks[i]` (`[horizon, action_dim]`) and returns each
    /// session's new frames.
    pub fn step(&mut self, chunks: &[Vec<f32>]) -> anyhow::Result<Vec<Vec<Frame>>> {
        if chunks.len() != self.len() {
            bail!("{} chunks for {} sessions", chunks.len(), self.len());
        }
        match self {
            Sessions::Local { wm, open } => {
                for (r, a) in open.iter_mut().zip(chunks) {
                    wm.extend(r, None, a)?;
                }
                let mut refs: Vec<&mut wm::Rollout> = open.iter_mut().collect();
                Ok(wm.step(&mut refs)?)
            }
            Sessions::Remote { rt, open } => rt.block_on(async {
                let replies = futures_util::future::join_all(
                    open.iter_mut().zip(chunks).map(|(s, a)| s.chunk(a, None)),
                );
                replies
                    .await
                    .into_iter()
                    .map(|r| r.map(|c| c.frames))
                    .collect()
            }),
        }
    }

    /// Ends every session (against a server, each must end with OK).
    pub fn close(self) -> anyhow::Result<()> {
        match self {
            Sessions::Local { .. } => Ok(()),
            Sessions::Remote { rt, open } => rt.block_on(async {
                for s in open {
                    s.close().await?;
                }
                Ok(())
            }),
        }
    }
}

/// The wire form of a session's opening (frames asked for raw).
fn session_input(s: SessionSpec) -> RolloutInput {
    RolloutInput {
        observation: Observation::Frame(s.observation),
        embodiment: s.embodiment,
        state: s.state,
        actions: Vec::new(),
        chunks: 0,
        steps: s.steps.map(|n| u32::try_from(n).unwrap_or(u32::MAX)),
        guidance: s.guidance,
        seed: s.seed,
        raw_frames: true,
        scene: None,
    }
}

/// The wire form of an engine rollout (frames asked for raw, so scores see exact pixels).
fn input(s: RolloutSpec) -> RolloutInput {
    RolloutInput {
        observation: Observation::Frame(s.observation),
        embodiment: s.embodiment,
        state: s.state,
        actions: s.actions,
        chunks: s.chunks,
        steps: s.steps.map(|n| u32::try_from(n).unwrap_or(u32::MAX)),
        guidance: s.guidance,
        seed: s.seed,
        raw_frames: true,
        scene: s.scene,
    }
}
