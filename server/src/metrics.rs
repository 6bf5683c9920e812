//! Counters and latency histograms of one server process, answered by the `GetMetrics` RPC.

use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use wmunit_proto::v1 as pb;

/// Upper bounds (ms) of the latency buckets.
const LATENCY_BOUNDS_MS: &[f64] = &[
    1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0, 5000.0, 10000.0, 30000.0,
    60000.0,
];
const BATCH_BOUNDS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0];

#[derive(Debug, Clone)]
struct Histogram {
    bounds: &'static [f64],
    counts: Vec<u64>,
    count: u64,
    sum: f64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Histogram {
        Histogram {
            bounds,
            counts: vec![0; bounds.len() + 1],
            count: 0,
            sum: 0.0,
        }
    }

    fn observe(&mut self, v: f64) {
        let i = self.bounds.partition_point(|&b| b < v);
        self.counts[i] += 1;
        self.count += 1;
        self.sum += v;
    }

    fn to_pb(&self) -> pb::Histogram {
        pb::Histogram {
            bounds: self.bounds.to_vec(),
            counts: self.counts.clone(),
            count: self.count,
            sum: self.sum,
        }
    }
}

#[derive(Debug)]
struct Histograms {
    ttfc: Histogram,
    step: Histogram,
    batch: Histogram,
    rollout: Histogram,
    session_chunk: Histogram,
    first_request: Option<Instant>,
}

/// Every counter of the service; shared by the handlers and the scheduler.
#[derive(Debug)]
pub struct Metrics {
    started: Instant,
    pub rollouts_received: AtomicU64,
    pub rollouts_completed: AtomicU64,
    pub rollouts_invalid: AtomicU64,
    pub rollouts_rejected_busy: AtomicU64,
    pub rollouts_cancelled: AtomicU64,
    pub rollouts_deadline_exceeded: AtomicU64,
    pub rollouts_failed: AtomicU64,
    pub encode_actions_requests: AtomicU64,
    pub model_info_requests: AtomicU64,
    pub queue_depth: AtomicU64,
    pub active: AtomicU64,
    pub chunks_generated: AtomicU64,
    pub frames_generated: AtomicU64,
    pub sessions_opened: AtomicU64,
    pub sessions_refused: AtomicU64,
    pub sessions_completed: AtomicU64,
    pub sessions_cancelled: AtomicU64,
    pub sessions_timed_out: AtomicU64,
    pub sessions_invalid: AtomicU64,
    pub sessions_failed: AtomicU64,
    pub sessions_open: AtomicU64,
    hist: Mutex<Histograms>,
}

impl Default for Metrics {
    fn default() -> Metrics {
        Metrics::new()
    }
}

fn inc(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

impl Metrics {
    pub fn new() -> Metrics {
        Metrics {
            started: Instant::now(),
            rollouts_received: AtomicU64::new(0),
            rollouts_completed: AtomicU64::new(0),
            rollouts_invalid: AtomicU64::new(0),
            rollouts_rejected_busy: AtomicU64::new(0),
            rollouts_cancelled: AtomicU64::new(0),
            rollouts_deadline_exceeded: AtomicU64::new(0),
            rollouts_failed: AtomicU64::new(0),
            encode_actions_requests: AtomicU64::new(0),
            model_info_requests: AtomicU64::new(0),
            queue_depth: AtomicU64::new(0),
            active: AtomicU64::new(0),
            chunks_generated: AtomicU64::new(0),
            frames_generated: AtomicU64::new(0),
            sessions_opened: AtomicU64::new(0),
            sessions_refused: AtomicU64::new(0),
            sessions_completed: AtomicU64::new(0),
            sessions_cancelled: AtomicU64::new(0),
            sessions_timed_out: AtomicU64::new(0),
            sessions_invalid: AtomicU64::new(0),
            sessions_failed: AtomicU64::new(0),
            sessions_open: AtomicU64::new(0),
            hist: Mutex::new(Histograms {
                ttfc: Histogram::new(LATENCY_BOUNDS_MS),
                step: Histogram::new(LATENCY_BOUNDS_MS),
                batch: Histogram::new(BATCH_BOUNDS),
                rollout: Histogram::new(LATENCY_BOUNDS_MS),
                session_chunk: Histogram::new(LATENCY_BOUNDS_MS),
                first_request: None,
            }),
        }
    }

    fn with_hist(&self, f: impl FnOnce(&mut Histograms)) {
        // A poisoned lock only means a panic elsewhere mid-update; the numbers stay usable.
        let mut h = self.hist.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut h);
    }

    pub fn received(&self) {
        inc(&self.rollouts_received);
        self.with_hist(|h| {
            h.first_request.get_or_insert_with(Instant::now);
        });
    }

    pub fn count(&self, c: &AtomicU64) {
        inc(c);
    }

    pub fn set_queue(&self, queued: usize, active: usize) {
        self.queue_depth.store(queued as u64, Ordering::Relaxed);
        self.active.store(active as u64, Ordering::Relaxed);
    }

    pub fn set_sessions(&self, open: usize) {
        self.sessions_open.store(open as u64, Ordering::Relaxed);
    }

    /// A session's chunk was sent, `ms` after its message arrived.
    pub fn session_chunk(&self, ms: f64) {
        self.with_hist(|h| {
            h.first_request.get_or_insert_with(Instant::now);
            h.session_chunk.observe(ms);
        });
    }

    pub fn step(&self, ms: f64, batch: usize, frames: usize) {
        self.chunks_generated
            .fetch_add(batch as u64, Ordering::Relaxed);
        self.frames_generated
            .fetch_add(frames as u64, Ordering::Relaxed);
        self.with_hist(|h| {
            h.step.observe(ms);
            h.batch.observe(batch as f64);
        });
    }

    pub fn first_chunk(&self, ms: f64) {
        self.with_hist(|h| h.ttfc.observe(ms));
    }

    pub fn rollout_done(&self, ms: f64) {
        self.with_hist(|h| h.rollout.observe(ms));
    }

    pub fn to_pb(&self) -> pb::ServerMetrics {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        let h = self.hist.lock().unwrap_or_else(|p| p.into_inner());
        let frames = get(&self.frames_generated);
        let busy_s = h.first_request.map_or(0.0, |t| t.elapsed().as_secs_f64());
        pb::ServerMetrics {
            uptime_s: self.started.elapsed().as_secs_f64(),
            rollouts_received: get(&self.rollouts_received),
            rollouts_completed: get(&self.rollouts_completed),
            rollouts_invalid: get(&self.rollouts_invalid),
            rollouts_rejected_busy: get(&self.rollouts_rejected_busy),
            rollouts_cancelled: get(&self.rollouts_cancelled),
            rollouts_deadline_exceeded: get(&self.rollouts_deadline_exceeded),
            rollouts_failed: get(&self.rollouts_failed),
            encode_actions_requests: get(&self.encode_actions_requests),
            model_info_requests: get(&self.model_info_requests),
            queue_depth: u32::try_from(get(&self.queue_depth)).unwrap_or(u32::MAX),
            active: u32::try_from(get(&self.active)).unwrap_or(u32::MAX),
            chunks_generated: get(&self.chunks_generated),
            frames_generated: frames,
            frames_per_second: if busy_s > 0.0 {
                frames as f64 / busy_s
            } else {
                0.0
            },
            time_to_first_chunk_ms: Some(h.ttfc.to_pb()),
            step_ms: Some(h.step.to_pb()),
            batch_size: Some(h.batch.to_pb()),
            rollout_ms: Some(h.rollout.to_pb()),
            sessions_opened: get(&self.sessions_opened),
            sessions_refused: get(&self.sessions_refused),
            sessions_completed: get(&self.sessions_completed),
            sessions_cancelled: get(&self.sessions_cancelled),
            sessions_timed_out: get(&self.sessions_timed_out),
            sessions_invalid: get(&self.sessions_invalid),
            sessions_failed: get(&self.sessions_failed),
            sessions_open: u32::try_from(get(&self.sessions_open)).unwrap_or(u32::MAX),
            session_chunk_ms: Some(h.session_chunk.to_pb()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_upper_bounds() {
        let mut h = Histogram::new(&[1.0, 10.0]);
        for v in [0.5, 1.0, 1.5, 10.0, 11.0] {
            h.observe(v);
        }
        assert_eq!(h.counts, vec![2, 2, 1]);
        assert_eq!(h.count, 5);
    }
}
