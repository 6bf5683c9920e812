//! The scheduler: one thread that owns the engine, admits queued rollouts into a running batch of
//! at most `max_batch`, and advances the whole batch one chunk per forward pass, sending each
//! rollout's chunk to its stream as soon as it exists.
//!
//! - The queue is bounded: [`Scheduler::submit`] refuses with [`SubmitError::Busy`] once
//!   `max_batch + max_queue` rollouts are waiting or running, instead of growing.
//! - Every stream has a small buffer. A rollout whose client does not read stays in its slot but
//!   is not stepped until the client catches up, so a slow client costs memory for at most
//!   `stream_buffer` chunks and never stalls the others. One more place is always kept free for
//!   the final error, so a stream never ends silently.
//! - Before every step, rollouts whose client went away (stream dropped) or whose deadline passed
//!   leave the batch: their slot is free within one chunk.
//! - Interactive sessions ([`Scheduler::open_session`]) are rollouts whose chunks arrive one at a
//!   time ([`Scheduler::session_input`]). They are capped apart from rollouts (`max_sessions`), sit
//!   outside the batch while they wait for their next chunk, and join the same batched steps as
//!   rollouts when they have one; a step takes the `max_batch` candidates that waited longest. A
//!   session that waits longer than `session_idle` for its next chunk is closed.
//! - Shutdown: [`Scheduler::begin_shutdown`] refuses new work and lets running and queued
//!   rollouts finish (sessions finish the chunks they were given, then end with UNAVAILABLE);
//!   [`Scheduler::cancel_all`] ends them with UNAVAILABLE.

use std::collections::VecDeque;
use std::panic::AssertUnwindSafe;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};
use tonic::Status;
use tracing::{debug, info, warn};
use wmunit_video::Frame;

use crate::engine::{
    ChunkSpec, EncodeSpec, Encoding, Engine, EngineError, RolloutSpec, RolloutState, SessionSpec,
};
use crate::metrics::Metrics;

/// One generated chunk on its way to the client.
#[derive(Debug, Clone)]
pub struct ChunkOut {
    pub index: usize,
    pub chunks_total: usize,
    pub frames: Vec<Frame>,
    /// Waiting before the rollout joined a batch.
    pub queue_ms: f64,
    /// The forward pass that made this chunk.
    pub compute_ms: f64,
    pub batch_size: usize,
    /// When the request for this chunk arrived: the rollout's request, or the session's
    /// chunk message.
    pub requested: Instant,
}

pub type ChunkResult = Result<ChunkOut, Status>;

/// A validated rollout waiting for a batch slot.
pub struct Job {
    pub id: u64,
    pub spec: RolloutSpec,
    pub received: Instant,
    pub deadline: Option<Instant>,
    /// Made by [`stream_channel`].
    pub tx: mpsc::Sender<ChunkResult>,
}

/// A validated session opening waiting to be admitted.
pub struct SessionJob {
    pub id: u64,
    pub spec: SessionSpec,
    pub received: Instant,
    /// The call's deadline (for the whole session).
    pub deadline: Option<Instant>,
    /// Made by [`stream_channel`].
    pub tx: mpsc::Sender<ChunkResult>,
}

/// What the client of session `id` did since it opened.
#[derive(Debug)]
pub enum SessionInput {
    /// Its next chunk, the request stream's message `index` (0 is the opening).
    Chunk {
        id: u64,
        index: usize,
        chunk: ChunkSpec,
        received: Instant,
    },
    /// It closed its request stream: end the session after the chunks it was given.
    Close { id: u64 },
    /// Its request stream broke: the client went away (its reply stream is gone too), or its
    /// message could not be read (then `status` says why, and ends the session).
    Broken { id: u64, status: Status },
    /// It sent a message that failed validation: end the session with `status`.
    Fail { id: u64, status: Status },
}

/// The channel of one rollout's chunks: `buffer` chunks plus the place kept for the final error.
pub fn stream_channel(buffer: usize) -> (mpsc::Sender<ChunkResult>, mpsc::Receiver<ChunkResult>) {
    mpsc::channel(buffer.max(1) + 1)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SubmitError {
    #[error("the server is busy: {0} rollouts are running or queued, the most it takes")]
    Busy(usize),
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("the server has {0} interactive sessions open, the most it takes")]
    SessionsFull(usize),
}

impl From<SubmitError> for Status {
    fn from(e: SubmitError) -> Status {
        match e {
            SubmitError::Busy(_) | SubmitError::SessionsFull(_) => {
                Status::resource_exhausted(format!("{e}; retry later"))
            }
            SubmitError::ShuttingDown => Status::unavailable(e.to_string()),
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub struct SchedulerConfig {
    pub max_batch: usize,
    pub max_queue: usize,
    pub stream_buffer: usize,
    /// Interactive sessions open at once.
    pub max_sessions: usize,
    /// Chunks one session may generate.
    pub max_session_chunks: usize,
    /// How long a session may wait for its next chunk before it is closed.
    pub session_idle: Duration,
}

impl Default for SchedulerConfig {
    fn default() -> SchedulerConfig {
        SchedulerConfig {
            max_batch: 8,
            max_queue: 32,
            stream_buffer: 4,
            max_sessions: 16,
            max_session_chunks: 10_000,
            session_idle: Duration::from_secs(60),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Running,
    Draining,
    Cancelling,
    Stopped,
}

type EncodeReply = oneshot::Sender<Result<Encoding, EngineError>>;

struct Queue {
    pending: VecDeque<Job>,
    encodes: VecDeque<(EncodeSpec, EncodeReply)>,
    sessions_pending: VecDeque<SessionJob>,
    inputs: VecDeque<SessionInput>,
    /// Rollouts in the running batch (written by the scheduler thread).
    active: usize,
    /// Sessions open or waiting to open (for the cap).
    sessions: usize,
    phase: Phase,
}

struct Shared {
    queue: Mutex<Queue>,
    wake: Condvar,
    config: SchedulerConfig,
    metrics: Arc<Metrics>,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Queue> {
        // The queue holds plain data; a panic elsewhere cannot leave it half-updated.
        self.queue.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Handle of the scheduler thread; cheap to clone.
#[derive(Clone)]
pub struct Scheduler {
    shared: Arc<Shared>,
    thread: Arc<Mutex<Option<JoinHandle<()>>>>,
}

impl Scheduler {
    /// Starts the scheduler thread, which takes ownership of the engine.
    pub fn start<E: Engine>(
        engine: E,
        config: SchedulerConfig,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<Scheduler> {
        let config = SchedulerConfig {
            max_batch: config.max_batch.max(1),
            ..config
        };
        let shared = Arc::new(Shared {
            queue: Mutex::new(Queue {
                pending: VecDeque::new(),
                encodes: VecDeque::new(),
                sessions_pending: VecDeque::new(),
                inputs: VecDeque::new(),
                active: 0,
                sessions: 0,
                phase: Phase::Running,
            }),
            wake: Condvar::new(),
            config,
            metrics,
        });
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("wmunit-engine".into())
            .spawn(move || run(engine, &s))?;
        Ok(Scheduler {
            shared,
            thread: Arc::new(Mutex::new(Some(thread))),
        })
    }

    /// Queues a rollout, or refuses when the queue is full or the server is stopping.
    pub fn submit(&self, job: Job) -> Result<(), SubmitError> {
        let c = self.shared.config;
        let mut q = self.shared.lock();
        if q.phase != Phase::Running {
            return Err(SubmitError::ShuttingDown);
        }
        let load = q.active + q.pending.len();
        if load >= c.max_batch + c.max_queue {
            return Err(SubmitError::Busy(load));
        }
        q.pending.push_back(job);
        self.shared.metrics.set_queue(q.pending.len(), q.active);
        drop(q);
        self.shared.wake.notify_all();
        Ok(())
    }

    /// Opens an interactive session, or refuses when `max_sessions` are open or the server is
    /// stopping.
    pub fn open_session(&self, job: SessionJob) -> Result<(), SubmitError> {
        let mut q = self.shared.lock();
        if q.phase != Phase::Running {
            return Err(SubmitError::ShuttingDown);
        }
        if q.sessions >= self.shared.config.max_sessions {
            return Err(SubmitError::SessionsFull(q.sessions));
        }
        q.sessions += 1;
        self.shared.metrics.set_sessions(q.sessions);
        q.sessions_pending.push_back(job);
        drop(q);
        self.shared.wake.notify_all();
        Ok(())
    }

    /// Hands a session's next message (or its end) to the engine thread. Inputs of sessions that
    /// already ended are dropped.
    pub fn session_input(&self, input: SessionInput) {
        let mut q = self.shared.lock();
        if q.phase == Phase::Stopped {
            return;
        }
        q.inputs.push_back(input);
        drop(q);
        self.shared.wake.notify_all();
    }

    /// Runs an action encoding on the engine thread, between two batch steps.
    pub async fn encode(&self, spec: EncodeSpec) -> Result<Encoding, Status> {
        let (tx, rx) = oneshot::channel();
        {
            let mut q = self.shared.lock();
            if matches!(q.phase, Phase::Cancelling | Phase::Stopped) {
                return Err(SubmitError::ShuttingDown.into());
            }
            q.encodes.push_back((spec, tx));
        }
        self.shared.wake.notify_all();
        match rx.await {
            Ok(r) => r.map_err(engine_status),
            Err(_) => Err(Status::unavailable("the engine stopped")),
        }
    }

    /// Refuses new rollouts; queued and running ones go on to the end.
    pub fn begin_shutdown(&self) {
        let mut q = self.shared.lock();
        if q.phase == Phase::Running {
            q.phase = Phase::Draining;
        }
        drop(q);
        self.shared.wake.notify_all();
    }

    /// Ends every queued and running rollout with UNAVAILABLE and stops the thread.
    pub fn cancel_all(&self) {
        let mut q = self.shared.lock();
        if q.phase != Phase::Stopped {
            q.phase = Phase::Cancelling;
        }
        drop(q);
        self.shared.wake.notify_all();
    }

    /// True once the thread has ended (after a drain or a cancel).
    pub fn is_stopped(&self) -> bool {
        self.shared.lock().phase == Phase::Stopped
    }

    /// Waits for the thread to end (call [`Scheduler::begin_shutdown`] or
    /// [`Scheduler::cancel_all`] first).
    pub fn join(&self) {
        let handle = self.thread.lock().unwrap_or_else(|p| p.into_inner()).take();
        if let Some(h) = handle
            && h.join().is_err()
        {
            warn!("the engine thread panicked");
        }
    }
}

/// The gRPC status of an engine error.
pub fn engine_status(e: EngineError) -> Status {
    match e {
        EngineError::Invalid { .. } => Status::invalid_argument(e.to_string()),
        EngineError::Internal(m) => Status::internal(format!("world model failed: {m}")),
    }
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| (*s).to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Runs `f`, turning a panic inside the engine into an internal error.
fn guarded<T>(what: &str, f: impl FnOnce() -> Result<T, EngineError>) -> Result<T, EngineError> {
    std::panic::catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|p| {
        Err(EngineError::Internal(format!(
            "{what} panicked: {}",
            panic_message(p.as_ref())
        )))
    })
}

/// What a session adds to a rollout in the batch.
struct Session {
    /// Since when it has waited for its next chunk (`None` while it has one to generate).
    idle_since: Option<Instant>,
    /// Since when it has had a chunk to make but its client did not read the last ones.
    blocked_since: Option<Instant>,
    /// The client closed its request stream: end after the chunks it gave.
    closing: bool,
    /// Arrival times of the chunks given and not yet generated, oldest first.
    requested: VecDeque<Instant>,
}

struct Active<R> {
    id: u64,
    rollout: R,
    received: Instant,
    queue_ms: f64,
    deadline: Option<Instant>,
    tx: mpsc::Sender<ChunkResult>,
    session: Option<Session>,
    /// The last round this entry was stepped in (fairness across a full batch).
    last_round: u64,
    /// Set when the entry leaves at the end of this round.
    done: bool,
}

impl<R: RolloutState> Active<R> {
    fn steppable(&self) -> bool {
        !self.rollout.is_done() && self.tx.capacity() > 1
    }
}

enum Outcome {
    Cancelled,
    Deadline,
    Idle(Duration),
    /// A session whose client read none of its replies for this long.
    Stalled(Duration),
    Failed(Status),
}

/// Sends the final status (if the client is still there) and counts the outcome. A session's
/// place is given back first, so a client that sees the status can open another at once.
fn finish(
    shared: &Shared,
    id: u64,
    session: bool,
    tx: &mpsc::Sender<ChunkResult>,
    outcome: Outcome,
) {
    let metrics = &*shared.metrics;
    let what = if session { "session" } else { "rollout" };
    let (status, counter) = match outcome {
        Outcome::Cancelled => {
            info!(id, "{what} cancelled by the client");
            let c = if session {
                &metrics.sessions_cancelled
            } else {
                &metrics.rollouts_cancelled
            };
            (None, c)
        }
        Outcome::Deadline => {
            info!(id, "{what} deadline exceeded");
            let status = Status::deadline_exceeded(format!(
                "the call's deadline passed before the {what} finished"
            ));
            let c = if session {
                &metrics.sessions_timed_out
            } else {
                &metrics.rollouts_deadline_exceeded
            };
            (Some(status), c)
        }
        Outcome::Idle(limit) => {
            info!(id, "session idle for longer than {limit:?}: closed");
            let status = Status::deadline_exceeded(format!(
                "no chunk came for {} s after the last reply (the server's session idle \
                 timeout, ModelInfo.session_idle_timeout_s); the session is closed, open a new one",
                limit.as_secs_f64()
            ));
            (Some(status), &metrics.sessions_timed_out)
        }
        Outcome::Stalled(limit) => {
            info!(
                id,
                "session's client read nothing for longer than {limit:?}: closed"
            );
            let status = Status::deadline_exceeded(format!(
                "the client read no reply for {} s (the server's session idle timeout, \
                 ModelInfo.session_idle_timeout_s); the session is closed",
                limit.as_secs_f64()
            ));
            (Some(status), &metrics.sessions_timed_out)
        }
        Outcome::Failed(status) => {
            warn!(id, code = ?status.code(), message = status.message(), "{what} failed");
            let invalid = status.code() == tonic::Code::InvalidArgument;
            let c = match (session, invalid) {
                (false, true) => &metrics.rollouts_invalid,
                (false, false) => &metrics.rollouts_failed,
                (true, true) => &metrics.sessions_invalid,
                (true, false) => &metrics.sessions_failed,
            };
            (Some(status), c)
        }
    };
    metrics.count(counter);
    if session {
        release_session(shared);
    }
    if let Some(status) = status {
        let _ = tx.try_send(Err(status));
    }
}

fn shutting_down() -> Status {
    Status::unavailable("the server is shutting down")
}

fn run<E: Engine>(mut engine: E, shared: &Shared) {
    let metrics = &*shared.metrics;
    let config = shared.config;
    let max_batch = config.max_batch;
    let mut active: Vec<Active<E::Rollout>> = Vec::new();
    let mut round: u64 = 0;
    loop {
        round += 1;
        let rollouts = active.iter().filter(|a| a.session.is_none()).count();
        // 1. Take what there is to do, sleeping while there is nothing.
        let (jobs, sessions, inputs, encodes, phase) = {
            let mut q = shared.lock();
            loop {
                let free = max_batch.saturating_sub(rollouts);
                let work = !q.encodes.is_empty()
                    || (free > 0 && !q.pending.is_empty())
                    || !q.sessions_pending.is_empty()
                    || !q.inputs.is_empty()
                    || !active.is_empty();
                let stop = matches!(q.phase, Phase::Cancelling)
                    || (q.phase == Phase::Draining
                        && q.pending.is_empty()
                        && q.sessions_pending.is_empty()
                        && active.is_empty());
                if work || stop {
                    break;
                }
                q = shared.wake.wait(q).unwrap_or_else(|p| p.into_inner());
            }
            let free = max_batch.saturating_sub(rollouts);
            let n = free.min(q.pending.len());
            let jobs: Vec<Job> = q.pending.drain(..n).collect();
            let sessions: Vec<SessionJob> = q.sessions_pending.drain(..).collect();
            let inputs: Vec<SessionInput> = q.inputs.drain(..).collect();
            let encodes: Vec<_> = q.encodes.drain(..).collect();
            (jobs, sessions, inputs, encodes, q.phase)
        };

        if phase == Phase::Cancelling
            || (phase == Phase::Draining
                && jobs.is_empty()
                && sessions.is_empty()
                && active.is_empty()
                && encodes.is_empty())
        {
            let mut q = shared.lock();
            let pending: Vec<Job> = q.pending.drain(..).collect();
            let late_sessions: Vec<SessionJob> = q.sessions_pending.drain(..).collect();
            let late_encodes: Vec<_> = q.encodes.drain(..).collect();
            q.inputs.clear();
            q.phase = Phase::Stopped;
            q.active = 0;
            q.sessions = 0;
            metrics.set_queue(0, 0);
            metrics.set_sessions(0);
            drop(q);
            for a in &active {
                let status = shutting_down();
                finish(
                    shared,
                    a.id,
                    a.session.is_some(),
                    &a.tx,
                    Outcome::Failed(status),
                );
            }
            for j in jobs.iter().chain(&pending) {
                finish(shared, j.id, false, &j.tx, Outcome::Failed(shutting_down()));
            }
            for j in sessions.iter().chain(&late_sessions) {
                finish(shared, j.id, true, &j.tx, Outcome::Failed(shutting_down()));
            }
            for (_, reply) in encodes.into_iter().chain(late_encodes) {
                let _ = reply.send(Err(EngineError::Internal(
                    "the server is shutting down".into(),
                )));
            }
            info!("engine thread stopped");
            return;
        }

        // 2. Action encodings, between batch steps.
        for (spec, reply) in encodes {
            if reply.is_closed() {
                continue;
            }
            let r = guarded("encode_actions", || engine.encode_actions(spec));
            let _ = reply.send(r);
        }

        // 3. Admit queued rollouts into the batch, and open new sessions.
        for job in jobs {
            let queue_ms = job.received.elapsed().as_secs_f64() * 1e3;
            if job.tx.is_closed() {
                finish(shared, job.id, false, &job.tx, Outcome::Cancelled);
                continue;
            }
            if job.deadline.is_some_and(|d| Instant::now() >= d) {
                finish(shared, job.id, false, &job.tx, Outcome::Deadline);
                continue;
            }
            match guarded("start", || engine.start(job.spec)) {
                Ok(rollout) => {
                    debug!(rollout = job.id, queue_ms, "rollout joined the batch");
                    active.push(Active {
                        id: job.id,
                        rollout,
                        received: job.received,
                        queue_ms,
                        deadline: job.deadline,
                        tx: job.tx,
                        session: None,
                        last_round: 0,
                        done: false,
                    });
                }
                Err(e) => {
                    let status = engine_status(e);
                    finish(shared, job.id, false, &job.tx, Outcome::Failed(status));
                }
            }
        }
        for job in sessions {
            let outcome = if job.tx.is_closed() {
                Some(Outcome::Cancelled)
            } else if phase != Phase::Running {
                Some(Outcome::Failed(shutting_down()))
            } else if job.deadline.is_some_and(|d| Instant::now() >= d) {
                Some(Outcome::Deadline)
            } else {
                match guarded("open", || engine.open(job.spec)) {
                    Ok(rollout) => {
                        metrics.count(&metrics.sessions_opened);
                        debug!(session = job.id, "session opened");
                        active.push(Active {
                            id: job.id,
                            rollout,
                            received: job.received,
                            queue_ms: 0.0,
                            deadline: job.deadline,
                            tx: job.tx.clone(),
                            session: Some(Session {
                                idle_since: Some(Instant::now()),
                                blocked_since: None,
                                closing: false,
                                requested: VecDeque::new(),
                            }),
                            last_round: 0,
                            done: false,
                        });
                        None
                    }
                    Err(e) => Some(Outcome::Failed(prefixed(0, engine_status(e)))),
                }
            };
            if let Some(outcome) = outcome {
                finish(shared, job.id, true, &job.tx, outcome);
            }
        }

        // 4. What the sessions' clients sent.
        for input in inputs {
            let id = match &input {
                SessionInput::Chunk { id, .. }
                | SessionInput::Close { id }
                | SessionInput::Broken { id, .. }
                | SessionInput::Fail { id, .. } => *id,
            };
            let Some(a) = active
                .iter_mut()
                .find(|a| a.id == id && a.session.is_some() && !a.done)
            else {
                continue;
            };
            let outcome = match input {
                SessionInput::Chunk {
                    index,
                    chunk,
                    received,
                    ..
                } => {
                    if phase != Phase::Running {
                        // A chunk given after the shutdown began is not generated, and the
                        // session says so (it must not end with OK short of a chunk).
                        Some(Outcome::Failed(Status::unavailable(format!(
                            "message {index}: the server is shutting down; the session ended \
                             after {} chunks, this one was not generated",
                            a.rollout.chunks_done()
                        ))))
                    } else if a.rollout.chunks_total() >= config.max_session_chunks {
                        Some(Outcome::Failed(Status::resource_exhausted(format!(
                            "message {index}: the session reached the server's limit of {} chunks \
                             (ModelInfo.max_session_chunks); open a new session from its last frame",
                            config.max_session_chunks
                        ))))
                    } else {
                        match guarded("extend", || engine.extend(&mut a.rollout, chunk)) {
                            Ok(()) => {
                                if let Some(s) = a.session.as_mut() {
                                    s.idle_since = None;
                                    s.requested.push_back(received);
                                }
                                None
                            }
                            Err(e) => Some(Outcome::Failed(prefixed(index, engine_status(e)))),
                        }
                    }
                }
                SessionInput::Close { .. } => {
                    if let Some(s) = a.session.as_mut() {
                        s.closing = true;
                    }
                    None
                }
                SessionInput::Broken { status, .. } => Some(if a.tx.is_closed() {
                    Outcome::Cancelled
                } else {
                    Outcome::Failed(status)
                }),
                SessionInput::Fail { status, .. } => Some(Outcome::Failed(status)),
            };
            if let Some(outcome) = outcome {
                finish(shared, a.id, true, &a.tx, outcome);
                a.done = true;
            }
        }

        // 5. Drop rollouts and sessions nobody waits for any more, idle sessions, and sessions
        // that have nothing left to do.
        let now = Instant::now();
        for a in active.iter_mut().filter(|a| !a.done) {
            let session = a.session.is_some();
            let outcome = if a.tx.is_closed() {
                Some(Outcome::Cancelled)
            } else if a.deadline.is_some_and(|d| now >= d) {
                Some(Outcome::Deadline)
            } else if let Some(s) = a.session.as_mut() {
                if !a.rollout.is_done() {
                    // A client that stops reading keeps its place only as long as an idle one.
                    if a.tx.capacity() > 1 {
                        s.blocked_since = None;
                        None
                    } else {
                        let since = *s.blocked_since.get_or_insert(now);
                        (now.duration_since(since) >= config.session_idle)
                            .then_some(Outcome::Stalled(config.session_idle))
                    }
                } else if s.closing {
                    metrics.count(&metrics.sessions_completed);
                    release_session(shared);
                    debug!(
                        session = a.id,
                        chunks = a.rollout.chunks_total(),
                        "session completed"
                    );
                    a.done = true;
                    None
                } else if phase != Phase::Running {
                    Some(Outcome::Failed(Status::unavailable(format!(
                        "the server is shutting down; the session ended after {} chunks",
                        a.rollout.chunks_done()
                    ))))
                } else if s
                    .idle_since
                    .is_some_and(|t| now.duration_since(t) >= config.session_idle)
                {
                    Some(Outcome::Idle(config.session_idle))
                } else {
                    None
                }
            } else {
                None
            };
            if let Some(outcome) = outcome {
                finish(shared, a.id, session, &a.tx, outcome);
                a.done = true;
            }
        }
        active.retain(|a| !a.done);
        publish(shared, &active);

        // 6. Step the candidates that waited longest, up to the batch size: every rollout or
        // session with a chunk to make whose client has room for it (one place stays free for
        // the final status).
        let mut batch: Vec<&mut Active<E::Rollout>> =
            active.iter_mut().filter(|a| a.steppable()).collect();
        if batch.is_empty() {
            if !active.is_empty() {
                // Every client is behind, or every session waits for its next chunk: wait a
                // little (inputs and new work wake us at once; the timeout notices clients that
                // went away and idle sessions).
                let slow_reader = active
                    .iter()
                    .any(|a| !a.rollout.is_done() && a.tx.capacity() <= 1);
                let wait = if slow_reader { 5 } else { 25 };
                let q = shared.lock();
                // Work that came in during this round is taken at once, not after the wait.
                let rollouts = active.iter().filter(|a| a.session.is_none()).count();
                let waiting = q.inputs.is_empty()
                    && q.sessions_pending.is_empty()
                    && q.encodes.is_empty()
                    && (rollouts >= max_batch || q.pending.is_empty())
                    && q.phase == phase;
                if waiting {
                    let _ = shared.wake.wait_timeout(q, Duration::from_millis(wait));
                }
            }
            continue;
        }
        batch.sort_by_key(|a| a.last_round);
        batch.truncate(max_batch);
        let n = batch.len();
        let t = Instant::now();
        let result = {
            let mut rollouts: Vec<&mut E::Rollout> =
                batch.iter_mut().map(|a| &mut a.rollout).collect();
            guarded("step", || engine.step(&mut rollouts))
        };
        let compute_ms = t.elapsed().as_secs_f64() * 1e3;
        match result {
            Ok(frames) if frames.len() == n => {
                metrics.step(compute_ms, n, frames.iter().map(Vec::len).sum());
                for (a, frames) in batch.iter_mut().zip(frames) {
                    a.last_round = round;
                    let (requested, queue_ms) = match a.session.as_mut() {
                        Some(s) => {
                            let r = s.requested.pop_front().unwrap_or(t);
                            (r, t.saturating_duration_since(r).as_secs_f64() * 1e3)
                        }
                        None => (a.received, a.queue_ms),
                    };
                    let chunk = ChunkOut {
                        index: a.rollout.chunks_done().saturating_sub(1),
                        chunks_total: a.rollout.chunks_total(),
                        frames,
                        queue_ms,
                        compute_ms,
                        batch_size: n,
                        requested,
                    };
                    if a.tx.try_send(Ok(chunk)).is_err() {
                        finish(shared, a.id, a.session.is_some(), &a.tx, Outcome::Cancelled);
                        a.done = true;
                    } else if let Some(s) = a.session.as_mut() {
                        if a.rollout.is_done() {
                            s.idle_since = Some(Instant::now());
                        }
                    } else if a.rollout.is_done() {
                        metrics.count(&metrics.rollouts_completed);
                        debug!(
                            rollout = a.id,
                            chunks = a.rollout.chunks_total(),
                            ms = a.received.elapsed().as_secs_f64() * 1e3,
                            "rollout completed"
                        );
                        a.done = true;
                    }
                }
            }
            Ok(frames) => {
                let status = Status::internal(format!(
                    "world model returned {} chunks for a batch of {n}",
                    frames.len()
                ));
                for a in &mut batch {
                    let session = a.session.is_some();
                    finish(
                        shared,
                        a.id,
                        session,
                        &a.tx,
                        Outcome::Failed(status.clone()),
                    );
                    a.done = true;
                }
            }
            Err(e) => {
                let status = engine_status(e);
                for a in &mut batch {
                    let session = a.session.is_some();
                    finish(
                        shared,
                        a.id,
                        session,
                        &a.tx,
                        Outcome::Failed(status.clone()),
                    );
                    a.done = true;
                }
            }
        }
        active.retain(|a| !a.done);
        publish(shared, &active);
    }
}

/// An engine error of a session's message `index`, naming the message.
fn prefixed(index: usize, status: Status) -> Status {
    Status::new(
        status.code(),
        format!("message {index}: {}", status.message()),
    )
}

/// Gives back the place of a session that ended.
fn release_session(shared: &Shared) {
    let mut q = shared.lock();
    q.sessions = q.sessions.saturating_sub(1);
    shared.metrics.set_sessions(q.sessions);
}

fn publish<R>(shared: &Shared, active: &[Active<R>]) {
    let rollouts = active.iter().filter(|a| a.session.is_none()).count();
    let mut q = shared.lock();
    q.active = rollouts;
    shared.metrics.set_queue(q.pending.len(), rollouts);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fake::{FakeEngine, fake_chunk, fake_session, fake_spec};

    fn job(id: u64, chunks: usize, seed: u64, buffer: usize) -> (Job, mpsc::Receiver<ChunkResult>) {
        let (tx, rx) = stream_channel(buffer);
        (
            Job {
                id,
                spec: fake_spec(chunks, seed),
                received: Instant::now(),
                deadline: None,
                tx,
            },
            rx,
        )
    }

    fn config(max_batch: usize, max_queue: usize) -> SchedulerConfig {
        SchedulerConfig {
            max_batch,
            max_queue,
            stream_buffer: 64,
            ..SchedulerConfig::default()
        }
    }

    fn collect(mut rx: mpsc::Receiver<ChunkResult>) -> Vec<ChunkResult> {
        let mut out = Vec::new();
        while let Some(r) = rx.blocking_recv() {
            out.push(r);
        }
        out
    }

    #[test]
    fn batches_concurrent_rollouts_and_keeps_order() {
        let engine = FakeEngine::new(Duration::from_millis(20));
        let batches = engine.batches.clone();
        let s = Scheduler::start(engine, config(4, 8), Arc::new(Metrics::new())).unwrap();
        let rxs: Vec<_> = (0..4)
            .map(|i| {
                let (j, rx) = job(i, 3, i, 64);
                s.submit(j).unwrap();
                rx
            })
            .collect();
        for (i, rx) in rxs.into_iter().enumerate() {
            let chunks = collect(rx);
            assert_eq!(chunks.len(), 3);
            for (k, c) in chunks.iter().enumerate() {
                let c = c.as_ref().unwrap();
                assert_eq!(c.index, k);
                assert_eq!(c.chunks_total, 3);
                assert_eq!(c.frames, crate::fake::expected_frames(i as u64, k));
            }
        }
        let batches = batches.lock().unwrap().clone();
        assert!(batches.iter().any(|&b| b > 1), "no batching: {batches:?}");
        assert!(batches.iter().all(|&b| b <= 4), "{batches:?}");
        s.begin_shutdown();
        s.join();
    }

    #[test]
    fn refuses_when_full_and_after_shutdown() {
        let s = Scheduler::start(
            FakeEngine::new(Duration::from_millis(50)),
            config(1, 1),
            Arc::new(Metrics::new()),
        )
        .unwrap();
        let (a, _ra) = job(1, 50, 1, 64);
        let (b, _rb) = job(2, 50, 2, 64);
        let (c, _rc) = job(3, 50, 3, 64);
        s.submit(a).unwrap();
        s.submit(b).unwrap();
        assert_eq!(s.submit(c).err(), Some(SubmitError::Busy(2)));
        s.cancel_all();
        s.join();
        let (d, _rd) = job(4, 1, 4, 64);
        assert_eq!(s.submit(d).err(), Some(SubmitError::ShuttingDown));
    }

    #[test]
    fn dropped_stream_frees_its_slot() {
        let metrics = Arc::new(Metrics::new());
        let s = Scheduler::start(
            FakeEngine::new(Duration::from_millis(10)),
            config(1, 0),
            metrics.clone(),
        )
        .unwrap();
        let (a, mut ra) = job(1, 10_000, 1, 1);
        s.submit(a).unwrap();
        assert!(ra.blocking_recv().unwrap().is_ok());
        let (b, _rb) = job(2, 1, 2, 1);
        assert!(matches!(s.submit(b), Err(SubmitError::Busy(_))));
        drop(ra);
        let t = Instant::now();
        loop {
            let (b, rb) = job(2, 1, 2, 4);
            if s.submit(b).is_ok() {
                let got = collect(rb);
                assert_eq!(got.len(), 1);
                break;
            }
            assert!(t.elapsed() < Duration::from_secs(10), "slot never freed");
            std::thread::sleep(Duration::from_millis(2));
        }
        assert_eq!(
            metrics
                .rollouts_cancelled
                .load(std::sync::atomic::Ordering::Relaxed),
            1
        );
        s.begin_shutdown();
        s.join();
    }

    #[test]
    fn slow_reader_is_parked_not_blocking_others() {
        let s = Scheduler::start(
            FakeEngine::new(Duration::from_millis(1)),
            config(2, 0),
            Arc::new(Metrics::new()),
        )
        .unwrap();
        let (slow, slow_rx) = job(1, 100, 1, 2);
        let (fast, fast_rx) = job(2, 20, 2, 2);
        s.submit(slow).unwrap();
        s.submit(fast).unwrap();
        // The fast client reads everything while the slow one reads nothing.
        assert_eq!(collect(fast_rx).len(), 20);
        std::thread::sleep(Duration::from_millis(20));
        // The slow stream holds at most its buffer.
        let mut slow_rx = slow_rx;
        let mut buffered = 0;
        while slow_rx.try_recv().is_ok() {
            buffered += 1;
        }
        assert!(buffered <= 2, "{buffered} chunks buffered");
        s.cancel_all();
        s.join();
    }

    #[test]
    fn deadline_ends_the_rollout_with_deadline_exceeded() {
        let s = Scheduler::start(
            FakeEngine::new(Duration::from_millis(10)),
            config(1, 0),
            Arc::new(Metrics::new()),
        )
        .unwrap();
        let (mut a, ra) = job(1, 10_000, 1, 64);
        a.deadline = Some(Instant::now() + Duration::from_millis(100));
        s.submit(a).unwrap();
        let got = collect(ra);
        let last = got.last().unwrap().as_ref().unwrap_err();
        assert_eq!(last.code(), tonic::Code::DeadlineExceeded);
        assert!(got.len() < 100);
        s.begin_shutdown();
        s.join();
    }

    #[test]
    fn engine_errors_and_panics_become_statuses() {
        let mut engine = FakeEngine::new(Duration::ZERO);
        engine.fail_seed = Some(13);
        engine.panic_seed = Some(14);
        let s = Scheduler::start(engine, config(1, 4), Arc::new(Metrics::new())).unwrap();
        let (a, ra) = job(1, 2, 13, 4);
        let (b, rb) = job(2, 2, 14, 4);
        let (c, rc) = job(3, 2, 15, 4);
        s.submit(a).unwrap();
        s.submit(b).unwrap();
        s.submit(c).unwrap();
        let a = collect(ra);
        assert_eq!(
            a.last().unwrap().as_ref().unwrap_err().code(),
            tonic::Code::InvalidArgument
        );
        let b = collect(rb);
        let e = b.last().unwrap().as_ref().unwrap_err();
        assert_eq!(e.code(), tonic::Code::Internal);
        assert!(e.message().contains("panicked"), "{}", e.message());
        assert_eq!(collect(rc).iter().filter(|r| r.is_ok()).count(), 2);
        s.begin_shutdown();
        s.join();
    }

    #[test]
    fn drain_finishes_queued_work_then_stops() {
        let s = Scheduler::start(
            FakeEngine::new(Duration::from_millis(5)),
            config(1, 4),
            Arc::new(Metrics::new()),
        )
        .unwrap();
        let rxs: Vec<_> = (0..3)
            .map(|i| {
                let (j, rx) = job(i, 2, i, 8);
                s.submit(j).unwrap();
                rx
            })
            .collect();
        s.begin_shutdown();
        s.join();
        assert!(s.is_stopped());
        for rx in rxs {
            let got = collect(rx);
            assert_eq!(got.len(), 2);
            assert!(got.iter().all(Result::is_ok));
        }
    }

    fn session(id: u64, seed: u64) -> (SessionJob, mpsc::Receiver<ChunkResult>) {
        let (tx, rx) = stream_channel(4);
        (
            SessionJob {
                id,
                spec: fake_session(seed),
                received: Instant::now(),
                deadline: None,
                tx,
            },
            rx,
        )
    }

    fn chunk(id: u64, index: usize) -> SessionInput {
        SessionInput::Chunk {
            id,
            index,
            chunk: fake_chunk(),
            received: Instant::now(),
        }
    }

    fn session_config(max_sessions: usize, idle_ms: u64) -> SchedulerConfig {
        SchedulerConfig {
            max_batch: 4,
            max_queue: 4,
            stream_buffer: 4,
            max_sessions,
            max_session_chunks: 5,
            session_idle: Duration::from_millis(idle_ms),
        }
    }

    #[test]
    fn a_session_answers_each_chunk_in_order_and_ends_ok_when_closed() {
        let metrics = Arc::new(Metrics::new());
        let s = Scheduler::start(
            FakeEngine::new(Duration::from_millis(2)),
            session_config(2, 10_000),
            metrics.clone(),
        )
        .unwrap();
        let (job, mut rx) = session(7, 70);
        s.open_session(job).unwrap();
        for k in 0..3 {
            // Nothing comes before the chunk is given.
            std::thread::sleep(Duration::from_millis(10));
            assert!(rx.try_recv().is_err(), "chunk {k} came unasked");
            s.session_input(chunk(7, k + 1));
            let c = rx.blocking_recv().unwrap().unwrap();
            assert_eq!(c.index, k);
            assert_eq!(c.frames, crate::fake::expected_frames(70, k));
        }
        s.session_input(SessionInput::Close { id: 7 });
        assert!(
            rx.blocking_recv().is_none(),
            "a closed session ends without a status"
        );
        let get = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
        assert_eq!(get(&metrics.sessions_opened), 1);
        assert_eq!(get(&metrics.sessions_completed), 1);
        s.begin_shutdown();
        s.join();
    }

    #[test]
    fn pipelined_chunks_are_all_generated_before_the_close() {
        let s = Scheduler::start(
            FakeEngine::new(Duration::from_millis(1)),
            session_config(2, 10_000),
            Arc::new(Metrics::new()),
        )
        .unwrap();
        let (job, rx) = session(1, 5);
        s.open_session(job).unwrap();
        for k in 0..4 {
            s.session_input(chunk(1, k + 1));
        }
        s.session_input(SessionInput::Close { id: 1 });
        let got = collect(rx);
        assert_eq!(got.len(), 4);
        for (k, c) in got.iter().enumerate() {
            assert_eq!(c.as_ref().unwrap().index, k);
        }
        s.begin_shutdown();
        s.join();
    }

    #[test]
    fn the_session_cap_refuses_and_an_idle_session_is_closed_and_frees_its_place() {
        let metrics = Arc::new(Metrics::new());
        let s = Scheduler::start(
            FakeEngine::new(Duration::from_millis(1)),
            session_config(1, 60),
            metrics.clone(),
        )
        .unwrap();
        let (a, ra) = session(1, 1);
        s.open_session(a).unwrap();
        let (b, _rb) = session(2, 2);
        assert_eq!(s.open_session(b).err(), Some(SubmitError::SessionsFull(1)));
        // Session 1 gets one chunk, then goes quiet.
        s.session_input(chunk(1, 1));
        let got = collect(ra);
        assert_eq!(got.len(), 2, "{got:?}");
        assert!(got[0].is_ok());
        let e = got[1].as_ref().unwrap_err();
        assert_eq!(e.code(), tonic::Code::DeadlineExceeded);
        assert!(e.message().contains("idle"), "{}", e.message());
        // Its place is free again.
        let t = Instant::now();
        loop {
            let (c, _rc) = session(3, 3);
            if s.open_session(c).is_ok() {
                break;
            }
            assert!(
                t.elapsed() < Duration::from_secs(5),
                "the place never came back"
            );
            std::thread::sleep(Duration::from_millis(2));
        }
        let get = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
        assert_eq!(get(&metrics.sessions_timed_out), 1);
        s.cancel_all();
        s.join();
    }

    #[test]
    fn a_bad_message_ends_only_its_session_and_the_chunk_limit_holds() {
        let s = Scheduler::start(
            FakeEngine::new(Duration::from_millis(1)),
            session_config(4, 10_000),
            Arc::new(Metrics::new()),
        )
        .unwrap();
        let (a, ra) = session(1, 1);
        let (b, mut rb) = session(2, 2);
        s.open_session(a).unwrap();
        s.open_session(b).unwrap();
        // An engine-side refusal names the message.
        s.session_input(SessionInput::Chunk {
            id: 1,
            index: 1,
            chunk: ChunkSpec {
                state: None,
                actions: vec![0.0; 2],
            },
            received: Instant::now(),
        });
        let got = collect(ra);
        let e = got[0].as_ref().unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().starts_with("message 1: "), "{}", e.message());
        // The other session goes on, up to its 5-chunk limit.
        for k in 0..5 {
            s.session_input(chunk(2, k + 1));
            assert_eq!(rb.blocking_recv().unwrap().unwrap().index, k);
        }
        s.session_input(chunk(2, 6));
        let e = rb.blocking_recv().unwrap().unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("limit of 5 chunks"), "{}", e.message());
        s.begin_shutdown();
        s.join();
    }

    #[test]
    fn sessions_and_rollouts_share_batches() {
        let engine = FakeEngine::new(Duration::from_millis(10));
        let batches = engine.batches.clone();
        let s =
            Scheduler::start(engine, session_config(4, 10_000), Arc::new(Metrics::new())).unwrap();
        let (r, rr) = job(9, 6, 9, 64);
        s.submit(r).unwrap();
        let (a, ra) = session(1, 1);
        s.open_session(a).unwrap();
        for k in 0..4 {
            s.session_input(chunk(1, k + 1));
        }
        s.session_input(SessionInput::Close { id: 1 });
        assert_eq!(collect(ra).len(), 4);
        assert_eq!(collect(rr).len(), 6);
        let batches = batches.lock().unwrap().clone();
        assert!(batches.contains(&2), "never batched together: {batches:?}");
        s.begin_shutdown();
        s.join();
    }

    #[test]
    fn shutdown_generates_the_chunks_given_then_ends_sessions_unavailable() {
        let s = Scheduler::start(
            FakeEngine::new(Duration::from_millis(5)),
            session_config(2, 10_000),
            Arc::new(Metrics::new()),
        )
        .unwrap();
        let (a, mut ra) = session(1, 1);
        s.open_session(a).unwrap();
        for k in 0..3 {
            s.session_input(chunk(1, k + 1));
        }
        // The engine took at least the first chunk before the drain starts.
        assert!(ra.blocking_recv().unwrap().is_ok());
        s.begin_shutdown();
        let (b, _rb) = session(2, 2);
        assert_eq!(s.open_session(b).err(), Some(SubmitError::ShuttingDown));
        s.join();
        let got = collect(ra);
        let (ok, err): (Vec<_>, Vec<_>) = got.iter().partition(|r| r.is_ok());
        assert!(ok.len() <= 2, "{got:?}");
        assert_eq!(err.len(), 1);
        assert_eq!(
            err[0].as_ref().unwrap_err().code(),
            tonic::Code::Unavailable
        );
    }

    #[test]
    fn a_client_that_stops_reading_loses_its_session_after_the_idle_time() {
        let s = Scheduler::start(
            FakeEngine::new(Duration::from_millis(1)),
            session_config(1, 60),
            Arc::new(Metrics::new()),
        )
        .unwrap();
        let (a, ra) = session(1, 1);
        s.open_session(a).unwrap();
        // More chunks than its stream holds, and nobody reads.
        for k in 0..5 {
            s.session_input(chunk(1, k + 1));
        }
        let t = Instant::now();
        loop {
            let (b, _rb) = session(2, 2);
            if s.open_session(b).is_ok() {
                break;
            }
            assert!(
                t.elapsed() < Duration::from_secs(5),
                "the place was never freed"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(
            t.elapsed() >= Duration::from_millis(50),
            "{:?}",
            t.elapsed()
        );
        let got = collect(ra);
        let e = got.last().unwrap().as_ref().unwrap_err();
        assert_eq!(e.code(), tonic::Code::DeadlineExceeded);
        assert!(e.message().contains("read no reply"), "{}", e.message());
        assert!(got.iter().filter(|r| r.is_ok()).count() <= 4);
        s.cancel_all();
        s.join();
    }
}
