//! Training utilities: seeded init, AdamW with saved state, warm-up + cosine
//! schedule, global-norm gradient clipping, and checkpoints as safetensors
//! (weights + config + optimizer moments + step) that are refused with a
//! message when truncated or mismatched.

use crate::rng::Rng;
use anyhow::{bail, Context};
use candle_core::{backprop::GradStore, DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use std::collections::HashMap;
use std::path::Path;

/// The process's pool of `n` worker threads for [`split_backward`], built on first use.
fn worker_pool(n: usize) -> anyhow::Result<&'static rayon::ThreadPool> {
    use std::sync::{Mutex, OnceLock};
    static POOLS: OnceLock<Mutex<HashMap<usize, &'static rayon::ThreadPool>>> = OnceLock::new();
    let mut pools =
        POOLS.get_or_init(|| Mutex::new(HashMap::new())).lock().map_err(|_| anyhow::anyhow!("worker pools poisoned"))?;
    if let Some(p) = pools.get(&n) {
        return Ok(p);
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .thread_name(|i| format!("train-worker-{}", i + 1))
        .build()
        .context("starting the training worker threads")?;
    let pool: &'static rayon::ThreadPool = Box::leak(Box::new(pool));
    pools.insert(n, pool);
    Ok(pool)
}

/// Data parallelism on one machine (`train.workers`): a batch of `b` samples split into
/// `workers` contiguous parts of nearly equal size, `loss(lo, len)` of each part built and
/// differentiated on its own thread (the first on the calling one), each part's loss scaled by
/// its share `len / b` before the backward pass, and the parts' gradients of `vars` added.
/// For a loss that is a mean over samples this is the batch's gradient up to summation order.
/// Returns the batch's loss (the sum of the scaled part losses), the gradients (the first
/// part's store, holding the sums for `vars`) and each part's share and extra output `M`.
pub fn split_backward<M: Send>(
    b: usize,
    workers: usize,
    vars: &[Var],
    loss: impl Fn(usize, usize) -> anyhow::Result<(Tensor, M)> + Sync,
) -> anyhow::Result<(f64, GradStore, Vec<(f64, M)>)> {
    let workers = workers.clamp(1, b.max(1));
    let parts: Vec<(usize, usize)> = (0..workers).map(|i| (i * b / workers, (i + 1) * b / workers - i * b / workers)).collect();
    let run = |&(lo, len): &(usize, usize)| -> anyhow::Result<(f64, GradStore, f64, M)> {
        let share = len as f64 / b.max(1) as f64;
        let (l, m) = loss(lo, len)?;
        let l = if workers == 1 { l } else { (l * share)? };
        Ok((l.to_scalar::<f32>()? as f64, l.backward()?, share, m))
    };
    let mut slots: Vec<Option<anyhow::Result<_>>> = (0..workers).map(|_| None).collect();
    let (first, rest) = slots.split_at_mut(1);
    if workers > 1 {
        // Parts 1.. on the pool's threads, part 0 on this one. The threads live as long as the
        // process: a thread spawned per step started with an empty allocator heap, and its
        // page faults (`clear_page` in the kernel) were 10% of a split step under `perf`.
        worker_pool(workers - 1)?.in_place_scope(|sc| {
            let run = &run;
            for (slot, p) in rest.iter_mut().zip(&parts[1..]) {
                sc.spawn(move |_| *slot = Some(run(p)));
            }
            first[0] = Some(run(&parts[0]));
        });
    } else {
        first[0] = Some(run(&parts[0]));
    }
    let mut results = slots
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(anyhow::anyhow!("a training worker did not run"))))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let total: f64 = results.iter().map(|r| r.0).sum();
    let (_, mut grads, share0, m0) = results.remove(0);
    for var in vars {
        let mut g = grads.get(var.as_tensor()).cloned();
        for (_, other, _, _) in &results {
            if let Some(o) = other.get(var.as_tensor()) {
                g = Some(match g {
                    Some(g) => (g + o)?,
                    None => o.clone(),
                });
            }
        }
        if let Some(g) = g {
            grads.insert(var.as_tensor(), g);
        }
    }
    let extras = std::iter::once((share0, m0)).chain(results.into_iter().map(|(_, _, s, m)| (s, m))).collect();
    Ok((total, grads, extras))
}

/// Variables of a VarMap, sorted by name (a stable order for init and the optimizer).
pub fn sorted_vars(vm: &VarMap) -> Vec<(String, Var)> {
    let data = vm.data().lock().map(|d| d.clone()).unwrap_or_default();
    let mut v: Vec<(String, Var)> = data.into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Seeded re-initialisation (candle's CPU init is not seedable): matrices
/// uniform in +-1/sqrt(fan_in), embeddings N(0, 0.02), biases and the World
/// Expert's transition queries 0; other 1-D vectors (norm weights) keep
/// their constant init.
pub fn seeded_init(vm: &VarMap, seed: u64) -> candle_core::Result<()> {
    let mut rng = Rng::new(seed);
    for (name, var) in sorted_vars(vm) {
        let shape = var.shape().clone();
        let dims = shape.dims();
        let n = shape.elem_count();
        let vals: Option<Vec<f32>> = if dims.len() >= 2 {
            if name.ends_with("world_queries") {
                // UniMPA's transition queries start at zero (Eq. expert_inputs).
                Some(vec![0.0; n])
            } else if name.contains("embed_tokens") || name.contains("position_embedding") {
                Some((0..n).map(|_| (rng.normal() * 0.02) as f32).collect())
            } else {
                let fan_in: usize = dims[1..].iter().product();
                let b = 1.0 / (fan_in.max(1) as f64).sqrt();
                Some((0..n).map(|_| ((rng.uniform() * 2.0 - 1.0) * b) as f32).collect())
            }
        } else if name.ends_with(".bias") || name.ends_with("_bias") {
            Some(vec![0.0; n])
        } else {
            None
        };
        if let Some(v) = vals {
            var.set(&Tensor::from_vec(v, shape, var.device())?)?;
        }
    }
    Ok(())
}

pub fn param_count(vm: &VarMap) -> usize {
    sorted_vars(vm).iter().map(|(_, v)| v.elem_count()).sum()
}

/// Linear warm-up to `peak`, then cosine decay to `peak * final_ratio` at `total`.
pub fn lr_at(step: usize, peak: f64, warmup: usize, total: usize, final_ratio: f64) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1);
    let p = ((step - warmup) as f64 / span as f64).min(1.0);
    let lo = peak * final_ratio;
    lo + 0.5 * (peak - lo) * (1.0 + (std::f64::consts::PI * p).cos())
}

/// AdamW (decoupled weight decay, on matrices only) with its moments kept as
/// tensors so they can be checkpointed.
pub struct AdamW {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    pub step: usize,
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl AdamW {
    pub fn new(vm: &VarMap, beta1: f64, beta2: f64, eps: f64, weight_decay: f64) -> candle_core::Result<Self> {
        let vars = sorted_vars(vm);
        let m = vars.iter().map(|(_, v)| v.zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        let v2 = vars.iter().map(|(_, v)| v.zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { beta1, beta2, eps, weight_decay, step: 0, vars, m, v: v2 })
    }

    /// Global L2 norm of the gradients.
    pub fn grad_norm(&self, grads: &GradStore) -> candle_core::Result<f64> {
        let mut sq = 0f64;
        for (_, var) in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                sq += crate::fused::sum_sq(g)?;
            }
        }
        Ok(sq.sqrt())
    }

    /// One update at learning rate `lr`; gradients are scaled so their global
    /// norm is at most `clip` (if set). Returns the norm before clipping.
    pub fn step(&mut self, grads: &GradStore, lr: f64, clip: Option<f64>) -> candle_core::Result<f64> {
        let norm = self.grad_norm(grads)?;
        if !norm.is_finite() {
            candle_core::bail!("gradient norm is {norm}: refusing the update (check the learning rate and the data)");
        }
        let factor = match clip {
            Some(c) if norm > c => c / norm,
            _ => 1.0,
        };
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(t);
        let c2 = 1.0 - b2.powi(t);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let decay = if var.rank() >= 2 { 1.0 - lr * self.weight_decay } else { 1.0 };
            if crate::fused::enabled() && var.dtype() == DType::F32 && var.device().is_cpu() && var.is_contiguous() {
                let step = crate::fused::AdamWStep { lr, beta1: b1, beta2: b2, c1, c2, eps: self.eps, decay, factor };
                crate::fused::adamw_update(var.as_tensor(), g, &self.m[i], &self.v[i], &step)?;
                continue;
            }
            let g = (g * factor)?;
            self.m[i] = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?;
            self.v[i] = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let upd = (&self.m[i] / c1)?.div(&((&self.v[i] / c2)?.sqrt()? + self.eps)?)?;
            let theta = ((var.as_tensor() * decay)? - (upd * lr)?)?;
            var.set(&theta)?;
        }
        Ok(norm)
    }

    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.vars.len());
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.push((format!("m.{name}"), self.m[i].clone()));
            out.push((format!("v.{name}"), self.v[i].clone()));
        }
        out
    }

    pub fn load_state(&mut self, map: &HashMap<String, Tensor>, step: usize) -> anyhow::Result<()> {
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (kind, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{kind}.{name}");
                let t = map.get(&key).with_context(|| format!("optimizer state has no '{key}'"))?;
                if t.shape() != var.shape() {
                    bail!("optimizer state '{key}': shape {:?}, variable has {:?}", t.shape(), var.shape());
                }
                // A copy of its own: the fused step updates the moments in place.
                *slot = t.to_dtype(DType::F32)?.contiguous()?.copy()?;
            }
        }
        self.step = step;
        Ok(())
    }
}

/// Exponential moving average of the weights (key `train.ema`), updated after
/// every optimiser step: `w_bar = d_t w_bar + (1 - d_t) w` with the warm-up
/// `d_t = min(decay, (1 + t) / (10 + t))` (t = updates so far), so early
/// averages are not dominated by the random initialisation. Evaluation and
/// the shipped checkpoints use `w_bar`.
pub struct Ema {
    pub decay: f64,
    /// Updates applied so far.
    pub updates: usize,
    vars: Vec<(String, Var)>,
    shadow: Vec<Tensor>,
}

impl Ema {
    /// Starts the average at the current weights.
    pub fn new(vm: &VarMap, decay: f64) -> candle_core::Result<Self> {
        let vars = sorted_vars(vm);
        let shadow = vars.iter().map(|(_, v)| v.as_tensor().contiguous()?.copy()).collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { decay, updates: 0, vars, shadow })
    }

    /// The decay of the next update.
    pub fn current_decay(&self) -> f64 {
        let t = self.updates as f64;
        self.decay.min((1.0 + t) / (10.0 + t))
    }

    /// Folds the current weights into the average.
    pub fn update(&mut self) -> candle_core::Result<()> {
        let d = self.current_decay();
        for ((_, var), sh) in self.vars.iter().zip(&self.shadow) {
            if var.dtype() == DType::F32 && var.device().is_cpu() {
                crate::fused::ema_update(sh, var.as_tensor(), d)?;
            } else {
                candle_core::bail!("ema: f32 CPU variables only");
            }
        }
        self.updates += 1;
        Ok(())
    }

    /// The averaged weights under the variables' names.
    pub fn weights(&self) -> Vec<(String, Tensor)> {
        self.vars.iter().zip(&self.shadow).map(|((n, _), t)| (n.clone(), t.clone())).collect()
    }

    /// Restores the average from a checkpoint written by [`weights`](Self::weights).
    pub fn load(&mut self, map: &HashMap<String, Tensor>, updates: usize, origin: &str) -> anyhow::Result<()> {
        for ((name, var), slot) in self.vars.iter().zip(self.shadow.iter_mut()) {
            let t = map.get(name).with_context(|| format!("{origin}: no '{name}'"))?;
            if t.shape() != var.shape() {
                bail!("{origin}: '{name}' has shape {:?}, the variable {:?}", t.shape(), var.shape());
            }
            *slot = t.to_dtype(DType::F32)?.contiguous()?.copy()?;
        }
        self.updates = updates;
        Ok(())
    }
}

/// Writes tensors + string metadata to `path` atomically (temp file, then rename).
pub fn save_safetensors(path: &Path, tensors: &[(String, Tensor)], meta: HashMap<String, String>) -> anyhow::Result<()> {
    let tmp = path.with_extension("safetensors.tmp");
    let data: Vec<(String, Tensor)> =
        tensors.iter().map(|(k, t)| Ok((k.clone(), t.contiguous()?))).collect::<candle_core::Result<_>>()?;
    safetensors::serialize_to_file(data.iter().map(|(k, t)| (k.as_str(), t)), Some(meta), &tmp)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} -> {}", tmp.display(), path.display()))?;
    Ok(())
}

/// Reads a safetensors file: tensors and metadata; a truncated or corrupt file is an error naming it.
pub fn load_safetensors(path: &Path, dev: &Device) -> anyhow::Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: not a valid safetensors file (truncated or corrupt?): {e}", path.display()))?;
    let meta = safetensors::SafeTensors::read_metadata(&bytes)
        .map(|(_, m)| m.metadata().clone().unwrap_or_default())
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let t =
            candle_core::safetensors::Load::load(&view, dev).with_context(|| format!("{}: tensor '{name}'", path.display()))?;
        out.insert(name, t);
    }
    Ok((out, meta))
}

/// Copies loaded tensors into the VarMap's variables; every variable must be
/// present with its shape (extra tensors are an error too: wrong checkpoint).
pub fn assign_vars(vm: &VarMap, map: &HashMap<String, Tensor>, origin: &str) -> anyhow::Result<()> {
    let vars = sorted_vars(vm);
    for (name, var) in &vars {
        let t = map.get(name).with_context(|| format!("{origin}: missing weight '{name}'"))?;
        if t.shape() != var.shape() {
            bail!("{origin}: weight '{name}' has shape {:?}, the model expects {:?}", t.shape().dims(), var.shape().dims());
        }
        var.set(&t.to_dtype(DType::F32)?)?;
    }
    if map.len() != vars.len() {
        let known: std::collections::HashSet<&str> = vars.iter().map(|(n, _)| n.as_str()).collect();
        let extra: Vec<&String> = map.keys().filter(|k| !known.contains(k.as_str())).take(3).collect();
        bail!(
            "{origin}: {} weights the model does not have (e.g. {extra:?}): a checkpoint of another config?",
            map.len() - vars.len()
        );
    }
    Ok(())
}

/// A builder over the variables' current values as plain tensors (sharing their
/// storage, no copy): a model built from it records no autograd ops. Models
/// built from the `VarMap` itself record every op's inputs (the weights are
/// `Var`s), which at inference keeps intermediates alive for nothing, and
/// keeps a carried recurrent state's whole history alive.
pub fn inference_builder(vm: &VarMap, dev: &Device) -> anyhow::Result<VarBuilder<'static>> {
    let data = vm.data().lock().map_err(|_| anyhow::anyhow!("the model's variables are poisoned (a thread panicked)"))?;
    let map: HashMap<String, Tensor> = data.iter().map(|(k, v)| (k.clone(), v.as_tensor().detach())).collect();
    Ok(VarBuilder::from_tensors(map, DType::F32, dev))
}

/// The step of a resumable run from `<ck>/state.json` (`None`: nothing to
/// resume); a run started with another config is refused, naming `run`.
pub fn read_resume_step(ck: &Path, config: &serde_json::Value, run: &Path) -> anyhow::Result<Option<usize>> {
    let state = ck.join("state.json");
    if !state.exists() {
        return Ok(None);
    }
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state)?).map_err(|e| anyhow::anyhow!("{}: {e}", state.display()))?;
    let step = st["step"].as_u64().with_context(|| format!("{}: no 'step'", state.display()))? as usize;
    if st.get("config") != Some(config) {
        bail!("{}: the run was started with another config (see its config.yml); use a new --out", run.display());
    }
    Ok(Some(step))
}

/// Writes `<ck>/state.json` (step + config) atomically, after the weights it describes.
pub fn write_resume_state(ck: &Path, step: usize, config: serde_json::Value) -> anyhow::Result<()> {
    let state = serde_json::json!({"step": step, "config": config});
    let tmp = ck.join("state.json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(&state)?)?;
    std::fs::rename(&tmp, ck.join("state.json"))?;
    Ok(())
}
