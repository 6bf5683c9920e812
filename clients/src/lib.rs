//! The `wmunit` command-line client. Each subcommand lives in its own module; `main_with_args`
//! parses and dispatches, so tests can run the real commands in-process.

mod alignment;
mod autoencoder;
mod autoencoder_eval;
mod bench;
mod bench_autoencoder;
mod bench_rollout;
mod bench_serve;
mod bench_tabletop;
mod bench_tokenizer;
mod connect;
mod controllability;
mod data;
mod demo;
mod device;
mod effector_position;
mod eval;
mod eval_server;
mod generator;
mod interact;
mod latent_store;
mod linear_probe;
mod object_position;
mod policy;
mod policy_eval;
mod ranks;
mod remote;
mod rollout;
mod serve;
mod tabletop_truth;
mod target;
mod tokenizer;
mod tokenizer_report;
mod train;
mod train_autoencoder;
mod train_wm;

use clap::{Parser, Subcommand};
use std::ffi::OsString;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "wmunit",
    version,
    about = "WM-UniT: world model, tokenizer and metrics"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Log lines on stderr: `text` for people, `json` (one object per line, with the span
    /// fields such as the rollout id) for log collectors.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

// Parsed once per process: the size of the largest variant's arguments does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Score predicted videos against reference videos (PSNR, SSIM, LPIPS, FVD, flow EPE).
    Eval(eval::EvalArgs),
    /// The video autoencoder: reconstruct a video, score reconstructions of held-out episodes.
    #[command(subcommand)]
    Autoencoder(autoencoder::AutoencoderCommand),
    /// Datasets: generate the tabletop benchmark, inspect LeRobot datasets.
    #[command(subcommand)]
    Data(data::DataCommand),
    /// The UniT tokenizer: encode actions into features and codes.
    #[command(subcommand)]
    Tokenizer(tokenizer::TokenizerCommand),
    /// Training: the UniT tokenizer.
    #[command(subcommand)]
    Train(train::TrainCommand),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Run the shipped world model on held-out episodes and write side-by-side videos.
    Demo(demo::DemoArgs),
    /// Serve the world model over gRPC (wmunit.v1.WorldModel, health, reflection).
    Serve(serve::ServeArgs),
    /// One rollout through a running server, written as a video.
    Rollout(rollout::RolloutArgs),
    /// Run a policy closed-loop against a running server (an Interact session) from a held-out
    /// episode's first frame, written as a video.
    Interact(interact::InteractArgs),
}

/// Runs the CLI with the given arguments (the first is the program name).
pub fn main_with_args<I, T>(args: I) -> ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let cli = match Cli::try_parse_from(args) {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() {
                ExitCode::from(2)
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    init_logging(cli.log_format);
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Eval(args) => eval::run(args),
        Command::Autoencoder(cmd) => autoencoder::run(cmd),
        Command::Data(cmd) => data::run(cmd),
        Command::Tokenizer(cmd) => tokenizer::run(cmd),
        Command::Train(cmd) => train::run(cmd),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Demo(args) => demo::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Rollout(args) => rollout::run(args),
        Command::Interact(args) => interact::run(args),
    }
}

/// Checks `args` (with the program name first) against the CLI without running anything: the
/// error clap would print, if any. For tests of the command lines in `deploy/`.
pub fn check_args<I, T>(args: I) -> Result<(), String>
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    match Cli::try_parse_from(args) {
        Ok(_) => Ok(()),
        // `--help` and `--version` are valid lines that print instead of running.
        Err(e) if !e.use_stderr() => Ok(()),
        Err(e) => Err(e.to_string()),
    }
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("WMUNIT_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    // A second call in one process (tests run commands in-process) keeps the first subscriber.
    let _ = match format {
        LogFormat::Text => builder.try_init(),
        LogFormat::Json => builder
            .json()
            .with_current_span(true)
            .with_span_list(false)
            .try_init(),
    };
}

pub(crate) use wmunit_train::write_atomic;
