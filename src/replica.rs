//! Data-parallel training's one hook into the library: the processes (replicas) that share a
//! batch, each holding a contiguous shard of its rows, sum a few per-channel statistics so
//! that batch norm normalizes with the whole batch's mean and variance (synchronized batch
//! norm). The library knows nothing of the transport: the caller (`cdeq train` over MPI)
//! supplies the sum.
//!
//! # What is summed, and why the result is the one-process result
//! A training forward of batch norm needs, per channel, the sums of x and x² over the
//! batch (the mean and the biased variance follow from them and the count); its backward
//! needs the sums of g' and g' x. All are sums over rows, so the whole batch's are the sums
//! of the shards' sums: each replica computes its own shard's (as one process would for
//! those rows), the hook adds them up, and every replica goes on with the same values one
//! process would hold, up to the order of the additions (f64). The per-parameter gradients
//! (of gamma and beta) stay each shard's own: the caller sums every gradient once, after
//! the backward, and summing them here too would count them N times.

/// Sums values over the replicas of a data-parallel job, in place, elementwise: after the
/// call every replica holds the same totals. Every replica must call it the same number of
/// times with the same lengths (a collective).
pub trait ReplicaSum: Send + Sync + std::fmt::Debug {
    /// Replaces `values` by their sum over the replicas.
    fn sum(&self, values: &mut [f64]);
}
