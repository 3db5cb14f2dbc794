//! Numerical checks of the baseline policy: cache parity, block-mask
//! isolation, gradients of every variable, single-batch overfitting,
//! parameter counts of the paper preset, config and checkpoint errors.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use unimpa_model::config::{PolicyConfig, StateEncoding, TimeConditioning};
use unimpa_model::tokenizer::WordHashTokenizer;
use unimpa_model::{train, Observation, Policy, Rng};

fn build(cfg: &PolicyConfig, seed: u64) -> (VarMap, Policy) {
    let vm = VarMap::new();
    let p = Policy::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    train::seeded_init(&vm, seed).unwrap();
    (vm, p)
}

fn obs(cfg: &PolicyConfig, b: usize, seed: u64) -> Observation {
    let mut r = Rng::new(seed);
    let s = cfg.vision.image_size;
    let n = b * cfg.views * 3 * s * s;
    let images = Tensor::from_vec(
        r.normals(n).into_iter().map(|v| v.clamp(-1.0, 1.0)).collect::<Vec<_>>(),
        (b, cfg.views, 3, s, s),
        &Device::Cpu,
    )
    .unwrap();
    let tok = WordHashTokenizer::new(cfg.text_vocab(), cfg.max_text_tokens);
    let sentences = ["pick the puck and place it at the goal", "push", "open the drawer", "reach"];
    let (mut text, mut valid) = (Vec::new(), Vec::new());
    for i in 0..b {
        let t = tok.encode(sentences[i % sentences.len()]);
        text.extend(t.ids);
        valid.extend(t.valid);
    }
    let state = Tensor::from_vec(
        r.normals(b * cfg.state_dim).into_iter().map(|v| v * 0.5).collect::<Vec<_>>(),
        (b, cfg.state_dim),
        &Device::Cpu,
    )
    .unwrap();
    Observation { images, text, text_valid: valid, state, prior: None, privileged: None }
}

fn randn(shape: (usize, usize, usize), seed: u64) -> Tensor {
    let mut r = Rng::new(seed);
    Tensor::from_vec(r.normals(shape.0 * shape.1 * shape.2), shape, &Device::Cpu).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

fn variants() -> Vec<PolicyConfig> {
    let base = PolicyConfig::preset("tiny").unwrap();
    let mut v = vec![base.clone()];
    let mut pi0 = base.clone();
    pi0.time_conditioning = TimeConditioning::Mlp;
    v.push(pi0);
    let mut pi05 = base;
    pi05.state_encoding = StateEncoding::PrefixTokens;
    pi05.backbone.num_kv_heads = 2; // plain multi-head attention as well as multi-query
    pi05.action_expert.num_kv_heads = 2;
    v.push(pi05.clone());
    // hMLP stem: 32 px -> two 2x2 stages -> an 8 x 8 map cut into 4 px patches (4 tokens, as tiny).
    let mut stem = pi05;
    stem.vision.stem = vec![4, 8];
    stem.vision.patch_size = 4;
    v.push(stem);
    v
}

/// A stem stage is `gelu(conv2d(x, w, stride 2) + b)` with a 2 x 2 kernel: checked against
/// candle's own conv2d; the tower's token count follows the stem, and bad sizes are refused.
#[test]
fn hmlp_stem_stage_is_a_stride_two_conv_then_gelu() {
    let dev = Device::Cpu;
    let mut r = Rng::new(3);
    let x = Tensor::from_vec(r.normals(2 * 3 * 8 * 6), (2, 3, 8, 6), &dev).unwrap();
    let w = Tensor::from_vec(r.normals(5 * 3 * 2 * 2), (5, 3, 2, 2), &dev).unwrap();
    let b = Tensor::from_vec(r.normals(5), 5, &dev).unwrap();
    let got = unimpa_model::vision::stem_stage(&x, &w, &b).unwrap();
    let conv = x.conv2d(&w, 0, 2, 1, 1).unwrap().broadcast_add(&b.reshape((1, 5, 1, 1)).unwrap()).unwrap();
    let want = unimpa_model::fused::reference::gelu_tanh(&conv).unwrap();
    assert_eq!(got.dims(), [2, 5, 4, 3]);
    assert!(max_abs_diff(&got, &want) < 1e-5, "{}", max_abs_diff(&got, &want));
    assert!(unimpa_model::vision::stem_stage(&x, &w.narrow(1, 0, 2).unwrap(), &b).is_err());

    let mut cfg = PolicyConfig::preset("small").unwrap();
    cfg.vision.image_size = 128;
    cfg.vision.stem = vec![16, 32];
    cfg.vision.patch_size = 8;
    assert_eq!((cfg.vision.embed_size(), cfg.vision.embed_channels(), cfg.vision.tokens_per_image()), (32, 32, 16));
    cfg.validate().unwrap();
    let params = unimpa_model::policy_parameters(&cfg).unwrap();
    let shape = |k: &str| params.iter().find(|(n, _)| n.ends_with(k)).map(|(_, s)| s.clone());
    assert_eq!(shape("embeddings.stem.1.weight"), Some(vec![32, 16, 2, 2]));
    assert_eq!(shape("embeddings.patch_embedding.weight"), Some(vec![96, 32, 8, 8]));
    cfg.vision.patch_size = 12;
    assert!(cfg.validate().unwrap_err().to_string().contains("after the stem"));
}

#[test]
fn cached_sampling_equals_full_recompute() {
    for cfg in variants() {
        let (_vm, p) = build(&cfg, 1);
        let o = obs(&cfg, 3, 2);
        let noise = randn((3, cfg.chunk, cfg.action_dim), 3);
        let cache = p.prefix_cache(&o).unwrap();
        assert_eq!(cache.layers.len(), cfg.backbone.depth);
        assert_eq!(cache.len(), cfg.prefix_len());
        let a = p.sample(&cache, &o.state, &noise).unwrap();
        let b = p.sample_uncached(&o, &noise).unwrap();
        assert_eq!(a.dims(), &[3, cfg.chunk, cfg.action_dim]);
        let d = max_abs_diff(&a, &b);
        assert!(d <= 1e-5, "{:?}/{:?}: cached vs recomputed differ by {d}", cfg.time_conditioning, cfg.state_encoding);
        // The cache was only read: sampling again from it gives the same chunk bit for bit.
        let again = p.sample(&cache, &o.state, &noise).unwrap();
        assert_eq!(max_abs_diff(&a, &again), 0.0);
        assert_eq!(cache.len(), cfg.prefix_len());
        // And the result depends on the noise (not a constant).
        let other = p.sample(&cache, &o.state, &randn((3, cfg.chunk, cfg.action_dim), 4)).unwrap();
        assert!(max_abs_diff(&a, &other) > 1e-3);
    }
}

#[test]
fn prefix_outputs_do_not_see_action_tokens() {
    let cfg = PolicyConfig::preset("tiny").unwrap();
    let (_vm, p) = build(&cfg, 5);
    let o = obs(&cfg, 2, 6);
    let pre = p.embed_prefix(&o).unwrap();
    let rho = Tensor::new(&[0.3f32, 0.9], &Device::Cpu).unwrap();
    let run = |seed| {
        let suf = p.embed_suffix(&o.state, None, &randn((2, cfg.chunk, cfg.action_dim), seed), &rho).unwrap();
        p.transformer.forward(&[pre.clone(), suf], None).unwrap()
    };
    let (a, b) = (run(10), run(11));
    let t = cfg.prefix_len();
    for l in 0..cfg.backbone.depth {
        for (x, y) in [(&a.kv.layers[l].0, &b.kv.layers[l].0), (&a.kv.layers[l].1, &b.kv.layers[l].1)] {
            let (xp, yp) = (x.narrow(2, 0, t).unwrap(), y.narrow(2, 0, t).unwrap());
            let xv: Vec<f32> = xp.flatten_all().unwrap().to_vec1().unwrap();
            let yv: Vec<f32> = yp.flatten_all().unwrap().to_vec1().unwrap();
            assert!(
                xv.iter().zip(&yv).all(|(u, v)| u.to_bits() == v.to_bits()),
                "layer {l}: prefix K/V changed with the actions"
            );
            // ... while the action tokens' K/V did change.
            let xs = x.narrow(2, t, cfg.suffix_len()).unwrap();
            let ys = y.narrow(2, t, cfg.suffix_len()).unwrap();
            assert!(max_abs_diff(&xs, &ys) > 1e-4);
        }
    }
    // Action outputs differ, prefix-only forward gives the same K/V as the joint one.
    let alone = p.transformer.forward(&[pre], None).unwrap();
    for l in 0..cfg.backbone.depth {
        assert!(max_abs_diff(&alone.kv.layers[l].0, &a.kv.layers[l].0.narrow(2, 0, t).unwrap()) <= 1e-6);
    }
}

#[test]
fn padding_tokens_are_invisible() {
    // Changing the embedding of a padded instruction slot must not change the prefix K/V of valid tokens.
    let cfg = PolicyConfig::preset("tiny").unwrap();
    let (_vm, p) = build(&cfg, 7);
    let o = obs(&cfg, 2, 8); // row 1 is the one-word instruction "push"
    let l = cfg.max_text_tokens;
    let pad = o.text_valid[l..].iter().position(|v| !v).expect("a padded slot");
    let mut o2 = o.clone();
    o2.text[l + pad + 1] = 17;
    let (a, b) = (p.prefix_cache(&o).unwrap(), p.prefix_cache(&o2).unwrap());
    let img = cfg.views * cfg.vision.tokens_per_image();
    let k = |c: &unimpa_model::KvCache| c.layers[1].0.narrow(0, 1, 1).unwrap().narrow(2, 0, img + pad).unwrap();
    // (the padded slot's own K/V does change: the check is not vacuous)
    let kp = |c: &unimpa_model::KvCache| c.layers[0].0.narrow(0, 1, 1).unwrap().narrow(2, img + pad + 1, 1).unwrap();
    assert!(max_abs_diff(&kp(&a), &kp(&b)) > 1e-4);
    assert!(max_abs_diff(&k(&a), &k(&b)) <= 1e-6);
}

#[test]
fn every_variable_gets_a_finite_nonzero_gradient() {
    for cfg in variants() {
        let (vm, p) = build(&cfg, 9);
        let o = obs(&cfg, 2, 10);
        let actions = randn((2, cfg.chunk, cfg.action_dim), 11);
        let noise = randn((2, cfg.chunk, cfg.action_dim), 12);
        let rho = Tensor::new(&[0.25f32, 0.75], &Device::Cpu).unwrap();
        let loss = p.flow_loss(&o, &actions, &noise, &rho).unwrap();
        let grads = loss.backward().unwrap();
        let vars = train::sorted_vars(&vm);
        assert!(vars.len() > 30);
        for (name, var) in vars {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient ({:?})", cfg.time_conditioning));
            let v: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
            assert!(v.iter().all(|x| x.is_finite()), "{name}: non-finite gradient");
            assert!(v.iter().any(|x| *x != 0.0), "{name}: zero gradient");
        }
    }
}

#[test]
fn a_single_batch_overfits() {
    let cfg = PolicyConfig::preset("tiny").unwrap();
    let (vm, p) = build(&cfg, 13);
    let o = obs(&cfg, 4, 14);
    let actions = (randn((4, cfg.chunk, cfg.action_dim), 15) * 0.5).unwrap();
    let noise = randn((4, cfg.chunk, cfg.action_dim), 16);
    let rho = Tensor::new(&[0.1f32, 0.4, 0.6, 0.9], &Device::Cpu).unwrap();
    let mut opt = train::AdamW::new(&vm, 0.9, 0.95, 1e-8, 0.0).unwrap();
    let first = p.flow_loss(&o, &actions, &noise, &rho).unwrap().to_scalar::<f32>().unwrap();
    let mut last = first;
    for step in 0..400 {
        let loss = p.flow_loss(&o, &actions, &noise, &rho).unwrap();
        last = loss.to_scalar::<f32>().unwrap();
        if last < first / 100.0 {
            break;
        }
        let g = loss.backward().unwrap();
        opt.step(&g, train::lr_at(step, 3e-3, 20, 400, 0.1), Some(1.0)).unwrap();
    }
    assert!(last < first / 100.0, "loss {first} -> {last}: did not fall by 100x");
}

#[test]
fn paper_preset_sizes() {
    let mut cfg = PolicyConfig::preset("paper").unwrap();
    cfg.time_conditioning = TimeConditioning::Mlp; // pi0's expert: 311 M without adaRMS
    let params = unimpa_model::policy_parameters(&cfg).unwrap();
    let count = |prefix: &str| {
        params.iter().filter(|(n, _)| n.starts_with(prefix)).map(|(_, s)| s.iter().product::<usize>()).sum::<usize>()
    };
    // Gemma-300M action expert: 18 x (q 1024x2048 + o 2048x1024 + k,v 1024x256 + 3 x 1024x4096 + 2 norms) + final norm.
    assert_eq!(
        count("paligemma_with_expert.gemma_expert."),
        18 * (2 * 1024 * 2048 + 2 * 1024 * 256 + 3 * 1024 * 4096 + 2 * 1024) + 1024
    );
    // Gemma-2B embedding table.
    assert_eq!(count("paligemma_with_expert.paligemma.model.language_model.embed_tokens"), 257_152 * 2048);
    // SigLIP So400m/14 at 224: 256 patches, 27 layers of width 1152.
    let shape = |n: &str| params.iter().find(|(k, _)| k == n).map(|(_, s)| s.clone()).unwrap();
    assert_eq!(
        shape("paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings.patch_embedding.weight"),
        vec![1152, 3, 14, 14]
    );
    assert_eq!(
        shape("paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings.position_embedding.weight"),
        vec![256, 1152]
    );
    assert_eq!(shape("paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.k_proj.weight"), vec![256, 2048]);
    assert_eq!(shape("paligemma_with_expert.paligemma.model.language_model.layers.17.self_attn.v_proj.weight"), vec![256, 2048]);
    assert!(params
        .iter()
        .any(|(k, _)| k == "paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.26.mlp.fc1.weight"));
    let total: usize = params.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    assert!((2_800_000_000..3_300_000_000).contains(&total), "total {total}");
}

#[test]
fn yaml_config_overrides_a_preset_and_names_unknown_keys() {
    let v: serde_yaml::Value =
        serde_yaml::from_str("preset: tiny\nchunk: 6\nbackbone: {depth: 3}\naction_expert: {depth: 3}\n").unwrap();
    let c = PolicyConfig::from_yaml_value(v, "test.yml").unwrap();
    assert_eq!((c.chunk, c.backbone.depth, c.backbone.width), (6, 3, 32));
    let bad: serde_yaml::Value = serde_yaml::from_str("preset: tiny\nbackbone: {widht: 3}\n").unwrap();
    let e = PolicyConfig::from_yaml_value(bad, "test.yml").unwrap_err().to_string();
    assert!(e.contains("test.yml") && e.contains("widht"), "{e}");
    let bad: serde_yaml::Value = serde_yaml::from_str("preset: huge\n").unwrap();
    let e = PolicyConfig::from_yaml_value(bad, "test.yml").unwrap_err().to_string();
    assert!(e.contains("preset") && e.contains("tiny, small, paper"), "{e}");
    let bad: serde_yaml::Value = serde_yaml::from_str("preset: tiny\naction_expert: {depth: 3}\n").unwrap();
    let e = PolicyConfig::from_yaml_value(bad, "test.yml").unwrap_err().to_string();
    assert!(e.contains("action_expert.depth"), "{e}");
}

#[test]
fn checkpoints_round_trip_and_truncated_files_are_refused() {
    let cfg = PolicyConfig::preset("tiny").unwrap();
    let (vm, p) = build(&cfg, 20);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let tensors: Vec<(String, Tensor)> = train::sorted_vars(&vm).into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
    let mut meta = std::collections::HashMap::new();
    meta.insert("step".to_string(), "7".to_string());
    train::save_safetensors(&path, &tensors, meta).unwrap();
    let (map, meta) = train::load_safetensors(&path, &Device::Cpu).unwrap();
    assert_eq!(meta.get("step").map(String::as_str), Some("7"));
    let (vm2, p2) = build(&cfg, 21);
    train::assign_vars(&vm2, &map, "model.safetensors").unwrap();
    let o = obs(&cfg, 1, 22);
    let noise = randn((1, cfg.chunk, cfg.action_dim), 23);
    let a = p.sample(&p.prefix_cache(&o).unwrap(), &o.state, &noise).unwrap();
    let b = p2.sample(&p2.prefix_cache(&o).unwrap(), &o.state, &noise).unwrap();
    assert_eq!(max_abs_diff(&a, &b), 0.0);
    // Truncate: refused with the file name, no panic.
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let e = train::load_safetensors(&path, &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("model.safetensors") && e.contains("truncated"), "{e}");
    // A checkpoint of another config is refused by name and shape.
    let mut other = cfg.clone();
    other.backbone.width = 48;
    let (vm3, _) = build(&other, 1);
    let e = train::assign_vars(&vm3, &map, "ckpt").unwrap_err().to_string();
    assert!(e.contains("shape") || e.contains("missing"), "{e}");
}

#[test]
fn tokenizer_is_deterministic_and_pads() {
    let t = WordHashTokenizer::new(512, 6);
    let a = t.encode("Pick the puck, place it!");
    assert_eq!(a, t.encode("pick THE puck place it"));
    assert_eq!(a.valid, vec![true, true, true, true, true, false]);
    assert_eq!(a.ids[5], 0);
    assert!(a.ids[..5].iter().all(|&i| (1..512).contains(&i)));
    assert_ne!(a.ids[0], a.ids[2]);
    let s = unimpa_model::tokenizer::state_tokens(&[-1.0, 0.0, 0.999, 5.0, f32::NAN], 256, 1000);
    assert_eq!(s, vec![1000, 1128, 1255, 1255, 1128]);
}

/// UniMPA's World Expert: the block mask keeps world tokens blind to the
/// action tokens, the once-per-plan world step + cached denoising equals the
/// full recompute, the queries start at zero and every variable (queries,
/// world stream, latent head included) gets a gradient from L_act + L_lat.
#[test]
fn world_expert_block_mask_caching_and_gradients() {
    let cfg = PolicyConfig::preset("unimpa-tiny").unwrap();
    let w = cfg.world.clone().unwrap();
    let (vm, p) = build(&cfg, 21);
    assert_eq!(p.action_block(), 2);
    let names: Vec<String> = train::sorted_vars(&vm).into_iter().map(|(n, _)| n).collect();
    let q = train::sorted_vars(&vm).into_iter().find(|(n, _)| n == "world_queries").unwrap().1;
    assert_eq!(q.dims(), &[w.tokens, w.expert.width]);
    assert_eq!(q.as_tensor().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
    assert!(names.iter().any(|n| n.starts_with("paligemma_with_expert.world_expert.model.layers.1.")));
    let o = obs(&cfg, 2, 22);
    let rho = Tensor::from_vec(vec![0.3f32, 0.8], 2, &Device::Cpu).unwrap();
    let (x1, x2) = (randn((2, cfg.chunk, cfg.action_dim), 1), randn((2, cfg.chunk, cfg.action_dim), 2));
    let (v1, z1) = p.forward_full(&o, &x1, &rho).unwrap();
    let (v2, z2) = p.forward_full(&o, &x2, &rho).unwrap();
    let (z1, z2) = (z1.unwrap(), z2.unwrap());
    assert_eq!(max_abs_diff(&z1, &z2), 0.0, "world tokens saw the action tokens");
    assert!(max_abs_diff(&v1, &v2) > 1e-4);
    // Another observation moves the world tokens.
    let (_, z3) = p.forward_full(&obs(&cfg, 2, 23), &x1, &rho).unwrap();
    assert!(max_abs_diff(&z1, &z3.unwrap()) > 1e-4);
    // World step once on the prefix cache == the joint forward; cached sampling == uncached.
    let (zs, cache) = p.world_step(&p.prefix_cache(&o).unwrap()).unwrap();
    assert!(max_abs_diff(&zs.unwrap(), &z1) < 1e-5);
    assert_eq!(cache.len(), cfg.prefix_len() + w.tokens);
    let noise = randn((2, cfg.chunk, cfg.action_dim), 3);
    let a = p.sample(&cache, &o.state, &noise).unwrap();
    let b = p.sample_uncached(&o, &noise).unwrap();
    assert!(max_abs_diff(&a, &b) < 1e-5, "cached {}", max_abs_diff(&a, &b));
    // h_lat onto V-JEPA space; L_act + L_lat trains every variable.
    let f_hat = p.latent(&z1).unwrap();
    assert_eq!(f_hat.dims(), &[2, w.latent_views, w.latent_tokens, w.latent_dim]);
    let future = randn((2 * w.latent_views, w.latent_tokens, w.latent_dim), 4)
        .reshape((2, w.latent_views, w.latent_tokens, w.latent_dim))
        .unwrap();
    let actions = randn((2, cfg.chunk, cfg.action_dim), 5);
    let missing = |p: &Policy| {
        let (l_act, l_lat) = p.unimpa_loss(&o, &actions, &noise, &rho, Some(&future)).unwrap();
        let grads = (&l_act + &l_lat.unwrap()).unwrap().backward().unwrap();
        let mut none = Vec::new();
        for (name, var) in train::sorted_vars(&vm) {
            match grads.get(var.as_tensor()) {
                Some(g) if g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0 => {}
                _ => none.push(name),
            }
        }
        (none, grads)
    };
    // At zero queries the first world layer's input projections see a zero
    // input, so exactly they get a zero gradient; the queries themselves do.
    let (none, grads) = missing(&p);
    assert!(none.iter().all(|n| n.starts_with("paligemma_with_expert.world_expert.model.layers.0.")), "{none:?}");
    assert!(grads.get(q.as_tensor()).is_some());
    let mut opt = train::AdamW::new(&vm, 0.9, 0.95, 1e-8, 0.0).unwrap();
    opt.step(&grads, 1e-3, Some(1.0)).unwrap();
    let (none, _) = missing(&p);
    assert!(none.is_empty(), "no gradient after one step for {none:?}");
    let (_, l_lat) = p.unimpa_loss(&o, &actions, &noise, &rho, Some(&future)).unwrap();
    let l_lat = l_lat.unwrap();
    // L_lat alone reaches the world stream but not the action expert's head.
    let g = l_lat.backward().unwrap();
    let head = train::sorted_vars(&vm).into_iter().find(|(n, _)| n == "action_out_proj.weight").unwrap().1;
    assert!(g.get(head.as_tensor()).is_none());
    assert!(g.get(q.as_tensor()).is_some());
    // The baseline has no world: its plan cache is the prefix cache.
    let base = PolicyConfig::preset("tiny").unwrap();
    let (_, bp) = build(&base, 21);
    let ob = obs(&base, 1, 9);
    assert_eq!(bp.plan_cache(&ob).unwrap().len(), base.prefix_len());
    assert!(!bp.has_world() && bp.action_block() == 1);
}

#[test]
fn world_expert_config_sizes_and_errors() {
    // unimpa-paper: the World Expert has the action expert's architecture, 16 queries, h_lat -> 16 x 1408 per view.
    let c = PolicyConfig::preset("unimpa-paper").unwrap();
    let w = c.world.as_ref().unwrap();
    assert_eq!((w.expert.depth, w.expert.width, w.expert.num_heads, w.expert.mlp_dim), (18, 1024, 8, 4096));
    assert_eq!((w.tokens, w.latent_tokens, w.latent_dim, w.latent_views), (16, 16, 1408, c.views));
    let shapes = unimpa_model::policy_parameters(&c).unwrap();
    let count = |prefix: &str| {
        shapes.iter().filter(|(n, _)| n.starts_with(prefix)).map(|(_, s)| s.iter().product::<usize>()).sum::<usize>()
    };
    let world = count("paligemma_with_expert.world_expert.");
    // The action expert's layers, with plain RMSNorm weights (37 x 1024: two
    // per layer + the final norm) instead of its adaptive-norm dense layers.
    let ada: usize = shapes
        .iter()
        .filter(|(n, _)| n.starts_with("paligemma_with_expert.gemma_expert.") && n.contains("norm.dense"))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    assert!(world > 300_000_000, "{world}");
    assert_eq!(world + ada, count("paligemma_with_expert.gemma_expert.") + 37 * 1024);
    assert_eq!(count("world_queries"), 16 * 1024);
    // A world expert that cannot share the attention is refused by key.
    let mut bad = PolicyConfig::preset("unimpa-tiny").unwrap();
    bad.world.as_mut().unwrap().expert.depth = 1;
    assert!(bad.validate().unwrap_err().to_string().contains("world.expert.depth"));
    let mut bad = PolicyConfig::preset("unimpa-tiny").unwrap();
    bad.world.as_mut().unwrap().latent_tokens = 3;
    assert!(bad.validate().unwrap_err().to_string().contains("latent_tokens"));
    // The baseline presets serialise without a 'world' key (old checkpoints' configs still equal).
    let y = serde_yaml::to_string(&PolicyConfig::preset("small").unwrap()).unwrap();
    assert!(!y.contains("world"));
}

#[test]
fn pixel_head_in_the_policy_trains_through_l_pix_and_a_closed_gate_passes_nothing() {
    use unimpa_model::pixel::{patchify, pixel_loss, unpatchify_rgb8, PixelConfig};
    let mut cfg = PolicyConfig::preset("unimpa-tiny").unwrap();
    let pc = PixelConfig::tiny();
    cfg.world.as_mut().unwrap().pixel = Some(pc.clone());
    cfg.validate().unwrap();
    let (vm, p) = build(&cfg, 31);
    assert!(p.has_pixel());
    let names: Vec<String> = train::sorted_vars(&vm).into_iter().map(|(n, _)| n).collect();
    assert!(names.iter().any(|n| n.starts_with("pixel_head.layers.0.cross_attn")), "{names:?}");
    let o = obs(&cfg, 2, 32);
    let rho = Tensor::from_vec(vec![0.4f32, 0.9], 2, &Device::Cpu).unwrap();
    let (noise, actions) = (randn((2, cfg.chunk, cfg.action_dim), 6), randn((2, cfg.chunk, cfg.action_dim), 7));
    let w = cfg.world.clone().unwrap();
    let future = randn((2 * w.latent_views, w.latent_tokens, w.latent_dim), 8)
        .reshape((2, w.latent_views, w.latent_tokens, w.latent_dim))
        .unwrap();
    let t = p.unimpa_terms(&o, &actions, &noise, &rho, Some(&future)).unwrap();
    let (z, f_hat) = (t.z_tr.unwrap(), t.f_hat.unwrap());
    assert_eq!(f_hat.dims(), &[2, w.latent_views, w.latent_tokens, w.latent_dim]);
    // The same L_lat as unimpa_loss.
    let (_, l_lat) = p.unimpa_loss(&o, &actions, &noise, &rho, Some(&future)).unwrap();
    assert_eq!(t.l_lat.unwrap().to_scalar::<f32>().unwrap(), l_lat.unwrap().to_scalar::<f32>().unwrap());
    let u_bar = randn((2, 16, pc.memory_dim), 9);
    let pred = p.pixel(&z, &u_bar).unwrap();
    assert_eq!(pred.dims(), &[2, pc.queries(), pc.patch_dim()]);
    let target = Tensor::rand(0f32, 1f32, (2, pc.queries(), pc.patch_dim()), &Device::Cpu).unwrap();
    let head = |n: &str| n.starts_with("pixel_head.");
    let grad_sum = |g: &candle_core::backprop::GradStore, pred_name: &dyn Fn(&str) -> bool| -> f32 {
        train::sorted_vars(&vm)
            .into_iter()
            .filter(|(n, _)| pred_name(n))
            .filter_map(|(_, v)| g.get(v.as_tensor()).map(|t| t.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()))
            .sum()
    };
    // Gate open on sample 0 only: the pixel head and the World Expert get gradients;
    // the gate closed on both: L_pix is 0 and passes none.
    let open = Tensor::from_vec(vec![1f32, 0.0], 2, &Device::Cpu).unwrap();
    let l = pixel_loss(&pred, &target, &open).unwrap();
    let g = l.backward().unwrap();
    assert!(grad_sum(&g, &head) > 0.0);
    assert!(grad_sum(&g, &|n: &str| n.contains("world_expert")) > 0.0, "L_pix must reach the World Expert through Z_tr");
    assert_eq!(grad_sum(&g, &|n: &str| n.starts_with("action_out_proj")), 0.0);
    let closed = Tensor::zeros(2, candle_core::DType::F32, &Device::Cpu).unwrap();
    let l0 = pixel_loss(&p.pixel(&z, &u_bar).unwrap(), &target, &closed).unwrap();
    assert_eq!(l0.to_scalar::<f32>().unwrap(), 0.0);
    assert_eq!(grad_sum(&l0.backward().unwrap(), &head), 0.0);
    // Sample 0's loss is the mean L1 over its patches, halved by the batch mean.
    let want = (&pred - &target).unwrap().abs().unwrap().get(0).unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap() / 2.0;
    assert!((l.to_scalar::<f32>().unwrap() - want).abs() < 1e-6);
    // A few steps on L_pix alone fit a fixed target.
    let mut opt = train::AdamW::new(&vm, 0.9, 0.95, 1e-8, 0.0).unwrap();
    let both = Tensor::ones(2, candle_core::DType::F32, &Device::Cpu).unwrap();
    let loss = |p: &Policy| {
        let t = p.unimpa_terms(&o, &actions, &noise, &rho, Some(&future)).unwrap();
        pixel_loss(&p.pixel(&t.z_tr.unwrap(), &u_bar).unwrap(), &target, &both).unwrap()
    };
    let first = loss(&p).to_scalar::<f32>().unwrap();
    for _ in 0..30 {
        let g = loss(&p).backward().unwrap();
        opt.step(&g, 3e-3, Some(1.0)).unwrap();
    }
    let last = loss(&p).to_scalar::<f32>().unwrap();
    assert!(last < 0.7 * first, "L_pix {first} -> {last}");
    // The patch layout round-trips an image.
    let s = 8;
    let rgb: Vec<u8> = (0..s * s * 3).map(|i| (i * 7 % 256) as u8).collect();
    let chw: Vec<f32> =
        (0..3).flat_map(|c| (0..s * s).map(move |j| (c, j))).map(|(c, j)| f32::from(rgb[j * 3 + c]) / 127.5 - 1.0).collect();
    assert_eq!(unpatchify_rgb8(&patchify(&chw, s, 4), s, 4), rgb);
}

/// "Prior as Condition Only" (Tab. ablation_action_prior): with
/// `prior_condition` the prior P_a enters the action tokens through
/// `prior_in_proj`; the world tokens do not see it, the cached sampler
/// equals the joint forward, the projection gets gradients, and a missing or
/// unexpected prior is an error.
#[test]
fn prior_condition_enters_the_action_expert_only() {
    let mut cfg = PolicyConfig::preset("unimpa-tiny").unwrap();
    cfg.prior_condition = true;
    let (vm, p) = build(&cfg, 31);
    assert!(p.reads_prior());
    let proj = train::sorted_vars(&vm).into_iter().find(|(n, _)| n == "prior_in_proj.weight").unwrap().1;
    assert_eq!(proj.dims(), &[cfg.action_expert.width, cfg.action_dim]);
    let shape = (2, cfg.chunk, cfg.action_dim);
    let (mut o1, mut o2) = (obs(&cfg, 2, 32), obs(&cfg, 2, 32));
    o1.prior = Some(randn(shape, 33));
    o2.prior = Some(randn(shape, 34));
    let rho = Tensor::new(&[0.4f32, 0.7], &Device::Cpu).unwrap();
    let x = randn(shape, 35);
    let (v1, z1) = p.forward_full(&o1, &x, &rho).unwrap();
    let (v2, z2) = p.forward_full(&o2, &x, &rho).unwrap();
    assert!(max_abs_diff(&v1, &v2) > 1e-4, "the prior must change the velocity");
    assert_eq!(max_abs_diff(&z1.unwrap(), &z2.unwrap()), 0.0, "world tokens saw the prior");
    // Cached sampling with the prior == the joint forward at every step.
    let cache = p.plan_cache(&o1).unwrap();
    let noise = randn(shape, 36);
    let a = p.sample_with_prior(&cache, &o1.state, o1.prior.as_ref(), &noise).unwrap();
    let b = p.sample_uncached(&o1, &noise).unwrap();
    assert!(max_abs_diff(&a, &b) < 1e-5, "cached {}", max_abs_diff(&a, &b));
    // L_act reaches the projection.
    let actions = randn(shape, 37);
    let loss = p.flow_loss(&o1, &actions, &noise, &rho).unwrap();
    let g = loss.backward().unwrap();
    let gp = g.get(proj.as_tensor()).expect("no gradient for prior_in_proj.weight");
    assert!(gp.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
    // Without a prior, with a wrong shape, or a prior given to a policy without the input: errors.
    let e = p.sample(&cache, &o1.state, &noise).unwrap_err().to_string();
    assert!(e.contains("prior_condition"), "{e}");
    let wrong = randn((2, cfg.chunk + 1, cfg.action_dim), 38);
    let e = p.sample_with_prior(&cache, &o1.state, Some(&wrong), &noise).unwrap_err().to_string();
    assert!(e.contains("action prior: shape"), "{e}");
    cfg.prior_condition = false;
    let (_vm2, plain) = build(&cfg, 31);
    let e = plain.forward_full(&o1, &x, &rho).unwrap_err().to_string();
    assert!(e.contains("no prior input"), "{e}");
}

/// The attention makes no avoidable contiguous copies (counted in every build): per layer and
/// stream only the head split of Q, K and V and the head merge of the output copy; the K
/// transpose, the K/V concatenation, the scores and the mask never do.
#[test]
fn attention_copies_only_to_split_and_merge_heads() {
    use unimpa_model::fused::copies;
    assert!(copies::COUNTING);
    // Two K/V heads, so the K/V head split is a real transpose ([B, T, 1, Dh] is already [B, 1, T, Dh]).
    let mut cfg = PolicyConfig::preset("tiny").unwrap();
    cfg.backbone.num_kv_heads = 2;
    cfg.action_expert.num_kv_heads = 2;
    let l = cfg.backbone.depth;
    let (_vm, p) = build(&cfg, 41);
    let o = obs(&cfg, 2, 42);
    copies::reset();
    let cache = p.prefix_cache(&o).unwrap();
    let prefix = copies::snapshot();
    copies::reset();
    let x = randn((2, cfg.chunk, cfg.action_dim), 43);
    let rho = Tensor::new(&[0.2f32, 0.6], &Device::Cpu).unwrap();
    p.velocity(&cache, &o.state, &x, &rho).unwrap();
    let suffix = copies::snapshot();
    let get = |m: &std::collections::BTreeMap<&str, usize>, k: &str| m.get(k).copied().unwrap_or(0);
    // Prefix: the backbone's last layer only makes K/V (no Q, no output).
    assert_eq!(get(&prefix, "attention.split_heads"), 3 * l - 1, "{prefix:?}");
    assert_eq!(get(&prefix, "attention.merge_heads"), l - 1, "{prefix:?}");
    // Suffix on the cache: Q, K, V and the output at every layer of the action expert.
    assert_eq!(get(&suffix, "attention.split_heads"), 3 * l, "{suffix:?}");
    assert_eq!(get(&suffix, "attention.merge_heads"), l, "{suffix:?}");
    for m in [&prefix, &suffix] {
        assert_eq!(m.len(), 2, "copies outside the head split/merge: {m:?}");
    }
}

/// The privileged head (`privileged_dim`) is one linear map of every vision token of every
/// view: its output equals `flatten(tokens) W^T + b` from the checkpoint's own weights, its
/// gradient reaches the patch embedding, a policy without it refuses, and trained alone it
/// learns where a bright dot is (the task it exists for: locating a small target).
#[test]
fn privileged_head_reads_the_vision_tokens_and_learns_to_locate_a_dot() {
    let mut cfg = PolicyConfig::preset("tiny").unwrap();
    cfg.privileged_dim = 2;
    let (vm, p) = build(&cfg, 31);
    let dev = Device::Cpu;
    let s = cfg.vision.image_size;
    // Batches of images with one 3 x 3 dot at a random place in view 0; the target is its
    // centre in [-1, 1] (x, y).
    let dots = |b: usize, seed: u64| -> (Observation, Tensor) {
        let mut o = obs(&cfg, b, seed);
        let mut r = Rng::new(seed + 1000);
        let mut px = vec![-1f32; b * cfg.views * 3 * s * s];
        let mut target = Vec::with_capacity(2 * b);
        for i in 0..b {
            let (x, y) = (1 + (r.uniform() * (s - 3) as f64) as usize, 1 + (r.uniform() * (s - 3) as f64) as usize);
            for c in 0..3 {
                for dy in 0..3 {
                    for dx in 0..3 {
                        px[((i * cfg.views) * 3 + c) * s * s + (y + dy - 1) * s + (x + dx - 1)] = 1.0;
                    }
                }
            }
            target.extend([x as f32 / (s - 1) as f32 * 2.0 - 1.0, y as f32 / (s - 1) as f32 * 2.0 - 1.0]);
        }
        o.images = Tensor::from_vec(px, (b, cfg.views, 3, s, s), &dev).unwrap();
        (o, Tensor::from_vec(target, (b, 2), &dev).unwrap())
    };
    let (o, target) = dots(8, 40);
    let x = randn((8, cfg.chunk, cfg.action_dim), 41);
    let rho = Tensor::new(&[0.5f32; 8], &dev).unwrap();
    let parts = p.forward_parts(&o, &x, &rho).unwrap();
    let n = cfg.views * cfg.vision.tokens_per_image();
    assert_eq!(parts.vision.dims(), &[8, n, cfg.vision.width]);
    let pred = p.privileged(&parts.vision).unwrap();
    assert_eq!(pred.dims(), &[8, 2]);
    let data = vm.data().lock().unwrap();
    let (w, b) = (data["privileged_head.weight"].as_tensor(), data["privileged_head.bias"].as_tensor());
    assert_eq!(w.dims(), &[2, n * cfg.vision.width]);
    let manual = parts.vision.flatten_from(1).unwrap().matmul(&w.t().unwrap()).unwrap().broadcast_add(b).unwrap();
    assert!(max_abs_diff(&pred, &manual) < 1e-5);
    let patch = data["paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings.patch_embedding.weight"]
        .as_tensor()
        .clone();
    drop(data);
    let loss = (&pred - &target).unwrap().sqr().unwrap().mean_all().unwrap();
    let g = loss.backward().unwrap();
    let gp: Vec<f32> = g.get(&patch).expect("no gradient at the patch embedding").flatten_all().unwrap().to_vec1().unwrap();
    assert!(gp.iter().all(|v| v.is_finite()) && gp.iter().any(|v| *v != 0.0));

    let plain = build(&PolicyConfig::preset("tiny").unwrap(), 31).1;
    let e = plain.privileged(&parts.vision).unwrap_err().to_string();
    assert!(e.contains("no privileged head (model.privileged_dim is 0)"), "{e}");

    // Trained on the head's loss alone, the error on unseen dots falls well below guessing
    // the centre (a target uniform in [-1, 1] has a mean square of 1/3 per coordinate).
    let (held, held_t) = dots(32, 77);
    let mse = |o: &Observation, t: &Tensor| -> f32 {
        let v = p
            .forward_parts(
                o,
                &randn((o.batch().unwrap(), cfg.chunk, cfg.action_dim), 5),
                &Tensor::new(vec![0.5f32; o.batch().unwrap()], &dev).unwrap(),
            )
            .unwrap()
            .vision;
        (p.privileged(&v).unwrap() - t).unwrap().sqr().unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap()
    };
    let before = mse(&held, &held_t);
    let mut opt = train::AdamW::new(&vm, 0.9, 0.95, 1e-8, 0.0).unwrap();
    for step in 0..300 {
        let (o, t) = dots(16, 100 + step as u64);
        let v = p
            .forward_parts(&o, &randn((16, cfg.chunk, cfg.action_dim), 6), &Tensor::new(&[0.5f32; 16], &dev).unwrap())
            .unwrap()
            .vision;
        let loss = (p.privileged(&v).unwrap() - &t).unwrap().sqr().unwrap().mean_all().unwrap();
        opt.step(&loss.backward().unwrap(), train::lr_at(step, 3e-3, 20, 300, 0.1), Some(1.0)).unwrap();
    }
    let after = mse(&held, &held_t);
    assert!(after < 0.1 && after < before / 3.0, "held-out dot MSE {before} -> {after}: the head did not learn to locate it");
}

/// `privileged_token`: the head's estimate enters the prefix as one more token that the
/// action expert reads (through the cache as in one joint forward), with the gradient of the
/// flow loss stopped at the head: only its own target trains it, while `privileged_in_proj`
/// and the vision tower (through the other tokens) learn from the flow loss.
#[test]
fn privileged_token_feeds_the_heads_estimate_to_the_action_expert_and_stops_its_gradient() {
    let mut cfg = PolicyConfig::preset("tiny").unwrap();
    cfg.privileged_dim = 2;
    let plain_len = cfg.prefix_len();
    cfg.privileged_token = true;
    assert_eq!(cfg.prefix_len(), plain_len + 1);
    cfg.validate().unwrap();
    let (vm, p) = build(&cfg, 32);
    let dev = Device::Cpu;
    let o = obs(&cfg, 3, 50);
    let x = randn((3, cfg.chunk, cfg.action_dim), 51);
    let rho = Tensor::new(&[0.1f32, 0.5, 0.9], &dev).unwrap();
    let cache = p.prefix_cache(&o).unwrap();
    assert_eq!(cache.len(), cfg.prefix_len());
    let cached = p.velocity(&cache, &o.state, &x, &rho).unwrap();
    let full = p.velocity_full(&o, &x, &rho).unwrap();
    assert!(max_abs_diff(&cached, &full) < 1e-4, "cached and joint forwards differ");

    // Moving the head's estimate moves the actions, unless privileged_in_proj is zero.
    let data = vm.data().lock().unwrap();
    let (hb, pw, pb) = (
        data["privileged_head.bias"].clone(),
        data["privileged_in_proj.weight"].clone(),
        data["privileged_in_proj.bias"].clone(),
    );
    drop(data);
    let b0 = hb.as_tensor().copy().unwrap();
    hb.set(&(&b0 + 3.0).unwrap()).unwrap();
    let moved = p.velocity_full(&o, &x, &rho).unwrap();
    assert!(max_abs_diff(&moved, &full) > 1e-3, "the action expert does not read the estimate");
    pw.set(&pw.as_tensor().zeros_like().unwrap()).unwrap();
    pb.set(&pb.as_tensor().zeros_like().unwrap()).unwrap();
    let zeroed = p.velocity_full(&o, &x, &rho).unwrap();
    hb.set(&b0).unwrap();
    let zeroed_back = p.velocity_full(&o, &x, &rho).unwrap();
    assert!(max_abs_diff(&zeroed, &zeroed_back) < 1e-6, "the estimate reaches the actions other than through privileged_in_proj");

    // The flow loss's gradient: none at the head, some at the projection in.
    let (vm, p) = build(&cfg, 33);
    let noise = randn((3, cfg.chunk, cfg.action_dim), 52);
    let actions = randn((3, cfg.chunk, cfg.action_dim), 53);
    let loss = p.flow_loss(&o, &actions, &noise, &rho).unwrap();
    let g = loss.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let norm = |name: &str| -> f32 {
        g.get(data[name].as_tensor()).map_or(0.0, |t| t.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
    };
    assert_eq!(norm("privileged_head.weight"), 0.0, "the flow loss trains the head");
    assert!(norm("privileged_in_proj.weight") > 0.0, "no flow gradient at privileged_in_proj");

    let text = "model: {preset: tiny, privileged_token: true}\ndata: {views: [a, b], state: s, action: a}\ntrain: {steps: 1, batch_size: 1, lr: 1.0}\n";
    let e = unimpa_model::run::TrainConfig::from_yaml_str(text, "bad").unwrap_err().to_string();
    assert!(e.contains("'model.privileged_token' = true") && e.contains("data.privileged"), "{e}");
    let ok = text.replace("action: a}", "action: a, privileged: {feature: s, dims: [0, 1]}}");
    let c = unimpa_model::run::TrainConfig::from_yaml_str(&ok, "ok").unwrap();
    assert!(c.model.privileged_token && c.model.privileged_dim == 2);
}

/// Teacher forcing of the privileged token (`data.privileged.teacher_noise`): values given
/// with the observation replace the head's estimate, exactly (the same actions as a head
/// whose estimate equals them), and are refused with a wrong shape or without the token.
#[test]
fn privileged_token_reads_given_values_in_place_of_the_estimate() {
    let mut cfg = PolicyConfig::preset("tiny").unwrap();
    cfg.privileged_dim = 2;
    cfg.privileged_token = true;
    let (vm, p) = build(&cfg, 34);
    let dev = Device::Cpu;
    let mut o = obs(&cfg, 3, 60);
    let x = randn((3, cfg.chunk, cfg.action_dim), 61);
    let rho = Tensor::new(&[0.2f32, 0.5, 0.8], &dev).unwrap();
    let estimate = p.privileged_of(&o).unwrap();
    let own = p.velocity_full(&o, &x, &rho).unwrap();
    // Given values equal to the estimate: the same actions.
    o.privileged = Some(estimate.clone());
    let same = p.velocity_full(&o, &x, &rho).unwrap();
    assert!(max_abs_diff(&same, &own) < 1e-5, "given values equal to the estimate changed the actions");
    // Other values: other actions, and the head no longer matters.
    o.privileged = Some((&estimate + 2.0).unwrap());
    let given = p.velocity_full(&o, &x, &rho).unwrap();
    assert!(max_abs_diff(&given, &own) > 1e-3, "the given values do not reach the action expert");
    let data = vm.data().lock().unwrap();
    let hb = data["privileged_head.bias"].clone();
    drop(data);
    hb.set(&(hb.as_tensor() + 5.0).unwrap()).unwrap();
    let head_moved = p.velocity_full(&o, &x, &rho).unwrap();
    assert!(max_abs_diff(&head_moved, &given) < 1e-6, "the head's estimate still reaches the actions");
    // Through the cache too.
    let cached = p.velocity(&p.prefix_cache(&o).unwrap(), &o.state, &x, &rho).unwrap();
    assert!(max_abs_diff(&cached, &given) < 1e-4);

    o.privileged = Some(Tensor::zeros((3, 3), candle_core::DType::F32, &dev).unwrap());
    let e = p.velocity_full(&o, &x, &rho).unwrap_err().to_string();
    assert!(e.contains("expected [3, 2]"), "{e}");
    let mut plain = cfg.clone();
    plain.privileged_token = false;
    let (_, q) = build(&plain, 35);
    o.privileged = Some(estimate);
    let e = q.velocity_full(&o, &x, &rho).unwrap_err().to_string();
    assert!(e.contains("no privileged token"), "{e}");

    let text = "model: {preset: tiny}\ndata: {views: [a, b], state: s, action: a, privileged: {feature: s, dims: [0, 1], teacher_noise: 0.3}}\ntrain: {steps: 1, batch_size: 1, lr: 1.0}\n";
    let e = unimpa_model::run::TrainConfig::from_yaml_str(text, "bad").unwrap_err().to_string();
    assert!(e.contains("'data.privileged.teacher_noise' = 0.3") && e.contains("privileged_token"), "{e}");
    let ok = text.replace("preset: tiny}", "preset: tiny, privileged_token: true}");
    let c = unimpa_model::run::TrainConfig::from_yaml_str(&ok, "ok").unwrap();
    assert_eq!(c.data.privileged.unwrap().teacher_noise, Some(0.3));
}

/// The preallocated sampler (issue L item 2, `denoise_plan`) gives the candle-op sampler's
/// chunk to rounding (its products and softmax sum in another order), on every adaRMS variant
/// (multi-query and multi-head attention, state token or state in the prefix, the hMLP stem),
/// the World Expert's cache, the prior as a condition, a batch of 3. A plan reading a layout
/// packed once gives the same bits as one packing its own; a plan reused on other noise still
/// matches; a layout of another policy is refused; the pi0-style time MLP (time concatenated to
/// the actions) keeps the candle path. The bound (2e-6) is 1000x below the gap between two
/// policies of the same shapes (checked: > 1e-3).
#[test]
fn preallocated_sampler_equals_the_candle_op_sampler_to_rounding() {
    use unimpa_model::denoise_plan::{DenoisePlan, ExpertLayout};
    let mut cfgs = variants();
    let mut world = PolicyConfig::preset("unimpa-tiny").unwrap();
    cfgs.push(world.clone());
    world.prior_condition = true;
    cfgs.push(world);
    let bits = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    let mut worst = 0f32;
    for cfg in cfgs {
        let (_vm, p) = build(&cfg, 51);
        let o = obs(&cfg, 3, 52);
        let shape = (3, cfg.chunk, cfg.action_dim);
        let prior = cfg.prior_condition.then(|| randn(shape, 53));
        let cache = p.plan_cache(&o).unwrap();
        let noise = randn(shape, 54);
        let plan = DenoisePlan::new(&p, &cache, &o.state, prior.as_ref(), 3).unwrap();
        let adarms = cfg.time_conditioning == TimeConditioning::AdaRms;
        assert_eq!(plan.is_some(), adarms, "{:?}", cfg.time_conditioning);
        let a = p.sample_with_prior(&cache, &o.state, prior.as_ref(), &noise).unwrap();
        let b = p.sample_with_prior_ops(&cache, &o.state, prior.as_ref(), &noise).unwrap();
        assert_eq!(a.dims(), &[3, cfg.chunk, cfg.action_dim]);
        let d = max_abs_diff(&a, &b);
        worst = worst.max(d);
        assert!(d <= 2e-6, "{:?}/{:?}: max |plan - candle ops| = {d:e}", cfg.preset, cfg.state_encoding);
        assert!(max_abs_diff(&a, &noise) > 1e-3, "the chunk moved from the noise");
        let layout = ExpertLayout::new(&p).unwrap();
        assert_eq!(layout.is_some(), adarms);
        if let (Some(mut plan), Some(layout)) = (plan, layout) {
            let l = p.sample_with_layout(Some(&layout), &cache, &o.state, prior.as_ref(), &noise).unwrap();
            assert!(bits(&l) == bits(&a), "a packed-once layout differs from the plan's own packing");
            for seed in [55, 56] {
                let n2 = randn(shape, seed);
                let want = p.sample_with_prior_ops(&cache, &o.state, prior.as_ref(), &n2).unwrap();
                let d = max_abs_diff(&plan.sample(&n2).unwrap(), &want);
                assert!(d <= 2e-6, "a reused plan differs by {d:e} (noise seed {seed})");
            }
            let e = plan.sample(&randn((2, cfg.chunk, cfg.action_dim), 57)).unwrap_err().to_string();
            assert!(e.contains("expected [3, "), "{e}");
            // Another policy of the same shapes: its layout is refused here.
            let (_vm2, other) = build(&cfg, 99);
            let theirs = ExpertLayout::new(&other).unwrap().unwrap();
            let e = DenoisePlan::with_layout(&p, &theirs, &cache, &o.state, prior.as_ref(), 3).err().expect("refused");
            assert!(e.to_string().contains("another policy"), "{e}");
            // ... and what it would give, were it used (its own policy's chunk), is far off.
            let c2 = other.plan_cache(&o).unwrap();
            let wrong = other.sample_with_layout(Some(&theirs), &c2, &o.state, prior.as_ref(), &noise).unwrap();
            assert!(max_abs_diff(&wrong, &a) > 1e-3, "another policy's chunk is indistinguishable");
        }
    }
    eprintln!("largest |plan - candle ops| over the variants: {worst:e}");
}
