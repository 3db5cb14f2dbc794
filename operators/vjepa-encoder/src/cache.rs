//! Per-frame V-JEPA 2 feature cache of a LeRobot dataset. The encoder is
//! frozen, so trainers read features computed once instead of running it
//! every step.
//!
//! Layout, next to the dataset: `<dataset>/features/vjepa-<model_id>/`
//! - `meta.json`: format name and version, the model path and id, its
//!   config, views, `tokens` (N_v), `dim` (d_f), frame and episode counts;
//! - `episode_<i:06>.safetensors`: `features` f32 `[frames, V, N_v, d_f]`
//!   of episode `i` (written to a temp file, then renamed);
//! - `index.jsonl`: one line per finished episode (`episode`, `from`,
//!   `frames`, `file`, `checksum` = FNV-1a 64 of the f32 bytes), appended
//!   after its file is in place.
//!
//! A rerun skips every episode whose index line and file agree (resume after
//! an interruption); the reader verifies every checksum and refuses a
//! truncated or altered file by name. `model_id` hashes the weight files,
//! the crop and N_v, so caches of different encoders never mix.

use crate::FrozenEncoder;
use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use unimpa_datasets::LeRobotDataset;
use unimpa_model::vjepa::VJepaConfig;

pub const FORMAT: &str = "unimpa-vjepa-features";
pub const VERSION: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheMeta {
    pub format: String,
    pub version: u32,
    pub model: String,
    pub model_id: String,
    pub config: VJepaConfig,
    pub views: Vec<String>,
    pub tokens: usize,
    pub dim: usize,
    pub frames: usize,
    pub episodes: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct IndexLine {
    episode: usize,
    from: usize,
    frames: usize,
    file: String,
    checksum: String,
}

/// FNV-1a 64 of bytes, as 16 hex digits.
pub fn fnv64(bytes: &[u8]) -> String {
    format!("{:016x}", unimpa_model::fnv1a(unimpa_model::FNV_OFFSET, bytes))
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The id of an encoder: FNV-1a over its weight files, crop size and N_v.
pub fn model_id(model: &Path, cfg: &VJepaConfig, tokens: usize) -> anyhow::Result<String> {
    let mut files: Vec<PathBuf> = if model.is_dir() {
        std::fs::read_dir(model)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "safetensors" || e == "json"))
            .collect()
    } else {
        vec![model.to_path_buf()]
    };
    files.sort();
    let mut h = unimpa_model::FNV_OFFSET;
    for f in &files {
        h = unimpa_model::fnv1a(h, &std::fs::read(f).with_context(|| format!("reading {}", f.display()))?);
    }
    h = unimpa_model::fnv1a(h, format!("crop={} tokens={tokens}", cfg.crop_size).as_bytes());
    Ok(format!("{h:016x}")[..12].to_string())
}

pub fn cache_dir(dataset: &Path, model_id: &str) -> PathBuf {
    dataset.join("features").join(format!("vjepa-{model_id}"))
}

fn read_index(dir: &Path) -> anyhow::Result<Vec<IndexLine>> {
    let p = dir.join("index.jsonl");
    let Ok(text) = std::fs::read_to_string(&p) else { return Ok(Vec::new()) };
    let mut out = Vec::new();
    for (i, l) in text.lines().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<IndexLine>(l) {
            Ok(x) => out.push(x),
            // A line cut by a crash mid-write is the last one: that episode is redone.
            Err(e) if i + 1 == text.lines().count() => tracing::warn!("{}: ignoring a partial last line ({e})", p.display()),
            Err(e) => bail!("{}: line {}: {e}", p.display(), i + 1),
        }
    }
    Ok(out)
}

fn read_episode(dir: &Path, line: &IndexLine, per_frame: usize) -> anyhow::Result<Vec<f32>> {
    let p = dir.join(&line.file);
    let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: not a readable safetensors file ({e}); truncated or corrupt?", p.display()))?;
    let t = st.tensor("features").map_err(|e| anyhow::anyhow!("{}: no 'features' tensor ({e})", p.display()))?;
    if t.dtype() != safetensors::Dtype::F32 || t.shape().iter().product::<usize>() != line.frames * per_frame {
        bail!(
            "{}: 'features' is {:?} {:?}, expected f32 with {} frames x {per_frame}",
            p.display(),
            t.dtype(),
            t.shape(),
            line.frames
        );
    }
    let sum = fnv64(t.data());
    if sum != line.checksum {
        bail!("{}: checksum {sum} does not match the index ({}); the file was altered or cut", p.display(), line.checksum);
    }
    Ok(t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// Encodes every frame of `views` of `ds` (batches of `batch` frames) into
/// the cache of this encoder, skipping episodes already done. Returns the directory.
pub fn build(ds: &LeRobotDataset, enc: &FrozenEncoder, model: &Path, views: &[String], batch: usize) -> anyhow::Result<PathBuf> {
    ds.require_image_features(views, "--views").map_err(anyhow::Error::msg)?;
    let id = model_id(model, enc.config(), enc.tokens)?;
    let dir = cache_dir(&ds.root, &id);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let meta = CacheMeta {
        format: FORMAT.into(),
        version: VERSION,
        model: model.display().to_string(),
        model_id: id,
        config: enc.config().clone(),
        views: views.to_vec(),
        tokens: enc.tokens,
        dim: enc.feature_dim(),
        frames: ds.num_frames(),
        episodes: ds.episodes.len(),
    };
    let mp = dir.join("meta.json");
    if let Ok(text) = std::fs::read_to_string(&mp) {
        let old: CacheMeta = serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", mp.display()))?;
        if (old.views != meta.views) || old.frames != meta.frames || old.dim != meta.dim {
            bail!(
                "{}: a cache for other views/frames exists here ({:?}, {} frames); remove it first",
                dir.display(),
                old.views,
                old.frames
            );
        }
    } else {
        std::fs::write(&mp, serde_json::to_string_pretty(&meta)?)?;
    }
    let per_frame = views.len() * meta.tokens * meta.dim;
    let done: HashMap<usize, IndexLine> = read_index(&dir)?.into_iter().map(|l| (l.episode, l)).collect();
    let todo: Vec<_> = ds
        .episodes
        .iter()
        .filter(|e| !done.get(&e.episode_index).is_some_and(|l| read_episode(&dir, l, per_frame).is_ok()))
        .collect();
    let frames_todo: usize = todo.iter().map(|e| e.to - e.from).sum();
    tracing::info!(dir = %dir.display(), episodes = todo.len(), skipped = ds.episodes.len() - todo.len(), "V-JEPA feature cache");
    let bar = indicatif::ProgressBar::new(frames_todo as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("features {bar:30} {pos}/{len} frames [{elapsed_precise}<{eta_precise}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut index = std::fs::OpenOptions::new().create(true).append(true).open(dir.join("index.jsonl"))?;
    for e in todo {
        let mut feats = Vec::with_capacity((e.to - e.from) * per_frame);
        let mut i = e.from;
        while i < e.to {
            let n = batch.max(1).min(e.to - i);
            let mut decoded = Vec::with_capacity(n * views.len());
            for f in i..i + n {
                for v in views {
                    decoded.push(ds.image(v, f)?);
                }
            }
            let imgs: Vec<(usize, usize, &[u8])> = decoded.iter().map(|(w, h, b)| (*w, *h, b.as_slice())).collect();
            // [n*V, N_v, D] in frame-major, view-minor order = [n, V, N_v, D].
            feats.extend(enc.encode_rgb8(&imgs)?.flatten_all()?.to_vec1::<f32>()?);
            bar.inc(n as u64);
            i += n;
        }
        let file = format!("episode_{:06}.safetensors", e.episode_index);
        let bytes = f32_bytes(&feats);
        let checksum = fnv64(&bytes);
        let shape = vec![e.to - e.from, views.len(), meta.tokens, meta.dim];
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape, &bytes)
            .map_err(|err| anyhow::anyhow!("episode {}: {err}", e.episode_index))?;
        let tmp = dir.join(format!("{file}.tmp"));
        safetensors::serialize_to_file([("features", view)], None, &tmp)
            .map_err(|err| anyhow::anyhow!("writing {}: {err}", tmp.display()))?;
        std::fs::rename(&tmp, dir.join(&file))?;
        let line = IndexLine { episode: e.episode_index, from: e.from, frames: e.to - e.from, file, checksum };
        writeln!(index, "{}", serde_json::to_string(&line)?)?;
        index.flush()?;
    }
    bar.finish();
    Ok(dir)
}

/// The caches of merged datasets, carried over to the merge so it is not encoded again:
/// `sources` are the merged datasets in merge order (episode `k` of the merge is the
/// `k`-th episode counting through them), `out` the merge. Every verified episode of
/// every `vjepa-*` cache of a source is linked (or copied) under its new index and
/// offset; `meta.json` is written only when every source had that cache, else
/// `unimpa vjepa cache` on the merge encodes just the missing episodes. A damaged
/// source episode is left out (logged), not carried. Returns (model id, episodes carried).
pub fn merge_caches(sources: &[&LeRobotDataset], out: &LeRobotDataset) -> anyhow::Result<Vec<(String, usize)>> {
    let mut ids = std::collections::BTreeSet::new();
    for ds in sources {
        let Ok(rd) = std::fs::read_dir(ds.root.join("features")) else { continue };
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if let Some(id) = name.strip_prefix("vjepa-") {
                if e.path().join("meta.json").exists() {
                    ids.insert(id.to_string());
                }
            }
        }
    }
    let mut carried = Vec::new();
    for id in ids {
        let mut base: Option<CacheMeta> = None;
        let mut complete = true;
        let mut lines = Vec::new();
        let dst = cache_dir(&out.root, &id);
        let mut k0 = 0;
        for ds in sources {
            let src = cache_dir(&ds.root, &id);
            let n = ds.episodes.len();
            let meta = std::fs::read_to_string(src.join("meta.json"))
                .ok()
                .and_then(|t| serde_json::from_str::<CacheMeta>(&t).ok())
                .filter(|m| m.frames == ds.num_frames());
            let Some(meta) = meta else {
                complete = false;
                k0 += n;
                continue;
            };
            if let Some(b) = &base {
                if (&b.views, b.tokens, b.dim) != (&meta.views, meta.tokens, meta.dim) {
                    tracing::warn!(cache = %src.display(), "other views or sizes than the first source's cache: not carried");
                    complete = false;
                    k0 += n;
                    continue;
                }
            }
            let per_frame = meta.views.len() * meta.tokens * meta.dim;
            let index: HashMap<usize, IndexLine> = read_index(&src)?.into_iter().map(|l| (l.episode, l)).collect();
            for (pos, e) in ds.episodes.iter().enumerate() {
                let m = &out.episodes[k0 + pos];
                let ok = index.get(&e.episode_index).filter(|l| l.from == e.from && l.frames == e.to - e.from);
                let Some(line) = ok.filter(|l| match read_episode(&src, l, per_frame) {
                    Ok(_) => true,
                    Err(err) => {
                        tracing::warn!("not carried: {err:#}");
                        false
                    }
                }) else {
                    complete = false;
                    continue;
                };
                if m.to - m.from != line.frames {
                    bail!("merge episode {}: {} frames, its source's cache has {}", k0 + pos, m.to - m.from, line.frames);
                }
                std::fs::create_dir_all(&dst).with_context(|| format!("creating {}", dst.display()))?;
                let file = format!("episode_{:06}.safetensors", m.episode_index);
                let to = dst.join(&file);
                // The cache writes each file once (temp file, then rename), so a hard link is safe.
                if std::fs::hard_link(src.join(&line.file), &to).is_err() {
                    std::fs::copy(src.join(&line.file), &to).with_context(|| format!("copying to {}", to.display()))?;
                }
                lines.push(IndexLine {
                    episode: m.episode_index,
                    from: m.from,
                    frames: line.frames,
                    file,
                    checksum: line.checksum.clone(),
                });
            }
            base.get_or_insert(meta);
            k0 += n;
        }
        if lines.is_empty() {
            continue;
        }
        let text: String = lines.iter().map(|l| serde_json::to_string(l).map(|s| s + "\n")).collect::<Result<_, _>>()?;
        std::fs::write(dst.join("index.jsonl"), text)?;
        if let (true, Some(mut meta)) = (complete, base) {
            meta.frames = out.num_frames();
            meta.episodes = out.episodes.len();
            std::fs::write(dst.join("meta.json"), serde_json::to_string_pretty(&meta)?)?;
        }
        carried.push((id, lines.len()));
    }
    Ok(carried)
}

/// A loaded, verified cache: features of every frame of the dataset.
pub struct FeatureCache {
    pub meta: CacheMeta,
    pub dir: PathBuf,
    data: Vec<f32>,
}

impl FeatureCache {
    /// Opens `dir` (a `features/vjepa-*` directory), verifying every episode.
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        let mp = dir.join("meta.json");
        let text = std::fs::read_to_string(&mp).with_context(|| format!("reading {}", mp.display()))?;
        let meta: CacheMeta = serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", mp.display()))?;
        if meta.format != FORMAT || meta.version != VERSION {
            bail!("{}: format {} v{} (this build reads {FORMAT} v{VERSION})", mp.display(), meta.format, meta.version);
        }
        let per_frame = meta.views.len() * meta.tokens * meta.dim;
        let mut data = vec![f32::NAN; meta.frames * per_frame];
        let mut covered = vec![false; meta.frames];
        for line in read_index(dir)? {
            if line.from + line.frames > meta.frames {
                bail!("{}: episode {} covers frames beyond the dataset's {}", dir.display(), line.episode, meta.frames);
            }
            let v = read_episode(dir, &line, per_frame)?;
            data[line.from * per_frame..(line.from + line.frames) * per_frame].copy_from_slice(&v);
            covered[line.from..line.from + line.frames].iter_mut().for_each(|c| *c = true);
        }
        if let Some(missing) = covered.iter().position(|c| !c) {
            bail!(
                "{}: incomplete cache (frame {missing} has no features); rerun `unimpa vjepa cache` to finish it",
                dir.display()
            );
        }
        Ok(Self { meta, dir: dir.to_path_buf(), data })
    }

    /// Opens the only cache of `dataset`, or the one of `model_id`.
    pub fn open_for(dataset: &Path, model_id: Option<&str>) -> anyhow::Result<Self> {
        if let Some(id) = model_id {
            return Self::open(&cache_dir(dataset, id));
        }
        let root = dataset.join("features");
        let dirs: Vec<PathBuf> = std::fs::read_dir(&root)
            .with_context(|| format!("{}: no feature cache (run `unimpa vjepa cache`)", root.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("vjepa-")))
            .collect();
        match dirs.as_slice() {
            [one] => Self::open(one),
            [] => bail!("{}: no vjepa-* cache", root.display()),
            many => bail!("{}: {} caches; name one by model id ({:?})", root.display(), many.len(), many),
        }
    }

    pub fn per_frame(&self) -> usize {
        self.meta.views.len() * self.meta.tokens * self.meta.dim
    }

    /// Features `[V, N_v, d_f]` of global frame `i`.
    pub fn frame(&self, i: usize) -> Option<&[f32]> {
        let n = self.per_frame();
        self.data.get(i * n..(i + 1) * n)
    }

    /// Features `[N_v, d_f]` of view `v` (index into `meta.views`) of frame `i`.
    pub fn view(&self, i: usize, v: usize) -> Option<&[f32]> {
        let n = self.meta.tokens * self.meta.dim;
        if v >= self.meta.views.len() {
            return None;
        }
        self.frame(i).map(|f| &f[v * n..(v + 1) * n])
    }
}
