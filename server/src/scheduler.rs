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
//! - Shutdown: [`Scheduler::begin_shutdown`] refuses new work and lets running and queued
//!   rollouts finish; [`Scheduler::cancel_all`] ends them with UNAVAILABLE.

use std::collections::VecDeque;
use std::panic::AssertUnwindSafe;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};
use tonic::Status;
use tracing::{debug, info, warn};
use wmunit_video::Frame;

use crate::engine::{EncodeSpec, Encoding, Engine, EngineError, RolloutSpec, RolloutState};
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
}

impl From<SubmitError> for Status {
    fn from(e: SubmitError) -> Status {
        match e {
            SubmitError::Busy(_) => Status::resource_exhausted(format!("{e}; retry later")),
            SubmitError::ShuttingDown => Status::unavailable(e.to_string()),
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub struct SchedulerConfig {
    pub max_batch: usize,
    pub max_queue: usize,
    pub stream_buffer: usize,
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
    /// Rollouts in the running batch (written by the scheduler thread).
    active: usize,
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
                active: 0,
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

struct Active<R> {
    id: u64,
    rollout: R,
    received: Instant,
    queue_ms: f64,
    deadline: Option<Instant>,
    tx: mpsc::Sender<ChunkResult>,
    /// Set when the rollout leaves the batch at the end of this round.
    done: bool,
}

enum Outcome {
    Cancelled,
    Deadline,
    Failed(Status),
}

/// Sends the final status (if the client is still there) and counts the outcome.
fn finish(metrics: &Metrics, id: u64, tx: &mpsc::Sender<ChunkResult>, outcome: Outcome) {
    match outcome {
        Outcome::Cancelled => {
            metrics.count(&metrics.rollouts_cancelled);
            info!(rollout = id, "rollout cancelled by the client");
        }
        Outcome::Deadline => {
            metrics.count(&metrics.rollouts_deadline_exceeded);
            info!(rollout = id, "rollout deadline exceeded");
            let _ = tx.try_send(Err(Status::deadline_exceeded(
                "the call's deadline passed before the rollout finished",
            )));
        }
        Outcome::Failed(status) => {
            if status.code() == tonic::Code::InvalidArgument {
                metrics.count(&metrics.rollouts_invalid);
            } else {
                metrics.count(&metrics.rollouts_failed);
            }
            warn!(rollout = id, code = ?status.code(), message = status.message(), "rollout failed");
            let _ = tx.try_send(Err(status));
        }
    }
}

fn run<E: Engine>(mut engine: E, shared: &Shared) {
    let metrics = &*shared.metrics;
    let max_batch = shared.config.max_batch;
    let mut active: Vec<Active<E::Rollout>> = Vec::new();
    loop {
        // 1. Take what there is to do, sleeping while there is nothing.
        let (jobs, encodes, phase) = {
            let mut q = shared.lock();
            loop {
                let free = max_batch.saturating_sub(active.len());
                let work = !q.encodes.is_empty()
                    || (free > 0 && !q.pending.is_empty())
                    || !active.is_empty();
                let stop = matches!(q.phase, Phase::Cancelling)
                    || (q.phase == Phase::Draining && q.pending.is_empty() && active.is_empty());
                if work || stop {
                    break;
                }
                q = shared.wake.wait(q).unwrap_or_else(|p| p.into_inner());
            }
            let free = max_batch.saturating_sub(active.len());
            let n = free.min(q.pending.len());
            let jobs: Vec<Job> = q.pending.drain(..n).collect();
            let encodes: Vec<_> = q.encodes.drain(..).collect();
            (jobs, encodes, q.phase)
        };

        if phase == Phase::Cancelling
            || (phase == Phase::Draining
                && jobs.is_empty()
                && active.is_empty()
                && encodes.is_empty())
        {
            let mut q = shared.lock();
            let pending: Vec<Job> = q.pending.drain(..).collect();
            let late_encodes: Vec<_> = q.encodes.drain(..).collect();
            q.phase = Phase::Stopped;
            q.active = 0;
            metrics.set_queue(0, 0);
            drop(q);
            let status = || Status::unavailable("the server is shutting down");
            for a in &active {
                finish(metrics, a.id, &a.tx, Outcome::Failed(status()));
            }
            for j in jobs.iter().chain(&pending) {
                finish(metrics, j.id, &j.tx, Outcome::Failed(status()));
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

        // 3. Admit queued rollouts into the batch.
        for job in jobs {
            let queue_ms = job.received.elapsed().as_secs_f64() * 1e3;
            if job.tx.is_closed() {
                finish(metrics, job.id, &job.tx, Outcome::Cancelled);
                continue;
            }
            if job.deadline.is_some_and(|d| Instant::now() >= d) {
                finish(metrics, job.id, &job.tx, Outcome::Deadline);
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
                        done: false,
                    });
                }
                Err(e) => finish(metrics, job.id, &job.tx, Outcome::Failed(engine_status(e))),
            }
        }

        // 4. Drop rollouts nobody waits for any more.
        let now = Instant::now();
        for a in &mut active {
            if a.tx.is_closed() {
                finish(metrics, a.id, &a.tx, Outcome::Cancelled);
                a.done = true;
            } else if a.deadline.is_some_and(|d| now >= d) {
                finish(metrics, a.id, &a.tx, Outcome::Deadline);
                a.done = true;
            }
        }
        active.retain(|a| !a.done);
        publish(shared, active.len());

        // 5. Step every rollout whose client has room for another chunk (one place stays free
        // for the final status).
        let mut batch: Vec<&mut Active<E::Rollout>> =
            active.iter_mut().filter(|a| a.tx.capacity() > 1).collect();
        if batch.is_empty() {
            if !active.is_empty() {
                // Every client is behind: wait a little for them (or for new work).
                let q = shared.lock();
                let _ = shared.wake.wait_timeout(q, Duration::from_millis(5));
            }
            continue;
        }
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
                    let chunk = ChunkOut {
                        index: a.rollout.chunks_done().saturating_sub(1),
                        chunks_total: a.rollout.chunks_total(),
                        frames,
                        queue_ms: a.queue_ms,
                        compute_ms,
                        batch_size: n,
                    };
                    if a.tx.try_send(Ok(chunk)).is_err() {
                        finish(metrics, a.id, &a.tx, Outcome::Cancelled);
                        a.done = true;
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
                    finish(metrics, a.id, &a.tx, Outcome::Failed(status.clone()));
                    a.done = true;
                }
            }
            Err(e) => {
                let status = engine_status(e);
                for a in &mut batch {
                    finish(metrics, a.id, &a.tx, Outcome::Failed(status.clone()));
                    a.done = true;
                }
            }
        }
        active.retain(|a| !a.done);
        publish(shared, active.len());
    }
}

fn publish(shared: &Shared, active: usize) {
    let mut q = shared.lock();
    q.active = active;
    shared.metrics.set_queue(q.pending.len(), active);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fake::{FakeEngine, fake_spec};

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
}
