//! End-to-end tests of the batch evaluation job through the real `wmunit` CLI (run in-process),
//! on real files in every supported video format.

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

mod eval_trees;

use std::path::Path;
use std::process::ExitCode;

use eval_trees::{make_trees, video};
use wmunit_video::write_video;

fn run(args: &[&str]) -> ExitCode {
    let mut full = vec!["wmunit"];
    full.extend_from_slice(args);
    wmunit_cli::main_with_args(full)
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn full_report_and_shards_merge_to_the_same_report() {
    let dir = tempfile::tempdir().unwrap();
    let (pred, reference) = make_trees(dir.path(), 3, 16);
    let (p, r) = (pred.to_str().unwrap(), reference.to_str().unwrap());
    let out = dir.path().join("report.json");
    let csv = dir.path().join("rows.csv");
    assert_eq!(
        run(&[
            "eval",
            "--pred",
            p,
            "--ref",
            r,
            "--out",
            out.to_str().unwrap(),
            "--csv",
            csv.to_str().unwrap()
        ]),
        ExitCode::SUCCESS
    );
    let report = read_json(&out);
    assert_eq!(report["videos"], 3);
    let names: Vec<&str> = report["per_video"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["video"].as_str().unwrap())
        .collect();
    assert_eq!(names, vec!["a/ep0.mp4", "a/ep2", "b/c/ep1"]);
    for key in [
        "psnr",
        "ssim_gaussian",
        "ssim_gray_uniform",
        "lpips_alex",
        "epe_tvl1",
    ] {
        let a = &report["aggregates"][key];
        assert_eq!(a["count"], 3, "{key}");
        assert!(a["mean"].as_f64().unwrap().is_finite(), "{key}");
        assert!(a["ci95"].as_f64().unwrap() >= 0.0, "{key}");
        assert!(
            report["variants"][key].is_string(),
            "{key} names its variant"
        );
    }
    let fvd = &report["fvd"];
    assert!(
        fvd["biased"].as_f64().unwrap() > 0.0
            && fvd["unbiased"].as_f64().unwrap() > fvd["biased"].as_f64().unwrap()
    );
    assert!(fvd["warning"].as_str().unwrap().contains("rank-deficient"));
    let csv_text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(csv_text.lines().count(), 4);
    assert!(
        csv_text
            .lines()
            .nth(1)
            .unwrap()
            .starts_with("a/ep0.mp4,16,")
    );

    let mut parts = Vec::new();
    for i in 0..2 {
        let part = dir.path().join(format!("part{i}.json"));
        let shard = format!("{i}/2");
        assert_eq!(
            run(&[
                "eval",
                "--pred",
                p,
                "--ref",
                r,
                "--shard",
                &shard,
                "--out",
                part.to_str().unwrap()
            ]),
            ExitCode::SUCCESS
        );
        parts.push(part);
    }
    let merged = dir.path().join("merged.json");
    // Parts in reverse order: merging must not depend on it.
    assert_eq!(
        run(&[
            "eval",
            "merge",
            parts[1].to_str().unwrap(),
            parts[0].to_str().unwrap(),
            "--out",
            merged.to_str().unwrap()
        ]),
        ExitCode::SUCCESS
    );
    assert_eq!(read_json(&merged), report);
    // A missing shard is an error, and writes nothing.
    let bad = dir.path().join("bad.json");
    assert_ne!(
        run(&[
            "eval",
            "merge",
            parts[0].to_str().unwrap(),
            "--out",
            bad.to_str().unwrap()
        ]),
        ExitCode::SUCCESS
    );
    assert!(!bad.exists());
}

#[test]
fn bad_inputs_fail_without_writing_a_report() {
    let dir = tempfile::tempdir().unwrap();
    let (pred, reference) = make_trees(dir.path(), 2, 4);
    let (p, r) = (pred.to_str().unwrap(), reference.to_str().unwrap());
    let out = dir.path().join("report.json");
    let o = out.to_str().unwrap();
    // FVD needs 16-frame clips.
    assert_ne!(
        run(&[
            "eval",
            "--pred",
            p,
            "--ref",
            r,
            "--metrics",
            "fvd",
            "--out",
            o
        ]),
        ExitCode::SUCCESS
    );
    assert!(!out.exists());
    // Unmatched names.
    write_video(&pred.join("a/extra"), &video(4, 32, 0.0)).unwrap();
    let err = wmunit_metrics::eval::pair_videos(&pred, &reference)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("only in") && err.contains("a/extra"), "{err}");
    assert_ne!(
        run(&[
            "eval",
            "--pred",
            p,
            "--ref",
            r,
            "--metrics",
            "psnr",
            "--out",
            o
        ]),
        ExitCode::SUCCESS
    );
    assert!(!out.exists());
    std::fs::remove_dir_all(pred.join("a/extra")).unwrap();
    // Mismatched resolution within a pair.
    std::fs::remove_dir_all(reference.join("a/ep0")).unwrap();
    write_video(&reference.join("a/ep0"), &video(4, 40, 0.0)).unwrap();
    let cfg = wmunit_metrics::eval::EvalConfig {
        metrics: vec![wmunit_metrics::eval::Metric::Psnr],
        ..Default::default()
    };
    let err = wmunit_metrics::eval::run(&pred, &reference, &cfg, &|_, _| {})
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("resolutions differ") && err.contains("ep0"),
        "{err}"
    );
    // Frame-count mismatch, and --skip-first that leaves nothing.
    std::fs::remove_dir_all(reference.join("a/ep0")).unwrap();
    write_video(&reference.join("a/ep0"), &video(3, 32, 0.0)).unwrap();
    let err = wmunit_metrics::eval::run(&pred, &reference, &cfg, &|_, _| {})
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("frame counts differ"), "{err}");
    let cfg = wmunit_metrics::eval::EvalConfig {
        skip_first: 4,
        ..cfg
    };
    let err = wmunit_metrics::eval::run(&pred, &reference, &cfg, &|_, _| {})
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("--skip-first 4 leaves no frames"), "{err}");
    // FVD needs at least two videos per set.
    let single = dir.path().join("single");
    for side in ["pred", "ref"] {
        write_video(&single.join(side).join("only"), &video(16, 32, 0.0)).unwrap();
    }
    let (sp, sr) = (single.join("pred"), single.join("ref"));
    let cfg_fvd = wmunit_metrics::eval::EvalConfig {
        metrics: vec![wmunit_metrics::eval::Metric::Fvd],
        ..Default::default()
    };
    let err = wmunit_metrics::eval::run(&sp, &sr, &cfg_fvd, &|_, _| {})
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("at least 2 videos per set"), "{err}");
    // Unknown metric and bad shard syntax.
    assert_ne!(
        run(&["eval", "--pred", p, "--ref", r, "--metrics", "psnr,fid"]),
        ExitCode::SUCCESS
    );
    assert_ne!(
        run(&["eval", "--pred", p, "--ref", r, "--shard", "2/2"]),
        ExitCode::SUCCESS
    );
}

#[test]
fn identical_videos_report_infinite_psnr() {
    let dir = tempfile::tempdir().unwrap();
    let v = video(3, 32, 0.0);
    for side in ["pred", "ref"] {
        write_video(&dir.path().join(side).join("same"), &v).unwrap();
    }
    let out = dir.path().join("r.json");
    let (p, r) = (dir.path().join("pred"), dir.path().join("ref"));
    assert_eq!(
        run(&[
            "eval",
            "--pred",
            p.to_str().unwrap(),
            "--ref",
            r.to_str().unwrap(),
            "--metrics",
            "psnr,ssim",
            "--out",
            out.to_str().unwrap()
        ]),
        ExitCode::SUCCESS
    );
    let report = read_json(&out);
    assert_eq!(report["per_video"][0]["psnr"], "inf");
    assert_eq!(report["per_video"][0]["psnr_identical_frames"], 3);
    assert_eq!(report["aggregates"]["psnr"]["infinite"], 1);
    assert_eq!(report["aggregates"]["psnr"]["mean"], "inf");
    assert!(
        (report["aggregates"]["ssim_gaussian"]["mean"]
            .as_f64()
            .unwrap()
            - 1.0)
            .abs()
            < 1e-12
    );
}
