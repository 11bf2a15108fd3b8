//! Certificate search time per condition for random W (entries uniform, spectral radius
//! about 0.7) of sizes 8, 16, 32 (or `--n N`), mean over `--reps` matrices (default 5), one
//! thread: `cargo bench --bench search -- [--reps N] [--n N] [--tol T]`.
mod common;
use contractive_deq::search::{search_conditions, Condition, SearchConfig};
use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn main() {
    let reps = common::reps(5);
    let sizes: Vec<usize> = match common::value("--n") {
        Some(n) => vec![n],
        None => vec![8, 16, 32],
    };
    let conditions = Condition::all();
    let mut cfg = SearchConfig::default();
    if let Some(tol) = common::value("--tol") {
        cfg.tol = tol;
    }
    println!("n    condition      seconds (mean)  Newton steps (mean)  certified");
    for n in sizes {
        let mut secs = vec![0.0; conditions.len()];
        let mut steps = vec![0usize; conditions.len()];
        let mut certified = vec![0usize; conditions.len()];
        for rep in 0..reps {
            let mut rng = ChaCha8Rng::seed_from_u64(rep as u64);
            let s = 0.7 * 3f64.sqrt() / (n as f64).sqrt();
            let w = Mat::<f64>::from_fn(n, n, |_, _| s * (2.0 * rng.random::<f64>() - 1.0));
            let rs = search_conditions(w.as_ref(), &conditions, &cfg).expect("search");
            for (k, r) in rs.iter().enumerate() {
                secs[k] += r.seconds / reps as f64;
                steps[k] += r.newton_steps;
                certified[k] += r.certified.is_some() as usize;
            }
        }
        for (k, c) in conditions.iter().enumerate() {
            println!(
                "{n:<4} {:<14} {:>14.4}  {:>19}  {}/{reps}",
                c.name(),
                secs[k],
                steps[k] / reps,
                certified[k]
            );
        }
    }
}
