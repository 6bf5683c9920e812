//! The real engine: `wmunit_model::wm::WorldModel` behind the [`Engine`] trait.

use wmunit_model::wm::{self, WmError, WorldModel};
use wmunit_video::Frame;

use crate::engine::{
    ChunkSpec, CondMode, EmbodimentInfo, EncodeSpec, Encoding, Engine, EngineError, EngineInfo,
    RolloutSpec, RolloutState, SessionSpec,
};

fn engine_error(e: WmError) -> EngineError {
    match e {
        WmError::Invalid { field, expected } => EngineError::Invalid { field, expected },
        other => EngineError::Internal(other.to_string()),
    }
}

impl RolloutState for wm::Rollout {
    fn chunks_total(&self) -> usize {
        wm::Rollout::chunks_total(self)
    }
    fn chunks_done(&self) -> usize {
        wm::Rollout::chunks_done(self)
    }
    fn is_done(&self) -> bool {
        wm::Rollout::is_done(self)
    }
}

/// The service's view of a checkpoint's [`wm::ModelInfo`].
pub fn engine_info(i: &wm::ModelInfo) -> EngineInfo {
    EngineInfo {
        height: i.height,
        width: i.width,
        fps: i.fps,
        horizon: i.horizon,
        frames_per_chunk: i.frames_per_chunk,
        cond_mode: match i.cond_mode {
            wm::CondMode::Unit => CondMode::Unit,
            wm::CondMode::Raw => CondMode::Raw,
            wm::CondMode::ActionTokenizer => CondMode::ActionTokenizer,
        },
        embodiments: i
            .embodiments
            .iter()
            .map(|e| EmbodimentInfo {
                name: e.name.clone(),
                id: e.id,
                state_dim: e.state_dim,
                action_dim: e.action_dim,
                state_names: e.state_names.clone(),
                action_names: e.action_names.clone(),
            })
            .collect(),
        default_steps: i.default_steps,
        default_chunks: i.default_chunks,
        max_chunks: i.max_chunks,
        default_guidance: i.default_guidance,
        unit_queries: i.unit_queries,
        unit_dim: i.unit_dim,
        code_levels: i.code_levels,
        backend: i.backend.clone(),
        device: i.device.clone(),
    }
}

impl Engine for WorldModel {
    type Rollout = wm::Rollout;

    fn info(&self) -> EngineInfo {
        engine_info(WorldModel::info(self))
    }

    fn start(&mut self, spec: RolloutSpec) -> Result<wm::Rollout, EngineError> {
        WorldModel::start(
            self,
            wm::RolloutSpec {
                observation: spec.observation,
                embodiment: spec.embodiment,
                state: spec.state,
                actions: spec.actions,
                chunks: spec.chunks,
                steps: spec.steps,
                guidance: spec.guidance,
                seed: spec.seed,
                scene: spec.scene.map(|s| wm::SceneState {
                    embodiment: s.embodiment,
                    state: s.state,
                }),
            },
        )
        .map_err(engine_error)
    }

    fn open(&mut self, spec: SessionSpec) -> Result<wm::Rollout, EngineError> {
        WorldModel::open(
            self,
            wm::SessionSpec {
                observation: spec.observation,
                embodiment: spec.embodiment,
                state: spec.state,
                steps: spec.steps,
                guidance: spec.guidance,
                seed: spec.seed,
            },
        )
        .map_err(engine_error)
    }

    fn extend(&mut self, rollout: &mut wm::Rollout, chunk: ChunkSpec) -> Result<(), EngineError> {
        WorldModel::extend(self, rollout, chunk.state.as_deref(), &chunk.actions)
            .map_err(engine_error)
    }

    fn step(&mut self, batch: &mut [&mut wm::Rollout]) -> Result<Vec<Vec<Frame>>, EngineError> {
        WorldModel::step(self, batch).map_err(engine_error)
    }

    fn encode_actions(&mut self, spec: EncodeSpec) -> Result<Encoding, EngineError> {
        let e = WorldModel::encode_actions(self, &spec.embodiment, &spec.state, &spec.actions)
            .map_err(engine_error)?;
        Ok(Encoding {
            features: e.features,
            queries: e.queries,
            dim: e.dim,
            indices: e.indices,
            levels: e.levels,
        })
    }
}
