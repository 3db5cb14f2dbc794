//! `unimpa bench train-step` / `unimpa bench infer`: the real policy at a preset (baseline
//! `small` or full UniMPA `unimpa-small`, random weights, synthetic inputs of the trained shapes),
//! timed with the fused kernels (`unimpa_model::fused`) and with the compositions of primitive ops
//! they replace, interleaved in one run so the ratio is measured under the same machine load.
//!
//! - train-step: forward (L_act, plus L_lat for UniMPA) + backward + AdamW at batch `--batch`;
//! - infer: one plan at batch 1, as the deploy graph runs it: prefix K/V, World Expert (UniMPA),
//!   `denoise_steps` Euler steps of the action expert reading the cache.
//!
//! With `--reference FILE` (the JSON `benches/pytorch_reference.py` writes for the same preset)
//! the table gets a column "vs PyTorch" (> 1: we are faster). `--export DIR` writes the bench's
//! weights, inputs and the numbers they give here (losses, gradient norm, one inference chunk), so
//! the PyTorch reference can show it computes the same network (`--parity DIR`) before it is timed.

use crate::policy::median;
use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;
use unimpa_model::policy::{Observation, Policy};
use unimpa_model::{fused, train, PolicyConfig, Rng};

pub struct BenchModelArgs {
    pub preset: String,
    pub batch: usize,
    pub reps: usize,
    pub reference: Option<PathBuf>,
    pub json: Option<PathBuf>,
    pub export: Option<PathBuf>,
    /// train-step: also time the step split over this many threads (`train.workers`); 1: not.
    pub workers: usize,
}

#[derive(Clone, Copy, PartialEq)]
pub enum Kind {
    TrainStep,
    Infer,
}

/// The model preset a bench preset names: `small` / `tiny` -> full UniMPA (`unimpa-small` /
/// `unimpa-tiny`), `baseline-small` / `baseline-tiny` -> the pi0.5-style baseline; any model
/// preset name (`unimpa-paper`, ...) is taken as it is.
fn model_preset(p: &str) -> anyhow::Result<PolicyConfig> {
    let name = match p {
        "small" => "unimpa-small",
        "tiny" => "unimpa-tiny",
        other => other.strip_prefix("baseline-").unwrap_or(other),
    };
    PolicyConfig::preset(name).with_context(|| format!("--preset {p}"))
}

fn uniform(rng: &mut Rng, shape: &[usize], lo: f32, hi: f32) -> anyhow::Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| lo + (hi - lo) * rng.uniform() as f32).collect();
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}

struct Inputs {
    obs: Observation,
    actions: Tensor,
    noise: Tensor,
    rho: Tensor,
    future: Option<Tensor>,
}

fn inputs(cfg: &PolicyConfig, b: usize, rng: &mut Rng) -> anyhow::Result<Inputs> {
    let obs = crate::policy::random_obs(cfg, b, rng)?;
    let future = match &cfg.world {
        Some(w) => Some(uniform(rng, &[b, w.latent_views, w.latent_tokens, w.latent_dim], -1.0, 1.0)?),
        None => None,
    };
    Ok(Inputs {
        obs,
        actions: uniform(rng, &[b, cfg.chunk, cfg.action_dim], -1.0, 1.0)?,
        noise: uniform(rng, &[b, cfg.chunk, cfg.action_dim], -1.0, 1.0)?,
        rho: uniform(rng, &[b], 0.05, 0.95)?,
        future,
    })
}

/// Parity data for `benches/pytorch_reference.py --parity DIR`: `weights.safetensors` (every
/// variable, checkpoint names), `inputs.safetensors` and `expected.json` (L_act, L_lat, their
/// sum, the gradient norm of the sum, and the inference chunk of sample 0), all from this build.
fn export(
    dir: &std::path::Path,
    cfg: &PolicyConfig,
    vm: &VarMap,
    policy: &Policy,
    opt: &train::AdamW,
    x: &Inputs,
) -> anyhow::Result<()> {
    use std::collections::HashMap;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let w: Vec<(String, Tensor)> = train::sorted_vars(vm).into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
    let meta = HashMap::from([("preset".to_string(), cfg.preset.clone())]);
    train::save_safetensors(&dir.join("weights.safetensors"), &w, meta.clone())?;
    let b = x.obs.batch()?;
    let l = cfg.max_text_tokens;
    let ids: Vec<i64> = x.obs.text.iter().map(|&t| i64::from(t)).collect();
    let valid: Vec<u8> = x.obs.text_valid.iter().map(|&v| u8::from(v)).collect();
    let mut t = vec![
        ("images".to_string(), x.obs.images.clone()),
        ("text".to_string(), Tensor::from_vec(ids, (b, l), &Device::Cpu)?),
        ("text_valid".to_string(), Tensor::from_vec(valid, (b, l), &Device::Cpu)?),
        ("state".to_string(), x.obs.state.clone()),
        ("actions".to_string(), x.actions.clone()),
        ("noise".to_string(), x.noise.clone()),
        ("rho".to_string(), x.rho.clone()),
    ];
    if let Some(f) = &x.future {
        t.push(("future".to_string(), f.clone()));
    }
    train::save_safetensors(&dir.join("inputs.safetensors"), &t, meta)?;
    let (l_act, l_lat) = policy.unimpa_loss(&x.obs, &x.actions, &x.noise, &x.rho, x.future.as_ref())?;
    let loss = match &l_lat {
        Some(l) => (&l_act + l)?,
        None => l_act.clone(),
    };
    let grad_norm = opt.grad_norm(&loss.backward()?)?;
    let one = Observation {
        images: x.obs.images.narrow(0, 0, 1)?,
        text: x.obs.text[..l].to_vec(),
        text_valid: x.obs.text_valid[..l].to_vec(),
        state: x.obs.state.narrow(0, 0, 1)?,
        prior: None,
        privileged: None,
    };
    let chunk = policy.sample(&policy.plan_cache(&one)?, &one.state, &x.noise.narrow(0, 0, 1)?)?;
    let scalar = |t: &Tensor| t.to_scalar::<f32>().map(f64::from);
    let doc = json!({
        "preset": cfg.preset, "batch": b,
        "l_act": scalar(&l_act)?, "l_lat": l_lat.as_ref().map(scalar).transpose()?, "loss": scalar(&loss)?,
        "grad_norm": grad_norm, "chunk0": chunk.flatten_all()?.to_vec1::<f32>()?,
        "fused_kernels": fused::enabled(),
    });
    let p = dir.join("expected.json");
    std::fs::write(&p, serde_json::to_string_pretty(&doc)?).with_context(|| format!("writing {}", p.display()))?;
    println!("wrote {} (weights, inputs, expected: loss {:.6}, grad norm {grad_norm:.6})", dir.display(), scalar(&loss)?);
    Ok(())
}

/// Machine facts for the table header.
pub fn machine() -> serde_json::Value {
    let cpu = crate::bench_step::cpu_model();
    #[cfg(target_arch = "x86_64")]
    let simd = if std::arch::is_x86_feature_detected!("avx512f") {
        "avx512 (gemm x86-v4 kernels)"
    } else if std::arch::is_x86_feature_detected!("avx2") {
        "avx2"
    } else {
        "sse"
    };
    #[cfg(not(target_arch = "x86_64"))]
    let simd = "non-x86";
    json!({
        "cpu": cpu,
        "matmul_threads": candle_core::utils::get_num_threads(),
        "elementwise_threads": std::env::var("CANDLE_NUM_THREADS").unwrap_or_else(|_| "default (all cores)".into()),
        "simd": simd,
        "allocator": format!("mimalloc (purge delay {} ms)", unimpa_msg::allocator_purge_delay()),
    })
}

pub fn run(kind: Kind, a: &BenchModelArgs) -> anyhow::Result<()> {
    let cfg = model_preset(&a.preset)?;
    let vm = VarMap::new();
    let policy = Policy::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    let params: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
    let mut rng = Rng::new(7);
    let b = if kind == Kind::Infer { 1 } else { a.batch };
    let x = inputs(&cfg, b, &mut rng)?;
    let mut opt = train::AdamW::new(&vm, 0.9, 0.95, 1e-8, 1e-4)?;
    if let Some(dir) = &a.export {
        return export(dir, &cfg, &vm, &policy, &opt, &x);
    }
    // Inference runs the weights as `load_run` gives them: plain tensors, no ops recorded.
    // `tracked` runs the training `Var`s instead (what `load_run` loaded before), for the table.
    let frozen = match kind {
        Kind::Infer => Some(Policy::new(&cfg, train::inference_builder(&vm, &Device::Cpu)?)?),
        Kind::TrainStep => None,
    };
    // One timed run: total ms and its phases (train: forward, backward, optimizer).
    let vars = vm.all_vars();
    let mut once_with = |fused_on: bool, tracked: bool, workers: usize| -> anyhow::Result<(f64, [f64; 3])> {
        let policy = if tracked { &policy } else { frozen.as_ref().unwrap_or(&policy) };
        fused::set_enabled(fused_on);
        let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
        let t0 = Instant::now();
        let mut phases = [0.0; 3];
        match kind {
            Kind::TrainStep if workers > 1 => {
                // What `unimpa train` runs with train.workers: forward and backward of each share
                // on its own thread (phases[1] holds both), then one AdamW step.
                let (_, grads, _) = train::split_backward(b, workers, &vars, |lo, len| {
                    let future = x.future.as_ref().map(|f| f.narrow(0, lo, len)).transpose()?;
                    let (l_act, l_lat) = policy.unimpa_loss(
                        &x.obs.narrow(lo, len)?,
                        &x.actions.narrow(0, lo, len)?,
                        &x.noise.narrow(0, lo, len)?,
                        &x.rho.narrow(0, lo, len)?,
                        future.as_ref(),
                    )?;
                    Ok((l_lat.map_or(Ok(l_act.clone()), |l| &l_act + l)?, ()))
                })?;
                phases[1] = ms(t0);
                let t2 = Instant::now();
                opt.step(&grads, 1e-7, Some(1.0))?;
                phases[2] = ms(t2);
            }
            Kind::TrainStep => {
                let (l_act, l_lat) = policy.unimpa_loss(&x.obs, &x.actions, &x.noise, &x.rho, x.future.as_ref())?;
                let loss = match l_lat {
                    Some(l) => (l_act + l)?,
                    None => l_act,
                };
                loss.to_scalar::<f32>()?;
                phases[0] = ms(t0);
                let t1 = Instant::now();
                let grads = loss.backward()?;
                phases[1] = ms(t1);
                let t2 = Instant::now();
                // A tiny learning rate: the weights stay where they are, the work is the same.
                opt.step(&grads, 1e-7, Some(1.0))?;
                phases[2] = ms(t2);
            }
            Kind::Infer => {
                let cache = policy.plan_cache(&x.obs)?;
                let chunk = policy.sample(&cache, &x.obs.state, &x.noise)?;
                chunk.flatten_all()?.to_vec1::<f32>()?;
            }
        }
        Ok((ms(t0), phases))
    };
    let infer = kind == Kind::Infer;
    // Warm-up (page faults, thread pools), then alternate the modes.
    let split = if infer { 1 } else { a.workers };
    for _ in 0..2 {
        once_with(true, false, 1)?;
        once_with(false, false, 1)?;
        if split > 1 {
            once_with(true, false, split)?;
        }
    }
    let (mut on, mut off, mut tracked, mut par) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..a.reps {
        off.push(once_with(false, false, 1)?);
        on.push(once_with(true, false, 1)?);
        if infer {
            tracked.push(once_with(true, true, 1)?.0);
        }
        if split > 1 {
            par.push(once_with(true, false, split)?);
        }
    }
    fused::set_enabled(true);
    let phase = |v: &[(f64, [f64; 3])], i: usize| median(&v.iter().map(|r| r.1[i]).collect::<Vec<_>>());
    let phases_on = [phase(&on, 0), phase(&on, 1), phase(&on, 2)];
    let phases_off = [phase(&off, 0), phase(&off, 1), phase(&off, 2)];
    let (on, off): (Vec<f64>, Vec<f64>) = (on.iter().map(|r| r.0).collect(), off.iter().map(|r| r.0).collect());
    let (m_on, m_off) = (median(&on), median(&off));
    let what = match kind {
        Kind::TrainStep => "train step (fwd + bwd + AdamW)",
        Kind::Infer => "inference (one plan: prefix + world + Euler steps)",
    };
    let unit = if kind == Kind::TrainStep { "samples/s" } else { "plans/s" };
    let rate = |ms: f64| b as f64 * 1e3 / ms;
    let reference = match &a.reference {
        Some(p) => {
            let t = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            let v: serde_json::Value = serde_json::from_str(&t).with_context(|| format!("{}: not JSON", p.display()))?;
            let key = if kind == Kind::TrainStep { "train_step_ms" } else { "infer_ms" };
            Some(v[key].as_f64().with_context(|| format!("{}: no number '{key}'", p.display()))?)
        }
        None => None,
    };
    let m = machine();
    println!(
        "{what}: preset {} ({} params), batch {b}, {} reps, matmul threads {}, candle elementwise threads {}, {}, {}, profile {}",
        cfg.preset,
        params,
        a.reps,
        m["matmul_threads"],
        m["elementwise_threads"].as_str().unwrap_or(""),
        m["simd"].as_str().unwrap_or(""),
        m["cpu"].as_str().unwrap_or(""),
        unimpa_msg::build_profile()
    );
    let train = kind == Kind::TrainStep;
    println!(
        "| kernels | ms (median) | {unit} | speed-up vs composed |{}{}",
        if train { " fwd / bwd / AdamW ms |" } else { "" },
        if reference.is_some() { " vs PyTorch |" } else { "" }
    );
    println!("|---|---|---|---|{}{}", if train { "---|" } else { "" }, if reference.is_some() { "---|" } else { "" });
    for (name, ms, ph) in [("composed (primitive candle ops)", m_off, phases_off), ("fused", m_on, phases_on)] {
        let split = if train { format!(" {:.1} / {:.1} / {:.1} |", ph[0], ph[1], ph[2]) } else { String::new() };
        let vs = reference.map(|r| format!(" {:.2}x |", r / ms)).unwrap_or_default();
        println!("| {name} | {ms:.1} | {:.1} | {:.2}x |{split}{vs}", rate(ms), m_off / ms);
    }
    if split > 1 {
        let t = median(&par.iter().map(|r| r.0).collect::<Vec<_>>());
        let ph = [phase(&par, 1), phase(&par, 2)];
        let vs = reference.map(|r| format!(" {:.2}x |", r / t)).unwrap_or_default();
        println!(
            "| fused, batch split over {split} threads (train.workers) | {t:.1} | {:.1} | {:.2}x | fwd + bwd {:.1} / {:.1} |{vs}",
            rate(t),
            m_off / t,
            ph[0],
            ph[1]
        );
    }
    if infer {
        let t = median(&tracked);
        let vs = reference.map(|r| format!(" {:.2}x |", r / t)).unwrap_or_default();
        println!("| fused, weights as training Vars (ops recorded) | {t:.1} | {:.1} | {:.2}x |{vs}", rate(t), m_off / t);
    }
    if let Some(r) = reference {
        println!("| PyTorch reference | {r:.1} | {:.1} | {:.2}x |{} 1.00x |", rate(r), m_off / r, if train { " |" } else { "" });
    }
    if let Some(p) = &a.json {
        let doc = json!({
            "bench": if kind == Kind::TrainStep { "train-step" } else { "infer" },
            "preset": cfg.preset, "params": params, "batch": b, "reps": a.reps, "machine": m,
            "composed_ms": m_off, "fused_ms": m_on, "composed_all_ms": off, "fused_all_ms": on,
            "fused_vars_all_ms": tracked,
            "split_workers": split, "split_all_ms": par.iter().map(|r| r.0).collect::<Vec<_>>(),
            "phases_ms": {"names": ["forward", "backward", "adamw"], "composed": phases_off, "fused": phases_on},
            "pytorch_ms": reference,
        });
        std::fs::write(p, serde_json::to_string_pretty(&doc)?).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
