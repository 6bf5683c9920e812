//! Reads a dataset written the way LeRobot writes it (HF `datasets` parquet, numpy statistics,
//! GR00T's modality.json, H.264 and AV1 cameras), made by `tools/make_lerobot_fixture.py`,
//! and compares against the values that script recorded.

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

use std::path::PathBuf;

use wmunit_data::{LeRobotDataset, LoadedEpisode, Normalizer, Registry, WindowConfig};

fn fixture() -> (LeRobotDataset, serde_json::Value) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data");
    let ds = LeRobotDataset::open(&dir.join("lerobot_v21_gr1")).unwrap();
    let expected = std::fs::read_to_string(dir.join("lerobot_v21_gr1_expected.json")).unwrap();
    (ds, serde_json::from_str(&expected).unwrap())
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

#[test]
fn tables_metadata_and_statistics() {
    let (ds, expected) = fixture();
    assert_eq!(ds.info.total_episodes, 2);
    assert_eq!(ds.info.fps, 15.0);
    assert_eq!(ds.tasks[1].task, "open the drawer");
    for (i, want) in expected["episodes"].as_array().unwrap().iter().enumerate() {
        let ep = ds.episode(i).unwrap();
        assert_eq!(ep.len() as u64, want["length"].as_u64().unwrap());
        let row: Vec<f64> = ep.state_at(3).iter().map(|&v| f64::from(v)).collect();
        assert_eq!(row, floats(&want["state_row_3"]));
        let last: Vec<f64> = ep
            .action_at(ep.len() - 1)
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        assert_eq!(last, floats(&want["action_last"]));
        assert_eq!(
            f64::from(ep.timestamp[ep.len() - 1]),
            want["timestamp_last"].as_f64().unwrap()
        );
    }
    // v2.1 has no stats.json: the reader aggregates episodes_stats.jsonl like LeRobot.
    for key in ["observation.state", "action"] {
        let (mean, std) = (
            floats(&expected["aggregate_stats"][key]["mean"]),
            floats(&expected["aggregate_stats"][key]["std"]),
        );
        let got = &ds.stats[key];
        for d in 0..29 {
            assert!((got.mean[d] - mean[d]).abs() < 1e-12, "{key} mean[{d}]");
            assert!((got.std[d] - std[d]).abs() < 1e-12, "{key} std[{d}]");
        }
    }
}

#[test]
fn modality_slices_drive_normalisation() {
    let (ds, _) = fixture();
    let registry = Registry::builtin();
    let gr1 = registry.get("gr1").unwrap();
    let norm = Normalizer::from_stats(
        gr1,
        ds.stats.get("observation.state"),
        ds.stats.get("action"),
        ds.modality.as_ref(),
    )
    .unwrap();
    let ep = ds.episode(0).unwrap();
    let raw = ep.action_at(5);
    let enc = norm.encode_action(raw).unwrap();
    // The registry's first key is right_arm, which the file stores at 13..20.
    let s = &ds.stats["action"];
    for d in 0..7 {
        let want = (f64::from(raw[13 + d]) - s.mean[13 + d]) / s.std[13 + d];
        assert!((f64::from(enc[d]) - want).abs() < 1e-5);
    }
    // State: sin/cos per key, unnormalised, 58 dims (UniT's GR1 recipe).
    let st = norm.encode_state(ep.state_at(5)).unwrap();
    assert_eq!(st.len(), 58);
    assert!((st[0] - ep.state_at(5)[13].sin()).abs() < 1e-7);
    assert!((st[7] - ep.state_at(5)[13].cos()).abs() < 1e-7);
}

#[test]
fn h264_camera_aligns_with_the_reference_decoder() {
    let (ds, expected) = fixture();
    let key = "observation.images.ego_view";
    let ep = LoadedEpisode::load(&ds, 1, key).unwrap();
    let means = floats(&expected["episodes"][1]["frame_means"][key]);
    assert_eq!(ep.frames.len(), means.len());
    for (t, (f, m)) in ep.frames.iter().zip(&means).enumerate() {
        let ours = f.as_raw().iter().map(|&v| f64::from(v)).sum::<f64>() / f.as_raw().len() as f64;
        assert!(
            (ours - m).abs() < 1.5,
            "frame {t}: mean {ours:.2} vs PyAV {m:.2}"
        );
    }
    let registry = Registry::builtin();
    let norm = Normalizer::from_stats(
        registry.get("gr1").unwrap(),
        ds.stats.get("observation.state"),
        ds.stats.get("action"),
        ds.modality.as_ref(),
    )
    .unwrap();
    let w = ep.windows(&norm, WindowConfig::default()).unwrap();
    assert_eq!((w.len(), w[0].embodiment_id), (14, 24));
}

#[test]
fn av1_camera_decodes_in_process_like_pyav() {
    // No ffmpeg needed: rav1d decodes LeRobot's AV1 inside the process.
    let (ds, expected) = fixture();
    let key = "observation.images.side_av1";
    let ep = ds.episode(0).unwrap();
    let frames = ds.frames(&ep, key).unwrap();
    let means = floats(&expected["episodes"][0]["frame_means"][key]);
    assert_eq!(frames.len(), means.len());
    for (t, (f, m)) in frames.iter().zip(&means).enumerate() {
        let ours = f.as_raw().iter().map(|&v| f64::from(v)).sum::<f64>() / f.as_raw().len() as f64;
        assert!(
            (ours - m).abs() < 1.5,
            "frame {t}: mean {ours:.2} vs PyAV {m:.2}"
        );
    }
}
