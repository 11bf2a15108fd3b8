//! Process-wide timing spans: cheap accumulators that `cdeq bench` reads to split a
//! training step into its parts.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// The parts of a training step that the library times itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Span {
    /// The CNN trunk's forward pass.
    TrunkForward,
    /// The hypernetworks' forward pass.
    Hypernetworks,
    /// Free variables -> W (Cayley solve and products).
    Parameterization,
    /// The forward equilibrium solve.
    Solve,
    /// The adjoint solve in the backward pass.
    Adjoint,
    /// The trunk's fused blocks, backward (on the fast CPU path).
    TrunkBackward,
    /// The parameterization kernel, backward (on the fast CPU path).
    ParameterizationBackward,
    /// The hypernetworks kernel, backward (on the fast CPU path).
    HypernetworksBackward,
    /// The proof of a graph solve's error bound, evaluated once after its iterations (inside
    /// [`Span::Solve`]).
    GraphProof,
}

const SPANS: [Span; 9] = [
    Span::TrunkForward,
    Span::Hypernetworks,
    Span::Parameterization,
    Span::Solve,
    Span::Adjoint,
    Span::TrunkBackward,
    Span::ParameterizationBackward,
    Span::HypernetworksBackward,
    Span::GraphProof,
];
static NANOS: [AtomicU64; 9] = [const { AtomicU64::new(0) }; 9];

impl Span {
    /// A stable name for reports.
    pub fn name(&self) -> &'static str {
        match self {
            Span::TrunkForward => "trunk_forward",
            Span::Hypernetworks => "hypernetworks",
            Span::Parameterization => "parameterization",
            Span::Solve => "equilibrium_solve",
            Span::Adjoint => "adjoint_solve",
            Span::TrunkBackward => "trunk_backward",
            Span::ParameterizationBackward => "parameterization_backward",
            Span::HypernetworksBackward => "hypernetworks_backward",
            Span::GraphProof => "graph_proof",
        }
    }
}

/// Runs `f`, adding its wall time to `span`.
pub fn time<T>(span: Span, f: impl FnOnce() -> T) -> T {
    let t = Instant::now();
    let out = f();
    NANOS[span as usize].fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
    out
}

/// The accumulated seconds of every span, then resets them.
pub fn take() -> Vec<(Span, f64)> {
    SPANS
        .iter()
        .map(|&s| {
            (
                s,
                NANOS[s as usize].swap(0, Ordering::Relaxed) as f64 * 1e-9,
            )
        })
        .collect()
}
