//! A H for a CSR matrix A and a row-major dense H [n, m]: each output row is a weighted sum
//! of contiguous rows of H, so rows are independent (split between threads) and every read
//! of H is a whole cache-friendly row, the rows of the next entries prefetched
//! ([`super::graph_step::gather_rows`]). faer's `sparse_dense_matmul` runs one thread and
//! walks H column by column, which strides through a row-major H; `benches/spmm.rs` measures
//! both (see docs/performance.md), and this kernel is the CPU path.

use rayon::prelude::*;

use super::graph_step::{gather_rows, ROWS_PER_TASK};
use super::Elem;

/// out = A h, A given by CSR `row_ptr`, `cols`, `vals`; h and out row-major [n, m].
pub(crate) fn spmm<T: Elem>(
    row_ptr: &[u32],
    cols: &[u32],
    vals: &[T],
    h: &[T],
    m: usize,
) -> Vec<T> {
    let n = row_ptr.len() - 1;
    let mut out = vec![T::ZERO; n * m];
    if m == 0 {
        return out;
    }
    out.par_chunks_mut(ROWS_PER_TASK * m)
        .enumerate()
        .for_each(|(task, block)| {
            gather_rows(row_ptr, cols, vals, h, m, task * ROWS_PER_TASK, block)
        });
    out
}
