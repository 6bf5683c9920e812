//! Data-parallel gradients: every rank computed the mean loss gradient of its own share of a
//! global batch; [`all_reduce_gradients`] turns them into the gradient of the mean loss over the
//! whole batch, on every rank. With `nᵢ` samples and gradient `gᵢ` on rank i, that is
//! `Σ nᵢ·gᵢ / Σ nᵢ` — a plain mean of the ranks' gradients is right only for equal shares.
//!
//! The parameters are visited in the module's own order, the same on every rank; a parameter
//! without a gradient on some rank counts as zero there (as its samples would in the full batch)
//! and gets one if any rank has it.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};

use super::collective::{Collective, CollectiveError};

/// The number of values of every float parameter, in visiting order.
struct Layout(Vec<usize>);

impl ModuleVisitor for Layout {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.dims().iter().product());
    }
}

/// Takes each parameter's gradient out of `grads`, in layout order.
struct Pack<'a> {
    grads: &'a mut GradientsParams,
    weight: f32,
    buf: Vec<f32>,
    flags: Vec<f32>,
    device: Option<burn::tensor::Device>,
}

impl ModuleVisitor for Pack<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let n: usize = param.dims().iter().product();
        let values = self.grads.remove::<D>(param.id).and_then(|g| {
            self.device.get_or_insert_with(|| g.device());
            g.into_data().try_into_vec_as::<f32>().ok()
        });
        match values {
            // A gradient has its parameter's shape; anything else would shift the layout.
            Some(v) if v.len() == n => {
                self.buf.extend(v.iter().map(|x| x * self.weight));
                self.flags.push(1.0);
            }
            _ => {
                self.buf.extend(std::iter::repeat_n(0.0, n));
                self.flags.push(0.0);
            }
        }
    }
}

/// Registers the reduced gradients.
struct Unpack<'a> {
    grads: &'a mut GradientsParams,
    buf: &'a [f32],
    flags: &'a [f32],
    total: f32,
    at: usize,
    index: usize,
    device: burn::tensor::Device,
}

impl ModuleVisitor for Unpack<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let shape: Vec<usize> = param.dims().to_vec();
        let n: usize = shape.iter().product();
        let values = &self.buf[self.at..self.at + n];
        self.at += n;
        let any = self.flags[self.index] > 0.0;
        self.index += 1;
        if any {
            let mean: Vec<f32> = values.iter().map(|v| v / self.total).collect();
            let t = Tensor::<D>::from_data(TensorData::new(mean, shape), &self.device);
            self.grads.register::<D>(param.id, t);
        }
    }
}

/// The global-batch gradient from this rank's gradient `grads` of its `samples` samples: every
/// rank calls it at the same step with the same module layout and gets identical gradients.
/// `device` is where gradients live (the training device without autodiff), used when this
/// rank had no sample. Returns them and the global sample count.
pub fn all_reduce_gradients<M: Module>(
    module: &M,
    mut grads: GradientsParams,
    samples: usize,
    device: &burn::tensor::Device,
    collective: &dyn Collective,
) -> Result<(GradientsParams, usize), CollectiveError> {
    if collective.world_size() == 1 {
        return Ok((grads, samples));
    }
    let mut layout = Layout(Vec::new());
    module.visit(&mut layout);
    let total_len: usize = layout.0.iter().sum();
    let mut pack = Pack {
        grads: &mut grads,
        weight: samples as f32,
        buf: Vec::with_capacity(1 + layout.0.len() + total_len),
        flags: Vec::with_capacity(layout.0.len()),
        device: None,
    };
    module.visit(&mut pack);
    let device = pack.device.take().unwrap_or_else(|| device.clone());
    // [samples, flags..., weighted gradients...]
    let mut buf = Vec::with_capacity(1 + pack.flags.len() + pack.buf.len());
    buf.push(samples as f32);
    buf.extend_from_slice(&pack.flags);
    buf.extend_from_slice(&pack.buf);
    collective.all_reduce_sum(&mut buf)?;
    let total = buf[0];
    if total <= 0.0 {
        return Err(CollectiveError::Setup(
            "no rank had a sample in this step".into(),
        ));
    }
    let p = layout.0.len();
    let mut out = GradientsParams::new();
    let mut unpack = Unpack {
        grads: &mut out,
        buf: &buf[1 + p..],
        flags: &buf[1..1 + p],
        total,
        at: 0,
        index: 0,
        device,
    };
    module.visit(&mut unpack);
    Ok((out, total as usize))
}

/// The mean of `value` weighted by `samples` over every rank (the global batch's loss).
pub fn all_reduce_mean(
    value: f64,
    samples: usize,
    collective: &dyn Collective,
) -> Result<f64, CollectiveError> {
    if collective.world_size() == 1 {
        return Ok(value);
    }
    let mut buf = [(value * samples as f64) as f32, samples as f32];
    collective.all_reduce_sum(&mut buf)?;
    Ok(if buf[1] > 0.0 {
        f64::from(buf[0] / buf[1])
    } else {
        0.0
    })
}
