//! `wmunit tokenizer encode` end to end: a safetensors batch in, the official tokenizer's
//! outputs out (the tiny official-format checkpoint and references of `wmunit-model`'s tests).

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

mod common;

use std::path::PathBuf;

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

fn data() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("model/tests/data")
}

fn f32s(t: &TensorView<'_>) -> Vec<f32> {
    t.data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn run(args: &[&str]) -> std::process::ExitCode {
    wmunit_cli::main_with_args(std::iter::once("wmunit").chain(args.iter().copied()))
}

#[test]
fn encode_matches_the_official_outputs() {
    let refs_bytes = std::fs::read(data().join("unit_tiny_refs.safetensors")).unwrap();
    let refs = SafeTensors::deserialize(&refs_bytes).unwrap();
    let dir = tempfile::tempdir().unwrap();
    // Inputs as a user would store them: state as [B, S], ids as int32, flags as uint8.
    let state = refs.tensor("in.state").unwrap();
    let ids: Vec<u8> = refs
        .tensor("in.embodiment_id")
        .unwrap()
        .data()
        .chunks_exact(8)
        .flat_map(|c| (i64::from_le_bytes(c.try_into().unwrap()) as i32).to_le_bytes())
        .collect();
    let flag = |name: &str| -> Vec<u8> {
        refs.tensor(name)
            .unwrap()
            .data()
            .chunks_exact(8)
            .map(|c| c[0])
            .collect()
    };
    let (pv, pa) = (flag("in.pv"), flag("in.pa"));
    let tensors = vec![
        ("actions".to_string(), refs.tensor("in.actions").unwrap()),
        (
            "state".to_string(),
            TensorView::new(Dtype::F32, vec![4, 128], state.data()).unwrap(),
        ),
        (
            "embodiment_id".to_string(),
            TensorView::new(Dtype::I32, vec![4], &ids).unwrap(),
        ),
        (
            "pv".to_string(),
            TensorView::new(Dtype::U8, vec![4], &pv).unwrap(),
        ),
        (
            "pa".to_string(),
            TensorView::new(Dtype::U8, vec![4], &pa).unwrap(),
        ),
        (
            "imagenet_obs_images".to_string(),
            refs.tensor("in.imagenet_obs_images").unwrap(),
        ),
        (
            "imagenet_goal_images".to_string(),
            refs.tensor("in.imagenet_goal_images").unwrap(),
        ),
    ];
    let input = dir.path().join("in.safetensors");
    safetensors::serialize_to_file(tensors, None, &input).unwrap();
    let output = dir.path().join("out.safetensors");
    let ckpt = data().join("unit_tiny");
    let code = run(&[
        "tokenizer",
        "encode",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        output.to_str().unwrap(),
    ]);
    assert_eq!(code, std::process::ExitCode::SUCCESS);
    let out_bytes = std::fs::read(&output).unwrap();
    let out = SafeTensors::deserialize(&out_bytes).unwrap();
    // The images go through the checkpoint's own DINOv2, so this checks the whole chain.
    for (ours, theirs, tol) in [
        ("before_quant", "out.before_quant", 1e-4),
        ("quantized", "out.quantized", 1e-4),
        ("action_query_features", "out.action_tokens", 1e-4),
    ] {
        let (a, b) = (out.tensor(ours).unwrap(), refs.tensor(theirs).unwrap());
        assert_eq!(a.shape(), b.shape(), "{ours}");
        let worst = f32s(&a)
            .iter()
            .zip(f32s(&b))
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < tol, "{ours}: {worst}");
    }
    let idx = out.tensor("indices").unwrap();
    assert_eq!(idx.dtype(), Dtype::I64);
    assert_eq!(idx.data(), refs.tensor("out.indices").unwrap().data());

    // Without pv/pa: the action-only route (what the world model consumes).
    let only: Vec<(String, TensorView<'_>)> = vec![
        ("actions".to_string(), refs.tensor("in.actions").unwrap()),
        ("state".to_string(), refs.tensor("in.state").unwrap()),
        (
            "embodiment_id".to_string(),
            refs.tensor("in.embodiment_id").unwrap(),
        ),
    ];
    safetensors::serialize_to_file(only, None, &input).unwrap();
    assert_eq!(
        run(&[
            "tokenizer",
            "encode",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            output.to_str().unwrap()
        ]),
        std::process::ExitCode::SUCCESS
    );
    let out_bytes = std::fs::read(&output).unwrap();
    let out = SafeTensors::deserialize(&out_bytes).unwrap();
    assert_eq!(
        out.tensor("indices").unwrap().data(),
        refs.tensor("act.indices").unwrap().data()
    );

    // Bad input names the tensor.
    let bad = vec![("actions".to_string(), refs.tensor("in.actions").unwrap())];
    safetensors::serialize_to_file(bad, None, &input).unwrap();
    std::fs::remove_file(&output).unwrap();
    assert_ne!(
        run(&[
            "tokenizer",
            "encode",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            output.to_str().unwrap()
        ]),
        std::process::ExitCode::SUCCESS
    );
    assert!(!output.exists(), "no output on error");
}

/// The shipped tokenizer (`weights/unit-tokenizer-tabletop`) loads and is the one its MANIFEST
/// entry describes: on fresh held-out episodes its codes reconstruct the actions to an MSE below
/// 0.1 (measured 0.03–0.04; the step-500 tokenizer shipped before it had 0.40), and it is the
/// tokenizer inside the shipped unit world model.
#[test]
fn the_shipped_tokenizer_reconstructs_held_out_actions() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    for kind in ["human", "humanoid"] {
        common::generate_tabletop(&p(kind), kind, 3, true, 11);
    }
    let weights = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("weights");
    let shipped = weights.join("unit-tokenizer-tabletop");
    let inside = weights.join("wm-unit-tabletop/tokenizer");
    for file in ["model.safetensors", "config.json", "normalizers.json"] {
        assert!(
            std::fs::read(shipped.join(file)).unwrap() == std::fs::read(inside.join(file)).unwrap(),
            "{file}: the unit world model's tokenizer is not the shipped one"
        );
    }
    let report = [
        "tokenizer",
        "report",
        "--checkpoint",
        shipped.to_str().unwrap(),
        "--data",
        &p("human"),
        "--data",
        &p("humanoid"),
        "--out",
        &p("report"),
    ];
    assert_eq!(run(&report), std::process::ExitCode::SUCCESS);
    let r: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("report/report.json")).unwrap(),
    )
    .unwrap();
    let rows = r["tokenizers"][0]["reconstruction"].as_array().unwrap();
    let mse: Vec<f64> = rows
        .iter()
        .map(|e| e["action_mse"].as_f64().unwrap())
        .collect();
    assert_eq!(mse.len(), 2, "{r}");
    assert!(mse.iter().all(|&m| m < 0.1), "{mse:?}");
    // Every row has its five linear probes, each a finite R² (at most 1: these episodes give
    // far more than the 4 windows a probe needs); their arithmetic is tested in `linear_probe`.
    for e in rows {
        assert!(e["windows"].as_u64().unwrap() >= 4, "{e}");
        for key in [
            "state",
            "last_action",
            "motion",
            "actions_given_state",
            "actions_from_state",
        ] {
            let v = e["probe_r2"][key].as_f64();
            assert!(v.is_some_and(|x| x.is_finite() && x <= 1.0), "{key}: {e}");
        }
        // One motion probe per real dimension of the embodiment.
        let dims = e["probe_r2"]["motion_by_dimension"].as_array().unwrap();
        let humanoid = e["embodiment"].as_str().unwrap().ends_with("humanoid");
        let expected = if humanoid { 5 } else { 8 };
        assert_eq!(dims.len(), expected, "{e}");
        assert!(
            dims.iter().all(|v| v.as_f64().is_some_and(|x| x <= 1.0)),
            "{e}"
        );
    }
}
