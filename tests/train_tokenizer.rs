//! `wmunit data gen` → `wmunit train tokenizer` → resume, through the
//! real CLI on real files (a few steps: this checks the pipeline, not convergence).

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

mod common;

use std::path::Path;
use std::process::ExitCode;

use common::{copy_dir, generate_tabletop, tensor_bytes};

fn run(args: &[&str]) -> ExitCode {
    wmunit_cli::main_with_args(std::iter::once("wmunit").chain(args.iter().copied()))
}

#[test]
fn train_and_resume() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    for kind in ["human", "humanoid"] {
        generate_tabletop(&p(kind), kind, 3, false, 1);
    }
    let (out, human, humanoid) = (p("tok"), p("human"), p("humanoid"));
    let train_in = |out: &str, steps: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "tokenizer",
            "--data",
            &human,
            "--data",
            &humanoid,
            "--out",
            out,
        ];
        args.extend([
            "--steps",
            steps,
            "--batch",
            "2",
            "--save-every",
            "2",
            "--log-every",
            "1",
        ]);
        args.extend(extra);
        run(&args)
    };
    let train =
        |steps: &str, resume: bool| train_in(&out, steps, if resume { &["--resume"] } else { &[] });
    assert_eq!(train("2", false), ExitCode::SUCCESS);
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("tok/train_state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["step"], 2);
    let norms: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("tok/normalizers.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(norms[0]["embodiment"], "tabletop_human");
    assert_eq!(train("3", true), ExitCode::SUCCESS);
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("tok/train_state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["step"], 3, "resumed from step 2");

    // Resume is exact: 2 → 4 in one process equals 2 → 3 → 4 in two (AdamW's moments restored).
    let (a, b) = (p("exact_a"), p("exact_b"));
    assert_eq!(train_in(&a, "4", &["--stop-at", "2"]), ExitCode::SUCCESS);
    copy_dir(Path::new(&a), Path::new(&b));
    assert_eq!(train_in(&a, "4", &["--resume"]), ExitCode::SUCCESS);
    assert_eq!(
        train_in(&b, "4", &["--resume", "--stop-at", "3"]),
        ExitCode::SUCCESS
    );
    assert_eq!(train_in(&b, "4", &["--resume"]), ExitCode::SUCCESS);
    let weights = |d: &str| tensor_bytes(&Path::new(d).join("model.safetensors"));
    assert_eq!(weights(&a), weights(&b), "resumed run differs");

    // Dead-code restart, every 2 forward calls here (100 in the official config): it rewrites
    // the codebook, and a run resumed between two restarts (from the counts saved with the
    // checkpoint) restarts the same codes as an uninterrupted one.
    let restart_config = |every: usize, name: &str| {
        let mut config = serde_json::to_value(wmunit_model::unit::UnitConfig::tabletop()).unwrap();
        for stage in config["vq_cfg"]["stages"].as_array_mut().unwrap() {
            stage["code_restart"] = serde_json::json!(every > 0);
            stage["restart_interval"] = serde_json::json!(every.max(1));
        }
        std::fs::write(p(name), config.to_string()).unwrap();
        p(name)
    };
    let (every2, never) = (
        restart_config(2, "every2.json"),
        restart_config(0, "never.json"),
    );
    let (c, d, e) = (p("restart_c"), p("restart_d"), p("restart_e"));
    assert_eq!(
        train_in(&c, "4", &["--config", &every2, "--stop-at", "2"]),
        ExitCode::SUCCESS
    );
    assert!(Path::new(&c).join("code_usage.json").is_file());
    copy_dir(Path::new(&c), Path::new(&d));
    assert_eq!(train_in(&c, "4", &["--resume"]), ExitCode::SUCCESS);
    assert_eq!(
        train_in(&d, "4", &["--resume", "--stop-at", "3"]),
        ExitCode::SUCCESS
    );
    assert_eq!(train_in(&d, "4", &["--resume"]), ExitCode::SUCCESS);
    assert_eq!(
        weights(&c),
        weights(&d),
        "resumed run with restarts differs"
    );
    assert_eq!(train_in(&e, "4", &["--config", &never]), ExitCode::SUCCESS);
    let codebook = |dir: &str| -> Vec<Vec<u8>> {
        weights(dir)
            .into_iter()
            .filter(|(name, _)| name.starts_with("vq.layers."))
            .map(|(_, bytes)| bytes)
            .collect()
    };
    assert_eq!(codebook(&c).len(), 2);
    assert_ne!(codebook(&c), codebook(&e), "no code was restarted");

    // The report on the paired episodes: without noise the noisy route is the clean one
    // (ratio 1, no drift); with noise it differs. The baseline slot takes any tokenizer.
    let report = |noise: &str, name: &str| {
        let code = run(&[
            "tokenizer",
            "report",
            "--checkpoint",
            &out,
            "--baseline",
            &out,
            "--data",
            &human,
            "--data",
            &humanoid,
            "--noise",
            noise,
            "--out",
            &p(name),
        ]);
        assert_eq!(code, ExitCode::SUCCESS);
        assert!(dir.path().join(name).join("alignment_pca.png").is_file());
        let json: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join(name).join("report.json")).unwrap(),
        )
        .unwrap();
        json
    };
    let clean = report("0", "report0");
    assert!(clean["paired_windows"].as_u64().unwrap() >= 3);
    let tokenizers = clean["tokenizers"].as_array().unwrap();
    assert_eq!(tokenizers.len(), 2);
    assert_eq!(tokenizers[0]["alignment"], tokenizers[1]["alignment"]);
    for r in tokenizers[0]["reconstruction"].as_array().unwrap() {
        assert!(r["action_mse"].as_f64().unwrap() > 0.0, "{r}");
        assert_eq!(r["noise_ratio"].as_f64().unwrap(), 1.0, "{r}");
        assert_eq!(r["feature_drift"].as_f64().unwrap(), 0.0, "{r}");
        let vision = r["vision_loss"].as_f64().unwrap();
        assert!(vision > 0.0 && vision <= 2.0, "{r}");
    }
    let noisy = report("0.5", "report1");
    for r in noisy["tokenizers"][0]["reconstruction"].as_array().unwrap() {
        // The features move; the codes (and so the decoded actions) may absorb the noise.
        assert!(r["feature_drift"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["noisy_action_mse"].as_f64().unwrap().is_finite(), "{r}");
    }
    // One dataset is not a pair.
    assert_ne!(
        run(&[
            "tokenizer",
            "report",
            "--checkpoint",
            &out,
            "--data",
            &human,
            "--out",
            &p("report2")
        ]),
        ExitCode::SUCCESS
    );
    // Missing dataset: a clear failure, nothing written.
    assert_ne!(
        run(&[
            "train",
            "tokenizer",
            "--data",
            &p("nope"),
            "--out",
            &p("tok2"),
            "--steps",
            "1"
        ]),
        ExitCode::SUCCESS
    );
    assert!(!dir.path().join("tok2").exists());
}

#[test]
fn autoencoder_trains_and_reports_reconstruction() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    generate_tabletop(&p("d"), "humanoid", 4, false, 2);
    let args = [
        "train",
        "autoencoder",
        "--data",
        &p("d"),
        "--out",
        &p("ae"),
        "--steps",
        "10",
        "--batch",
        "2",
        "--save-every",
        "10",
        "--log-every",
        "5",
    ];
    assert_eq!(run(&args), ExitCode::SUCCESS);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("ae/report.json")).unwrap())
            .unwrap();
    // Ten steps check the pipeline (train, evaluate with the metrics crate, save), not quality.
    let (psnr, ssim) = (
        report["psnr_db"].as_f64().unwrap(),
        report["ssim"].as_f64().unwrap(),
    );
    assert!(
        psnr.is_finite() && psnr > 5.0 && (-1.0..=1.0).contains(&ssim),
        "held-out PSNR {psnr}, SSIM {ssim}"
    );
    assert_eq!(report["step"], 10);
    assert!(dir.path().join("ae/model.safetensors").is_file());
}
