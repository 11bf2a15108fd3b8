//! The library behind the `cdeq` command line: configs, data resolution, the training loop,
//! evaluation, certification, benchmarks, checkpoints and plots.

pub mod bench;
pub mod certify;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod evaluate;
pub mod plot;
pub mod predict;
pub mod study;
pub mod train;
