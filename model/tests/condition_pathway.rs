#![allow(clippy::unwrap_used)]
//! Can the DiT learn to follow an action at all? A constructed world where the future depends
//! only on the action: a dot on a plain latent grid that moves by the chunk's motion. A tiny DiT
//! trained for a bounded number of steps, in every condition mode, must show a clear action
//! loss gap (held-out flow-matching loss with rebased swapped actions above the loss with the
//! sample's own) and a ΔPSNR well above zero; and after a few updates every parameter of the
//! condition pathway must receive a gradient. A condition map (`DitConfig::cond_map`) must place
//! the dot clearly better than AdaLN alone in the same steps. If any of this fails, the pathway
//! is broken and no amount of training on real video can help.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use wmunit_data::rng::Rng;
use wmunit_data::{Registry, UNIFIED_DIM};
use wmunit_metrics::summary::Summary;
use wmunit_model::unit::UnitTokenizer;
use wmunit_model::wm::condition::raw_features;
use wmunit_model::wm::dit::Dit;
use wmunit_model::wm::rollout::frame_times;
use wmunit_model::wm::tiny::tiny_unit_config;
use wmunit_model::wm::train::{flow_matching_loss, flow_matching_losses};
use wmunit_model::wm::{
    ChunkBatch, CondMode, DitCondition, DitConfig, Method, SamplerConfig, UnitFeatures,
};

/// Latent grid side, channels, actions per chunk (one latent frame per chunk, as with the 4×
/// temporal autoencoder).
const GRID: usize = 8;
const CHANNELS: usize = 4;
const HORIZON: usize = 4;
/// How the dot shows in each latent channel.
const CHANNEL_WEIGHTS: [f32; CHANNELS] = [1.0, -0.6, 0.4, 0.8];

/// One constructed sample: the dot at `start`, moved by `motion` (latent pixels) over the chunk.
#[derive(Clone, Copy)]
struct Sample {
    start: [f32; 2],
    motion: [f32; 2],
}

impl Sample {
    fn draw(rng: &mut Rng) -> Sample {
        let u = |rng: &mut Rng, lo: f64, hi: f64| (lo + (hi - lo) * rng.uniform()) as f32;
        Sample {
            start: [u(rng, 2.0, 6.0), u(rng, 2.0, 6.0)],
            motion: [u(rng, -2.0, 2.0), u(rng, -2.0, 2.0)],
        }
    }

    /// This sample's start with another sample's motion (the rebased swap a′ = s₀ + a_j − s_j,0).
    fn with_motion_of(self, other: Sample) -> Sample {
        Sample {
            motion: other.motion,
            ..self
        }
    }

    fn end(self) -> [f32; 2] {
        [
            self.start[0] + self.motion[0],
            self.start[1] + self.motion[1],
        ]
    }

    /// The unified state (dims 0, 1: the position, scaled to about ±1) and actions (each the next
    /// position along the motion: actions are next states, as in the tabletop benchmark).
    fn push(self, chunks: &mut ChunkBatch, embodiment_id: u32) {
        let unified = |p: [f32; 2]| {
            let mut v = vec![0.0f32; UNIFIED_DIM];
            v[0] = (p[0] - 4.0) / 2.0;
            v[1] = (p[1] - 4.0) / 2.0;
            v
        };
        let mut actions = Vec::with_capacity(HORIZON * UNIFIED_DIM);
        for t in 0..HORIZON {
            let f = (t + 1) as f32 / HORIZON as f32;
            actions.extend(unified([
                self.start[0] + f * self.motion[0],
                self.start[1] + f * self.motion[1],
            ]));
        }
        chunks.push(&actions, &unified(self.start), embodiment_id);
    }
}

/// `[C, GRID, GRID]` latent of a dot at `p` (x, y).
fn dot(p: [f32; 2]) -> Vec<f32> {
    let mut v = Vec::with_capacity(CHANNELS * GRID * GRID);
    for w in CHANNEL_WEIGHTS {
        for y in 0..GRID {
            for x in 0..GRID {
                let d2 = (x as f32 - p[0]).powi(2) + (y as f32 - p[1]).powi(2);
                v.push(w * (-d2 / (2.0 * 0.9 * 0.9)).exp());
            }
        }
    }
    v
}

struct Batch {
    /// `[B, 2, C, GRID, GRID]`: the dot at the start, then at the end of the chunk.
    latents: Vec<f32>,
    chunks: ChunkBatch,
}

fn batch(samples: &[Sample], embodiment_id: u32) -> Batch {
    let mut latents = Vec::new();
    let mut chunks = ChunkBatch::new(HORIZON, HORIZON);
    for s in samples {
        latents.extend(dot(s.start));
        latents.extend(dot(s.end()));
        s.push(&mut chunks, embodiment_id);
    }
    Batch { latents, chunks }
}

fn tensor5(v: Vec<f32>, t: usize, device: &Device) -> Tensor<5> {
    let b = v.len() / (t * CHANNELS * GRID * GRID);
    Tensor::from_data(TensorData::new(v, [b, t, CHANNELS, GRID, GRID]), device)
}

fn normal(n: usize, rng: &mut Rng) -> Vec<f32> {
    (0..n).map(|_| rng.normal() as f32).collect()
}

struct Toy {
    cond: CondMode,
    tokenizer: Option<UnitTokenizer>,
    features: UnitFeatures,
    embodiment_id: u32,
}

impl Toy {
    /// UniT features standardised and also in AdaLN, as `wmunit train wm` makes new checkpoints;
    /// `WMUNIT_TOY_CROSS_ONLY=1` measures cross-attention alone.
    fn new(cond: CondMode) -> Toy {
        // Frozen, as in training: on the plain device, out of the autodiff graph.
        let plain = Device::flex();
        plain.seed(11);
        let tokenizer = cond
            .uses_tokenizer()
            .then(|| UnitTokenizer::init(&tiny_unit_config(), 16, 4, &plain).unwrap());
        let embodiment_id = Registry::builtin().get("tabletop_human").unwrap().id;
        let adaln = std::env::var("WMUNIT_TOY_CROSS_ONLY").is_err();
        // The trainer's statistics: features of training chunks.
        let features = match &tokenizer {
            Some(tok) => {
                let mut rng = Rng::new(2);
                let samples: Vec<Sample> = (0..256).map(|_| Sample::draw(&mut rng)).collect();
                let f = raw_features(tok, &batch(&samples, embodiment_id).chunks).unwrap();
                let [_, q, d] = f.dims();
                let v: Vec<f32> = f.into_data().try_into_vec_as().unwrap();
                let rows: Vec<Vec<f32>> = v.chunks(q * d).map(<[f32]>::to_vec).collect();
                UnitFeatures::measure(&rows, adaln).unwrap()
            }
            None => UnitFeatures::default(),
        };
        Toy {
            cond,
            tokenizer,
            features,
            embodiment_id,
        }
    }

    fn dit_config(&self) -> DitConfig {
        let (context_dim, frame_cond_dim) = self.cond.dit_widths(
            self.tokenizer.as_ref().map(UnitTokenizer::feature_shape),
            &self.features,
            HORIZON,
            HORIZON,
        );
        DitConfig {
            latent_channels: CHANNELS,
            patch: 2,
            hidden: 48,
            depth: 2,
            heads: 2,
            mlp_ratio: 2,
            context_dim,
            frame_cond_dim,
            rope_theta: 10_000.0,
            context_input: false,
            position_input: false,
            readout_dim: 0,
            cond_bottleneck: 0,
            frame_cond_fourier: 0,
            cond_map: 0,
        }
    }

    fn condition(&self, chunks: &ChunkBatch, device: &Device) -> DitCondition {
        self.cond
            .condition(
                self.tokenizer.as_ref(),
                &self.features,
                chunks,
                &vec![true; chunks.len()],
                device,
            )
            .unwrap()
    }

    /// `steps` AdamW updates on fresh samples; returns the trained DiT.
    fn train(&self, dit: Dit, steps: usize, device: &Device) -> Dit {
        let mut optim = AdamWConfig::new().init();
        let mut dit = dit;
        let mut rng = Rng::new(1);
        for _ in 0..steps {
            let samples: Vec<Sample> = (0..16).map(|_| Sample::draw(&mut rng)).collect();
            let b = batch(&samples, self.embodiment_id);
            let tau: Vec<f64> = (0..samples.len()).map(|_| rng.uniform()).collect();
            let noise = normal(samples.len() * CHANNELS * GRID * GRID, &mut rng);
            let loss = flow_matching_loss(
                &dit,
                tensor5(b.latents, 2, device),
                &self.condition(&b.chunks, device),
                &tau,
                tensor5(noise, 1, device),
            );
            let grads = GradientsParams::from_grads(loss.backward(), &dit);
            dit = optim.step(2e-3, dit, grads);
        }
        dit
    }
}

/// Held-out samples and their swaps: sample i with sample i+1's motion.
fn held_out() -> (Vec<Sample>, Vec<Sample>) {
    let mut rng = Rng::new(99);
    let own: Vec<Sample> = (0..48).map(|_| Sample::draw(&mut rng)).collect();
    let swapped = (0..own.len())
        .map(|i| own[i].with_motion_of(own[(i + 1) % own.len()]))
        .collect();
    (own, swapped)
}

/// Per-sample loss gap (swapped − own) at a fixed τ with fixed noise.
fn loss_gap(toy: &Toy, dit: &Dit, tau: f64, device: &Device) -> Summary {
    let (own, swapped) = held_out();
    let truth = batch(&own, toy.embodiment_id);
    let other = batch(&swapped, toy.embodiment_id).chunks;
    let noise = normal(own.len() * CHANNELS * GRID * GRID, &mut Rng::new(5));
    let losses = |chunks: &ChunkBatch| -> Vec<f32> {
        flow_matching_losses(
            dit,
            tensor5(truth.latents.clone(), 2, device),
            &toy.condition(chunks, device),
            &vec![tau; own.len()],
            tensor5(noise.clone(), 1, device),
        )
        .into_data()
        .try_into_vec_as::<f32>()
        .unwrap()
    };
    let (a, b) = (losses(&truth.chunks), losses(&other));
    let mut gap = Summary::default();
    for (a, b) in a.iter().zip(&b) {
        gap.add(f64::from(b - a));
    }
    gap
}

/// PSNR (peak 1) of each sample's generated end frame against the true one.
fn generated_psnr(
    toy: &Toy,
    dit: &Dit,
    chunks: &ChunkBatch,
    truth: &[Sample],
    device: &Device,
) -> Vec<f64> {
    let n = truth.len();
    let per = CHANNELS * GRID * GRID;
    let x0: Vec<f32> = truth.iter().flat_map(|s| dot(s.start)).collect();
    let x0 = tensor5(x0, 1, device);
    let cond = toy.condition(chunks, device);
    let sampler = SamplerConfig {
        method: Method::Euler,
        steps: 8,
        shift: 1.0,
    };
    let noise = tensor5(normal(n * per, &mut Rng::new(7)), 1, device);
    let out = sampler.sample(noise, |x, tau| {
        dit.forward(
            Tensor::cat(vec![x0.clone(), x], 1),
            frame_times(&vec![tau; n], 1, device),
            &cond,
        )
        .narrow(1, 1, 1)
    });
    let out: Vec<f32> = out.into_data().try_into_vec_as::<f32>().unwrap();
    truth
        .iter()
        .zip(out.chunks_exact(per))
        .map(|(s, got)| {
            let want = dot(s.end());
            let mse = want
                .iter()
                .zip(got)
                .map(|(a, b)| f64::from(a - b).powi(2))
                .sum::<f64>()
                / per as f64;
            -10.0 * mse.max(1e-10).log10()
        })
        .collect()
}

/// ΔPSNR: own actions against the rebased swapped ones, both scored against the own-action truth.
fn delta_psnr(toy: &Toy, dit: &Dit, device: &Device) -> Summary {
    let (own, swapped) = held_out();
    let with_own = generated_psnr(
        toy,
        dit,
        &batch(&own, toy.embodiment_id).chunks,
        &own,
        device,
    );
    let with_swap = generated_psnr(
        toy,
        dit,
        &batch(&swapped, toy.embodiment_id).chunks,
        &own,
        device,
    );
    let mut d = Summary::default();
    for (a, b) in with_own.iter().zip(&with_swap) {
        d.add(a - b);
    }
    d
}

/// Sum of squared gradients of each condition-pathway parameter, by module path.
fn pathway_gradients(toy: &Toy, dit: &Dit, device: &Device) -> Vec<(String, f64)> {
    struct Norms<'a> {
        grads: &'a GradientsParams,
        path: Vec<String>,
        out: Vec<(String, f64)>,
    }
    impl ModuleVisitor for Norms<'_> {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let path = self.path.join(".");
            let on_pathway = ["frame_embed", "cond_map", "context_embed", "cross"]
                .iter()
                .any(|p| path.contains(p));
            if on_pathway {
                let norm = self
                    .grads
                    .get::<D>(param.id)
                    .map_or(0.0, |g| f64::from(g.square().sum().into_scalar::<f32>()));
                self.out.push((path, norm));
            }
        }
    }
    let mut rng = Rng::new(3);
    let samples: Vec<Sample> = (0..16).map(|_| Sample::draw(&mut rng)).collect();
    let b = batch(&samples, toy.embodiment_id);
    let tau: Vec<f64> = (0..samples.len()).map(|_| rng.uniform()).collect();
    let noise = normal(samples.len() * CHANNELS * GRID * GRID, &mut rng);
    let loss = flow_matching_loss(
        dit,
        tensor5(b.latents, 2, device),
        &toy.condition(&b.chunks, device),
        &tau,
        tensor5(noise, 1, device),
    );
    let grads = GradientsParams::from_grads(loss.backward(), dit);
    let mut v = Norms {
        grads: &grads,
        path: Vec::new(),
        out: Vec::new(),
    };
    dit.visit(&mut v);
    v.out
}

#[test]
fn every_condition_mode_learns_to_follow_a_moving_dot() {
    let device = Device::flex().autodiff();
    let steps: usize = std::env::var("WMUNIT_TOY_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1500);
    let mut failures = Vec::new();
    let only = std::env::var("WMUNIT_TOY_MODE").ok();
    let seed: u64 = std::env::var("WMUNIT_TOY_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    // Every mode, then `raw` again with a condition map (`DitConfig::cond_map`), which must
    // learn where to put the dot clearly faster than AdaLN alone.
    let arms = CondMode::ALL
        .into_iter()
        .map(|c| (c, 0))
        .chain([(CondMode::Raw, 32)]);
    let mut raw_delta = Vec::new();
    for (cond, cond_map) in arms {
        if only.as_deref().is_some_and(|m| m != cond.name()) {
            continue;
        }
        let toy = Toy::new(cond);
        device.seed(seed);
        let dit = DitConfig {
            cond_map,
            ..toy.dit_config()
        }
        .init(&device);
        let cond = format!("{cond}{}", if cond_map > 0 { " + map" } else { "" });
        // AdaLN-Zero: at initialisation the zero output layers block every gradient below them;
        // after a few updates the whole pathway must be reached.
        let early = toy.train(dit, 5, &device);
        let norms = pathway_gradients(&toy, &early, &device);
        if norms.is_empty() {
            failures.push(format!("{cond}: no condition parameters found"));
        }
        for (path, n) in &norms {
            if !(*n > 0.0 && n.is_finite()) {
                failures.push(format!("{cond}: no gradient reaches {path}"));
            }
        }
        let dit = toy.train(early, steps - 5, &device).valid();
        let plain = Device::flex();
        for tau in [0.1, 0.3, 0.5] {
            let gap = loss_gap(&toy, &dit, tau, &plain).aggregate();
            eprintln!(
                "{cond}: τ {tau}: loss gap {:.6} ± {:.6}",
                gap.mean, gap.ci95
            );
            if gap.mean - gap.ci95 <= 0.0 {
                failures.push(format!(
                    "{cond}: at τ {tau} swapped actions do not raise the loss: {:.4} ± {:.4}",
                    gap.mean, gap.ci95
                ));
            }
        }
        let d = delta_psnr(&toy, &dit, &plain).aggregate();
        eprintln!("{cond}: ΔPSNR {:.2} ± {:.2} dB", d.mean, d.ci95);
        if d.mean - d.ci95 <= 1.0 {
            failures.push(format!(
                "{cond}: own actions do not beat swapped ones: ΔPSNR {:.2} ± {:.2} dB",
                d.mean, d.ci95
            ));
        }
        if toy.cond == CondMode::Raw {
            raw_delta.push((cond, d));
        }
    }
    if let [(_, plain), (_, mapped)] = &raw_delta[..]
        && mapped.mean - mapped.ci95 <= plain.mean + plain.ci95
    {
        failures.push(format!(
            "raw + map does not place the dot better than raw: ΔPSNR {:.2} ± {:.2} against {:.2} ± {:.2} dB",
            mapped.mean, mapped.ci95, plain.mean, plain.ci95
        ));
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
