//! DINOv2 (HF `Dinov2Model` parameter names) as UniT's visual backbone: patch tokens of one
//! hidden layer (`hidden_states[layer]`, before the final LayerNorm), CLS dropped. Position
//! embeddings are resized like HF: bicubic (A = −0.75, `align_corners = False`) in f32.

use std::path::Path;

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::store::{
    FloatCastAdapter, ModuleAdapter, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore,
};
use burn::tensor::activation::gelu;
use burn::tensor::{DType, Device, Tensor, TensorData};
use serde::Deserialize;

use super::UnitError;
use super::backbone::VisualBackbone;
use crate::nn::vit::{Attention, Dense, SelfAttention};

/// The fields of an HF `Dinov2Config` this model uses.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Dinov2Config {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    #[serde(default = "mlp_ratio")]
    pub mlp_ratio: f64,
    #[serde(default = "patch")]
    pub patch_size: usize,
    #[serde(default = "image")]
    pub image_size: usize,
    #[serde(default = "eps")]
    pub layer_norm_eps: f64,
}

fn mlp_ratio() -> f64 {
    4.0
}
fn patch() -> usize {
    14
}
fn image() -> usize {
    518
}
fn eps() -> f64 {
    1e-6
}

#[derive(Module, Debug)]
pub struct PatchEmbeddings {
    pub projection: Conv2d,
}

#[derive(Module, Debug)]
pub struct Dinov2Embeddings {
    pub cls_token: Param<Tensor<3>>,
    pub mask_token: Param<Tensor<2>>,
    pub position_embeddings: Param<Tensor<3>>,
    pub patch_embeddings: PatchEmbeddings,
}

#[derive(Module, Debug)]
pub struct LayerScale {
    pub lambda1: Param<Tensor<1>>,
}

#[derive(Module, Debug)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

#[derive(Module, Debug)]
pub struct Dinov2Layer {
    pub norm1: LayerNorm,
    pub attention: Attention,
    pub layer_scale1: LayerScale,
    pub norm2: LayerNorm,
    pub mlp: Mlp,
    pub layer_scale2: LayerScale,
}

#[derive(Module, Debug)]
pub struct Dinov2Encoder {
    pub layer: Vec<Dinov2Layer>,
}

#[derive(Module, Debug)]
pub struct Dinov2 {
    pub embeddings: Dinov2Embeddings,
    pub encoder: Dinov2Encoder,
    pub layernorm: LayerNorm,
    pub patch_size: usize,
    /// Which `hidden_states` entry to return (negative counts from the end, like Python).
    pub layer_index: i64,
}

impl Dinov2Config {
    pub fn init(&self, layer_index: i64, device: &Device) -> Dinov2 {
        let h = self.hidden_size;
        let mlp = (h as f64 * self.mlp_ratio) as usize;
        let norm = || {
            LayerNormConfig::new(h)
                .with_epsilon(self.layer_norm_eps)
                .init(device)
        };
        let lin = |i, o| LinearConfig::new(i, o).init(device);
        let scale = || LayerScale {
            lambda1: Initializer::Ones.init([h], device),
        };
        let grid = self.image_size / self.patch_size;
        let normal = Initializer::Normal {
            mean: 0.0,
            std: 0.02,
        };
        Dinov2 {
            embeddings: Dinov2Embeddings {
                cls_token: normal.init([1, 1, h], device),
                mask_token: Initializer::Zeros.init([1, h], device),
                position_embeddings: normal.init([1, grid * grid + 1, h], device),
                patch_embeddings: PatchEmbeddings {
                    projection: Conv2dConfig::new([3, h], [self.patch_size, self.patch_size])
                        .with_stride([self.patch_size, self.patch_size])
                        .init(device),
                },
            },
            encoder: Dinov2Encoder {
                layer: (0..self.num_hidden_layers)
                    .map(|_| Dinov2Layer {
                        norm1: norm(),
                        attention: Attention {
                            attention: SelfAttention {
                                query: lin(h, h),
                                key: lin(h, h),
                                value: lin(h, h),
                                heads: self.num_attention_heads,
                                // A frozen backbone: never trained here.
                                attention_dropout: 0.0,
                            },
                            output: Dense { dense: lin(h, h) },
                        },
                        layer_scale1: scale(),
                        norm2: norm(),
                        mlp: Mlp {
                            fc1: lin(h, mlp),
                            fc2: lin(mlp, h),
                        },
                        layer_scale2: scale(),
                    })
                    .collect(),
            },
            layernorm: norm(),
            patch_size: self.patch_size,
            layer_index,
        }
    }

    /// The config of a known DINOv2 release, for checkpoints that name one by hub id.
    pub fn known(name: &str) -> Option<Dinov2Config> {
        let (h, l, heads) = match name.rsplit('/').next()? {
            "dinov2-small" => (384, 12, 6),
            "dinov2-base" => (768, 12, 12),
            "dinov2-large" => (1024, 24, 16),
            "dinov2-giant" => (1536, 40, 24),
            _ => return None,
        };
        Some(Dinov2Config {
            hidden_size: h,
            num_hidden_layers: l,
            num_attention_heads: heads,
            mlp_ratio: 4.0,
            patch_size: 14,
            image_size: 518,
            layer_norm_eps: 1e-6,
        })
    }
}

/// Bicubic resampling weights `[out, in]` along one axis, as torch computes them for
/// `interpolate(mode="bicubic", align_corners=False)` (taps clamped to the border).
fn bicubic_matrix(n_in: usize, n_out: usize) -> Vec<f32> {
    const A: f32 = -0.75;
    let cubic1 = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let cubic2 = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    let scale = n_in as f32 / n_out as f32;
    let mut m = vec![0.0f32; n_out * n_in];
    for o in 0..n_out {
        let src = scale * (o as f32 + 0.5) - 0.5;
        let x0 = src.floor();
        let t = src - x0;
        let w = [cubic2(t + 1.0), cubic1(t), cubic1(1.0 - t), cubic2(2.0 - t)];
        for (k, wk) in w.iter().enumerate() {
            let idx = (x0 as i64 - 1 + k as i64).clamp(0, n_in as i64 - 1) as usize;
            m[o * n_in + idx] += wk;
        }
    }
    m
}

impl Dinov2 {
    fn hidden(&self) -> usize {
        self.embeddings.cls_token.dims()[2]
    }

    /// Position embeddings for an `gh × gw` patch grid.
    fn positions(&self, gh: usize, gw: usize) -> Tensor<3> {
        let pos = self.embeddings.position_embeddings.val();
        let [_, n, c] = pos.dims();
        let side = ((n - 1) as f64).sqrt().round() as usize;
        if side * side == gh * gw && gh == gw {
            return pos;
        }
        let device = pos.device();
        let cls = pos.clone().narrow(1, 0, 1);
        let grid = pos.narrow(1, 1, n - 1).reshape([side, side, c]); // (y, x, c)
        let wy = Tensor::<2>::from_data(
            TensorData::new(bicubic_matrix(side, gh), [gh, side]),
            &device,
        );
        let wx = Tensor::<2>::from_data(
            TensorData::new(bicubic_matrix(side, gw), [gw, side]),
            &device,
        );
        // Along y: (gh, side) · (side, side·c); then along x per output row.
        let along_y = wy
            .matmul(grid.reshape([side, side * c]))
            .reshape([gh, side, c]);
        let along_x = wx
            .unsqueeze_dim::<3>(0)
            .expand([gh, gw, side])
            .matmul(along_y); // (gh, gw, c)
        Tensor::cat(vec![cls, along_x.reshape([1, gh * gw, c])], 1)
    }

    /// `hidden_states[layer_index]` without the CLS token: `[B, patches, C]`.
    pub fn forward(&self, pixels: Tensor<4>) -> Tensor<3> {
        let [b, _, hgt, wid] = pixels.dims();
        let (gh, gw) = (hgt / self.patch_size, wid / self.patch_size);
        let c = self.hidden();
        let patches = self.embeddings.patch_embeddings.projection.forward(pixels); // (b, c, gh, gw)
        let patches = patches.reshape([b, c, gh * gw]).swap_dims(1, 2);
        let cls = self.embeddings.cls_token.val().expand([b, 1, c]);
        let mut x = Tensor::cat(vec![cls, patches], 1) + self.positions(gh, gw);
        let layers = self.encoder.layer.len() as i64;
        let want = if self.layer_index < 0 {
            layers + 1 + self.layer_index
        } else {
            self.layer_index
        };
        for (i, layer) in self.encoder.layer.iter().enumerate() {
            if i as i64 == want {
                break;
            }
            let a = layer
                .attention
                .attention
                .forward(layer.norm1.forward(x.clone()));
            let a = layer.attention.output.dense.forward(a)
                * layer
                    .layer_scale1
                    .lambda1
                    .val()
                    .unsqueeze_dim::<2>(0)
                    .unsqueeze_dim(0);
            x = x + a;
            let m = layer
                .mlp
                .fc2
                .forward(gelu(layer.mlp.fc1.forward(layer.norm2.forward(x.clone()))));
            x = x.clone()
                + m * layer
                    .layer_scale2
                    .lambda1
                    .val()
                    .unsqueeze_dim::<2>(0)
                    .unsqueeze_dim(0);
        }
        let n = x.dims()[1];
        x.narrow(1, 1, n - 1)
    }

    /// Loads DINOv2 weights from a safetensors file: HF names, optionally under `prefix` (the
    /// tokenizer checkpoint stores them under `vision_branch.vision_model.model.`).
    pub fn load(
        path: &Path,
        prefix: &str,
        config: &Dinov2Config,
        layer_index: i64,
        device: &Device,
    ) -> Result<Dinov2, UnitError> {
        let err = |m: String| UnitError::Checkpoint {
            path: path.to_path_buf(),
            message: m,
        };
        let mut model = config.init(layer_index, device);
        let adapter = PyTorchToBurnAdapter.chain(FloatCastAdapter::to(DType::F32));
        let mut store = SafetensorsStore::from_file(path)
            .with_from_adapter(adapter)
            .allow_partial(true);
        if !prefix.is_empty() {
            store = store.with_key_remapping(format!("^{}", regex_escape(prefix)), "");
        }
        let result = model
            .load_from(&mut store)
            .map_err(|e| err(e.to_string()))?;
        if !result.errors.is_empty() || !result.missing.is_empty() {
            let missing: Vec<&str> = result
                .missing
                .iter()
                .take(5)
                .map(|(p, _)| p.as_str())
                .collect();
            return Err(err(format!(
                "DINOv2 weights do not fit ({} errors, {} missing, e.g. {missing:?}; first error {:?})",
                result.errors.len(),
                result.missing.len(),
                result.errors.first()
            )));
        }
        Ok(model)
    }
}

fn regex_escape(s: &str) -> String {
    s.chars()
        .flat_map(|c| {
            if ".^$*+?()[]{}|\\".contains(c) {
                vec!['\\', c]
            } else {
                vec![c]
            }
        })
        .collect()
}

impl VisualBackbone for Dinov2 {
    fn features(&self, images: Tensor<4>) -> Tensor<3> {
        self.forward(images)
    }

    fn feature_dim(&self) -> usize {
        self.hidden()
    }
}

/// The DINOv2 backbone a tokenizer checkpoint refers to: its config from `backbone_cfg.dinov2_path`
/// (a directory with an HF `config.json`, relative to the checkpoint or absolute, or a known hub
/// id such as `facebook/dinov2-large`), its weights from the checkpoint's own
/// `vision_branch.vision_model.model.*` tensors, or from `dinov2_path/model.safetensors`.
pub fn from_checkpoint(dir: &Path, device: &Device) -> Result<Dinov2, UnitError> {
    let config = super::checkpoint::read_config(dir)?;
    let name = config
        .backbone_cfg
        .dinov2_path
        .clone()
        .unwrap_or_else(|| "facebook/dinov2-large".into());
    let layer = config.backbone_cfg.dinov2_layer_index.unwrap_or(-2);
    let candidate = if Path::new(&name).is_absolute() {
        Path::new(&name).to_path_buf()
    } else {
        dir.join(&name)
    };
    let err = |m: String| UnitError::Checkpoint {
        path: dir.to_path_buf(),
        message: m,
    };
    let dcfg = if candidate.join("config.json").is_file() {
        let p = candidate.join("config.json");
        let text = std::fs::read_to_string(&p).map_err(|e| err(format!("{}: {e}", p.display())))?;
        serde_json::from_str(&text)
            .map_err(|e| err(format!("{}: not a DINOv2 config: {e}", p.display())))?
    } else {
        Dinov2Config::known(&name).ok_or_else(|| {
            err(format!("backbone_cfg.dinov2_path `{name}`: no config.json there and not a known DINOv2 release"))
        })?
    };
    let own = dir.join(super::checkpoint::WEIGHTS_FILE);
    if super::checkpoint::tensor_shape(
        &own,
        &format!("{}embeddings.cls_token", super::checkpoint::DINOV2_PREFIX),
    )?
    .is_some()
    {
        Dinov2::load(&own, super::checkpoint::DINOV2_PREFIX, &dcfg, layer, device)
    } else if candidate.join("model.safetensors").is_file() {
        Dinov2::load(
            &candidate.join("model.safetensors"),
            "",
            &dcfg,
            layer,
            device,
        )
    } else {
        Err(err(format!(
            "no DINOv2 weights: neither {}embeddings.* in model.safetensors nor {}/model.safetensors",
            super::checkpoint::DINOV2_PREFIX,
            candidate.display()
        )))
    }
}
