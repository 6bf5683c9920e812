//! `wmunit bench tokenizer`: `encode_actions` (the action-only route to `before_quant`, what the
//! world model consumes) at the official configuration's size on the CPU backend, random
//! weights, at each batch size; with `--unit-repo`, the official PyTorch implementation is timed
//! on the same inputs' shapes in the same invocation (`tools/bench_unit_ref.py`) and the ratio is
//! printed.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use clap::Args;
use serde::Serialize;
use wmunit_data::rng::Rng;
use wmunit_model::unit::{UnitConfig, UnitTokenizer};

#[derive(Args)]
pub struct TokenizerBenchArgs {
    /// Official-format config.json (default: the official architecture's sizes,
    /// `model/configs/unit_official_size.json`).
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long, value_delimiter = ',', default_value = "1,32")]
    batch: Vec<usize>,
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Checkout of the official UniT repository: times its PyTorch tokenizer too.
    #[arg(long)]
    unit_repo: Option<PathBuf>,
    /// Python with torch and transformers (tools/make_unit_refs.py's environment).
    #[arg(long, env = "WMUNIT_TORCH_PYTHON", default_value = "python3")]
    python: String,
    /// Threads for PyTorch; ours uses the rayon pool (RAYON_NUM_THREADS).
    #[arg(long, default_value_t = 2)]
    reference_threads: usize,
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Serialize)]
struct Row {
    batch: usize,
    ours_ms: f64,
    ours_ms_per_sample: f64,
    pytorch_ms: Option<f64>,
    speedup: Option<f64>,
}

fn pytorch(args: &TokenizerBenchArgs) -> Option<Vec<(usize, f64)>> {
    let repo = args.unit_repo.as_ref()?;
    let batches = args
        .batch
        .iter()
        .map(usize::to_string)
        .collect::<Vec<_>>()
        .join(",");
    let lines = crate::bench::python_json_lines(
        &args.python,
        "bench_unit_ref.py",
        &[
            "--unit-repo".into(),
            repo.display().to_string(),
            "--batch".into(),
            batches,
            "--repeats".into(),
            args.repeats.to_string(),
            "--threads".into(),
            args.reference_threads.to_string(),
        ],
    )?;
    Some(
        lines
            .iter()
            .filter_map(|v| Some((v["batch"].as_u64()? as usize, v["median_ms"].as_f64()?)))
            .collect(),
    )
}

pub fn run(args: TokenizerBenchArgs) -> anyhow::Result<()> {
    let config = match &args.config {
        Some(p) => UnitConfig::from_json(
            &std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?,
        )
        .with_context(|| format!("{}: not a UniT config", p.display()))?,
        None => UnitConfig::official_size(),
    };
    let device = Device::flex();
    let t0 = Instant::now();
    // The visual input's size only shapes the vision modules, which this route does not run.
    let model = UnitTokenizer::init(&config, config.hidden_size, 256, &device)?;
    eprintln!(
        "tokenizer: hidden {}, {} parameters, built in {:.1} s",
        config.hidden_size,
        model.num_params(),
        t0.elapsed().as_secs_f64()
    );
    let (t, a, s) = (config.action_horizon, config.action_dim, config.state_dim);
    let slots = config.num_embodiments();
    let mut rows = Vec::new();
    for &b in &args.batch {
        let mut rng = Rng::derive(0, "bench-tokenizer", b as u64);
        let mut normal = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.normal() as f32).collect() };
        let actions =
            Tensor::<3>::from_data(TensorData::new(normal(b * t * a), [b, t, a]), &device);
        let state = Tensor::<3>::from_data(TensorData::new(normal(b * s), [b, 1, s]), &device);
        let ids: Vec<i64> = (0..b).map(|i| (i % slots) as i64).collect();
        let ids = Tensor::<1, Int>::from_ints(ids.as_slice(), &device);
        let encode = || -> anyhow::Result<()> {
            let bq = model.encode_actions(actions.clone(), state.clone(), ids.clone())?;
            // Wait for the result, so lazily executed work is inside the timing.
            let _ = bq.into_data();
            Ok(())
        };
        encode()?; // warm-up
        let mut times = Vec::with_capacity(args.repeats);
        for _ in 0..args.repeats.max(1) {
            let t0 = Instant::now();
            encode()?;
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        times.sort_by(f64::total_cmp);
        let ms = times[times.len() / 2];
        rows.push(Row {
            batch: b,
            ours_ms: ms,
            ours_ms_per_sample: ms / b as f64,
            pytorch_ms: None,
            speedup: None,
        });
        eprintln!("batch {b}: {ms:.1} ms");
    }
    if let Some(reference) = pytorch(&args) {
        for row in &mut rows {
            if let Some((_, ms)) = reference.iter().find(|(b, _)| *b == row.batch) {
                row.pytorch_ms = Some(*ms);
                row.speedup = Some(ms / row.ours_ms);
            }
        }
    }
    println!(
        "encode_actions at hidden {} (median of {} runs):",
        config.hidden_size, args.repeats
    );
    println!(
        "  {:>6} {:>10} {:>12} {:>12} {:>8}",
        "batch", "ours ms", "ms/sample", "PyTorch ms", "ratio"
    );
    for r in &rows {
        let opt = |v: Option<f64>, p: usize| v.map_or("-".into(), |x| format!("{x:.p$}"));
        println!(
            "  {:>6} {:>10.1} {:>12.2} {:>12} {:>8}",
            r.batch,
            r.ours_ms,
            r.ours_ms_per_sample,
            opt(r.pytorch_ms, 1),
            opt(r.speedup, 2)
        );
    }
    if let Some(path) = &args.json {
        crate::write_atomic(
            path,
            (serde_json::to_string_pretty(&rows)? + "\n").as_bytes(),
        )?;
    }
    Ok(())
}
