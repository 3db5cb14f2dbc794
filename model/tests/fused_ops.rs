//! The fused kernels (`unimpa_model::fused`) against the compositions of primitive candle ops
//! they replace: forward values and gradients to <= 1e-5 (relative to the largest magnitude),
//! and a central finite-difference check of the hand-written backward passes.

use candle_core::{DType, Device, IndexOp, Tensor, Var, D};
use unimpa_model::fused::{self, reference};

/// Deterministic uniform values in [-scale, scale) (a small LCG; no global RNG in tests).
fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

fn tensor(shape: &[usize], seed: u64, scale: f32) -> Tensor {
    let n = shape.iter().product();
    Tensor::from_vec(values(n, seed, scale), shape, &Device::Cpu).unwrap()
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_dtype(DType::F32).unwrap().to_vec1().unwrap()
}

/// max |a - b| / max(|b|, 1e-6)
fn rel(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    let (a, b) = (flat(a), flat(b));
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    a.iter().zip(&b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

/// Loss `sum(y * r)` with a fixed random `r`, so every output element carries gradient.
fn loss(y: &Tensor, seed: u64) -> Tensor {
    let r = tensor(y.dims(), seed, 1.0);
    (y * r).unwrap().sum_all().unwrap()
}

fn loss_f64(y: &Tensor, seed: u64) -> f64 {
    let r = values(y.elem_count(), seed, 1.0);
    flat(y).iter().zip(&r).map(|(a, b)| *a as f64 * *b as f64).sum()
}

/// Runs `f` on fresh variables made from `inputs` (fused and reference), compares the outputs and
/// every input's gradient, then checks the fused gradients against central differences at a
/// few coordinates of each input.
fn check(name: &str, inputs: &[Tensor], fused: impl Fn(&[Tensor]) -> Tensor, reference: impl Fn(&[Tensor]) -> Tensor) {
    let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let yf = fused(&ts);
    let yr = reference(&ts);
    let e = rel(&yf, &yr);
    assert!(e <= 1e-5, "{name}: forward differs from the composition by {e:e}");
    let gf = loss(&yf, 99).backward().unwrap();
    let gr = loss(&yr, 99).backward().unwrap();
    for (i, v) in vars.iter().enumerate() {
        let a = gf.get(v.as_tensor()).unwrap_or_else(|| panic!("{name}: no fused gradient for input {i}"));
        let b = gr.get(v.as_tensor()).unwrap_or_else(|| panic!("{name}: no reference gradient for input {i}"));
        let e = rel(a, b);
        assert!(e <= 1e-5, "{name}: gradient of input {i} differs from the composition by {e:e}");
        // Finite differences on the fused forward.
        let g = flat(a);
        let n = inputs[i].elem_count();
        let gmax = g.iter().fold(0f32, |m, v| m.max(v.abs())) as f64;
        for k in [0, n / 3, n / 2, n - 1] {
            let h = 1e-2f32;
            let at = |delta: f32| -> f64 {
                let mut x = flat(&inputs[i]);
                x[k] += delta;
                let mut args = inputs.to_vec();
                args[i] = Tensor::from_vec(x, inputs[i].dims(), &Device::Cpu).unwrap();
                loss_f64(&fused(&args), 99)
            };
            let fd = (at(h) - at(-h)) / (2.0 * h as f64);
            let err = (fd - g[k] as f64).abs() / gmax.max(1e-3);
            assert!(err < 2e-3, "{name}: input {i}[{k}]: analytic {} vs finite difference {fd} ({err:e})", g[k]);
        }
    }
}

#[test]
fn rms_norm_matches_the_composition_and_finite_differences() {
    let x = tensor(&[3, 5, 24], 1, 2.0);
    let w = tensor(&[24], 2, 1.0);
    check(
        "rms_norm",
        &[x.clone(), w],
        |t| fused::rms_norm(&t[0], &t[1], 1e-6).unwrap(),
        |t| reference::rms_normalize(&t[0], 1e-6).unwrap().broadcast_mul(&t[1]).unwrap(),
    );
    check(
        "rms_normalize",
        &[x],
        |t| fused::rms_normalize(&t[0], 1e-6).unwrap(),
        |t| reference::rms_normalize(&t[0], 1e-6).unwrap(),
    );
}

#[test]
fn layer_norm_matches_the_composition_and_finite_differences() {
    let x = (tensor(&[4, 7, 32], 3, 2.0) + 0.5).unwrap();
    check(
        "layer_norm",
        &[x, tensor(&[32], 4, 1.0), tensor(&[32], 5, 0.5)],
        |t| fused::layer_norm(&t[0], &t[1], &t[2], 1e-5).unwrap(),
        |t| reference::layer_norm(&t[0], &t[1], &t[2], 1e-5).unwrap(),
    );
}

#[test]
fn gelu_and_geglu_match_the_composition_and_finite_differences() {
    let a = tensor(&[6, 40], 6, 4.0);
    let b = tensor(&[6, 40], 7, 2.0);
    check("gelu_tanh", &[a.clone()], |t| fused::gelu_tanh(&t[0]).unwrap(), |t| reference::gelu_tanh(&t[0]).unwrap());
    check("geglu", &[a, b], |t| fused::geglu(&t[0], &t[1]).unwrap(), |t| (reference::gelu_tanh(&t[0]).unwrap() * &t[1]).unwrap());
}

#[test]
fn softmax_and_masked_softmax_match_the_composition_and_finite_differences() {
    let x = tensor(&[2, 3, 4, 9], 8, 3.0);
    check(
        "softmax",
        &[x.clone()],
        |t| fused::softmax_last_dim(&t[0]).unwrap(),
        |t| candle_nn::ops::softmax(&t[0], D::Minus1).unwrap(),
    );
    // A causal-style mask [B, 1, T, S] with -inf entries, broadcast over the 3 heads.
    let mut m = vec![0f32; 2 * 4 * 9];
    for (i, v) in m.iter_mut().enumerate() {
        let (t, s) = ((i / 9) % 4, i % 9);
        if s > t + 5 {
            *v = f32::NEG_INFINITY;
        } else if (i / 36) == 1 && s == 0 {
            *v = -2.5;
        }
    }
    let mask = Tensor::from_vec(m, (2, 1, 4, 9), &Device::Cpu).unwrap();
    let ms = mask.clone();
    let y = fused::masked_softmax(&x, &mask).unwrap();
    // Masked entries are exactly zero and rows sum to one.
    let yv = flat(&y);
    assert_eq!(yv[8], 0.0, "a -inf mask entry must give probability 0");
    for r in yv.chunks(9) {
        assert!((r.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }
    // The finite-difference probe avoids -inf cells by construction (k = 0, n/3, n/2, n-1 are
    // unmasked or zero-probability, where both sides agree on a zero gradient).
    check(
        "masked_softmax",
        &[x],
        move |t| fused::masked_softmax(&t[0], &mask).unwrap(),
        move |t| candle_nn::ops::softmax(&t[0].broadcast_add(&ms).unwrap(), D::Minus1).unwrap(),
    );
}

#[test]
fn attention_core_matches_the_composition() {
    let (q, k, v) = (tensor(&[2, 2, 5, 8], 10, 1.0), tensor(&[2, 2, 7, 8], 11, 1.0), tensor(&[2, 2, 7, 8], 12, 1.0));
    let mask = tensor(&[2, 2, 5, 7], 13, 1.0);
    check(
        "attention",
        &[q, k, v],
        |t| fused::attention(&t[0], &t[1], &t[2], Some(&mask), 0.35).unwrap(),
        |t| {
            let s = (&t[0] * 0.35).unwrap().matmul(&t[1].t().unwrap()).unwrap().broadcast_add(&mask).unwrap();
            candle_nn::ops::softmax(&s, D::Minus1).unwrap().matmul(&t[2]).unwrap()
        },
    );
}

#[test]
fn bad_shapes_are_errors_and_other_dtypes_use_the_composition() {
    let x = tensor(&[2, 3, 4, 9], 8, 3.0);
    let bad = Tensor::zeros((2, 1, 4, 8), DType::F32, &Device::Cpu).unwrap();
    let e = fused::masked_softmax(&x, &bad).unwrap_err().to_string();
    assert!(e.contains("does not broadcast"), "{e}");
    let w = Tensor::ones(5, DType::F32, &Device::Cpu).unwrap();
    let e = fused::rms_norm(&tensor(&[2, 4], 1, 1.0), &w, 1e-6).unwrap_err().to_string();
    assert!(e.contains("weight has 5 elements"), "{e}");
    // f64 and non-contiguous inputs.
    let x64 = tensor(&[3, 16], 9, 1.0).to_dtype(DType::F64).unwrap();
    let a = fused::rms_normalize(&x64, 1e-6).unwrap();
    assert_eq!(a.dtype(), DType::F64);
    assert_eq!(rel(&a, &reference::rms_normalize(&x64, 1e-6).unwrap()), 0.0);
    let xt = tensor(&[16, 3], 9, 1.0).t().unwrap();
    assert!(rel(&fused::softmax_last_dim(&xt).unwrap(), &candle_nn::ops::softmax(&xt, D::Minus1).unwrap()) <= 1e-6);
}

/// The AdamW update written with tensor ops (the optimizer before the fused step).
fn adamw_reference(theta: &Tensor, m: &Tensor, v: &Tensor, g: &Tensor, t: i32, lr: f64, wd: f64, factor: f64) -> [Tensor; 3] {
    let (b1, b2, eps) = (0.9, 0.999, 1e-8);
    let g = (g * factor).unwrap();
    let m = ((m * b1).unwrap() + (&g * (1.0 - b1)).unwrap()).unwrap();
    let v = ((v * b2).unwrap() + (g.sqr().unwrap() * (1.0 - b2)).unwrap()).unwrap();
    let upd =
        (&m / (1.0 - b1.powi(t))).unwrap().div(&((&v / (1.0 - b2.powi(t))).unwrap().sqrt().unwrap() + eps).unwrap()).unwrap();
    let theta = ((theta * (1.0 - lr * wd)).unwrap() - (upd * lr).unwrap()).unwrap();
    [theta, m, v]
}

#[test]
fn fused_adamw_equals_the_tensor_op_update() {
    let theta = tensor(&[12, 9], 20, 1.0);
    let (mut rt, mut rm, mut rv) = (theta.clone(), theta.zeros_like().unwrap(), theta.zeros_like().unwrap());
    let var = Var::from_tensor(&theta).unwrap();
    let (m, v) = (theta.zeros_like().unwrap(), theta.zeros_like().unwrap());
    for t in 1..=4 {
        let g = tensor(&[12, 9], 30 + t as u64, 0.5);
        let (lr, wd, factor) = (1e-2, 1e-2, if t == 2 { 0.3 } else { 1.0 });
        [rt, rm, rv] = adamw_reference(&rt, &rm, &rv, &g, t, lr, wd, factor);
        let step = fused::AdamWStep {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            c1: 1.0 - 0.9f64.powi(t),
            c2: 1.0 - 0.999f64.powi(t),
            eps: 1e-8,
            decay: 1.0 - lr * wd,
            factor,
        };
        fused::adamw_update(var.as_tensor(), &g, &m, &v, &step).unwrap();
    }
    assert!(rel(var.as_tensor(), &rt) <= 1e-6, "theta: {:e}", rel(var.as_tensor(), &rt));
    assert!(rel(&m, &rm) <= 1e-6, "m: {:e}", rel(&m, &rm));
    assert!(rel(&v, &rv) <= 1e-5, "v: {:e}", rel(&v, &rv));
    // The parameters moved (the test would pass trivially on a no-op otherwise).
    assert!(rel(var.as_tensor(), &theta) > 1e-3);
    // A non-contiguous variable is refused, not silently copied.
    let e = fused::adamw_update(
        &var.as_tensor().t().unwrap(),
        &g_t(),
        &m,
        &v,
        &fused::AdamWStep { lr: 0.1, beta1: 0.9, beta2: 0.999, c1: 0.1, c2: 0.001, eps: 1e-8, decay: 1.0, factor: 1.0 },
    );
    assert!(e.unwrap_err().to_string().contains("contiguous"));
    let g = tensor(&[12, 9], 40, 0.5);
    assert!((fused::sum_sq(&g).unwrap() - g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() as f64).abs() < 1e-3);
}

fn g_t() -> Tensor {
    tensor(&[9, 12], 41, 0.5)
}

#[test]
fn rope_matches_the_composition_and_finite_differences() {
    // The real tables (positions per batch row, [B, 1, T, Dh]) and arbitrary ones shared
    // over the batch ([1, 1, T, Dh]; the kernel must not rely on the duplicated halves).
    let rope = unimpa_model::nn::Rope::new(16, 64, 10_000.0, &Device::Cpu).unwrap();
    let pos: Vec<u32> = (0..2 * 5).map(|i| (i * 7 % 60) as u32).collect();
    let (cos, sin) = rope.tables(&pos, 2, 5).unwrap();
    let x = tensor(&[2, 3, 5, 16], 21, 2.0);
    for (name, c, s) in
        [("rope", cos, sin), ("rope shared tables", tensor(&[1, 1, 5, 16], 22, 1.0), tensor(&[1, 1, 5, 16], 23, 1.0))]
    {
        check(name, &[x.clone()], |t| fused::rope(&t[0], &c, &s).unwrap(), |t| reference::rope(&t[0], &c, &s).unwrap());
    }
    // Mismatched tables are an error naming the shapes.
    let e = fused::rope(&x, &tensor(&[2, 1, 4, 16], 1, 1.0), &tensor(&[2, 1, 4, 16], 2, 1.0)).unwrap_err().to_string();
    assert!(e.contains("fused-rope") && e.contains("[2, 1, 4, 16]"), "{e}");
}

#[test]
fn broadcast_adds_and_the_adaptive_modulation_match_the_composition_and_finite_differences() {
    // A bias [D] over [B, T, D] and a position table [T, D] over [N, T, D].
    let x = tensor(&[3, 5, 8], 21, 2.0);
    check(
        "add_trailing bias",
        &[x.clone(), tensor(&[8], 22, 1.0)],
        |t| fused::add_trailing(&t[0], &t[1]).unwrap(),
        |t| t[0].broadcast_add(&t[1]).unwrap(),
    );
    check(
        "add_trailing table",
        &[x.clone(), tensor(&[5, 8], 23, 1.0)],
        |t| fused::add_trailing(&t[0], &t[1]).unwrap(),
        |t| t[0].broadcast_add(&t[1]).unwrap(),
    );
    // pi0.5's [B, 1, D] scale, shift and gate.
    let rows = |seed| tensor(&[3, 1, 8], seed, 0.8);
    check(
        "modulate",
        &[x.clone(), rows(24), rows(25)],
        |t| fused::modulate(&t[0], &t[1], &t[2]).unwrap(),
        |t| reference::modulate(&t[0], &t[1], &t[2]).unwrap(),
    );
    check(
        "gated_residual",
        &[x.clone(), tensor(&[3, 5, 8], 26, 1.5), rows(27)],
        |t| fused::gated_residual(&t[0], &t[1], &t[2]).unwrap(),
        |t| reference::gated_residual(&t[0], &t[1], &t[2]).unwrap(),
    );
    // The composition written out, so the reference is not the code under test.
    let (xs, sc, sh) = (flat(&x), flat(&rows(24)), flat(&rows(25)));
    let y = flat(&fused::modulate(&x, &rows(24), &rows(25)).unwrap());
    let (b, t, d) = (2, 4, 6); // element [2, 4, 6]
    let (i, r) = ((b * 5 + t) * 8 + d, b * 8 + d);
    assert!((y[i] - (xs[i] * (1.0 + sc[r]) + sh[r])).abs() < 1e-6);
    // Shapes the kernels do not cover take the broadcast ops and give the same numbers.
    let full_gate = tensor(&[3, 5, 8], 28, 1.0);
    let g = fused::gated_residual(&x, &x, &full_gate).unwrap();
    assert_eq!(rel(&g, &(&x + x.mul(&full_gate).unwrap()).unwrap()), 0.0);
    let lead = tensor(&[3, 1, 1], 29, 1.0);
    assert_eq!(rel(&fused::add_trailing(&x, &lead).unwrap(), &x.broadcast_add(&lead).unwrap()), 0.0);
}

#[test]
fn fused_linear_matches_candle_nn_linear_with_and_without_bias() {
    use candle_core::Module;
    let w = tensor(&[6, 8], 31, 0.5);
    let b = tensor(&[6], 32, 0.5);
    for (name, x) in
        [("2-d", tensor(&[7, 8], 33, 1.0)), ("3-d", tensor(&[2, 7, 8], 34, 1.0)), ("4-d", tensor(&[2, 3, 4, 8], 35, 1.0))]
    {
        check(
            &format!("linear {name} + bias"),
            &[x.clone(), w.clone(), b.clone()],
            |t| fused::linear(&t[0], &t[1], Some(&t[2])).unwrap(),
            |t| candle_nn::Linear::new(t[1].clone(), Some(t[2].clone())).forward(&t[0]).unwrap(),
        );
        check(
            &format!("linear {name}"),
            &[x.clone(), w.clone()],
            |t| fused::linear(&t[0], &t[1], None).unwrap(),
            |t| candle_nn::Linear::new(t[1].clone(), None).forward(&t[0]).unwrap(),
        );
    }
    // An input of the wrong width is an error naming the shapes.
    let e = fused::linear(&tensor(&[2, 7], 37, 1.0), &w, Some(&b)).unwrap_err().to_string();
    assert!(e.contains("[2, 7]") && e.contains("[6, 8]"), "{e}");
    // A non-contiguous input (a transposed view) gives the same numbers.
    let xt = tensor(&[2, 8, 7], 36, 1.0).transpose(1, 2).unwrap();
    let y = fused::linear(&xt, &w, Some(&b)).unwrap();
    let r = candle_nn::Linear::new(w.clone(), Some(b.clone())).forward(&xt.contiguous().unwrap()).unwrap();
    assert!(rel(&y, &r) <= 1e-6);
}

/// Grouped-query attention written out: K/V heads repeated to the query heads, primitive ops.
fn attention_composed(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, scale: f64) -> Tensor {
    let (h, hkv) = (q.dim(1).unwrap(), k.dim(1).unwrap());
    let idx: Vec<u32> = (0..h as u32).map(|i| i / (h / hkv) as u32).collect();
    let idx = Tensor::from_vec(idx, h, &Device::Cpu).unwrap();
    let (k, v) = (k.index_select(&idx, 1).unwrap(), v.index_select(&idx, 1).unwrap());
    let mut s = (q.matmul(&k.t().unwrap()).unwrap() * scale).unwrap();
    if let Some(m) = mask {
        s = s.broadcast_add(m).unwrap();
    }
    candle_nn::ops::softmax(&s, D::Minus1).unwrap().matmul(&v).unwrap()
}

#[test]
fn grouped_query_attention_matches_the_composition_and_finite_differences() {
    // 4 query heads on 2 K/V heads, 3 queries, 5 keys; the mask hides keys per batch row and query.
    let (q, k, v) = (tensor(&[2, 4, 3, 4], 41, 1.0), tensor(&[2, 2, 5, 4], 42, 1.0), tensor(&[2, 2, 5, 4], 43, 1.0));
    let mut m = vec![0f32; 2 * 3 * 5];
    for (i, slot) in m.iter_mut().enumerate() {
        let (bi, t, s) = (i / 15, (i / 5) % 3, i % 5);
        if s > t + 2 || (bi == 1 && s == 0) {
            *slot = -1e30;
        }
    }
    let mask = Tensor::from_vec(m, (2, 1, 3, 5), &Device::Cpu).unwrap();
    let scale = 0.5;
    check(
        "attention_gqa masked",
        &[q.clone(), k.clone(), v.clone()],
        |t| fused::attention_gqa(&t[0], &t[1], &t[2], Some(&mask), scale).unwrap(),
        |t| attention_composed(&t[0], &t[1], &t[2], Some(&mask), scale),
    );
    // No mask, one K/V head per query head (the vision tower); a mask shared by the batch.
    let k4 = tensor(&[2, 4, 5, 4], 44, 1.0);
    check(
        "attention_gqa plain",
        &[q.clone(), k4.clone(), k4.affine(0.5, 0.1).unwrap()],
        |t| fused::attention_gqa(&t[0], &t[1], &t[2], None, scale).unwrap(),
        |t| attention_composed(&t[0], &t[1], &t[2], None, scale),
    );
    let shared = mask.narrow(0, 1, 1).unwrap();
    let a = fused::attention_gqa(&q, &k, &v, Some(&shared), scale).unwrap();
    assert!(rel(&a, &attention_composed(&q, &k, &v, Some(&shared), scale)) <= 1e-5);
    // The reference composition (the fallback) agrees, and a hidden key gets no gradient.
    assert!(rel(&a, &reference::attention_gqa(&q, &k, &v, Some(&shared), scale).unwrap()) <= 1e-5);
    let kv = Var::from_tensor(&k).unwrap();
    let g = loss(&fused::attention_gqa(&q, kv.as_tensor(), &v, Some(&mask), scale).unwrap(), 5).backward().unwrap();
    let dk4 = g.get(kv.as_tensor()).unwrap().i((1, .., 0, ..)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(dk4.len() == 8 && dk4.iter().all(|v| *v == 0.0), "batch row 1 hides key 0 from every query: {dk4:?}");
    // A second backward over the same graph (the kept probabilities are gone: recomputed) gives
    // the same gradients.
    let qv = Var::from_tensor(&q).unwrap();
    let l = loss(&fused::attention_gqa(qv.as_tensor(), &k, &v, Some(&mask), scale).unwrap(), 6);
    let (g1, g2) = (l.backward().unwrap(), l.backward().unwrap());
    assert_eq!(rel(g1.get(qv.as_tensor()).unwrap(), g2.get(qv.as_tensor()).unwrap()), 0.0);
    // Shapes that do not fit are errors naming them.
    let e = fused::attention_gqa(&q, &tensor(&[2, 3, 5, 4], 45, 1.0), &tensor(&[2, 3, 5, 4], 46, 1.0), None, scale).unwrap_err();
    assert!(e.to_string().contains("multiple"), "{e}");
}

#[test]
fn head_split_and_merge_match_the_views_and_invert_each_other() {
    let x = tensor(&[2, 3, 8], 51, 1.0); // [B, T, 2 heads x 4]
    check(
        "split_heads",
        &[x.clone()],
        |t| fused::split_heads(&t[0], 2, 4, None).unwrap(),
        |t| t[0].reshape((2, 3, 2, 4)).unwrap().transpose(1, 2).unwrap().contiguous().unwrap(),
    );
    let h = tensor(&[2, 2, 3, 4], 52, 1.0); // [B, H, T, Dh]
    check(
        "merge_heads",
        &[h.clone()],
        |t| fused::merge_heads(&t[0], None).unwrap(),
        |t| t[0].transpose(1, 2).unwrap().contiguous().unwrap().reshape((2, 3, 8)).unwrap(),
    );
    let back = fused::merge_heads(&fused::split_heads(&x, 2, 4, None).unwrap(), None).unwrap();
    assert_eq!(rel(&back, &x), 0.0);
    let e = fused::split_heads(&x, 3, 4, None).unwrap_err().to_string();
    assert!(e.contains("width 8 is not 3 heads x 4"), "{e}");
}
