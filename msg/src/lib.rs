//! Typed, zero-copy messages for the unimpa dataflow.
//!
//! Every unimpa operator speaks these types: [`TensorMsg`] (an Arrow array +
//! `dtype`/`shape` metadata), [`ImageMsg`] (dora-hub image convention),
//! [`Bundle`] (several tensors in one buffer, e.g. per-layer K/V caches),
//! and UTF-8 text. [`NodeSchema`] describes an operator's ports with symbolic
//! dimensions; [`node::run`] is the one dora event loop that checks arrivals
//! against the schema, drops malformed messages with a precise error and
//! keeps going.

pub mod bundle;
pub mod dtype;
pub mod error;
pub mod image;
pub mod meta;
pub mod node;
pub mod schema;
pub mod tensor;

pub use bundle::{Bundle, BundleBuilder};
pub use dtype::DType;
pub use error::MsgError;
pub use image::{Encoding, ImageMsg};
pub use node::{run, Dispatcher, Input, Operator, Outputs, Payload};
pub use schema::{Bindings, Dim, NodeSchema, PortSpec};
pub use tensor::{Element, TensorMsg};

pub use dora_node_api::{MetadataParameters, Parameter};
