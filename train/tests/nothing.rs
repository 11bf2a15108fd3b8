//! A result computed on nothing is an error (issue 32, class 8): counts of 0 are refused
//! before any work, naming the option.

mod common;

use common::*;

#[test]
fn zero_counts_are_refused() {
    let ck = root().join("results/mnist/best");
    for args in [
        vec!["train", "--config", "x.toml", "--max-steps", "0"],
        vec!["bench", "--steps", "0"],
        vec!["bench", "--runs", "0"],
        vec!["solvers", "--checkpoint", s(&ck), "--limit", "0"],
    ] {
        let o = cdeq(&args);
        let e = stderr(&o);
        let flag = args[args.len() - 2];
        assert!(
            !o.status.success() && e.contains(flag) && e.contains("at least 1"),
            "{args:?}: {e}"
        );
    }
}
