//! The `unimpa` command-line tool: graph checks, dataset generation and
//! inspection, training, closed-loop evaluation and benchmarks.

pub mod bench_model;
pub mod bench_step;
pub mod data;
pub mod dora;
pub mod eval;
pub mod experiment;
pub mod future;
pub mod fuzz;
pub mod gate;
pub mod graph;
pub mod memory;
pub mod operators;
pub mod policy;
pub mod probe;
pub mod soak;
pub mod vjepa;
