//! This machine's peak f32 rate, measured: a loop of independent fused multiply-adds on every
//! core, wide enough to fill the vector units (the compiler turns the lanes into FMA
//! instructions of the build's vectors, 256-bit for the x86-64-v3 target of `.cargo/config.toml`).
//! Benchmarks report achieved rates against it, measured in the same run, instead of against a
//! number from another machine. On a CPU with AVX-512 the true peak can be twice this.

use std::hint::black_box;
use std::time::Instant;

use rayon::prelude::*;

/// Lanes per accumulator (one 256-bit vector) × independent accumulators: enough to hide the FMA
/// latency on two pipes, and few enough to stay in AVX2's 16 vector registers.
const LANES: usize = 8;
const CHAINS: usize = 12;

fn fma_loop(iterations: usize) -> f32 {
    let mut acc = [[1.0f32; LANES]; CHAINS];
    let (a, b) = (black_box(0.999_999f32), black_box(1e-7f32));
    for _ in 0..iterations {
        for chain in acc.iter_mut() {
            for v in chain.iter_mut() {
                *v = v.mul_add(a, b);
            }
        }
    }
    acc.iter().flatten().sum()
}

/// GFLOP/s of the FMA loop on all of rayon's threads, the best of `repeats` runs of about
/// `millis` each.
pub fn fma_peak_gflops(millis: u64, repeats: usize) -> f64 {
    let threads = rayon::current_num_threads();
    // Calibrate the iterations to the wanted duration on one thread.
    let mut iterations = 1 << 16;
    loop {
        let t0 = Instant::now();
        black_box(fma_loop(iterations));
        if t0.elapsed().as_millis() as u64 >= millis / 4 || iterations >= 1 << 30 {
            let per_ms = iterations as f64 / t0.elapsed().as_secs_f64().max(1e-9) / 1e3;
            iterations = ((per_ms * millis as f64) as usize).max(1);
            break;
        }
        iterations *= 2;
    }
    let flops = (2 * LANES * CHAINS * iterations * threads) as f64;
    (0..repeats.max(1))
        .map(|_| {
            let t0 = Instant::now();
            let s: f32 = (0..threads)
                .into_par_iter()
                .map(|_| fma_loop(iterations))
                .sum();
            black_box(s);
            flops / t0.elapsed().as_secs_f64() / 1e9
        })
        .fold(0.0, f64::max)
}

/// Whether the CPU has vectors wider than the FMA loop measures (the peak is then understated).
pub fn wider_vectors_than_measured() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn measures_a_positive_rate() {
        let g = fma_peak_gflops(20, 1);
        assert!(g.is_finite() && g > 0.1, "{g}");
    }
}
