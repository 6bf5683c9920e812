//! (b) Vision branch: the vision M-Former reads `[queries | obs patches | sep | goal patches]`
//! from a frozen visual backbone's patch features (see [`crate::unit::backbone`]).

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::config::VisionBranchConfig;
use crate::nn::MFormer;

#[derive(Module, Debug)]
pub struct VisionBranch {
    pub m_former: MFormer,
}

impl VisionBranchConfig {
    pub fn init(&self, num_patches: usize, device: &Device) -> VisionBranch {
        let len = self
            .m_former_cfg
            .max_seq_len
            .unwrap_or(self.query_num + 2 * num_patches + 1);
        VisionBranch {
            m_former: self.m_former_cfg.init(len, device),
        }
    }
}

impl VisionBranch {
    /// `obs [B, N, C]`, `goal [B, N, C]` patch features → visual tokens `[B, Q, H]`.
    pub fn forward(&self, obs: Tensor<3>, goal: Tensor<3>) -> Tensor<3> {
        self.m_former.forward(obs, goal)
    }
}
