//! This machine's limits, for the roofline (docs/performance.md): the peak f32 FMA
//! throughput of its cores (independent FMA chains, enough of them to cover the latency, of
//! the widest vectors the CPU has: AVX-512's 16 lanes where it has them, else AVX2's 8, as the
//! kernels' `multiversion!` twins choose) and its memory bandwidth (a STREAM-style triad over arrays far larger than the
//! caches), on one thread and on every thread. Prints one JSON object.
//!
//! `cargo bench --bench machine_peak` (or `-- --reps N`, default 5: best of N).

mod common;

use std::time::Instant;

/// GFLOP/s of `chains` 8-lane f32 FMA chains, `iters` steps each (2 flops per lane per FMA).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_gflops(iters: usize) -> f64 {
    use std::arch::x86_64::*;
    const CHAINS: usize = 12;
    let mut acc = [_mm256_set1_ps(1.0); CHAINS];
    let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    let t = Instant::now();
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm256_fmadd_ps(*v, a, b);
        }
    }
    let secs = t.elapsed().as_secs_f64();
    // Keep the result alive.
    let mut sum = [0.0f32; 8];
    for v in acc {
        let mut lanes = [0.0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), v);
        for (s, l) in sum.iter_mut().zip(lanes) {
            *s += l;
        }
    }
    std::hint::black_box(sum);
    (iters * CHAINS * 8 * 2) as f64 / secs / 1e9
}

/// GFLOP/s of `chains` 16-lane f32 FMA chains (AVX-512), as [`fma_gflops`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma512_gflops(iters: usize) -> f64 {
    use std::arch::x86_64::*;
    const CHAINS: usize = 12;
    let mut acc = [_mm512_set1_ps(1.0); CHAINS];
    let (a, b) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    let t = Instant::now();
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm512_fmadd_ps(*v, a, b);
        }
    }
    let secs = t.elapsed().as_secs_f64();
    let sum: f32 = acc.iter().map(|v| _mm512_reduce_add_ps(*v)).sum();
    std::hint::black_box(sum);
    (iters * CHAINS * 16 * 2) as f64 / secs / 1e9
}

/// GB/s of a[i] = b[i] + s c[i] over `len` f32 (3 arrays: 2 read, 1 written; the write's
/// read-for-ownership is not counted, as STREAM does not).
fn triad_gbps(a: &mut [f32], b: &[f32], c: &[f32]) -> f64 {
    let t = Instant::now();
    for ((x, y), z) in a.iter_mut().zip(b).zip(c) {
        *x = *y + 3.0 * *z;
    }
    let secs = t.elapsed().as_secs_f64();
    std::hint::black_box(&a[a.len() / 2]);
    (3 * a.len() * 4) as f64 / secs / 1e9
}

fn best<F: Fn() -> f64 + Sync>(threads: usize, reps: usize, f: F) -> f64 {
    (0..reps)
        .map(|_| {
            let per: Vec<f64> = std::thread::scope(|s| {
                let hs: Vec<_> = (0..threads).map(|_| s.spawn(&f)).collect();
                hs.into_iter().map(|h| h.join().unwrap()).collect()
            });
            per.iter().sum::<f64>()
        })
        .fold(0.0, f64::max)
}

fn main() {
    let reps = common::reps(5);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    #[cfg(target_arch = "x86_64")]
    // The level the kernels detect (`Simd::detected`, not capped by CDEQ_SIMD).
    let level = contractive_deq::backend::Simd::detected();
    let width = level.name();
    #[cfg(target_arch = "x86_64")]
    let fma = |t: usize| {
        use contractive_deq::backend::Simd;
        match level {
            Simd::Portable => f64::NAN,
            // SAFETY: the CPU has AVX2 and FMA.
            Simd::Avx2 => best(t, reps, || unsafe { fma_gflops(50_000_000) }),
            // SAFETY: the CPU has AVX-512 and AVX2. (A CPU that splits 512-bit operations in
            // two peaks at the AVX2 rate: the larger of the two is the cores' peak.)
            Simd::Avx512 => {
                best(t, reps, || unsafe { fma_gflops(50_000_000) })
                    .max(best(t, reps, || unsafe { fma512_gflops(25_000_000) }))
            }
        }
    };
    #[cfg(not(target_arch = "x86_64"))]
    let fma = |_t: usize| f64::NAN;
    // 64 MiB an array per thread: far beyond every cache.
    let len = 16 << 20;
    let bw = |t: usize| {
        let mut arrays: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> = (0..t)
            .map(|_| (vec![0.0; len], vec![1.0; len], vec![2.0; len]))
            .collect();
        let mut best_gbps = 0.0f64;
        for _ in 0..reps {
            let total: f64 = std::thread::scope(|s| {
                let hs: Vec<_> = arrays
                    .iter_mut()
                    .map(|(a, b, c)| s.spawn(move || triad_gbps(a, b, c)))
                    .collect();
                hs.into_iter().map(|h| h.join().unwrap()).sum()
            });
            best_gbps = best_gbps.max(total);
        }
        best_gbps
    };
    println!(
        "{{\"threads\": {threads}, \"fma_width\": \"{width}\", \"fma_gflops_one_thread\": {:.1}, \"fma_gflops_all_threads\": {:.1}, \"triad_gbps_one_thread\": {:.2}, \"triad_gbps_all_threads\": {:.2}}}",
        fma(1),
        fma(threads),
        bw(1),
        bw(threads)
    );
}
