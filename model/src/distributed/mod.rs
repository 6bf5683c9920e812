//! Data-parallel training on any backend: an all-reduce over threads or TCP ([`collective`]),
//! each rank's share of a batch ([`shard`]), the global-batch gradient from every rank's share
//! ([`grads`]), and a check that the replicas start equal ([`weights`]).

pub mod collective;
pub mod grads;
pub mod shard;
pub mod weights;

pub use collective::{Collective, CollectiveError, Single, TcpRank, ThreadRank, threads};
pub use grads::{all_reduce_gradients, all_reduce_mean};
pub use shard::{rows_of, select};
pub use weights::{check_identical, fingerprint};
