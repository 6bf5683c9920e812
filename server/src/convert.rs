//! Protobuf ↔ domain conversions, with every check a request must pass before any work is done.
//! Each failure is an [`Invalid`] naming the field and what was expected; the service answers it as
//! INVALID_ARGUMENT. Pure functions of the request and the model's info, so they are tested (and
//! fuzzed) without a network or a model.

use std::io::Cursor;

use image::{ImageFormat, ImageReader};
use wmunit_proto::v1 as pb;
use wmunit_video::Frame;

use crate::engine::{
    ChunkSpec, CondMode, EmbodimentInfo, EncodeSpec, Encoding, EngineInfo, RolloutSpec, SceneSpec,
    SessionSpec,
};
use crate::scheduler::SchedulerConfig;

/// A request field that is wrong, and what it should have been.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: expected {expected}")]
pub struct Invalid {
    pub field: String,
    pub expected: String,
}

impl Invalid {
    pub fn new(field: impl Into<String>, expected: impl Into<String>) -> Invalid {
        Invalid {
            field: field.into(),
            expected: expected.into(),
        }
    }
}

impl From<Invalid> for tonic::Status {
    fn from(e: Invalid) -> tonic::Status {
        tonic::Status::invalid_argument(e.to_string())
    }
}

/// Request limits beyond the checkpoint's own.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Chunks per rollout (at most the checkpoint's `max_chunks`).
    pub max_chunks: usize,
    /// Sampler steps per chunk.
    pub max_steps: usize,
    /// Largest classifier-free guidance scale.
    pub max_guidance: f32,
}

impl Default for Limits {
    fn default() -> Limits {
        Limits {
            max_chunks: 64,
            max_steps: 256,
            max_guidance: 50.0,
        }
    }
}

pub fn cond_mode_to_pb(m: CondMode) -> pb::CondMode {
    match m {
        CondMode::Unit => pb::CondMode::Unit,
        CondMode::Raw => pb::CondMode::Raw,
        CondMode::ActionTokenizer => pb::CondMode::ActionTokenizer,
    }
}

/// The engine's mode for a wire mode (`None` for UNSPECIFIED).
pub fn cond_mode_from_pb(m: pb::CondMode) -> Option<CondMode> {
    match m {
        pb::CondMode::Unspecified => None,
        pb::CondMode::Unit => Some(CondMode::Unit),
        pb::CondMode::Raw => Some(CondMode::Raw),
        pb::CondMode::ActionTokenizer => Some(CondMode::ActionTokenizer),
    }
}

fn to_u32(v: usize) -> u32 {
    u32::try_from(v).unwrap_or(u32::MAX)
}

/// The `ModelInfo` answer.
pub fn model_info(
    info: &EngineInfo,
    limits: &Limits,
    scheduler: &SchedulerConfig,
    max_message_bytes: usize,
) -> pb::ModelInfo {
    pb::ModelInfo {
        height: to_u32(info.height),
        width: to_u32(info.width),
        fps: info.fps,
        horizon: to_u32(info.horizon),
        frames_per_chunk: to_u32(info.frames_per_chunk),
        cond_mode: cond_mode_to_pb(info.cond_mode) as i32,
        cond_modes: vec![cond_mode_to_pb(info.cond_mode) as i32],
        embodiments: info
            .embodiments
            .iter()
            .map(|e| pb::EmbodimentInfo {
                name: e.name.clone(),
                id: e.id,
                state_dim: to_u32(e.state_dim),
                action_dim: to_u32(e.action_dim),
                state_names: e.state_names.clone(),
                action_names: e.action_names.clone(),
            })
            .collect(),
        default_steps: to_u32(info.default_steps),
        default_chunks: to_u32(info.default_chunks),
        max_chunks: to_u32(limits.max_chunks),
        max_steps: to_u32(limits.max_steps),
        unit_queries: to_u32(info.unit_queries),
        unit_dim: to_u32(info.unit_dim),
        code_levels: to_u32(info.code_levels),
        backend: info.backend.clone(),
        device: info.device.clone(),
        max_batch: to_u32(scheduler.max_batch.max(1)),
        max_queue: to_u32(scheduler.max_queue),
        max_message_bytes: max_message_bytes as u64,
        max_sessions: to_u32(scheduler.max_sessions),
        max_session_chunks: to_u32(scheduler.max_session_chunks),
        session_idle_timeout_s: scheduler.session_idle.as_secs_f64(),
    }
}

/// Decodes the observation and checks its size against the model's.
pub fn decode_image(image: Option<&pb::Image>, info: &EngineInfo) -> Result<Frame, Invalid> {
    let (w, h) = (info.width, info.height);
    let field = "observation";
    let Some(image) = image.and_then(|i| i.data.as_ref()) else {
        return Err(Invalid::new(
            field,
            format!("an image: `encoded` PNG/JPEG bytes or `raw` RGB8 of {w}x{h}"),
        ));
    };
    match image {
        pb::image::Data::Raw(raw) => {
            if raw.width as usize != w || raw.height as usize != h {
                return Err(Invalid::new(
                    "observation.raw",
                    format!(
                        "width x height = {w}x{h} (the model's frame size), got {}x{}",
                        raw.width, raw.height
                    ),
                ));
            }
            let want = w * h * 3;
            if raw.rgb8.len() != want {
                return Err(Invalid::new(
                    "observation.raw.rgb8",
                    format!("{w}*{h}*3 = {want} bytes, got {}", raw.rgb8.len()),
                ));
            }
            Frame::from_raw(raw.width, raw.height, raw.rgb8.clone()).ok_or_else(|| {
                Invalid::new("observation.raw.rgb8", format!("{want} bytes of RGB8"))
            })
        }
        pb::image::Data::Encoded(bytes) => {
            let field = "observation.encoded";
            let reader = || {
                let mut r = ImageReader::new(Cursor::new(bytes.as_slice()))
                    .with_guessed_format()
                    .map_err(|e| Invalid::new(field, format!("PNG or JPEG bytes ({e})")))?;
                match r.format() {
                    Some(ImageFormat::Png | ImageFormat::Jpeg) => {}
                    Some(other) => {
                        return Err(Invalid::new(
                            field,
                            format!("PNG or JPEG bytes, got {other:?}"),
                        ));
                    }
                    None => {
                        return Err(Invalid::new(
                            field,
                            format!(
                                "PNG or JPEG bytes, got {} bytes of an unknown format",
                                bytes.len()
                            ),
                        ));
                    }
                }
                // Reading the header allocates nothing; decoding happens only at the model's size,
                // so this bounds the memory any image can take.
                let mut limits = image::Limits::default();
                limits.max_alloc = Some((w * h * 16) as u64 + (1 << 20));
                r.limits(limits);
                Ok(r)
            };
            // The header first: a wrong size is refused before anything is decoded.
            let (iw, ih) = reader()?
                .into_dimensions()
                .map_err(|e| Invalid::new(field, format!("a decodable PNG or JPEG ({e})")))?;
            if iw as usize != w || ih as usize != h {
                return Err(Invalid::new(
                    field,
                    format!("a {w}x{h} image (the model's frame size), got {iw}x{ih}"),
                ));
            }
            let img = reader()?
                .decode()
                .map_err(|e| Invalid::new(field, format!("a decodable PNG or JPEG ({e})")))?;
            Ok(img.to_rgb8())
        }
    }
}

fn embodiment<'a>(
    info: &'a EngineInfo,
    field: &str,
    name: Option<&str>,
    id: Option<u32>,
) -> Result<&'a EmbodimentInfo, Invalid> {
    let known = || {
        info.embodiments
            .iter()
            .map(|e| format!("`{}` (id {})", e.name, e.id))
            .collect::<Vec<_>>()
            .join(", ")
    };
    match (name, id) {
        (None, None) => Err(Invalid::new(
            field,
            format!("an embodiment name or id, one of {}", known()),
        )),
        _ => info.embodiment(name, id).ok_or_else(|| {
            let got = name.map_or_else(|| format!("id {}", id.unwrap_or(0)), |n| format!("`{n}`"));
            Invalid::new(field, format!("one of {}, got {got}", known()))
        }),
    }
}

fn finite(field: &str, v: &[f32]) -> Result<(), Invalid> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(Invalid::new(
            format!("{field}[{i}]"),
            format!("a finite number, got {}", v[i]),
        )),
        None => Ok(()),
    }
}

/// The state: `state_dim` values, or `chunks * state_dim` (the state at each chunk's start) when
/// `chunks` is given.
fn state(e: &EmbodimentInfo, state: &[f32], chunks: Option<usize>) -> Result<Vec<f32>, Invalid> {
    let ok = state.len() == e.state_dim
        || chunks.is_some_and(|k| k > 1 && state.len() == k * e.state_dim);
    if !ok {
        let per_chunk = chunks.filter(|&k| k > 1).map_or(String::new(), |k| {
            format!(" (or {k} x {} for per-chunk states)", e.state_dim)
        });
        return Err(Invalid::new(
            "state",
            format!(
                "{} values{per_chunk} (state_dim of `{}`), got {}",
                e.state_dim,
                e.name,
                state.len()
            ),
        ));
    }
    finite("state", state)?;
    Ok(state.to_vec())
}

/// Checks `t` has exactly `want` as its shape and as many values.
fn tensor(
    field: &str,
    t: Option<&pb::FloatTensor>,
    names: &str,
    want: &[usize],
) -> Result<Vec<f32>, Invalid> {
    let want_text = format!("{names} = {want:?}");
    let Some(t) = t else {
        return Err(Invalid::new(
            field,
            format!("a float32 tensor of shape {want_text}"),
        ));
    };
    let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
    if shape != want {
        return Err(Invalid::new(
            format!("{field}.shape"),
            format!("{want_text}, got {shape:?}"),
        ));
    }
    let n: usize = want.iter().product();
    if t.data.len() != n {
        return Err(Invalid::new(
            format!("{field}.data"),
            format!(
                "{n} values (the product of shape {shape:?}), got {}",
                t.data.len()
            ),
        ));
    }
    finite(&format!("{field}.data"), &t.data)?;
    Ok(t.data.clone())
}

/// The sampler and wire options a rollout and a session share; returns the frame encoding.
/// `prefix` goes before each field's name (`open.` for a session's opening message).
fn options(
    prefix: &str,
    steps: Option<u32>,
    guidance: Option<f32>,
    cond_mode: i32,
    frame_encoding: i32,
    info: &EngineInfo,
    limits: &Limits,
) -> Result<pb::FrameEncoding, Invalid> {
    if let Some(s) = steps
        && (s == 0 || s as usize > limits.max_steps)
    {
        return Err(Invalid::new(
            format!("{prefix}steps"),
            format!(
                "1 to {} (or absent for the default {}), got {s}",
                limits.max_steps, info.default_steps
            ),
        ));
    }
    if let Some(g) = guidance
        && !(g.is_finite() && (0.0..=limits.max_guidance).contains(&g))
    {
        return Err(Invalid::new(
            format!("{prefix}guidance"),
            format!(
                "a finite scale in [0, {}] (or absent for the default {}), got {g}",
                limits.max_guidance, info.default_guidance
            ),
        ));
    }
    let Ok(cond) = pb::CondMode::try_from(cond_mode) else {
        return Err(Invalid::new(
            format!("{prefix}cond_mode"),
            format!("a CondMode value, got {cond_mode}"),
        ));
    };
    if let Some(mode) = cond_mode_from_pb(cond)
        && mode != info.cond_mode
    {
        return Err(Invalid::new(
            format!("{prefix}cond_mode"),
            format!(
                "`{}` (the only mode of this checkpoint) or unspecified, got `{mode}`",
                info.cond_mode
            ),
        ));
    }
    match pb::FrameEncoding::try_from(frame_encoding) {
        Ok(pb::FrameEncoding::Unspecified) => Ok(pb::FrameEncoding::Png),
        Ok(e) => Ok(e),
        Err(_) => Err(Invalid::new(
            format!("{prefix}frame_encoding"),
            format!("PNG or RAW_RGB8, got {frame_encoding}"),
        )),
    }
}

/// Validates a rollout request against the model and the limits. Returns the engine's spec and the
/// frame encoding the client asked for.
pub fn rollout_spec(
    req: &pb::RolloutRequest,
    info: &EngineInfo,
    limits: &Limits,
) -> Result<(RolloutSpec, pb::FrameEncoding), Invalid> {
    let max_chunks = limits.max_chunks.min(info.max_chunks);
    let chunks = req.chunks as usize;
    if chunks == 0 || chunks > max_chunks {
        return Err(Invalid::new(
            "chunks",
            format!("1 to {max_chunks}, got {chunks}"),
        ));
    }
    let encoding = options(
        "",
        req.steps,
        req.guidance,
        req.cond_mode,
        req.frame_encoding,
        info,
        limits,
    )?;
    let (name, id) = match &req.embodiment {
        Some(pb::rollout_request::Embodiment::EmbodimentName(n)) => (Some(n.as_str()), None),
        Some(pb::rollout_request::Embodiment::EmbodimentId(i)) => (None, Some(*i)),
        None => (None, None),
    };
    let e = embodiment(info, "embodiment", name, id)?;
    let state = state(e, &req.state, Some(chunks))?;
    let actions = tensor(
        "actions",
        req.actions.as_ref(),
        "[chunks, horizon, action_dim]",
        &[chunks, info.horizon, e.action_dim],
    )?;
    let scene = match &req.scene {
        Some(body) => Some(scene_spec(body, info, chunks)?),
        None => None,
    };
    let observation = decode_image(req.observation.as_ref(), info)?;
    Ok((
        RolloutSpec {
            observation,
            embodiment: e.name.clone(),
            state,
            actions,
            chunks,
            steps: req.steps.map(|s| s as usize),
            guidance: req.guidance,
            seed: req.seed,
            scene,
        },
        encoding,
    ))
}

/// Validates a rollout's scene body; fields are named `scene.<field>`.
fn scene_spec(
    body: &pb::SceneBody,
    info: &EngineInfo,
    chunks: usize,
) -> Result<SceneSpec, Invalid> {
    let (name, id) = match &body.embodiment {
        Some(pb::scene_body::Embodiment::EmbodimentName(n)) => (Some(n.as_str()), None),
        Some(pb::scene_body::Embodiment::EmbodimentId(i)) => (None, Some(*i)),
        None => (None, None),
    };
    let e = embodiment(info, "scene.embodiment", name, id)?;
    let state = state(e, &body.state, Some(chunks)).map_err(|err| Invalid {
        field: format!("scene.{}", err.field),
        ..err
    })?;
    Ok(SceneSpec {
        embodiment: e.name.clone(),
        state,
    })
}

/// Validates an Interact session's opening message. Returns the engine's spec and the frame
/// encoding; fields are named `open.<field>`.
pub fn session_spec(
    open: &pb::SessionOpen,
    info: &EngineInfo,
    limits: &Limits,
) -> Result<(SessionSpec, pb::FrameEncoding), Invalid> {
    let encoding = options(
        "open.",
        open.steps,
        open.guidance,
        open.cond_mode,
        open.frame_encoding,
        info,
        limits,
    )?;
    let (name, id) = match &open.embodiment {
        Some(pb::session_open::Embodiment::EmbodimentName(n)) => (Some(n.as_str()), None),
        Some(pb::session_open::Embodiment::EmbodimentId(i)) => (None, Some(*i)),
        None => (None, None),
    };
    let e = embodiment(info, "open.embodiment", name, id)?;
    let state = state(e, &open.state, None).map_err(|err| Invalid {
        field: format!("open.{}", err.field),
        ..err
    })?;
    let observation = decode_image(open.observation.as_ref(), info).map_err(|err| Invalid {
        field: format!("open.{}", err.field),
        ..err
    })?;
    Ok((
        SessionSpec {
            observation,
            embodiment: e.name.clone(),
            state,
            steps: open.steps.map(|s| s as usize),
            guidance: open.guidance,
            seed: open.seed,
        },
        encoding,
    ))
}

/// Validates a session's next chunk for embodiment `embodiment` (the session's, by name);
/// fields are named `chunk.<field>`.
pub fn chunk_spec(
    chunk: &pb::ActionChunk,
    info: &EngineInfo,
    embodiment: &str,
) -> Result<ChunkSpec, Invalid> {
    let e = info.embodiment(Some(embodiment), None).ok_or_else(|| {
        Invalid::new(
            "embodiment",
            format!("one of the model's, got `{embodiment}`"),
        )
    })?;
    let actions = tensor(
        "chunk.actions",
        chunk.actions.as_ref(),
        "[horizon, action_dim]",
        &[info.horizon, e.action_dim],
    )?;
    let state = if chunk.state.is_empty() {
        None
    } else {
        Some(state(e, &chunk.state, None).map_err(|err| Invalid {
            // A wrong length (not a bad value) also has the option of sending none.
            expected: if err.field == "state" {
                format!("{} (or none, to derive it)", err.expected)
            } else {
                err.expected
            },
            field: format!("chunk.{}", err.field),
        })?)
    };
    Ok(ChunkSpec { state, actions })
}

/// Validates an action-encoding request.
pub fn encode_spec(
    req: &pb::EncodeActionsRequest,
    info: &EngineInfo,
) -> Result<EncodeSpec, Invalid> {
    let (name, id) = match &req.embodiment {
        Some(pb::encode_actions_request::Embodiment::EmbodimentName(n)) => (Some(n.as_str()), None),
        Some(pb::encode_actions_request::Embodiment::EmbodimentId(i)) => (None, Some(*i)),
        None => (None, None),
    };
    let e = embodiment(info, "embodiment", name, id)?;
    let state = state(e, &req.state, None)?;
    let actions = tensor(
        "actions",
        req.actions.as_ref(),
        "[horizon, action_dim]",
        &[info.horizon, e.action_dim],
    )?;
    Ok(EncodeSpec {
        embodiment: e.name.clone(),
        state,
        actions,
    })
}

pub fn encoding_to_pb(e: Encoding) -> pb::EncodeActionsResponse {
    pb::EncodeActionsResponse {
        features: Some(pb::FloatTensor {
            shape: vec![to_u32(e.queries), to_u32(e.dim)],
            data: e.features,
        }),
        indices: Some(pb::UIntTensor {
            shape: vec![to_u32(e.queries), to_u32(e.levels)],
            data: e.indices,
        }),
    }
}

/// Encodes generated frames for the wire.
pub fn encode_frames(
    frames: &[Frame],
    encoding: pb::FrameEncoding,
) -> Result<Vec<Vec<u8>>, String> {
    frames
        .iter()
        .map(|f| match encoding {
            pb::FrameEncoding::RawRgb8 => Ok(f.as_raw().clone()),
            pb::FrameEncoding::Png | pb::FrameEncoding::Unspecified => {
                let mut out = Vec::with_capacity(f.as_raw().len() / 2 + 64);
                f.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
                    .map_err(|e| format!("PNG encoding failed: {e}"))?;
                Ok(out)
            }
        })
        .collect()
}

/// Decodes streamed frames (the client side of [`encode_frames`]).
pub fn decode_frames(chunk: &pb::RolloutChunk) -> Result<Vec<Frame>, String> {
    let encoding = pb::FrameEncoding::try_from(chunk.encoding).map_err(|_| {
        format!(
            "chunk {}: unknown frame encoding {}",
            chunk.index, chunk.encoding
        )
    })?;
    chunk
        .frames
        .iter()
        .enumerate()
        .map(|(i, bytes)| match encoding {
            pb::FrameEncoding::RawRgb8 => Frame::from_raw(chunk.width, chunk.height, bytes.clone())
                .ok_or_else(|| {
                    format!(
                        "chunk {} frame {i}: {} bytes is not {}x{} RGB8",
                        chunk.index,
                        bytes.len(),
                        chunk.width,
                        chunk.height
                    )
                }),
            _ => image::load_from_memory_with_format(bytes, ImageFormat::Png)
                .map(|img| img.to_rgb8())
                .map_err(|e| format!("chunk {} frame {i}: bad PNG: {e}", chunk.index)),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fake::fake_info;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let mut out = Vec::new();
        Frame::from_pixel(w, h, image::Rgb([10, 20, 30]))
            .write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
            .unwrap();
        out
    }

    pub(crate) fn valid(info: &EngineInfo) -> pb::RolloutRequest {
        let e = &info.embodiments[0];
        pb::RolloutRequest {
            observation: Some(pb::Image {
                data: Some(pb::image::Data::Encoded(png(
                    info.width as u32,
                    info.height as u32,
                ))),
            }),
            embodiment: Some(pb::rollout_request::Embodiment::EmbodimentName(
                e.name.clone(),
            )),
            state: vec![0.5; e.state_dim],
            actions: Some(pb::FloatTensor {
                shape: vec![2, info.horizon as u32, e.action_dim as u32],
                data: vec![0.1; 2 * info.horizon * e.action_dim],
            }),
            chunks: 2,
            steps: Some(2),
            guidance: None,
            seed: 7,
            cond_mode: 0,
            frame_encoding: 0,
            scene: None,
        }
    }

    fn field_of(req: &pb::RolloutRequest) -> String {
        rollout_spec(req, &fake_info(), &Limits::default())
            .err()
            .map(|e| e.field)
            .unwrap_or_default()
    }

    #[test]
    fn valid_request_passes() {
        let info = fake_info();
        let (spec, enc) = rollout_spec(&valid(&info), &info, &Limits::default()).unwrap();
        assert_eq!(enc, pb::FrameEncoding::Png);
        assert_eq!(spec.chunks, 2);
        assert_eq!(
            spec.observation.dimensions(),
            (info.width as u32, info.height as u32)
        );
        assert_eq!(spec.embodiment, info.embodiments[0].name);
    }

    /// A cross-embodiment request's scene body reaches the engine, by name or id, with one
    /// state or one per chunk; its bad fields are named under `scene.`.
    #[test]
    fn a_scene_body_is_validated_and_passed_on() {
        let info = fake_info();
        let other = &info.embodiments[1];
        let with = |embodiment, state: Vec<f32>| {
            let mut r = valid(&info);
            r.scene = Some(pb::SceneBody { embodiment, state });
            r
        };
        let by_id = Some(pb::scene_body::Embodiment::EmbodimentId(other.id));
        for state in [vec![0.2; other.state_dim], vec![0.2; 2 * other.state_dim]] {
            let (spec, _) = rollout_spec(
                &with(by_id.clone(), state.clone()),
                &info,
                &Limits::default(),
            )
            .unwrap();
            assert_eq!(
                spec.scene,
                Some(SceneSpec {
                    embodiment: other.name.clone(),
                    state
                })
            );
        }
        assert_eq!(
            rollout_spec(&valid(&info), &info, &Limits::default())
                .unwrap()
                .0
                .scene,
            None
        );
        let name = |n: &str| Some(pb::scene_body::Embodiment::EmbodimentName(n.into()));
        assert_eq!(
            field_of(&with(name("robot"), vec![0.2; 3])),
            "scene.embodiment"
        );
        assert_eq!(field_of(&with(None, vec![0.2; 3])), "scene.embodiment");
        let n = other.state_dim;
        assert_eq!(
            field_of(&with(by_id.clone(), vec![0.2; n + 1])),
            "scene.state"
        );
        let mut bad = vec![0.2; n];
        bad[1] = f32::NAN;
        assert_eq!(field_of(&with(by_id, bad)), "scene.state[1]");
    }

    #[test]
    fn each_bad_field_is_named() {
        let info = fake_info();
        let mut r = valid(&info);
        r.chunks = 0;
        assert_eq!(field_of(&r), "chunks");
        r.chunks = 1000;
        assert_eq!(field_of(&r), "chunks");
        let mut r = valid(&info);
        r.steps = Some(0);
        assert_eq!(field_of(&r), "steps");
        let mut r = valid(&info);
        r.guidance = Some(f32::NAN);
        assert_eq!(field_of(&r), "guidance");
        let mut r = valid(&info);
        r.cond_mode = pb::CondMode::Raw as i32;
        assert_eq!(field_of(&r), "cond_mode");
        r.cond_mode = 99;
        assert_eq!(field_of(&r), "cond_mode");
        let mut r = valid(&info);
        r.frame_encoding = 42;
        assert_eq!(field_of(&r), "frame_encoding");
        let mut r = valid(&info);
        r.embodiment = Some(pb::rollout_request::Embodiment::EmbodimentName(
            "robot".into(),
        ));
        assert_eq!(field_of(&r), "embodiment");
        r.embodiment = Some(pb::rollout_request::Embodiment::EmbodimentId(999));
        assert_eq!(field_of(&r), "embodiment");
        r.embodiment = None;
        assert_eq!(field_of(&r), "embodiment");
        let mut r = valid(&info);
        r.state.pop();
        assert_eq!(field_of(&r), "state");
        let mut r = valid(&info);
        r.state[0] = f32::INFINITY;
        assert_eq!(field_of(&r), "state[0]");
        let mut r = valid(&info);
        r.actions.as_mut().unwrap().shape[2] += 1;
        assert_eq!(field_of(&r), "actions.shape");
        let mut r = valid(&info);
        r.actions.as_mut().unwrap().data.pop();
        assert_eq!(field_of(&r), "actions.data");
        let mut r = valid(&info);
        r.actions.as_mut().unwrap().data[3] = f32::NAN;
        assert_eq!(field_of(&r), "actions.data[3]");
        let mut r = valid(&info);
        r.actions = None;
        assert_eq!(field_of(&r), "actions");
        let mut r = valid(&info);
        r.observation = None;
        assert_eq!(field_of(&r), "observation");
        let mut r = valid(&info);
        r.observation = Some(pb::Image {
            data: Some(pb::image::Data::Encoded(b"not an image at all".to_vec())),
        });
        assert_eq!(field_of(&r), "observation.encoded");
        let mut r = valid(&info);
        r.observation = Some(pb::Image {
            data: Some(pb::image::Data::Encoded(png(
                info.width as u32 + 1,
                info.height as u32,
            ))),
        });
        assert_eq!(field_of(&r), "observation.encoded");
        let mut r = valid(&info);
        r.observation = Some(pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage {
                height: info.height as u32,
                width: info.width as u32,
                rgb8: vec![0; 5],
            })),
        });
        assert_eq!(field_of(&r), "observation.raw.rgb8");
    }

    #[test]
    fn truncated_png_is_invalid_not_a_panic() {
        let info = fake_info();
        let full = png(info.width as u32, info.height as u32);
        // (A PNG cut inside its final IEND chunk still decodes: the image data is complete.)
        for cut in [8, 16, 33, full.len() / 2] {
            let mut r = valid(&info);
            r.observation = Some(pb::Image {
                data: Some(pb::image::Data::Encoded(full[..cut].to_vec())),
            });
            assert_eq!(field_of(&r), "observation.encoded", "cut at {cut}");
        }
    }

    #[test]
    fn frames_round_trip() {
        let f = Frame::from_fn(5, 3, |x, y| image::Rgb([x as u8, y as u8, 7]));
        for enc in [pb::FrameEncoding::Png, pb::FrameEncoding::RawRgb8] {
            let chunk = pb::RolloutChunk {
                frames: encode_frames(std::slice::from_ref(&f), enc).unwrap(),
                encoding: enc as i32,
                width: 5,
                height: 3,
                ..Default::default()
            };
            assert_eq!(decode_frames(&chunk).unwrap(), vec![f.clone()]);
        }
    }
}
