//! candle-nn style layers: the contracting DEQ layers, the hypernetworks' MLP, seeded
//! dropout.

pub mod deq;
pub mod dropout;
pub mod graph;
pub mod mlp;

pub use deq::{ContractiveDeq, DeqConfig, DeqOutput, StaticContractiveDeq};
