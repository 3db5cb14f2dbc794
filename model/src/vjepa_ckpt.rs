//! Loading V-JEPA 2 weights: an HF directory (`config.json` +
//! `*.safetensors` in `VJEPA2Model` key names, also under a `vjepa2.` prefix
//! as in `VJEPA2ForVideoClassification`) or a single safetensors file in
//! either HF names or the original repository's layout (`blocks.{i}.attn.qkv`
//! fused projections, `patch_embed`, `norm`, `predictor_blocks`,
//! `mask_tokens.{j}`, optionally under `module.`/`backbone.`). One converter
//! ([`canonical_keys`]) maps both to HF names; every missing key or wrong
//! shape is an error that names the key and both shapes.

use crate::vjepa::{VJepaConfig, VJepaEncoder, VJepaPredictor};
use anyhow::{bail, Context};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Which key layout a checkpoint used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    Hf,
    Original,
}

fn strip_prefixes(mut k: &str) -> &str {
    loop {
        let before = k;
        for p in ["module.", "backbone.", "vjepa2."] {
            k = k.strip_prefix(p).unwrap_or(k);
        }
        if k == before {
            return k;
        }
    }
}

/// Maps an original-layout block key suffix (`attn.proj.weight`, `norm1.bias`,
/// `mlp.fc1.weight`) to HF's.
fn block_suffix(rest: &str) -> String {
    match rest.strip_prefix("attn.") {
        Some(r) => format!("attention.{r}"),
        None => rest.to_string(),
    }
}

/// Converts any supported layout to HF `VJEPA2Model` key names. Fused
/// `qkv` projections are split into `query`/`key`/`value` (rows
/// `[0, D)`, `[D, 2D)`, `[2D, 3D)`, as HF's conversion script does);
/// `mask_tokens.{j}` are stacked; learned `pos_embed`s (unused by the RoPE
/// models) are dropped.
pub fn canonical_keys(raw: HashMap<String, Tensor>) -> anyhow::Result<(HashMap<String, Tensor>, Layout)> {
    let stripped: Vec<(String, Tensor)> = raw.into_iter().map(|(k, v)| (strip_prefixes(&k).to_string(), v)).collect();
    let original = stripped.iter().any(|(k, _)| k.starts_with("blocks.") || k.starts_with("patch_embed."));
    if !original {
        return Ok((stripped.into_iter().collect(), Layout::Hf));
    }
    let mut out = HashMap::new();
    let mut masks: BTreeMap<usize, Tensor> = BTreeMap::new();
    for (k, v) in stripped {
        let (prefix, rest) = if let Some(r) = k.strip_prefix("predictor_blocks.") {
            ("predictor.layer.", r)
        } else if let Some(r) = k.strip_prefix("blocks.") {
            ("encoder.layer.", r)
        } else {
            let mapped = if let Some(r) = k.strip_prefix("patch_embed.") {
                format!("encoder.embeddings.patch_embeddings.{r}")
            } else if let Some(r) = k.strip_prefix("norm.") {
                format!("encoder.layernorm.{r}")
            } else if let Some(r) = k.strip_prefix("predictor_embed.") {
                format!("predictor.embeddings.predictor_embeddings.{r}")
            } else if let Some(r) = k.strip_prefix("predictor_norm.") {
                format!("predictor.layernorm.{r}")
            } else if let Some(r) = k.strip_prefix("predictor_proj.") {
                format!("predictor.proj.{r}")
            } else if let Some(j) = k.strip_prefix("mask_tokens.") {
                let j: usize = j.parse().with_context(|| format!("key '{k}': mask token index is not a number"))?;
                masks.insert(j, v);
                continue;
            } else if k == "pos_embed" || k == "predictor_pos_embed" {
                continue;
            } else {
                k.clone()
            };
            out.insert(mapped, v);
            continue;
        };
        let (idx, tail) = rest.split_once('.').with_context(|| format!("key '{k}': no block index"))?;
        let base = format!("{prefix}{idx}.");
        if let Some(param) = tail.strip_prefix("attn.qkv.") {
            let rows = v.dim(0)?;
            if rows % 3 != 0 {
                bail!("key '{k}': fused qkv has shape {:?}; its first dim must be 3 x width", v.dims());
            }
            let w = rows / 3;
            for (i, part) in ["query", "key", "value"].iter().enumerate() {
                out.insert(format!("{base}attention.{part}.{param}"), v.narrow(0, i * w, w)?.contiguous()?);
            }
        } else {
            out.insert(format!("{base}{}", block_suffix(tail)), v);
        }
    }
    if !masks.is_empty() {
        if masks.keys().copied().ne(0..masks.len()) {
            bail!("mask_tokens: indices {:?} are not 0..{}", masks.keys().collect::<Vec<_>>(), masks.len());
        }
        let stacked = Tensor::stack(&masks.into_values().collect::<Vec<_>>(), 0)?;
        out.insert("predictor.embeddings.mask_tokens".into(), stacked);
    }
    Ok((out, Layout::Original))
}

/// A VarBuilder backend over loaded tensors that refuses a missing key or a
/// wrong shape with the key and both shapes.
pub struct CheckedTensors {
    pub tensors: HashMap<String, Tensor>,
    pub origin: String,
}

impl SimpleBackend for CheckedTensors {
    fn get(&self, s: Shape, name: &str, _h: candle_nn::Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = self.tensors.get(name).ok_or_else(|| {
            candle_core::Error::Msg(format!("{}: key '{name}' is missing (the model expects shape {:?})", self.origin, s.dims()))
        })?;
        if t.dims() != s.dims() {
            candle_core::bail!(
                "{}: key '{name}' has shape {:?} in the checkpoint, the model expects {:?}",
                self.origin,
                t.dims(),
                s.dims()
            );
        }
        t.to_dtype(dtype)?.to_device(dev)
    }
    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t =
            self.tensors.get(name).ok_or_else(|| candle_core::Error::Msg(format!("{}: key '{name}' is missing", self.origin)))?;
        t.to_dtype(dtype)?.to_device(dev)
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// Encoder (always) and predictor (when the checkpoint has one) of a loaded checkpoint.
pub struct LoadedVJepa {
    pub cfg: VJepaConfig,
    pub encoder: VJepaEncoder,
    pub predictor: Option<VJepaPredictor>,
    pub layout: Layout,
    /// Keys of the file that the model did not use (a classifier head, say).
    pub unused: Vec<String>,
}

/// Loads `model` (an HF directory, or a `.safetensors` file with `config`
/// naming its `config.json` or a preset) onto `dev` in f32.
pub fn load(model: &Path, config: Option<&str>, dev: &Device) -> anyhow::Result<LoadedVJepa> {
    let (cfg, files): (VJepaConfig, Vec<PathBuf>) = if model.is_dir() {
        let cfg = match config {
            Some(c) => config_from(c)?,
            None => VJepaConfig::from_json_file(&model.join("config.json"))?,
        };
        let mut files: Vec<PathBuf> = std::fs::read_dir(model)
            .with_context(|| format!("reading {}", model.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
            .collect();
        files.sort();
        // An HF directory holds model.safetensors (or shards); prefer them over other files.
        let hf: Vec<PathBuf> =
            files.iter().filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("model"))).cloned().collect();
        let files = if hf.is_empty() { files } else { hf };
        if files.is_empty() {
            bail!("{}: no .safetensors file in this directory", model.display());
        }
        (cfg, files)
    } else {
        let c = config.with_context(|| {
            format!(
                "{}: a single weights file needs --config (an HF config.json or a preset: {})",
                model.display(),
                crate::vjepa::PRESETS.join(", ")
            )
        })?;
        (config_from(c)?, vec![model.to_path_buf()])
    };
    let mut raw = HashMap::new();
    for f in &files {
        raw.extend(crate::train::load_safetensors(f, dev)?.0);
    }
    let (tensors, layout) = canonical_keys(raw)?;
    let has_predictor = tensors.keys().any(|k| k.starts_with("predictor."));
    let origin = files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ");
    let backend = CheckedTensors { tensors, origin };
    let keys: Vec<String> = backend.tensors.keys().cloned().collect();
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, dev.clone());
    let encoder = VJepaEncoder::new(&cfg, vb.pp("encoder")).map_err(|e| anyhow::anyhow!("{e}"))?;
    let predictor = if has_predictor {
        Some(VJepaPredictor::new(&cfg, vb.pp("predictor")).map_err(|e| anyhow::anyhow!("{e}"))?)
    } else {
        None
    };
    let expected: std::collections::HashSet<String> =
        crate::shapes::record(|vb| crate::vjepa::VJepaModel::new(&cfg, vb))?.into_iter().map(|(k, _)| k).collect();
    let mut unused: Vec<String> = keys.into_iter().filter(|k| !expected.contains(k)).collect();
    unused.sort();
    if !unused.is_empty() {
        tracing::info!(count = unused.len(), first = %unused[0], "V-JEPA 2 checkpoint: keys not used by the encoder/predictor");
    }
    Ok(LoadedVJepa { cfg, encoder, predictor, layout, unused })
}

/// `config`: a path to a config.json, or a preset name.
pub fn config_from(config: &str) -> anyhow::Result<VJepaConfig> {
    let p = Path::new(config);
    if p.is_file() {
        VJepaConfig::from_json_file(p)
    } else {
        VJepaConfig::preset(config).with_context(|| format!("--config '{config}' is neither a file nor a preset"))
    }
}
