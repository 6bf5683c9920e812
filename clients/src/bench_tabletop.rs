//! `wmunit bench tabletop`: frames per second of the tabletop benchmark's simulator and renderer
//! on one core, and of writing a whole dataset on all cores.

use std::time::Instant;

use clap::Args;
use wmunit_data::lerobot::Version;
use wmunit_data::tabletop::{
    Config, GenRequest, Kind, Split, agent_for, record, simulate, write_dataset,
};

#[derive(Args)]
pub struct TabletopArgs {
    /// Episodes per measurement.
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    /// Frame size HEIGHTxWIDTH.
    #[arg(long, default_value = "64x64")]
    size: String,
    /// Also time writing a dataset of this many episodes (H.264 video + parquet); 0 skips it.
    #[arg(long, default_value_t = 50)]
    write_episodes: usize,
}

pub fn run(args: TabletopArgs) -> anyhow::Result<()> {
    let config = Config::default()
        .with_size(&args.size)
        .map_err(anyhow::Error::msg)?;
    println!(
        "tabletop {}x{}, {} episodes per row, one thread",
        config.height, config.width, args.episodes
    );
    for kind in [Kind::Human, Kind::Humanoid] {
        let t = Instant::now();
        let trajectories: Vec<_> = (0..args.episodes)
            .map(|i| simulate(0, Split::Train, i, &config))
            .collect();
        let sim_s = t.elapsed().as_secs_f64();
        let frames: usize = trajectories.iter().map(|t| t.effectors.len()).sum();
        let t = Instant::now();
        let mut checksum = 0u64;
        for (i, tr) in trajectories.into_iter().enumerate() {
            let ep = record(tr, &agent_for(kind, 0, Split::Train, i, &config), &config);
            checksum = checksum.wrapping_add(u64::from(ep.frames[ep.frames.len() / 2].as_raw()[0]));
        }
        let render_s = t.elapsed().as_secs_f64();
        std::hint::black_box(checksum);
        println!(
            "  {:8}  simulate {:>9.0} frames/s   render {:>8.0} frames/s   both {:>8.0} frames/s   ({frames} frames)",
            kind.name(),
            frames as f64 / sim_s,
            frames as f64 / render_s,
            frames as f64 / (sim_s + render_s),
        );
    }
    if args.write_episodes > 0 {
        let dir = tempfile::tempdir()?;
        let request = GenRequest {
            out: dir.path().join("bench"),
            kind: Kind::Humanoid,
            split: Split::Train,
            episodes: args.write_episodes,
            seed: 0,
            config,
            version: Version::V2_1,
        };
        let report = write_dataset(&request, |_| {})?;
        println!(
            "  dataset write ({} rayon threads, H.264 + parquet): {:.0} frames/s ({} frames in {:.2} s)",
            rayon::current_num_threads(),
            report.frames as f64 / report.seconds,
            report.frames,
            report.seconds
        );
    }
    Ok(())
}
