//! The `unimpa` command-line tool: graph checks, dataset generation and
//! inspection (and, in later issues, training, evaluation and benchmarks).

pub mod data;
pub mod dora;
pub mod graph;
pub mod operators;
