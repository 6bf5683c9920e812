//! The streaming loader: a deterministic order for a seed whatever the number of workers, exact
//! resumption, every sample seen once per epoch's worth, and held samples bounded by the
//! shuffle buffer and the prefetch, not by the dataset's size.

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use wmunit_data::stream::MakeSamples;
use wmunit_data::{DataError, Stream, StreamConfig};

/// A sample that counts how many of its kind are alive.
struct Counted {
    id: (usize, usize),
    live: Arc<AtomicUsize>,
}

impl Drop for Counted {
    fn drop(&mut self) {
        self.live.fetch_sub(1, Ordering::SeqCst);
    }
}

fn maker(live: Arc<AtomicUsize>, peak: Arc<AtomicUsize>) -> Arc<MakeSamples<Counted>> {
    Arc::new(move |e, positions| {
        Ok(positions
            .iter()
            .map(|&k| {
                let now = live.fetch_add(1, Ordering::SeqCst) + 1;
                peak.fetch_max(now, Ordering::SeqCst);
                Counted {
                    id: (e, k),
                    live: Arc::clone(&live),
                }
            })
            .collect())
    })
}

fn ids(counts: &[usize], config: StreamConfig, start: u64, n: usize) -> Vec<(usize, usize)> {
    let live = Arc::new(AtomicUsize::new(0));
    let peak = Arc::new(AtomicUsize::new(0));
    let mut s = Stream::new(counts.to_vec(), config, start, maker(live, peak)).unwrap();
    (0..n).map(|_| s.next_sample().unwrap().id).collect()
}

fn lengths(n: usize) -> Vec<usize> {
    (0..n).map(|e| [5, 0, 9, 3, 12, 7][e % 6]).collect()
}

#[test]
fn the_order_depends_on_the_seed_only_and_resumes_exactly() {
    let counts = lengths(40);
    let config = StreamConfig {
        seed: 3,
        shuffle_buffer: 32,
        workers: 1,
        prefetch: 2,
    };
    let one = ids(&counts, config, 0, 400);
    let four = ids(
        &counts,
        StreamConfig {
            workers: 4,
            prefetch: 6,
            ..config
        },
        0,
        400,
    );
    assert_eq!(one, four, "the number of workers changed the order");
    let other = ids(&counts, StreamConfig { seed: 4, ..config }, 0, 400);
    assert_ne!(one, other);
    // Resumed after 137 samples (mid-epoch, buffer full): the same continuation.
    assert_eq!(ids(&counts, config, 137, 263), one[137..]);
    // Each epoch's worth of samples covers every position: over three epochs' worth, each
    // appears two to four times, and episodes with no position never.
    let total: usize = counts.iter().sum();
    let many = ids(&counts, config, 0, 3 * total);
    let mut seen = std::collections::HashMap::new();
    for id in &many {
        *seen.entry(*id).or_insert(0) += 1;
    }
    assert_eq!(seen.len(), total);
    assert!(seen.values().all(|&c| (2..=4).contains(&c)), "{seen:?}");
    assert!(many.iter().all(|&(e, _)| counts[e] > 0));
    // Shuffled: consecutive samples seldom come from the same episode.
    let same = many.windows(2).filter(|w| w[0].0 == w[1].0).count();
    assert!(
        same * 5 < many.len(),
        "{same} of {} consecutive pairs share an episode",
        many.len()
    );
}

#[test]
fn held_samples_do_not_grow_with_the_dataset() {
    // The bound holds for 50 episodes and for 5000 (30000 samples): what the stream holds does
    // not grow with the dataset. The peak itself depends on how many prefetched episodes the
    // workers have finished at each step, a matter of thread timing, so only the bound is
    // asserted, not how two runs' peaks compare.
    for episodes in [50, 5000] {
        let live = Arc::new(AtomicUsize::new(0));
        let peak = Arc::new(AtomicUsize::new(0));
        let config = StreamConfig {
            seed: 0,
            shuffle_buffer: 64,
            workers: 2,
            prefetch: 3,
        };
        let mut s = Stream::new(
            lengths(episodes),
            config,
            0,
            maker(live.clone(), peak.clone()),
        )
        .unwrap();
        for _ in 0..2000 {
            drop(s.next_sample().unwrap());
            assert!(s.buffered() <= 64 + 12);
        }
        // Buffer (64) + the episode that overfills it (≤ 12) + the prefetched episodes' samples
        // (3 × 12) + the one being handed out.
        let p = peak.load(Ordering::SeqCst);
        assert!(
            p <= 64 + 12 + 3 * 12 + 1,
            "{episodes} episodes: {p} samples alive at once"
        );
        drop(s);
        assert_eq!(live.load(Ordering::SeqCst), 0, "samples leaked");
    }
}

#[test]
fn a_failing_or_panicking_maker_is_an_error_naming_the_episode() {
    let config = StreamConfig::default();
    let failing: Arc<MakeSamples<usize>> = Arc::new(|e, positions| {
        if e == 2 {
            Err(DataError::invalid(format!("episode {e}: cannot decode")))
        } else {
            Ok(positions.to_vec())
        }
    });
    let mut s = Stream::new(vec![4, 4, 4], config, 0, failing).unwrap();
    let err = (0..100).find_map(|_| s.next_sample().err()).unwrap();
    assert!(err.to_string().contains("episode 2"), "{err}");
    let panicking: Arc<MakeSamples<usize>> = Arc::new(|e, positions| {
        assert!(e != 1, "boom");
        Ok(positions.to_vec())
    });
    let mut s = Stream::new(vec![4, 4, 4], config, 0, panicking).unwrap();
    let err = (0..100).find_map(|_| s.next_sample().err()).unwrap();
    assert!(
        err.to_string().contains("episode 1") && err.to_string().contains("boom"),
        "{err}"
    );
    let short: Arc<MakeSamples<usize>> = Arc::new(|_, _| Ok(vec![0]));
    let mut s = Stream::new(vec![4, 4], config, 0, short).unwrap();
    assert!(s.next_sample().is_err());
    assert!(
        Stream::new(
            vec![0, 0],
            config,
            0,
            Arc::new(|_, p: &[usize]| Ok(p.to_vec()))
        )
        .is_err()
    );
}

#[test]
fn windows_streamed_from_a_dataset_are_the_loaded_episodes_windows() {
    use wmunit_data::lerobot::Version;
    use wmunit_data::tabletop::{Config, GenRequest, Kind, Split, write_dataset};
    use wmunit_data::{LeRobotDataset, LoadedEpisode, Normalizer, Registry, WindowConfig};

    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("humanoid");
    let request = GenRequest {
        out: out.clone(),
        kind: Kind::Humanoid,
        split: Split::Test,
        episodes: 4,
        seed: 2,
        config: Config::default(),
        version: Version::V3_0,
    };
    write_dataset(&request, |_| {}).unwrap();
    let ds = LeRobotDataset::open(&out).unwrap();
    let registry = Registry::builtin();
    let norm = Normalizer::from_stats(
        registry.get("tabletop_humanoid").unwrap(),
        ds.stats.get("observation.state"),
        ds.stats.get("action"),
        ds.modality.as_ref(),
    )
    .unwrap();
    let config = WindowConfig {
        stride: 4,
        ..WindowConfig::default()
    };
    let loaded = LoadedEpisode::load_all(&ds).unwrap();
    let counts = wmunit_data::window_counts(&ds, config).unwrap();
    // Stride 0 is refused by both, with the same message.
    let zero = WindowConfig {
        stride: 0,
        ..config
    };
    let message = "window stride must be positive";
    assert!(wmunit_data::window_counts(&ds, zero).is_err_and(|e| e.to_string().contains(message)));
    let expected: Vec<Vec<_>> = loaded
        .iter()
        .map(|ep| ep.windows(&norm, config).unwrap())
        .collect();
    assert_eq!(counts, expected.iter().map(Vec::len).collect::<Vec<_>>());
    let ds = Arc::new(ds);
    assert!(
        wmunit_data::window_maker(Arc::clone(&ds), norm.clone(), zero)
            .is_err_and(|e| e.to_string().contains(message))
    );
    let make = wmunit_data::window_maker(Arc::clone(&ds), norm, config).unwrap();
    let stream_config = StreamConfig {
        seed: 1,
        shuffle_buffer: 16,
        workers: 2,
        prefetch: 2,
    };
    let mut s = Stream::new(counts.clone(), stream_config, 0, make).unwrap();
    let total: usize = counts.iter().sum();
    let mut seen = std::collections::HashSet::new();
    for _ in 0..total {
        let w = s.next_sample().unwrap();
        let e = loaded
            .iter()
            .position(|l| l.episode.index == w.episode)
            .unwrap();
        assert_eq!(
            w,
            expected[e][w.t / config.stride],
            "episode {e} row {}",
            w.t
        );
        seen.insert((w.episode, w.t));
    }
    // One epoch's worth covers most windows (the buffer still holds up to 16 + one episode's).
    assert!(seen.len() + 16 + 16 >= total, "{} of {total}", seen.len());
}
