//! `unimpa model future`: the pixel head's predicted future frame next to
//! the true one at the frames the trigger gate opens (paper Fig.
//! pixel_future_vis), for one demonstration of a stage-2 run with L_pix.
//!
//! Per frame t of the episode: prefix -> World Expert -> Z_tr -> h_lat ->
//! F_hat; the gate m_t from r_lat(F_hat_main, F_main) and the chunk's motion;
//! the pixel head's memory u_bar_v retrieved with g_v(F_hat_main) from the
//! run's bank (the episode itself left out, as in training); then
//! h_pix(Up(Z_tr), Pi_v(u_bar_v)). One row per shown frame: the current
//! frame | the predicted frame t + Delta | the true frame t + Delta.

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use std::path::Path;
use unimpa_model::pixel::patchify;
use unimpa_model::preprocess::{resize_rgb8, rgb8_to_pixels};
use unimpa_model::run::load_run;
use unimpa_model::tokenizer::WordHashTokenizer;
use unimpa_model::Observation;
use unimpa_msg::image::encode_png;

pub fn future(run: &Path, data: &Path, episode: usize, rows: usize, out: &Path) -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let lr = load_run(run, &dev)?;
    let s2 = lr.cfg.stage2.clone().context("the run has no 'stage2' section")?;
    let vm = policy_trainer::stage2_visual_memory(&s2)?;
    // The gate and h_pix as the closed loop's `pixel-future` node runs them.
    let fm = pixel_future::FutureModel::new(lr, vm)?;
    let (lr, size) = (&fm.run, fm.image_size);
    let m = &lr.cfg.model;
    let ds = unimpa_datasets::LeRobotDataset::open(data)?;
    let e = ds
        .episodes
        .iter()
        .find(|e| e.episode_index == episode)
        .with_context(|| format!("--episode {episode}: not in {}", data.display()))?;
    let cache = vjepa_encoder::cache::FeatureCache::open_for(&ds.root, s2.features.as_deref())?;
    let main = &lr.cfg.data.views[0];
    let vi = cache.meta.views.iter().position(|v| v == main).with_context(|| format!("feature cache has no view '{main}'"))?;
    let state_norm = {
        let stats = unimpa_datasets::reader::read_stats_json(&lr.dir.join(unimpa_model::run::files::STATS))?;
        policy_trainer::normalizer(&stats, &lr.cfg.data.state, &lr.cfg.data.norm, &lr.dir.display().to_string())?
    };
    let (sd, states) = ds.column(&lr.cfg.data.state).context("no state column")?;
    let (d, actions) = ds.column(&lr.cfg.data.action).context("no action column")?;
    let tok = WordHashTokenizer::new(m.text_vocab(), m.max_text_tokens);
    let s = m.vision.image_size;
    let ps = m.world.as_ref().and_then(|w| w.pixel.as_ref()).map_or(1, |p| p.patch_size);
    let mut shown: Vec<(usize, Vec<u8>, Vec<u8>, Vec<u8>)> = Vec::new();
    let (mut fired, mut total, mut l1_sum) = (0usize, 0usize, 0f64);
    let mut rng = unimpa_model::Rng::new(0);
    for t in e.from..e.to {
        let mut px = Vec::with_capacity(m.views * 3 * s * s);
        for v in &lr.cfg.data.views {
            let (w, h, rgb) = ds.image(v, t)?;
            px.extend(rgb8_to_pixels(&rgb, w, h, s).map_err(anyhow::Error::msg)?);
        }
        let mut st = states[t * sd..(t + 1) * sd].to_vec();
        state_norm.normalize(&mut st);
        let tk = tok.encode(ds.task_of(t));
        let obs = Observation {
            images: Tensor::from_vec(px, (1, m.views, 3, s, s), &dev)?,
            text: tk.ids,
            text_valid: tk.valid,
            state: Tensor::from_slice(&st, (1, m.state_dim), &dev)?,
            prior: None,
            privileged: None,
        };
        let (z, _) = lr.policy.world_step(&lr.policy.prefix_cache(&obs)?)?;
        let z = z.context("no World Expert")?;
        let f_hat = fm.latent_main(&z)?;
        let p0 = if t == e.from { t } else { t - 1 };
        let end = (t + m.chunk).min(e.to);
        let mut chunk = actions[t * d..end * d].to_vec();
        while chunk.len() < m.chunk * d {
            chunk.extend_from_slice(&actions[(e.to - 1) * d..e.to * d]);
        }
        let f_main = cache.view(t, vi).context("feature cache frame")?;
        let u = rng.uniform() as f32;
        let fut = fm.step(&z, &f_hat, f_main, &actions[p0 * d..(p0 + 1) * d], &chunk, u, e.episode_index as u64)?;
        total += 1;
        let Some(frame) = fut.frame else { continue };
        fired += 1;
        let g = (t + s2.horizon).min(e.to - 1);
        let small = |i: usize| -> anyhow::Result<Vec<u8>> {
            let (w, h, rgb) = ds.image(main, i)?;
            resize_rgb8(&rgb, w, h, size).map_err(anyhow::Error::msg)
        };
        let truth = small(g)?;
        let target = patchify(&rgb8_to_pixels(&truth, size, size, size).map_err(anyhow::Error::msg)?, size, ps);
        l1_sum += frame.patches.iter().zip(&target).map(|(a, b)| f64::from((a - b).abs())).sum::<f64>() / target.len() as f64;
        shown.push((t, small(t)?, frame.rgb, truth));
    }
    if shown.is_empty() {
        bail!("the gate opened on none of the {total} frames of episode {episode}");
    }
    // Up to `rows` gated frames, evenly spread over the episode's gated frames.
    let pick: Vec<usize> = (0..rows.min(shown.len())).map(|i| i * shown.len() / rows.min(shown.len())).collect();
    // Tiles drawn at 2x (nearest neighbour), 4 px apart.
    let (k, gap) = (2usize, 4usize);
    let tile = k * size;
    let (w, h) = (3 * tile + 2 * gap, pick.len() * (tile + gap));
    let mut img = vec![255u8; w * h * 3];
    for (r, &i) in pick.iter().enumerate() {
        let (_, cur, pred, truth) = &shown[i];
        for (c, src) in [cur, pred, truth].into_iter().enumerate() {
            for y in 0..tile {
                for x in 0..tile {
                    let s0 = ((y / k) * size + x / k) * 3;
                    let dst = ((r * (tile + gap) + y) * w + c * (tile + gap) + x) * 3;
                    img[dst..dst + 3].copy_from_slice(&src[s0..s0 + 3]);
                }
            }
        }
    }
    let png = encode_png(w, h, &img).map_err(anyhow::Error::msg)?;
    std::fs::write(out, png).with_context(|| out.display().to_string())?;
    let frames: Vec<usize> = pick.iter().map(|&i| shown[i].0 - e.from).collect();
    println!(
        "wrote {}: episode {episode} ({}), gate open on {fired} of {total} frames; rows = frames {frames:?} \
         (current | predicted t+{} | true t+{}); mean L1 on the gated frames {:.4} (pixels in [0, 1])",
        out.display(),
        ds.task_of(e.from),
        s2.horizon,
        s2.horizon,
        l1_sum / fired.max(1) as f64
    );
    Ok(())
}
