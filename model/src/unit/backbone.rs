//! The frozen visual backbone of UniT's vision branch: images in, patch features out.

use burn::tensor::Tensor;

/// A frozen image encoder. `images` are ImageNet-normalised `[B, 3, H, W]`.
pub trait VisualBackbone {
    /// `[B, patches, feature_dim]`
    fn features(&self, images: Tensor<4>) -> Tensor<3>;
    fn feature_dim(&self) -> usize;
}
