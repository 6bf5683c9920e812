//! A linear layer on plain slices, `y = x·W + b` for row-major `x [rows, in]` and `W [in, out]`
//! (burn's `Linear` layout), single-threaded: the callers split rows across cores themselves, so
//! one parallel region covers several layers instead of one per product.
//!
//! The product is a register-tiled loop rather than a general GEMM: the DiT's products have few
//! rows per core (16 at batch 1), where faer spent a third of its time packing the weights for
//! reuse that never comes. Here a tile of `MR` rows × `NR` columns accumulates in registers over
//! `k`, from `W` laid out once, at construction, in `K × NR` column panels: each panel is one
//! contiguous stream, and stays in L1 while every row group passes over it.

use wide::f32x8;

/// Output columns per tile: two 256-bit vectors.
const NR: usize = 16;
/// Rows per tile: `MR × NR / 8 = 12` accumulators, within AVX2's 16 vector registers.
const MR: usize = 6;

#[derive(Debug, Clone)]
pub struct Linear {
    /// Column panels: for each tile of `NR` output columns, its `[input, NR]` block row-major
    /// (zero-padded past `output`), so a tile streams through contiguous memory.
    weight: Vec<f32>,
    /// `padded` values.
    bias: Vec<f32>,
    input: usize,
    output: usize,
    padded: usize,
}

impl Linear {
    /// `weight` `[input, output]` row-major; `bias` of `output` values (zeros when absent).
    pub fn new(weight: Vec<f32>, bias: Option<Vec<f32>>, input: usize, output: usize) -> Linear {
        assert_eq!(
            weight.len(),
            input * output,
            "weight of [{input}, {output}]"
        );
        let bias = bias.unwrap_or_else(|| vec![0.0; output]);
        assert_eq!(bias.len(), output, "bias of {output}");
        let padded = output.next_multiple_of(NR);
        let mut w = vec![0.0; input * padded];
        for k in 0..input {
            for o in 0..output {
                w[((o / NR) * input + k) * NR + o % NR] = weight[k * output + o];
            }
        }
        let mut b = vec![0.0; padded];
        b[..output].copy_from_slice(&bias);
        Linear {
            weight: w,
            bias: b,
            input,
            output,
            padded,
        }
    }

    /// The layers side by side: one product computes all their outputs, concatenated per row.
    pub fn concat(layers: &[Linear]) -> Linear {
        let input = layers[0].input;
        assert!(
            layers.iter().all(|l| l.input == input),
            "equal input widths"
        );
        let output = layers.iter().map(|l| l.output).sum();
        let mut weight = Vec::with_capacity(input * output);
        for k in 0..input {
            for l in layers {
                weight.extend((0..l.output).map(|o| l.weight_at(k, o)));
            }
        }
        let bias = layers
            .iter()
            .flat_map(|l| l.bias[..l.output].iter().copied())
            .collect();
        Linear::new(weight, Some(bias), input, output)
    }

    /// `W[k, o]`.
    fn weight_at(&self, k: usize, o: usize) -> f32 {
        self.weight[((o / NR) * self.input + k) * NR + o % NR]
    }

    pub fn input(&self) -> usize {
        self.input
    }

    pub fn output(&self) -> usize {
        self.output
    }

    /// `out [rows, output] = x [rows, input]·W + b`.
    pub fn forward(&self, x: &[f32], out: &mut [f32]) {
        let rows = x.len() / self.input.max(1);
        assert_eq!(x.len(), rows * self.input, "input rows of {}", self.input);
        assert_eq!(
            out.len(),
            rows * self.output,
            "output rows of {}",
            self.output
        );
        for o0 in (0..self.padded).step_by(NR) {
            let mut r0 = 0;
            while r0 < rows {
                let take = (rows - r0).min(MR);
                let (x, out) = (&x[r0 * self.input..], &mut out[r0 * self.output..]);
                match take {
                    6 => self.tile::<6>(x, o0, out),
                    5 => self.tile::<5>(x, o0, out),
                    4 => self.tile::<4>(x, o0, out),
                    3 => self.tile::<3>(x, o0, out),
                    2 => self.tile::<2>(x, o0, out),
                    _ => self.tile::<1>(x, o0, out),
                }
                r0 += take;
            }
        }
    }

    /// Rows `0..R` of `x` times columns `o0..o0 + NR` of `W`, plus the bias, into `out` (the
    /// columns past `output` are padding and not written). `f32x8` is `wide`'s safe vector type:
    /// AVX2 FMAs on the x86-64-v3 build, SSE pairs elsewhere.
    #[inline(always)]
    fn tile<const R: usize>(&self, x: &[f32], o0: usize, out: &mut [f32]) {
        let k_len = self.input;
        let panel = &self.weight[(o0 / NR) * k_len * NR..(o0 / NR + 1) * k_len * NR];
        let rows: [&[f32]; R] = std::array::from_fn(|r| &x[r * k_len..(r + 1) * k_len]);
        let bias = [
            f32x8::from(&self.bias[o0..o0 + 8]),
            f32x8::from(&self.bias[o0 + 8..o0 + 16]),
        ];
        let mut acc = [bias; R];
        for (k, w) in panel.chunks_exact(NR).enumerate() {
            let (w0, w1) = (f32x8::from(&w[..8]), f32x8::from(&w[8..]));
            for r in 0..R {
                let xk = f32x8::splat(rows[r][k]);
                acc[r][0] = xk.mul_add(w0, acc[r][0]);
                acc[r][1] = xk.mul_add(w1, acc[r][1]);
            }
        }
        let width = NR.min(self.output - o0);
        for (r, [a0, a1]) in acc.iter().enumerate() {
            let mut row = [0.0f32; NR];
            row[..8].copy_from_slice(a0.as_array());
            row[8..].copy_from_slice(a1.as_array());
            out[r * self.output + o0..r * self.output + o0 + width].copy_from_slice(&row[..width]);
        }
    }

    /// [`Linear::forward`] into a new buffer.
    pub fn apply(&self, x: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; x.len() / self.input.max(1) * self.output];
        self.forward(x, &mut out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the definition, for shapes with row and column remainders of the tiles.
    #[test]
    fn equals_the_definition_for_any_shape() {
        for (i, o, rows) in [
            (7, 40, 13),
            (192, 16, 6),
            (3, 1, 1),
            (33, 17, 5),
            (16, 48, 0),
        ] {
            let w: Vec<f32> = (0..i * o).map(|v| (v as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..o).map(|v| v as f32 * 0.1 - 1.0).collect();
            let x: Vec<f32> = (0..rows * i).map(|v| (v as f32 * 0.11).cos()).collect();
            let y = Linear::new(w.clone(), Some(b.clone()), i, o).apply(&x);
            assert_eq!(y.len(), rows * o);
            for r in 0..rows {
                for c in 0..o {
                    let want = f64::from(b[c])
                        + (0..i)
                            .map(|k| f64::from(x[r * i + k]) * f64::from(w[k * o + c]))
                            .sum::<f64>();
                    let got = f64::from(y[r * o + c]);
                    assert!(
                        (got - want).abs() < 1e-4,
                        "[{i}, {o}] row {r} col {c}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn product_plus_bias_and_concatenation() {
        let (i, o, rows) = (5, 3, 4);
        let w: Vec<f32> = (0..i * o).map(|v| (v as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..o).map(|v| v as f32 - 1.0).collect();
        let x: Vec<f32> = (0..rows * i).map(|v| (v as f32 * 0.11).cos()).collect();
        let lin = Linear::new(w.clone(), Some(b.clone()), i, o);
        let y = lin.apply(&x);
        for r in 0..rows {
            for c in 0..o {
                let want: f32 = b[c] + (0..i).map(|k| x[r * i + k] * w[k * o + c]).sum::<f32>();
                assert!((y[r * o + c] - want).abs() < 1e-5);
            }
        }
        let both = Linear::concat(&[lin.clone(), Linear::new(w, None, i, o)]);
        let z = both.apply(&x);
        for r in 0..rows {
            assert_eq!(&z[r * 2 * o..r * 2 * o + o], &y[r * o..(r + 1) * o]);
            for c in 0..o {
                assert!((z[r * 2 * o + o + c] - (y[r * o + c] - b[c])).abs() < 1e-5);
            }
        }
    }
}
