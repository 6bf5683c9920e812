//! The autoencoder through the real CLI on real files: `data gen` → `train autoencoder` (a patch
//! model, stopped and resumed) → `autoencoder reconstruct` and `autoencoder eval` on the
//! checkpoint just trained, and the errors a user can cause. A few steps: this checks the
//! commands and their files, not quality.

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

mod common;

use std::path::Path;
use std::process::ExitCode;

use wmunit_video::{Frame, Video, read_video, write_video};

fn run(args: &[&str]) -> ExitCode {
    wmunit_cli::main_with_args(std::iter::once("wmunit").chain(args.iter().copied()))
}

#[test]
fn train_reconstruct_and_evaluate_an_autoencoder() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let data = p("humanoid");
    common::generate_tabletop(&data, "humanoid", 2, false, 5);
    let ae = p("ae");
    // `train autoencoder` on the dataset, 2 clips a step, a checkpoint every step.
    let train_run = |out: &str, steps: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "autoencoder",
            "--data",
            &data,
            "--out",
            out,
            "--steps",
            steps,
            "--batch",
            "2",
            "--moving-weight",
            "4",
            "--save-every",
            "1",
        ];
        args.extend(extra);
        run(&args)
    };
    let train_to = |out: &str, steps: &str, extra: &[&str]| {
        let mut args = vec![
            "--temporal-factor",
            "4",
            "--patch",
            "4",
            "--channels",
            "none",
            "--width",
            "16",
            "--latent-channels",
            "4",
        ];
        args.extend(extra);
        train_run(out, steps, &args)
    };
    let train = |extra: &[&str]| train_to(&ae, "2", extra);
    assert_eq!(train(&["--stop-at", "1"]), ExitCode::SUCCESS);
    assert_eq!(train(&["--resume"]), ExitCode::SUCCESS);
    let state = std::fs::read_to_string(dir.path().join("ae/train_state.json")).unwrap();
    assert!(state.contains("\"step\": 2"), "{state}");
    // Stopped and resumed is the uninterrupted run: the clip stream resumes where it was (3
    // steps, as the cosine schedule's last step has learning rate 0).
    let (resumed, straight) = (p("ae_resumed"), p("ae_straight"));
    assert_eq!(
        train_to(&resumed, "3", &["--stop-at", "1"]),
        ExitCode::SUCCESS
    );
    assert_eq!(train_to(&resumed, "3", &["--resume"]), ExitCode::SUCCESS);
    assert_eq!(train_to(&straight, "3", &[]), ExitCode::SUCCESS);
    let weights =
        |d: &str| common::tensor_bytes(&std::path::Path::new(d).join("model.safetensors"));
    assert!(
        weights(&resumed) == weights(&straight),
        "the resumed run differs"
    );
    // The periodic evaluation: one row per checkpoint, with the moving-region PSNR and the
    // benchmark's locators.
    let log = std::fs::read_to_string(dir.path().join("ae/training_eval.jsonl")).unwrap();
    let rows: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1]["step"], 2);
    assert!(rows[1]["moving_psnr_db"].as_f64().unwrap() > 0.0);
    assert!(rows[1]["tabletop"]["effector_found"].as_f64().is_some());
    // A finished run has nothing left to resume; another seed is refused, and so is a
    // negative object weight.
    assert_eq!(train(&["--resume"]), ExitCode::FAILURE);
    assert_eq!(train(&["--resume", "--seed", "1"]), ExitCode::FAILURE);
    assert_eq!(
        train_to(&p("ae_bad_weight"), "1", &["--object-weight=-1"]),
        ExitCode::FAILURE
    );
    assert!(!dir.path().join("ae_bad_weight").exists());

    // The decoder alone, from the checkpoint just trained: its encoder and latent scale stay
    // exactly as they were (world models read those latents), its decoder learns; stopped and
    // resumed, and refused without --init or with another grouping.
    let dec = p("ae_dec");
    let decoder_only = |extra: &[&str]| {
        let mut args = vec!["--lr", "1e-2", "--decoder-only", "true"];
        args.extend(extra);
        train_run(&dec, "3", &args)
    };
    assert_eq!(decoder_only(&[]), ExitCode::FAILURE);
    assert_eq!(
        decoder_only(&["--init", &ae, "--temporal-factor", "1"]),
        ExitCode::FAILURE
    );
    assert_eq!(
        decoder_only(&["--init", &ae, "--stop-at", "1"]),
        ExitCode::SUCCESS
    );
    assert_eq!(decoder_only(&["--resume"]), ExitCode::SUCCESS);
    let (before, after) = (weights(&ae), weights(&dec));
    assert_eq!(
        before.iter().map(|t| &t.0).collect::<Vec<_>>(),
        after.iter().map(|t| &t.0).collect::<Vec<_>>()
    );
    for ((name, a), (_, b)) in before.iter().zip(&after) {
        if name.starts_with("encoder.") {
            assert!(a == b, "{name} changed in a decoder-only run");
        }
    }
    let decoder_changed = before
        .iter()
        .zip(&after)
        .filter(|((name, a), (_, b))| name.starts_with("decoder.") && a != b)
        .count();
    assert!(decoder_changed > 0, "the decoder did not train");
    let config = |d: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(Path::new(d).join("config.json")).unwrap())
            .unwrap()
    };
    assert_eq!(
        config(&dec),
        config(&ae),
        "the architecture or latent scale changed"
    );
    let state = std::fs::read_to_string(dir.path().join("ae_dec/train_state.json")).unwrap();
    assert!(state.contains("\"decoder_only\": true"), "{state}");
    // The decoder-only run keeps the encoder's latent channels.
    assert_eq!(
        decoder_only(&["--init", &ae, "--latent-channels", "6"]),
        ExitCode::FAILURE
    );

    // A wider latent from the checkpoint (the model test checks that it starts as the same
    // reconstruction); a narrower one is refused.
    let wide = p("ae_wide");
    let widen =
        |channels: &str| train_run(&wide, "1", &["--init", &ae, "--latent-channels", channels]);
    assert_eq!(widen("2"), ExitCode::FAILURE);
    assert_eq!(widen("6"), ExitCode::SUCCESS);
    assert_eq!(config(&wide)["latent_channels"], 6);
    assert_eq!(
        config(&wide)["temporal_factor"],
        4,
        "not the checkpoint's grouping"
    );
    let bytes = std::fs::read(Path::new(&wide).join("model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let shape = |name: &str| st.tensor(name).unwrap().shape().to_vec();
    assert_eq!(shape("encoder.conv_out.weight"), [6, 16, 3, 3]);
    assert_eq!(shape("decoder.conv_in.weight"), [16, 6, 3, 3]);

    // Reconstruct a video of the checkpoint's size: 9 frames = 1 + 2 groups of 4.
    let ds = wmunit_data::lerobot::LeRobotDataset::open(&dir.path().join("humanoid")).unwrap();
    let frames = ds
        .frames(&ds.episode(0).unwrap(), "observation.images.top")
        .unwrap();
    let nine = Video::new(frames[..9].to_vec(), 10.0).unwrap();
    let (input, out) = (p("nine.gif"), p("recon.gif"));
    write_video(std::path::Path::new(&input), &nine).unwrap();
    let reconstruct = |input: &str, extra: &[&str]| {
        let mut args = vec![
            "autoencoder",
            "reconstruct",
            "--checkpoint",
            &ae,
            "--input",
            input,
            "--out",
            &out,
        ];
        args.extend(extra);
        run(&args)
    };
    assert_eq!(reconstruct(&input, &[]), ExitCode::SUCCESS);
    let back = read_video(std::path::Path::new(&out)).unwrap();
    assert_eq!((back.len(), back.dimensions()), (9, (64, 64)));
    // 7 frames cannot be grouped (refused, or trimmed to 5 on request); 62x62 frames do not
    // fit the spatial factor; a checkpoint without weights is refused.
    let seven = p("seven.gif");
    write_video(
        std::path::Path::new(&seven),
        &Video::new(frames[..7].to_vec(), 10.0).unwrap(),
    )
    .unwrap();
    assert_eq!(reconstruct(&seven, &[]), ExitCode::FAILURE);
    assert_eq!(reconstruct(&seven, &["--trim"]), ExitCode::SUCCESS);
    assert_eq!(read_video(std::path::Path::new(&out)).unwrap().len(), 5);
    let small = p("small.gif");
    let frames = vec![Frame::new(62, 62); 5];
    write_video(
        std::path::Path::new(&small),
        &Video::new(frames, 10.0).unwrap(),
    )
    .unwrap();
    assert_eq!(reconstruct(&small, &[]), ExitCode::FAILURE);
    let broken = p("broken");
    std::fs::create_dir_all(&broken).unwrap();
    std::fs::copy(
        dir.path().join("ae/config.json"),
        dir.path().join("broken/config.json"),
    )
    .unwrap();
    let args = [
        "autoencoder",
        "reconstruct",
        "--checkpoint",
        &broken,
        "--input",
        &input,
        "--out",
        &out,
    ];
    assert_eq!(run(&args), ExitCode::FAILURE);

    // Evaluation on the benchmark dataset: exact masks, both locators validated on the
    // dataset's own frames, and the picture.
    let (report, picture) = (p("report.json"), p("pic.png"));
    let eval = [
        "autoencoder",
        "eval",
        "--checkpoint",
        &ae,
        "--data",
        &data,
        "--episodes",
        "2",
        "--frames",
        "9",
        "--no-lpips",
        "--out",
        &report,
        "--picture",
        &picture,
    ];
    assert_eq!(run(&eval), ExitCode::SUCCESS);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(json["spatial_factor"], 4);
    assert_eq!(json["compression"], 48.0);
    let section = &json["datasets"][0];
    assert_eq!(section["embodiment"], "humanoid");
    assert_eq!(section["frames"], 18);
    assert_eq!(section["moving_mask"], "exact");
    let truth = &section["locators_on_truth"];
    assert!(truth["effector_found"].as_f64().unwrap() >= 0.9, "{truth}");
    assert!(
        truth["effector_error_px"].as_f64().unwrap() < 0.5,
        "{truth}"
    );
    assert_eq!(truth["object_found"], 1.0);
    // The per-colour rows split the reconstruction's frames by the episodes' task colours.
    let by_colour = section["reconstruction_by_colour"].as_object().unwrap();
    let sum = |key: &str| -> u64 { by_colour.values().map(|l| l[key].as_u64().unwrap()).sum() };
    assert_eq!(sum("frames"), 18);
    assert_eq!(
        sum("object_frames"),
        section["reconstruction"]["object_frames"].as_u64().unwrap()
    );
    // The moving and still rows split them by the task object's motion: both together are the
    // whole, and the found fractions average to the whole's.
    let by_motion = section["reconstruction_by_motion"].as_object().unwrap();
    assert_eq!(
        by_motion.keys().collect::<Vec<_>>(),
        vec!["moving", "still"]
    );
    let part = |name: &str, key: &str| by_motion[name][key].as_u64().unwrap();
    assert_eq!(part("moving", "frames") + part("still", "frames"), 18);
    let whole = &section["reconstruction"];
    assert_eq!(
        part("moving", "object_frames") + part("still", "object_frames"),
        whole["object_frames"].as_u64().unwrap()
    );
    let found = |l: &serde_json::Value| {
        l["object_found"].as_f64().unwrap_or(0.0) * l["object_frames"].as_f64().unwrap()
    };
    let parts_found = found(&by_motion["moving"]) + found(&by_motion["still"]);
    assert!((parts_found - found(whole)).abs() < 1e-9, "{by_motion:?}");
    // The visible-area buckets split the same object frames, and their found shares add up too.
    let by_area = section["reconstruction_by_visible_area"]
        .as_array()
        .unwrap();
    assert_eq!(by_area.len(), 4);
    assert_eq!(by_area[0]["min_px"], 3);
    let bucket_frames: u64 = by_area.iter().map(|b| b["frames"].as_u64().unwrap()).sum();
    assert_eq!(bucket_frames, whole["object_frames"].as_u64().unwrap());
    let bucket_found: f64 = by_area
        .iter()
        .map(|b| b["found"].as_f64().unwrap_or(0.0) * b["frames"].as_f64().unwrap())
        .sum();
    assert!((bucket_found - found(whole)).abs() < 1e-9, "{by_area:?}");
    assert!(
        by_colour.keys().all(|name| wmunit_data::tabletop::COLOURS
            .iter()
            .any(|(c, _)| c == name)),
        "{by_colour:?}"
    );
    assert!(
        section["dataset_vs_render_psnr_db"]["mean"]
            .as_f64()
            .unwrap()
            > 28.0
    );
    // Two rows (truth, reconstruction) of six 2×-scaled tiles with 2-pixel gaps.
    let png = image::open(&picture).unwrap();
    assert_eq!((png.width(), png.height()), (6 * 130, 2 * 130));
}

/// The shipped autoencoder loads and keeps held-out benchmark episodes: far above the 8× model
/// it replaces (21.7 / 24.4 dB full frame, 14.1 / 16.4 dB on the moving pixels, docs/RESULTS.md).
#[test]
fn the_shipped_autoencoder_reconstructs_held_out_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/autoencoder-tabletop");
    let shipped = shipped.to_str().unwrap();
    for kind in ["humanoid", "human"] {
        let data = p(kind);
        common::generate_tabletop(&data, kind, 2, true, 11);
        let report = p(&format!("{kind}.json"));
        let eval = [
            "autoencoder",
            "eval",
            "--checkpoint",
            shipped,
            "--data",
            &data,
            "--episodes",
            "2",
            "--frames",
            "21",
            "--no-lpips",
            "--out",
            &report,
        ];
        assert_eq!(run(&eval), ExitCode::SUCCESS);
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
        let section = &json["datasets"][0];
        let psnr = section["psnr_db"]["mean"].as_f64().unwrap();
        let moving = section["moving_psnr_db"]["mean"].as_f64().unwrap();
        let found = section["reconstruction"]["effector_found"]
            .as_f64()
            .unwrap();
        assert!(
            psnr > 27.0 && moving > 19.0 && found > 0.5,
            "{kind}: {section}"
        );
    }
}
