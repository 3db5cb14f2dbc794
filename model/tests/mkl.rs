//! With `--features mkl`: candle's f16 matmul goes through the crate's `hgemm_` shim (MKL 2020.4
//! has none) and must equal the f32 product, plain and with a transposed operand.
#![cfg(feature = "mkl")]

use candle_core::{DType, Device, Tensor};

fn randn(shape: (usize, usize), seed: u64) -> Tensor {
    let mut r = unimpa_model::Rng::new(seed);
    Tensor::from_vec(r.normals(shape.0 * shape.1), shape, &Device::Cpu).unwrap()
}

#[test]
fn f16_matmul_through_the_hgemm_shim_equals_f32() {
    let (a, b) = (randn((5, 7), 1), randn((7, 3), 2));
    let want = a.matmul(&b).unwrap();
    let cases = [
        (a.clone(), b.clone()),
        (a.t().unwrap().contiguous().unwrap().t().unwrap(), b.clone()),
        (a.clone(), b.t().unwrap().contiguous().unwrap().t().unwrap()),
    ];
    for (i, (x, y)) in cases.iter().enumerate() {
        let got = x.to_dtype(DType::F16).unwrap().matmul(&y.to_dtype(DType::F16).unwrap()).unwrap();
        let d = (got.to_dtype(DType::F32).unwrap() - &want).unwrap().abs().unwrap().max_keepdim(1).unwrap();
        let m = d.flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(m < 2e-2, "case {i}: f16 product differs from f32 by {m}");
    }
}
