//! Data-parallel training on any backend: an all-reduce over threads or TCP ([`collective`]) and
//! the global-batch gradient from every rank's share ([`grads`]).

pub mod collective;
pub mod grads;

pub use collective::{Collective, CollectiveError, Single, TcpRank, ThreadRank, threads};
pub use grads::{all_reduce_gradients, all_reduce_mean};
