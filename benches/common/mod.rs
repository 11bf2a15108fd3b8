//! Flags of the timing programs: `cargo bench --bench NAME -- [--reps N] [FLAG...]`.
#![allow(dead_code)]

/// The value of `--reps N` (default `default`).
pub fn reps(default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == "--reps")
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().expect("--reps takes a positive integer"))
        .unwrap_or(default)
}

/// Whether `flag` was passed.
pub fn flag(flag: &str) -> bool {
    std::env::args().any(|a| a == flag)
}

/// The value after `name` on the command line, parsed, if there is one.
#[allow(dead_code)]
pub fn value<T: std::str::FromStr>(name: &str) -> Option<T> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
}
