//! `wmunit interact`: runs a policy closed-loop against a running server, through one Interact
//! session — the policy sees each generated chunk's last frame before it picks the next chunk —
//! from the first frame of a held-out tabletop episode, and writes the video.
//!
//! ```sh
//! wmunit interact --server http://127.0.0.1:50051 --data data/test_humanoid --episode 0 \
//!     --policy scripted --chunks 4 --out interact.gif [--report interact.json]
//! ```

use std::path::PathBuf;

use anyhow::bail;
use clap::Args;
use serde::Serialize;
use wmunit_video::Frame;

use crate::policy::Policy;
use crate::policy_eval::{judge, load_starts};
use crate::remote::{Observation, Remote, RolloutInput};

#[derive(Args)]
pub struct InteractArgs {
    /// The server (e.g. http://127.0.0.1:50051).
    #[arg(long)]
    server: String,
    /// TLS and token for secured servers.
    #[command(flatten)]
    pub connect: crate::connect::ConnectArgs,
    /// A tabletop benchmark dataset (`wmunit data gen`): the episode's scene, body and first frame.
    #[arg(long)]
    data: PathBuf,
    /// The episode (by its place in the dataset).
    #[arg(long, default_value_t = 0)]
    episode: usize,
    /// The policy: scripted, noisy, biased or lazy.
    #[arg(long, default_value = "scripted")]
    policy: String,
    /// Chunks to run.
    #[arg(long, default_value_t = 4)]
    chunks: usize,
    /// Sampler steps (default: the checkpoint's).
    #[arg(long)]
    steps: Option<u32>,
    /// Guidance weight (default: the checkpoint's).
    #[arg(long)]
    guidance: Option<f32>,
    /// Seed of the policy and of the rollout's noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The video: `.gif`, `.mp4`, `.png` (one strip) or a folder of PNG frames; the observation
    /// comes first.
    #[arg(long)]
    out: PathBuf,
    /// Also write what happened per chunk (actions, timing) and the judged outcome as JSON.
    #[arg(long)]
    report: Option<PathBuf>,
}

#[derive(Serialize)]
struct ChunkRecord {
    index: usize,
    /// `[horizon, action_dim]` raw actions the policy chose after seeing the previous frame.
    actions: Vec<f32>,
    /// Milliseconds from sending the chunk to its frames arriving, as the policy waited.
    round_trip_ms: f64,
    /// The server's own account (from its receiving the chunk to sending the frames).
    server_ms: f64,
    compute_ms: f64,
    batch_size: u32,
}

#[derive(Serialize)]
struct InteractReport {
    server: String,
    dataset: String,
    episode: usize,
    policy: String,
    task: String,
    chunks: Vec<ChunkRecord>,
    /// The task object found in the last frame, and the task's rule on where it was found.
    object_found: bool,
    success: bool,
}

pub fn run(args: InteractArgs) -> anyhow::Result<()> {
    if args.chunks == 0 {
        bail!("--chunks must be positive");
    }
    crate::policy::variant(&args.policy)?;
    let starts = load_starts(&args.data, args.episode + 1)?;
    let start = &starts[args.episode];
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let mut remote = Remote::connect(&args.server, &args.connect.resolve()?).await?;
        let info = remote.info.clone();
        let (w, h) = start.frame.dimensions();
        if (w, h) != (info.width, info.height) {
            bail!(
                "{}: frames are {w}x{h}, the server's model generates {}x{}",
                args.data.display(),
                info.width,
                info.height
            );
        }
        let embodiment = start.kind.embodiment();
        let open = remote.session_open(&RolloutInput {
            observation: Observation::Frame(start.frame.clone()),
            embodiment: embodiment.into(),
            state: start.state.clone(),
            actions: Vec::new(),
            chunks: 0,
            steps: args.steps,
            guidance: args.guidance,
            // As `wmunit eval policy` seeds this episode's session, so both show the same.
            seed: args.seed.wrapping_add(start.index as u64),
            raw_frames: true,
            scene: None,
        })?;
        let mut session = remote.interact(open).await?;
        let mut policy = start.policy(&args.policy, args.seed)?;
        let horizon = info.horizon as usize;
        let dim = start.kind.dim();
        let mut video: Vec<Frame> = vec![start.frame.clone()];
        let mut state = start.state.clone();
        let mut records = Vec::with_capacity(args.chunks);
        eprintln!(
            "{} on episode {} ({}): {}",
            policy.name(),
            start.index,
            embodiment,
            start.scene.describe()
        );
        for k in 0..args.chunks {
            let seen = video.last().cloned().unwrap_or_default();
            let actions = policy.act(&seen, &state, horizon);
            let t = std::time::Instant::now();
            let chunk = session.chunk(&actions, None).await?;
            let round_trip_ms = t.elapsed().as_secs_f64() * 1e3;
            eprintln!(
                "chunk {k}: {} frames in {round_trip_ms:.0} ms (server {:.0} ms, compute {:.0} ms, batch of {})",
                chunk.frames.len(),
                chunk.timing.since_request_ms,
                chunk.timing.compute_ms,
                chunk.timing.batch_size
            );
            state = actions[actions.len() - dim..].to_vec();
            records.push(ChunkRecord {
                index: k,
                actions,
                round_trip_ms,
                server_ms: chunk.timing.since_request_ms,
                compute_ms: chunk.timing.compute_ms,
                batch_size: chunk.timing.batch_size,
            });
            video.extend(chunk.frames);
        }
        session.close().await?;
        let last = video.last().cloned().unwrap_or_default();
        let (object_found, success) = judge(start, &start.frame, &last, &state);
        eprintln!(
            "task {}: object {} in the last frame",
            if success { "done" } else { "not done" },
            if object_found { "found" } else { "not found" }
        );
        crate::rollout::write_frames(&args.out, video, info.fps)?;
        eprintln!("wrote {}", args.out.display());
        if let Some(path) = &args.report {
            let report = InteractReport {
                server: args.server.clone(),
                dataset: args.data.display().to_string(),
                episode: start.index,
                policy: args.policy.clone(),
                task: start.scene.describe(),
                chunks: records,
                object_found,
                success,
            };
            crate::write_atomic(path, (serde_json::to_string_pretty(&report)? + "\n").as_bytes())?;
        }
        Ok(())
    })
}
