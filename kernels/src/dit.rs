//! The world model's DiT forward on the CPU, for inference: the same network as the model's burn
//! `Dit` (same weights, same equations), with each block run as two parallel passes over the
//! token rows instead of some forty tensor operations. Per block,
//!
//! ```text
//! pass 1 (each core, its rows):  h = LN₁(x)·(1 + γ₁) + β₁;  [q k v] = h·W_qkv;  RoPE(q, k)
//! pass 2 (each core, its rows):  x += g₁ · Attn(q, k, v)·W_o
//!                                x += CrossAttn(LN_c(x), context)       (with condition tokens)
//!                                x += g₂ · MLP(LN₂(x)·(1 + γ₂) + β₂)
//! ```
//!
//! Attention needs every key of a sample, so the only synchronisation is between the passes.
//! Every product is a single-threaded tiled product (`linear.rs`) over one core's rows (so the
//! parallel regions are two per block, not one per product), q/k/v are one product, and the modulations of all blocks and
//! the cross-attention keys are computed once per forward. burn's CPU backend spent about two
//! thirds of the forward outside its GEMMs (docs/RESULTS.md, Speed).

use rayon::prelude::*;

use crate::activation::{gelu, silu};
use crate::attention::{Rows, Scratch as AttentionScratch, attend};
use crate::layer_norm::LayerNorm;
use crate::linear::Linear;
use crate::rope;

/// Width of the sinusoidal time features.
pub const TIME_FEATURES: usize = 256;

/// Frequencies of the time features: `10000^(-i/half)` for `i < half`.
pub fn time_frequencies(half: usize) -> Vec<f32> {
    (0..half)
        .map(|i| (-(10_000f64.ln()) * i as f64 / half as f64).exp() as f32)
        .collect()
}

/// Frequencies per axis of the position features.
pub const POSITION_FREQUENCIES: usize = 16;
/// Width of the position features: (frame, row, column) × (cos, sin) × frequencies.
pub const POSITION_FEATURES: usize = 3 * 2 * POSITION_FREQUENCIES;

/// `[t·hp·wp, POSITION_FEATURES]` sinusoidal features of each token's (frame, row, column) index,
/// tokens in (t, y, x) order: per axis the cosines of `index·ω_i`, then the sines, with
/// `ω_i = 100^(-i/16)` (one radian per token down to about a hundredth), so any grid size gets
/// distinct codes without parameters tied to it.
pub fn position_features(t: usize, hp: usize, wp: usize) -> Vec<f32> {
    let k = POSITION_FREQUENCIES;
    let freqs: Vec<f64> = (0..k)
        .map(|i| (-(100f64.ln()) * i as f64 / k as f64).exp())
        .collect();
    let mut out = Vec::with_capacity(t * hp * wp * POSITION_FEATURES);
    for frame in 0..t {
        for y in 0..hp {
            for x in 0..wp {
                for index in [frame, y, x] {
                    out.extend(freqs.iter().map(|f| (index as f64 * f).cos() as f32));
                    out.extend(freqs.iter().map(|f| (index as f64 * f).sin() as f32));
                }
            }
        }
    }
    out
}

/// `fc2(SiLU(fc1(x)))`, the embedding MLPs.
#[derive(Debug, Clone)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    fn silu(&self, x: &[f32]) -> Vec<f32> {
        let mut h = self.fc1.apply(x);
        h.iter_mut().for_each(|v| *v = silu(*v));
        self.fc2.apply(&h)
    }
}

/// Cross-attention to the condition tokens: queries from `LN(x)`, keys and values (one product)
/// from the embedded context.
#[derive(Debug, Clone)]
pub struct Cross {
    pub norm: LayerNorm,
    pub q: Linear,
    pub kv: Linear,
    pub out: Linear,
}

/// The condition map: token row `r` of frame `f` gets `W·((A·pos_r + a) ⊙ (B·e_f + b))`, `e_f`
/// the frame's condition embedding.
#[derive(Debug, Clone)]
pub struct CondMap {
    pub position: Linear,
    pub condition: Linear,
    pub out: Linear,
}

#[derive(Debug, Clone)]
pub struct Block {
    pub norm1: LayerNorm,
    /// `D → [q | k | v]`.
    pub qkv: Linear,
    pub attn_out: Linear,
    pub cross: Option<Cross>,
    pub norm2: LayerNorm,
    pub fc1: Linear,
    pub fc2: Linear,
    /// `e_t → (β₁, γ₁, g₁, β₂, γ₂, g₂)`.
    pub modulation: Linear,
}

/// The sizes that are not read off the weights.
#[derive(Debug, Clone, Copy)]
pub struct Dims {
    pub latent_channels: usize,
    pub patch: usize,
    pub heads: usize,
    pub rope_theta: f64,
}

#[derive(Debug, Clone)]
pub struct CpuDit {
    pub dims: Dims,
    pub patch_in: Linear,
    /// The context frame's patches, added to every frame's tokens at the same place.
    pub context_in: Option<Linear>,
    /// The tokens' absolute positions ([`position_features`]), added to every token.
    pub position_in: Option<Linear>,
    pub time_embed: Mlp,
    pub frame_embed: Option<Mlp>,
    /// Condition embedding × token position, added to every token.
    pub cond_map: Option<CondMap>,
    pub context_embed: Option<Mlp>,
    pub blocks: Vec<Block>,
    pub norm_out: LayerNorm,
    pub modulation_out: Linear,
    pub patch_out: Linear,
}

/// One forward's inputs, row-major.
#[derive(Debug, Clone, Copy)]
pub struct Input<'a> {
    /// `[B, T, C, H, W]` latents.
    pub latents: &'a [f32],
    /// `[B, T]` per-frame flow times.
    pub times: &'a [f32],
    /// `[B, N, context_dim]` condition tokens.
    pub context: Option<&'a [f32]>,
    /// `[B, T, frame_cond_dim]` per-frame condition vectors.
    pub per_frame: Option<&'a [f32]>,
    /// `[B, T, H, W]`.
    pub shape: [usize; 4],
}

/// One core's buffers for its rows.
struct Scratch {
    h: Vec<f32>,
    q: Vec<f32>,
    attended: Vec<f32>,
    mlp: Vec<f32>,
    attention: AttentionScratch,
}

/// `x [rows, D] += g ⊙ y` with one gate row per token row.
fn add_gated<'g>(x: &mut [f32], y: &[f32], d: usize, gates: impl Iterator<Item = &'g [f32]>) {
    for ((x, y), g) in x.chunks_exact_mut(d).zip(y.chunks_exact(d)).zip(gates) {
        for ((x, &y), &g) in x.iter_mut().zip(y).zip(g) {
            *x += g * y;
        }
    }
}

/// `f(latent index, patch index)` for every value of `[frames, C, H, W]` latents and their
/// `[frames·(H/p)·(W/p), C·p·p]` patches (tokens in (t, y, x) order, features in (c, py, px)).
fn for_each_patch_value(shape: [usize; 4], p: usize, mut f: impl FnMut(usize, usize)) {
    let [frames, c, h, w] = shape;
    let (wp, pd) = (w / p, c * p * p);
    let hw = (h / p) * wp;
    for (i, (frame, ci)) in (0..frames)
        .flat_map(|t| (0..c).map(move |ci| (t, ci)))
        .enumerate()
    {
        for y in 0..h {
            for x in 0..w {
                let token = frame * hw + (y / p) * wp + x / p;
                let feature = (ci * p + y % p) * p + x % p;
                f((i * h + y) * w + x, token * pd + feature);
            }
        }
    }
}

/// Attention of the part's rows `r0..r0 + len` (`s` token rows per sample, `heads` heads),
/// sample by sample: local rows `i..end` of a sample take their queries from `queries(i, end)`
/// and attend to `keys(sample)`, whose values sit `value_offset` columns after the keys.
fn attend_by_sample<'a>(
    [r0, len, s, heads]: [usize; 4],
    keys: impl Fn(usize) -> Rows<'a>,
    queries: impl Fn(usize, usize) -> Rows<'a>,
    value_offset: usize,
    out: &mut [f32],
    scratch: &mut AttentionScratch,
) {
    let d = out.len() / len.max(1);
    let mut i = 0;
    while i < len {
        let sample = (r0 + i) / s;
        let end = ((sample + 1) * s - r0).min(len);
        let k = keys(sample);
        let v = Rows {
            offset: k.offset + value_offset,
            ..k
        };
        attend(
            queries(i, end),
            k,
            v,
            heads,
            d / heads,
            &mut out[i * d..end * d],
            scratch,
        );
        i = end;
    }
}

impl CpuDit {
    pub fn hidden(&self) -> usize {
        self.patch_in.output()
    }

    /// The velocity `[B, T, C, H, W]` for `input`.
    pub fn forward(&self, input: &Input) -> Vec<f32> {
        let Dims {
            latent_channels: c,
            patch: p,
            heads,
            rope_theta,
        } = self.dims;
        let d = self.hidden();
        let [b, t, h, w] = input.shape;
        assert!(
            h.is_multiple_of(p) && w.is_multiple_of(p),
            "{h}x{w} latents in {p}x{p} patches"
        );
        assert_eq!(
            input.latents.len(),
            b * t * c * h * w,
            "latents of [B, T, C, H, W]"
        );
        assert_eq!(input.times.len(), b * t, "times of [B, T]");
        let (hp, wp) = (h / p, w / p);
        let hw = hp * wp;
        let s = t * hw;
        let rows = b * s;
        let hd = d / heads;
        let pd = c * p * p;

        // Patchify: one token per (frame, patch) in (t, y, x) order, features in (c, py, px).
        let mut patches = vec![0.0f32; rows * pd];
        for_each_patch_value([b * t, c, h, w], p, |latent, patch| {
            patches[patch] = input.latents[latent]
        });
        let mut x = self.patch_in.apply(&patches);
        if let Some(ci) = &self.context_in {
            // Frame 0's token rows of each sample, mapped once and added to all its frames.
            for sample in 0..b {
                let rows0 = sample * s;
                let ctx = ci.apply(&patches[rows0 * pd..(rows0 + hw) * pd]);
                for frame in 0..t {
                    let start = (rows0 + frame * hw) * d;
                    for (v, &c) in x[start..start + hw * d].iter_mut().zip(&ctx) {
                        *v += c;
                    }
                }
            }
        }

        // The modulation row of token row r: its sample's frame.
        let frame_of = |r: usize| (r / s) * t + (r % s) / hw;
        // The tokens' position features, read by the position input and by the condition map
        // when there is a per-frame condition to place (as in the burn forward).
        let maps = self.cond_map.is_some() && input.per_frame.is_some();
        let positions = (self.position_in.is_some() || maps).then(|| position_features(t, hp, wp));
        if let (Some(pi), Some(positions)) = (&self.position_in, &positions) {
            // The same [T·hw, D] rows for every sample.
            let pos = pi.apply(positions);
            for xs in x.chunks_exact_mut(s * d) {
                for (v, &p) in xs.iter_mut().zip(&pos) {
                    *v += p;
                }
            }
        }

        // e_t = SiLU(MLP(sin(τ_t)) [+ MLP(raw_t)]), one row per (sample, frame).
        let half = TIME_FEATURES / 2;
        let freqs = time_frequencies(half);
        let mut features = vec![0.0f32; b * t * TIME_FEATURES];
        for (row, &tau) in features.chunks_exact_mut(TIME_FEATURES).zip(input.times) {
            for (i, &f) in freqs.iter().enumerate() {
                let a = tau * 1000.0 * f;
                row[i] = a.cos();
                row[half + i] = a.sin();
            }
        }
        let mut e = self.time_embed.silu(&features);
        if let (Some(mlp), Some(f)) = (&self.frame_embed, input.per_frame) {
            let embedding = mlp.silu(f);
            if let (Some(map), Some(positions)) = (&self.cond_map, &positions) {
                // [s, K] for every sample times [B·T, K] per frame, then one product to D.
                let at = map.position.apply(positions);
                let by = map.condition.apply(&embedding);
                let k = map.out.input();
                let mut h = vec![0.0f32; rows * k];
                for (r, hr) in h.chunks_exact_mut(k).enumerate() {
                    let (a, f) = (r % s, frame_of(r));
                    let (a, f) = (&at[a * k..(a + 1) * k], &by[f * k..(f + 1) * k]);
                    for ((v, &a), &f) in hr.iter_mut().zip(a).zip(f) {
                        *v = a * f;
                    }
                }
                for (v, m) in x.iter_mut().zip(map.out.apply(&h)) {
                    *v += m;
                }
            }
            for (e, v) in e.iter_mut().zip(embedding) {
                *e += v;
            }
        }
        e.iter_mut().for_each(|v| *v = silu(*v));
        let context = match (&self.context_embed, input.context) {
            (Some(mlp), Some(ctx)) => Some(mlp.silu(ctx)),
            _ => None,
        };
        let n = context.as_ref().map_or(0, |ctx| ctx.len() / (b * d).max(1));
        // One row per frame, not per token: products bound by reading the weights, so the blocks
        // share them out across cores.
        let modulations: Vec<Vec<f32>> = self
            .blocks
            .par_iter()
            .map(|bl| bl.modulation.apply(&e))
            .collect();
        let cross_kv: Vec<Option<Vec<f32>>> = self
            .blocks
            .par_iter()
            .map(|bl| match (&bl.cross, &context) {
                (Some(cross), Some(ctx)) => Some(cross.kv.apply(ctx)),
                _ => None,
            })
            .collect();
        let (cos, sin) = rope::tables([t, hp, wp], hd, rope_theta);

        let parts = rayon::current_num_threads().clamp(1, rows.max(1));
        let per = rows.div_ceil(parts).max(1);
        let mlp_width = self.blocks.first().map_or(0, |bl| bl.fc1.output());
        let mut scratch: Vec<Scratch> = (0..rows.div_ceil(per))
            .map(|_| Scratch {
                h: vec![0.0; per * d],
                q: vec![0.0; per * d],
                attended: vec![0.0; per * d],
                mlp: vec![0.0; per * mlp_width],
                attention: AttentionScratch::default(),
            })
            .collect();
        let mut qkv = vec![0.0f32; rows * 3 * d];

        for ((block, m), kv) in self.blocks.iter().zip(&modulations).zip(&cross_kv) {
            let modulation = |r: usize, k: usize| {
                let row = frame_of(r) * 6 * d;
                &m[row + k * d..row + (k + 1) * d]
            };
            // Pass 1: normalise, modulate, project to q/k/v, rotate q and k.
            x.par_chunks(per * d)
                .zip(qkv.par_chunks_mut(per * 3 * d))
                .zip(scratch.par_iter_mut())
                .enumerate()
                .for_each(|(part, ((xs, qkv), sc))| {
                    let (r0, len) = (part * per, xs.len() / d);
                    let hbuf = &mut sc.h[..len * d];
                    for (i, (x, o)) in xs.chunks_exact(d).zip(hbuf.chunks_exact_mut(d)).enumerate()
                    {
                        let r = r0 + i;
                        block
                            .norm1
                            .forward(x, Some((modulation(r, 0), modulation(r, 1))), o);
                    }
                    block.qkv.forward(hbuf, qkv);
                    for (i, row) in qkv.chunks_exact_mut(3 * d).enumerate() {
                        let pos = (r0 + i) % s;
                        let (cs, sn) = (
                            &cos[pos * hd..(pos + 1) * hd],
                            &sin[pos * hd..(pos + 1) * hd],
                        );
                        for head in row[..2 * d].chunks_exact_mut(hd) {
                            rope::rotate(head, cs, sn);
                        }
                    }
                });
            // Pass 2: attention over the sample's tokens, cross-attention, MLP, residuals.
            let qkv = &qkv;
            x.par_chunks_mut(per * d)
                .zip(scratch.par_iter_mut())
                .enumerate()
                .for_each(|(part, (xs, sc))| {
                    let (r0, len) = (part * per, xs.len() / d);
                    let gates = |k: usize| (r0..r0 + len).map(move |r| modulation(r, k));
                    let keys = |sample: usize| Rows {
                        data: &qkv[sample * s * 3 * d..(sample + 1) * s * 3 * d],
                        rows: s,
                        stride: 3 * d,
                        offset: d,
                    };
                    let queries = |i: usize, end: usize| Rows {
                        data: &qkv[(r0 + i) * 3 * d..(r0 + end) * 3 * d],
                        rows: end - i,
                        stride: 3 * d,
                        offset: 0,
                    };
                    let out = &mut sc.attended[..len * d];
                    attend_by_sample(
                        [r0, len, s, heads],
                        keys,
                        queries,
                        d,
                        out,
                        &mut sc.attention,
                    );
                    let hbuf = &mut sc.h[..len * d];
                    block.attn_out.forward(&sc.attended[..len * d], hbuf);
                    add_gated(xs, hbuf, d, gates(2));

                    if let (Some(cross), Some(kv)) = (&block.cross, kv) {
                        for (x, o) in xs.chunks_exact(d).zip(hbuf.chunks_exact_mut(d)) {
                            cross.norm.forward(x, None, o);
                        }
                        let q = &mut sc.q[..len * d];
                        cross.q.forward(hbuf, q);
                        let q = &*q;
                        let keys = |sample: usize| Rows {
                            data: &kv[sample * n * 2 * d..(sample + 1) * n * 2 * d],
                            rows: n,
                            stride: 2 * d,
                            offset: 0,
                        };
                        let queries = |i: usize, end: usize| Rows {
                            data: &q[i * d..end * d],
                            rows: end - i,
                            stride: d,
                            offset: 0,
                        };
                        let out = &mut sc.attended[..len * d];
                        attend_by_sample(
                            [r0, len, s, heads],
                            keys,
                            queries,
                            d,
                            out,
                            &mut sc.attention,
                        );
                        cross.out.forward(&sc.attended[..len * d], hbuf);
                        for (x, &y) in xs.iter_mut().zip(hbuf.iter()) {
                            *x += y;
                        }
                    }

                    for (i, (x, o)) in xs.chunks_exact(d).zip(hbuf.chunks_exact_mut(d)).enumerate()
                    {
                        let r = r0 + i;
                        block
                            .norm2
                            .forward(x, Some((modulation(r, 3), modulation(r, 4))), o);
                    }
                    let mlp = &mut sc.mlp[..len * mlp_width];
                    block.fc1.forward(hbuf, mlp);
                    mlp.iter_mut().for_each(|v| *v = gelu(*v));
                    let out = &mut sc.attended[..len * d];
                    block.fc2.forward(mlp, out);
                    add_gated(xs, out, d, gates(5));
                });
        }

        // Output: LN modulated by (β, γ) of the frame, then back to patches.
        let mo = self.modulation_out.apply(&e);
        let mut normed = vec![0.0f32; rows * d];
        for (r, (x, o)) in x
            .chunks_exact(d)
            .zip(normed.chunks_exact_mut(d))
            .enumerate()
        {
            let row = frame_of(r) * 2 * d;
            let (shift, scale) = (&mo[row..row + d], &mo[row + d..row + 2 * d]);
            self.norm_out.forward(x, Some((shift, scale)), o);
        }
        let patches = self.patch_out.apply(&normed);
        let mut out = vec![0.0f32; b * t * c * h * w];
        for_each_patch_value([b * t, c, h, w], p, |latent, patch| {
            out[latent] = patches[patch]
        });
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every token of a 5-frame 20×40 grid (a 160×320 frame's latents at patch 2) gets its own
    /// code, and frame, row and column each move it.
    #[test]
    fn position_features_tell_every_token_apart() {
        let (t, hp, wp) = (5, 20, 40);
        let f = position_features(t, hp, wp);
        assert_eq!(f.len(), t * hp * wp * POSITION_FEATURES);
        let rows: Vec<&[f32]> = f.chunks_exact(POSITION_FEATURES).collect();
        let mut closest = f32::INFINITY;
        for (i, a) in rows.iter().enumerate() {
            for b in &rows[i + 1..] {
                let d: f32 = a.iter().zip(*b).map(|(x, y)| (x - y) * (x - y)).sum();
                closest = closest.min(d);
            }
        }
        assert!(closest > 1e-3, "two tokens share a code: {closest}");
        // Token 0 is all cosines 1, sines 0.
        let k = POSITION_FREQUENCIES;
        assert!(rows[0].chunks(k).step_by(2).flatten().all(|&v| v == 1.0));
        assert!(
            rows[0]
                .chunks(k)
                .skip(1)
                .step_by(2)
                .flatten()
                .all(|&v| v == 0.0)
        );
    }
}
