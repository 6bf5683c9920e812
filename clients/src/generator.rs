//! Where a demo's rollouts come from: a checkpoint loaded in-process, or a world-model server.
//! Both take the engine's `RolloutSpec`s and return the generated frames (without the
//! observation), so a demo is written once for either.

use anyhow::bail;
use wmunit_model::wm::{RolloutSpec, WorldModel};
use wmunit_proto::v1 as pb;
use wmunit_server::convert::cond_mode_from_pb;
use wmunit_video::Frame;

use crate::connect::Connect;
use crate::remote::{Observation, Remote, RolloutInput};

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
    }
}
