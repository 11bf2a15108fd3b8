//! The thread settings the fast CPU paths are measured with, for any binary that uses the
//! library (the `cdeq` command line applies them first thing).
//!
//! candle and rayon read these variables once, when their thread pools start, so
//! [`configure_threads`] belongs at the top of `main`, before any tensor work.
//!
//! ```
//! contractive_deq::configure_threads();
//! assert!(std::env::var("RAYON_NUM_THREADS").is_ok());
//! ```

/// Sets, unless already set (a value the user chose wins):
/// - `CANDLE_BARRIER_POOL_SPIN_LIMIT=0`: candle's CPU pool spin-waits 25,000 rounds between
///   tasks by default, which on few cores burns the cycles the kernels' rayon pool needs
///   (measured: training 1.4x, evaluation 1.9x faster without the spin on 2 busy cores).
/// - `CANDLE_NUM_THREADS=1`: the heavy work runs in the kernels (rayon); what is left to
///   candle's own pool is small elementwise ops, whose wake-up and barrier cost more than
///   they gain (training 1.15x, evaluation 1.25x faster on one thread). candle's matrix
///   products keep rayon's threads either way.
/// - `RAYON_NUM_THREADS` = the available parallelism: without it candle counts the physical
///   cores by parsing /proc/cpuinfo on every matrix product (3% of a training step).
///
/// Call it before other threads run: it changes the process environment.
pub fn configure_threads() {
    let default = |name: &str, value: &str| {
        if std::env::var_os(name).is_none() {
            std::env::set_var(name, value);
        }
    };
    default("CANDLE_BARRIER_POOL_SPIN_LIMIT", "0");
    default("CANDLE_NUM_THREADS", "1");
    let n = std::thread::available_parallelism().map_or(1, |n| n.get());
    default("RAYON_NUM_THREADS", &n.to_string());
}
