//! `wmunit bench serve`: N concurrent clients for a bounded time against an in-process server on
//! 127.0.0.1 (a tiny random checkpoint unless `--checkpoint` names one), once per `--max-batch`
//! value. Reports time to first chunk (p50/p99), rollout latency, chunks/s and frames/s, the mean
//! batch the scheduler formed, errors, and the process's peak memory (VmHWM); then the batching
//! efficiency (chunks/s at the largest max-batch over the smallest).
//!
//! With `--sessions`, each client is an interactive one instead: it opens an Interact session,
//! sends its chunks one at a time, each only after the previous chunk's frames arrived (as a
//! policy does), closes it and opens the next. Then the report gives the time per chunk as the
//! client sees it (p50/p99) and sessions/s.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use serde::Serialize;
use tokio::sync::Mutex;
use wmunit_proto::v1 as pb;
use wmunit_server::{Limits, RunningServer, ServerConfig};
use wmunit_video::Frame;

use crate::connect::Connect;
use crate::remote::{Observation, Remote, RolloutInput};

#[derive(Args)]
pub struct ServeBenchArgs {
    /// Checkpoint to serve (default: a tiny random one written to a temporary folder).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Concurrent clients (each its own connection, one rollout at a time, back to back).
    #[arg(long, default_value_t = 8)]
    clients: usize,
    /// Seconds each configuration is loaded (clients start no rollout after that).
    #[arg(long, default_value_t = 10.0)]
    duration_s: f64,
    /// Chunks per rollout (default: the checkpoint's default, at most its limit).
    #[arg(long)]
    chunks: Option<usize>,
    /// Sampler steps per chunk (default: the checkpoint's).
    #[arg(long)]
    steps: Option<u32>,
    /// Comma-separated --max-batch values to compare.
    #[arg(long, default_value = "8,1")]
    max_batch: String,
    /// Interactive clients: each runs Interact sessions of `--chunks` chunks, one chunk per
    /// round trip.
    #[arg(long)]
    sessions: bool,
    /// Ask for raw RGB8 frames instead of PNG.
    #[arg(long)]
    raw_frames: bool,
    /// Also write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize)]
struct Run {
    max_batch: usize,
    clients: usize,
    duration_s: f64,
    rollouts: usize,
    chunks: usize,
    frames: usize,
    errors: usize,
    first_error: Option<String>,
    chunks_per_s: f64,
    frames_per_s: f64,
    ttfc_p50_ms: f64,
    ttfc_p99_ms: f64,
    rollout_p50_ms: f64,
    rollout_p99_ms: f64,
    mean_batch: f64,
    server_step_ms_mean: f64,
    peak_rss_mib: f64,
    /// `--sessions`: sessions run to the end, and the time per chunk as the client saw it (from
    /// sending the chunk to its frames arriving).
    #[serde(skip_serializing_if = "Option::is_none")]
    sessions: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    sessions_per_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    chunk_p50_ms: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    chunk_p99_ms: Option<f64>,
}

#[derive(Debug, Serialize)]
struct Report {
    checkpoint: String,
    model: String,
    chunks_per_rollout: usize,
    steps: Option<u32>,
    runs: Vec<Run>,
    /// chunks/s at the largest max-batch divided by chunks/s at the smallest.
    batching_speedup: Option<f64>,
}

#[derive(Default)]
struct Tally {
    ttfc_ms: Vec<f64>,
    chunk_ms: Vec<f64>,
    rollout_ms: Vec<f64>,
    chunks: usize,
    frames: usize,
    rollouts: usize,
    errors: usize,
    first_error: Option<String>,
}

/// Peak resident memory of this process (VmHWM), in MiB; 0 where /proc is unavailable.
pub fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let i = ((v.len() - 1) as f64 * p).round() as usize;
    v[i.min(v.len() - 1)]
}

fn parse_batches(text: &str) -> anyhow::Result<Vec<usize>> {
    text.split(',')
        .map(|s| {
            let n: usize = s
                .trim()
                .parse()
                .with_context(|| format!("--max-batch `{text}`: `{s}` is not a number"))?;
            if n == 0 {
                bail!("--max-batch values must be at least 1");
            }
            Ok(n)
        })
        .collect()
}

pub fn run(args: ServeBenchArgs) -> anyhow::Result<()> {
    if args.clients == 0 {
        bail!("--clients must be at least 1");
    }
    if !(args.duration_s.is_finite() && args.duration_s > 0.0) {
        bail!("--duration-s must be a positive number of seconds");
    }
    let batches = parse_batches(&args.max_batch)?;
    let tmp = tempfile::tempdir()?;
    let checkpoint = match &args.checkpoint {
        Some(c) => c.clone(),
        None => {
            let dir = tmp.path().join("tiny");
            wmunit_model::wm::tiny::write_tiny_checkpoint(
                &dir,
                wmunit_model::wm::CondMode::Unit,
                0,
            )?;
            dir
        }
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let mut runs = Vec::new();
    let mut model_desc = String::new();
    let mut chunks_per_rollout = 0;
    for &max_batch in &batches {
        let model = crate::serve::load_model(&checkpoint, "cpu")?;
        let i = model.info();
        model_desc = format!(
            "{}x{}, horizon {}, mode {}, {} sampler steps by default",
            i.width, i.height, i.horizon, i.cond_mode, i.default_steps
        );
        let chunks = args
            .chunks
            .unwrap_or(i.default_chunks)
            .clamp(1, i.max_chunks);
        chunks_per_rollout = chunks;
        eprintln!(
            "max-batch {max_batch}: {} clients for {:.0} s, {chunks} chunks per rollout...",
            args.clients, args.duration_s
        );
        let config = ServerConfig {
            max_batch,
            max_queue: args.clients.max(32),
            max_sessions: args.clients.max(16),
            limits: Limits::default(),
            shutdown_grace: Duration::from_secs(5),
            ..ServerConfig::default()
        };
        let run = rt.block_on(load(model, config, &args, chunks))?;
        match (run.chunk_p50_ms, run.chunk_p99_ms) {
            (Some(p50), Some(p99)) => eprintln!(
                "  {:.2} chunks/s, {:.2} sessions/s, chunk p50 {p50:.0} ms p99 {p99:.0} ms, mean batch {:.2}, {} errors",
                run.chunks_per_s,
                run.sessions_per_s.unwrap_or(0.0),
                run.mean_batch,
                run.errors
            ),
            _ => eprintln!(
                "  {:.2} chunks/s, ttfc p50 {:.0} ms p99 {:.0} ms, mean batch {:.2}, {} errors",
                run.chunks_per_s, run.ttfc_p50_ms, run.ttfc_p99_ms, run.mean_batch, run.errors
            ),
        }
        runs.push(run);
    }
    let speedup = {
        let max = runs.iter().max_by_key(|r| r.max_batch);
        let min = runs.iter().min_by_key(|r| r.max_batch);
        match (max, min) {
            (Some(a), Some(b)) if a.max_batch != b.max_batch && b.chunks_per_s > 0.0 => {
                Some(a.chunks_per_s / b.chunks_per_s)
            }
            _ => None,
        }
    };
    println!(
        "{:>9} {:>7} {:>8} {:>9} {:>9} {:>10} {:>10} {:>11} {:>10} {:>6} {:>9}",
        "max_batch",
        "clients",
        "rollouts",
        "chunks/s",
        "frames/s",
        "ttfc_p50",
        "ttfc_p99",
        "rollout_p50",
        "mean_batch",
        "errors",
        "peak_MiB"
    );
    if args.sessions {
        println!(
            "sessions mode: rollouts = sessions, ttfc = the first chunk's round trip; per chunk:"
        );
        for r in &runs {
            println!(
                "max_batch {:>2}: {} sessions ({:.2}/s), chunk p50 {:.0} ms p99 {:.0} ms",
                r.max_batch,
                r.sessions.unwrap_or(0),
                r.sessions_per_s.unwrap_or(0.0),
                r.chunk_p50_ms.unwrap_or(f64::NAN),
                r.chunk_p99_ms.unwrap_or(f64::NAN)
            );
        }
    }
    for r in &runs {
        println!(
            "{:>9} {:>7} {:>8} {:>9.2} {:>9.1} {:>8.0}ms {:>8.0}ms {:>9.0}ms {:>10.2} {:>6} {:>9.0}",
            r.max_batch,
            r.clients,
            r.rollouts,
            r.chunks_per_s,
            r.frames_per_s,
            r.ttfc_p50_ms,
            r.ttfc_p99_ms,
            r.rollout_p50_ms,
            r.mean_batch,
            r.errors,
            r.peak_rss_mib
        );
    }
    if let Some(s) = speedup {
        println!("batching: {s:.2}x the chunks/s of the smallest max-batch");
    }
    for r in runs.iter().filter(|r| r.errors > 0) {
        eprintln!(
            "max-batch {}: {} errors, first: {}",
            r.max_batch,
            r.errors,
            r.first_error.as_deref().unwrap_or("?")
        );
    }
    if let Some(path) = &args.json {
        let report = Report {
            checkpoint: args
                .checkpoint
                .as_ref()
                .map_or("tiny random (unit mode)".into(), |c| {
                    c.display().to_string()
                }),
            model: model_desc,
            chunks_per_rollout,
            steps: args.steps,
            runs,
            batching_speedup: speedup,
        };
        crate::write_atomic(path, serde_json::to_string_pretty(&report)?.as_bytes())?;
    }
    Ok(())
}

async fn load(
    model: wmunit_model::wm::WorldModel,
    config: ServerConfig,
    args: &ServeBenchArgs,
    chunks: usize,
) -> anyhow::Result<Run> {
    let max_batch = config.max_batch;
    let server = RunningServer::start(model, config, "127.0.0.1:0".parse()?).await?;
    let url = server.url();
    let probe = Remote::connect(&url, &Connect::plain()).await?;
    let info = probe.info.clone();
    let e = info
        .embodiments
        .first()
        .context("the model serves no embodiment")?
        .clone();
    let horizon = info.horizon as usize;
    let tally = Arc::new(Mutex::new(Tally::default()));
    let duration = Duration::from_secs_f64(args.duration_s);
    let started = Instant::now();
    let mut tasks = Vec::new();
    for c in 0..args.clients {
        let url = url.clone();
        let tally = tally.clone();
        let e = e.clone();
        let steps = args.steps;
        let raw_frames = args.raw_frames;
        let sessions = args.sessions;
        let (w, h) = (info.width, info.height);
        tasks.push(tokio::spawn(async move {
            let mut remote = match Remote::connect(&url, &Connect::plain()).await {
                Ok(r) => r,
                Err(err) => {
                    let mut t = tally.lock().await;
                    t.errors += 1;
                    t.first_error.get_or_insert(format!("{err:#}"));
                    return;
                }
            };
            let mut k = 0u64;
            while started.elapsed() < duration {
                let seed = (c as u64) << 32 | k;
                k += 1;
                let shade = (seed % 200) as u8;
                let input = RolloutInput {
                    observation: Observation::Frame(Frame::from_fn(w, h, |x, y| {
                        image::Rgb([shade, (x * 7) as u8, (y * 5) as u8])
                    })),
                    embodiment: e.name.clone(),
                    state: vec![0.0; e.state_dim as usize],
                    actions: (0..chunks * horizon * e.action_dim as usize)
                        .map(|i| ((i as f32 + seed as f32) * 0.37).sin() * 0.1)
                        .collect(),
                    chunks,
                    steps,
                    guidance: None,
                    seed,
                    raw_frames,
                    scene: None,
                };
                let t0 = Instant::now();
                if sessions {
                    let result = session(&mut remote, &input).await;
                    let mut t = tally.lock().await;
                    match result {
                        Ok((frames, per_chunk)) => {
                            t.rollouts += 1;
                            t.chunks += per_chunk.len();
                            t.frames += frames;
                            t.rollout_ms.push(t0.elapsed().as_secs_f64() * 1e3);
                            t.ttfc_ms.extend(per_chunk.first().copied());
                            t.chunk_ms.extend(per_chunk);
                        }
                        Err(err) => {
                            t.errors += 1;
                            t.first_error.get_or_insert(format!("{err:#}"));
                        }
                    }
                    continue;
                }
                let mut ttfc = None;
                let result = match remote.request(&input) {
                    Ok(req) => {
                        remote
                            .rollout(req, |_| {
                                ttfc.get_or_insert_with(|| t0.elapsed().as_secs_f64() * 1e3);
                            })
                            .await
                    }
                    Err(e) => Err(e),
                };
                let mut t = tally.lock().await;
                match result {
                    Ok(frames) => {
                        t.rollouts += 1;
                        t.chunks += chunks;
                        t.frames += frames.len();
                        t.rollout_ms.push(t0.elapsed().as_secs_f64() * 1e3);
                        if let Some(ms) = ttfc {
                            t.ttfc_ms.push(ms);
                        }
                    }
                    Err(err) => {
                        t.errors += 1;
                        t.first_error.get_or_insert(format!("{err:#}"));
                    }
                }
            }
        }));
    }
    for t in tasks {
        let _ = t.await;
    }
    let elapsed = started.elapsed().as_secs_f64();
    let metrics: pb::ServerMetrics = probe
        .client
        .clone()
        .get_metrics(pb::GetMetricsRequest {})
        .await
        .map_err(|s| anyhow::anyhow!("GetMetrics: {}", crate::remote::describe(&s)))?
        .into_inner();
    server.shutdown().await?;
    let mut t = Arc::try_unwrap(tally)
        .map_err(|_| anyhow::anyhow!("client tasks still hold the tally"))?
        .into_inner();
    let mean = |h: Option<&pb::Histogram>| {
        h.filter(|h| h.count > 0)
            .map_or(f64::NAN, |h| h.sum / h.count as f64)
    };
    Ok(Run {
        max_batch,
        clients: args.clients,
        duration_s: elapsed,
        rollouts: t.rollouts,
        chunks: t.chunks,
        frames: t.frames,
        errors: t.errors,
        first_error: t.first_error.take(),
        chunks_per_s: t.chunks as f64 / elapsed,
        frames_per_s: t.frames as f64 / elapsed,
        ttfc_p50_ms: percentile(&mut t.ttfc_ms, 0.5),
        ttfc_p99_ms: percentile(&mut t.ttfc_ms, 0.99),
        rollout_p50_ms: percentile(&mut t.rollout_ms, 0.5),
        rollout_p99_ms: percentile(&mut t.rollout_ms, 0.99),
        mean_batch: mean(metrics.batch_size.as_ref()),
        server_step_ms_mean: mean(metrics.step_ms.as_ref()),
        peak_rss_mib: peak_rss_mib(),
        sessions: args.sessions.then_some(t.rollouts),
        sessions_per_s: args.sessions.then_some(t.rollouts as f64 / elapsed),
        chunk_p50_ms: args.sessions.then(|| percentile(&mut t.chunk_ms, 0.5)),
        chunk_p99_ms: args.sessions.then(|| percentile(&mut t.chunk_ms, 0.99)),
    })
}

/// One Interact session of `input`'s chunks, one chunk per round trip: the frames received and
/// each chunk's round trip in milliseconds.
async fn session(remote: &mut Remote, input: &RolloutInput) -> anyhow::Result<(usize, Vec<f64>)> {
    let open = remote.session_open(input)?;
    let mut s = remote.interact(open).await?;
    let per = input.actions.len() / input.chunks.max(1);
    let mut frames = 0;
    let mut ms = Vec::with_capacity(input.chunks);
    for chunk in input.actions.chunks_exact(per.max(1)) {
        let t = Instant::now();
        frames += s.chunk(chunk, None).await?.frames.len();
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    s.close().await?;
    Ok((frames, ms))
}
