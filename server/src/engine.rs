//! What the service asks of a world model: the [`Engine`] trait and the plain Rust types it speaks.
//! The wire layer (`convert.rs`) turns validated protobuf requests into these; the scheduler owns
//! one engine on one thread and drives it. The real implementation wraps
//! `wmunit_model::wm::WorldModel`; tests use a fake one.

use wmunit_video::Frame;

/// One conditioning mode of the world model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CondMode {
    Unit,
    Raw,
    ActionTokenizer,
}

impl CondMode {
    pub fn as_str(self) -> &'static str {
        match self {
            CondMode::Unit => "unit",
            CondMode::Raw => "raw",
            CondMode::ActionTokenizer => "action-tokenizer",
        }
    }
}

impl std::fmt::Display for CondMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The state and action layout of one embodiment the checkpoint serves.
#[derive(Debug, Clone, PartialEq)]
pub struct EmbodimentInfo {
    pub name: String,
    pub id: u32,
    pub state_dim: usize,
    pub action_dim: usize,
    pub state_names: Vec<String>,
    pub action_names: Vec<String>,
}

/// What a request must look like and what comes back.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineInfo {
    pub height: usize,
    pub width: usize,
    pub fps: f64,
    /// Actions per chunk.
    pub horizon: usize,
    /// New frames per chunk.
    pub frames_per_chunk: usize,
    pub cond_mode: CondMode,
    pub embodiments: Vec<EmbodimentInfo>,
    pub default_steps: usize,
    pub default_chunks: usize,
    pub max_chunks: usize,
    pub default_guidance: f64,
    pub unit_queries: usize,
    pub unit_dim: usize,
    pub code_levels: usize,
    pub backend: String,
    pub device: String,
}

impl EngineInfo {
    /// The embodiment with this name or id.
    pub fn embodiment(&self, name: Option<&str>, id: Option<u32>) -> Option<&EmbodimentInfo> {
        self.embodiments
            .iter()
            .find(|e| name.is_some_and(|n| n == e.name) || id.is_some_and(|i| i == e.id))
    }
}

/// A validated rollout request.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutSpec {
    /// The first frame, exactly `width x height`.
    pub observation: Frame,
    /// The embodiment's name (as in [`EngineInfo::embodiments`]).
    pub embodiment: String,
    /// Raw state, `state_dim` values.
    pub state: Vec<f32>,
    /// Raw actions, row-major `[chunks, horizon, action_dim]`.
    pub actions: Vec<f32>,
    pub chunks: usize,
    /// Sampler steps; `None` = the checkpoint's default.
    pub steps: Option<usize>,
    /// Guidance scale; `None` = the checkpoint's default.
    pub guidance: Option<f32>,
    pub seed: u64,
    /// The body in the observation, when the actions are another embodiment's.
    pub scene: Option<SceneSpec>,
}

/// A cross-embodiment rollout's scene: the embodiment in the observation (a name of
/// [`EngineInfo::embodiments`]) and its raw state, `state_dim` or `[chunks, state_dim]` values.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSpec {
    pub embodiment: String,
    pub state: Vec<f32>,
}

/// A validated Interact opening: a rollout whose chunks arrive one at a time.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSpec {
    pub observation: Frame,
    pub embodiment: String,
    /// Raw state at the observation, `state_dim` values.
    pub state: Vec<f32>,
    pub steps: Option<usize>,
    pub guidance: Option<f32>,
    pub seed: u64,
}

/// A validated next chunk of a session.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkSpec {
    /// Raw state at the chunk's start; `None` = derived as in a rollout given one state.
    pub state: Option<Vec<f32>>,
    /// Raw actions `[horizon, action_dim]`.
    pub actions: Vec<f32>,
}

/// A validated action-encoding request.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodeSpec {
    pub embodiment: String,
    pub state: Vec<f32>,
    /// `[horizon, action_dim]`.
    pub actions: Vec<f32>,
}

/// UniT's view of one action chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoding {
    /// `[queries, dim]`.
    pub features: Vec<f32>,
    pub queries: usize,
    pub dim: usize,
    /// `[queries, levels]`.
    pub indices: Vec<u32>,
    pub levels: usize,
}

/// Why the engine refused or failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EngineError {
    /// The request is wrong (answered INVALID_ARGUMENT).
    #[error("`{field}`: expected {expected}")]
    Invalid { field: String, expected: String },
    /// The engine failed (answered INTERNAL).
    #[error("{0}")]
    Internal(String),
}

/// One rollout in progress, owned by the scheduler.
pub trait RolloutState: Send {
    fn chunks_total(&self) -> usize;
    fn chunks_done(&self) -> usize;
    fn is_done(&self) -> bool {
        self.chunks_done() >= self.chunks_total()
    }
}

/// A world model the scheduler drives. It lives on one thread (it need not be `Sync`).
pub trait Engine: Send + 'static {
    type Rollout: RolloutState;

    fn info(&self) -> EngineInfo;

    /// Checks the request against the model and prepares it (encodes the observation); generates
    /// nothing yet.
    fn start(&mut self, spec: RolloutSpec) -> Result<Self::Rollout, EngineError>;

    /// Opens an interactive session: a rollout with no chunk yet.
    fn open(&mut self, spec: SessionSpec) -> Result<Self::Rollout, EngineError>;

    /// Appends a session's next chunk; the next [`Engine::step`] including it generates it.
    /// `start` then one `extend` per chunk must equal `start` with every chunk.
    fn extend(&mut self, rollout: &mut Self::Rollout, chunk: ChunkSpec) -> Result<(), EngineError>;

    /// The next chunk of every rollout in `batch` in one batched forward pass: one list of frames
    /// per rollout, in order. A rollout's frames depend on its own request and seed only.
    fn step(&mut self, batch: &mut [&mut Self::Rollout]) -> Result<Vec<Vec<Frame>>, EngineError>;

    fn encode_actions(&mut self, spec: EncodeSpec) -> Result<Encoding, EngineError>;
}
