//! `cdeq`: train, evaluate, certify and benchmark contracting implicit models.

use std::process::ExitCode;

use clap::Parser;

mod cli;

// mimalloc keeps freed pages for reuse: the trunk's large activations are reallocated every
// step, and the system allocator would return them to the OS and fault them in again.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `msg` up to the first line of a backtrace ("stack backtrace:" or a frame "  12: name").
fn without_backtrace(msg: &str) -> String {
    let mut kept = Vec::new();
    for line in msg.lines() {
        let t = line.trim_start();
        let frame = t
            .split_once(": ")
            .is_some_and(|(n, _)| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()));
        if frame || t == "stack backtrace:" {
            break;
        }
        kept.push(line);
    }
    kept.join("\n").trim().to_string()
}

fn main() -> ExitCode {
    // Thread settings the kernels are measured with (a value set by the user wins).
    contractive_deq::configure_threads();
    // mimalloc returns freed pages to the OS after 10 ms and faults them in again on the next
    // step (the kernel's page clearing was 11% of a training step): keep them. The option is
    // `mi_option_purge_delay` (index 15 in mimalloc v2 and v3), -1 = never purge.
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets a plain integer option of the allocator; no memory is touched.
        unsafe { libmimalloc_sys::mi_option_set(15, -1) };
    }
    let args = cli::Cli::parse();
    // One process, or the ranks of `mpirun -np N` (feature `mpi`): rank 0 prints the report.
    contractive_deq_train::dist::init();
    let result = cli::dispatch(args).and_then(|r| {
        if contractive_deq_train::dist::is_root() {
            r.print()
        } else {
            Ok(())
        }
    });
    // After an error over several ranks, abort (below) ends the job instead.
    if result.is_ok() || contractive_deq_train::dist::size() == 1 {
        contractive_deq_train::dist::finish();
    }
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the error and its causes (without the backtrace candle appends to
            // its errors when RUST_BACKTRACE is set).
            let chain: Vec<String> = e
                .chain()
                .map(|c| without_backtrace(&c.to_string()))
                .filter(|l| !l.is_empty())
                .collect();
            let rank = match contractive_deq_train::dist::size() {
                1 => String::new(),
                _ => format!(" (rank {})", contractive_deq_train::dist::rank()),
            };
            eprintln!("error{rank}: {}", chain.join(": "));
            if contractive_deq_train::dist::size() > 1 {
                // The other ranks may be waiting in a collective for this one: end them all.
                contractive_deq_train::dist::abort(1);
            }
            ExitCode::FAILURE
        }
    }
}
