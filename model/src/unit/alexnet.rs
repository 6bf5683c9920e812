//! The embedded default backbone: the ImageNet AlexNet trunk shipped in
//! `weights/lpips_alex.safetensors` (LPIPS's frozen AlexNet, BSD-2), ReLU5 features as patches.
//!
//! Why this one: the project already ships it (no download), it is ImageNet-trained like the
//! DINOv2 features UniT anchors on, and at 2.5 M parameters it encodes a 128×128 frame in a few
//! milliseconds on 2 cores, where DINOv2-L (304 M) would dominate training time here. LPIPS's
//! scaling layer maps [-1, 1] inputs to ImageNet normalisation, so the trunk takes
//! ImageNet-normalised images directly, like DINOv2.

use std::path::{Path, PathBuf};
use wmunit_metrics::weights::shipped;

use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use super::UnitError;
use super::backbone::VisualBackbone;

#[derive(Module, Debug)]
pub struct AlexNet {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
    pub conv3: Conv2d,
    pub conv4: Conv2d,
    pub conv5: Conv2d,
    pub pool: MaxPool2d,
}

impl AlexNet {
    fn init(device: &Device) -> AlexNet {
        let conv = |i: usize, o: usize, k: usize, s: usize, p: usize| {
            Conv2dConfig::new([i, o], [k, k])
                .with_stride([s, s])
                .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
                .init(device)
        };
        AlexNet {
            conv1: conv(3, 64, 11, 4, 2),
            conv2: conv(64, 192, 5, 1, 2),
            conv3: conv(192, 384, 3, 1, 1),
            conv4: conv(384, 256, 3, 1, 1),
            conv5: conv(256, 256, 3, 1, 1),
            pool: MaxPool2dConfig::new([3, 3]).with_strides([2, 2]).init(),
        }
    }

    /// Loads the shipped trunk (`weights/lpips_alex.safetensors`; its LPIPS heads are not used).
    pub fn shipped(device: &Device) -> Result<AlexNet, UnitError> {
        let name = "lpips_alex.safetensors";
        let path = shipped(name).map_err(|message| UnitError::Checkpoint {
            path: PathBuf::from(name),
            message,
        })?;
        AlexNet::load(&path, device)
    }

    pub fn load(path: &Path, device: &Device) -> Result<AlexNet, UnitError> {
        let err = |m: String| UnitError::Checkpoint {
            path: path.to_path_buf(),
            message: m,
        };
        if !path.is_file() {
            return Err(err(
                "missing: the AlexNet trunk ships in weights/ (set WMUNIT_WEIGHTS_DIR if it moved)"
                    .into(),
            ));
        }
        let mut model = AlexNet::init(device);
        let mut store = SafetensorsStore::from_file(path).allow_partial(true);
        let result = model
            .load_from(&mut store)
            .map_err(|e| err(e.to_string()))?;
        if !result.missing.is_empty() || !result.errors.is_empty() {
            return Err(err(format!(
                "not the AlexNet trunk: {} missing, {} errors",
                result.missing.len(),
                result.errors.len()
            )));
        }
        Ok(model)
    }

    /// ReLU5 feature map `[B, 256, h, w]` of ImageNet-normalised images.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = self.pool.forward(relu(self.conv1.forward(x)));
        let x = self.pool.forward(relu(self.conv2.forward(x)));
        let x = relu(self.conv3.forward(x));
        let x = relu(self.conv4.forward(x));
        relu(self.conv5.forward(x))
    }
}

impl VisualBackbone for AlexNet {
    fn features(&self, images: Tensor<4>) -> Tensor<3> {
        let f = self.forward(images);
        let [b, c, h, w] = f.dims();
        f.reshape([b, c, h * w]).swap_dims(1, 2)
    }

    fn feature_dim(&self) -> usize {
        256
    }
}
