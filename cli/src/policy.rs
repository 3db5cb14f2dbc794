//! `unimpa train`, `unimpa model info` and `unimpa bench denoise`.

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::path::Path;
use std::time::Instant;
use unimpa_model::denoise_plan::{DenoisePlan, ExpertLayout};
use unimpa_model::run::TrainConfig;
use unimpa_model::tokenizer::WordHashTokenizer;
use unimpa_model::{Observation, Policy, PolicyConfig, Rng};

/// `unimpa train --config <yml> --data <dir> --out <run>` (resumes when `<run>` has a checkpoint).
pub fn train(
    config: &Path,
    data: &Path,
    out: &Path,
    steps: Option<usize>,
    until: Option<usize>,
    set: &[String],
) -> anyhow::Result<()> {
    let mut cfg = read_train_config(config, set)?;
    if let Some(s) = steps {
        cfg.train.steps = s;
    }
    let ds = unimpa_datasets::LeRobotDataset::open(data)?;
    let mut t = policy_trainer::Trainer::new(cfg, &ds, out)?;
    let start_step = t.learner.step;
    let t0 = Instant::now();
    let metrics = t.run(until)?;
    let secs = t0.elapsed().as_secs_f64();
    let done = t.learner.step - start_step;
    let bs = t.learner.cfg.train.batch_size;
    let (first, last) = (metrics.first().map(|m| m.loss), metrics.last().map(|m| m.loss));
    println!(
        "trained {} ({} params) steps {start_step}..{} on {} frames (of {} in the dataset): loss {} -> {}, {:.1} samples/s ({:.0} ms/step), run dir {}",
        t.learner.cfg.model.preset,
        t.learner.param_count(),
        t.learner.step,
        t.source.frames(),
        ds.num_frames(),
        first.map(|l| format!("{l:.4}")).unwrap_or("-".into()),
        last.map(|l| format!("{l:.4}")).unwrap_or("-".into()),
        (done * bs) as f64 / secs.max(1e-9),
        1000.0 * secs / done.max(1) as f64,
        out.display()
    );
    Ok(())
}

/// A training config file with `--set` overrides applied (errors name the file and key).
fn read_train_config(config: &Path, set: &[String]) -> anyhow::Result<TrainConfig> {
    let text = std::fs::read_to_string(config).map_err(|e| anyhow::anyhow!("{}: {e}", config.display()))?;
    TrainConfig::from_yaml_with_overrides(&text, &config.display().to_string(), set)
}

fn preset_or_file(preset: &str) -> anyhow::Result<PolicyConfig> {
    let p = Path::new(preset);
    if p.extension().is_some_and(|e| e == "yml" || e == "yaml") {
        PolicyConfig::from_yaml_file(p)
    } else {
        PolicyConfig::preset(preset)
    }
}

/// `unimpa model info --preset <name>`: parameter counts per part, without allocating weights.
pub fn model_info(preset: &str, keys: bool) -> anyhow::Result<()> {
    let cfg = preset_or_file(preset)?;
    let params = unimpa_model::policy_parameters(&cfg)?;
    let count =
        |p: &str| params.iter().filter(|(n, _)| n.starts_with(p)).map(|(_, s)| s.iter().product::<usize>()).sum::<usize>();
    let total: usize = params.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    let m = "paligemma_with_expert.paligemma.model.";
    println!("preset {} : {} parameters ({:.1} M)", cfg.preset, total, total as f64 / 1e6);
    for (name, p) in [
        ("vision tower", format!("{m}vision_tower")),
        ("projector", format!("{m}multi_modal_projector")),
        ("backbone (incl. embedding)", format!("{m}language_model")),
        ("action expert", "paligemma_with_expert.gemma_expert".into()),
    ] {
        println!("  {name:<28} {:>14}", count(&p));
    }
    let world = count("world_queries") + count("latent_head");
    if cfg.world.is_some() {
        println!("  {:<28} {:>14}", "World Expert", count("paligemma_with_expert.world_expert"));
        println!("  {:<28} {:>14}", "world queries + latent head", world);
    }
    println!("  {:<28} {:>14}", "action/time/state heads", total - count("paligemma_with_expert") - world);
    let world_tokens = cfg.world.as_ref().map_or(String::new(), |w| format!(", {} world tokens", w.tokens));
    println!("prefix {} tokens{world_tokens}, action block {} tokens", cfg.prefix_len(), cfg.suffix_len());
    if keys {
        for (n, s) in &params {
            println!("{n} {s:?}");
        }
    }
    Ok(())
}

/// A random observation batch of `b` (images in [-1, 1], one instruction, normal state).
pub(crate) fn random_obs(cfg: &PolicyConfig, b: usize, rng: &mut Rng) -> anyhow::Result<Observation> {
    let s = cfg.vision.image_size;
    let n = b * cfg.views * 3 * s * s;
    let images = Tensor::from_vec(
        rng.normals(n).iter().map(|v| v.clamp(-1.0, 1.0)).collect::<Vec<_>>(),
        (b, cfg.views, 3, s, s),
        &Device::Cpu,
    )?;
    let t = WordHashTokenizer::new(cfg.text_vocab(), cfg.max_text_tokens).encode("pick up the puck and place it at the goal");
    let state = Tensor::from_vec(rng.normals(b * cfg.state_dim), (b, cfg.state_dim), &Device::Cpu)?;
    Ok(Observation { images, text: t.ids.repeat(b), text_valid: t.valid.repeat(b), state, prior: None, privileged: None })
}

/// `reps` rounds (after one warm-up round) of every function once, in order: the times in ms,
/// one vector per function.
pub(crate) fn interleaved_ms(
    fs: &mut [Box<dyn FnMut() -> anyhow::Result<()> + '_>],
    reps: usize,
) -> anyhow::Result<Vec<Vec<f64>>> {
    let mut out = vec![Vec::with_capacity(reps); fs.len()];
    for round in 0..=reps {
        for (f, v) in fs.iter_mut().zip(out.iter_mut()) {
            let t = Instant::now();
            f()?;
            if round > 0 {
                v.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    Ok(out)
}

pub(crate) fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

pub(crate) fn median_ms(mut f: impl FnMut() -> anyhow::Result<()>, reps: usize) -> anyhow::Result<f64> {
    f()?; // warm-up
    let mut v = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(&v))
}

/// `unimpa bench denoise --preset <p>`: one observation (batch 1), measured in one run:
/// one uncached forward (prefix + action block), the cached 10-step sampler
/// (prefix once + 10 action-block passes reading the cache), and the naive
/// sampler that recomputes the whole forward at each step.
pub fn bench_denoise(preset: &str, reps: usize) -> anyhow::Result<()> {
    let cfg = preset_or_file(preset)?;
    let params = unimpa_model::policy_parameters(&cfg)?;
    let total: usize = params.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
    let bytes = total * 4;
    let avail = mem_available().unwrap_or(0);
    if avail > 0 && bytes as f64 > 0.7 * avail as f64 {
        println!(
            "preset {}: {total} parameters = {:.1} GB of f32, more than 70% of the {:.1} GB available: not run",
            cfg.preset,
            bytes as f64 / 1e9,
            avail as f64 / 1e9
        );
        return Ok(());
    }
    eprintln!("building {} with random weights ({:.1} M parameters)...", cfg.preset, total as f64 / 1e6);
    let vb = VarBuilder::from_backend(Box::new(unimpa_model::shapes::RandomWeights { seed: 0 }), DType::F32, Device::Cpu);
    let p = Policy::new(&cfg, vb)?;
    let mut rng = Rng::new(1);
    let obs = random_obs(&cfg, 1, &mut rng)?;
    let noise = Tensor::from_vec(rng.normals(cfg.chunk * cfg.action_dim), (1, cfg.chunk, cfg.action_dim), &Device::Cpu)?;
    let rho = Tensor::new(&[0.5f32], &Device::Cpu)?;
    // Big presets (paper: seconds per forward on 2 cores) are timed once, and
    // the naive sampler is then n x one forward rather than run.
    let probe = Instant::now();
    p.velocity_full(&obs, &noise, &rho)?;
    let slow = probe.elapsed().as_secs_f64() > 2.0;
    let reps = if slow { 1 } else { reps };
    let cache = p.prefix_cache(&obs)?;
    // The flow-denoiser packs the expert's weights once, when it loads (`ExpertLayout`), and
    // every plan reads them: so does the deployed row here.
    let layout = ExpertLayout::new(&p)?;
    let mut plan = match &layout {
        Some(l) => DenoisePlan::with_layout(&p, l, &cache, &obs.state, None, 1)?,
        None => None,
    };
    // Every row timed once per round, the rounds interleaved, so that each ratio to the forward
    // pairs measurements taken within milliseconds of each other: on this machine one row's
    // median moved by up to 1.5x between runs seconds apart, which made ratios of separately
    // timed rows wander from 1.1x to 1.8x.
    let mut rows: Vec<Box<dyn FnMut() -> anyhow::Result<()> + '_>> = vec![
        Box::new(|| p.velocity_full(&obs, &noise, &rho).map(drop).map_err(Into::into)),
        Box::new(|| p.prefix_cache(&obs).map(drop).map_err(Into::into)),
        Box::new(|| p.velocity(&cache, &obs.state, &noise, &rho).map(drop).map_err(Into::into)),
        // The sampler the denoiser runs (the preallocated plan, `denoise_plan`) and the same
        // integration as candle ops, both from a fresh prefix as a plan is.
        Box::new(|| {
            let c = p.prefix_cache(&obs)?;
            drop(p.sample_with_prior_ops(&c, &obs.state, None, &noise)?);
            Ok(())
        }),
        Box::new(|| {
            if let Some(l) = &layout {
                drop(DenoisePlan::with_layout(&p, l, &cache, &obs.state, None, 1)?);
            }
            Ok(())
        }),
        Box::new(|| match plan.as_mut() {
            Some(plan) => plan.sample(&noise).map(drop).map_err(Into::into),
            None => Ok(()),
        }),
        Box::new(|| {
            let c = p.prefix_cache(&obs)?;
            drop(p.sample_with_layout(layout.as_ref(), &c, &obs.state, None, &noise)?);
            Ok(())
        }),
        Box::new(|| ExpertLayout::new(&p).map(drop).map_err(Into::into)),
    ];
    let times = interleaved_ms(&mut rows, reps)?;
    drop(rows);
    let has_plan = plan.is_some();
    let med = |i: usize| median(&times[i]);
    // Each row's time over the same round's forward, the median over the rounds.
    let ratio = |i: usize| median(&times[i].iter().zip(&times[0]).map(|(t, f)| t / f).collect::<Vec<_>>());
    let (one, prefix, step, cached_ops, plan_setup, cached, packing) = (med(0), med(1), med(2), med(3), med(4), med(6), med(7));
    let plan_steps = if has_plan { med(5) } else { f64::NAN };
    let plan_vs_ops = p
        .sample(&cache, &obs.state, &noise)?
        .sub(&p.sample_with_prior_ops(&cache, &obs.state, None, &noise)?)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f32>()?;
    // Multiply-adds of each part (the fused kernels' products, counted once, outside the timing).
    let macs = |f: &mut dyn FnMut() -> anyhow::Result<()>| -> anyhow::Result<f64> {
        let before = unimpa_model::fused::product_macs();
        f()?;
        Ok((unimpa_model::fused::product_macs() - before) as f64)
    };
    let mac_one = macs(&mut || p.velocity_full(&obs, &noise, &rho).map(drop).map_err(Into::into))?;
    let mac_prefix = macs(&mut || p.prefix_cache(&obs).map(drop).map_err(Into::into))?;
    let mac_steps = match plan.as_mut() {
        Some(plan) => macs(&mut || plan.sample(&noise).map(drop).map_err(Into::into))?,
        None => f64::NAN,
    };
    let n = cfg.denoise_steps;
    let (naive, naive_note, d) = if slow {
        (one * n as f64, "(estimated: n x one forward)", f32::NAN)
    } else {
        let naive = median_ms(|| p.sample_uncached(&obs, &noise).map(drop).map_err(Into::into), reps.clamp(1, 3))?;
        let d = p
            .sample(&cache, &obs.state, &noise)?
            .sub(&p.sample_uncached(&obs, &noise)?)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?;
        (naive, "", d)
    };
    println!(
        "bench denoise: preset {} ({:.2} M params), batch 1, prefix {} tokens, action block {} tokens, {n} Euler steps, {} threads, {} rep(s), profile {}",
        cfg.preset,
        total as f64 / 1e6,
        cfg.prefix_len(),
        cfg.suffix_len(),
        candle_core::utils::get_num_threads(),
        reps,
        unimpa_msg::build_profile()
    );
    println!("| measurement                                  | median ms | ratio |");
    println!("|----------------------------------------------|----------:|------:|");
    println!("| one uncached forward (prefix + action block) | {one:>9.2} |  1.00 |");
    println!("| prefix only (vlm-prefix)                     | {prefix:>9.2} | {:>5.2} |", ratio(1));
    println!("| one cached action-block step, candle ops     | {step:>9.2} | {:>5.2} |", ratio(2));
    println!("| cached sampling, candle ops: prefix + {n:>2} steps | {cached_ops:>9.2} | {:>5.2} |", ratio(3));
    println!("| expert weights packed (once, at load)        | {packing:>9.2} | {:>5.2} |", ratio(7));
    println!("| preallocated plan: its setup                 | {plan_setup:>9.2} | {:>5.2} |", ratio(4));
    println!("| preallocated plan: its {n:>2} steps              | {plan_steps:>9.2} | {:>5.2} |", ratio(5));
    println!("| cached sampling, preallocated plan (deployed) | {cached:>9.2} | {:>5.2} |", ratio(6));
    println!("| naive sampling: {n:>2} full forwards              | {naive:>9.2} | {:>5.2} | {naive_note}", naive / one);
    println!(
        "cached / one forward = {:.2}x (goal <= 1.5x; candle ops {:.2}x; medians of per-round ratios); \
         naive / cached = {:.2}x faster (goal >= 5x); max |cached - naive| = {d:.2e}; max |plan - candle ops| = {plan_vs_ops:.2e}",
        ratio(6),
        ratio(3),
        naive / cached
    );
    // The arithmetic floor of the ratio: were every multiply-add as cheap in the 10 small steps
    // as in one forward, cached sampling would cost (prefix + steps) / forward of them.
    let rate = |m: f64, ms: f64| m / ms / 1e6;
    println!(
        "multiply-adds in products: one forward {:.1} M, prefix {:.1} M, {n} plan steps {:.1} M ({:.2} M each); \
         at the forward's cost per multiply-add, cached / one forward = {:.2}x; \
         rates: forward {:.1}, prefix {:.1}, plan steps {:.1} GMAC/s",
        mac_one / 1e6,
        mac_prefix / 1e6,
        mac_steps / 1e6,
        mac_steps / n as f64 / 1e6,
        (mac_prefix + mac_steps) / mac_one,
        rate(mac_one, one),
        rate(mac_prefix, prefix),
        rate(mac_steps, plan_steps)
    );
    Ok(())
}

pub(crate) fn mem_available() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = s.lines().find(|l| l.starts_with("MemAvailable:"))?;
    line.split_whitespace().nth(1)?.parse::<u64>().ok().map(|kb| kb * 1024)
}

/// Checks `--checkpoint` (a run directory with config.yml + checkpoint/ that loads) and returns its config.
pub fn run_config(dir: &Path) -> anyhow::Result<TrainConfig> {
    unimpa_model::run::load_run(dir, &Device::Cpu).map(|r| r.cfg).with_context(|| format!("checkpoint {}", dir.display()))
}

/// `unimpa bench loader`: what assembling one batch costs (gather, colour
/// jitter, paraphrases) for a training config, with its augmentation and with
/// it off, against one training step of the same config. `Trainer::run` builds
/// the next batch on a second thread, so the loader is off the step's path as
/// long as its time stays under the step's.
pub fn bench_loader(config: &Path, data: &Path, set: &[String], batches: usize, steps: usize) -> anyhow::Result<()> {
    let cfg = read_train_config(config, set)?;
    let ds = unimpa_datasets::LeRobotDataset::open(data)?;
    let batches = batches.max(1);
    let time_loader = |cfg: &TrainConfig| -> anyhow::Result<f64> {
        let mut src = policy_trainer::BatchSource::new(cfg, &ds)?;
        src.next_batch()?;
        let t0 = Instant::now();
        for _ in 0..batches {
            std::hint::black_box(src.next_batch()?);
        }
        Ok(1e3 * t0.elapsed().as_secs_f64() / batches as f64)
    };
    let mut off = cfg.clone();
    off.data.augment = Default::default();
    let mut rows = vec![("loader, augmentation off", time_loader(&off)?)];
    if !cfg.data.augment.is_off() {
        rows.push(("loader, the config's augmentation", time_loader(&cfg)?));
    }
    if steps > 0 {
        let out = std::env::temp_dir().join(format!("unimpa-bench-loader-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let mut t = policy_trainer::Trainer::new(cfg.clone(), &ds, &out)?;
        let one = |t: &mut policy_trainer::Trainer| -> anyhow::Result<f64> {
            let raw = t.source.next_batch()?;
            let t0 = Instant::now();
            t.learner.train_step(&raw)?;
            Ok(t0.elapsed().as_secs_f64())
        };
        one(&mut t)?;
        let mut secs = Vec::new();
        for _ in 0..steps {
            secs.push(one(&mut t)?);
        }
        secs.sort_by(f64::total_cmp);
        rows.push(("training step (median)", 1e3 * secs[secs.len() / 2]));
        let _ = std::fs::remove_dir_all(&out);
    }
    println!(
        "bench loader: {} at batch {}, {} ({} frames); profile: {}",
        config.display(),
        cfg.train.batch_size,
        data.display(),
        ds.num_frames(),
        if cfg!(debug_assertions) { "dev (target/debug, what the trainers run)" } else { "release" }
    );
    println!("| what | ms per batch |\n|---|---:|");
    for (what, ms) in &rows {
        println!("| {what} | {ms:.1} |");
    }
    Ok(())
}
