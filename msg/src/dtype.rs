//! Element types that travel on unimpa ports, and their Arrow / dora type names.

use arrow::datatypes::DataType;
use serde::{Deserialize, Serialize};
use std::fmt;

/// Element type of a tensor message (metadata key `dtype`).
///
/// `bfloat16` has no Arrow type: it travels as `UInt16` bit patterns (or raw
/// bytes), and the `dtype` metadata says how to read them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    Float32,
    Float16,
    Bfloat16,
    Uint8,
    Int64,
    Bool,
    /// UTF-8 text (instructions, episode events); shape is the number of strings.
    Utf8,
    /// A multi-tensor message: several named tensors in one contiguous buffer
    /// (see [`crate::bundle`]).
    Bundle,
}

impl DType {
    pub const ALL: [DType; 8] =
        [DType::Float32, DType::Float16, DType::Bfloat16, DType::Uint8, DType::Int64, DType::Bool, DType::Utf8, DType::Bundle];

    /// The name used in metadata and schema files.
    pub fn name(self) -> &'static str {
        match self {
            DType::Float32 => "float32",
            DType::Float16 => "float16",
            DType::Bfloat16 => "bfloat16",
            DType::Uint8 => "uint8",
            DType::Int64 => "int64",
            DType::Bool => "bool",
            DType::Utf8 => "utf8",
            DType::Bundle => "bundle",
        }
    }

    /// Short form used in error messages (`f32 [10, 4]`).
    pub fn short(self) -> &'static str {
        match self {
            DType::Float32 => "f32",
            DType::Float16 => "f16",
            DType::Bfloat16 => "bf16",
            DType::Uint8 => "u8",
            DType::Int64 => "i64",
            DType::Bool => "bool",
            DType::Utf8 => "utf8",
            DType::Bundle => "bundle",
        }
    }

    /// Parses a metadata / schema name. Accepts the short forms too.
    pub fn parse(s: &str) -> Option<DType> {
        Some(match s {
            "float32" | "f32" => DType::Float32,
            "float16" | "f16" => DType::Float16,
            "bfloat16" | "bf16" => DType::Bfloat16,
            "uint8" | "u8" => DType::Uint8,
            "int64" | "i64" => DType::Int64,
            "bool" => DType::Bool,
            "utf8" | "string" => DType::Utf8,
            "bundle" => DType::Bundle,
            _ => return None,
        })
    }

    /// Bytes per element (`None` for variable-width kinds).
    pub fn size_of(self) -> Option<usize> {
        match self {
            DType::Float32 => Some(4),
            DType::Float16 | DType::Bfloat16 => Some(2),
            DType::Uint8 | DType::Bool => Some(1),
            DType::Int64 => Some(8),
            DType::Utf8 | DType::Bundle => None,
        }
    }

    /// The Arrow type a sender uses for this dtype.
    pub fn arrow_type(self) -> DataType {
        match self {
            DType::Float32 => DataType::Float32,
            DType::Float16 => DataType::Float16,
            DType::Bfloat16 => DataType::UInt16,
            DType::Uint8 | DType::Bundle => DataType::UInt8,
            DType::Int64 => DataType::Int64,
            DType::Bool => DataType::Boolean,
            DType::Utf8 => DataType::Utf8,
        }
    }

    /// dora's typed-dataflow URN (`output_types` / `input_types`) for a port
    /// of this dtype. dora's `std/media/v1/Image` is an Arrow struct, while
    /// dora-hub images are flat UInt8 arrays, so images map to `UInt8`.
    pub fn dora_type_urn(self) -> Option<&'static str> {
        match self {
            DType::Float32 => Some("std/core/v1/Float32"),
            DType::Float16 => None,
            DType::Bfloat16 => Some("std/core/v1/UInt16"),
            DType::Uint8 | DType::Bundle => Some("std/core/v1/UInt8"),
            DType::Int64 => Some("std/core/v1/Int64"),
            DType::Bool => Some("std/core/v1/Bool"),
            DType::Utf8 => Some("std/core/v1/String"),
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for d in DType::ALL {
            assert_eq!(DType::parse(d.name()), Some(d));
            assert_eq!(DType::parse(d.short()), Some(d));
        }
        assert_eq!(DType::parse("float64"), None);
    }
}
