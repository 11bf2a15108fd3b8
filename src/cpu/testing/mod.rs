//! Test-only code of the CPU backend (compiled for `cargo test` alone): the fused block's
//! stages as single candle ops and 2x2 max-pooling (`single_ops.rs`, `max_pool.rs`), the
//! units the kernel tests (`kernel_tests.rs`) check against candle's own ops one stage at a
//! time; the model runs the whole trunk as one op.

mod kernel_tests;
mod max_pool;
mod single_ops;

pub use max_pool::*;
pub use single_ops::*;
