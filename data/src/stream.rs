//! Training samples streamed from datasets larger than memory.
//!
//! A [`Stream`] hands out samples in an order that is a pure function of the seed and of each
//! episode's number of sample positions: episodes are read in a fresh seeded permutation every
//! epoch, each read-in episode puts all its positions into a shuffle buffer of bounded size, and
//! every sample is drawn from that buffer with a seeded generator. Because the order needs no
//! decoded data, resuming at sample `n` replays `n` draws on indices alone and decodes only the
//! episodes whose samples are still in the buffer. Decoding runs on worker threads, a bounded
//! number of episodes ahead of need, so what is held at once is the buffer's samples plus the
//! episodes in flight, however large the dataset.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, Sender, channel};

use crate::DataError;
use crate::rng::Rng;

/// How a [`Stream`] orders and prefetches samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamConfig {
    pub seed: u64,
    /// Samples held in the shuffle buffer (a read-in episode may overfill it by its own count).
    pub shuffle_buffer: usize,
    /// Threads decoding episodes.
    pub workers: usize,
    /// Episodes decoded ahead of the one the buffer needs next.
    pub prefetch: usize,
}

impl Default for StreamConfig {
    fn default() -> Self {
        StreamConfig {
            seed: 0,
            shuffle_buffer: 1024,
            workers: 2,
            prefetch: 4,
        }
    }
}

/// Makes the samples at `positions` of episode `episode` (decoding it once for all of them).
pub type MakeSamples<T> = dyn Fn(usize, &[usize]) -> Result<Vec<T>, DataError> + Send + Sync;

/// An episode's made samples, by position, or why they could not be made.
type Made<T> = Result<Vec<(usize, T)>, DataError>;

/// The sample order in index space: `(episode, position)` pairs, no data.
#[derive(Debug, Clone)]
struct Plan {
    /// Sample positions per episode; episodes with none are never read.
    counts: Vec<usize>,
    readable: Vec<usize>,
    seed: u64,
    capacity: usize,
    /// Episodes read in so far (across epochs).
    reads: u64,
    epoch_order: (u64, Vec<usize>),
    /// `(read position, episode, sample position)`: an episode read again in a later epoch
    /// while samples of its earlier read wait is told apart by its read position.
    buffer: Vec<(u64, usize, usize)>,
    draws: Rng,
}

impl Plan {
    fn new(counts: Vec<usize>, seed: u64, capacity: usize) -> Plan {
        let readable = (0..counts.len()).filter(|&e| counts[e] > 0).collect();
        Plan {
            counts,
            readable,
            seed,
            capacity: capacity.max(1),
            reads: 0,
            epoch_order: (u64::MAX, Vec::new()),
            buffer: Vec::new(),
            draws: Rng::derive(seed, "stream-draws", 0),
        }
    }

    /// The episode read at read position `r`: epoch `r / E` is a seeded permutation.
    fn episode_at(&mut self, r: u64) -> usize {
        let n = self.readable.len() as u64;
        let epoch = r / n;
        if self.epoch_order.0 != epoch {
            let mut order = self.readable.clone();
            let mut rng = Rng::derive(self.seed, "stream-epoch", epoch);
            for i in (1..order.len()).rev() {
                order.swap(i, rng.below(i + 1));
            }
            self.epoch_order = (epoch, order);
        }
        self.epoch_order.1[(r % n) as usize]
    }

    /// The next sample; `read` gets each episode the buffer reads in first, with its read
    /// position.
    fn next(&mut self, read: &mut dyn FnMut(u64, usize)) -> (u64, usize, usize) {
        while self.buffer.len() < self.capacity {
            let r = self.reads;
            let e = self.episode_at(r);
            self.reads += 1;
            read(r, e);
            self.buffer.extend((0..self.counts[e]).map(|k| (r, e, k)));
        }
        let j = self.draws.below(self.buffer.len());
        self.buffer.swap_remove(j)
    }
}

/// An endless, deterministic, resumable stream of samples made by worker threads.
pub struct Stream<T: Send + 'static> {
    plan: Plan,
    config: StreamConfig,
    make: Arc<MakeSamples<T>>,
    pool: rayon::ThreadPool,
    /// Samples of the buffer's entries, by `(read position, sample position)`.
    ready: HashMap<(u64, usize), T>,
    /// Jobs submitted, by read position, and results that came early.
    submitted: u64,
    arrived: BTreeMap<u64, Made<T>>,
    results: Receiver<(u64, Made<T>)>,
    sender: Sender<(u64, Made<T>)>,
    /// Jobs submitted whose results have not been received yet.
    in_flight: usize,
    emitted: u64,
}

impl<T: Send + 'static> Stream<T> {
    /// A stream over episodes with `counts[e]` sample positions each, starting after `start`
    /// samples (0 for a fresh run; a checkpoint's [`Stream::position`] to resume exactly).
    pub fn new(
        counts: Vec<usize>,
        config: StreamConfig,
        start: u64,
        make: Arc<MakeSamples<T>>,
    ) -> Result<Stream<T>, DataError> {
        if counts.iter().all(|&c| c == 0) {
            return Err(DataError::invalid(
                "no episode has a sample position (episodes too short for the window?)",
            ));
        }
        if config.workers == 0 {
            return Err(DataError::invalid("the stream needs at least one worker"));
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(config.workers)
            .thread_name(|i| format!("stream-worker-{i}"))
            .build()
            .map_err(|e| DataError::invalid(format!("cannot start the stream's workers: {e}")))?;
        let (sender, results) = channel();
        let mut plan = Plan::new(counts, config.seed, config.shuffle_buffer);
        // Replay the draws already made, on indices only.
        for _ in 0..start {
            plan.next(&mut |_, _| {});
        }
        let mut stream = Stream {
            submitted: plan.reads,
            plan,
            config,
            make,
            pool,
            ready: HashMap::new(),
            arrived: BTreeMap::new(),
            results,
            sender,
            in_flight: 0,
            emitted: start,
        };
        stream.refill_after_resume()?;
        Ok(stream)
    }

    /// Samples handed out so far (what a checkpoint stores to resume).
    pub fn position(&self) -> u64 {
        self.emitted
    }

    /// Samples held now: the shuffle buffer's (the bound on what the stream keeps besides the
    /// episodes in flight).
    pub fn buffered(&self) -> usize {
        self.ready.len()
    }

    /// The next sample.
    pub fn next_sample(&mut self) -> Result<T, DataError> {
        let mut reads = Vec::new();
        let (r, e, k) = self.plan.next(&mut |read, _| reads.push(read));
        for read in reads {
            self.top_up(read);
            for (k, sample) in self.wait_for(read)? {
                self.ready.insert((read, k), sample);
            }
        }
        self.emitted += 1;
        self.ready.remove(&(r, k)).ok_or_else(|| {
            DataError::invalid(format!(
                "episode {e}: sample position {k} was not made (the sample maker returned fewer samples than asked)"
            ))
        })
    }

    /// Submits the episodes up to `prefetch` read positions past `r`.
    fn top_up(&mut self, r: u64) {
        let until = r + 1 + self.config.prefetch as u64;
        while self.submitted < until {
            let pos = self.submitted;
            let e = self.plan.episode_at(pos);
            let positions: Vec<usize> = (0..self.plan.counts[e]).collect();
            self.submit(pos, e, positions);
            self.submitted += 1;
        }
    }

    fn submit(&mut self, key: u64, episode: usize, positions: Vec<usize>) {
        self.in_flight += 1;
        let make = Arc::clone(&self.make);
        let sender = self.sender.clone();
        self.pool.spawn(move || {
            // A panicking maker becomes an error naming the episode, not an abort.
            let made = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                make(episode, &positions)
            }))
            .unwrap_or_else(|payload| {
                let why = payload
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_default();
                Err(DataError::invalid(format!(
                    "episode {episode}: making its samples panicked: {why}"
                )))
            })
            .and_then(|samples| {
                if samples.len() == positions.len() {
                    Ok(positions.into_iter().zip(samples).collect())
                } else {
                    Err(DataError::invalid(format!(
                        "episode {episode}: {} samples made for {} positions",
                        samples.len(),
                        positions.len()
                    )))
                }
            });
            // The stream may be gone; then nobody needs the result.
            let _ = sender.send((key, made));
        });
    }

    fn wait_for(&mut self, key: u64) -> Made<T> {
        loop {
            if let Some(done) = self.arrived.remove(&key) {
                return done;
            }
            let (k, made) = self
                .results
                .recv()
                .map_err(|_| DataError::invalid("the stream's workers stopped"))?;
            self.in_flight -= 1;
            self.arrived.insert(k, made);
        }
    }

    /// After a replay the buffer holds entries whose samples were never made: make them, one
    /// job per read still in the buffer (keyed by its read position, below every key
    /// [`Stream::top_up`] submits).
    fn refill_after_resume(&mut self) -> Result<(), DataError> {
        let mut by_read: BTreeMap<u64, (usize, Vec<usize>)> = BTreeMap::new();
        for &(r, e, k) in &self.plan.buffer {
            by_read.entry(r).or_insert((e, Vec::new())).1.push(k);
        }
        let reads: Vec<u64> = by_read.keys().copied().collect();
        for (&r, (e, ks)) in &by_read {
            self.submit(r, *e, ks.clone());
        }
        for r in reads {
            for (k, sample) in self.wait_for(r)? {
                self.ready.insert((r, k), sample);
            }
        }
        Ok(())
    }
}

/// Dropping a stream waits for its workers' jobs in flight (at most `prefetch` episodes) and
/// drops their samples, so nothing the stream made outlives it on a detached worker.
impl<T: Send + 'static> Drop for Stream<T> {
    fn drop(&mut self) {
        while self.in_flight > 0 && self.results.recv().is_ok() {
            self.in_flight -= 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_reads_each_epoch_once_in_a_fresh_order() {
        let mut plan = Plan::new(vec![3, 0, 2, 4], 1, 2);
        let mut reads = Vec::new();
        for _ in 0..27 {
            plan.next(&mut |_, e| reads.push(e));
        }
        // Episode 1 has no positions and is never read; every epoch reads the other three once.
        for epoch in reads.chunks(3).filter(|c| c.len() == 3) {
            let mut sorted = epoch.to_vec();
            sorted.sort_unstable();
            assert_eq!(sorted, [0, 2, 3]);
        }
        let epochs: Vec<&[usize]> = reads.chunks(3).collect();
        assert!(epochs.windows(2).any(|w| w[0] != w[1]), "{reads:?}");
    }
}
