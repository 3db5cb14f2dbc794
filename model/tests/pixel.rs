//! The pixel head: the paper's sizes, the gate really gates L_pix (no
//! gradient from closed frames), every parameter trains when open, the
//! loss falls, and the retrieved memory changes the prediction.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use unimpa_model::pixel::{pixel_loss, PixelConfig, PixelHead};
use unimpa_model::train::{seeded_init, sorted_vars, AdamW};
use unimpa_model::Rng;

fn tiny() -> PixelConfig {
    PixelConfig { world_width: 12, world_tokens: 4, memory_dim: 8, width: 16, layers: 2, heads: 2, image_size: 16, patch_size: 4 }
}

fn randn(r: &mut Rng, shape: &[usize]) -> Tensor {
    Tensor::from_vec(r.normals(shape.iter().product()), shape, &Device::Cpu).unwrap()
}

#[test]
fn paper_sizes() {
    let c = PixelConfig::paper();
    assert_eq!((c.queries(), c.layers, c.heads, c.patch_size, c.image_size, c.patch_dim()), (64, 4, 8, 32, 256, 3072));
}

#[test]
fn gate_gradients_and_a_falling_loss() {
    let cfg = tiny();
    let vm = VarMap::new();
    let h = PixelHead::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    seeded_init(&vm, 3).unwrap();
    let mut r = Rng::new(4);
    let z = randn(&mut r, &[2, 4, 12]);
    let u = randn(&mut r, &[2, 5, 8]);
    let target = randn(&mut r, &[2, 16, 48]);
    let pred = h.forward(&z, &u).unwrap();
    assert_eq!(pred.dims(), &[2, 16, 48]);
    // The retrieved memory matters.
    let other = h.forward(&z, &randn(&mut r, &[2, 5, 8])).unwrap();
    assert!((&pred - &other).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 1e-4);
    // Closed gate: zero loss, no gradient anywhere.
    let closed = Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap();
    let l0 = pixel_loss(&pred, &target, &closed).unwrap();
    assert_eq!(l0.to_scalar::<f32>().unwrap(), 0.0);
    let g0 = l0.backward().unwrap();
    for (name, v) in sorted_vars(&vm) {
        let s = g0.get(v.as_tensor()).map_or(0.0, |g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap());
        assert_eq!(s, 0.0, "{name} got a gradient through a closed gate");
    }
    // One open frame: half the mean L1 of that frame.
    let half = Tensor::from_vec(vec![1.0f32, 0.0], 2, &Device::Cpu).unwrap();
    let l1 = pixel_loss(&pred, &target, &half).unwrap().to_scalar::<f32>().unwrap();
    let f0 = (pred.narrow(0, 0, 1).unwrap() - target.narrow(0, 0, 1).unwrap()).unwrap().abs().unwrap().mean_all().unwrap();
    assert!((l1 - f0.to_scalar::<f32>().unwrap() / 2.0).abs() < 1e-6);
    // Open gate: every parameter trains and the loss falls.
    let open = Tensor::ones(2, DType::F32, &Device::Cpu).unwrap();
    let l = pixel_loss(&pred, &target, &open).unwrap();
    let g = l.backward().unwrap();
    for (name, v) in sorted_vars(&vm) {
        assert!(
            g.get(v.as_tensor()).is_some_and(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0),
            "{name}"
        );
    }
    let first = l.to_scalar::<f32>().unwrap();
    let mut opt = AdamW::new(&vm, 0.9, 0.95, 1e-8, 0.0).unwrap();
    let mut last = first;
    for _ in 0..60 {
        let l = pixel_loss(&h.forward(&z, &u).unwrap(), &target, &open).unwrap();
        last = l.to_scalar::<f32>().unwrap();
        opt.step(&l.backward().unwrap(), 3e-3, Some(1.0)).unwrap();
    }
    assert!(last < 0.7 * first, "L_pix {first} -> {last}");
}
