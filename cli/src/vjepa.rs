//! `unimpa train vjepa`, `unimpa vjepa probe|encode|cache`, `unimpa bench encode`.

use anyhow::Context;
use candle_core::{Device, Tensor};
use std::path::Path;
use std::time::Instant;
use unimpa_model::vjepa_ckpt;
use vjepa_pretrainer::{probe, ClipFrames, PretrainConfig, Pretrainer};

/// `unimpa train vjepa --config <yml> --data <dir> --out <run> [--steps N] [--until N]`.
pub fn train(config: &Path, data: &Path, out: &Path, steps: Option<usize>, until: Option<usize>) -> anyhow::Result<()> {
    let mut cfg = PretrainConfig::load(config)?;
    if let Some(s) = steps {
        cfg.train.steps = s;
    }
    let ds = unimpa_datasets::LeRobotDataset::open(data)?;
    let mut p = Pretrainer::new(cfg, out)?;
    let frames = ClipFrames::build(&ds, &p.cfg.data.views, p.vcfg.crop_size)?;
    let (enc, pred) = p.param_count();
    let start = p.step;
    let t0 = Instant::now();
    let m = p.run(&frames, until, |_| true)?;
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "V-JEPA pretraining: encoder {enc} + predictor {pred} params, steps {start}..{} on {} frames x {} views: loss {} -> {}, {:.1} clips/s; encoder in {}",
        p.step,
        frames.frames(),
        frames.views.len(),
        m.first().map(|x| format!("{:.4}", x.loss)).unwrap_or("-".into()),
        m.last().map(|x| format!("{:.4}", x.loss)).unwrap_or("-".into()),
        ((p.step - start) * p.cfg.train.batch) as f64 / secs.max(1e-9),
        out.join(vjepa_pretrainer::files::MODEL_DIR).display()
    );
    Ok(())
}

/// `unimpa vjepa probe --model <dir> --data <dir>`: the state probe of a
/// trained encoder next to the same probe on a randomly initialised encoder
/// of the same config (the pretraining's own starting point, seed 0): ridge
/// regression on one mean token and on a 2 x 2 grid of mean tokens, and a
/// 5-nearest-neighbour (cosine) retrieval probe on the mean token.
pub fn probe(
    model: &Path,
    config: Option<&str>,
    data: &Path,
    view: &str,
    state: &str,
    json: Option<&Path>,
) -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let loaded = vjepa_ckpt::load(model, config, &dev)?;
    let ds = unimpa_datasets::LeRobotDataset::open(data)?;
    let frames = ClipFrames::build(&ds, &[view.to_string()], loaded.cfg.crop_size)?;
    let vm = candle_nn::VarMap::new();
    let random = unimpa_model::vjepa::VJepaEncoder::new(
        &loaded.cfg,
        candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &dev).pp("encoder"),
    )?;
    unimpa_model::train::seeded_init(&vm, 0)?;
    println!("state probe ({state} from {view}; test R^2 over held-out episodes):");
    println!("  {:<34} {:>10} {:>10} {:>10}", "encoder", "ridge 1x1", "ridge 2x2", "5-NN cos");
    let trained = probe::probe_set(&loaded.encoder, &frames, &ds, 0, state)?;
    let rand = probe::probe_set(&random, &frames, &ds, 0, state)?;
    for (name, r) in [(model.display().to_string(), &trained), ("random init (same config)".to_string(), &rand)] {
        println!("  {:<34} {:>10.3} {:>10.3} {:>10.3}", name, r.ridge_1x1.r2, r.ridge_2x2.r2, r.knn5.r2);
    }
    if let Some(p) = json {
        let j = serde_json::json!({"model": model.display().to_string(), "view": view, "state": state, "trained": trained, "random": rand});
        std::fs::write(p, serde_json::to_string_pretty(&j)?).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// `unimpa vjepa encode`: `last_hidden_state` (and `pooled`, N_v tokens) of
/// images (`--image`, through the HF processor's transform) or of a
/// preprocessed `pixel_values_videos` tensor (`--pixels`).
pub fn encode(
    model: &Path,
    config: Option<&str>,
    images: &[std::path::PathBuf],
    pixels: Option<&Path>,
    tokens: usize,
    out: &Path,
) -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let m = vjepa_ckpt::load(model, config, &dev)?;
    let s = m.cfg.crop_size;
    let x = match (images.is_empty(), pixels) {
        (false, None) => {
            let mut px = Vec::with_capacity(images.len() * 3 * s * s);
            for p in images {
                let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
                let (w, h, rgb) = unimpa_msg::image::decode_png(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
                px.extend(unimpa_model::vjepa::preprocess_rgb8(&rgb, w, h, s).with_context(|| p.display().to_string())?);
            }
            Tensor::from_vec(px, (images.len(), 1, 3, s, s), &dev)?
        }
        (true, Some(p)) => {
            let (t, _) = unimpa_model::train::load_safetensors(p, &dev)?;
            let x = t.get("pixel_values_videos").with_context(|| format!("{}: no tensor 'pixel_values_videos'", p.display()))?;
            if x.rank() != 5 {
                anyhow::bail!("{}: 'pixel_values_videos' has shape {:?}, expected [B, T, C, H, W]", p.display(), x.dims());
            }
            x.to_dtype(candle_core::DType::F32)?
        }
        _ => anyhow::bail!("give either --image <png>... or --pixels <file.safetensors>"),
    };
    let (b, t, _, h, w) = x.dims5()?;
    let hidden = m.encoder.forward(&x)?;
    let grid = unimpa_model::vjepa::clip_grid(&m.cfg, t, h, w);
    let pooled = unimpa_model::vjepa::pool_tokens(&hidden, grid, tokens)?;
    unimpa_model::train::save_safetensors(
        out,
        &[("last_hidden_state".into(), hidden.clone()), ("pooled".into(), pooled.clone())],
        std::collections::HashMap::new(),
    )?;
    println!(
        "encoded {b} clip(s) of {t} frame(s) {h}x{w}: last_hidden_state {:?}, pooled {:?} -> {}",
        hidden.dims(),
        pooled.dims(),
        out.display()
    );
    Ok(())
}

/// `unimpa vjepa cache --model <dir> --data <dataset>`: per-frame features next to the dataset.
pub fn cache(
    model: &Path,
    config: Option<&str>,
    data: &Path,
    views: &[String],
    tokens: usize,
    batch: usize,
) -> anyhow::Result<()> {
    let ds = unimpa_datasets::LeRobotDataset::open(data)?;
    let enc = vjepa_encoder::FrozenEncoder::load(model, config, tokens)?;
    let views: Vec<String> =
        if views.is_empty() { ds.image_features().iter().map(|s| s.to_string()).collect() } else { views.to_vec() };
    let t0 = Instant::now();
    let dir = vjepa_encoder::cache::build(&ds, &enc, model, &views, batch)?;
    let c = vjepa_encoder::cache::FeatureCache::open(&dir)?;
    println!(
        "feature cache {}: {} frames x {} views x {} tokens x {} dims, verified ({:.1} s)",
        dir.display(),
        c.meta.frames,
        c.meta.views.len(),
        c.meta.tokens,
        c.meta.dim,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `unimpa bench encode --preset <name>`: images/s per view at batch 1 and 8
/// (seeded random weights; an image = a 1-frame clip at the preset's crop).
pub fn bench_encode(preset: &str, reps: usize) -> anyhow::Result<()> {
    let cfg = unimpa_model::vjepa::VJepaConfig::preset(preset)?;
    let params: usize = unimpa_model::shapes::record(|vb| unimpa_model::vjepa::VJepaEncoder::new(&cfg, vb))?
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    let avail = crate::policy::mem_available().unwrap_or(0);
    if avail > 0 && (params * 4) as f64 * 1.5 > 0.7 * avail as f64 {
        println!("preset {preset}: {params} encoder parameters do not fit in 70% of the available memory: not run");
        return Ok(());
    }
    let vb = candle_nn::VarBuilder::from_backend(
        Box::new(unimpa_model::shapes::RandomWeights { seed: 0 }),
        candle_core::DType::F32,
        Device::Cpu,
    );
    let enc = unimpa_model::vjepa::VJepaEncoder::new(&cfg, vb.pp("encoder"))?;
    let s = cfg.crop_size;
    let tokens = cfg.grid_size() * cfg.grid_size();
    println!(
        "bench encode: preset {preset} ({:.2} M encoder params), {s}x{s} image = 1-frame clip, {tokens} tokens/view, {} threads",
        params as f64 / 1e6,
        candle_core::utils::get_num_threads()
    );
    println!("  {:>6} {:>12} {:>14} {:>10}", "batch", "ms/forward", "images/s/view", "vs batch 1");
    let mut base = None;
    for b in [1usize, 8] {
        if b > 1 && base.is_some_and(|ips: f64| ips < 0.1) {
            println!("  {b:>6}   not run: batch 1 took over 10 s per image");
            continue;
        }
        let mut rng = unimpa_model::Rng::new(b as u64);
        let x = Tensor::from_vec(rng.normals(b * 3 * s * s), (b, 1, 3, s, s), &Device::Cpu)?;
        let slow = {
            let t = Instant::now();
            enc.forward(&x)?;
            t.elapsed().as_secs_f64() > 5.0
        };
        let ms = crate::policy::median_ms(|| enc.forward(&x).map(drop).map_err(Into::into), if slow { 1 } else { reps })?;
        let ips = b as f64 * 1000.0 / ms;
        let ratio = ips / *base.get_or_insert(ips);
        println!("  {b:>6} {ms:>12.2} {ips:>14.1} {ratio:>9.2}x");
    }
    Ok(())
}

/// `unimpa vjepa info --preset <name>`: parameter counts without allocating weights.
pub fn info(preset: &str, keys: bool) -> anyhow::Result<()> {
    let cfg = vjepa_ckpt::config_from(preset)?;
    let all = unimpa_model::shapes::record(|vb| unimpa_model::vjepa::VJepaModel::new(&cfg, vb))?;
    let count = |p: &str| all.iter().filter(|(k, _)| k.starts_with(p)).map(|(_, s)| s.iter().product::<usize>()).sum::<usize>();
    println!(
        "V-JEPA 2 {preset}: hidden {} x {} layers, {} heads, MLP {}, {}x{} crop, {}x{}x{} tubelets; predictor {} x {}",
        cfg.hidden_size,
        cfg.num_hidden_layers,
        cfg.num_attention_heads,
        unimpa_model::vjepa::VJepaConfig::mlp_width(cfg.hidden_size, cfg.mlp_ratio),
        cfg.crop_size,
        cfg.crop_size,
        cfg.tubelet_size,
        cfg.patch_size,
        cfg.patch_size,
        cfg.pred_hidden_size,
        cfg.pred_num_hidden_layers
    );
    println!("  encoder   {:>14} parameters", count("encoder."));
    println!("  predictor {:>14} parameters", count("predictor."));
    if keys {
        for (k, s) in &all {
            println!("  {k} {s:?}");
        }
    }
    Ok(())
}
