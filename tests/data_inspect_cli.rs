#![allow(clippy::unwrap_used)]
//! `wmunit data inspect DATASET --episode N --frames DIR` through the real CLI on a generated
//! dataset: the episode's frames as PNGs and its rows as JSON, exactly what the trainer reads;
//! bad input refused with nothing written.

use std::process::ExitCode;

fn run(args: &[&str]) -> ExitCode {
    wmunit_cli::main_with_args(std::iter::once("wmunit").chain(args.iter().copied()))
}

#[test]
fn an_episode_is_written_as_frames_and_rows() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("humanoid");
    let d = data.to_str().unwrap();
    let generate = [
        "data",
        "gen",
        "--out",
        d,
        "--embodiment",
        "humanoid",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--size",
        "32x48",
    ];
    assert_eq!(run(&generate), ExitCode::SUCCESS);
    let out = dir.path().join("ep1");
    let o = out.to_str().unwrap();
    assert_eq!(
        run(&["data", "inspect", d, "--episode", "1", "--frames", o]),
        ExitCode::SUCCESS
    );
    let ds = wmunit_data::LeRobotDataset::open(&data).unwrap();
    let ep = ds.episode(1).unwrap();
    let rows: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(out.join("rows.json")).unwrap()).unwrap();
    assert_eq!(rows.len(), ep.len());
    for (t, row) in rows.iter().enumerate() {
        assert_eq!(row["frame_index"], t);
        assert_eq!(row["episode_index"], 1);
        let state: Vec<f32> = serde_json::from_value(row["observation.state"].clone()).unwrap();
        assert_eq!(state, ep.state_at(t), "row {t}");
        let action: Vec<f32> = serde_json::from_value(row["action"].clone()).unwrap();
        assert_eq!(action, ep.action_at(t), "row {t}");
    }
    let frames = ds.frames(&ep, "observation.images.top").unwrap();
    for (t, f) in frames.iter().enumerate() {
        let png = image::open(out.join(format!("{t:06}.png")))
            .unwrap()
            .to_rgb8();
        assert_eq!(&png, f, "frame {t}");
    }
    assert!(!out.join(format!("{:06}.png", frames.len())).exists());
    // Refused, writing nothing: a folder that is not empty, an episode the dataset lacks, a
    // camera it lacks, --frames without --episode.
    assert_ne!(
        run(&["data", "inspect", d, "--episode", "0", "--frames", o]),
        ExitCode::SUCCESS
    );
    let other = dir.path().join("other");
    let x = other.to_str().unwrap();
    for bad in [
        vec!["data", "inspect", d, "--episode", "7", "--frames", x],
        vec![
            "data",
            "inspect",
            d,
            "--episode",
            "0",
            "--frames",
            x,
            "--video-key",
            "wrist",
        ],
        vec!["data", "inspect", d, "--frames", x],
    ] {
        assert_ne!(run(&bad), ExitCode::SUCCESS, "{bad:?}");
        assert!(!other.exists(), "{bad:?} wrote {}", other.display());
    }
}
