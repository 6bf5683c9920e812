//! Writing and reading LeRobot datasets: round trips, both versions, and clear errors on
//! malformed datasets.

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

use std::path::Path;

use wmunit_data::lerobot::{
    DatasetSpec, DatasetWriter, EpisodeData, LeRobotDataset, Table, Version,
};
use wmunit_data::{LoadedEpisode, Normalizer, Registry, UNIFIED_DIM, WindowConfig};
use wmunit_video::{Frame, Video};

const KEY: &str = "observation.images.top";

fn spec(version: Version) -> DatasetSpec {
    DatasetSpec {
        version,
        robot_type: "tabletop_humanoid".into(),
        fps: 10.0,
        state_names: (0..5).map(|i| format!("s{i}")).collect(),
        action_names: (0..5).map(|i| format!("a{i}")).collect(),
        videos: vec![(KEY.into(), 32, 48)],
        chunks_size: 2,
        split: "train".into(),
    }
}

/// Frames with a moving bright square, so frame alignment is visible after lossy coding.
fn video(n: usize) -> Video {
    let frames = (0..n)
        .map(|t| {
            Frame::from_fn(48, 32, |x, y| {
                let on = (x as usize / 4 == t % 12) && y < 16;
                if on {
                    image::Rgb([250, 250, 250])
                } else {
                    image::Rgb([20, 40, 60])
                }
            })
        })
        .collect();
    Video::new(frames, 10.0).unwrap()
}

fn psnr(a: &Frame, b: &Frame) -> f64 {
    let mse = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
        .sum::<f64>()
        / a.as_raw().len() as f64;
    10.0 * (255.0f64.powi(2) / mse.max(1e-12)).log10()
}

fn episode(n: usize, k: f32) -> EpisodeData {
    EpisodeData {
        task: format!("task {}", k as i32 % 2),
        state: (0..n * 5).map(|i| k + i as f32 * 0.01).collect(),
        action: (0..n * 5).map(|i| -k + i as f32 * 0.02).collect(),
        videos: vec![video(n)],
    }
}

fn write(root: &Path, version: Version, lengths: &[usize]) {
    let mut w = DatasetWriter::create(root, spec(version)).unwrap();
    for (i, &n) in lengths.iter().enumerate() {
        assert_eq!(w.add_episode(&episode(n, i as f32)).unwrap(), i);
    }
    w.finish().unwrap();
}

#[test]
fn round_trip_both_versions() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("v20"), dir.path().join("v21"));
    write(&a, Version::V2_0, &[20, 17, 25]);
    write(&b, Version::V2_1, &[20, 17, 25]);
    assert!(b.join("meta/episodes_stats.jsonl").is_file() && !b.join("meta/stats.json").exists());
    assert!(a.join("meta/stats.json").is_file());
    // Chunking: chunks_size 2 puts episode 2 in chunk 1.
    assert!(b.join("data/chunk-001/episode_000002.parquet").is_file());
    assert!(
        b.join(format!("videos/chunk-001/{KEY}/episode_000002.mp4"))
            .is_file()
    );
    let (da, db) = (
        LeRobotDataset::open(&a).unwrap(),
        LeRobotDataset::open(&b).unwrap(),
    );
    assert_eq!(db.info.total_frames, 62);
    assert_eq!(db.info.total_chunks, Some(2));
    assert_eq!(db.tasks.len(), 2);
    for ds in [&da, &db] {
        let ep = ds.episode(1).unwrap();
        let want = episode(17, 1.0);
        assert_eq!(ep.state, want.state);
        assert_eq!(ep.action, want.action);
        assert_eq!(ep.len(), 17);
        assert_eq!(ep.tasks, vec!["task 1".to_string()]);
        assert!((ep.timestamp[16] - 1.6).abs() < 1e-6);
        let frames = ds.frames(&ep, KEY).unwrap();
        assert_eq!(frames.len(), 17);
        // The bright square is where frame t put it (H.264 is lossy, the layout is not).
        for (t, f) in frames.iter().enumerate() {
            let x = (t % 12) as u32 * 4 + 1;
            assert!(f.get_pixel(x, 4).0[0] > 180, "frame {t}");
        }
    }
    // v2.0's stats.json equals the aggregate of v2.1's per-episode stats.
    for key in ["observation.state", "action"] {
        let (sa, sb) = (&da.stats[key], &db.stats[key]);
        for i in 0..5 {
            assert!((sa.mean[i] - sb.mean[i]).abs() < 1e-9 && (sa.std[i] - sb.std[i]).abs() < 1e-9);
            assert_eq!((sa.min[i], sa.max[i]), (sb.min[i], sb.max[i]));
        }
    }
    let img = &db.stats[KEY];
    assert!(img.image_layout && img.mean.len() == 3);
}

#[test]
fn v3_shares_files_rolls_over_and_reads_back_like_v2() {
    let dir = tempfile::tempdir().unwrap();
    let (v3, v2) = (dir.path().join("v30"), dir.path().join("v21"));
    let lengths = [20, 17, 25, 9, 12];
    // Limits small enough that both kinds of file roll over part way (a few kB per episode).
    let mut w = DatasetWriter::create(&v3, spec(Version::V3_0))
        .unwrap()
        .file_size_limits(0.005, 0.0008);
    for (i, &n) in lengths.iter().enumerate() {
        w.add_episode(&episode(n, i as f32)).unwrap();
    }
    w.finish().unwrap();
    write(&v2, Version::V2_1, &lengths);
    for f in ["meta/info.json", "meta/tasks.parquet", "meta/stats.json"] {
        assert!(v3.join(f).is_file(), "{f}");
    }
    assert!(
        v3.join("meta/episodes/chunk-000/file-000.parquet")
            .is_file()
    );
    assert!(
        !v3.join("meta/episodes.jsonl").exists()
            && !v3.join("data/chunk-000/episode_000000.parquet").exists()
    );
    let (d3, d2) = (
        LeRobotDataset::open(&v3).unwrap(),
        LeRobotDataset::open(&v2).unwrap(),
    );
    assert_eq!(d3.info.codebase_version, "v3.0");
    assert_eq!((d3.info.total_chunks, d3.info.total_videos), (None, None));
    assert_eq!(d3.tasks, d2.tasks);
    // Shared files: several episodes per file, and more than one file of each kind, numbered
    // with chunks_size 2 files per chunk folder.
    let data_files: std::collections::BTreeSet<_> = d3
        .locations
        .values()
        .map(|l| (l.data_chunk, l.data_file))
        .collect();
    let video_files: std::collections::BTreeSet<_> = d3
        .locations
        .values()
        .map(|l| (l.videos[KEY].chunk, l.videos[KEY].file))
        .collect();
    assert!(
        data_files.len() > 1 && data_files.len() < lengths.len(),
        "{data_files:?}"
    );
    assert!(
        video_files.len() > 1 && video_files.len() < lengths.len(),
        "{video_files:?}"
    );
    assert!(video_files.contains(&(1, 0)) || data_files.contains(&(1, 0)));
    let mut start = 0;
    for (e, &n) in lengths.iter().enumerate() {
        let loc = &d3.locations[&e];
        assert_eq!((loc.from_index, loc.to_index), (start, start + n as i64));
        start += n as i64;
        let (a, b) = (d3.episode(e).unwrap(), d2.episode(e).unwrap());
        assert_eq!(a, b, "episode {e}");
        assert!(
            (a.timestamp[0]).abs() < 1e-9,
            "timestamps restart per episode"
        );
        // Frames decoded from the episode's own keyframe in the shared file: each is its own
        // source frame (the encoder's rate control carries over between episodes, so the
        // pictures are not bit-equal to the v2.1 file's), not a neighbour.
        let frames = d3.frames(&a, KEY).unwrap();
        assert_eq!(frames.len(), n);
        let source = video(n);
        for (t, f) in frames.iter().enumerate() {
            let own = psnr(f, &source.frames()[t]);
            assert!(own > 30.0, "episode {e} frame {t}: {own:.1} dB");
            for u in [t.wrapping_sub(1), t + 1] {
                if let Some(other) = source.frames().get(u) {
                    assert!(
                        psnr(f, other) < own,
                        "episode {e} frame {t} looks like frame {u}"
                    );
                }
            }
        }
    }
    // Whole-dataset statistics equal v2.1's aggregate; v3.0 adds quantiles.
    for key in ["observation.state", "action", KEY] {
        let (a, b) = (&d3.stats[key], &d2.stats[key]);
        for i in 0..a.mean.len() {
            assert!((a.mean[i] - b.mean[i]).abs() < 1e-9 && (a.std[i] - b.std[i]).abs() < 1e-9);
        }
        assert_eq!(a.count, Some(83));
        let (q01, q50, q99) = (
            &a.quantiles["q01"],
            &a.quantiles["q50"],
            &a.quantiles["q99"],
        );
        for i in 0..a.mean.len() {
            assert!(
                a.min[i] <= q01[i] && q01[i] <= q50[i] && q50[i] <= q99[i] && q99[i] <= a.max[i]
            );
        }
    }
    // Episode rows through the `index` column of a shared file: only the episode's rows.
    let table = d3.episode_table(3).unwrap();
    assert_eq!(table.rows(), 9);
    // A frame range check: episode 2's span starts where episode 1's ended when they share a file.
    let (s1, s2) = (d3.locations[&1].videos[KEY], d3.locations[&2].videos[KEY]);
    if (s1.chunk, s1.file) == (s2.chunk, s2.file) {
        assert!((s2.from_timestamp - s1.to_timestamp).abs() < 1e-9);
    } else {
        assert_eq!(s2.from_timestamp, 0.0);
    }
}

#[test]
fn v3_metadata_errors_name_the_file_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("v30");
    let mut w = DatasetWriter::create(&root, spec(Version::V3_0)).unwrap();
    w.add_episode(&episode(6, 0.0)).unwrap();
    w.finish().unwrap();
    // total_episodes disagreeing with meta/episodes/.
    let info_path = root.join("meta/info.json");
    let info = std::fs::read_to_string(&info_path).unwrap();
    std::fs::write(
        &info_path,
        info.replace("\"total_episodes\": 1", "\"total_episodes\": 2"),
    )
    .unwrap();
    let err = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(
        err.contains("info.json") && err.contains("meta/episodes/"),
        "{err}"
    );
    std::fs::write(&info_path, &info).unwrap();
    // No episodes metadata at all.
    std::fs::remove_dir_all(root.join("meta/episodes")).unwrap();
    let err = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(err.contains("meta/episodes"), "{err}");
}

#[test]
fn windows_and_rollout_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, Version::V2_1, &[40]);
    let ds = LeRobotDataset::open(&root).unwrap();
    let registry = Registry::builtin();
    let e = registry.get("tabletop_humanoid").unwrap();
    let norm = Normalizer::from_stats(
        e,
        ds.stats.get("observation.state"),
        ds.stats.get("action"),
        None,
    )
    .unwrap();
    let ep = LoadedEpisode::load(&ds, 0, KEY).unwrap();
    let windows = ep
        .windows(
            &norm,
            WindowConfig {
                horizon: 16,
                goal_offset: 8,
                stride: 4,
            },
        )
        .unwrap();
    assert_eq!(windows.len(), 10);
    let w = &windows[9]; // t = 36: actions clamp at the last row, the goal frame too
    assert_eq!((w.t, w.embodiment_id), (36, 11));
    assert_eq!(w.actions.len(), 16 * UNIFIED_DIM);
    assert_eq!(
        &w.actions[3 * UNIFIED_DIM..3 * UNIFIED_DIM + 5],
        &w.actions[15 * UNIFIED_DIM..15 * UNIFIED_DIM + 5]
    );
    assert_eq!(w.goal, ep.frames[39]);
    assert!(w.actions[5..UNIFIED_DIM].iter().all(|&v| v == 0.0));
    assert_eq!(w.action_mask.iter().filter(|&&m| m).count(), 16 * 5);
    // The state is sin/cos of 4 joints + the normalised gripper: 9 encoded dims.
    assert!(w.state[9..].iter().all(|&v| v == 0.0) && w.state[8] != 0.0);
    let chunks = ep.rollout_chunks(&norm, 12, 10).unwrap();
    assert_eq!(chunks.len(), 3); // 39 transitions hold three whole chunks of 12
    assert_eq!(chunks[1].start, 12);
    assert_eq!(chunks[1].frames.len(), 13);
    assert_eq!(chunks[1].frames[0], ep.frames[12]);
    assert_eq!(chunks[1].raw_actions[..5], *ep.episode.action_at(12));
    let decoded = norm
        .decode_action(&chunks[1].actions[..UNIFIED_DIM])
        .unwrap();
    for (a, b) in decoded.iter().zip(ep.episode.action_at(12)) {
        assert!((a - b).abs() < 1e-5);
    }
}

fn expect_err(root: &Path, episode: usize, needles: &[&str]) {
    let ds = LeRobotDataset::open(root).unwrap();
    let err = ds.episode(episode).unwrap_err().to_string();
    for n in needles {
        assert!(err.contains(n), "`{err}` lacks `{n}`");
    }
}

#[test]
fn malformed_datasets_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, Version::V2_1, &[12, 12]);
    // Refuses to overwrite.
    let err = DatasetWriter::create(&root, spec(Version::V2_1))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("already exists"), "{err}");

    // A table whose column is dropped.
    let file = root.join("data/chunk-000/episode_000001.parquet");
    let mut table = Table::read(&file).unwrap();
    table.columns.retain(|(n, _)| n != "action");
    table.write(&file).unwrap();
    expect_err(&root, 1, &["episode_000001.parquet", "`action`", "missing"]);

    // Wrong width against info.json.
    let mut table = Table::read(&root.join("data/chunk-000/episode_000000.parquet")).unwrap();
    if let Some((_, wmunit_data::lerobot::Column::Float { width, data, .. })) = table
        .columns
        .iter_mut()
        .find(|(n, _)| n == "observation.state")
    {
        *width = 4;
        data.truncate(12 * 4);
    }
    table
        .write(&root.join("data/chunk-000/episode_000000.parquet"))
        .unwrap();
    expect_err(&root, 0, &["observation.state", "4 values per row", "[5]"]);

    // Truncated parquet file.
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() / 2]).unwrap();
    expect_err(&root, 1, &["episode_000001.parquet"]);

    // Episode count mismatch and bad JSON lines.
    let episodes = root.join("meta/episodes.jsonl");
    let text = std::fs::read_to_string(&episodes).unwrap();
    std::fs::write(&episodes, text.lines().next().unwrap()).unwrap();
    let err = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(
        err.contains("total_episodes") && err.contains("lists 1"),
        "{err}"
    );
    std::fs::write(&episodes, format!("{text}{{not json\n")).unwrap();
    let err = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(
        err.contains("episodes.jsonl") && err.contains("line 3"),
        "{err}"
    );

    // Unsupported version.
    let info = root.join("meta/info.json");
    let text = std::fs::read_to_string(&info)
        .unwrap()
        .replace("\"v2.1\"", "\"v4.0\"");
    std::fs::write(&info, text).unwrap();
    let err = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(
        err.contains("codebase_version") && err.contains("v4.0"),
        "{err}"
    );
    assert!(
        LeRobotDataset::open(dir.path())
            .unwrap_err()
            .to_string()
            .contains("no meta/info.json")
    );
}

#[test]
fn writer_rejects_bad_episodes_and_leaves_no_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let mut w = DatasetWriter::create(&root, spec(Version::V2_1)).unwrap();
    let mut bad = episode(10, 0.0);
    bad.action.pop();
    assert!(
        w.add_episode(&bad)
            .unwrap_err()
            .to_string()
            .contains("action has 49 values")
    );
    let mut bad = episode(10, 0.0);
    bad.state[3] = f32::NAN;
    assert!(
        w.add_episode(&bad)
            .unwrap_err()
            .to_string()
            .contains("non-finite")
    );
    let mut bad = episode(10, 0.0);
    bad.videos = vec![video(9)];
    assert!(
        w.add_episode(&bad)
            .unwrap_err()
            .to_string()
            .contains("9 frames")
    );
    drop(w);
    assert!(
        !root.exists(),
        "an unfinished dataset never appears under its final name"
    );
}

#[test]
fn misaligned_timestamps_are_rejected() {
    let frames: Vec<Frame> = (0..5).map(|_| Frame::new(4, 4)).collect();
    let p = Path::new("ep.mp4");
    assert!(wmunit_data::lerobot::align_frames(p, frames.clone(), &[0.0, 0.1, 0.2], 10.0).is_ok());
    let err =
        wmunit_data::lerobot::align_frames(p, frames.clone(), &[0.0, 0.15], 10.0).unwrap_err();
    assert!(
        err.to_string().contains("row 1") && err.to_string().contains("between frames"),
        "{err}"
    );
    let err = wmunit_data::lerobot::align_frames(p, frames, &[0.0, 0.9], 10.0).unwrap_err();
    assert!(err.to_string().contains("the video has 5 frames"), "{err}");
}
