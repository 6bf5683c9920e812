//! Reads a LeRobot v3.0 dataset written by LeRobot itself (`LeRobotDataset.create` /
//! `add_frame` / `save_episode` / `finalize`, two H.264 cameras with B-frames whose shared files
//! roll over at different episodes), made by `tools/make_lerobot_v3_fixture.py`, and compares it
//! with the values that script recorded (PyAV's decoding for the frames).

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

use std::path::PathBuf;

use wmunit_data::LeRobotDataset;

const CAMERAS: [&str; 2] = ["observation.images.front", "observation.images.wrist"];

fn fixture() -> (LeRobotDataset, serde_json::Value) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let ds = LeRobotDataset::open(&dir.join("lerobot_v30_arm")).unwrap();
    let expected = std::fs::read_to_string(dir.join("lerobot_v30_arm_expected.json")).unwrap();
    (ds, serde_json::from_str(&expected).unwrap())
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

#[test]
fn frames_match_pyav_in_shared_rolled_over_files() {
    let (ds, expected) = fixture();
    // The fixture's point: several episodes per file, and files rolling over per camera.
    for key in CAMERAS {
        let files: std::collections::BTreeSet<_> = ds
            .locations
            .values()
            .map(|l| (l.videos[key].chunk, l.videos[key].file))
            .collect();
        assert!(
            files.len() > 1 && files.len() < ds.len(),
            "{key}: {files:?}"
        );
    }
    let (mut worst, mut total, mut cells): (f64, f64, usize) = (0.0, 0.0, 0);
    for (e, want) in expected["episodes"].as_array().unwrap().iter().enumerate() {
        let ep = ds.episode(e).unwrap();
        for key in CAMERAS {
            let frames = ds.frames(&ep, key).unwrap();
            let blocks = want["blocks"][key].as_array().unwrap();
            assert_eq!(frames.len(), blocks.len());
            for (t, (frame, block)) in frames.iter().zip(blocks).enumerate() {
                // 8×8 block means of our decoding against PyAV's (libavcodec's H.264, its own
                // YUV→RGB): equal pictures up to the colour conversion's rounding.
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
        }
    }
    let mean = total / cells as f64;
    eprintln!("block-mean difference from PyAV: mean {mean:.3}, largest {worst:.3} levels");
    // The same bound as the video crate's own check against ffmpeg (its YUV→RGB rounds differently).
    assert!(mean < 1.5, "mean difference {mean:.3} levels");
}
