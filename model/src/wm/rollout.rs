//! Autoregressive rollouts: each chunk is sampled from noise conditioned on the last generated
//! frame and the next action chunk; K chunks make the video. The context of a later chunk is,
//! per [`ContextSource`], the last generated frame re-encoded from its RGB8 pixels (exactly what
//! a client receives) or the last generated latent itself. `start` validates a request and encodes its observation;
//! `step` advances any set of rollouts by one chunk in one batched forward per sampler step, which
//! is how the server batches concurrent requests. Each rollout draws its noise from its own
//! seeded generator, so its frames do not depend on what it was batched with.

use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};
use wmunit_data::rng::Rng;
use wmunit_video::Frame;

use super::condition::ChunkBatch;
use super::dit::DitCondition;
use super::error::WmError;
use super::frames::{frames_to_tensor, tensor_to_frames};
use super::pipeline::WorldModel;
use super::sampler::{SamplerConfig, guided_rows};

/// Largest accepted number of sampler steps.
pub const MAX_STEPS: usize = 1000;
/// Largest accepted guidance weight.
pub const MAX_GUIDANCE: f32 = 50.0;

/// Where a rollout's second and later chunks take their context latent from. The first chunk's
/// is always the observation coded alone.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContextSource {
    /// The chunk's last frame decoded to RGB8 and coded alone: the lone-frame latents a model
    /// trained only on those sees (checkpoints that predate the choice).
    #[default]
    Frame,
    /// The chunk's last latent frame as sampled (the group of the chunk's last `T` frames), with
    /// no decode and re-encode: for models trained with group contexts
    /// (`train_group_context > 0`), which learn that a group latent is as good a context as a
    /// lone frame's.
    Latent,
}

/// One rollout request, in the embodiment's raw units.
#[derive(Debug, Clone)]
pub struct RolloutSpec {
    /// The conditioning frame; must be exactly the model's `width × height` (rejected, not
    /// resized, so a client never gets video of a silently changed scene).
    pub observation: Frame,
    /// Embodiment name (`tabletop_human`) or numeric id.
    pub embodiment: String,
    /// `[state_dim]` (the state at the first chunk) or `[chunks, state_dim]` (the state at each
    /// chunk's start, when known). Given one state, later chunks start at the previous chunk's
    /// last action where actions are next states (the embodiment's action names are its state
    /// names), and reuse the one state otherwise.
    pub state: Vec<f32>,
    /// `[chunks, horizon, action_dim]`, row-major.
    pub actions: Vec<f32>,
    pub chunks: usize,
    /// Sampler steps; `None` = the checkpoint's default.
    pub steps: Option<usize>,
    /// Classifier-free guidance weight; `None` = the checkpoint's default.
    pub guidance: Option<f32>,
    pub seed: u64,
    /// The body in the observation, when the actions are another embodiment's (cross-embodiment
    /// conditioning); `None` = the actions' own embodiment is the one in the scene.
    pub scene: Option<SceneState>,
}

/// The embodiment in a cross-embodiment rollout's scene and its state, in its raw units: the
/// DiT reads this state (the body it draws), while the tokenizer reads the actions with their
/// own embodiment's `state`. `[state_dim]` holds for every chunk (the scene's body has no
/// actions here to carry it forward); `[chunks, state_dim]` gives each chunk's start.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneState {
    pub embodiment: String,
    pub state: Vec<f32>,
}

/// One chunk's condition inputs, in the unified layout.
#[derive(Debug, Clone)]
struct ChunkInput {
    /// `[horizon, UNIFIED_DIM]`
    actions: Vec<f32>,
    /// `[UNIFIED_DIM]`, the actions' own embodiment's state.
    state: Vec<f32>,
    /// `[UNIFIED_DIM]`, the scene's body's state, when it is another embodiment.
    scene_state: Option<Vec<f32>>,
}

/// A rollout in progress.
#[derive(Debug, Clone)]
pub struct Rollout {
    /// `[C·h·w]` latent of the frame the next chunk starts from.
    latent: Vec<f32>,
    /// Per chunk: its condition inputs.
    chunks: Vec<ChunkInput>,
    /// The normaliser's embodiment name, for chunks appended later.
    embodiment: String,
    /// Whether a chunk's state is the previous chunk's last action when not given.
    actions_are_states: bool,
    /// The raw state at the observation, and the raw last action of the last chunk appended.
    first_state: Vec<f32>,
    last_action: Vec<f32>,
    embodiment_id: u32,
    sampler: SamplerConfig,
    guidance: f64,
    rng: Rng,
    done: usize,
}

impl Rollout {
    pub fn chunks_total(&self) -> usize {
        self.chunks.len()
    }
    pub fn chunks_done(&self) -> usize {
        self.done
    }
    pub fn is_done(&self) -> bool {
        self.done >= self.chunks.len()
    }
    pub fn steps(&self) -> usize {
        self.sampler.steps
    }
}

/// An interactive session's opening: a rollout whose action chunks arrive one at a time
/// ([`WorldModel::extend`]), in the embodiment's raw units.
#[derive(Debug, Clone)]
pub struct SessionSpec {
    /// As [`RolloutSpec::observation`].
    pub observation: Frame,
    /// Embodiment name or numeric id.
    pub embodiment: String,
    /// `[state_dim]`: the state at the observation.
    pub state: Vec<f32>,
    pub steps: Option<usize>,
    pub guidance: Option<f32>,
    pub seed: u64,
}

/// Whether `field`'s states are one per chunk of `k` (`k × s` values) rather than one for the
/// whole rollout (`s` values); any other length is refused, naming the field.
fn per_chunk(field: &str, state: &[f32], s: usize, k: usize, body: &str) -> Result<bool, WmError> {
    match state.len() {
        n if n == s => Ok(false),
        n if n == k * s => Ok(true),
        n => Err(WmError::invalid(
            field,
            format!("{s} values (or {k} × {s} for per-chunk states) for {body}, got {n}"),
        )),
    }
}

impl WorldModel {
    /// Validates a request and encodes its observation; no chunk is generated yet. The same as
    /// [`WorldModel::open`] followed by one [`WorldModel::extend`] per chunk, so a session fed
    /// the same chunks yields the same frames.
    pub fn start(&self, spec: RolloutSpec) -> Result<Rollout, WmError> {
        let info = self.info();
        if spec.chunks == 0 || spec.chunks > info.max_chunks {
            return Err(WmError::invalid(
                "chunks",
                format!("1 to {}, got {}", info.max_chunks, spec.chunks),
            ));
        }
        let norm = self.normalizer(&spec.embodiment)?;
        let e = self.embodiment_info(norm.embodiment_id, &norm.embodiment)?;
        let (hz, k) = (info.horizon, spec.chunks);
        if spec.actions.len() != k * hz * e.action_dim {
            return Err(WmError::invalid(
                "actions",
                format!(
                    "{k} chunks × {hz} actions × {} values = {} values for {}, got {}",
                    e.action_dim,
                    k * hz * e.action_dim,
                    e.name,
                    spec.actions.len()
                ),
            ));
        }
        let (s, a) = (e.state_dim, e.action_dim);
        let per_chunk_states = per_chunk("state", &spec.state, s, k, &e.name)?;
        let scene_states = match &spec.scene {
            Some(scene) => Some(self.scene_states(scene, k)?),
            None => None,
        };
        let mut rollout = self.open(SessionSpec {
            observation: spec.observation,
            embodiment: spec.embodiment,
            state: spec.state[..s].to_vec(),
            steps: spec.steps,
            guidance: spec.guidance,
            seed: spec.seed,
        })?;
        for c in 0..k {
            let state = per_chunk_states.then(|| &spec.state[c * s..(c + 1) * s]);
            self.extend(
                &mut rollout,
                state,
                &spec.actions[c * hz * a..(c + 1) * hz * a],
            )?;
            if let (Some(states), Some(chunk)) = (&scene_states, rollout.chunks.last_mut()) {
                chunk.scene_state = Some(states[c].clone());
            }
        }
        Ok(rollout)
    }

    /// A scene's states, unified, one per chunk of `k`.
    fn scene_states(&self, scene: &SceneState, k: usize) -> Result<Vec<Vec<f32>>, WmError> {
        let norm = self
            .normalizer(&scene.embodiment)
            .map_err(|e| e.in_field("scene.embodiment"))?;
        let e = self.embodiment_info(norm.embodiment_id, &norm.embodiment)?;
        let s = e.state_dim;
        let per_chunk = per_chunk("scene.state", &scene.state, s, k, &e.name)?;
        let no_actions = vec![0.0; self.info().horizon * e.action_dim];
        (0..k)
            .map(|c| {
                let at = if per_chunk { c * s } else { 0 };
                let raw = &scene.state[at..at + s];
                self.unify(norm, raw, &no_actions)
                    .map(|(state, _)| state)
                    .map_err(|e| e.in_field("scene.state"))
            })
            .collect()
    }

    /// Opens an interactive session: validates it and encodes its observation. It has no chunk
    /// until [`WorldModel::extend`] gives it one.
    pub fn open(&self, spec: SessionSpec) -> Result<Rollout, WmError> {
        let info = self.info();
        let (w, h) = spec.observation.dimensions();
        if (w as usize, h as usize) != (info.width, info.height) {
            return Err(WmError::invalid(
                "observation",
                format!("a {}x{} RGB image, got {w}x{h}", info.width, info.height),
            ));
        }
        let norm = self.normalizer(&spec.embodiment)?;
        let e = self.embodiment_info(norm.embodiment_id, &norm.embodiment)?;
        if spec.state.len() != e.state_dim {
            return Err(WmError::invalid(
                "state",
                format!(
                    "{} values for {}, got {}",
                    e.state_dim,
                    e.name,
                    spec.state.len()
                ),
            ));
        }
        let steps = spec.steps.unwrap_or(self.config.sampler.steps);
        if steps == 0 || steps > MAX_STEPS {
            return Err(WmError::invalid(
                "steps",
                format!("1 to {MAX_STEPS}, got {steps}"),
            ));
        }
        let guidance = spec.guidance.unwrap_or(self.config.guidance as f32);
        if !guidance.is_finite() || !(0.0..=MAX_GUIDANCE).contains(&guidance) {
            return Err(WmError::invalid(
                "guidance",
                format!("a finite weight in 0..={MAX_GUIDANCE}, got {guidance}"),
            ));
        }
        // Checks the state's values now rather than at the first chunk.
        self.unify(norm, &spec.state, &vec![0.0; info.horizon * e.action_dim])?;
        let actions_are_states = e.state_names == e.action_names && e.state_dim == e.action_dim;
        let latent = self.encode_latents(&[&spec.observation])?.remove(0);
        Ok(Rollout {
            latent,
            chunks: Vec::new(),
            embodiment: norm.embodiment.clone(),
            actions_are_states,
            first_state: spec.state,
            last_action: Vec::new(),
            embodiment_id: norm.embodiment_id,
            sampler: SamplerConfig {
                steps,
                ..self.config.sampler
            },
            guidance: f64::from(guidance),
            rng: Rng::derive(spec.seed, "rollout-noise", 0),
            done: 0,
        })
    }

    /// Appends the next action chunk (`[horizon, action_dim]`, raw) to a rollout. Its state is
    /// `state` when given; otherwise the previous chunk's last action where the embodiment's
    /// actions are its next states (both tabletop bodies), else the opening state.
    pub fn extend(
        &self,
        rollout: &mut Rollout,
        state: Option<&[f32]>,
        actions: &[f32],
    ) -> Result<(), WmError> {
        let norm = self.normalizer(&rollout.embodiment)?;
        let e = self.embodiment_info(norm.embodiment_id, &norm.embodiment)?;
        let hz = self.info().horizon;
        if actions.len() != hz * e.action_dim {
            return Err(WmError::invalid(
                "actions",
                format!(
                    "{hz} actions × {} values = {} values for {}, got {}",
                    e.action_dim,
                    hz * e.action_dim,
                    e.name,
                    actions.len()
                ),
            ));
        }
        let state = match state {
            Some(s) => s,
            None if rollout.actions_are_states && !rollout.last_action.is_empty() => {
                &rollout.last_action
            }
            None => &rollout.first_state,
        };
        let (state, unified) = self.unify(norm, state, actions)?;
        rollout.chunks.push(ChunkInput {
            actions: unified,
            state,
            scene_state: None,
        });
        rollout.last_action = actions[(hz - 1) * e.action_dim..].to_vec();
        Ok(())
    }

    fn embodiment_info(
        &self,
        id: u32,
        name: &str,
    ) -> Result<&super::pipeline::EmbodimentInfo, WmError> {
        self.info()
            .embodiments
            .iter()
            .find(|e| e.id == id)
            .ok_or_else(|| WmError::Internal(format!("no info for {name}")))
    }

    /// Frames → one latent `[C·h·w]` per frame.
    fn encode_latents(&self, frames: &[&Frame]) -> Result<Vec<Vec<f32>>, WmError> {
        let z = self
            .autoencoder
            .encode_frames(frames_to_tensor(frames, self.device()));
        let n = frames.len();
        let v = z
            .into_data()
            .try_into_vec_as::<f32>()
            .map_err(|e| WmError::Internal(format!("{e:?}")))?;
        let per = v.len() / n.max(1);
        Ok(v.chunks_exact(per).map(<[f32]>::to_vec).collect())
    }

    /// The next chunk of every rollout in `batch` (`horizon` frames each), batched across rollouts
    /// that share a sampler. Finished rollouts are an error.
    pub fn step(&self, batch: &mut [&mut Rollout]) -> Result<Vec<Vec<Frame>>, WmError> {
        if let Some(i) = batch.iter().position(|r| r.is_done()) {
            return Err(WmError::Internal(format!(
                "rollout {i} of the batch is finished"
            )));
        }
        let mut out: Vec<Option<Vec<Frame>>> = vec![None; batch.len()];
        let mut pending: Vec<usize> = (0..batch.len()).collect();
        while let Some(&first) = pending.first() {
            let sampler = batch[first].sampler;
            let (group, rest): (Vec<usize>, Vec<usize>) =
                pending.iter().partition(|&&i| batch[i].sampler == sampler);
            pending = rest;
            let mut members: Vec<&mut Rollout> = Vec::with_capacity(group.len());
            // Disjoint mutable borrows of the group's rollouts.
            for (i, r) in batch.iter_mut().enumerate() {
                if group.contains(&i) {
                    members.push(r);
                }
            }
            let frames = self.step_group(&mut members, sampler)?;
            for (i, f) in group.into_iter().zip(frames) {
                out[i] = Some(f);
            }
        }
        out.into_iter()
            .map(|f| f.ok_or_else(|| WmError::Internal("a rollout got no chunk".into())))
            .collect()
    }

    fn step_group(
        &self,
        group: &mut [&mut Rollout],
        sampler: SamplerConfig,
    ) -> Result<Vec<Vec<Frame>>, WmError> {
        let device = self.device().clone();
        let n = group.len();
        let hz = self.config.horizon;
        let g = self.autoencoder.temporal_factor();
        let lat = self.latent_frames();
        let (c, lh, lw) = self.latent_shape();
        let per = c * lh * lw;

        let mut x0 = Vec::with_capacity(n * per);
        let mut noise = Vec::with_capacity(n * lat * per);
        let mut chunks = ChunkBatch::new(hz, g);
        // A batch mixing cross-embodiment rollouts with others gives every row a scene state.
        let any_scene = group.iter().any(|r| r.chunks[r.done].scene_state.is_some());
        let mut weights = Vec::with_capacity(n);
        // Context noise (for models trained with it): the conditioning latent is sampled at
        // τ₀ = 1 − σ, drawn from the rollout's own generator.
        let sigma = self.config.context_noise;
        for r in group.iter_mut() {
            if sigma > 0.0 {
                let rng = &mut r.rng;
                x0.extend(
                    r.latent
                        .iter()
                        .map(|&z| ((1.0 - sigma) * f64::from(z) + sigma * rng.normal()) as f32),
                );
            } else {
                x0.extend_from_slice(&r.latent);
            }
            noise.extend((0..lat * per).map(|_| r.rng.normal() as f32));
            let chunk = &r.chunks[r.done];
            if any_scene {
                let scene = chunk.scene_state.as_ref().unwrap_or(&chunk.state);
                chunks.push_scene(&chunk.actions, &chunk.state, scene, r.embodiment_id);
            } else {
                chunks.push(&chunk.actions, &chunk.state, r.embodiment_id);
            }
            weights.push(r.guidance as f32);
        }
        let x0 = Tensor::<5>::from_data(TensorData::new(x0, [n, 1, c, lh, lw]), &device);
        let noise = Tensor::<5>::from_data(TensorData::new(noise, [n, lat, c, lh, lw]), &device);
        let cfg = weights.iter().any(|&w| w != 1.0);
        let keep: Vec<bool> = if cfg {
            (0..2 * n).map(|i| i < n).collect()
        } else {
            vec![true; n]
        };
        let mut both = chunks.clone();
        if cfg {
            both.actions.extend_from_slice(&chunks.actions);
            both.state.extend_from_slice(&chunks.state);
            both.scene_state.extend_from_slice(&chunks.scene_state);
            both.embodiment_ids
                .extend_from_slice(&chunks.embodiment_ids);
        }
        let cond = self.config.cond.condition(
            self.tokenizer.as_ref(),
            &self.config.unit_features,
            &both,
            &keep,
            &device,
        )?;
        let weights = Tensor::<5>::from_data(TensorData::new(weights, [n, 1, 1, 1, 1]), &device);
        let rows = keep.len();
        let x0_rows = if cfg {
            Tensor::cat(vec![x0.clone(), x0.clone()], 0)
        } else {
            x0.clone()
        };
        // From `guidance_until` on, the conditional field alone (its rows only).
        let until = self.config.guidance_until;
        let conditional = if cfg && until < 1.0 {
            Some(self.config.cond.condition(
                self.tokenizer.as_ref(),
                &self.config.unit_features,
                &chunks,
                &vec![true; n],
                &device,
            )?)
        } else {
            None
        };
        let velocity = |x: Tensor<5>, tau: f64| -> Tensor<5> {
            if let Some(c) = conditional.as_ref().filter(|_| tau >= until) {
                return self.velocity(x0.clone(), x, tau, n, c);
            }
            let x = if cfg {
                Tensor::cat(vec![x.clone(), x], 0)
            } else {
                x
            };
            let v = self.velocity(x0_rows.clone(), x, tau, rows, &cond);
            if cfg {
                guided_rows(
                    v.clone().narrow(0, 0, n),
                    v.narrow(0, n, n),
                    weights.clone(),
                )
            } else {
                v
            }
        };
        let latents = sampler.sample(noise, velocity);
        // The autoencoder runs rollout by rollout: on the CPU, decoding 8 rollouts' latents in
        // one batch took 1.7× as long as decoding them one by one (the activations outgrow the
        // caches), while the DiT above gains from the batch.
        let mut chunked: Vec<Vec<Frame>> = Vec::with_capacity(n);
        let mut next = Vec::with_capacity(n);
        for i in 0..n {
            let z = latents.clone().narrow(0, i, 1).reshape([lat, c, lh, lw]);
            let frames = tensor_to_frames(self.autoencoder.decode_frames(z.clone()))?;
            match self.config.context {
                ContextSource::Frame => {
                    let last = frames
                        .last()
                        .ok_or_else(|| WmError::Internal("a chunk decoded to no frame".into()))?;
                    next.extend(self.encode_latents(&[last])?);
                }
                ContextSource::Latent => next.push(
                    z.narrow(0, lat - 1, 1)
                        .into_data()
                        .try_into_vec_as::<f32>()
                        .map_err(|e| WmError::Internal(format!("{e:?}")))?,
                ),
            }
            chunked.push(frames);
        }
        for (r, z) in group.iter_mut().zip(next) {
            r.latent = z;
            r.done += 1;
        }
        Ok(chunked)
    }

    /// The DiT's velocity for a chunk's noisy latent frames `x` following the clean frame `x0`.
    fn velocity(
        &self,
        x0: Tensor<5>,
        x: Tensor<5>,
        tau: f64,
        rows: usize,
        cond: &DitCondition,
    ) -> Tensor<5> {
        let lat = self.latent_frames();
        let input = Tensor::cat(vec![x0, x], 1);
        let times = frame_times_from(
            &vec![1.0 - self.config.context_noise; rows],
            &vec![tau; rows],
            lat,
            self.device(),
        );
        self.dit_forward(input, times, cond).narrow(1, 1, lat)
    }

    /// Latent frames a chunk generates: `horizon / T` for the autoencoder's temporal factor `T`.
    pub fn latent_frames(&self) -> usize {
        self.config.horizon / self.autoencoder.temporal_factor()
    }

    /// `(C, h, w)` of one frame's latent.
    pub fn latent_shape(&self) -> (usize, usize, usize) {
        self.autoencoder
            .config
            .latent_shape(self.config.height, self.config.width)
    }

    /// Runs rollouts to the end, batched together, calling `on_chunk(rollout, chunk, frames)` as
    /// each chunk is ready. Returns each rollout's generated frames (`chunks × horizon`; the
    /// observation is not repeated).
    pub fn rollout(
        &self,
        specs: Vec<RolloutSpec>,
        mut on_chunk: impl FnMut(usize, usize, &[Frame]),
    ) -> Result<Vec<Vec<Frame>>, WmError> {
        let mut rollouts = specs
            .into_iter()
            .map(|s| self.start(s))
            .collect::<Result<Vec<_>, _>>()?;
        let mut videos: Vec<Vec<Frame>> = vec![Vec::new(); rollouts.len()];
        loop {
            let mut active: Vec<(usize, &mut Rollout)> = rollouts
                .iter_mut()
                .enumerate()
                .filter(|(_, r)| !r.is_done())
                .collect();
            if active.is_empty() {
                break;
            }
            let ids: Vec<(usize, usize)> = active.iter().map(|(i, r)| (*i, r.done)).collect();
            let mut refs: Vec<&mut Rollout> = active.iter_mut().map(|(_, r)| &mut **r).collect();
            let frames = self.step(&mut refs)?;
            for ((i, chunk), f) in ids.into_iter().zip(frames) {
                on_chunk(i, chunk, &f);
                videos[i].extend(f);
            }
        }
        Ok(videos)
    }
}

/// Per-latent-frame times `[rows, 1 + frames]` for one τ per row: the conditioning frame is clean
/// (τ = 1).
pub fn frame_times(tau: &[f64], frames: usize, device: &burn::tensor::Device) -> Tensor<2> {
    frame_times_from(&vec![1.0; tau.len()], tau, frames, device)
}

/// [`frame_times`] with the conditioning frame at its own time per row (below 1 when it was
/// noised: context noise augmentation).
pub fn frame_times_from(
    context_tau: &[f64],
    tau: &[f64],
    frames: usize,
    device: &burn::tensor::Device,
) -> Tensor<2> {
    let mut t = Vec::with_capacity(tau.len() * (frames + 1));
    for (&c, &x) in context_tau.iter().zip(tau) {
        t.push(c as f32);
        t.extend(std::iter::repeat_n(x as f32, frames));
    }
    Tensor::from_data(TensorData::new(t, [tau.len(), frames + 1]), device)
}
