//! The `wmunit.v1.WorldModel` handlers: validate and convert (`convert.rs`), hand the work to the
//! scheduler, and stream its chunks back encoded.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};
use tokio_stream::Stream;
use tonic::metadata::MetadataMap;
use tonic::{Request, Response, Status, Streaming};
use tracing::{debug, warn};
use wmunit_proto::v1 as pb;
use wmunit_proto::v1::world_model_server::WorldModel;

use crate::convert::{self, Limits};
use crate::engine::EngineInfo;
use crate::metrics::Metrics;
use crate::scheduler::{
    ChunkOut, ChunkResult, Job, Scheduler, SessionInput, SessionJob, SubmitError, stream_channel,
};

pub struct WorldModelService {
    pub(crate) info: Arc<EngineInfo>,
    pub(crate) limits: Limits,
    pub(crate) model_info: pb::ModelInfo,
    pub(crate) scheduler: Scheduler,
    pub(crate) metrics: Arc<Metrics>,
    pub(crate) stream_buffer: usize,
    pub(crate) next_id: AtomicU64,
    /// How long a session may wait for a message, also for its opening one.
    pub(crate) session_idle: Duration,
}

/// The deadline a client sent in its `grpc-timeout` header, if any.
pub fn grpc_deadline(metadata: &MetadataMap, now: Instant) -> Option<Instant> {
    let text = metadata.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = text.split_at(text.len().checked_sub(1)?);
    let n: u64 = digits.parse().ok()?;
    let d = match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    };
    now.checked_add(d)
}

/// A generated chunk as it goes on the wire: its encoded frames, size and timing.
struct Encoded {
    frames: Vec<Vec<u8>>,
    width: u32,
    height: u32,
    timing: pb::ChunkTiming,
}

/// Encodes `chunk`'s frames; the timing counts from `chunk.requested` (the rollout's request, or
/// the session's chunk message) to now.
fn encode_chunk(chunk: &ChunkOut, encoding: pb::FrameEncoding) -> Result<Encoded, Status> {
    let t = Instant::now();
    let frames = convert::encode_frames(&chunk.frames, encoding).map_err(Status::internal)?;
    let encode_ms = t.elapsed().as_secs_f64() * 1e3;
    let (width, height) = chunk.frames.first().map_or((0, 0), |f| f.dimensions());
    Ok(Encoded {
        frames,
        width,
        height,
        timing: pb::ChunkTiming {
            since_request_ms: chunk.requested.elapsed().as_secs_f64() * 1e3,
            queue_ms: chunk.queue_ms,
            compute_ms: chunk.compute_ms,
            encode_ms,
            batch_size: u32::try_from(chunk.batch_size).unwrap_or(u32::MAX),
        },
    })
}

/// The stream of one rollout: encodes each chunk, records latencies, and turns an early end of
/// the channel into an error (a stream never ends short with OK).
pub struct RolloutStream {
    rx: mpsc::Receiver<ChunkResult>,
    encoding: pb::FrameEncoding,
    metrics: Arc<Metrics>,
    sent: usize,
    total: usize,
    finished: bool,
}

impl Stream for RolloutStream {
    type Item = Result<pb::RolloutChunk, Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        if self.finished {
            return Poll::Ready(None);
        }
        match self.rx.poll_recv(cx) {
            Poll::Pending => Poll::Pending,
            Poll::Ready(Some(Ok(chunk))) => {
                let e = match encode_chunk(&chunk, self.encoding) {
                    Ok(e) => e,
                    Err(status) => {
                        self.finished = true;
                        return Poll::Ready(Some(Err(status)));
                    }
                };
                let since_request_ms = e.timing.since_request_ms;
                if self.sent == 0 {
                    self.metrics.first_chunk(since_request_ms);
                }
                self.sent += 1;
                if self.sent == self.total {
                    self.metrics.rollout_done(since_request_ms);
                    self.finished = true;
                }
                Poll::Ready(Some(Ok(pb::RolloutChunk {
                    index: u32::try_from(chunk.index).unwrap_or(u32::MAX),
                    chunks_total: u32::try_from(chunk.chunks_total).unwrap_or(u32::MAX),
                    frames: e.frames,
                    encoding: self.encoding as i32,
                    height: e.height,
                    width: e.width,
                    timing: Some(e.timing),
                })))
            }
            Poll::Ready(Some(Err(status))) => {
                self.finished = true;
                Poll::Ready(Some(Err(status)))
            }
            Poll::Ready(None) => {
                self.finished = true;
                if self.sent < self.total {
                    Poll::Ready(Some(Err(Status::internal(format!(
                        "the rollout ended after {} of {} chunks",
                        self.sent, self.total
                    )))))
                } else {
                    Poll::Ready(None)
                }
            }
        }
    }
}

/// The reply stream of one Interact session: encodes each chunk as it comes. It ends with OK only
/// after the client closed its request stream and the scheduler sent every chunk (the scheduler
/// then drops its end); any other early end is an error. Dropping it (the call ended) stops the
/// session's reader task.
pub struct SessionStream {
    rx: mpsc::Receiver<ChunkResult>,
    encoding: pb::FrameEncoding,
    metrics: Arc<Metrics>,
    input_closed: Arc<std::sync::atomic::AtomicBool>,
    finished: bool,
    _stop_reader: oneshot::Sender<()>,
}

impl Stream for SessionStream {
    type Item = Result<pb::InteractResponse, Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        if self.finished {
            return Poll::Ready(None);
        }
        match self.rx.poll_recv(cx) {
            Poll::Pending => Poll::Pending,
            Poll::Ready(Some(Ok(chunk))) => {
                let e = match encode_chunk(&chunk, self.encoding) {
                    Ok(e) => e,
                    Err(status) => {
                        self.finished = true;
                        return Poll::Ready(Some(Err(status)));
                    }
                };
                self.metrics.session_chunk(e.timing.since_request_ms);
                Poll::Ready(Some(Ok(pb::InteractResponse {
                    index: u32::try_from(chunk.index).unwrap_or(u32::MAX),
                    frames: e.frames,
                    encoding: self.encoding as i32,
                    height: e.height,
                    width: e.width,
                    timing: Some(e.timing),
                })))
            }
            Poll::Ready(Some(Err(status))) => {
                self.finished = true;
                Poll::Ready(Some(Err(status)))
            }
            Poll::Ready(None) => {
                self.finished = true;
                if self.input_closed.load(Ordering::Acquire) {
                    Poll::Ready(None)
                } else {
                    Poll::Ready(Some(Err(Status::internal(
                        "the session ended before the client closed it",
                    ))))
                }
            }
        }
    }
}

/// Reads a session's messages after the opening one and hands each, validated, to the scheduler,
/// until the client closes its stream, a message is bad, or the call ends (`stop`).
async fn read_session(
    mut inbound: Streaming<pb::InteractRequest>,
    id: u64,
    embodiment: String,
    info: Arc<EngineInfo>,
    scheduler: Scheduler,
    input_closed: Arc<std::sync::atomic::AtomicBool>,
    mut stop: oneshot::Receiver<()>,
) {
    let mut index = 1usize;
    loop {
        let message = tokio::select! {
            m = inbound.message() => m,
            _ = &mut stop => return,
        };
        let input = match message {
            Ok(Some(pb::InteractRequest {
                message: Some(pb::interact_request::Message::Chunk(chunk)),
            })) => match convert::chunk_spec(&chunk, &info, &embodiment) {
                Ok(chunk) => SessionInput::Chunk {
                    id,
                    index,
                    chunk,
                    received: Instant::now(),
                },
                Err(e) => SessionInput::Fail {
                    id,
                    status: Status::invalid_argument(format!("message {index}: {e}")),
                },
            },
            Ok(Some(pb::InteractRequest {
                message: Some(pb::interact_request::Message::Open(_)),
            })) => SessionInput::Fail {
                id,
                status: Status::invalid_argument(format!(
                    "message {index}: expected `chunk` (an ActionChunk): `open` only comes first"
                )),
            },
            Ok(Some(pb::InteractRequest { message: None })) => SessionInput::Fail {
                id,
                status: Status::invalid_argument(format!(
                    "message {index}: expected `chunk` (an ActionChunk), got an empty message"
                )),
            },
            Ok(None) => {
                input_closed.store(true, Ordering::Release);
                SessionInput::Close { id }
            }
            Err(status) => {
                debug!(session = id, %status, "the session's request stream broke");
                SessionInput::Broken {
                    id,
                    status: Status::new(
                        status.code(),
                        format!("message {index}: {}", status.message()),
                    ),
                }
            }
        };
        let last = !matches!(input, SessionInput::Chunk { .. });
        scheduler.session_input(input);
        if last {
            return;
        }
        index += 1;
    }
}

#[tonic::async_trait]
impl WorldModel for WorldModelService {
    type RolloutStream = RolloutStream;
    type InteractStream = SessionStream;

    async fn interact(
        &self,
        request: Request<Streaming<pb::InteractRequest>>,
    ) -> Result<Response<SessionStream>, Status> {
        let received = Instant::now();
        let deadline = grpc_deadline(request.metadata(), received);
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let mut inbound = request.into_inner();
        let invalid = |e: String| {
            self.metrics.count(&self.metrics.sessions_invalid);
            warn!(session = id, "invalid session opening: {e}");
            Status::invalid_argument(e)
        };
        let first = tokio::time::timeout(self.session_idle, inbound.message())
            .await
            .map_err(|_| {
                self.metrics.count(&self.metrics.sessions_timed_out);
                Status::deadline_exceeded(format!(
                    "message 0: no `open` came within {} s (the server's session idle timeout)",
                    self.session_idle.as_secs_f64()
                ))
            })?;
        let open = match first? {
            Some(pb::InteractRequest {
                message: Some(pb::interact_request::Message::Open(open)),
            }) => open,
            Some(_) => {
                return Err(invalid(
                    "message 0: expected `open` (a SessionOpen) as the session's first message"
                        .into(),
                ));
            }
            None => {
                return Err(invalid(
                    "message 0: expected `open` (a SessionOpen), got the end of the stream".into(),
                ));
            }
        };
        let (spec, encoding) = convert::session_spec(&open, &self.info, &self.limits)
            .map_err(|e| invalid(format!("message 0: {e}")))?;
        let embodiment = spec.embodiment.clone();
        let (tx, rx) = stream_channel(self.stream_buffer);
        let job = SessionJob {
            id,
            spec,
            received,
            deadline,
            tx,
        };
        if let Err(e) = self.scheduler.open_session(job) {
            if matches!(e, SubmitError::SessionsFull(_) | SubmitError::ShuttingDown) {
                self.metrics.count(&self.metrics.sessions_refused);
            }
            warn!(session = id, "session refused: {e}");
            return Err(e.into());
        }
        debug!(session = id, embodiment = %embodiment, "session accepted");
        let input_closed = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (stop_reader, stop) = oneshot::channel();
        tokio::spawn(read_session(
            inbound,
            id,
            embodiment,
            self.info.clone(),
            self.scheduler.clone(),
            input_closed.clone(),
            stop,
        ));
        Ok(Response::new(SessionStream {
            rx,
            encoding,
            metrics: self.metrics.clone(),
            input_closed,
            finished: false,
            _stop_reader: stop_reader,
        }))
    }

    async fn rollout(
        &self,
        request: Request<pb::RolloutRequest>,
    ) -> Result<Response<RolloutStream>, Status> {
        let received = Instant::now();
        let deadline = grpc_deadline(request.metadata(), received);
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        self.metrics.received();
        let req = request.into_inner();
        let (spec, encoding) = match convert::rollout_spec(&req, &self.info, &self.limits) {
            Ok(v) => v,
            Err(e) => {
                self.metrics.count(&self.metrics.rollouts_invalid);
                warn!(rollout = id, field = %e.field, expected = %e.expected, "invalid rollout request");
                return Err(e.into());
            }
        };
        let chunks = spec.chunks;
        debug!(
            rollout = id,
            embodiment = %spec.embodiment,
            chunks,
            steps = ?spec.steps,
            seed = spec.seed,
            deadline_ms = ?deadline.map(|d| d.saturating_duration_since(received).as_millis()),
            "rollout accepted"
        );
        let (tx, rx) = stream_channel(self.stream_buffer);
        let job = Job {
            id,
            spec,
            received,
            deadline,
            tx,
        };
        if let Err(e) = self.scheduler.submit(job) {
            if matches!(e, crate::scheduler::SubmitError::Busy(_)) {
                self.metrics.count(&self.metrics.rollouts_rejected_busy);
            }
            warn!(rollout = id, "rollout refused: {e}");
            return Err(e.into());
        }
        Ok(Response::new(RolloutStream {
            rx,
            encoding,
            metrics: self.metrics.clone(),
            sent: 0,
            total: chunks,
            finished: false,
        }))
    }

    async fn encode_actions(
        &self,
        request: Request<pb::EncodeActionsRequest>,
    ) -> Result<Response<pb::EncodeActionsResponse>, Status> {
        self.metrics.count(&self.metrics.encode_actions_requests);
        let spec = convert::encode_spec(request.get_ref(), &self.info).inspect_err(|e| {
            warn!(field = %e.field, expected = %e.expected, "invalid encode-actions request");
        })?;
        let encoding = self.scheduler.encode(spec).await?;
        Ok(Response::new(convert::encoding_to_pb(encoding)))
    }

    async fn get_model_info(
        &self,
        _request: Request<pb::GetModelInfoRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        self.metrics.count(&self.metrics.model_info_requests);
        Ok(Response::new(self.model_info.clone()))
    }

    async fn get_metrics(
        &self,
        _request: Request<pb::GetMetricsRequest>,
    ) -> Result<Response<pb::ServerMetrics>, Status> {
        Ok(Response::new(self.metrics.to_pb()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_grpc_timeout() {
        let now = Instant::now();
        let mut m = MetadataMap::new();
        assert_eq!(grpc_deadline(&m, now), None);
        m.insert("grpc-timeout", "250m".parse().unwrap());
        assert_eq!(
            grpc_deadline(&m, now),
            Some(now + Duration::from_millis(250))
        );
        m.insert("grpc-timeout", "3S".parse().unwrap());
        assert_eq!(grpc_deadline(&m, now), Some(now + Duration::from_secs(3)));
        m.insert("grpc-timeout", "x".parse().unwrap());
        assert_eq!(grpc_deadline(&m, now), None);
    }
}
