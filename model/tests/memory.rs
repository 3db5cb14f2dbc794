//! Memory encoders and the stage-1 objective: shapes and unit keys, TBPTT
//! windows with carried state equal one pass over the episode, the
//! "w/o temporal modeling" switch really cuts the history, retrieval weights
//! and InfoNCE equal the equations written out, every parameter is trained
//! and L_bank falls.

use candle_core::{DType, Device, Tensor, D};
use candle_nn::{VarBuilder, VarMap};
use unimpa_model::mamba::init_ssm;
use unimpa_model::max_abs_diff;
use unimpa_model::memory::{
    bank_loss, info_nce, soft_retrieval_weights, Candidates, MemoryConfig, MemoryModel, Objective, Targets, Window,
};
use unimpa_model::train::{seeded_init, sorted_vars, AdamW};
use unimpa_model::Rng;

fn build(seed: u64) -> (VarMap, MemoryModel) {
    let cfg = MemoryConfig::tiny();
    let vm = VarMap::new();
    let m = MemoryModel::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    seeded_init(&vm, seed).unwrap();
    init_ssm(&vm, &cfg.mamba(), seed).unwrap();
    (vm, m)
}

fn randn(rng: &mut Rng, shape: &[usize], scale: f32) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = rng.normals(n).into_iter().map(|x| x * scale).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn window(cfg: &MemoryConfig, b: usize, t: usize, seed: u64) -> (Window, Targets) {
    let mut r = Rng::new(seed);
    let (v, tv, pd) = (cfg.views, cfg.visual_tokens(), cfg.patch_dim());
    let w = Window {
        features: randn(&mut r, &[b, t, v, cfg.feature_tokens, cfg.feature_dim], 1.0),
        patches: randn(&mut r, &[b, t, v, tv, pd], 0.3),
        history: randn(&mut r, &[b, t, cfg.history, cfg.action_dim], 1.0),
    };
    let tg = Targets {
        patches: randn(&mut r, &[b, t, v, tv, pd], 0.3),
        actions: randn(&mut r, &[b, t, cfg.chunk, cfg.action_dim], 1.0),
    };
    (w, tg)
}

#[test]
fn shapes_and_unit_keys() {
    let (_vm, m) = build(1);
    let cfg = &m.encoders.cfg;
    let (w, _) = window(cfg, 3, 5, 2);
    let (e, _) = m.encoders.forward(&w, None, true).unwrap();
    assert_eq!(e.keys_v.dims(), &[3, 5, cfg.views, cfg.d_m]);
    assert_eq!(e.keys_a.dims(), &[3, 5, cfg.d_m]);
    assert_eq!(e.values_v.dims(), &[3, 5, cfg.views, cfg.visual_tokens(), cfg.d_m]);
    assert_eq!(e.values_a.dims(), &[3, 5, cfg.history, cfg.d_m]);
    for k in [&e.keys_v, &e.keys_a] {
        let norms = k.sqr().unwrap().sum(D::Minus1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(norms.iter().all(|n| (n - 1.0).abs() < 1e-5), "{norms:?}");
    }
    // g_v / g_a (the frozen query encoders) give the stored keys.
    let kv0 = m.encoders.visual_key(1, &w.features.narrow(2, 1, 1).unwrap().squeeze(2).unwrap()).unwrap();
    assert!(max_abs_diff(&kv0, &e.keys_v.narrow(2, 1, 1).unwrap().squeeze(2).unwrap()).unwrap() < 1e-6);
    let ka = m.encoders.action_key(&w.history).unwrap();
    assert!(max_abs_diff(&ka, &e.keys_a).unwrap() < 1e-6);
    // The paper preset: 64 temporal tokens per view, 1408 -> 512 keys.
    let p = MemoryConfig::paper();
    assert_eq!((p.visual_tokens(), p.feature_dim, p.d_m, p.heads), (64, 1408, 512, 8));
    assert_eq!(MemoryConfig::small().visual_tokens(), 64);
}

#[test]
fn tbptt_windows_with_carried_state_equal_one_pass() {
    let (_vm, m) = build(3);
    let cfg = &m.encoders.cfg;
    let (w, _) = window(cfg, 2, 6, 4);
    let (full, _) = m.encoders.forward(&w, None, true).unwrap();
    let part = |x: &Tensor, s: usize, n: usize| x.narrow(1, s, n).unwrap();
    let w1 = Window { features: part(&w.features, 0, 4), patches: part(&w.patches, 0, 4), history: part(&w.history, 0, 4) };
    let w2 = Window { features: part(&w.features, 4, 2), patches: part(&w.patches, 4, 2), history: part(&w.history, 4, 2) };
    let (a, st) = m.encoders.forward(&w1, None, true).unwrap();
    let (b, _) = m.encoders.forward(&w2, Some(&st.detach()), true).unwrap();
    let joined = Tensor::cat(&[&a.values_v, &b.values_v], 1).unwrap();
    assert!(max_abs_diff(&joined, &full.values_v).unwrap() < 1e-5);
    let joined = Tensor::cat(&[&a.values_a, &b.values_a], 1).unwrap();
    assert!(max_abs_diff(&joined, &full.values_a).unwrap() < 1e-5);
    // Without the carried state, the second window's values differ.
    let (fresh, _) = m.encoders.forward(&w2, None, true).unwrap();
    assert!(max_abs_diff(&fresh.values_v, &b.values_v).unwrap() > 1e-3);
}

#[test]
fn without_temporal_modeling_a_value_ignores_the_past() {
    let (_vm, m) = build(5);
    let cfg = &m.encoders.cfg;
    let (w, _) = window(cfg, 1, 3, 6);
    // Change only the first timestep's image and history.
    let mut r = Rng::new(99);
    let mut w2 = w.clone();
    let p0 = randn(&mut r, &[1, 1, cfg.views, cfg.visual_tokens(), cfg.patch_dim()], 0.3);
    w2.patches = Tensor::cat(&[&p0, &w.patches.narrow(1, 1, 2).unwrap()], 1).unwrap();
    let h0 = randn(&mut r, &[1, 1, cfg.history, cfg.action_dim], 1.0);
    w2.history = Tensor::cat(&[&h0, &w.history.narrow(1, 1, 2).unwrap()], 1).unwrap();
    let last = |e: &unimpa_model::memory::Encoded| (e.values_v.narrow(1, 2, 1).unwrap(), e.values_a.narrow(1, 2, 1).unwrap());
    let (a, _) = m.encoders.forward(&w, None, false).unwrap();
    let (b, _) = m.encoders.forward(&w2, None, false).unwrap();
    assert!(max_abs_diff(&last(&a).0, &last(&b).0).unwrap() < 1e-6);
    assert!(max_abs_diff(&last(&a).1, &last(&b).1).unwrap() < 1e-6);
    let (a, _) = m.encoders.forward(&w, None, true).unwrap();
    let (b, _) = m.encoders.forward(&w2, None, true).unwrap();
    assert!(max_abs_diff(&last(&a).0, &last(&b).0).unwrap() > 1e-4);
    assert!(max_abs_diff(&last(&a).1, &last(&b).1).unwrap() > 1e-4);
}

#[test]
fn retrieval_weights_follow_the_equation_and_exclude_the_query() {
    let mut r = Rng::new(7);
    let n = 6;
    let keys = unimpa_model::memory::l2_normalize(&randn(&mut r, &[n, 5], 1.0)).unwrap();
    let k = keys.to_vec2::<f32>().unwrap();
    let seq = [0, 0, 0, 1, 1, 2];
    for cand in [Candidates::AllButSelf, Candidates::OtherSequences] {
        let w = soft_retrieval_weights(&keys, 0.1, &seq, cand).unwrap().to_vec2::<f32>().unwrap();
        for i in 0..n {
            let allowed: Vec<usize> =
                (0..n).filter(|&j| j != i && (cand == Candidates::AllButSelf || seq[j] != seq[i])).collect();
            let s = |j: usize| (0..5).map(|c| k[i][c] * k[j][c]).sum::<f32>() / 0.1;
            let z: f32 = allowed.iter().map(|&j| s(j).exp()).sum();
            for j in 0..n {
                let want = if allowed.contains(&j) { s(j).exp() / z } else { 0.0 };
                assert!((w[i][j] - want).abs() < 1e-5, "{cand:?} w[{i}][{j}] = {} want {want}", w[i][j]);
            }
        }
    }
}

#[test]
fn info_nce_equals_the_written_out_loss() {
    let mut r = Rng::new(8);
    let zv = unimpa_model::memory::l2_normalize(&randn(&mut r, &[4, 3], 1.0)).unwrap();
    let za = unimpa_model::memory::l2_normalize(&randn(&mut r, &[4, 3], 1.0)).unwrap();
    let got = info_nce(&zv, &za, 0.5).unwrap().to_scalar::<f32>().unwrap();
    let (v, a) = (zv.to_vec2::<f32>().unwrap(), za.to_vec2::<f32>().unwrap());
    let s = |i: usize, j: usize| (0..3).map(|c| v[i][c] * a[j][c]).sum::<f32>() / 0.5;
    let mut v2a = 0.0;
    let mut a2v = 0.0;
    for i in 0..4 {
        v2a -= (s(i, i).exp() / (0..4).map(|j| s(i, j).exp()).sum::<f32>()).ln();
        a2v -= (s(i, i).exp() / (0..4).map(|j| s(j, i).exp()).sum::<f32>()).ln();
    }
    let want = (v2a / 4.0 + a2v / 4.0) / 2.0;
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
}

#[test]
fn every_parameter_is_trained_and_the_bank_loss_falls() {
    let (vm, m) = build(9);
    let cfg = m.encoders.cfg.clone();
    let (w, tg) = window(&cfg, 2, 4, 10);
    let obj = Objective::default();
    let (e, _) = m.encoders.forward(&w, None, true).unwrap();
    let l = bank_loss(&m.encoders, &e, &tg, &obj).unwrap();
    let prop = m.proposer_loss(&e, &w.history, &tg.actions).unwrap();
    let grads = (&l.total + &prop).unwrap().backward().unwrap();
    let mut missing = Vec::new();
    for (name, var) in sorted_vars(&vm) {
        match grads.get(var.as_tensor()) {
            Some(g) if g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0 => {}
            _ => missing.push(name),
        }
    }
    assert!(missing.is_empty(), "no gradient for {missing:?}");
    let first = l.total.to_scalar::<f32>().unwrap();
    let mut opt = AdamW::new(&vm, 0.9, 0.95, 1e-8, 0.0).unwrap();
    let mut last = first;
    for _ in 0..40 {
        let (e, _) = m.encoders.forward(&w, None, true).unwrap();
        let l = bank_loss(&m.encoders, &e, &tg, &obj).unwrap();
        last = l.total.to_scalar::<f32>().unwrap();
        let g = l.total.backward().unwrap();
        opt.step(&g, 3e-3, Some(1.0)).unwrap();
    }
    assert!(last < 0.7 * first, "L_bank {first} -> {last}");
}

#[test]
fn switches_remove_their_terms() {
    let (vm, m) = build(11);
    let cfg = m.encoders.cfg.clone();
    let (w, tg) = window(&cfg, 2, 3, 12);
    let (e, _) = m.encoders.forward(&w, None, true).unwrap();
    let full = bank_loss(&m.encoders, &e, &tg, &Objective::default()).unwrap();
    let want = full.rec_visual + full.rec_action;
    assert!((full.rec - want).abs() < 1e-5);
    let total = full.total.to_scalar::<f32>().unwrap();
    assert!((total - (full.rec + full.ret + 0.5 * full.pair)).abs() < 1e-4);
    // w/o visual future recon: no gradient reaches the visual decoders.
    let obj = Objective { visual_recon: false, lambda_pair: 0.0, ..Objective::default() };
    let l = bank_loss(&m.encoders, &e, &tg, &obj).unwrap();
    assert!((l.rec - l.rec_action).abs() < 1e-6);
    let g = l.total.backward().unwrap();
    for (name, var) in sorted_vars(&vm) {
        let gn = g.get(var.as_tensor()).map(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()).unwrap_or(0.0);
        if name.contains(".decoder.") && name.contains("visual") {
            assert_eq!(gn, 0.0, "{name} got a gradient with visual_recon off");
        }
    }
    // w/o pairing: total = rec + ret.
    let obj = Objective { lambda_pair: 0.0, ..Objective::default() };
    let l = bank_loss(&m.encoders, &e, &tg, &obj).unwrap();
    assert!((l.total.to_scalar::<f32>().unwrap() - (l.rec + l.ret)).abs() < 1e-4);
}
