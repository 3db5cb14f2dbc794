//! Tensor messages: one Arrow array + `dtype` / `shape` (/ `name`) metadata.
//!
//! Receive side: [`TensorMsg::decode`] validates the array against its
//! metadata (and optionally a [`PortSpec`](crate::schema::PortSpec)) and keeps
//! the Arrow buffer, which for messages >= 4 KiB points straight into dora's
//! shared memory. [`TensorMsg::values`] and [`TensorMsg::ndarray`] borrow it
//! without a copy whenever the buffer is aligned for the element type (always
//! for typed arrays; for raw `UInt8` payloads when the sender's offset is
//! aligned). [`TensorMsg::to_candle`] must copy once: candle's CPU storage owns
//! a `Vec<T>` and cannot borrow foreign memory.
//!
//! Send side: [`TensorMsg::from_vec`] moves a `Vec<T>` into an Arrow buffer
//! without a copy; dora then copies it once into shared memory.

use crate::dtype::DType;
use crate::error::MsgError;
use crate::meta;
use arrow::array::{Array, ArrayRef, BooleanArray, PrimitiveArray, StringArray};
use arrow::buffer::ScalarBuffer;
use arrow::datatypes::{ArrowPrimitiveType, DataType, Float16Type, Float32Type, Int64Type, UInt16Type, UInt8Type};
use dora_node_api::{MetadataParameters, Parameter};
use half::{bf16, f16};
use ndarray::{ArrayViewD, CowArray, IxDyn};
use std::borrow::Cow;
use std::sync::Arc;

/// A Rust element type that can be viewed in a tensor message.
pub trait Element: Copy + Send + Sync + 'static {
    const DTYPE: DType;
    /// The Arrow primitive type used on the wire.
    type Arrow: ArrowPrimitiveType<Native = Self::Native>;
    /// The Arrow native type (same bits as `Self`).
    type Native: arrow::datatypes::ArrowNativeType;
    fn to_native(v: Vec<Self>) -> Vec<Self::Native>;
    fn from_native_slice(v: &[Self::Native]) -> &[Self];
    fn is_finite(&self) -> bool;
    fn to_f32(&self) -> f32;
}

macro_rules! same_native {
    ($t:ty, $dt:expr, $arrow:ty, $finite:expr, $tof:expr) => {
        impl Element for $t {
            const DTYPE: DType = $dt;
            type Arrow = $arrow;
            type Native = $t;
            fn to_native(v: Vec<Self>) -> Vec<Self> {
                v
            }
            fn from_native_slice(v: &[Self]) -> &[Self] {
                v
            }
            fn is_finite(&self) -> bool {
                ($finite)(self)
            }
            fn to_f32(&self) -> f32 {
                ($tof)(self)
            }
        }
    };
}
same_native!(f32, DType::Float32, Float32Type, |v: &f32| f32::is_finite(*v), |v: &f32| *v);
same_native!(f16, DType::Float16, Float16Type, |v: &f16| f16::is_finite(*v), |v: &f16| f16::to_f32(*v));
same_native!(u8, DType::Uint8, UInt8Type, |_: &u8| true, |v: &u8| *v as f32);
same_native!(i64, DType::Int64, Int64Type, |_: &i64| true, |v: &i64| *v as f32);

impl Element for bf16 {
    const DTYPE: DType = DType::Bfloat16;
    type Arrow = UInt16Type;
    type Native = u16;
    fn to_native(v: Vec<Self>) -> Vec<u16> {
        v.into_iter().map(|x| x.to_bits()).collect()
    }
    fn from_native_slice(v: &[u16]) -> &[Self] {
        // SAFETY: bf16 is #[repr(transparent)] over u16.
        unsafe { std::slice::from_raw_parts(v.as_ptr() as *const bf16, v.len()) }
    }
    fn is_finite(&self) -> bool {
        bf16::is_finite(*self)
    }
    fn to_f32(&self) -> f32 {
        bf16::to_f32(*self)
    }
}

/// A decoded, validated tensor message.
#[derive(Debug, Clone)]
pub struct TensorMsg {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub name: Option<String>,
    array: ArrayRef,
}

/// Number of elements of a shape; saturates at `usize::MAX` (a shape from a
/// message can be arbitrary, and a saturated count never matches a real array).
pub fn numel(shape: &[usize]) -> usize {
    shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).unwrap_or(usize::MAX)
}

/// `f32 [10, 4]`
pub fn describe(dtype: DType, shape: &[usize]) -> String {
    format!("{} {:?}", dtype.short(), shape)
}

impl TensorMsg {
    /// Builds a message from owned values (no copy: the Vec becomes the Arrow buffer).
    pub fn from_vec<T: Element>(shape: &[usize], values: Vec<T>) -> Result<Self, MsgError> {
        if numel(shape) != values.len() {
            return Err(MsgError::ElementCount {
                port: "<outgoing>".into(),
                shape: shape.to_vec(),
                expected: numel(shape),
                got: values.len(),
            });
        }
        let native = T::to_native(values);
        let array: PrimitiveArray<T::Arrow> = PrimitiveArray::new(ScalarBuffer::from(native), None);
        Ok(Self { dtype: T::DTYPE, shape: shape.to_vec(), name: None, array: Arc::new(array) })
    }

    pub fn from_bools(shape: &[usize], values: &[bool]) -> Result<Self, MsgError> {
        if numel(shape) != values.len() {
            return Err(MsgError::ElementCount {
                port: "<outgoing>".into(),
                shape: shape.to_vec(),
                expected: numel(shape),
                got: values.len(),
            });
        }
        Ok(Self { dtype: DType::Bool, shape: shape.to_vec(), name: None, array: Arc::new(BooleanArray::from(values.to_vec())) })
    }

    pub fn with_name(mut self, name: impl Into<String>) -> Self {
        self.name = Some(name.into());
        self
    }

    /// From a candle tensor (one copy out of candle's storage; f32/f16/bf16/u8/i64).
    pub fn from_candle(t: &candle_core::Tensor) -> candle_core::Result<Self> {
        use candle_core::DType as C;
        let shape = t.dims().to_vec();
        let flat = t.flatten_all()?;
        let msg = match t.dtype() {
            C::F32 => Self::from_vec(&shape, flat.to_vec1::<f32>()?),
            C::F16 => Self::from_vec(&shape, flat.to_vec1::<f16>()?),
            C::BF16 => Self::from_vec(&shape, flat.to_vec1::<bf16>()?),
            C::U8 => Self::from_vec(&shape, flat.to_vec1::<u8>()?),
            C::I64 => Self::from_vec(&shape, flat.to_vec1::<i64>()?),
            other => return Err(candle_core::Error::Msg(format!("tensor messages do not carry candle dtype {other:?}"))),
        };
        msg.map_err(|e| candle_core::Error::Msg(e.to_string()))
    }

    /// From any ndarray (one copy only if the array is not in standard layout).
    pub fn from_ndarray<T: Element, S: ndarray::Data<Elem = T>, D: ndarray::Dimension>(a: &ndarray::ArrayBase<S, D>) -> Self {
        let shape = a.shape().to_vec();
        let values: Vec<T> = a.iter().copied().collect();
        Self::from_vec(&shape, values).expect("ndarray shape matches its element count")
    }

    /// Metadata parameters that describe this tensor.
    pub fn params(&self) -> MetadataParameters {
        let mut p = MetadataParameters::new();
        p.insert(meta::DTYPE.into(), Parameter::String(self.dtype.name().into()));
        p.insert(meta::SHAPE.into(), Parameter::ListInt(self.shape.iter().map(|&d| d as i64).collect()));
        if let Some(n) = &self.name {
            p.insert(meta::NAME.into(), Parameter::String(n.clone()));
        }
        p
    }

    pub fn array(&self) -> &ArrayRef {
        &self.array
    }

    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }

    /// Decodes and validates an incoming message.
    ///
    /// `dtype` may be missing when the Arrow type says it unambiguously;
    /// `shape` may be missing only when `rank1_ok` (the port is rank 1), then
    /// it is `[len]`. Raw `UInt8` payloads (dora's `send_output_raw`) are read
    /// as the metadata's dtype. Floats must be finite unless `allow_nonfinite`.
    pub fn decode(
        port: &str,
        array: ArrayRef,
        params: &MetadataParameters,
        rank1_ok: bool,
        allow_nonfinite: bool,
    ) -> Result<Self, MsgError> {
        let dtype = match meta::get_str(params, port, meta::DTYPE)? {
            Some(s) => DType::parse(s).ok_or_else(|| MsgError::BadMetadata {
                port: port.into(),
                key: meta::DTYPE,
                detail: format!("unknown dtype {s:?} (expected one of float32, float16, bfloat16, uint8, int64, bool)"),
            })?,
            None => match array.data_type() {
                DataType::Float32 => DType::Float32,
                DataType::Float16 => DType::Float16,
                DataType::UInt8 => DType::Uint8,
                DataType::Int64 => DType::Int64,
                DataType::Boolean => DType::Bool,
                _ => {
                    return Err(MsgError::MissingMetadata {
                        port: port.into(),
                        key: meta::DTYPE,
                        hint: "the arrow type alone does not name a tensor dtype",
                    })
                }
            },
        };
        if matches!(dtype, DType::Utf8 | DType::Bundle) {
            return Err(MsgError::BadMetadata {
                port: port.into(),
                key: meta::DTYPE,
                detail: format!("dtype {dtype} is not a tensor dtype"),
            });
        }
        let raw_bytes = array.data_type() == &DataType::UInt8 && dtype != DType::Uint8;
        if array.data_type() != &dtype.arrow_type() && !raw_bytes {
            return Err(MsgError::ArrowType {
                port: port.into(),
                dtype: dtype.name().into(),
                expected: format!("{:?} or raw UInt8 bytes", dtype.arrow_type()),
                got: format!("{:?}", array.data_type()),
            });
        }
        if array.null_count() > 0 {
            return Err(MsgError::Nulls { port: port.into(), count: array.null_count() });
        }
        let elem_count = if raw_bytes {
            let size = dtype.size_of().unwrap_or(1);
            if !array.len().is_multiple_of(size) {
                return Err(MsgError::Mismatch {
                    port: port.into(),
                    expected: format!("raw payload of whole {} elements ({size} bytes each)", dtype.name()),
                    got: format!("{} bytes", array.len()),
                });
            }
            array.len() / size
        } else {
            array.len()
        };
        let shape = match meta::get_dims(params, port, meta::SHAPE)? {
            Some(s) => s,
            None if rank1_ok => vec![elem_count],
            None => {
                return Err(MsgError::MissingMetadata {
                    port: port.into(),
                    key: meta::SHAPE,
                    hint: "a list of dimensions, e.g. [10, 4]",
                })
            }
        };
        if numel(&shape) != elem_count {
            return Err(MsgError::ElementCount { port: port.into(), expected: numel(&shape), shape, got: elem_count });
        }
        let name = meta::get_str(params, port, meta::NAME)?.map(str::to_string);
        let msg = Self { dtype, shape, name, array };
        if !allow_nonfinite {
            msg.check_finite(port)?;
        }
        Ok(msg)
    }

    fn check_finite(&self, port: &str) -> Result<(), MsgError> {
        fn scan<T: Element>(v: &[T], port: &str) -> Result<(), MsgError> {
            match v.iter().position(|x| !x.is_finite()) {
                None => Ok(()),
                Some(i) => Err(MsgError::NonFinite { port: port.into(), index: i, value: v[i].to_f32() }),
            }
        }
        match self.dtype {
            DType::Float32 => scan(&self.values::<f32>()?, port),
            DType::Float16 => scan(&self.values::<f16>()?, port),
            DType::Bfloat16 => scan(&self.values::<bf16>()?, port),
            _ => Ok(()),
        }
    }

    /// The values, borrowed from the Arrow buffer when possible (see module docs).
    pub fn values<T: Element>(&self) -> Result<Cow<'_, [T]>, MsgError> {
        if T::DTYPE != self.dtype {
            return Err(MsgError::Mismatch {
                port: self.name.clone().unwrap_or_default(),
                expected: format!("dtype {}", T::DTYPE),
                got: format!("dtype {}", self.dtype),
            });
        }
        if let Some(typed) = self.array.as_any().downcast_ref::<PrimitiveArray<T::Arrow>>() {
            return Ok(Cow::Borrowed(T::from_native_slice(typed.values().as_ref())));
        }
        let bytes = self
            .array
            .as_any()
            .downcast_ref::<PrimitiveArray<UInt8Type>>()
            .ok_or_else(|| MsgError::ArrowType {
                port: self.name.clone().unwrap_or_default(),
                dtype: self.dtype.name().into(),
                expected: format!("{:?}", self.dtype.arrow_type()),
                got: format!("{:?}", self.array.data_type()),
            })?
            .values();
        Ok(cast_bytes::<T>(bytes))
    }

    /// Bool tensors (bit-packed in Arrow, so this copies).
    pub fn bools(&self) -> Result<Vec<bool>, MsgError> {
        let a = self.array.as_any().downcast_ref::<BooleanArray>().ok_or_else(|| MsgError::Mismatch {
            port: self.name.clone().unwrap_or_default(),
            expected: "dtype bool".into(),
            got: format!("dtype {}", self.dtype),
        })?;
        Ok(a.iter().map(|v| v.unwrap_or(false)).collect())
    }

    /// An ndarray over the values: a view into the message when possible.
    pub fn ndarray<T: Element>(&self) -> Result<CowArray<'_, T, IxDyn>, MsgError> {
        let shape = IxDyn(&self.shape);
        let bad = |e: ndarray::ShapeError| MsgError::Mismatch {
            port: self.name.clone().unwrap_or_default(),
            expected: format!("shape {:?}", self.shape),
            got: e.to_string(),
        };
        Ok(match self.values::<T>()? {
            Cow::Borrowed(s) => CowArray::from(ArrayViewD::from_shape(shape, s).map_err(bad)?),
            Cow::Owned(v) => CowArray::from(ndarray::ArrayD::from_shape_vec(shape, v).map_err(bad)?),
        })
    }

    /// A candle tensor (one copy; see module docs). Float16/bfloat16 stay in their dtype.
    pub fn to_candle(&self, device: &candle_core::Device) -> candle_core::Result<candle_core::Tensor> {
        let err = |e: MsgError| candle_core::Error::Msg(e.to_string());
        match self.dtype {
            DType::Float32 => candle_core::Tensor::from_slice(&self.values::<f32>().map_err(err)?, self.shape.as_slice(), device),
            DType::Float16 => candle_core::Tensor::from_slice(&self.values::<f16>().map_err(err)?, self.shape.as_slice(), device),
            DType::Bfloat16 => {
                candle_core::Tensor::from_slice(&self.values::<bf16>().map_err(err)?, self.shape.as_slice(), device)
            }
            DType::Uint8 => candle_core::Tensor::from_slice(&self.values::<u8>().map_err(err)?, self.shape.as_slice(), device),
            DType::Int64 => candle_core::Tensor::from_slice(&self.values::<i64>().map_err(err)?, self.shape.as_slice(), device),
            DType::Bool => {
                let v: Vec<u8> = self.bools().map_err(err)?.into_iter().map(u8::from).collect();
                candle_core::Tensor::from_vec(v, self.shape.as_slice(), device)
            }
            DType::Utf8 | DType::Bundle => Err(candle_core::Error::Msg(format!("dtype {} has no tensor form", self.dtype))),
        }
    }
}

/// Reinterprets bytes as `T`, borrowing when aligned and copying otherwise.
pub(crate) fn cast_bytes<T: Element>(bytes: &[u8]) -> Cow<'_, [T]> {
    let size = std::mem::size_of::<T>();
    let n = bytes.len() / size;
    if (bytes.as_ptr() as usize).is_multiple_of(std::mem::align_of::<T>()) {
        // SAFETY: alignment checked above; every bit pattern is a valid value
        // for the element types implementing `Element` (f32, f16, bf16, u8, i64).
        Cow::Borrowed(unsafe { std::slice::from_raw_parts(bytes.as_ptr() as *const T, n) })
    } else {
        let mut out = Vec::<T>::with_capacity(n);
        // SAFETY: `out` has room for n elements; the source holds n*size bytes.
        unsafe {
            std::ptr::copy_nonoverlapping(bytes.as_ptr(), out.as_mut_ptr() as *mut u8, n * size);
            out.set_len(n);
        }
        Cow::Owned(out)
    }
}

/// Decodes a UTF-8 message (instruction, episode event) into its strings.
pub fn decode_text(port: &str, array: &ArrayRef) -> Result<Vec<String>, MsgError> {
    if let Some(s) = array.as_any().downcast_ref::<StringArray>() {
        if s.null_count() > 0 {
            return Err(MsgError::Nulls { port: port.into(), count: s.null_count() });
        }
        return Ok(s.iter().map(|v| v.unwrap_or_default().to_string()).collect());
    }
    if let Some(s) = array.as_any().downcast_ref::<arrow::array::LargeStringArray>() {
        return Ok(s.iter().map(|v| v.unwrap_or_default().to_string()).collect());
    }
    if let Some(b) = array.as_any().downcast_ref::<PrimitiveArray<UInt8Type>>() {
        return std::str::from_utf8(b.values()).map(|s| vec![s.to_string()]).map_err(|e| MsgError::Mismatch {
            port: port.into(),
            expected: "utf8 text".into(),
            got: format!("bytes that are not UTF-8 ({e})"),
        });
    }
    Err(MsgError::ArrowType {
        port: port.into(),
        dtype: "utf8".into(),
        expected: "Utf8".into(),
        got: format!("{:?}", array.data_type()),
    })
}

pub fn encode_text(lines: &[&str]) -> ArrayRef {
    Arc::new(StringArray::from(lines.to_vec()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float32Array, UInt8Array};

    fn params(dtype: &str, shape: &[i64]) -> MetadataParameters {
        let mut p = MetadataParameters::new();
        p.insert("dtype".into(), Parameter::String(dtype.into()));
        p.insert("shape".into(), Parameter::ListInt(shape.to_vec()));
        p
    }

    #[test]
    fn round_trip_f32_is_zero_copy() {
        let m = TensorMsg::from_vec(&[2, 3], vec![1f32, 2., 3., 4., 5., 6.]).unwrap();
        let d = TensorMsg::decode("x", m.array().clone(), &m.params(), false, false).unwrap();
        assert_eq!(d.shape, vec![2, 3]);
        let v = d.values::<f32>().unwrap();
        assert!(matches!(v, Cow::Borrowed(_)));
        assert_eq!(&*v, &[1., 2., 3., 4., 5., 6.]);
        let a = d.ndarray::<f32>().unwrap();
        assert_eq!(a[[1, 2]], 6.0);
        assert!(a.is_view());
    }

    #[test]
    fn raw_bytes_read_as_declared_dtype() {
        let vals = [1.5f32, -2.0, 3.25, 0.0];
        let bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        let arr: ArrayRef = Arc::new(UInt8Array::from(bytes));
        let d = TensorMsg::decode("x", arr, &params("float32", &[2, 2]), false, false).unwrap();
        assert_eq!(&*d.values::<f32>().unwrap(), &vals);
    }

    #[test]
    fn bf16_and_f16_round_trip_through_candle() {
        let dev = candle_core::Device::Cpu;
        let t = candle_core::Tensor::new(&[[1f32, 2.], [3., 4.5]], &dev).unwrap().to_dtype(candle_core::DType::BF16).unwrap();
        let m = TensorMsg::from_candle(&t).unwrap();
        assert_eq!(m.dtype, DType::Bfloat16);
        let d = TensorMsg::decode("kv", m.array().clone(), &m.params(), false, false).unwrap();
        let back = d.to_candle(&dev).unwrap().to_dtype(candle_core::DType::F32).unwrap();
        assert_eq!(back.to_vec2::<f32>().unwrap(), vec![vec![1., 2.], vec![3., 4.5]]);
        let h = TensorMsg::from_vec(&[2], vec![f16::from_f32(0.5), f16::from_f32(-1.0)]).unwrap();
        let d = TensorMsg::decode("h", h.array().clone(), &h.params(), false, false).unwrap();
        assert_eq!(d.values::<f16>().unwrap()[1].to_f32(), -1.0);
    }

    #[test]
    fn errors_are_specific() {
        let arr: ArrayRef = Arc::new(Float32Array::from(vec![1.0, 2.0, 3.0]));
        let e = TensorMsg::decode("state", arr.clone(), &params("float32", &[4]), false, false).unwrap_err();
        assert_eq!(e.to_string(), "port 'state': shape [4] needs 4 elements, the array has 3");
        let e = TensorMsg::decode("state", arr.clone(), &params("int64", &[3]), false, false).unwrap_err();
        assert!(e.to_string().contains("arrow type Float32 cannot carry dtype int64"), "{e}");
        let e = TensorMsg::decode("state", arr.clone(), &MetadataParameters::new(), false, false).unwrap_err();
        assert_eq!(e.to_string(), "port 'state': missing metadata 'shape' (a list of dimensions, e.g. [10, 4])");
        // rank-1 ports may omit the shape
        assert_eq!(TensorMsg::decode("state", arr, &MetadataParameters::new(), true, false).unwrap().shape, vec![3]);
        let nan: ArrayRef = Arc::new(Float32Array::from(vec![1.0, f32::NAN]));
        let e = TensorMsg::decode("action", nan.clone(), &params("float32", &[2]), false, false).unwrap_err();
        assert_eq!(e.to_string(), "port 'action': non-finite value NaN at flat index 1");
        assert!(TensorMsg::decode("action", nan, &params("float32", &[2]), false, true).is_ok());
        let nulls: ArrayRef = Arc::new(Float32Array::from(vec![Some(1.0), None]));
        assert_eq!(TensorMsg::decode("a", nulls, &params("float32", &[2]), false, false).unwrap_err().reason(), "nulls");
        let mut p = params("float32", &[2]);
        p.insert("shape".into(), Parameter::String("banana".into()));
        let two: ArrayRef = Arc::new(Float32Array::from(vec![1.0, 2.0]));
        assert_eq!(TensorMsg::decode("a", two, &p, false, false).unwrap_err().reason(), "bad_metadata");
    }

    #[test]
    fn misaligned_raw_bytes_are_copied_correctly() {
        let vals = [7.0f32, 8.0];
        let mut bytes = vec![0u8];
        bytes.extend(vals.iter().flat_map(|v| v.to_le_bytes()));
        let out = cast_bytes::<f32>(&bytes[1..]);
        assert_eq!(&*out, &vals);
    }
}
