//! Samplers, separate from the network (diffusers-style): they integrate a velocity field
//! `v(x, τ)` from noise (τ = 0) to data (τ = 1) on a shifted time grid. The network is any
//! closure; classifier-free guidance wraps two calls of it.

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use super::flow::shift_tau;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Euler,
    /// Heun's second-order method (the last step is Euler: the field is not evaluated at τ = 1).
    Heun,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SamplerConfig {
    pub method: Method,
    pub steps: usize,
    /// Time shift of the grid (1 = uniform; Cosmos uses 5: more steps at high noise).
    pub shift: f64,
}

impl SamplerConfig {
    /// `steps + 1` times from 0 to 1.
    pub fn grid(&self) -> Vec<f64> {
        (0..=self.steps)
            .map(|i| shift_tau(i as f64 / self.steps.max(1) as f64, self.shift))
            .collect()
    }

    /// Integrates `velocity(x, τ)` from `noise` at τ = 0 to τ = 1.
    pub fn sample<const D: usize>(
        &self,
        noise: Tensor<D>,
        velocity: impl FnMut(Tensor<D>, f64) -> Tensor<D>,
    ) -> Tensor<D> {
        self.sample_from(noise, 0.0, velocity)
    }

    /// Integrates from `x` at `tau0` to τ = 1 on the grid's times after `tau0` (SDEdit: a
    /// partly noised sample finished by the model; `tau0 = 0` is [`SamplerConfig::sample`]).
    pub fn sample_from<const D: usize>(
        &self,
        x: Tensor<D>,
        tau0: f64,
        mut velocity: impl FnMut(Tensor<D>, f64) -> Tensor<D>,
    ) -> Tensor<D> {
        let mut grid = vec![tau0];
        grid.extend(self.grid().into_iter().filter(|&t| t > tau0));
        let mut x = x;
        for w in grid.windows(2) {
            let (t0, t1) = (w[0], w[1]);
            let dt = t1 - t0;
            let v0 = velocity(x.clone(), t0);
            x = match self.method {
                Method::Euler => x + v0 * dt,
                Method::Heun if t1 < 1.0 => {
                    let predicted = x.clone() + v0.clone() * dt;
                    let v1 = velocity(predicted, t1);
                    x + (v0 + v1) * (dt / 2.0)
                }
                Method::Heun => x + v0 * dt,
            };
        }
        x
    }
}

/// Classifier-free guidance: `v_u + w·(v_c − v_u)` (w = 1 is the conditional field).
pub fn guided<const D: usize>(
    conditional: Tensor<D>,
    unconditional: Tensor<D>,
    weight: f64,
) -> Tensor<D> {
    unconditional.clone() + (conditional - unconditional) * weight
}

/// Guidance with one weight per batch row: `w [B, 1, …, 1]`.
pub fn guided_rows<const D: usize>(
    conditional: Tensor<D>,
    unconditional: Tensor<D>,
    weights: Tensor<D>,
) -> Tensor<D> {
    unconditional.clone() + (conditional - unconditional) * weights
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Device, Tensor};

    /// The exact velocity towards a single data point `x*`: `v = (x* − x) / (1 − τ)`.
    fn to_point(target: Tensor<2>) -> impl FnMut(Tensor<2>, f64) -> Tensor<2> {
        move |x, tau| (target.clone() - x) / (1.0 - tau).max(1e-9)
    }

    #[test]
    fn samplers_reach_the_data_under_the_exact_field() {
        let device = Device::flex();
        let target = Tensor::<2>::from_floats([[0.5, -1.0, 2.0]], &device);
        let noise = Tensor::<2>::from_floats([[1.0, 1.0, -1.0]], &device);
        for method in [Method::Euler, Method::Heun] {
            for shift in [1.0, 5.0] {
                let cfg = SamplerConfig {
                    method,
                    steps: 7,
                    shift,
                };
                let out = cfg.sample(noise.clone(), to_point(target.clone()));
                let err = (out - target.clone()).abs().max().into_scalar::<f32>();
                assert!(err < 1e-5, "{method:?} shift {shift}: {err}");
            }
        }
    }

    /// Started part-way, the sampler visits only the grid's later times, and under the exact
    /// field it reaches the data from any start; at τ₀ = 1 it returns its input.
    #[test]
    fn sampling_from_a_later_time_takes_the_later_steps() {
        let device = Device::flex();
        let target = Tensor::<2>::from_floats([[0.5, -1.0]], &device);
        let cfg = SamplerConfig {
            method: Method::Euler,
            steps: 4,
            shift: 3.0,
        };
        let grid = cfg.grid();
        for tau0 in [0.0, 0.3, grid[2], 0.97] {
            let start = Tensor::<2>::from_floats([[2.0, 2.0]], &device);
            let mut times = Vec::new();
            let mut field = to_point(target.clone());
            let out = cfg.sample_from(start, tau0, |x, t| {
                times.push(t);
                field(x, t)
            });
            let want: Vec<f64> = std::iter::once(tau0)
                .chain(grid.iter().copied().filter(|&t| t > tau0 && t < 1.0))
                .collect();
            assert_eq!(times, want, "τ₀ {tau0}");
            let err = (out - target.clone()).abs().max().into_scalar::<f32>();
            assert!(err < 1e-5, "τ₀ {tau0}: {err}");
        }
        let x = Tensor::<2>::from_floats([[3.0, 4.0]], &device);
        let same = cfg.sample_from(x.clone(), 1.0, |_, _| panic!("no step at τ₀ = 1"));
        assert_eq!(same.into_data(), x.into_data());
    }

    #[test]
    fn heun_beats_euler_on_a_curved_field() {
        // v(x, τ) = −x·cos(3τ): x(1) = x(0)·exp(−sin 3 / 3).
        let device = Device::flex();
        let x0 = Tensor::<2>::from_floats([[1.0]], &device);
        let exact = (-(3.0f64).sin() / 3.0).exp();
        let field = |x: Tensor<2>, tau: f64| x * (-(3.0 * tau).cos());
        let err = |method| {
            let got = SamplerConfig {
                method,
                steps: 10,
                shift: 1.0,
            }
            .sample(x0.clone(), field)
            .into_scalar::<f32>();
            (f64::from(got) - exact).abs()
        };
        assert!(
            err(Method::Heun) < err(Method::Euler) / 3.0,
            "heun {} euler {}",
            err(Method::Heun),
            err(Method::Euler)
        );
    }

    #[test]
    fn grid_and_guidance() {
        let g = SamplerConfig {
            method: Method::Euler,
            steps: 4,
            shift: 5.0,
        }
        .grid();
        assert_eq!((g[0], g[4]), (0.0, 1.0));
        assert!(g.windows(2).all(|w| w[1] > w[0]));
        assert!(
            g[1] < 0.25,
            "shift > 1 spends more steps at high noise: {}",
            g[1]
        );
        let device = Device::flex();
        let c = Tensor::<1>::from_floats([2.0], &device);
        let u = Tensor::<1>::from_floats([1.0], &device);
        assert_eq!(guided(c.clone(), u.clone(), 1.0).into_scalar::<f32>(), 2.0);
        assert_eq!(guided(c, u, 3.0).into_scalar::<f32>(), 4.0);
    }

    #[test]
    fn flow_targets() {
        use crate::wm::flow::{TimeSampling, interpolate, target_velocity};
        let device = Device::flex();
        let x = Tensor::<2>::from_floats([[1.0, 2.0], [3.0, 4.0]], &device);
        let e = Tensor::<2>::from_floats([[0.0, 0.0], [1.0, 1.0]], &device);
        let xt = interpolate(
            x.clone(),
            e.clone(),
            Tensor::from_floats([1.0, 0.25], &device),
        );
        assert_eq!(
            xt.into_data().try_into_vec_as::<f32>().unwrap(),
            vec![1.0, 2.0, 1.5, 1.75]
        );
        assert_eq!(
            target_velocity(x, e)
                .into_data()
                .try_into_vec_as::<f32>()
                .unwrap(),
            vec![1.0, 2.0, 2.0, 3.0]
        );
        let mut r = wmunit_data::rng::Rng::new(0);
        let ts = TimeSampling::LogitNormal {
            mean: 0.0,
            std: 1.0,
            shift: 5.0,
        }
        .sample_batch(&mut r, 2000);
        assert!(ts.iter().all(|&t| (0.0..=1.0).contains(&t)));
        let mean = ts.iter().sum::<f64>() / ts.len() as f64;
        assert!(mean < 0.35, "shift 5 favours noisy times: mean τ {mean}");
        let plain = TimeSampling::LogitNormal {
            mean: 0.0,
            std: 1.0,
            shift: 5.0,
        }
        .with_shift(1.0);
        assert_eq!(plain.shift(), 1.0);
        let ts = plain.sample_batch(&mut r, 2000);
        let mean = ts.iter().sum::<f64>() / ts.len() as f64;
        assert!(
            (mean - 0.5).abs() < 0.03,
            "shift 1 is symmetric: mean τ {mean}"
        );
    }
}
