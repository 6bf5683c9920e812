//! The data-parallel flags of the trainers (`--world-size`, `--rank`, `--master`) and joining the
//! group they describe (see deploy/README.md, "Data-parallel training").

use std::time::Duration;

use anyhow::{Context, bail};
use clap::Args;
use wmunit_model::distributed::{Collective, Single, TcpRank};

#[derive(Args, Debug, Clone)]
pub struct RankArgs {
    /// Data-parallel training: how many ranks (processes, typically one per machine) run this
    /// same command, each with its own --rank; --batch is the global batch, split across them.
    /// With --master and no --world-size: $WMUNIT_WORLD_SIZE, $SLURM_NTASKS or $WORLD_SIZE.
    #[arg(long)]
    world_size: Option<usize>,
    /// This process's rank, 0 to --world-size − 1. Rank 0 listens on --master's port, saves the
    /// checkpoints, evaluates and logs; the others only compute. With --master and no --rank:
    /// $WMUNIT_RANK, $SLURM_PROCID or $RANK.
    #[arg(long)]
    rank: Option<usize>,
    /// `host:port` of rank 0, where the other ranks connect (rank 0 listens on the port).
    #[arg(long)]
    master: Option<String>,
    /// Seconds to wait for every rank to join, and for any rank's part of a step after that (a
    /// rank silent for longer is taken as lost and the others stop): above rank 0's longest
    /// pause (its periodic evaluation and checkpoint).
    #[arg(long, default_value_t = 1800.0)]
    join_timeout_s: f64,
}

/// A number from the first of `names` that is set.
fn from_env(names: &[&str]) -> anyhow::Result<Option<usize>> {
    for n in names {
        if let Ok(v) = std::env::var(n) {
            return Ok(Some(
                v.trim()
                    .parse()
                    .with_context(|| format!("${n} = `{v}`: expected a number"))?,
            ));
        }
    }
    Ok(None)
}

impl RankArgs {
    /// [`RankArgs::join`], then a check that every rank's `replica` holds the same weights.
    pub fn join_replicas<M: burn::module::Module>(
        &self,
        batch: usize,
        agreed: &str,
        replica: &M,
    ) -> anyhow::Result<Box<dyn Collective>> {
        let group = self.join(batch, agreed)?;
        wmunit_model::distributed::check_identical(replica, &*group).map_err(anyhow::Error::msg)?;
        Ok(group)
    }

    /// The group of this run: alone without --master, else over TCP, refusing ranks whose
    /// `agreed` description (model, batch, seed, schedule, data) differs from rank 0's.
    pub fn join(&self, batch: usize, agreed: &str) -> anyhow::Result<Box<dyn Collective>> {
        let Some(master) = &self.master else {
            match (self.world_size, self.rank) {
                (None | Some(1), None | Some(0)) => return Ok(Box::new(Single)),
                (Some(w), _) if w > 1 => {
                    bail!("--world-size {w} needs --master host:port (where rank 0 listens)")
                }
                (_, r) => bail!(
                    "--rank {} without --master and --world-size",
                    r.unwrap_or(0)
                ),
            }
        };
        // Launchers set these per process (srun, torchrun-like tools); the flags come first.
        let world = match self.world_size {
            Some(w) => w,
            None => from_env(&["WMUNIT_WORLD_SIZE", "SLURM_NTASKS", "WORLD_SIZE"])?
                .context("--master without --world-size (or $WMUNIT_WORLD_SIZE, $SLURM_NTASKS)")?,
        };
        let rank = match self.rank {
            Some(r) => r,
            None => from_env(&["WMUNIT_RANK", "SLURM_PROCID", "RANK"])?
                .context("--master without --rank (or $WMUNIT_RANK, $SLURM_PROCID)")?,
        };
        if world == 0 || rank >= world {
            bail!("--rank {rank} of --world-size {world}: expected 0 <= rank < world size");
        }
        if batch < world {
            bail!(
                "--batch {batch} is the global batch: it must give each of the {world} ranks a sample"
            );
        }
        if !(self.join_timeout_s.is_finite() && self.join_timeout_s > 0.0) {
            bail!("--join-timeout-s must be a positive number of seconds");
        }
        let hash = agreed.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
        });
        eprintln!("rank {rank} of {world}: joining through {master}");
        let joined = TcpRank::join(
            world,
            rank,
            master,
            hash,
            Duration::from_secs_f64(self.join_timeout_s),
        )
        .map_err(anyhow::Error::msg)?;
        eprintln!("rank {rank} of {world}: every rank joined");
        Ok(Box::new(joined))
    }
}
