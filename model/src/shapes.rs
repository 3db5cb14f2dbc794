//! Building a model without allocating its weights: a VarBuilder backend that
//! hands out zero-stride tensors and records every requested name and shape.
//! Used to report the exact parameter count of the `paper` preset (2.9 B
//! parameters would be 12 GB of f32) and to list the checkpoint keys.

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use std::sync::{Arc, Mutex};

/// (parameter name, shape) pairs.
pub type Shapes = Vec<(String, Vec<usize>)>;

#[derive(Default, Clone)]
pub struct ShapeRecorder {
    pub seen: Arc<Mutex<Shapes>>,
}

impl SimpleBackend for ShapeRecorder {
    fn get(&self, s: Shape, name: &str, _h: candle_nn::Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        if let Ok(mut v) = self.seen.lock() {
            v.push((name.to_string(), s.dims().to_vec()));
        }
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }
    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("shape recorder: '{name}' requested without a shape")
    }
    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// Every parameter name and shape `build` requests, without allocating them.
pub fn record<T>(build: impl FnOnce(candle_nn::VarBuilder) -> Result<T>) -> Result<Vec<(String, Vec<usize>)>> {
    let rec = ShapeRecorder::default();
    let vb = candle_nn::VarBuilder::from_backend(Box::new(rec.clone()), DType::F32, Device::Cpu);
    build(vb)?;
    let mut v = rec.seen.lock().map(|v| v.clone()).unwrap_or_default();
    v.sort();
    Ok(v)
}
