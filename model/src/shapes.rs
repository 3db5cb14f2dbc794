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

/// A VarBuilder backend that creates each weight once, seeded by its name
/// (uniform +-1/sqrt(fan_in) for matrices, the layer's constant init
/// otherwise), with no Var and no second copy: how the benchmark builds the
/// 13 GB `paper` preset within 24 GB.
pub struct RandomWeights {
    pub seed: u64,
}

impl SimpleBackend for RandomWeights {
    fn get(&self, s: Shape, name: &str, h: candle_nn::Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let dims = s.dims().to_vec();
        if let (candle_nn::Init::Const(c), true) = (h, dims.len() < 2) {
            return Tensor::full(c as f32, s, dev)?.to_dtype(dtype);
        }
        let key = crate::fnv1a(crate::FNV_OFFSET, name.as_bytes());
        let mut rng = crate::Rng::derive(self.seed, key, 0);
        let fan_in: usize = dims.iter().skip(1).product::<usize>().max(1);
        let b = 1.0 / (fan_in as f64).sqrt();
        let v: Vec<f32> = (0..s.elem_count()).map(|_| ((rng.uniform() * 2.0 - 1.0) * b) as f32).collect();
        Tensor::from_vec(v, s, dev)?.to_dtype(dtype)
    }
    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("random weights: '{name}' requested without a shape")
    }
    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}
