//! A deterministic stand-in engine for tests of the service: frames are a pure function of the
//! seed, chunk and frame index, each step sleeps a fixed time, and chosen seeds fail or panic.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use wmunit_video::Frame;

use crate::engine::{
    ChunkSpec, CondMode, EmbodimentInfo, EncodeSpec, Encoding, Engine, EngineError, EngineInfo,
    RolloutSpec, RolloutState, SessionSpec,
};

const SIZE: usize = 16;
const HORIZON: usize = 4;

/// The fake model: 16x16 frames, 4 actions (and frames) per chunk, two embodiments.
pub fn fake_info() -> EngineInfo {
    EngineInfo {
        height: SIZE,
        width: SIZE,
        fps: 10.0,
        horizon: HORIZON,
        frames_per_chunk: HORIZON,
        cond_mode: CondMode::Unit,
        embodiments: vec![
            EmbodimentInfo {
                name: "tabletop_human".into(),
                id: 0,
                state_dim: 3,
                action_dim: 3,
                state_names: vec!["x".into(), "y".into(), "z".into()],
                action_names: vec!["dx".into(), "dy".into(), "dz".into()],
            },
            EmbodimentInfo {
                name: "tabletop_humanoid".into(),
                id: 1,
                state_dim: 5,
                action_dim: 4,
                state_names: vec![],
                action_names: vec![],
            },
        ],
        default_steps: 2,
        default_chunks: 2,
        max_chunks: 100_000,
        default_guidance: 1.0,
        unit_queries: 2,
        unit_dim: 3,
        code_levels: 2,
        backend: "fake".into(),
        device: "none".into(),
    }
}

/// A valid spec for the first embodiment.
pub fn fake_spec(chunks: usize, seed: u64) -> RolloutSpec {
    RolloutSpec {
        observation: Frame::new(SIZE as u32, SIZE as u32),
        embodiment: "tabletop_human".into(),
        state: vec![0.0; 3],
        actions: vec![0.0; chunks * HORIZON * 3],
        chunks,
        steps: None,
        guidance: None,
        seed,
        scene: None,
    }
}

/// A valid session opening for the first embodiment.
pub fn fake_session(seed: u64) -> SessionSpec {
    SessionSpec {
        observation: Frame::new(SIZE as u32, SIZE as u32),
        embodiment: "tabletop_human".into(),
        state: vec![0.0; 3],
        steps: None,
        guidance: None,
        seed,
    }
}

/// A valid chunk for the first embodiment.
pub fn fake_chunk() -> ChunkSpec {
    ChunkSpec {
        state: None,
        actions: vec![0.0; HORIZON * 3],
    }
}

/// The frames the fake engine generates for chunk `chunk` of a rollout with `seed`.
pub fn expected_frames(seed: u64, chunk: usize) -> Vec<Frame> {
    (0..HORIZON)
        .map(|f| {
            Frame::from_fn(SIZE as u32, SIZE as u32, |x, y| {
                let v = seed
                    .wrapping_mul(31)
                    .wrapping_add(chunk as u64 * 7 + f as u64 * 3 + u64::from(x + y));
                image::Rgb([(v % 251) as u8, (v / 3 % 251) as u8, chunk as u8])
            })
        })
        .collect()
}

pub struct FakeRollout {
    seed: u64,
    total: usize,
    done: usize,
}

impl RolloutState for FakeRollout {
    fn chunks_total(&self) -> usize {
        self.total
    }
    fn chunks_done(&self) -> usize {
        self.done
    }
}

pub struct FakeEngine {
    pub info: EngineInfo,
    pub step_time: Duration,
    /// Batch size of every step, for tests of batching.
    pub batches: Arc<Mutex<Vec<usize>>>,
    /// A rollout with this seed makes its step fail with an invalid-argument error.
    pub fail_seed: Option<u64>,
    /// A rollout with this seed makes its step panic.
    pub panic_seed: Option<u64>,
}

impl FakeEngine {
    pub fn new(step_time: Duration) -> FakeEngine {
        FakeEngine {
            info: fake_info(),
            step_time,
            batches: Arc::default(),
            fail_seed: None,
            panic_seed: None,
        }
    }
}

impl Engine for FakeEngine {
    type Rollout = FakeRollout;

    fn info(&self) -> EngineInfo {
        self.info.clone()
    }

    fn start(&mut self, spec: RolloutSpec) -> Result<FakeRollout, EngineError> {
        Ok(FakeRollout {
            seed: spec.seed,
            total: spec.chunks,
            done: 0,
        })
    }

    fn open(&mut self, spec: SessionSpec) -> Result<FakeRollout, EngineError> {
        Ok(FakeRollout {
            seed: spec.seed,
            total: 0,
            done: 0,
        })
    }

    fn extend(&mut self, rollout: &mut FakeRollout, chunk: ChunkSpec) -> Result<(), EngineError> {
        if chunk.actions.len() != HORIZON * 3 {
            return Err(EngineError::Invalid {
                field: "actions".into(),
                expected: format!("{} values, got {}", HORIZON * 3, chunk.actions.len()),
            });
        }
        rollout.total += 1;
        Ok(())
    }

    fn step(&mut self, batch: &mut [&mut FakeRollout]) -> Result<Vec<Vec<Frame>>, EngineError> {
        if let Ok(mut b) = self.batches.lock() {
            b.push(batch.len());
        }
        if batch.iter().any(|r| Some(r.seed) == self.fail_seed) {
            return Err(EngineError::Invalid {
                field: "seed".into(),
                expected: "not the failing seed".into(),
            });
        }
        if batch.iter().any(|r| Some(r.seed) == self.panic_seed) {
            panic!("fake engine told to panic");
        }
        std::thread::sleep(self.step_time);
        Ok(batch
            .iter_mut()
            .map(|r| {
                let frames = expected_frames(r.seed, r.done);
                r.done += 1;
                frames
            })
            .collect())
    }

    fn encode_actions(&mut self, spec: EncodeSpec) -> Result<Encoding, EngineError> {
        Ok(Encoding {
            features: spec.actions.iter().take(6).copied().collect(),
            queries: 2,
            dim: 3,
            indices: vec![1, 2, 3, 4],
            levels: 2,
        })
    }
}
