//! Multi-head softmax attention on plain slices, for the query rows of one sample against that
//! sample's keys and values: `softmax(q·kᵀ/√d_h)·v` per head, heads side by side in the output.
//! Keys are transposed per head so both products are vector updates over contiguous memory; the
//! world model's sequences are short (tens of tokens), so no tiling is needed for them, and
//! longer ones stay correct.

use crate::activation::exp;
use crate::reduce::{lane_max, lane_sum};

/// Where the rows live: `rows` rows, `stride` floats apart, the tensor starting at column
/// `offset` of each row with its heads side by side.
#[derive(Debug, Clone, Copy)]
pub struct Rows<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub stride: usize,
    pub offset: usize,
}

impl Rows<'_> {
    #[inline]
    fn head(&self, row: usize, head: usize, width: usize) -> &[f32] {
        let start = row * self.stride + self.offset + head * width;
        &self.data[start..start + width]
    }
}

/// Buffers reused across calls.
#[derive(Debug, Default)]
pub struct Scratch {
    keys_t: Vec<f32>,
    scores: Vec<f32>,
}

/// `out [q.rows, heads·head_dim]` (row-major, contiguous) = attention of `q` over `k`, `v`
/// (`k.rows == v.rows`).
pub fn attend(
    q: Rows,
    k: Rows,
    v: Rows,
    heads: usize,
    head_dim: usize,
    out: &mut [f32],
    scratch: &mut Scratch,
) {
    let (m, n, d) = (q.rows, k.rows, heads * head_dim);
    assert_eq!(k.rows, v.rows, "as many keys as values");
    assert_eq!(out.len(), m * d, "output of [{m}, {d}]");
    let scale = 1.0 / (head_dim as f32).sqrt();
    scratch.keys_t.resize(head_dim * n, 0.0);
    scratch.scores.resize(n, 0.0);
    let (keys_t, scores) = (&mut scratch.keys_t, &mut scratch.scores);
    for h in 0..heads {
        for j in 0..n {
            for (c, &x) in k.head(j, h, head_dim).iter().enumerate() {
                keys_t[c * n + j] = x;
            }
        }
        for i in 0..m {
            scores.fill(0.0);
            for (c, &x) in q.head(i, h, head_dim).iter().enumerate() {
                let x = x * scale;
                for (s, &kt) in scores.iter_mut().zip(&keys_t[c * n..(c + 1) * n]) {
                    *s += x * kt;
                }
            }
            let max = lane_max(scores);
            for s in scores.iter_mut() {
                *s = exp(*s - max);
            }
            let inv = (1.0 / lane_sum(scores, |p| p)) as f32;
            let o = &mut out[i * d + h * head_dim..i * d + (h + 1) * head_dim];
            o.fill(0.0);
            for (j, &p) in scores.iter().enumerate() {
                for (o, &x) in o.iter_mut().zip(v.head(j, h, head_dim)) {
                    *o += p * x;
                }
            }
            o.iter_mut().for_each(|o| *o *= inv);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the definition in f64, with strided, offset inputs.
    #[test]
    fn equals_the_definition() {
        let (m, n, heads, hd) = (3, 5, 2, 4);
        let d = heads * hd;
        let val = |i: usize| ((i as f32) * 0.713).sin();
        let qs: Vec<f32> = (0..m * (d + 3)).map(val).collect();
        let kv: Vec<f32> = (0..n * 2 * d).map(|i| val(i + 100)).collect();
        let q = Rows {
            data: &qs,
            rows: m,
            stride: d + 3,
            offset: 3,
        };
        let k = Rows {
            data: &kv,
            rows: n,
            stride: 2 * d,
            offset: 0,
        };
        let v = Rows { offset: d, ..k };
        let mut out = vec![0.0; m * d];
        attend(q, k, v, heads, hd, &mut out, &mut Scratch::default());
        for i in 0..m {
            for h in 0..heads {
                let s: Vec<f64> = (0..n)
                    .map(|j| {
                        let dot: f64 = (0..hd)
                            .map(|c| f64::from(q.head(i, h, hd)[c] * k.head(j, h, hd)[c]))
                            .sum();
                        dot / (hd as f64).sqrt()
                    })
                    .collect();
                let z: f64 = s.iter().map(|x| x.exp()).sum();
                for c in 0..hd {
                    let want: f64 = (0..n)
                        .map(|j| s[j].exp() / z * f64::from(v.head(j, h, hd)[c]))
                        .sum();
                    let got = f64::from(out[i * d + h * hd + c]);
                    assert!((got - want).abs() < 1e-5, "row {i} head {h} channel {c}");
                }
            }
        }
    }
}
