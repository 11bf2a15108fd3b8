//! The library behind the `cdeq` command line: configs, data resolution, the training loop,
//! evaluation, certification, benchmarks, checkpoints and plots.

// `!(x > 0.0)` is deliberate: it also refuses NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod bench;
pub mod certify;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod dist;
pub mod evaluate;
pub mod graph;
pub mod kind;
pub mod plot;
pub mod predict;
pub mod run;
pub mod search;
pub mod step;
pub mod study;
pub mod train;
pub mod verify;
