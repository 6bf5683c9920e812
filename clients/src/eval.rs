//! `wmunit eval`: the batch evaluation job, `wmunit eval merge` for sharded runs and
//! `wmunit eval compare` for paired comparisons of two reports.

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::path::PathBuf;
use wmunit_metrics::eval::{self, EvalConfig, EvalReport, Metric};

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct EvalArgs {
    #[command(subcommand)]
    sub: Option<EvalSub>,
    /// Folder of predicted videos (files or folders of frames).
    #[arg(long)]
    pred: Option<PathBuf>,
    /// Folder of reference videos, paired with the predictions by relative path.
    #[arg(long = "ref")]
    reference: Option<PathBuf>,
    /// Comma-separated metrics.
    #[arg(long, default_value = "psnr,ssim,lpips,fvd,epe")]
    metrics: String,
    /// Frames to drop from the start of every video (e.g. 1 for the conditioning frame).
    #[arg(long, default_value_t = 0)]
    skip_first: usize,
    /// Report file (JSON); printed to stdout when absent.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Per-video CSV.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Score only shard i of n (`i/n`, 0-based); the report carries FVD statistics for `merge`.
    #[arg(long)]
    shard: Option<String>,
    #[command(flatten)]
    server: crate::eval_server::ServerEvalArgs,
}

#[derive(Subcommand)]
enum EvalSub {
    /// Does the world model follow its actions? ΔPSNR own − swapped, swap vs seed distance,
    /// effector tracking, objects found and (in-process) the action loss gap, per embodiment.
    Controllability(crate::controllability::ControllabilityArgs),
    /// Run policies closed-loop in the world model and in the simulator from held-out first
    /// frames: success rates, and whether the world model ranks policies as the simulator does.
    Policy(crate::policy_eval::PolicyEvalArgs),
    /// Combine shard reports into the report of one unsharded run.
    Merge {
        /// Shard reports written by `wmunit eval --shard i/n --out PART`.
        #[arg(required = true)]
        parts: Vec<PathBuf>,
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        csv: Option<PathBuf>,
    },
    /// Paired comparison of two reports of the same videos: per metric, the mean per-video
    /// difference A − B with its 95% CI and the videos A wins.
    Compare {
        a: PathBuf,
        b: PathBuf,
        /// Also write the comparison as JSON.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn read_report(path: &PathBuf) -> anyhow::Result<EvalReport> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str::<EvalReport>(&text)
        .with_context(|| format!("{}: not a report of `wmunit eval`", path.display()))
}

fn compare(a: &PathBuf, b: &PathBuf, out: Option<&PathBuf>) -> anyhow::Result<()> {
    let rows = wmunit_metrics::compare::compare(&read_report(a)?, &read_report(b)?);
    if rows.is_empty() {
        bail!(
            "{} and {} share no scored video (rows are paired by video name)",
            a.display(),
            b.display()
        );
    }
    println!("A = {}\nB = {}", a.display(), b.display());
    println!(
        "  {:<18} {:>6} {:>10} {:>10} {:>18} {:>9}",
        "metric", "videos", "A", "B", "A − B (95% CI)", "A better"
    );
    for r in &rows {
        println!(
            "  {:<18} {:>6} {:>10.4} {:>10.4} {:>9.4} ± {:<6.4} {:>9}",
            r.metric, r.videos, r.mean_a, r.mean_b, r.mean_difference, r.ci95, r.a_better
        );
    }
    if let Some(path) = out {
        crate::write_atomic(
            path,
            (serde_json::to_string_pretty(&rows)? + "\n").as_bytes(),
        )?;
    }
    Ok(())
}

fn parse_shard(text: &str) -> anyhow::Result<(usize, usize)> {
    let (i, n) = text
        .split_once('/')
        .with_context(|| format!("--shard `{text}`: expected i/n, e.g. 0/4"))?;
    let i: usize = i
        .trim()
        .parse()
        .with_context(|| format!("--shard `{text}`: i is not a number"))?;
    let n: usize = n
        .trim()
        .parse()
        .with_context(|| format!("--shard `{text}`: n is not a number"))?;
    if n == 0 || i >= n {
        bail!("--shard `{text}`: expected 0 <= i < n");
    }
    Ok((i, n))
}

fn emit(report: &EvalReport, out: Option<&PathBuf>, csv: Option<&PathBuf>) -> anyhow::Result<()> {
    let json = serde_json::to_string_pretty(report)?;
    // Write the CSV first: the JSON report appears only when everything succeeded.
    if let Some(csv) = csv {
        crate::write_atomic(csv, eval::to_csv(report).as_bytes())?;
    }
    match out {
        Some(path) => crate::write_atomic(path, json.as_bytes())?,
        None => println!("{json}"),
    }
    print_summary(report);
    Ok(())
}

fn print_summary(report: &EvalReport) {
    eprintln!("{} videos", report.videos);
    for (name, a) in &report.aggregates {
        let extra = if a.infinite > 0 {
            format!(" ({} identical, +inf)", a.infinite)
        } else {
            String::new()
        };
        eprintln!(
            "  {name:<18} {:>10.5} ± {:.5} (95% CI, n={}){extra}",
            a.mean, a.ci95, a.count
        );
    }
    if let Some(f) = &report.fvd {
        eprintln!(
            "  {:<18} {:>10.3} (biased cov)   {:.3} (unbiased cov)",
            "fvd", f.biased, f.unbiased
        );
        if let Some(w) = &f.warning {
            eprintln!("  warning: {w}");
        }
    }
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    match args.sub {
        Some(EvalSub::Merge { parts, out, csv }) => {
            let reports = parts
                .iter()
                .map(read_report)
                .collect::<anyhow::Result<Vec<_>>>()?;
            let merged = eval::merge(&reports)?;
            return emit(&merged, out.as_ref(), csv.as_ref());
        }
        Some(EvalSub::Compare { a, b, out }) => return compare(&a, &b, out.as_ref()),
        Some(EvalSub::Controllability(c)) => return crate::controllability::run(c),
        Some(EvalSub::Policy(p)) => return crate::policy_eval::run(p),
        None => {}
    }
    let config = EvalConfig {
        metrics: Metric::parse_list(&args.metrics)?,
        skip_first: args.skip_first,
        shard: args.shard.as_deref().map(parse_shard).transpose()?,
    };
    if args.server.is_set() {
        let report = crate::eval_server::run(&args.server, &config)?;
        return emit(&report, args.out.as_ref(), args.csv.as_ref());
    }
    let (Some(pred), Some(reference)) = (args.pred, args.reference) else {
        bail!(
            "wmunit eval needs --pred DIR and --ref DIR, or --server URL and --data DIR (or the `merge` or `compare` subcommand)"
        );
    };
    let bar = ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr());
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} videos, {elapsed} elapsed, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    let report = eval::run(&pred, &reference, &config, &progress)?;
    bar.finish_and_clear();
    emit(&report, args.out.as_ref(), args.csv.as_ref())
}
