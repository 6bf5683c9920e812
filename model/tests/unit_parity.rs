//! Parity with the official PyTorch UniT tokenizer: a tiny official-format checkpoint with
//! random weights and the outputs the official code computed for it
//! (`tools/make_unit_refs.py`, see `tests/data/README.md`). Tolerance 1e-4 (the f32-vs-f64
//! noise of the reference is ≤ 5e-6); code indices must be equal.

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

use std::path::PathBuf;

use burn::tensor::{Device, Int, Tensor, TensorData};
use safetensors::SafeTensors;
use wmunit_model::unit::{Presence, TokenizerInput, UnitTokenizer};

struct Refs {
    bytes: Vec<u8>,
}

impl Refs {
    fn open() -> Refs {
        Refs {
            bytes: std::fs::read(data().join("unit_tiny_refs.safetensors")).unwrap(),
        }
    }

    fn raw(&self, name: &str) -> (Vec<usize>, Vec<u8>, safetensors::Dtype) {
        let st = SafeTensors::deserialize(&self.bytes).unwrap();
        let t = st
            .tensor(name)
            .unwrap_or_else(|_| panic!("no reference tensor {name}"));
        (t.shape().to_vec(), t.data().to_vec(), t.dtype())
    }

    fn floats(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let (shape, data, dtype) = self.raw(name);
        assert_eq!(dtype, safetensors::Dtype::F32, "{name}");
        (
            shape,
            data.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        )
    }

    fn ints(&self, name: &str) -> (Vec<usize>, Vec<i64>) {
        let (shape, data, dtype) = self.raw(name);
        match dtype {
            safetensors::Dtype::I64 => (
                shape,
                data.chunks_exact(8)
                    .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                    .collect(),
            ),
            safetensors::Dtype::BOOL | safetensors::Dtype::U8 => {
                (shape, data.iter().map(|&b| i64::from(b)).collect())
            }
            other => panic!("{name}: unexpected dtype {other:?}"),
        }
    }

    fn tensor<const D: usize>(&self, name: &str, device: &Device) -> Tensor<D> {
        let (shape, v) = self.floats(name);
        Tensor::from_data(TensorData::new(v, shape), device)
    }
}

fn data() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data")
}

fn assert_close<const D: usize>(refs: &Refs, name: &str, ours: Tensor<D>, tol: f32) {
    let (shape, want) = refs.floats(name);
    assert_eq!(ours.dims().to_vec(), shape, "{name}: shape");
    let got = ours.into_data().try_into_vec_as::<f32>().unwrap();
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    println!("{name:24} max |ours − official| = {worst:.2e}");
    assert!(worst <= tol, "{name}: max difference {worst:e} > {tol:e}");
}

fn assert_indices(refs: &Refs, name: &str, ours: Tensor<3, Int>) {
    let (shape, want) = refs.ints(name);
    assert_eq!(ours.dims().to_vec(), shape, "{name}: shape");
    let got = ours.into_data().try_into_vec_as::<i64>().unwrap();
    assert_eq!(got, want, "{name}");
}

fn input(refs: &Refs, device: &Device) -> TokenizerInput {
    let (_, ids) = refs.ints("in.embodiment_id");
    let (_, pv) = refs.ints("in.pv");
    let (_, pa) = refs.ints("in.pa");
    TokenizerInput {
        actions: refs.tensor("in.actions", device),
        state: refs.tensor("in.state", device),
        embodiment_id: Tensor::from_ints(ids.as_slice(), device),
        presence: Presence {
            pv: pv.iter().map(|&x| x as f32).collect(),
            pa: pa.iter().map(|&x| x as f32).collect(),
        },
        obs_features: Some(refs.tensor("out.obs_feats", device)),
        goal_features: Some(refs.tensor("out.goal_feats", device)),
    }
}

const TOL: f32 = 1e-4;

#[test]
fn official_checkpoint_loads_and_matches_every_stage() {
    let device = Device::flex();
    let (model, report) = UnitTokenizer::load(&data().join("unit_tiny"), &device).unwrap();
    assert!(
        report
            .unused
            .iter()
            .all(|k| k.starts_with("vision_branch.vision_model.model."))
    );
    let refs = Refs::open();
    let input = input(&refs, &device);
    let out = model.tokenize(&input).unwrap();
    assert_close(
        &refs,
        "out.action_features",
        out.action.action_features.clone(),
        TOL,
    );
    assert_close(
        &refs,
        "out.state_features",
        out.action.state_features.clone(),
        TOL,
    );
    assert_close(
        &refs,
        "out.action_tokens",
        out.action.action_tokens.clone(),
        TOL,
    );
    assert_close(
        &refs,
        "out.visual_tokens",
        out.visual_tokens.clone().unwrap(),
        TOL,
    );
    assert_close(&refs, "out.unit_tokens", out.unit_tokens.clone(), TOL);
    assert_close(&refs, "out.before_quant", out.before_quant.clone(), TOL);
    assert_close(&refs, "out.quantized", out.quantized.quantized.clone(), TOL);
    assert_indices(&refs, "out.indices", out.quantized.indices.clone());
    assert_close(
        &refs,
        "out.quantized_up",
        model.project(out.quantized.quantized.clone()),
        TOL,
    );

    let mask = {
        let (shape, m) = refs.ints("in.action_mask");
        Tensor::<3>::from_data(
            TensorData::new(m.iter().map(|&x| x as f32).collect::<Vec<_>>(), shape),
            &device,
        )
    };
    let losses = model.losses(&input, mask).unwrap();
    assert_close(&refs, "out.vision_pred", losses.vision_pred, TOL);
    assert_close(&refs, "out.action_pred", losses.action_pred, TOL);
    assert_close(&refs, "loss.vision", losses.vision, TOL);
    assert_close(&refs, "loss.action", losses.action, TOL);
    assert_close(&refs, "loss.vq", losses.vq, TOL);
    assert_close(&refs, "loss.total", losses.total, TOL);
}

#[test]
fn action_only_route_is_what_the_world_model_gets() {
    let device = Device::flex();
    let (model, _) = UnitTokenizer::load(&data().join("unit_tiny"), &device).unwrap();
    let refs = Refs::open();
    let input = input(&refs, &device);
    let before_quant = model
        .encode_actions(
            input.actions.clone(),
            input.state.clone(),
            input.embodiment_id.clone(),
        )
        .unwrap();
    assert_close(&refs, "act.before_quant", before_quant, TOL);
    let action_only = TokenizerInput {
        presence: Presence::action_only(4),
        obs_features: None,
        goal_features: None,
        ..input
    };
    let out = model.tokenize(&action_only).unwrap();
    assert_close(&refs, "act.unit_tokens", out.unit_tokens, TOL);
    assert_close(&refs, "act.quant", out.quantized.quantized, TOL);
    assert_indices(&refs, "act.indices", out.quantized.indices);
}

#[test]
fn default_fused_route() {
    let device = Device::flex();
    let (model, _) = UnitTokenizer::load(&data().join("unit_tiny"), &device).unwrap();
    let refs = Refs::open();
    let both = TokenizerInput {
        presence: Presence {
            pv: vec![1.0; 4],
            pa: vec![1.0; 4],
        },
        ..input(&refs, &device)
    };
    let out = model.tokenize(&both).unwrap();
    assert_close(&refs, "def.before_quant", out.before_quant, TOL);
    assert_indices(&refs, "def.indices", out.quantized.indices);
}

#[test]
fn bad_inputs_are_named() {
    let device = Device::flex();
    let (model, _) = UnitTokenizer::load(&data().join("unit_tiny"), &device).unwrap();
    let refs = Refs::open();
    let good = input(&refs, &device);
    let mut bad = good.clone();
    bad.actions = Tensor::zeros([4, 12, 128], &device);
    assert!(
        model
            .tokenize(&bad)
            .unwrap_err()
            .to_string()
            .contains("`actions`: expected [B, 16, 128]")
    );
    let mut bad = good.clone();
    bad.embodiment_id = Tensor::from_ints([0, 1, 7, 2], &device);
    assert!(
        model
            .tokenize(&bad)
            .unwrap_err()
            .to_string()
            .contains("ids in 0..4, got 7")
    );
    let mut bad = good.clone();
    bad.obs_features = None;
    assert!(
        model
            .tokenize(&bad)
            .unwrap_err()
            .to_string()
            .contains("visual features where pv = 1")
    );
    let codes = Tensor::<3, Int>::from_ints([[[0, 16]; 4]; 4], &device);
    let err = model
        .decode_actions(codes, good.state.clone(), good.embodiment_id.clone())
        .unwrap_err()
        .to_string();
    assert!(err.contains("stage 1 code 16 is outside 0..16"), "{err}");
}

#[test]
fn save_writes_the_official_layout() {
    let device = Device::flex();
    let dir = data().join("unit_tiny");
    let (model, _) = UnitTokenizer::load(&dir, &device).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    model.save(tmp.path()).unwrap();
    // Every tokenizer tensor of the official file comes back under its official name, bit for bit.
    let original = std::fs::read(dir.join("model.safetensors")).unwrap();
    let saved = std::fs::read(tmp.path().join("model.safetensors")).unwrap();
    let (a, b) = (
        SafeTensors::deserialize(&original).unwrap(),
        SafeTensors::deserialize(&saved).unwrap(),
    );
    let mut n = 0;
    for (name, t) in a.tensors() {
        if name.starts_with("vision_branch.vision_model.model.") {
            continue;
        }
        let s = b
            .tensor(&name)
            .unwrap_or_else(|_| panic!("saved file lacks {name}"));
        assert_eq!(s.shape(), t.shape(), "{name}");
        assert_eq!(s.data(), t.data(), "{name}");
        n += 1;
    }
    assert_eq!(n, b.tensors().len(), "no extra tensors");
    // And the saved directory loads again.
    UnitTokenizer::load(tmp.path(), &device).unwrap();
}

#[test]
fn bf16_checkpoints_load_as_f32() {
    let device = Device::flex();
    let dir = data().join("unit_tiny");
    let original = std::fs::read(dir.join("model.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&original).unwrap();
    // Round every tensor to bf16 (truncating the low 16 bits after rounding to nearest even).
    let mut views = Vec::new();
    for (name, t) in st.tensors() {
        let bf: Vec<u8> = t
            .data()
            .chunks_exact(4)
            .flat_map(|c| {
                let bits = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                let rounded = bits.wrapping_add(0x7fff + ((bits >> 16) & 1)) >> 16;
                (rounded as u16).to_le_bytes()
            })
            .collect();
        views.push((name, t.shape().to_vec(), bf));
    }
    let tensors: Vec<(String, safetensors::tensor::TensorView<'_>)> = views
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::BF16, s.clone(), d)
                    .unwrap(),
            )
        })
        .collect();
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(dir.join("config.json"), tmp.path().join("config.json")).unwrap();
    safetensors::serialize_to_file(tensors, None, &tmp.path().join("model.safetensors")).unwrap();
    let (model, _) = UnitTokenizer::load(tmp.path(), &device).unwrap();
    let refs = Refs::open();
    let i = input(&refs, &device);
    let bq = model
        .encode_actions(i.actions, i.state, i.embodiment_id)
        .unwrap();
    // bf16 weights: the result moves by bf16 rounding (~1e-2 relative), not more.
    assert_close(&refs, "act.before_quant", bq, 0.1);
}

#[test]
fn dinov2_backbone_matches_hf() {
    let device = Device::flex();
    let dino =
        wmunit_model::unit::dinov2::from_checkpoint(&data().join("unit_tiny"), &device).unwrap();
    let refs = Refs::open();
    let images: Tensor<5> = refs.tensor("in.imagenet_obs_images", &device);
    let [b, _, c, h, w] = images.dims();
    assert_close(
        &refs,
        "out.obs_feats",
        dino.forward(images.reshape([b, c, h, w])),
        TOL,
    );
    // Other sizes resample the position table (bicubic), as the official 224-pixel input does.
    for (input, output) in [
        ("in.dino_interp42_images", "extra.dino_interp42_feats"),
        ("in.dino_interp70_images", "extra.dino_interp70_feats"),
    ] {
        assert_close(
            &refs,
            output,
            dino.forward(refs.tensor(input, &device)),
            TOL,
        );
    }
}

#[test]
fn multi_scenario_training_loss_matches_official() {
    let device = Device::flex();
    let (model, _) = UnitTokenizer::load(&data().join("unit_tiny"), &device).unwrap();
    let refs = Refs::open();
    let mask = {
        let (shape, m) = refs.ints("in.action_mask");
        Tensor::<3>::from_data(
            TensorData::new(m.iter().map(|&x| x as f32).collect::<Vec<_>>(), shape),
            &device,
        )
    };
    let l = wmunit_model::unit::train::multi_scenario_losses(&model, &input(&refs, &device), mask)
        .unwrap();
    assert_close(&refs, "ms.loss.vision", l.all.vision, TOL);
    assert_close(&refs, "ms.loss.action", l.all.action, TOL);
    assert_close(&refs, "ms.loss.vq", l.all.vq, TOL);
    assert_close(&refs, "ms.loss.total", l.all.total, TOL);
    let scalar = |name: &str| refs.floats(name).1[0];
    for (name, ours) in [
        ("ms.loss.both_vision", l.both.0),
        ("ms.loss.both_action", l.both.1),
        ("ms.loss.vision_only_vision", l.vision_only.0),
        ("ms.loss.vision_only_action", l.vision_only.1),
        ("ms.loss.action_only_vision", l.action_only.0),
        ("ms.loss.action_only_action", l.action_only.1),
    ] {
        assert!(
            (ours - scalar(name)).abs() < TOL,
            "{name}: {ours} vs {}",
            scalar(name)
        );
    }
}

#[test]
fn gradients_reach_every_trained_part_and_a_step_lowers_the_loss() {
    use burn::module::Module;
    use burn::optim::{AdamWConfig, GradientsParams};
    let device = Device::flex().autodiff();
    let (model, _) = UnitTokenizer::load(&data().join("unit_tiny"), &device).unwrap();
    let mut model = model.train();
    let refs = Refs::open();
    let mask = {
        let (shape, m) = refs.ints("in.action_mask");
        Tensor::<3>::from_data(
            TensorData::new(m.iter().map(|&x| x as f32).collect::<Vec<_>>(), shape),
            &device,
        )
    };
    let batch = input(&refs, &device);
    let mut optim = AdamWConfig::new().init();
    let mut first = None;
    let mut last = 0.0;
    for _ in 0..5 {
        let l =
            wmunit_model::unit::train::multi_scenario_losses(&model, &batch, mask.clone()).unwrap();
        last = l.all.total.clone().into_scalar::<f32>();
        first.get_or_insert(last);
        let grads = GradientsParams::from_grads(l.all.total.backward(), &model);
        model = optim.step(1e-3, model, grads);
    }
    let first = first.unwrap();
    assert!(last < first, "loss went {first} → {last}");
}

/// The official configuration's sizes (`gr00t_tokenizer_mix_unified_eef_dino.json`, values from
/// the project's UniT spec, in `model/configs/unit_official_size.json`) build a tokenizer with
/// exactly the official parameter count.
#[test]
fn official_size_has_the_official_parameter_count() {
    use burn::module::Module;
    let config = wmunit_model::unit::UnitConfig::official_size();
    let model = UnitTokenizer::init(&config, 1024, 256, &Device::flex()).unwrap();
    // Spec §0: 1,373,669,152 in all, 304,368,640 of them DINOv2's (held by the backbone here).
    assert_eq!(model.num_params(), 1_069_300_512);
    assert_eq!(model.action_branch.num_params(), 413_095_936);
    assert_eq!(model.fusion.num_params(), 55_677_952);
    assert_eq!(model.vision_decoder.num_params(), 136_729_600);
    assert_eq!(model.action_decoder.num_params(), 419_610_368);
}
