//! Median time of one UniMPA-small training step (batch 32: L_act + L_lat, backward, AdamW)
//! and one inference plan (batch 1: prefix, World Expert, 10 cached Euler steps), fused
//! kernels, one thread, in whatever profile this binary was built with (see Cargo.toml).

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use std::time::Instant;
use unimpa_model::tokenizer::WordHashTokenizer;
use unimpa_model::{train, Observation, Policy, PolicyConfig, Rng};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn uniform(rng: &mut Rng, shape: &[usize], lo: f32, hi: f32) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| lo + (hi - lo) * rng.uniform() as f32).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).expect("shape")
}

fn obs(cfg: &PolicyConfig, b: usize, rng: &mut Rng) -> Observation {
    let s = cfg.vision.image_size;
    let tok = WordHashTokenizer::new(cfg.text_vocab(), cfg.max_text_tokens);
    let (mut text, mut text_valid) = (Vec::new(), Vec::new());
    for _ in 0..b {
        let t = tok.encode("pick up the puck and place it at the goal");
        text.extend(t.ids);
        text_valid.extend(t.valid);
    }
    Observation {
        images: uniform(rng, &[b, cfg.views, 3, s, s], -1.0, 1.0),
        text,
        text_valid,
        state: uniform(rng, &[b, cfg.state_dim], -1.0, 1.0),
        prior: None,
        privileged: None,
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    std::env::set_var("RAYON_NUM_THREADS", "1");
    std::env::set_var("CANDLE_NUM_THREADS", "1");
    let cfg = PolicyConfig::preset("unimpa-small")?;
    let vm = VarMap::new();
    let policy = Policy::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    train::seeded_init(&vm, 0)?;
    let mut opt = train::AdamW::new(&vm, 0.9, 0.95, 1e-8, 1e-4)?;
    let mut rng = Rng::new(7);
    let w = cfg.world.clone().expect("unimpa-small has a World Expert");
    let (b, k, d) = (32, cfg.chunk, cfg.action_dim);
    let x = obs(&cfg, b, &mut rng);
    let actions = uniform(&mut rng, &[b, k, d], -1.0, 1.0);
    let noise = uniform(&mut rng, &[b, k, d], -1.0, 1.0);
    let rho = uniform(&mut rng, &[b], 0.05, 0.95);
    let future = uniform(&mut rng, &[b, w.latent_views, w.latent_tokens, w.latent_dim], -1.0, 1.0);
    let one = obs(&cfg, 1, &mut rng);
    let noise1 = uniform(&mut rng, &[1, k, d], -1.0, 1.0);
    let (mut train_ms, mut infer_ms) = (Vec::new(), Vec::new());
    for rep in 0..9 {
        let t = Instant::now();
        let (l_act, l_lat) = policy.unimpa_loss(&x, &actions, &noise, &rho, Some(&future))?;
        let loss = (l_act + l_lat.expect("L_lat"))?;
        let grads = loss.backward()?;
        opt.step(&grads, 1e-7, Some(1.0))?;
        let a = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        for _ in 0..5 {
            let cache = policy.plan_cache(&one)?;
            policy.sample(&cache, &one.state, &noise1)?.flatten_all()?.to_vec1::<f32>()?;
        }
        let p = t.elapsed().as_secs_f64() * 1e3 / 5.0;
        if rep >= 2 {
            train_ms.push(a);
            infer_ms.push(p);
        }
    }
    println!(
        "profile-check: train step (batch 32) {:.1} ms median, one plan {:.2} ms median (7 reps after 2 warm-ups)",
        median(train_ms),
        median(infer_ms)
    );
    Ok(())
}
