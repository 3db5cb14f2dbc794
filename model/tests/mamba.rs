//! The trainable Mamba: the sequence forward equals stepping token by token
//! (also across a split with carried state), gradients match finite
//! differences, and every parameter is trained.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use unimpa_model::mamba::{init_ssm, Mamba, MambaConfig, State};
use unimpa_model::train::{seeded_init, sorted_vars};
use unimpa_model::Rng;

fn cfg() -> MambaConfig {
    MambaConfig { d_model: 8, n_layer: 2, d_state: 4, expand: 2, d_conv: 4, dt_rank: 0 }
}

fn build(dtype: DType) -> (VarMap, Mamba) {
    let c = cfg();
    let vm32 = VarMap::new();
    let m32 = Mamba::new(&c, VarBuilder::from_varmap(&vm32, DType::F32, &Device::Cpu)).unwrap();
    seeded_init(&vm32, 11).unwrap();
    init_ssm(&vm32, &c, 11).unwrap();
    // Non-trivial norm weights and conv bias, so that their gradients are tested too.
    for (name, v) in sorted_vars(&vm32) {
        if name.ends_with("norm.weight") || name.ends_with("norm_f.weight") || name.ends_with("conv1d.bias") {
            v.set(&Tensor::randn(0f32, 0.3, v.shape(), &Device::Cpu).unwrap()).unwrap();
        }
    }
    if dtype == DType::F32 {
        return (vm32, m32);
    }
    let vm = VarMap::new();
    let m = Mamba::new(&c, VarBuilder::from_varmap(&vm, dtype, &Device::Cpu)).unwrap();
    for ((_, dst), (_, src)) in sorted_vars(&vm).iter().zip(sorted_vars(&vm32)) {
        dst.set(&src.as_tensor().to_dtype(dtype).unwrap()).unwrap();
    }
    (vm, m)
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

#[test]
fn sequence_forward_equals_stepping_and_carries_state() {
    let (_vm, m) = build(DType::F32);
    let (b, l) = (2, 7);
    let u = Tensor::from_vec(Rng::new(1).normals(b * l * 8), (b, l, 8), &Device::Cpu).unwrap();
    let (seq, s_seq) = m.forward_seq(&u, None).unwrap();
    let mut st = State::zeros(m.config(), b, DType::F32, &Device::Cpu).unwrap();
    let steps: Vec<Tensor> = (0..l).map(|t| m.step(&u.narrow(1, t, 1).unwrap().squeeze(1).unwrap(), &mut st).unwrap()).collect();
    let stepped = Tensor::stack(&steps, 1).unwrap();
    let d = max_diff(&seq, &stepped);
    assert!(d <= 1e-5, "sequence vs step: {d}");
    for i in 0..2 {
        assert!(max_diff(&s_seq.ssm[i], &st.ssm[i]) <= 1e-5);
        assert!(max_diff(&s_seq.conv[i], &st.conv[i]) <= 1e-6);
    }
    // Two windows with the state carried over = one long window (TBPTT windows).
    let (a, s1) = m.forward_seq(&u.narrow(1, 0, 3).unwrap(), None).unwrap();
    let (c, _) = m.forward_seq(&u.narrow(1, 3, 4).unwrap(), Some(&s1.detach())).unwrap();
    let d2 = max_diff(&Tensor::cat(&[a, c], 1).unwrap(), &seq);
    assert!(d2 <= 1e-5, "split windows: {d2}");
    // The state matters: a different initial state changes the output.
    let mut other = State::zeros(m.config(), b, DType::F32, &Device::Cpu).unwrap();
    other.ssm[0] = (other.ssm[0].clone() + 1.0).unwrap();
    let (o, _) = m.forward_seq(&u, Some(&other)).unwrap();
    assert!(max_diff(&o, &seq) > 1e-3);
}

#[test]
fn gradients_match_finite_differences() {
    let (vm, m) = build(DType::F64);
    let (b, l) = (2, 5);
    let u = Tensor::from_vec(Rng::new(2).normals(b * l * 8), (b, l, 8), &Device::Cpu).unwrap().to_dtype(DType::F64).unwrap();
    let r = Tensor::from_vec(Rng::new(3).normals(b * l * 8), (b, l, 8), &Device::Cpu).unwrap().to_dtype(DType::F64).unwrap();
    let loss = |m: &Mamba| -> Tensor { (m.forward_seq(&u, None).unwrap().0 * &r).unwrap().sum_all().unwrap() };
    let grads = loss(&m).backward().unwrap();
    let mut rng = Rng::new(4);
    let mut checked = 0;
    for (name, var) in sorted_vars(&vm) {
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let gv = g.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let n = var.elem_count();
        let orig = var.as_tensor().flatten_all().unwrap().to_vec1::<f64>().unwrap();
        for _ in 0..2 {
            let i = (rng.uniform() * n as f64) as usize % n;
            let eps = 1e-6;
            let eval = |delta: f64| -> f64 {
                let mut v = orig.clone();
                v[i] += delta;
                var.set(&Tensor::from_vec(v, var.shape(), &Device::Cpu).unwrap()).unwrap();
                loss(&m).to_scalar::<f64>().unwrap()
            };
            let fd = (eval(eps) - eval(-eps)) / (2.0 * eps);
            var.set(&Tensor::from_vec(orig.clone(), var.shape(), &Device::Cpu).unwrap()).unwrap();
            let err = (fd - gv[i]).abs() / (fd.abs().max(gv[i].abs()).max(1e-3));
            assert!(err < 1e-4, "{name}[{i}]: analytic {} vs finite difference {fd} (rel err {err})", gv[i]);
            checked += 1;
        }
        let norm: f64 = gv.iter().map(|x| x * x).sum();
        assert!(norm.is_finite() && norm > 0.0, "{name}: zero gradient");
    }
    assert!(checked >= 2 * 20, "{checked}");
}

#[test]
fn paper_sizes() {
    let c = MambaConfig::paper();
    assert_eq!((c.d_inner(), c.rank()), (1024, 32));
    let n: usize =
        unimpa_model::shapes::record(|vb| Mamba::new(&c, vb)).unwrap().iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    // Per layer: in_proj 512x2048, conv 1024x4 + 1024, x_proj 1024x(32+32), dt_proj 32x1024 + 1024,
    // A_log 1024x16, D 1024, out_proj 1024x512, norm 512; plus norm_f 512.
    let per = 512 * 2048 + 1024 * 4 + 1024 + 1024 * 64 + 32 * 1024 + 1024 + 1024 * 16 + 1024 + 1024 * 512 + 512;
    assert_eq!(n, 2 * per + 512);
}
