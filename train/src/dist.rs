//! The processes of a command: one (a build without the `mpi` feature, or `cdeq` started
//! without `mpirun`), or the ranks of an MPI job (`mpirun -np N cdeq ...`, feature `mpi`).
//! The commands see only their rank, the number of ranks and the few collectives below;
//! Open MPI (through the `mpi` crate) moves the bytes.
//!
//! MPI is initialized once, by [`init`] at the start of `main`, with single-threaded
//! support: only the main thread calls these functions (rayon's workers only compute).

use anyhow::{bail, Result};

#[cfg(feature = "mpi")]
mod world {
    use std::cell::RefCell;

    use mpi::topology::SimpleCommunicator;

    thread_local! {
        /// The universe (its drop finalizes MPI) and its world communicator.
        pub static WORLD: RefCell<Option<(mpi::environment::Universe, SimpleCommunicator)>> =
            const { RefCell::new(None) };
    }
}

/// Starts MPI when the process was launched by `mpirun` (feature `mpi`); a plain start is one
/// process. Call once, first thing in `main`, on the main thread; [`finish`] at the end.
pub fn init() {
    #[cfg(feature = "mpi")]
    {
        // Open MPI's launcher sets these; without them this is a plain one-process run.
        let launched = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_RANK"]
            .iter()
            .any(|v| std::env::var_os(v).is_some());
        if launched {
            if let Some(universe) = mpi::initialize() {
                let world = universe.world();
                world::WORLD.with(|w| *w.borrow_mut() = Some((universe, world)));
            }
        }
    }
}

/// Finalizes MPI (a no-op for one process).
pub fn finish() {
    #[cfg(feature = "mpi")]
    world::WORLD.with(|w| drop(w.borrow_mut().take()));
}

/// This process's rank (0 for one process).
pub fn rank() -> usize {
    #[cfg(feature = "mpi")]
    {
        use mpi::traits::Communicator;
        if let Some(r) = world::WORLD.with(|w| w.borrow().as_ref().map(|(_, c)| c.rank())) {
            return r as usize;
        }
    }
    0
}

/// The number of ranks (1 for one process).
pub fn size() -> usize {
    #[cfg(feature = "mpi")]
    {
        use mpi::traits::Communicator;
        if let Some(s) = world::WORLD.with(|w| w.borrow().as_ref().map(|(_, c)| c.size())) {
            return s as usize;
        }
    }
    1
}

/// Whether this process writes (files, reports): rank 0.
pub fn is_root() -> bool {
    rank() == 0
}

/// The items of `0..n` this rank takes: every `size()`-th from its rank.
pub fn my_share(n: usize) -> impl Iterator<Item = usize> {
    (rank()..n).step_by(size())
}

/// The batches of epoch 0 of `batcher` this rank takes, with their index: all of them, in
/// order and prepared ahead, for one process; every N-th over N ranks.
pub fn my_batches<'a>(
    batcher: &'a contractive_deq_datasets::Batcher,
    device: &'a candle_core::Device,
) -> Box<dyn Iterator<Item = (usize, Result<contractive_deq_datasets::Batch>)> + 'a> {
    if size() == 1 {
        Box::new(
            batcher
                .epoch(0, 0, device)
                .map(|b| b.map_err(anyhow::Error::from))
                .enumerate(),
        )
    } else {
        Box::new(
            my_share(batcher.num_batches())
                .map(move |i| (i, batcher.batch(0, i, device).map_err(anyhow::Error::from))),
        )
    }
}

/// Replaces `values` by their elementwise sum over the ranks (one process: unchanged).
pub fn sum_f64(values: &mut [f64]) {
    all_reduce(values, false)
}

/// Replaces `values` by their elementwise maximum over the ranks (one process: unchanged).
pub fn max_f64(values: &mut [f64]) {
    all_reduce(values, true)
}

/// Replaces `values` by their elementwise sum over the ranks (one process: unchanged): the
/// gradients' one flat buffer a step.
pub fn sum_f32(values: &mut [f32]) {
    all_reduce(values, false)
}

/// The element types the collectives reduce.
#[cfg(feature = "mpi")]
trait Number: Copy + mpi::datatype::Equivalence {}
#[cfg(not(feature = "mpi"))]
trait Number: Copy {}
impl Number for f32 {}
impl Number for f64 {}

fn all_reduce<T: Number>(values: &mut [T], max: bool) {
    if size() == 1 {
        return;
    }
    #[cfg(feature = "mpi")]
    world::WORLD.with(|w| {
        use mpi::collective::{CommunicatorCollectives, SystemOperation};
        if let Some((_, c)) = w.borrow().as_ref() {
            let mine = values.to_vec();
            let op = if max {
                SystemOperation::max()
            } else {
                SystemOperation::sum()
            };
            c.all_reduce_into(&mine[..], values, op);
        }
    });
    #[cfg(not(feature = "mpi"))]
    let _ = (values, max);
}

/// Ends every rank of the job at once with exit code `code` (after an error on some of the
/// ranks, the others would wait for them forever in their next collective).
pub fn abort(code: i32) -> ! {
    #[cfg(feature = "mpi")]
    world::WORLD.with(|w| {
        use mpi::traits::Communicator;
        if let Some((_, c)) = w.borrow().as_ref() {
            c.abort(code);
        }
    });
    std::process::exit(code)
}

/// The ranks of this job as the library's [`contractive_deq::replica::ReplicaSum`]: batch
/// norm's statistics summed over them (synchronized batch norm). Its sums are MPI calls on
/// the calling thread, which the library's batch norm makes from the thread that runs the
/// step (the main thread, as MPI's single-threaded support requires).
#[derive(Debug)]
pub struct Ranks {
    size: usize,
}

impl Ranks {
    /// This job's ranks (see [`size`]).
    pub fn new() -> Self {
        Ranks { size: size() }
    }
}

impl Default for Ranks {
    fn default() -> Self {
        Self::new()
    }
}

impl contractive_deq::replica::ReplicaSum for Ranks {
    fn sum(&self, values: &mut [f64]) {
        // The world lives on the main thread: a sum from another thread would see one
        // process and silently skip the others.
        assert_eq!(
            size(),
            self.size,
            "batch-norm statistics summed off the main thread"
        );
        sum_f64(values)
    }
}

/// Every rank's `bytes`, on rank 0 in rank order (empty elsewhere).
pub fn gather_bytes(bytes: Vec<u8>) -> Result<Vec<Vec<u8>>> {
    if size() == 1 {
        return Ok(vec![bytes]);
    }
    #[cfg(feature = "mpi")]
    {
        use mpi::point_to_point::{Destination, Source};
        use mpi::traits::Communicator;
        return world::WORLD.with(|w| {
            let w = w.borrow();
            let (_, c) = w.as_ref().expect("size() > 1 only with a world");
            if c.rank() == 0 {
                let mut all = vec![bytes];
                for r in 1..c.size() {
                    let (msg, _) = c.process_at_rank(r).receive_vec::<u8>();
                    all.push(msg);
                }
                Ok(all)
            } else {
                c.process_at_rank(0).send(&bytes[..]);
                Ok(Vec::new())
            }
        });
    }
    #[allow(unreachable_code)]
    {
        bail!("several ranks without the mpi feature")
    }
}

/// Rank 0's `bytes` on every rank.
pub fn broadcast_bytes(bytes: Vec<u8>) -> Result<Vec<u8>> {
    if size() == 1 {
        return Ok(bytes);
    }
    #[cfg(feature = "mpi")]
    {
        use mpi::traits::{Communicator, Root};
        return world::WORLD.with(|w| {
            let w = w.borrow();
            let (_, c) = w.as_ref().expect("size() > 1 only with a world");
            let root = c.process_at_rank(0);
            let mut len = bytes.len() as u64;
            root.broadcast_into(&mut len);
            let mut buf = if c.rank() == 0 {
                bytes
            } else {
                vec![0u8; len as usize]
            };
            root.broadcast_into(&mut buf[..]);
            Ok(buf)
        });
    }
    #[allow(unreachable_code)]
    {
        bail!("several ranks without the mpi feature")
    }
}

/// Every rank's `mine`, concatenated in rank order, on every rank (one process: `mine`).
pub fn all_gather<T>(mine: Vec<T>) -> Result<Vec<T>>
where
    T: serde::Serialize + serde::de::DeserializeOwned,
{
    if size() == 1 {
        return Ok(mine);
    }
    #[cfg(feature = "mpi")]
    {
        let bytes = postcard::to_allocvec(&mine)?;
        let parts = gather_bytes(bytes)?;
        let all: Vec<u8> = if is_root() {
            postcard::to_allocvec(&parts)?
        } else {
            Vec::new()
        };
        let parts: Vec<Vec<u8>> = postcard::from_bytes(&broadcast_bytes(all)?)?;
        let mut out = Vec::new();
        for p in parts {
            out.extend(postcard::from_bytes::<Vec<T>>(&p)?);
        }
        return Ok(out);
    }
    #[allow(unreachable_code)]
    {
        bail!("several ranks without the mpi feature")
    }
}

/// A fingerprint of an image set (its pixels, labels and shape, FNV-1a), for
/// [`check_agree`].
pub fn fingerprint(set: &contractive_deq_datasets::ImageSet) -> Vec<u8> {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h = (h ^ *b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    eat(&set.pixels);
    for l in &set.labels {
        eat(&l.to_le_bytes());
    }
    for d in [set.channels, set.height, set.width] {
        eat(&(d as u64).to_le_bytes());
    }
    h.to_le_bytes().to_vec()
}

/// A fingerprint of every variable of `varmap` (names and values in name order, FNV-1a),
/// for [`check_agree`]: ranks that start from different weights would train different
/// models.
pub fn parameters_fingerprint(varmap: &candle_nn::VarMap) -> Result<Vec<u8>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("the variables' lock is poisoned"))?;
    let mut vars: Vec<_> = data.iter().collect();
    vars.sort_by(|a, b| a.0.cmp(b.0));
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h = (h ^ *b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for (name, var) in vars {
        eat(name.as_bytes());
        let values: Vec<f64> = var
            .as_tensor()
            .flatten_all()?
            .to_dtype(candle_core::DType::F64)?
            .to_vec1()?;
        for v in values {
            eat(&v.to_le_bytes());
        }
    }
    Ok(h.to_le_bytes().to_vec())
}

/// Refuses to go on unless every rank holds the same `what` (its bytes: a config, a data
/// set's fingerprint): ranks that disagree would compute different things.
pub fn check_agree(what: &str, bytes: &[u8]) -> Result<()> {
    if size() == 1 {
        return Ok(());
    }
    let root = broadcast_bytes(bytes.to_vec())?;
    let same = root == bytes;
    // Every rank learns whether any disagreed, so that all of them stop together.
    let verdicts = gather_bytes(vec![same as u8])?;
    let all = broadcast_bytes(if is_root() {
        vec![verdicts.iter().all(|v| v == &[1u8]) as u8]
    } else {
        vec![]
    })?;
    if all != [1u8] {
        bail!(
            "the {} ranks disagree on {what}{}: every rank must run the same command on the same files",
            size(),
            if same { "" } else { " (this rank's differs from rank 0's)" }
        );
    }
    Ok(())
}
