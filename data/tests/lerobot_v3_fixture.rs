//! Reads a LeRobot v3.0 dataset written by LeRobot itself (`LeRobotDataset.create` /
//! `add_frame` / `save_episode` / `finalize`, two H.264 cameras with B-frames whose shared files
//! roll over at different episodes), made by `tools/make_lerobot_v3_fixture.py`, and compares it
//! with the values that script recorded (PyAV's decoding for the frames).

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

use std::path::PathBuf;

use sha2::{Digest, Sha256};
use wmunit_data::LeRobotDataset;
use wmunit_video::read_mp4_yuv420;

const CAMERAS: [&str; 2] = ["observation.images.front", "observation.images.wrist"];

fn open(name: &str) -> (LeRobotDataset, serde_json::Value) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let ds = LeRobotDataset::open(&dir.join(name)).unwrap();
    let expected = std::fs::read_to_string(dir.join(format!("{name}_expected.json"))).unwrap();
    (ds, serde_json::from_str(&expected).unwrap())
}

fn fixture() -> (LeRobotDataset, serde_json::Value) {
    open("lerobot_v30_arm")
}

fn rows(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .flat_map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
        })
        .collect()
}

#[test]
fn episodes_tasks_and_rows_are_lerobots() {
    let (ds, expected) = fixture();
    let episodes = expected["episodes"].as_array().unwrap();
    assert_eq!(ds.info.codebase_version, "v3.0");
    assert_eq!(ds.len(), episodes.len());
    let tasks: Vec<&str> = ds.tasks.iter().map(|t| t.task.as_str()).collect();
    assert_eq!(tasks, ["push the red block left", "lift the green block"]);
    let mut all_states = Vec::new();
    for (e, want) in episodes.iter().enumerate() {
        let ep = ds.episode(e).unwrap();
        assert_eq!(ep.len() as u64, want["length"].as_u64().unwrap());
        assert_eq!(ep.tasks, [want["task"].as_str().unwrap()]);
        // Bit-equal: float32 written by LeRobot, float32 read here.
        assert_eq!(ep.state, rows(&want["state"]), "episode {e} state");
        assert_eq!(ep.action, rows(&want["action"]), "episode {e} action");
        assert_eq!(ep.timestamp[0], 0.0, "v3.0 timestamps restart per episode");
        all_states.extend(ep.state.iter().map(|&v| f64::from(v)));
    }
    // meta/stats.json as LeRobot aggregated it: the mean over every frame, and its quantiles.
    let stats = &ds.stats["observation.state"];
    let frames = all_states.len() / 6;
    assert_eq!(stats.count, Some(frames as u64));
    for d in 0..6 {
        let mean = (0..frames).map(|r| all_states[r * 6 + d]).sum::<f64>() / frames as f64;
        assert!((stats.mean[d] - mean).abs() < 1e-6, "mean[{d}]");
        let (q01, q99) = (stats.quantiles["q01"][d], stats.quantiles["q99"][d]);
        assert!(stats.min[d] - 1e-6 <= q01 && q01 <= q99 && q99 <= stats.max[d] + 1e-6);
    }
    assert!(ds.stats[CAMERAS[0]].image_layout);
}

/// Every episode's frames of `cameras` against PyAV's: 8×8 block means of the RGB within the
/// YUV→RGB rounding difference, and (with `exact_yuv`) the decoded planes bit-equal.
fn frames_match_pyav(
    ds: &LeRobotDataset,
    expected: &serde_json::Value,
    cameras: &[&str],
    exact_yuv: bool,
) {
    // The fixtures' point: several episodes per file, and files rolling over.
    for key in cameras {
        let files: std::collections::BTreeSet<_> = ds
            .locations
            .values()
            .map(|l| (l.videos[*key].chunk, l.videos[*key].file))
            .collect();
        assert!(
            files.len() > 1 && files.len() < ds.len(),
            "{key}: {files:?}"
        );
    }
    let (mut worst, mut total, mut cells): (f64, f64, usize) = (0.0, 0.0, 0);
    for (e, want) in expected["episodes"].as_array().unwrap().iter().enumerate() {
        let ep = ds.episode(e).unwrap();
        for &key in cameras {
            let frames = ds.frames(&ep, key).unwrap();
            let blocks = want["blocks"][key].as_array().unwrap();
            assert_eq!(frames.len(), blocks.len());
            for (t, (frame, block)) in frames.iter().zip(blocks).enumerate() {
                for (by, row) in block.as_array().unwrap().iter().enumerate() {
                    for (bx, cell) in row.as_array().unwrap().iter().enumerate() {
                        for c in 0..3 {
                            let mut sum = 0.0;
                            for y in 0..8 {
                                for x in 0..8 {
                                    let px = frame.get_pixel(bx as u32 * 8 + x, by as u32 * 8 + y);
                                    sum += f64::from(px.0[c]);
                                }
                            }
                            let d = (sum / 64.0 - cell[c].as_f64().unwrap()).abs();
                            assert!(
                                d < 3.0,
                                "episode {e} {key} frame {t} block ({bx}, {by}): {d:.2}"
                            );
                            worst = worst.max(d);
                            (total, cells) = (total + d, cells + 1);
                        }
                    }
                }
            }
            if exact_yuv {
                // The decoder's own output, bit for bit: rav1d against libdav1d.
                let span = ds.locations[&e].videos[key];
                let path = ds.video_path(e, key).unwrap();
                let start = (span.from_timestamp * ds.info.fps).round() as usize;
                let planes = read_mp4_yuv420(&path, start + frames.len()).unwrap();
                let hashes = want["yuv_sha256"][key].as_array().unwrap();
                for (t, h) in hashes.iter().enumerate() {
                    let ours = format!("{:x}", Sha256::digest(&planes[start + t]));
                    assert_eq!(
                        ours,
                        h.as_str().unwrap(),
                        "episode {e} {key} frame {t}: planes differ"
                    );
                }
            }
        }
    }
    let mean = total / cells as f64;
    eprintln!("block-mean difference from PyAV: mean {mean:.3}, largest {worst:.3} levels");
    // The same bound as the video crate's own check against ffmpeg (its YUV→RGB rounds differently).
    assert!(mean < 1.5, "mean difference {mean:.3} levels");
}

#[test]
fn frames_match_pyav_in_shared_rolled_over_files() {
    // libx264 with B-frames, decoded from the last closed group's keyframe.
    let (ds, expected) = fixture();
    frames_match_pyav(&ds, &expected, &CAMERAS, false);
}

#[test]
fn av1_decodes_in_process_bit_equal_to_libdav1d() {
    // LeRobot's default codec (SVT-AV1), in shared files, without any ffmpeg.
    let (ds, expected) = open("lerobot_v30_arm_av1");
    assert_eq!(expected["vcodec"], "libsvtav1");
    for (e, want) in expected["episodes"].as_array().unwrap().iter().enumerate() {
        let ep = ds.episode(e).unwrap();
        assert_eq!(ep.state, rows(&want["state"]), "episode {e} state");
    }
    frames_match_pyav(&ds, &expected, &CAMERAS[..1], true);
}
