#![allow(clippy::unwrap_used)]
//! Data-parallel training of the DiT on the CPU backend: replicas of one model on two threads,
//! each with half of a batch, all-reduce their gradients into the gradient of the whole batch —
//! equal to one replica's full-batch gradient within float tolerance, also for unequal shares —
//! and two AdamW steps (clipping and weight decay as the trainer has them) leave the replicas
//! bit-identical and close to the single-replica run. The same through the TCP transport.

use std::net::TcpListener;
use std::time::{Duration, Instant};

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use wmunit_data::UNIFIED_DIM;
use wmunit_data::rng::Rng;
use wmunit_model::distributed::{Collective, Single, TcpRank, all_reduce_gradients, threads};
use wmunit_model::wm::dit::Dit;
use wmunit_model::wm::train::{PositionWeights, flow_matching_losses_with};
use wmunit_model::wm::{ChunkBatch, CondMode, DitConfig, UnitFeatures};

const GRID: usize = 8;
const CHANNELS: usize = 4;
const HORIZON: usize = 4;
const PER: usize = CHANNELS * GRID * GRID;

fn config() -> DitConfig {
    let (context_dim, frame_cond_dim) =
        CondMode::Raw.dit_widths(None, &Default::default(), HORIZON, HORIZON);
    DitConfig {
        latent_channels: CHANNELS,
        patch: 2,
        hidden: 32,
        depth: 2,
        heads: 2,
        mlp_ratio: 2,
        context_dim,
        frame_cond_dim,
        rope_theta: 10_000.0,
        context_input: true,
        position_input: false,
        readout_dim: 0,
        cond_bottleneck: 0,
        frame_cond_fourier: 0,
        cond_map: 0,
    }
}

/// A fixed batch, drawn once for the whole batch and sliced per rank (as the trainer must).
#[derive(Clone)]
struct Batch {
    latents: Vec<f32>,
    noise: Vec<f32>,
    tau: Vec<f64>,
    actions: Vec<f32>,
    states: Vec<f32>,
}

impl Batch {
    fn draw(n: usize, seed: u64) -> Batch {
        let mut rng = Rng::new(seed);
        let mut normal = |k: usize| -> Vec<f32> { (0..k).map(|_| rng.normal() as f32).collect() };
        let latents = normal(n * 2 * PER);
        let noise = normal(n * PER);
        let actions = normal(n * HORIZON * UNIFIED_DIM);
        let states = normal(n * UNIFIED_DIM);
        let tau = (0..n).map(|i| (i as f64 + 0.5) / n as f64).collect();
        Batch {
            latents,
            noise,
            tau,
            actions,
            states,
        }
    }

    fn len(&self) -> usize {
        self.tau.len()
    }

    fn rows(&self, from: usize, to: usize) -> Batch {
        let cut = |v: &[f32], per: usize| v[from * per..to * per].to_vec();
        Batch {
            latents: cut(&self.latents, 2 * PER),
            noise: cut(&self.noise, PER),
            tau: self.tau[from..to].to_vec(),
            actions: cut(&self.actions, HORIZON * UNIFIED_DIM),
            states: cut(&self.states, UNIFIED_DIM),
        }
    }

    /// The mean flow-matching loss of `dit` on this batch (moving-weighted, as trained).
    fn loss(&self, dit: &Dit, device: &Device) -> Tensor<1> {
        let n = self.len();
        let mut chunks = ChunkBatch::new(HORIZON, HORIZON);
        for i in 0..n {
            chunks.push(
                &self.actions[i * HORIZON * UNIFIED_DIM..(i + 1) * HORIZON * UNIFIED_DIM],
                &self.states[i * UNIFIED_DIM..(i + 1) * UNIFIED_DIM],
                0,
            );
        }
        let cond = CondMode::Raw
            .condition(
                None,
                &UnitFeatures::default(),
                &chunks,
                &vec![true; n],
                device,
            )
            .unwrap();
        let t = |v: Vec<f32>, frames: usize| {
            Tensor::<5>::from_data(
                TensorData::new(v, [n, frames, CHANNELS, GRID, GRID]),
                device,
            )
        };
        flow_matching_losses_with(
            dit,
            t(self.latents.clone(), 2),
            &cond,
            &self.tau,
            t(self.noise.clone(), 1),
            None,
            &PositionWeights::moving(1.0),
        )
        .mean()
    }

    /// This batch's gradient on `dit`, reduced over `collective` with this rank's share.
    fn gradients(
        &self,
        dit: &Dit,
        device: &Device,
        collective: &dyn Collective,
    ) -> GradientsParams {
        let grads = GradientsParams::from_grads(self.loss(dit, device).backward(), dit);
        all_reduce_gradients(dit, grads, self.len(), &Device::flex(), collective)
            .unwrap()
            .0
    }
}

/// Every float parameter's gradient (zeros where none), in the module's order.
fn flat_gradients(dit: &Dit, grads: &GradientsParams) -> Vec<f32> {
    struct Flat<'a>(&'a GradientsParams, Vec<f32>);
    impl ModuleVisitor for Flat<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            match self.0.get::<D>(param.id) {
                Some(g) => self
                    .1
                    .extend(g.into_data().try_into_vec_as::<f32>().unwrap()),
                None => self
                    .1
                    .extend(std::iter::repeat_n(0.0, param.dims().iter().product())),
            }
        }
    }
    let mut f = Flat(grads, Vec::new());
    dit.visit(&mut f);
    f.1
}

/// Every float parameter's values, in the module's order.
fn flat_weights(dit: &Dit) -> Vec<f32> {
    struct Flat(Vec<f32>);
    impl ModuleVisitor for Flat {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0
                .extend(param.val().into_data().try_into_vec_as::<f32>().unwrap());
        }
    }
    let mut f = Flat(Vec::new());
    dit.visit(&mut f);
    f.0
}

/// Largest |a − b| / (|b| + scale), with `scale` the mean |b|, so near-zero entries do not
/// dominate.
fn max_rel_diff(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().map(|v| f64::from(v.abs())).sum::<f64>() / b.len() as f64;
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from((x - y).abs()) / (f64::from(y.abs()) + scale))
        .fold(0.0, f64::max)
}

fn model(device: &Device) -> Dit {
    device.seed(5);
    let dit = config().init(device);
    // The DiT starts with zeroed output layers (adaLN-zero): a few plain steps first, so every
    // parameter has a gradient worth comparing.
    let batch = Batch::draw(4, 99);
    let mut optim = AdamWConfig::new().init();
    let mut dit = dit;
    for _ in 0..3 {
        let grads = GradientsParams::from_grads(batch.loss(&dit, device).backward(), &dit);
        dit = optim.step(1e-2, dit, grads);
    }
    dit
}

/// Runs `f(rank, replica)` for two replicas of `dit` on two threads with the in-process
/// collective; returns both results.
fn on_two_threads<T: Send>(
    dit: &Dit,
    device: &Device,
    f: impl Fn(&dyn Collective, Dit) -> T + Sync,
) -> Vec<T> {
    let ranks = threads(2);
    std::thread::scope(|s| {
        let handles: Vec<_> = ranks
            .iter()
            .map(|r| {
                let replica = dit.clone().fork(device);
                let f = &f;
                s.spawn(move || f(r, replica))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

#[test]
fn reduced_half_batch_gradients_equal_the_full_batch_gradient() {
    let device = Device::flex().autodiff();
    let dit = model(&device);
    let batch = Batch::draw(4, 1);
    let reference = flat_gradients(&dit, &batch.gradients(&dit, &device, &Single));
    assert!(reference.iter().any(|g| *g != 0.0));
    for split in [2, 3] {
        let grads = on_two_threads(&dit, &device, |rank, replica| {
            let share = if rank.rank() == 0 {
                batch.rows(0, split)
            } else {
                batch.rows(split, batch.len())
            };
            flat_gradients(&replica, &share.gradients(&replica, &device, rank))
        });
        assert_eq!(grads[0], grads[1], "split {split}: the ranks disagree");
        let d = max_rel_diff(&grads[0], &reference);
        eprintln!(
            "split {split}+{}: {d:.2e} from the full-batch gradient",
            4 - split
        );
        assert!(d < 1e-4, "split {split}: {d} from the full-batch gradient");
    }
    // The plain mean of unequal shares' gradients is not the full-batch gradient: the weighting
    // matters (and this test can tell).
    let halves: Vec<Vec<f32>> = [batch.rows(0, 3), batch.rows(3, 4)]
        .iter()
        .map(|b| flat_gradients(&dit, &b.gradients(&dit, &device, &Single)))
        .collect();
    let plain: Vec<f32> = halves[0]
        .iter()
        .zip(&halves[1])
        .map(|(a, b)| (a + b) / 2.0)
        .collect();
    let d = max_rel_diff(&plain, &reference);
    eprintln!("plain mean of 3+1: {d:.2e} from the full-batch gradient");
    assert!(d > 1e-2);
}

#[test]
fn two_data_parallel_steps_keep_the_replicas_identical() {
    let device = Device::flex().autodiff();
    let dit = model(&device);
    let batches = [Batch::draw(4, 2), Batch::draw(4, 3)];
    let optim = || {
        AdamWConfig::new()
            .with_weight_decay(0.01)
            .with_grad_clipping(Some(GradientClippingConfig::Norm(1.0)))
            .init()
    };
    let steps = |rank: &dyn Collective, mut replica: Dit, share: &dyn Fn(&Batch) -> Batch| {
        let mut opt = optim();
        for b in &batches {
            let grads = share(b).gradients(&replica, &device, rank);
            replica = opt.step(1e-2, replica, grads);
        }
        flat_weights(&replica)
    };
    let weights = on_two_threads(&dit, &device, |rank, replica| {
        let r = rank.rank();
        steps(rank, replica, &|b: &Batch| b.rows(2 * r, 2 * r + 2))
    });
    assert_eq!(weights[0], weights[1], "the replicas drifted apart");
    let single = steps(&Single, dit.clone().fork(&device), &|b: &Batch| b.clone());
    let d = max_rel_diff(&weights[0], &single);
    eprintln!("after two steps: {d:.2e} from the single-replica weights");
    assert!(d < 1e-3, "{d} from the single-replica run");
    assert_ne!(weights[0], flat_weights(&dit), "the steps changed nothing");
}

#[test]
fn the_tcp_transport_reduces_like_the_threads() {
    let device = Device::flex().autodiff();
    let dit = model(&device);
    let batch = Batch::draw(4, 4);
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let deadline = Instant::now() + Duration::from_secs(30);
    let (root, other) = std::thread::scope(|s| {
        let (d0, d1) = (dit.clone().fork(&device), dit.clone().fork(&device));
        let (b0, b1) = (batch.rows(0, 1), batch.rows(1, 4));
        let device = &device;
        let root = s.spawn(move || {
            let rank = TcpRank::accept(listener, 2, 7, deadline).unwrap();
            flat_gradients(&d0, &b0.gradients(&d0, device, &rank))
        });
        let other = s.spawn(move || {
            let rank = TcpRank::join(2, 1, &addr, 7, Duration::from_secs(30)).unwrap();
            flat_gradients(&d1, &b1.gradients(&d1, device, &rank))
        });
        (root.join().unwrap(), other.join().unwrap())
    });
    assert_eq!(root, other);
    let reference = flat_gradients(&dit, &batch.gradients(&dit, &device, &Single));
    assert!(max_rel_diff(&root, &reference) < 1e-4);
}
