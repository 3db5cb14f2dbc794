//! The V-JEPA objective: mask invariants, gradients to every trainable
//! parameter (and none to the target encoder), EMA, and a loss that falls.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use unimpa_model::jepa::{ema_update, jepa_loss, multiblock_mask, sample_masks, MaskSpec};
use unimpa_model::train::{seeded_init, sorted_vars, AdamW};
use unimpa_model::vjepa::{VJepaConfig, VJepaEncoder, VJepaPredictor};
use unimpa_model::Rng;

#[test]
fn masks_partition_the_tokens_and_span_time() {
    let mut rng = Rng::new(1);
    for spec in MaskSpec::vjepa_default() {
        let m = multiblock_mask(&mut rng, 8, 8, &spec);
        let frac = m.iter().filter(|x| **x).count() as f64 / 64.0;
        assert!(frac > 0.0 && frac < 1.0, "{frac}");
        // One clip, two tubelets: the same spatial cells masked in both.
        let ids = sample_masks(&mut rng, 1, (2, 8, 8), &spec, 4);
        let (c, t) = (&ids.context[0], &ids.target[0]);
        assert_eq!(c.len() + t.len(), 128);
        assert!(c.len() >= 4);
        assert!(c.iter().all(|i| !t.contains(i)));
        for &i in t {
            let other = if i < 64 { i + 64 } else { i - 64 };
            assert!(t.contains(&other), "target {i} is not a tube through time");
        }
        // A batch is rectangular (cut to the minimum) and keeps the sets disjoint.
        let ids = sample_masks(&mut rng, 5, (1, 8, 8), &spec, 4);
        assert!(ids.context.iter().all(|r| r.len() == ids.context[0].len()));
        assert!(ids.target.iter().all(|r| r.len() == ids.target[0].len()));
        for (c, t) in ids.context.iter().zip(&ids.target) {
            assert!(c.iter().all(|i| !t.contains(i) && *i < 64));
        }
    }
}

struct Jepa {
    online: VarMap,
    target_vm: VarMap,
    enc: VJepaEncoder,
    pred: VJepaPredictor,
    target: VJepaEncoder,
}

fn build() -> Jepa {
    let cfg = VJepaConfig::preset("tiny").unwrap();
    let dev = Device::Cpu;
    let online = VarMap::new();
    let vb = VarBuilder::from_varmap(&online, DType::F32, &dev);
    let enc = VJepaEncoder::new(&cfg, vb.pp("encoder")).unwrap();
    let pred = VJepaPredictor::new(&cfg, vb.pp("predictor")).unwrap();
    seeded_init(&online, 2).unwrap();
    for (n, v) in sorted_vars(&online) {
        if n.ends_with("mask_tokens") {
            v.set(&Tensor::randn(0f32, 0.02, v.shape(), &dev).unwrap()).unwrap();
        }
    }
    let target_vm = VarMap::new();
    let target = VJepaEncoder::new(&cfg, VarBuilder::from_varmap(&target_vm, DType::F32, &dev).pp("encoder")).unwrap();
    let enc_vars: Vec<_> = sorted_vars(&online).into_iter().filter(|(n, _)| n.starts_with("encoder.")).collect();
    ema_update(&sorted_vars(&target_vm), &enc_vars, 0.0).unwrap();
    Jepa { online, target_vm, enc, pred, target }
}

fn batch(rng: &mut Rng, b: usize) -> (Tensor, Vec<unimpa_model::jepa::MaskedIds>) {
    let x = Tensor::from_vec(rng.normals(b * 2 * 3 * 32 * 32), (b, 2, 3, 32, 32), &Device::Cpu).unwrap();
    let masks = MaskSpec::vjepa_default().iter().map(|s| sample_masks(rng, b, (1, 4, 4), s, 2)).collect();
    (x, masks)
}

#[test]
fn every_trainable_parameter_gets_a_gradient_and_the_target_none() {
    let j = build();
    let mut rng = Rng::new(3);
    let (x, masks) = batch(&mut rng, 3);
    let (loss, targets) = jepa_loss(&j.enc, &j.pred, &j.target, &x, &masks, None).unwrap();
    assert_eq!(targets.dims(), &[3, 16, 48]);
    let g = loss.backward().unwrap();
    for (name, v) in sorted_vars(&j.online) {
        let gr = g.get(v.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let n = gr.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(n.is_finite() && n > 0.0, "{name}: |grad|^2 = {n}");
    }
    for (name, v) in sorted_vars(&j.target_vm) {
        assert!(g.get(v.as_tensor()).is_none(), "target encoder '{name}' must not be trained");
    }
}

#[test]
fn ema_moves_the_target_by_the_momentum() {
    let j = build();
    let online: Vec<_> = sorted_vars(&j.online).into_iter().filter(|(n, _)| n.starts_with("encoder.")).collect();
    let target = sorted_vars(&j.target_vm);
    let before = target[0].1.as_tensor().copy().unwrap();
    online[0].1.set(&(online[0].1.as_tensor() + 1.0).unwrap()).unwrap();
    ema_update(&target, &online, 0.75).unwrap();
    let moved = (target[0].1.as_tensor() - &before).unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap();
    assert!((moved - 0.25).abs() < 1e-5, "{moved}");
    ema_update(&target, &online, 1.0).unwrap();
    let again = (target[0].1.as_tensor() - &before).unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap();
    assert!((again - 0.25).abs() < 1e-5);
}

#[test]
fn jepa_loss_falls_on_a_fixed_batch() {
    let j = build();
    let mut opt = AdamW::new(&j.online, 0.9, 0.999, 1e-8, 0.0).unwrap();
    let enc_vars: Vec<_> = sorted_vars(&j.online).into_iter().filter(|(n, _)| n.starts_with("encoder.")).collect();
    let target = sorted_vars(&j.target_vm);
    let mut rng = Rng::new(4);
    let (x, masks) = batch(&mut rng, 4);
    let mut losses = Vec::new();
    for _ in 0..100 {
        let (loss, _) = jepa_loss(&j.enc, &j.pred, &j.target, &x, &masks, None).unwrap();
        losses.push(loss.to_scalar::<f32>().unwrap());
        opt.step(&loss.backward().unwrap(), 3e-3, Some(1.0)).unwrap();
        ema_update(&target, &enc_vars, 0.99).unwrap();
    }
    // 60 steps gave 0.70-0.72x depending on the build (float order); 100 leave a margin.
    assert!(losses[99] < 0.7 * losses[0], "{losses:?}");
}

#[test]
fn variance_hinge_penalises_only_collapsed_channels() {
    use unimpa_model::jepa::variance_hinge;
    let dev = Device::Cpu;
    // Every channel spread with std ~1: no penalty at gamma 0.5.
    let z = Tensor::randn(0f32, 1.0, (256, 8), &dev).unwrap();
    assert_eq!(variance_hinge(&z, 0.5).unwrap().to_scalar::<f32>().unwrap(), 0.0);
    // Identical rows: std 0, penalty gamma - sqrt(1e-4) = 0.49.
    let c = Tensor::ones((16, 8), DType::F32, &dev).unwrap();
    let v = variance_hinge(&c, 0.5).unwrap().to_scalar::<f32>().unwrap();
    assert!((v - 0.49).abs() < 1e-4, "{v}");
    // Per group: two groups that differ from each other but not inside are still collapsed.
    use unimpa_model::jepa::grouped_variance_hinge;
    let two = Tensor::cat(&[&c, &(c.clone() * 5.0).unwrap()], 0).unwrap();
    let mixed = variance_hinge(&two, 0.5).unwrap().to_scalar::<f32>().unwrap();
    let grouped = grouped_variance_hinge(&two, 0.5, &[[0usize; 16], [1usize; 16]].concat()).unwrap().to_scalar::<f32>().unwrap();
    assert!(mixed < 0.01 && (grouped - 0.49).abs() < 1e-4, "{mixed} {grouped}");
    // The plain loss plus the term still trains every parameter.
    let j = build();
    let mut rng = Rng::new(9);
    let (x, masks) = batch(&mut rng, 4);
    let (plain, _) = jepa_loss(&j.enc, &j.pred, &j.target, &x, &masks, None).unwrap();
    let (reg, _) = jepa_loss(&j.enc, &j.pred, &j.target, &x, &masks, Some((1.0, 10.0, &[0, 0, 1, 1]))).unwrap();
    let (p, r) = (plain.to_scalar::<f32>().unwrap(), reg.to_scalar::<f32>().unwrap());
    assert!(r > p + 5.0, "a target std of 10 must cost about 10 - std: {p} -> {r}");
    let g = reg.backward().unwrap();
    assert!(sorted_vars(&j.online).iter().all(|(_, v)| g.get(v.as_tensor()).is_some()));
}
