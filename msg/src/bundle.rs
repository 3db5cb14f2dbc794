//! Multi-tensor messages: several named tensors (e.g. the per-layer K/V cache
//! of the VLM prefix) in **one** message with **one** contiguous buffer.
//!
//! Layout: a raw `UInt8` payload; entry `i` starts at byte `offsets[i]`
//! (multiples of [`ALIGN`]) and holds `numel(shape_i) * size_of(dtype_i)`
//! bytes, little-endian. Metadata: `dtype: "bundle"`, `bundle_names`
//! (list of strings), `bundle_dtypes` (list of strings), `bundle_ranks` and
//! `bundle_dims` (the shapes, concatenated), `bundle_offsets` (bytes).
//!
//! Sending: [`BundleBuilder::write_into`] fills dora's shared-memory sample in
//! place (`send_output_raw`), so the sender copies each tensor exactly once,
//! straight into shared memory. Receiving: [`Bundle::get`] borrows each tensor
//! from the shared-memory buffer (no copy when the buffer is aligned, which
//! dora's Arrow IPC framing gives; otherwise one copy, see `cast_bytes`).

use crate::dtype::DType;
use crate::error::MsgError;
use crate::meta;
use crate::tensor::{cast_bytes, numel, Element};
use arrow::array::{Array, ArrayRef, PrimitiveArray, UInt8Array};
use arrow::datatypes::UInt8Type;
use dora_node_api::{MetadataParameters, Parameter};
use std::borrow::Cow;
use std::sync::Arc;

/// Byte alignment of every entry (cache line; also enough for SIMD loads).
pub const ALIGN: usize = 64;

#[derive(Debug, Clone, PartialEq)]
pub struct BundleEntry {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub offset: usize,
}

impl BundleEntry {
    pub fn nbytes(&self) -> usize {
        numel(&self.shape) * self.dtype.size_of().unwrap_or(0)
    }
}

/// Collects tensors to send as one bundle.
#[derive(Default)]
pub struct BundleBuilder<'a> {
    entries: Vec<BundleEntry>,
    data: Vec<&'a [u8]>,
    len: usize,
}

fn as_bytes<T: Element>(v: &[T]) -> &[u8] {
    // SAFETY: Element types are plain-old-data; reading their bytes is always valid.
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const u8, std::mem::size_of_val(v)) }
}

impl<'a> BundleBuilder<'a> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a tensor by reference (no copy until [`write_into`](Self::write_into)).
    pub fn push<T: Element>(&mut self, name: &str, shape: &[usize], values: &'a [T]) -> Result<&mut Self, MsgError> {
        if numel(shape) != values.len() {
            return Err(MsgError::Bundle {
                port: "<outgoing>".into(),
                detail: format!("entry '{name}': shape {shape:?} needs {} values, got {}", numel(shape), values.len()),
            });
        }
        if self.entries.iter().any(|e| e.name == name) {
            return Err(MsgError::Bundle { port: "<outgoing>".into(), detail: format!("entry '{name}' added twice") });
        }
        let offset = self.len.div_ceil(ALIGN) * ALIGN;
        let bytes = as_bytes(values);
        self.len = offset + bytes.len();
        self.entries.push(BundleEntry { name: name.into(), dtype: T::DTYPE, shape: shape.to_vec(), offset });
        self.data.push(bytes);
        Ok(self)
    }

    /// Total payload size in bytes.
    pub fn byte_len(&self) -> usize {
        self.len
    }

    pub fn entries(&self) -> &[BundleEntry] {
        &self.entries
    }

    /// Writes the payload into `out` (`out.len() == byte_len()`), padding with zeros.
    pub fn write_into(&self, out: &mut [u8]) {
        let mut pos = 0;
        for (e, bytes) in self.entries.iter().zip(&self.data) {
            out[pos..e.offset].fill(0);
            out[e.offset..e.offset + bytes.len()].copy_from_slice(bytes);
            pos = e.offset + bytes.len();
        }
        out[pos..].fill(0);
    }

    pub fn params(&self) -> MetadataParameters {
        let mut p = MetadataParameters::new();
        p.insert(meta::DTYPE.into(), Parameter::String("bundle".into()));
        p.insert(meta::SHAPE.into(), Parameter::ListInt(vec![self.entries.len() as i64]));
        p.insert("bundle_names".into(), Parameter::ListString(self.entries.iter().map(|e| e.name.clone()).collect()));
        p.insert(
            "bundle_dtypes".into(),
            Parameter::ListString(self.entries.iter().map(|e| e.dtype.name().to_string()).collect()),
        );
        p.insert("bundle_ranks".into(), Parameter::ListInt(self.entries.iter().map(|e| e.shape.len() as i64).collect()));
        p.insert(
            "bundle_dims".into(),
            Parameter::ListInt(self.entries.iter().flat_map(|e| e.shape.iter().map(|&d| d as i64)).collect()),
        );
        p.insert("bundle_offsets".into(), Parameter::ListInt(self.entries.iter().map(|e| e.offset as i64).collect()));
        p
    }

    /// An owned Arrow array with the payload (for tests and non-dora transports).
    pub fn to_array(&self) -> ArrayRef {
        let mut buf = vec![0u8; self.len];
        self.write_into(&mut buf);
        Arc::new(UInt8Array::from(buf))
    }
}

/// A received bundle: entry table + the shared payload buffer.
#[derive(Debug, Clone)]
pub struct Bundle {
    pub entries: Vec<BundleEntry>,
    array: ArrayRef,
}

impl Bundle {
    pub fn decode(port: &str, array: ArrayRef, params: &MetadataParameters) -> Result<Self, MsgError> {
        let err = |detail: String| MsgError::Bundle { port: port.into(), detail };
        let missing = |key: &'static str| MsgError::MissingMetadata {
            port: port.into(),
            key,
            hint: "bundle messages carry their entry table in metadata",
        };
        let bytes = array
            .as_any()
            .downcast_ref::<PrimitiveArray<UInt8Type>>()
            .ok_or_else(|| err(format!("expected a raw UInt8 payload, got {:?}", array.data_type())))?;
        let names = meta::get_strings(params, port, "bundle_names")?.ok_or_else(|| missing("bundle_names"))?;
        let dtypes = meta::get_strings(params, port, "bundle_dtypes")?.ok_or_else(|| missing("bundle_dtypes"))?;
        let ranks = meta::get_ints(params, port, "bundle_ranks")?.ok_or_else(|| missing("bundle_ranks"))?;
        let dims = meta::get_ints(params, port, "bundle_dims")?.ok_or_else(|| missing("bundle_dims"))?;
        let offsets = meta::get_ints(params, port, "bundle_offsets")?.ok_or_else(|| missing("bundle_offsets"))?;
        let n = names.len();
        if dtypes.len() != n || ranks.len() != n || offsets.len() != n {
            return Err(err(format!(
                "entry table lengths disagree: {n} names, {} dtypes, {} ranks, {} offsets",
                dtypes.len(),
                ranks.len(),
                offsets.len()
            )));
        }
        let mut entries = Vec::with_capacity(n);
        let mut d = 0usize;
        for i in 0..n {
            let dtype = DType::parse(&dtypes[i])
                .filter(|t| t.size_of().is_some())
                .ok_or_else(|| err(format!("entry '{}': unsupported dtype {:?}", names[i], dtypes[i])))?;
            let rank = usize::try_from(ranks[i]).map_err(|_| err(format!("entry '{}': negative rank", names[i])))?;
            if d.checked_add(rank).is_none_or(|end| end > dims.len()) {
                return Err(err(format!("entry '{}': bundle_dims too short", names[i])));
            }
            let shape = dims[d..d + rank]
                .iter()
                .map(|&x| usize::try_from(x).map_err(|_| err(format!("entry '{}': negative dimension {x}", names[i]))))
                .collect::<Result<Vec<_>, _>>()?;
            d += rank;
            let offset = usize::try_from(offsets[i]).map_err(|_| err(format!("entry '{}': negative offset", names[i])))?;
            let e = BundleEntry { name: names[i].clone(), dtype, shape, offset };
            let end = numel(&e.shape)
                .checked_mul(dtype.size_of().unwrap_or(1))
                .and_then(|nb| nb.checked_add(offset))
                .ok_or_else(|| err(format!("entry '{}': size overflows", e.name)))?;
            if end > bytes.len() {
                return Err(err(format!(
                    "entry '{}' ({} {:?}) ends at byte {end}, the payload has {}",
                    e.name,
                    dtype.short(),
                    e.shape,
                    bytes.len()
                )));
            }
            entries.push(e);
        }
        if d != dims.len() {
            return Err(err(format!("bundle_dims has {} values, the ranks use {d}", dims.len())));
        }
        Ok(Self { entries, array })
    }

    pub fn entry(&self, name: &str) -> Option<&BundleEntry> {
        self.entries.iter().find(|e| e.name == name)
    }

    fn bytes(&self) -> &[u8] {
        self.array.as_any().downcast_ref::<PrimitiveArray<UInt8Type>>().map(|a| a.values().as_ref()).unwrap_or(&[])
    }

    /// The values of one entry, borrowed from the payload when aligned.
    pub fn get<T: Element>(&self, name: &str) -> Result<(&[usize], Cow<'_, [T]>), MsgError> {
        let e = self.entry(name).ok_or_else(|| MsgError::Bundle {
            port: String::new(),
            detail: format!(
                "no entry '{name}' (has: {})",
                self.entries.iter().map(|e| e.name.as_str()).collect::<Vec<_>>().join(", ")
            ),
        })?;
        if e.dtype != T::DTYPE {
            return Err(MsgError::Bundle {
                port: String::new(),
                detail: format!("entry '{name}' is {}, read as {}", e.dtype, T::DTYPE),
            });
        }
        let b = &self.bytes()[e.offset..e.offset + e.nbytes()];
        Ok((&e.shape, cast_bytes::<T>(b)))
    }

    /// A candle tensor for one entry (one copy, as for [`crate::TensorMsg::to_candle`]).
    pub fn to_candle(&self, name: &str, device: &candle_core::Device) -> candle_core::Result<candle_core::Tensor> {
        let err = |e: MsgError| candle_core::Error::Msg(e.to_string());
        let e = self.entry(name).ok_or_else(|| candle_core::Error::Msg(format!("bundle has no entry '{name}'")))?;
        match e.dtype {
            DType::Float32 => {
                let (s, v) = self.get::<f32>(name).map_err(err)?;
                candle_core::Tensor::from_slice(&v, s, device)
            }
            DType::Bfloat16 => {
                let (s, v) = self.get::<half::bf16>(name).map_err(err)?;
                candle_core::Tensor::from_slice(&v, s, device)
            }
            DType::Float16 => {
                let (s, v) = self.get::<half::f16>(name).map_err(err)?;
                candle_core::Tensor::from_slice(&v, s, device)
            }
            other => Err(candle_core::Error::Msg(format!("bundle entry '{name}': dtype {other} has no candle form here"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use half::bf16;

    #[test]
    fn kv_cache_round_trip_is_zero_copy() {
        let k: Vec<bf16> = (0..2 * 3 * 4).map(|i| bf16::from_f32(i as f32)).collect();
        let v: Vec<f32> = (0..5).map(|i| i as f32 * 0.5).collect();
        let mut b = BundleBuilder::new();
        b.push("layer.0.k", &[2, 3, 4], &k).unwrap().push("mask", &[5], &v).unwrap();
        assert_eq!(b.entries()[1].offset, 64);
        let arr = b.to_array();
        let got = Bundle::decode("kv", arr, &b.params()).unwrap();
        let (shape, kk) = got.get::<bf16>("layer.0.k").unwrap();
        assert_eq!(shape, &[2, 3, 4]);
        assert_eq!(&*kk, &k[..]);
        let (_, vv) = got.get::<f32>("mask").unwrap();
        assert!(matches!(vv, Cow::Borrowed(_)));
        assert_eq!(&*vv, &v[..]);
        assert!(got.get::<f32>("layer.0.k").unwrap_err().to_string().contains("is bfloat16, read as float32"));
    }

    /// The `paper` preset's per-step prefix cache: 18 layers x (K, V) x
    /// 1000 tokens x 256 (head dim, 1 K/V head), bf16 = 18.4 MB in one message.
    #[test]
    fn paper_sized_kv_cache_is_one_zero_copy_message() {
        let per = 1000 * 256;
        let data: Vec<bf16> = (0..per).map(|i| bf16::from_f32((i % 97) as f32)).collect();
        let mut b = BundleBuilder::new();
        let names: Vec<String> = (0..18).flat_map(|l| [format!("layer.{l}.k"), format!("layer.{l}.v")]).collect();
        for n in &names {
            b.push(n, &[1, 1000, 256], &data).unwrap();
        }
        assert_eq!(b.byte_len(), 36 * per * 2);
        let got = Bundle::decode("prefix_kv", b.to_array(), &b.params()).unwrap();
        assert_eq!(got.entries.len(), 36);
        let (shape, v) = got.get::<bf16>("layer.17.v").unwrap();
        assert_eq!(shape, &[1, 1000, 256]);
        assert!(matches!(v, Cow::Borrowed(_)), "read in place");
        assert_eq!(v[12345], data[12345]);
    }

    #[test]
    fn truncated_payload_is_refused() {
        let v = vec![1f32; 100];
        let mut b = BundleBuilder::new();
        b.push("x", &[100], &v).unwrap();
        let full = b.to_array();
        let short: ArrayRef =
            Arc::new(UInt8Array::from(full.as_any().downcast_ref::<UInt8Array>().unwrap().values()[..200].to_vec()));
        let e = Bundle::decode("kv", short, &b.params()).unwrap_err();
        assert_eq!(e.to_string(), "port 'kv': bundle: entry 'x' (f32 [100]) ends at byte 400, the payload has 200");
    }
}
