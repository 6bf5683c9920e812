//! `wmunit bench metrics`: times each metric on 256×256 RGB frames (I3D on a 16×224×224 clip)
//! and, when Python with the reference packages is available, runs `tools/bench_metrics_ref.py`
//! in the same invocation and prints the speed ratios.

use anyhow::Context;
use clap::{Args, Subcommand};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;
use wmunit_metrics::frechet::frechet_from_moments;
use wmunit_metrics::i3d::I3d;
use wmunit_metrics::lpips::{Lpips, frames_to_tensor};
use wmunit_metrics::tvl1::{Tvl1Params, optical_flow_tvl1};
use wmunit_metrics::{Frame, epe, psnr, ssim};

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Time every metric, next to the Python reference when it is installed.
    Metrics(MetricsArgs),
    /// Tabletop benchmark generator speed: simulation and rendering on one core, and
    /// whole-dataset writing (H.264 + parquet) on all cores.
    Tabletop(crate::bench_tabletop::TabletopArgs),
    /// The gRPC service under load: N concurrent clients against an in-process server, at
    /// several --max-batch values.
    Serve(crate::bench_serve::ServeBenchArgs),
    /// World-model rollout speed on the CPU backend (and quality against sampler steps).
    Rollout(crate::bench_rollout::RolloutBenchArgs),
    /// The autoencoder: decode and encode cost in a rollout, training throughput.
    Autoencoder(crate::bench_autoencoder::AutoencoderBenchArgs),
    /// UniT `encode_actions` at the official size, next to the official PyTorch tokenizer.
    Tokenizer(crate::bench_tokenizer::TokenizerBenchArgs),
}

#[derive(Args)]
pub struct MetricsArgs {
    /// Timed repeats per fast metric (I3D uses a third of them, at least 3).
    #[arg(long, default_value_t = 10)]
    repeats: usize,
    /// Python interpreter with the reference packages (tools/requirements-ref.txt); the
    /// reference side is skipped when it cannot run.
    #[arg(long, env = "WMUNIT_REF_PYTHON", default_value = "python3")]
    python: String,
    /// Skip the Python reference.
    #[arg(long)]
    no_reference: bool,
    /// Threads for the reference (BLAS/XLA); ours uses the rayon pool (RAYON_NUM_THREADS).
    #[arg(long, default_value_t = 2)]
    reference_threads: usize,
    /// Also write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Serialize)]
struct Row {
    metric: &'static str,
    reference: &'static str,
    ours_ms: f64,
    reference_ms: Option<f64>,
    speedup: Option<f64>,
    target: f64,
}

pub(crate) fn median_ms(repeats: usize, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let mut times: Vec<f64> = (0..repeats.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// A deterministic textured 256×256 frame and a noisy copy (σ ≈ 0.05).
fn frames() -> (Frame, Frame) {
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut noise = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let a = Frame::from_fn(256, 256, |x, y| {
        let (x, y) = (f64::from(x), f64::from(y));
        let v = |p: f64| {
            ((0.5
                + 0.25 * (x * 0.07 + p).sin() * (y * 0.05 - p).cos()
                + 0.2 * ((x + y) * 0.013 * (1.0 + p)).sin())
                * 255.0)
                .clamp(0.0, 255.0) as u8
        };
        image::Rgb([v(0.0), v(1.0), v(2.0)])
    });
    let mut b = a.clone();
    for p in b.pixels_mut() {
        for c in 0..3 {
            p.0[c] = (f64::from(p.0[c]) + noise() * 0.05 * 255.0 * 3.46)
                .round()
                .clamp(0.0, 255.0) as u8;
        }
    }
    (a, b)
}

fn reference_timings(args: &MetricsArgs) -> Option<std::collections::HashMap<String, f64>> {
    if args.no_reference {
        return None;
    }
    let lines = python_json_lines(
        &args.python,
        "bench_metrics_ref.py",
        &[
            "--repeats".into(),
            args.repeats.to_string(),
            "--threads".into(),
            args.reference_threads.to_string(),
        ],
    )?;
    Some(
        lines
            .iter()
            .filter_map(|v| Some((v["metric"].as_str()?.to_string(), v["median_ms"].as_f64()?)))
            .collect(),
    )
}

/// Runs `tools/<script>` with `python` and returns the JSON lines it printed; `None` (with the
/// reason on stderr) when it cannot run, so a benchmark goes on without its reference.
pub(crate) fn python_json_lines(
    python: &str,
    script: &str,
    args: &[String],
) -> Option<Vec<serde_json::Value>> {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tools")
        .join(script);
    match std::process::Command::new(python)
        .arg(&script)
        .args(args)
        .output()
    {
        Ok(o) if o.status.success() => Some(
            String::from_utf8_lossy(&o.stdout)
                .lines()
                .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                .collect(),
        ),
        Ok(o) => {
            eprintln!(
                "reference skipped: `{python} {}` failed: {}",
                script.display(),
                String::from_utf8_lossy(&o.stderr)
                    .lines()
                    .last()
                    .unwrap_or("")
            );
            None
        }
        Err(e) => {
            eprintln!("reference skipped: cannot run `{python}`: {e}");
            None
        }
    }
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    let args = match cmd {
        BenchCommand::Metrics(args) => args,
        BenchCommand::Tabletop(args) => return crate::bench_tabletop::run(args),
        BenchCommand::Serve(args) => return crate::bench_serve::run(args),
        BenchCommand::Tokenizer(args) => return crate::bench_tokenizer::run(args),
        BenchCommand::Rollout(args) => return crate::bench_rollout::run(args),
        BenchCommand::Autoencoder(args) => return crate::bench_autoencoder::run(args),
    };
    let (a, b) = frames();
    let device = wmunit_metrics::default_device();
    let lpips = Lpips::new(&device)?;
    let i3d = I3d::new(&device)?;
    let n = args.repeats;
    eprintln!(
        "timing ours ({} rayon threads)...",
        rayon::current_num_threads()
    );

    let psnr_ms = median_ms(n, || {
        std::hint::black_box(psnr::psnr_frame(&a, &b));
    });
    let ssim_ms = median_ms(n, || {
        std::hint::black_box(ssim::ssim_frame(&a, &b, ssim::SsimVariant::Gaussian).ok());
    });
    let (ta, tb) = (
        frames_to_tensor(std::slice::from_ref(&a), &device)?,
        frames_to_tensor(std::slice::from_ref(&b), &device)?,
    );
    let lpips_ms = median_ms(n, || {
        std::hint::black_box(lpips.forward(ta.clone(), tb.clone()).into_data());
    });
    let clip: Vec<Frame> = (0..16).map(|_| a.clone()).collect();
    let x = wmunit_metrics::i3d::preprocess(&clip, &device);
    let i3d_ms = median_ms((n / 3).max(3), || {
        std::hint::black_box(i3d.forward(x.clone()).into_data());
    });
    let (mu_a, cov_a, mu_b, cov_b) = random_moments(400);
    let frechet_ms = median_ms(n, || {
        std::hint::black_box(frechet_from_moments(&mu_a, &cov_a, &mu_b, &cov_b));
    });
    let ga = epe::gray_frame(&a);
    let shifted = Frame::from_fn(256, 256, |x, y| {
        *a.get_pixel((x + 255) % 256, (y + 255) % 256)
    });
    let gb = epe::gray_frame(&shifted);
    let tvl1_ms = median_ms((n / 2).max(3), || {
        std::hint::black_box(optical_flow_tvl1(&ga, &gb, &Tvl1Params::default()).ok());
    });

    eprintln!("timing the Python reference (if installed)...");
    let reference = reference_timings(&args);
    let rows = [
        ("psnr", "psnr_numpy_256x256x3", psnr_ms, 4.0),
        (
            "ssim_gaussian",
            "ssim_gaussian_skimage_256x256x3",
            ssim_ms,
            10.0,
        ),
        ("lpips_alex", "lpips_alex_jax_256x256_pair", lpips_ms, 2.0),
        ("i3d", "i3d_jax_16x224x224_clip", i3d_ms, 2.0),
        ("frechet_400", "sqrtm_scipy_400x400", frechet_ms, 4.0),
        ("tvl1", "tvl1_skimage_256x256_gray", tvl1_ms, 10.0),
    ]
    .map(|(metric, reference_name, ours_ms, target)| {
        let reference_ms = reference
            .as_ref()
            .and_then(|r| r.get(reference_name).copied());
        Row {
            metric,
            reference: reference_name,
            ours_ms,
            reference_ms,
            speedup: reference_ms.map(|r| r / ours_ms),
            target,
        }
    });
    println!(
        "{:<14} {:>11} {:>14} {:>9} {:>8}",
        "metric", "ours (ms)", "reference (ms)", "speedup", "target"
    );
    for r in &rows {
        let refer = r
            .reference_ms
            .map_or("-".to_string(), |v| format!("{v:.2}"));
        let speed = r.speedup.map_or("-".to_string(), |v| format!("{v:.1}x"));
        println!(
            "{:<14} {:>11.3} {:>14} {:>9} {:>7.0}x",
            r.metric, r.ours_ms, refer, speed, r.target
        );
    }
    if let Some(path) = &args.json {
        crate::write_atomic(path, serde_json::to_string_pretty(&rows)?.as_bytes())
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// Means and covariances of two random feature sets (800 and 900 samples of width `d`).
fn random_moments(d: usize) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut state = 12345u64;
    let mut gauss = move || {
        let mut u = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let (u1, u2) = (u(), u());
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    };
    let mut moments = |n: usize, scale: f64, shift: f64| {
        let xs: Vec<f64> = (0..n * d).map(|_| gauss() * scale + shift).collect();
        let mu: Vec<f64> = (0..d)
            .map(|j| (0..n).map(|i| xs[i * d + j]).sum::<f64>() / n as f64)
            .collect();
        let mut cov = vec![0.0; d * d];
        for i in 0..n {
            let row = &xs[i * d..(i + 1) * d];
            for p in 0..d {
                let dp = row[p] - mu[p];
                for q in 0..d {
                    cov[p * d + q] += dp * (row[q] - mu[q]);
                }
            }
        }
        cov.iter_mut().for_each(|c| *c /= (n - 1) as f64);
        (mu, cov)
    };
    let (mu_a, cov_a) = moments(800, 1.0, 0.0);
    let (mu_b, cov_b) = moments(900, 1.1, 0.1);
    (mu_a, cov_a, mu_b, cov_b)
}
