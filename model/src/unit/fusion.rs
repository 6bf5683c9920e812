//! (c) Three-path fusion with presence flags:
//! `unit = pv·pa·SP(align_f(MF(v, a))) + pv(1−pa)·SP(align_v(v)) + (1−pv)pa·SP(align_a(a))`,
//! `align(x) = GELU(Linear(LN(x)))`, `SP(x) = GELU(Linear(x))`. Paths whose weight is zero for
//! every row are skipped (bit-identical for finite inputs, and the action-only route then needs
//! no visual input).

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor};

use crate::nn::{MFormer, MFormerConfig};

#[derive(Module, Debug)]
pub struct Align {
    pub norm: LayerNorm,
    pub linear: Linear,
}

impl Align {
    fn init(h: usize, device: &Device) -> Align {
        Align {
            norm: LayerNormConfig::new(h).with_epsilon(1e-5).init(device),
            linear: LinearConfig::new(h, h).init(device),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        gelu(self.linear.forward(self.norm.forward(x)))
    }
}

#[derive(Module, Debug)]
pub struct Fusion {
    pub m_former: MFormer,
    pub align_visual: Align,
    pub align_action: Align,
    pub align_fused: Align,
    pub shared_projection: Linear,
}

/// Per-row presence of the visual and the action input (0 or 1 each).
#[derive(Debug, Clone)]
pub struct Presence {
    pub pv: Vec<f32>,
    pub pa: Vec<f32>,
}

impl Presence {
    pub fn action_only(batch: usize) -> Presence {
        Presence {
            pv: vec![0.0; batch],
            pa: vec![1.0; batch],
        }
    }

    pub fn needs_visual(&self) -> bool {
        self.pv.iter().any(|&v| v != 0.0)
    }

    fn weights(&self, f: impl Fn(f32, f32) -> f32) -> Vec<f32> {
        self.pv
            .iter()
            .zip(&self.pa)
            .map(|(&v, &a)| f(v, a))
            .collect()
    }
}

pub fn init(cfg: &MFormerConfig, h: usize, device: &Device) -> Fusion {
    let q = cfg.query_num;
    Fusion {
        m_former: cfg.init(cfg.max_seq_len.unwrap_or(3 * q + 1), device),
        align_visual: Align::init(h, device),
        align_action: Align::init(h, device),
        align_fused: Align::init(h, device),
        shared_projection: LinearConfig::new(h, h).init(device),
    }
}

impl Fusion {
    fn sp(&self, x: Tensor<3>) -> Tensor<3> {
        gelu(self.shared_projection.forward(x))
    }

    /// `visual` and `action` `[B, Q, H]` (either may be absent when its paths all have weight 0).
    pub fn forward(
        &self,
        visual: Option<Tensor<3>>,
        action: Option<Tensor<3>>,
        presence: &Presence,
    ) -> Tensor<3> {
        let reference = action
            .as_ref()
            .or(visual.as_ref())
            .expect("fusion needs an input");
        let [b, q, h] = reference.dims();
        let device = reference.device();
        let mut out = Tensor::<3>::zeros([b, q, h], &device);
        let mut add = |w: Vec<f32>, path: &dyn Fn() -> Tensor<3>| {
            if w.iter().any(|&x| x != 0.0) {
                let w = Tensor::<1>::from_floats(w.as_slice(), &device).reshape([b, 1, 1]);
                out = out.clone() + path() * w;
            }
        };
        if let (Some(v), Some(a)) = (&visual, &action) {
            add(presence.weights(|v, a| v * a), &|| {
                self.sp(self
                    .align_fused
                    .forward(self.m_former.forward(v.clone(), a.clone())))
            });
        }
        if let Some(v) = &visual {
            add(presence.weights(|v, a| v * (1.0 - a)), &|| {
                self.sp(self.align_visual.forward(v.clone()))
            });
        }
        if let Some(a) = &action {
            add(presence.weights(|v, a| (1.0 - v) * a), &|| {
                self.sp(self.align_action.forward(a.clone()))
            });
        }
        out
    }
}
