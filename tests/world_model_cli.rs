//! The world model through the real CLI on real files: `data gen` → `train autoencoder` →
//! `train tokenizer` → `train wm` (unit and raw, evaluation rollouts, resume) → `demo` and
//! `demo cross-embodiment` on the checkpoints just trained. A few steps each: this checks the
//! pipeline and its files, not convergence.

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

mod common;

use std::path::Path;
use std::process::ExitCode;

use burn::tensor::Device;
use common::{copy_dir, generate_tabletop, tensor_bytes};
use wmunit_model::wm::WorldModel;
use wmunit_server::{RunningServer, ServerConfig};

/// `(panel, [PSNR, SSIM, EPE])` of every direction in a `cross_embodiment.json`.
fn scores_of(path: &Path) -> Vec<(String, [f64; 3])> {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let mut out = Vec::new();
    for direction in json.as_array().unwrap() {
        for s in direction["scores"].as_array().unwrap() {
            let panel = format!("{}: {}", direction["direction"], s["panel"]);
            let v = |k: &str| s[k].as_f64().unwrap();
            out.push((panel, [v("psnr_db"), v("ssim"), v("flow_epe_px")]));
        }
    }
    out
}

fn run(args: &[&str]) -> ExitCode {
    wmunit_cli::main_with_args(std::iter::once("wmunit").chain(args.iter().copied()))
}

#[test]
fn train_world_models_and_run_the_demos() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    for kind in ["human", "humanoid"] {
        generate_tabletop(&p(kind), kind, 2, false, 3);
    }
    let (human, humanoid) = (p("human"), p("humanoid"));
    let ae = [
        "train",
        "autoencoder",
        "--data",
        &human,
        "--out",
        &p("ae"),
        "--steps",
        "1",
        "--batch",
        "2",
    ];
    assert_eq!(run(&ae), ExitCode::SUCCESS);
    let tok = [
        "train",
        "tokenizer",
        "--data",
        &human,
        "--data",
        &humanoid,
        "--out",
        &p("tok"),
        "--steps",
        "1",
        "--batch",
        "2",
    ];
    assert_eq!(run(&tok), ExitCode::SUCCESS);

    let (ae_dir, tok_dir, cache) = (p("ae"), p("tok"), p("cache"));
    let train = |cond: &str, out: &str, steps: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "wm",
            "--data",
            &human,
            "--data",
            &humanoid,
            "--autoencoder",
            &ae_dir,
            "--cond",
            cond,
            "--out",
            out,
            "--steps",
            steps,
            "--batch",
            "2",
            "--hidden",
            "32",
            "--depth",
            "1",
            "--heads",
            "2",
            "--sampler-steps",
            "1",
            "--save-every",
            "2",
            "--log-every",
            "1",
        ];
        if cond != "raw" {
            args.extend(["--tokenizer", &tok_dir]);
        }
        args.extend(["--latent-cache", &cache]);
        args.extend(extra);
        run(&args)
    };
    let (unit, raw) = (p("wm_unit"), p("wm_raw"));
    let eval = [
        "--eval-data",
        &humanoid,
        "--eval-every",
        "2",
        "--eval-episodes",
        "2",
        "--eval-chunks",
        "1",
    ];
    assert_eq!(train("unit", &unit, "2", &eval), ExitCode::SUCCESS);
    let state = std::fs::read_to_string(dir.path().join("wm_unit/train_state.json")).unwrap();
    assert!(state.contains("\"step\": 2"), "{state}");
    let evals = std::fs::read_to_string(dir.path().join("wm_unit/training_eval.jsonl")).unwrap();
    let row: serde_json::Value = serde_json::from_str(evals.lines().next().unwrap()).unwrap();
    assert_eq!(row["step"], 2);
    assert!(row["psnr_db"].as_f64().unwrap().is_finite() && row["frames"].as_u64().unwrap() == 8);
    // The periodic evaluation also checks that the model follows its actions.
    let control = &row["controllability"][0];
    assert_eq!(control["embodiment"], "tabletop_humanoid", "{row}");
    assert_eq!(control["loss_gap"].as_array().unwrap().len(), 5, "{row}");
    assert!(control["delta_psnr_db"][0].as_f64().unwrap().is_finite());
    // One latent file per dataset (training and evaluation data), reused from here on.
    assert_eq!(
        std::fs::read_dir(dir.path().join("cache")).unwrap().count(),
        2
    );
    assert_eq!(train("unit", &unit, "3", &["--resume"]), ExitCode::SUCCESS);
    let state = std::fs::read_to_string(dir.path().join("wm_unit/train_state.json")).unwrap();
    assert!(state.contains("\"step\": 3"), "{state}");
    // Resume is exact: 2 → 4 in one process equals 2 → 3 → 4 in two (the optimizer's moments are
    // restored), and differs once the optimizer state is withheld (so the comparison can fail).
    let (a, b, c) = (p("exact_a"), p("exact_b"), p("exact_c"));
    assert_eq!(
        train("unit", &a, "4", &["--stop-at", "2"]),
        ExitCode::SUCCESS
    );
    copy_dir(Path::new(&a), Path::new(&b));
    assert_eq!(train("unit", &a, "4", &["--resume"]), ExitCode::SUCCESS);
    assert_eq!(
        train("unit", &b, "4", &["--resume", "--stop-at", "3"]),
        ExitCode::SUCCESS
    );
    copy_dir(Path::new(&b), Path::new(&c));
    std::fs::remove_file(Path::new(&c).join("optimizer.bpk")).unwrap();
    for d in [&b, &c] {
        assert_eq!(train("unit", d, "4", &["--resume"]), ExitCode::SUCCESS);
    }
    let weights = |d: &str| tensor_bytes(&Path::new(d).join("model.safetensors"));
    assert_eq!(weights(&a), weights(&b), "resumed run differs");
    assert_ne!(weights(&a), weights(&c), "fresh moments changed nothing");
    // The raw model trains with context noise augmentation; its rollouts use the level asked.
    let noise = ["--context-noise", "0.5", "--sample-context-noise", "0.1"];
    assert_eq!(train("raw", &raw, "1", &noise), ExitCode::SUCCESS);
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(Path::new(&raw).join("config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        (
            cfg["train_context_noise"].as_f64(),
            cfg["context_noise"].as_f64()
        ),
        (Some(0.5), Some(0.1))
    );
    let bad_noise = ["--context-noise", "1.5"];
    assert_eq!(
        train("raw", &p("wm_noise_bad"), "1", &bad_noise),
        ExitCode::FAILURE
    );
    // The objects' latent cells weighed in the loss: recorded in the config, and the step it
    // takes differs from the same step without them (so the term reaches the gradient).
    let (obj, no_obj) = (p("wm_raw_obj"), p("wm_raw_no_obj"));
    let moving = ["--moving-weight", "1"];
    let objects = ["--moving-weight", "1", "--object-weight", "4"];
    assert_eq!(train("raw", &obj, "1", &objects), ExitCode::SUCCESS);
    assert_eq!(train("raw", &no_obj, "1", &moving), ExitCode::SUCCESS);
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(Path::new(&obj).join("config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(cfg["train_object_weight"].as_f64(), Some(4.0), "{cfg}");
    assert_ne!(
        weights(&obj),
        weights(&no_obj),
        "the object weight changed nothing"
    );
    let bad_objects = ["--object-weight=-1"];
    assert_eq!(
        train("raw", &p("wm_obj_bad"), "1", &bad_objects),
        ExitCode::FAILURE
    );
    // A fine-tune keeps the checkpoint's recipe but for the flags given: here group contexts,
    // whose rollouts then continue from the last generated latent.
    let grouped = p("wm_raw_grouped");
    let group = ["--init", raw.as_str(), "--group-context", "0.5"];
    assert_eq!(train("raw", &grouped, "1", &group), ExitCode::SUCCESS);
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(Path::new(&grouped).join("config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(cfg["train_context_noise"].as_f64(), Some(0.5), "{cfg}");
    assert_eq!(cfg["context_noise"].as_f64(), Some(0.1), "{cfg}");
    assert_eq!(cfg["train_group_context"].as_f64(), Some(0.5), "{cfg}");
    assert_eq!(cfg["context"], "latent", "{cfg}");
    let bad_group = ["--group-context", "1.5"];
    assert_eq!(
        train("raw", &p("wm_group_bad"), "1", &bad_group),
        ExitCode::FAILURE
    );
    // A unit checkpoint's tokenizer/ is a whole tokenizer checkpoint, normalisers included.
    let norms = |d: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("normalizers.json")).unwrap()).unwrap()
    };
    assert_eq!(
        norms(&Path::new(&unit).join("tokenizer")),
        norms(Path::new(&tok_dir))
    );
    // New unit checkpoints standardise UniT's features and also feed them to AdaLN.
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(Path::new(&unit).join("config.json")).unwrap(),
    )
    .unwrap();
    let features = &cfg["unit_features"];
    assert_eq!(features["adaln"], true, "{features}");
    let width = features["mean"].as_array().unwrap().len();
    assert!(width > 0 && features["std"].as_array().unwrap().len() == width);
    assert_eq!(
        cfg["dit"]["frame_cond_dim"].as_u64().unwrap() as usize,
        width
    );

    // A unit fine-tune conditions on `--init`'s own tokenizer unless given another, whose
    // feature statistics it then measures anew (the DiT reads standardised features).
    let tok2 = p("tok2");
    let mut tok2_args = tok.to_vec();
    tok2_args[7] = &tok2;
    tok2_args.extend(["--seed", "5"]);
    assert_eq!(run(&tok2_args), ExitCode::SUCCESS);
    // A one-step `train wm --init` run on `autoencoder`'s latents.
    let from_init = |autoencoder: &str, cond: &str, init: &str, out: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "wm",
            "--data",
            &human,
            "--autoencoder",
            autoencoder,
            "--cond",
            cond,
            "--init",
            init,
            "--out",
            out,
            "--steps",
            "1",
            "--batch",
            "2",
            "--latent-cache",
            &cache,
        ];
        args.extend(extra);
        run(&args)
    };
    // A refused `--init` run fails before it writes anything.
    let refused_init = |autoencoder: &str, cond: &str, init: &str, out: &str, extra: &[&str]| {
        let code = from_init(autoencoder, cond, init, out, extra);
        assert_eq!(code, ExitCode::FAILURE, "{extra:?}");
        assert!(
            !Path::new(out).join("config.json").exists(),
            "{out} written"
        );
    };
    let fine_tune_with = |init: &str, out: &str, tokenizer: Option<&str>, extra: &[&str]| {
        let mut extra = extra.to_vec();
        extra.extend(tokenizer.iter().flat_map(|t| ["--tokenizer", t]));
        from_init(&ae_dir, "unit", init, out, &extra)
    };
    let fine_tune =
        |init: &str, out: &str, tokenizer: Option<&str>| fine_tune_with(init, out, tokenizer, &[]);
    let features = |d: &str| {
        let cfg: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(Path::new(d).join("config.json")).unwrap(),
        )
        .unwrap();
        cfg["unit_features"].clone()
    };
    let tok_weights = |d: &str| tensor_bytes(&Path::new(d).join("tokenizer/model.safetensors"));
    let (own, other) = (p("wm_unit_own_tok"), p("wm_unit_tok2"));
    assert_eq!(fine_tune(&unit, &own, None), ExitCode::SUCCESS);
    assert_eq!(features(&own), features(&unit));
    assert_eq!(tok_weights(&own), tok_weights(&unit));
    assert_eq!(fine_tune(&unit, &other, Some(&tok2)), ExitCode::SUCCESS);
    assert_ne!(features(&other), features(&unit));
    assert_eq!(
        tok_weights(&other),
        tensor_bytes(&Path::new(&tok2).join("model.safetensors"))
    );
    // A raw checkpoint has no tokenizer to lend: refused.
    assert_eq!(fine_tune(&raw, &p("wm_no_tok"), None), ExitCode::FAILURE);
    // An autoencoder widened to more latent channels: `--init` widens the DiT's latent input
    // and output to them; a checkpoint on more channels than the autoencoder's is refused.
    let ae_wide = p("ae_wide");
    let widen = [
        "train",
        "autoencoder",
        "--data",
        &human,
        "--out",
        &ae_wide,
        "--init",
        &ae_dir,
        "--latent-channels",
        "12",
        "--steps",
        "1",
        "--batch",
        "2",
    ];
    assert_eq!(run(&widen), ExitCode::SUCCESS);
    let on_wide =
        |autoencoder: &str, init: &str, out: &str| from_init(autoencoder, "raw", init, out, &[]);
    let wm_wide = p("wm_raw_wide");
    assert_eq!(on_wide(&ae_wide, &raw, &wm_wide), ExitCode::SUCCESS);
    let wide = WorldModel::load(Path::new(&wm_wide), &Device::flex()).unwrap();
    assert_eq!(wide.config.dit.latent_channels, 12);
    refused_init(&ae_dir, "raw", &wm_wide, &p("wm_narrowed"), &[]);
    // `--depth` above an `--init` checkpoint's appends identity blocks; fewer blocks, or
    // another width, heads or patch, is refused (a new model's choice).
    let deep = p("wm_raw_deep");
    assert_eq!(
        from_init(&ae_dir, "raw", &raw, &deep, &["--depth", "3"]),
        ExitCode::SUCCESS
    );
    let deepened = WorldModel::load(Path::new(&deep), &Device::flex()).unwrap();
    assert_eq!(deepened.config.dit.depth, 3);
    for refused in [
        ["--depth", "1"],
        ["--hidden", "48"],
        ["--heads", "4"],
        ["--patch", "1"],
    ] {
        refused_init(&ae_dir, "raw", &deep, &p("wm_raw_refused"), &refused);
    }
    assert_eq!(
        from_init(
            &ae_dir,
            "raw",
            &deep,
            &p("wm_raw_same"),
            &["--depth", "3", "--hidden", "32"]
        ),
        ExitCode::SUCCESS
    );
    // `--time-shift` / `--sampler-shift` change an `--init` checkpoint's training times and
    // sampler grid (left out, kept); a shift that is not a positive number is refused.
    let shifted = p("wm_raw_shift1");
    assert_eq!(
        from_init(
            &ae_dir,
            "raw",
            &deep,
            &shifted,
            &["--time-shift", "1", "--sampler-shift", "1.5"]
        ),
        ExitCode::SUCCESS
    );
    let kept = p("wm_raw_shift_kept");
    assert_eq!(
        from_init(&ae_dir, "raw", &shifted, &kept, &[]),
        ExitCode::SUCCESS
    );
    for d in [&shifted, &kept] {
        let config = WorldModel::load(Path::new(d), &Device::flex())
            .unwrap()
            .config;
        assert_eq!(
            (config.train_times.shift(), config.sampler.shift),
            (1.0, 1.5),
            "{d}"
        );
    }
    for refused in [&["--time-shift", "0"][..], &["--sampler-shift=-1"]] {
        refused_init(&ae_dir, "raw", &shifted, &p("wm_raw_shift_bad"), refused);
    }
    // Per-frame UniT features: `--init` splits the shared AdaLN weights into one copy per
    // generated latent frame (never merged back); a new model can start with them; `raw` has
    // no features to split.
    let per_frame = ["--unit-per-frame", "true"];
    let split = p("wm_unit_split");
    assert_eq!(
        fine_tune_with(&unit, &split, Some(&tok2), &per_frame),
        ExitCode::SUCCESS
    );
    let fresh = p("wm_unit_per_frame");
    assert_eq!(train("unit", &fresh, "1", &per_frame), ExitCode::SUCCESS);
    for d in [&split, &fresh] {
        let model = WorldModel::load(Path::new(d), &Device::flex()).unwrap();
        let u = &model.config.unit_features;
        assert!(u.adaln && u.per_frame, "{d}: {u:?}");
        assert_eq!(
            model.config.dit.frame_cond_dim,
            model.latent_frames() * u.mean.len(),
            "{d}"
        );
    }
    assert_eq!(features(&split)["mean"], features(&other)["mean"]);
    let merge = ["--unit-per-frame", "false"];
    assert_eq!(
        fine_tune_with(&split, &p("wm_unit_merged"), None, &merge),
        ExitCode::FAILURE
    );
    assert_eq!(
        train("raw", &p("wm_raw_per_frame"), "1", &per_frame),
        ExitCode::FAILURE
    );
    // The state beside the features: a new model's choice, kept by `--init`.
    let stated = p("wm_unit_state");
    let state = ["--unit-per-frame", "true", "--unit-state", "true"];
    assert_eq!(train("unit", &stated, "1", &state), ExitCode::SUCCESS);
    let model = WorldModel::load(Path::new(&stated), &Device::flex()).unwrap();
    assert!(model.config.unit_features.state);
    assert_eq!(
        model.config.dit.frame_cond_dim,
        model.latent_frames() * model.config.unit_features.mean.len() + wmunit_data::UNIFIED_DIM
    );
    assert_eq!(
        fine_tune_with(
            &split,
            &p("wm_unit_add_state"),
            None,
            &["--unit-state", "true"]
        ),
        ExitCode::FAILURE
    );

    // Whitened features: a new model's choice (a W×W map beside the statistics), kept by
    // `--init`, which cannot drop it; `raw` has no features to whiten.
    let white = p("wm_unit_whiten");
    assert_eq!(
        train("unit", &white, "1", &["--unit-whiten", "true"]),
        ExitCode::SUCCESS
    );
    let model = WorldModel::load(Path::new(&white), &Device::flex()).unwrap();
    let u = &model.config.unit_features;
    assert_eq!(u.whiten.len(), u.mean.len() * u.mean.len());
    // The map lives in its own safetensors, not in config.json; a checkpoint written with it
    // inline (before the file) loads the same map, and one with both is refused.
    let cfg_of = |d: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(Path::new(d).join("config.json")).unwrap())
            .unwrap()
    };
    assert!(cfg_of(&white)["unit_features"].get("whiten").is_none());
    let inline = p("wm_unit_whiten_inline");
    copy_dir(Path::new(&white), Path::new(&inline));
    let mut cfg = cfg_of(&inline);
    cfg["unit_features"]["whiten"] = serde_json::json!(u.whiten);
    std::fs::write(Path::new(&inline).join("config.json"), cfg.to_string()).unwrap();
    let err = WorldModel::load(Path::new(&inline), &Device::flex())
        .err()
        .expect("a map both inline and in its file loads");
    assert!(err.to_string().contains("keep one"), "{err}");
    std::fs::remove_file(Path::new(&inline).join("unit_features.safetensors")).unwrap();
    let old = WorldModel::load(Path::new(&inline), &Device::flex()).unwrap();
    assert_eq!(old.config.unit_features.whiten, u.whiten);
    assert_eq!(
        fine_tune_with(
            &white,
            &p("wm_unit_unwhiten"),
            None,
            &["--unit-whiten", "false"]
        ),
        ExitCode::FAILURE
    );
    assert_eq!(
        train("raw", &p("wm_raw_whiten"), "1", &["--unit-whiten", "true"]),
        ExitCode::FAILURE
    );

    // Features through AdaLN only: a new model without cross-attention (no context width, no
    // cross-attention weights) that trains, rolls out in its periodic evaluation and reloads;
    // `--init` cannot drop or add the cross-attention, and without AdaLN it is refused.
    let no_cross = p("wm_unit_no_cross");
    let adaln_only = [&["--unit-cross-attention", "false"][..], &eval[..]].concat();
    assert_eq!(
        train("unit", &no_cross, "2", &adaln_only),
        ExitCode::SUCCESS
    );
    let model = WorldModel::load(Path::new(&no_cross), &Device::flex()).unwrap();
    assert!(model.config.unit_features.adaln_only);
    assert_eq!(model.config.dit.context_dim, 0);
    assert!(model.dit().blocks.iter().all(|b| b.cross.is_none()));
    assert!(model.dit().context_embed.is_none());
    let evals = std::fs::read_to_string(Path::new(&no_cross).join("training_eval.jsonl")).unwrap();
    let row: serde_json::Value = serde_json::from_str(evals.lines().next().unwrap()).unwrap();
    assert!(row["psnr_db"].as_f64().unwrap().is_finite(), "{row}");
    // A config that asks for neither pathway is refused at load, naming the field.
    let broken = p("wm_unit_no_pathway");
    copy_dir(Path::new(&no_cross), Path::new(&broken));
    let cfg_path = Path::new(&broken).join("config.json");
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cfg_path).unwrap()).unwrap();
    cfg["unit_features"]["adaln"] = serde_json::Value::Bool(false);
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    let err = WorldModel::load(Path::new(&broken), &Device::flex())
        .err()
        .expect("a model without a condition pathway loads");
    assert!(err.to_string().contains("adaln_only"), "{err}");
    for (from, flag) in [(&unit, "false"), (&no_cross, "true")] {
        assert_eq!(
            fine_tune_with(
                from,
                &p("wm_unit_cross_changed"),
                None,
                &["--unit-cross-attention", flag]
            ),
            ExitCode::FAILURE
        );
    }
    // The cross-attention's zero start: a new model with cross-attention trains; a model
    // without it, or a fine-tune, is refused.
    let zero = ["--cross-attention-zero-init", "true"];
    assert_eq!(
        train("unit", &p("wm_unit_zero_cross"), "1", &zero),
        ExitCode::SUCCESS
    );
    let no_cross_zero = [&adaln_only[..2], &zero[..]].concat();
    assert_eq!(
        train("unit", &p("wm_unit_no_cross_zero"), "1", &no_cross_zero),
        ExitCode::FAILURE
    );
    assert_eq!(
        train("raw", &p("wm_raw_zero_cross"), "1", &zero),
        ExitCode::FAILURE
    );
    assert_eq!(
        fine_tune_with(&unit, &p("wm_unit_zero_fine_tune"), None, &zero),
        ExitCode::FAILURE
    );
    assert_eq!(
        train(
            "unit",
            &p("wm_unit_nothing"),
            "1",
            &["--unit-cross-attention", "false", "--unit-adaln", "false"]
        ),
        ExitCode::FAILURE
    );

    // Noise on the training condition's actions: recorded in the checkpoint and felt by the
    // condition MLP (three steps from the same seed, since AdaLN-Zero gives the condition no
    // gradient at the first: noised actions move its weights far more than a rerun with
    // exact ones); a negative level is refused.
    let fc1 = |d: &str| -> Vec<f32> {
        let model = WorldModel::load(Path::new(d), &Device::flex()).unwrap();
        let mlp = model.dit().frame_embed.as_ref().unwrap();
        mlp.fc1.weight.val().into_data().try_into_vec().unwrap()
    };
    let (exact, again, noisy) = (
        p("wm_raw_exact"),
        p("wm_raw_exact_again"),
        p("wm_raw_action_noise"),
    );
    assert_eq!(train("raw", &exact, "3", &[]), ExitCode::SUCCESS);
    assert_eq!(train("raw", &again, "3", &[]), ExitCode::SUCCESS);
    assert_eq!(
        train("raw", &noisy, "3", &["--action-noise", "0.3"]),
        ExitCode::SUCCESS
    );
    let gap = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    };
    let (base, same, moved) = (fc1(&exact), fc1(&again), fc1(&noisy));
    let (jitter, effect) = (gap(&base, &same), gap(&base, &moved));
    assert!(
        effect > 10.0 * jitter + 1e-7,
        "the action noise moved the weights by {effect}, a rerun by {jitter}"
    );
    let model = WorldModel::load(Path::new(&noisy), &Device::flex()).unwrap();
    assert_eq!(model.config.train_action_noise, 0.3);
    assert!(!model.config.train_action_noise_per_window);
    // Noise drawn once per window: recorded, felt, and not the per-value draw.
    let windowed = p("wm_raw_window_noise");
    let per_window = ["--action-noise", "0.3", "--action-noise-per-window", "true"];
    assert_eq!(train("raw", &windowed, "3", &per_window), ExitCode::SUCCESS);
    let model = WorldModel::load(Path::new(&windowed), &Device::flex()).unwrap();
    assert!(model.config.train_action_noise_per_window);
    let window_moved = fc1(&windowed);
    assert!(gap(&base, &window_moved) > 10.0 * jitter + 1e-7);
    assert!(gap(&moved, &window_moved) > 10.0 * jitter + 1e-7);
    assert_eq!(
        train(
            "raw",
            &p("wm_raw_window_no_noise"),
            "1",
            &["--action-noise-per-window", "true"]
        ),
        ExitCode::FAILURE
    );
    assert_eq!(
        train(
            "raw",
            &p("wm_raw_negative_noise"),
            "1",
            &["--action-noise=-1"]
        ),
        ExitCode::FAILURE
    );

    // The condition readout: a new model's head, as wide as a latent frame's actions (or its
    // latent); the checkpoint serves like any other (the head is training-only); `--init`
    // cannot add one; an unknown target is refused.
    let read = p("wm_unit_readout");
    assert_eq!(
        train("unit", &read, "1", &["--readout-weight", "0.5"]),
        ExitCode::SUCCESS
    );
    let model = WorldModel::load(Path::new(&read), &Device::flex()).unwrap();
    assert_eq!(model.config.train_readout_weight, 0.5);
    assert_eq!(
        model.config.dit.readout_dim,
        model.autoencoder.temporal_factor() * wmunit_data::UNIFIED_DIM
    );
    assert!(model.dit().readout.is_some());
    assert_eq!(
        fine_tune_with(
            &unit,
            &p("wm_unit_add_readout"),
            None,
            &["--readout-weight", "1"]
        ),
        ExitCode::FAILURE
    );
    // A bottleneck between the per-frame condition and its MLP, read by the readout; kept by
    // `--init`, which cannot change it.
    let narrow = p("wm_unit_bottleneck");
    let bottleneck = [
        "--readout-weight",
        "0.5",
        "--cond-bottleneck",
        "6",
        "--unit-per-frame",
        "true",
    ];
    assert_eq!(train("unit", &narrow, "1", &bottleneck), ExitCode::SUCCESS);
    let model = WorldModel::load(Path::new(&narrow), &Device::flex()).unwrap();
    assert_eq!(model.config.dit.cond_bottleneck, 6);
    let dit = model.dit();
    assert_eq!(
        dit.bottleneck.as_ref().unwrap().weight.dims(),
        [model.config.dit.frame_cond_dim, 6]
    );
    assert_eq!(
        dit.readout.as_ref().unwrap().weight.dims(),
        [6, model.config.dit.readout_dim]
    );
    assert_eq!(
        fine_tune_with(&narrow, &p("wm_unit_bottleneck_kept"), None, &[]),
        ExitCode::SUCCESS
    );
    assert_eq!(
        fine_tune_with(
            &narrow,
            &p("wm_unit_bottleneck_changed"),
            None,
            &["--cond-bottleneck", "4"]
        ),
        ExitCode::FAILURE
    );
    // The bottleneck fitted to the actions: the readout starts as the fit's orthonormal basis
    // (one short step leaves it nearly so; a random init is far from it). It needs a bottleneck
    // and an actions readout, on a new model.
    let fitted = p("wm_unit_bottleneck_fit");
    let with_fit = [&bottleneck[..], &["--bottleneck-fit", "true"]].concat();
    assert_eq!(train("unit", &fitted, "1", &with_fit), ExitCode::SUCCESS);
    let model = WorldModel::load(Path::new(&fitted), &Device::flex()).unwrap();
    let head: Vec<f32> = model
        .dit()
        .readout
        .as_ref()
        .unwrap()
        .weight
        .val()
        .into_data()
        .try_into_vec()
        .unwrap();
    let m = model.config.dit.readout_dim;
    for a in 0..6 {
        for b in 0..6 {
            let dot: f32 = (0..m).map(|c| head[a * m + c] * head[b * m + c]).sum();
            let want = if a == b { 1.0 } else { 0.0 };
            assert!((dot - want).abs() < 0.05, "readout rows {a}·{b} = {dot}");
        }
    }
    assert_eq!(
        train(
            "unit",
            &p("wm_unit_fit_alone"),
            "1",
            &["--bottleneck-fit", "true"]
        ),
        ExitCode::FAILURE
    );
    assert_eq!(
        fine_tune_with(
            &narrow,
            &p("wm_unit_fit_init"),
            None,
            &["--bottleneck-fit", "true"]
        ),
        ExitCode::FAILURE
    );
    let bad_target = ["--readout-weight", "1", "--readout-target", "pixels"];
    assert_eq!(
        train("unit", &p("wm_unit_bad_readout"), "1", &bad_target),
        ExitCode::FAILURE
    );

    // Controllability, in-process (with the action loss gap) on both modes.
    for model in [&unit, &raw] {
        let out = p("control.json");
        let args = [
            "eval",
            "controllability",
            "--checkpoint",
            model,
            "--data",
            &humanoid,
            "--data",
            &human,
            "--episodes",
            "2",
            "--chunks",
            "2",
            "--steps",
            "1",
            "--out",
            &out,
        ];
        assert_eq!(run(&args), ExitCode::SUCCESS);
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        let es = r["embodiments"].as_array().unwrap();
        assert_eq!(es.len(), 2);
        for e in es {
            assert_eq!(e["loss_gap"].as_array().unwrap().len(), 5, "{e}");
            assert!(
                e["loss_gap"][0]["gap"]["mean"]
                    .as_f64()
                    .unwrap()
                    .is_finite()
            );
            assert_eq!(e["delta_psnr_db"]["count"], 4, "2 episodes × 2 chunks");
            assert_eq!(e["delta_psnr_per_chunk_db"].as_array().unwrap().len(), 2);
            // The locator is validated on the dataset's own frames.
            let on_truth = e["effector"]["on_truth"]["found"].as_f64().unwrap();
            assert!(on_truth > 0.9, "{e}");
            // Where found, the locator on the dataset's frames is within a pixel of the path.
            let found_error = e["effector"]["on_truth"]["found_error_px"]
                .as_f64()
                .unwrap();
            assert!(found_error < 1.0, "{e}");
            assert_eq!(e["object_per_chunk"].as_array().unwrap().len(), 2);
            // Each chunk's visible-area buckets split its object frames.
            for chunk in e["object_per_chunk"].as_array().unwrap() {
                let by_area = chunk["by_visible_area"].as_array().unwrap();
                let frames: u64 = by_area.iter().map(|b| b["frames"].as_u64().unwrap()).sum();
                assert_eq!(frames, chunk["frames"].as_u64().unwrap(), "{chunk}");
            }
            // The pooled share is the chunks' found frames over their object frames.
            let (found, frames) =
                e["object_per_chunk"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .fold((0.0, 0.0), |(f, n), c| {
                        let k = c["frames"].as_f64().unwrap();
                        (f + c["found"].as_f64().unwrap_or(0.0) * k, n + k)
                    });
            if frames > 0.0 {
                let pooled = e["object_found_pooled"].as_f64().unwrap();
                assert!((pooled - found / frames).abs() < 1e-9, "{e}");
            } else {
                assert!(e.get("object_found_pooled").is_none(), "{e}");
            }
        }
        std::fs::remove_file(&out).unwrap();
        // Episodes too short for the chunks asked for: refused, and no report is left.
        let mut long = args.to_vec();
        long[11] = "1000";
        assert_eq!(long[10], "--chunks");
        assert_eq!(run(&long), ExitCode::FAILURE);
        assert!(!Path::new(&out).exists());
    }
    // A temporally compressed autoencoder (4 frames per latent), started from the per-frame one,
    // and a world model on it: a chunk of 4 frames is one latent frame.
    let ae4 = p("ae4");
    let ae4_args = [
        "train",
        "autoencoder",
        "--data",
        &human,
        "--out",
        &ae4,
        "--steps",
        "1",
        "--batch",
        "2",
        "--temporal-factor",
        "4",
        "--init",
        &ae_dir,
    ];
    assert_eq!(run(&ae4_args), ExitCode::SUCCESS);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("ae4/report.json")).unwrap())
            .unwrap();
    assert_eq!(report["temporal_factor"], 4);
    assert!(report["single_frame_psnr_db"].as_f64().unwrap().is_finite());
    let wm4 = p("wm_raw4");
    let wm4_args = [
        &[
            "train",
            "wm",
            "--data",
            &human,
            "--data",
            &humanoid,
            "--autoencoder",
            &ae4,
            "--cond",
            "raw",
            "--out",
            &wm4,
            "--steps",
            "2",
            "--batch",
            "2",
            "--hidden",
            "32",
            "--depth",
            "1",
            "--heads",
            "2",
            "--sampler-steps",
            "1",
            "--latent-cache",
            &cache,
        ][..],
        &eval,
    ]
    .concat();
    assert_eq!(run(&wm4_args), ExitCode::SUCCESS);
    // `--init` a per-frame `raw` model onto it: its action condition is regrouped from 1 to 4
    // actions per latent frame; a `unit` model's condition cannot move, refused.
    let regrouped = p("wm_raw_regrouped");
    assert_eq!(
        from_init(&ae4, "raw", &raw, &regrouped, &[]),
        ExitCode::SUCCESS
    );
    let moved = WorldModel::load(Path::new(&regrouped), &Device::flex()).unwrap();
    assert_eq!(
        moved.config.dit.frame_cond_dim,
        5 * wmunit_data::UNIFIED_DIM
    );
    refused_init(&ae4, "unit", &unit, &p("wm_unit_refused"), &[]);
    // Sinusoidal condition features added by `--init` (the model loads and reads them); a
    // checkpoint that has them cannot change their number, nothing written.
    let fourier = p("wm_raw_fourier");
    assert_eq!(
        from_init(&ae4, "raw", &wm4, &fourier, &["--frame-cond-fourier", "2"]),
        ExitCode::SUCCESS
    );
    let f = WorldModel::load(Path::new(&fourier), &Device::flex()).unwrap();
    assert_eq!(f.config.dit.frame_cond_fourier, 2);
    assert_eq!(
        f.config.dit.frame_cond_input(),
        5 * 5 * wmunit_data::UNIFIED_DIM
    );
    let more_octaves = ["--frame-cond-fourier", "3"];
    refused_init(
        &ae4,
        "raw",
        &fourier,
        &p("wm_fourier_refused"),
        &more_octaves,
    );
    // A condition map added by `--init` (the model loads with it and its weights trained from
    // their zero start); a checkpoint that has one cannot change its width, nothing written.
    let mapped = p("wm_raw_cond_map");
    assert_eq!(
        from_init(&ae4, "raw", &wm4, &mapped, &["--cond-map", "8"]),
        ExitCode::SUCCESS
    );
    let m = WorldModel::load(Path::new(&mapped), &Device::flex()).unwrap();
    assert_eq!(m.config.dit.cond_map, 8);
    let out = m
        .dit()
        .cond_map
        .as_ref()
        .expect("a condition map")
        .out
        .weight
        .val();
    assert!(
        out.abs().max().into_scalar::<f32>() > 0.0,
        "the map's output layer left its zero start"
    );
    refused_init(
        &ae4,
        "raw",
        &mapped,
        &p("wm_cond_map_refused"),
        &["--cond-map", "4"],
    );
    // Every context a group latent (the 4 frames ending at the context frame), and rollouts
    // (the periodic evaluation's) continuing from the last generated latent.
    let wm4_grouped = p("wm_raw4_grouped");
    let grouped_args: Vec<&str> = wm4_args
        .iter()
        .map(|&a| if a == wm4 { wm4_grouped.as_str() } else { a })
        .chain(["--group-context", "1"])
        .collect();
    assert_eq!(run(&grouped_args), ExitCode::SUCCESS);
    let evals =
        std::fs::read_to_string(dir.path().join("wm_raw4_grouped/training_eval.jsonl")).unwrap();
    let row: serde_json::Value = serde_json::from_str(evals.lines().next().unwrap()).unwrap();
    assert_eq!(row["frames"], 8, "{row}");
    let evals = std::fs::read_to_string(dir.path().join("wm_raw4/training_eval.jsonl")).unwrap();
    let row: serde_json::Value = serde_json::from_str(evals.lines().next().unwrap()).unwrap();
    assert_eq!(row["frames"], 8, "{row}");
    let model = WorldModel::load(Path::new(&wm4), &Device::flex()).unwrap();
    assert_eq!(
        (model.latent_frames(), model.info().frames_per_chunk),
        (1, 4)
    );
    // A horizon the temporal factor does not divide is refused.
    let wm_bad = p("wm_bad");
    let bad: Vec<&str> = wm4_args
        .iter()
        .map(|&a| if a == wm4 { wm_bad.as_str() } else { a })
        .chain(["--horizon", "6"])
        .collect();
    assert_eq!(run(&bad), ExitCode::FAILURE);
    assert!(!dir.path().join("wm_bad/model.safetensors").exists());
    // The position input: off by default, added to a checkpoint without it by `--init`, never
    // silently dropped.
    assert!(!model.config.dit.position_input);
    let with_out = |out: &str, extra: &[&'static str]| -> Vec<String> {
        wm4_args
            .iter()
            .map(|&a| {
                if a == wm4 {
                    out.to_string()
                } else {
                    a.to_string()
                }
            })
            .chain(extra.iter().map(|s| s.to_string()))
            .collect()
    };
    let run_owned = |args: &[String]| run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let nopos = p("wm_nopos");
    assert_eq!(
        run_owned(&with_out(&nopos, &["--position-input", "false"])),
        ExitCode::SUCCESS
    );
    let config = |dir: &str| {
        WorldModel::load(Path::new(dir), &Device::flex())
            .unwrap()
            .config
    };
    assert!(!config(&nopos).dit.position_input);
    let addpos = p("wm_addpos");
    let mut add = with_out(&addpos, &["--position-input", "true"]);
    add.extend(["--init".to_string(), nopos.clone()]);
    assert_eq!(run_owned(&add), ExitCode::SUCCESS);
    assert!(config(&addpos).dit.position_input);
    let mut dropping = with_out(&p("wm_droppos"), &["--position-input", "false"]);
    dropping.extend(["--init".to_string(), addpos.clone()]);
    assert_eq!(run_owned(&dropping), ExitCode::FAILURE);
    // WM-Action: an action-only tokenizer (no visual anchoring) conditions the third mode.
    let tok_a = p("tok_action");
    let action_only = [
        "train",
        "tokenizer",
        "--data",
        &human,
        "--data",
        &humanoid,
        "--out",
        &tok_a,
        "--steps",
        "1",
        "--batch",
        "2",
        "--action-only",
    ];
    assert_eq!(run(&action_only), ExitCode::SUCCESS);
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("tok_action/config.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(cfg["reconstruction_loss_weights"]["vision"], 0.0);
    let wm_action = [
        "train",
        "wm",
        "--data",
        &human,
        "--autoencoder",
        &ae_dir,
        "--tokenizer",
        &tok_a,
        "--cond",
        "action-tokenizer",
        "--out",
        &p("wm_action"),
        "--steps",
        "1",
        "--batch",
        "2",
        "--hidden",
        "32",
        "--depth",
        "1",
        "--heads",
        "2",
        "--latent-cache",
        &cache,
    ];
    assert_eq!(run(&wm_action), ExitCode::SUCCESS);
    let cfg = std::fs::read_to_string(dir.path().join("wm_action/config.json")).unwrap();
    assert!(cfg.contains("\"action-tokenizer\""), "{cfg}");
    // A mode without its tokenizer, and a resume into another mode, are refused.
    assert_eq!(
        run(&[
            "train",
            "wm",
            "--data",
            &human,
            "--autoencoder",
            &ae_dir,
            "--cond",
            "unit",
            "--out",
            &p("x")
        ]),
        ExitCode::FAILURE
    );
    assert_eq!(train("raw", &unit, "4", &["--resume"]), ExitCode::FAILURE);

    let demo = p("demo");
    let common = [
        "--checkpoint",
        unit.as_str(),
        "--out",
        demo.as_str(),
        "--chunks",
        "1",
        "--steps",
        "1",
    ];
    assert_eq!(run(&[&["demo"][..], &common].concat()), ExitCode::SUCCESS);
    for f in ["demo.mp4", "demo.gif", "metrics.json"] {
        assert!(dir.path().join("demo").join(f).is_file(), "{f}");
    }
    let scores: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("demo/metrics.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(scores.as_array().unwrap().len(), 3);
    let cross = [
        &["demo", "cross-embodiment", "--raw-checkpoint", raw.as_str()][..],
        &common,
    ]
    .concat();
    assert_eq!(run(&cross), ExitCode::SUCCESS);
    for f in [
        "human_to_humanoid.mp4",
        "humanoid_to_human.gif",
        "cross_embodiment.json",
    ] {
        assert!(dir.path().join("demo").join(f).is_file(), "{f}");
    }
    // The same demo against two running servers gives the same scores (the server's batching
    // may move a pixel by at most 1/255, hence the tolerance) and the same files.
    let local_scores = scores_of(&dir.path().join("demo/cross_embodiment.json"));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let start = |ckpt: &str| {
        let model = WorldModel::load(Path::new(ckpt), &Device::flex()).unwrap();
        rt.block_on(RunningServer::start(
            model,
            ServerConfig::default(),
            "127.0.0.1:0".parse().unwrap(),
        ))
        .unwrap()
    };
    let (unit_server, raw_server) = (start(&unit), start(&raw));
    let remote_out = p("demo_remote");
    let remote = [
        "demo",
        "cross-embodiment",
        "--server",
        &unit_server.url(),
        "--raw-server",
        &raw_server.url(),
        "--out",
        &remote_out,
        "--chunks",
        "1",
        "--steps",
        "1",
    ];
    assert_eq!(run(&remote), ExitCode::SUCCESS);
    let remote_scores = scores_of(&dir.path().join("demo_remote/cross_embodiment.json"));
    assert_eq!(local_scores.len(), remote_scores.len());
    for ((panel, l), (panel_r, r)) in local_scores.iter().zip(&remote_scores) {
        assert_eq!(panel, panel_r);
        assert!((l[0] - r[0]).abs() < 0.5, "{panel}: PSNR {l:?} vs {r:?}");
        assert!((l[1] - r[1]).abs() < 0.02, "{panel}: SSIM {l:?} vs {r:?}");
    }
    assert!(
        dir.path()
            .join("demo_remote/human_to_humanoid.mp4")
            .is_file()
    );
    // A server given where the raw model belongs is refused, as is `--local` with a server.
    let swapped_servers = [
        "demo",
        "cross-embodiment",
        "--server",
        &raw_server.url(),
        "--raw-server",
        &unit_server.url(),
        "--out",
        &remote_out,
        "--chunks",
        "1",
    ];
    assert_eq!(run(&swapped_servers), ExitCode::FAILURE);
    let both = [
        "demo",
        "cross-embodiment",
        "--local",
        "--server",
        &unit_server.url(),
    ];
    assert_ne!(run(&both), ExitCode::SUCCESS);
    for s in [unit_server, raw_server] {
        rt.block_on(s.shutdown()).unwrap();
    }

    // The raw checkpoint is refused where a UniT one is needed.
    let swapped = [
        "demo",
        "cross-embodiment",
        "--checkpoint",
        raw.as_str(),
        "--raw-checkpoint",
        unit.as_str(),
        "--out",
        demo.as_str(),
        "--chunks",
        "1",
    ];
    assert_eq!(run(&swapped), ExitCode::FAILURE);
}
