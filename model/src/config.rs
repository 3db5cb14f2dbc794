//! Model configuration: a serde `Config` per part, named presets
//! (`tiny` for tests, `small` for the CPU demo, `paper` for the pi0.5 /
//! PaliGemma-2B sizes) and YAML files that start from a preset and override
//! single keys. Unknown keys are errors that name the key and the file.

use serde::{Deserialize, Serialize};
use std::path::Path;

fn default_rms_eps() -> f64 {
    1e-6
}

/// One Gemma stack (backbone or an expert). HF `GemmaConfig` names in comments.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GemmaConfig {
    /// hidden_size
    pub width: usize,
    /// num_hidden_layers
    pub depth: usize,
    /// intermediate_size
    pub mlp_dim: usize,
    /// num_attention_heads
    pub num_heads: usize,
    /// num_key_value_heads
    pub num_kv_heads: usize,
    pub head_dim: usize,
    #[serde(default = "default_rms_eps")]
    pub rms_eps: f64,
}

/// SigLIP-style vision tower (`vision_tower.vision_model.*`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    pub image_size: usize,
    pub patch_size: usize,
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    #[serde(default = "default_rms_eps")]
    pub layer_norm_eps: f64,
    /// hMLP stem in front of the patch embedding: the output channels of each
    /// stage, every stage a 2x2 stride-2 patch MLP (a conv with kernel = stride = 2,
    /// then GELU) that halves the resolution. `patch_size` then counts pixels of
    /// the stem's output map. Empty (the default): plain patches of the image.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub stem: Vec<usize>,
}

impl VisionConfig {
    /// Side of the map the patch embedding cuts: the image after the stem's stages.
    pub fn embed_size(&self) -> usize {
        self.image_size >> self.stem.len()
    }

    /// Channels of that map (3, or the stem's last stage).
    pub fn embed_channels(&self) -> usize {
        self.stem.last().copied().unwrap_or(3)
    }

    /// [`VisionConfig::tokens_per_image`], None when the patch size does not divide the map.
    pub fn tokens_per_image_checked(&self) -> Option<usize> {
        let e = self.image_size.checked_shr(self.stem.len() as u32)?;
        if self.patch_size == 0 || e % self.patch_size != 0 {
            return None;
        }
        (e / self.patch_size).checked_mul(e / self.patch_size)
    }

    pub fn tokens_per_image(&self) -> usize {
        (self.embed_size() / self.patch_size).pow(2)
    }
}

/// How the robot state enters the policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateEncoding {
    /// pi0.5: each normalised state dim is discretised into `state_bins`
    /// tokens appended to the instruction in the prefix.
    PrefixTokens,
    /// pi0: one continuous token (`state_proj`) at the head of the action block.
    SuffixToken,
}

/// How the flow time `rho` conditions the action expert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeConditioning {
    /// pi0.5: sin-cos embedding -> `time_mlp_in/out` -> adaptive RMSNorm in every layer.
    AdaRms,
    /// pi0: `action_time_mlp_in(concat(action, time))` -> swish -> `action_time_mlp_out`.
    Mlp,
}

/// UniMPA's World Expert (paper Sec. 3.1, Eq. expert_inputs): a third Gemma
/// stream of `tokens` zero-initialised transition queries between the prefix
/// and the action block, and the latent head h_lat onto V-JEPA space.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldConfig {
    /// The same architecture as the action expert (paper: 18 x 1024, 8 heads, FFN 4096).
    pub expert: GemmaConfig,
    /// N_w transition queries (paper: 16).
    pub tokens: usize,
    /// h_lat output per view: `latent_tokens x latent_dim` (paper: 16 x 1408;
    /// `latent_tokens` must equal `tokens`: one transition token per latent token).
    pub latent_views: usize,
    pub latent_tokens: usize,
    pub latent_dim: usize,
    /// The memory-grounded pixel future head (`pixel_head.*`; paper: 64 query
    /// tokens, 4 layers, 8 heads, 32x32 patches of 256x256). None = no L_pix.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pixel: Option<crate::pixel::PixelConfig>,
}

/// The pi0.5-style policy: vision tower + Gemma backbone (the VLM prefix)
/// and a Gemma action expert that predicts the flow velocity; with `world`,
/// the full UniMPA multi-stream model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Name of the preset this config started from (informational).
    #[serde(default)]
    pub preset: String,
    pub vision: VisionConfig,
    pub backbone: GemmaConfig,
    pub action_expert: GemmaConfig,
    /// Camera views per observation (each adds `vision.tokens_per_image()` prefix tokens).
    pub views: usize,
    /// Embedding rows of the backbone (text ids, then `state_bins` state ids at the top).
    pub vocab_size: usize,
    /// Instruction tokens (padded / truncated).
    pub max_text_tokens: usize,
    pub state_dim: usize,
    pub action_dim: usize,
    /// K: actions per chunk.
    pub chunk: usize,
    pub state_encoding: StateEncoding,
    #[serde(default = "default_state_bins")]
    pub state_bins: usize,
    pub time_conditioning: TimeConditioning,
    /// Euler steps from rho = 1 to 0 at inference.
    #[serde(default = "default_steps")]
    pub denoise_steps: usize,
    #[serde(default = "default_theta")]
    pub rope_theta: f64,
    /// The World Expert; `None` is the pi0.5 baseline (the paper's "General" row).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub world: Option<WorldConfig>,
    /// The action prior P_a [K, D] enters the action expert as a condition
    /// (`prior_in_proj`, added to the action tokens) and the flow source stays
    /// plain Gaussian: Tab. ablation_action_prior, "Prior as Condition Only".
    /// Off in every preset (UniMPA biases the source instead, Eq.
    /// prototype_source_distribution).
    #[serde(default, skip_serializing_if = "is_false")]
    pub prior_condition: bool,
    /// Outputs of the privileged head (`privileged_head`: a linear read-out of every image
    /// token of every view, before the projector), trained to predict simulator-only state
    /// such as the goal's position (the training key `data.privileged`): an auxiliary target
    /// that makes the vision tower locate small targets. Training time only: the action
    /// expert never reads it and a robot never sends it. 0 in every preset (no head).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub privileged_dim: usize,
    /// The privileged head's estimate (from the images alone, gradient stopped) enters the
    /// backbone as one more prefix token (`privileged_in_proj`), so the action expert reads
    /// the located targets directly; the head stays trained by its own target only. Needs
    /// `privileged_dim > 0`; at deploy the head runs on the camera images (a robot still sends
    /// no privileged values). Off in every preset.
    #[serde(default, skip_serializing_if = "is_false")]
    pub privileged_token: bool,
}

fn is_zero(x: &usize) -> bool {
    *x == 0
}

fn is_false(b: &bool) -> bool {
    !*b
}

fn default_state_bins() -> usize {
    256
}
fn default_steps() -> usize {
    10
}
fn default_theta() -> f64 {
    10_000.0
}

pub const PRESETS: [&str; 6] = ["tiny", "small", "paper", "unimpa-tiny", "unimpa-small", "unimpa-paper"];

fn gemma(width: usize, depth: usize, mlp_dim: usize, num_heads: usize, num_kv_heads: usize, head_dim: usize) -> GemmaConfig {
    GemmaConfig { width, depth, mlp_dim, num_heads, num_kv_heads, head_dim, rms_eps: 1e-6 }
}

fn vision(image_size: usize, patch_size: usize, width: usize, depth: usize, mlp_dim: usize, num_heads: usize) -> VisionConfig {
    VisionConfig { image_size, patch_size, width, depth, mlp_dim, num_heads, layer_norm_eps: 1e-6, stem: Vec::new() }
}

impl PolicyConfig {
    /// Named preset; see the crate docs for why the small sizes are what they are.
    pub fn preset(name: &str) -> anyhow::Result<Self> {
        let base = |preset: &str, vision, backbone, action_expert, views, vocab_size, max_text_tokens, chunk| PolicyConfig {
            preset: preset.into(),
            vision,
            backbone,
            action_expert,
            views,
            vocab_size,
            max_text_tokens,
            state_dim: 4,
            action_dim: 4,
            chunk,
            state_encoding: StateEncoding::SuffixToken,
            state_bins: 256,
            time_conditioning: TimeConditioning::AdaRms,
            denoise_steps: 10,
            rope_theta: 10_000.0,
            world: None,
            prior_condition: false,
            privileged_dim: 0,
            privileged_token: false,
        };
        if let Some(base_name) = name.strip_prefix("unimpa-") {
            // The baseline preset plus a World Expert shaped like its action
            // expert, 16 transition queries, h_lat onto the V-JEPA features
            // of each view (paper: ViT-g 16 x 1408; small/tiny: vjepa-small 16 x 128 / tiny 4 x 64).
            let mut c = Self::preset(base_name)?;
            let (tokens, dim) = match base_name {
                "paper" => (16, 1408),
                "small" => (16, 128),
                _ => (4, 64),
            };
            c.preset = name.into();
            c.world = Some(WorldConfig {
                expert: c.action_expert.clone(),
                tokens,
                latent_views: c.views,
                latent_tokens: tokens,
                latent_dim: dim,
                // Loadable at the paper's sizes; the CPU configs add `world.pixel` themselves
                // (configs/train/unimpa-small-pix.yml) so `unimpa-small` stays the shipped run's model.
                pixel: (base_name == "paper").then(crate::pixel::PixelConfig::paper),
            });
            return Ok(c);
        }
        Ok(match name {
            "tiny" => {
                base("tiny", vision(32, 16, 32, 1, 64, 2), gemma(32, 2, 64, 2, 1, 16), gemma(24, 2, 48, 2, 1, 16), 2, 512, 8, 4)
            }
            "small" => base(
                "small",
                vision(64, 16, 96, 2, 192, 4),
                gemma(128, 4, 256, 4, 1, 32),
                gemma(64, 4, 128, 4, 1, 32),
                2,
                1024,
                12,
                10,
            ),
            // PaliGemma-2B (SigLIP-So400m/14 at 224 + Gemma-2B) and the 311M
            // action expert of pi0 / pi0.5; pi0.5 state-as-tokens and adaRMS time.
            "paper" => PolicyConfig {
                state_dim: 32,
                action_dim: 32,
                state_encoding: StateEncoding::PrefixTokens,
                ..base(
                    "paper",
                    vision(224, 14, 1152, 27, 4304, 16),
                    gemma(2048, 18, 16384, 8, 1, 256),
                    gemma(1024, 18, 4096, 8, 1, 256),
                    3,
                    257_152,
                    200,
                    50,
                )
            },
            other => anyhow::bail!("unknown model preset '{other}': expected one of {}", PRESETS.join(", ")),
        })
    }

    /// Loads a YAML mapping: `preset: <name>` plus any overridden keys (nested
    /// mappings merge key by key), or a complete config without `preset`.
    pub fn from_yaml_value(v: serde_yaml::Value, origin: &str) -> anyhow::Result<Self> {
        let merged = match v.get("preset").and_then(|p| p.as_str()) {
            Some(name) => {
                let base = serde_yaml::to_value(Self::preset(name).map_err(|e| anyhow::anyhow!("{origin}: key 'preset': {e}"))?)?;
                merge(base, v)
            }
            None => v,
        };
        let cfg: Self = serde_yaml::from_value(merged).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        cfg.validate().map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        Ok(cfg)
    }

    pub fn from_yaml_file(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let v: serde_yaml::Value = serde_yaml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Self::from_yaml_value(v, &path.display().to_string())
    }

    /// Checks that the sizes fit together; each error names the key.
    /// Every size within bounds far above the paper's (so a corrupt or hostile config
    /// is an error, not an allocation of 2^63 floats: `unimpa fuzz --target
    /// policy-checkpoint` found `state_dim: 9223372036854775807` panicking in the model's
    /// constructor), and every size that a weight is cut by at least 1.
    fn check_sizes(&self) -> anyhow::Result<()> {
        const W: usize = 1 << 16; // widths and MLP sizes (paper: 16384)
        const N: usize = 1 << 12; // token counts, depths, heads, chunk, dims
        let gemma = |name: &str, g: &GemmaConfig| -> Vec<(String, usize, usize)> {
            vec![
                (format!("{name}.width"), g.width, W),
                (format!("{name}.depth"), g.depth, 1 << 9),
                (format!("{name}.mlp_dim"), g.mlp_dim, W),
                (format!("{name}.num_heads"), g.num_heads, 1 << 9),
                (format!("{name}.num_kv_heads"), g.num_kv_heads, 1 << 9),
                (format!("{name}.head_dim"), g.head_dim, 1 << 12),
            ]
        };
        if self.privileged_dim > N {
            anyhow::bail!("key 'privileged_dim' = {}: expected 0 (no privileged head) to {N}", self.privileged_dim);
        }
        let v = &self.vision;
        let mut sizes = vec![
            ("vision.image_size".to_string(), v.image_size, 1 << 12),
            ("vision.patch_size".to_string(), v.patch_size, 1 << 12),
            ("vision.width".to_string(), v.width, W),
            ("vision.depth".to_string(), v.depth, 1 << 9),
            ("vision.mlp_dim".to_string(), v.mlp_dim, W),
            ("vision.num_heads".to_string(), v.num_heads, 1 << 9),
            ("views".to_string(), self.views, 64),
            ("vocab_size".to_string(), self.vocab_size, 1 << 20),
            ("max_text_tokens".to_string(), self.max_text_tokens, N),
            ("state_dim".to_string(), self.state_dim, N),
            ("action_dim".to_string(), self.action_dim, N),
            ("chunk".to_string(), self.chunk, N),
            ("state_bins".to_string(), self.state_bins, 1 << 20),
            ("denoise_steps".to_string(), self.denoise_steps, 1 << 14),
        ];
        sizes.extend(v.stem.iter().enumerate().map(|(i, &c)| (format!("vision.stem[{i}]"), c, W)));
        sizes.extend(gemma("backbone", &self.backbone));
        sizes.extend(gemma("action_expert", &self.action_expert));
        if let Some(w) = &self.world {
            sizes.extend(gemma("world.expert", &w.expert));
            sizes.extend([
                ("world.tokens".to_string(), w.tokens, N),
                ("world.latent_views".to_string(), w.latent_views, 64),
                ("world.latent_tokens".to_string(), w.latent_tokens, N),
                ("world.latent_dim".to_string(), w.latent_dim, W),
            ]);
            if let Some(p) = &w.pixel {
                sizes.extend([
                    ("world.pixel.world_width".to_string(), p.world_width, W),
                    ("world.pixel.world_tokens".to_string(), p.world_tokens, N),
                    ("world.pixel.memory_dim".to_string(), p.memory_dim, W),
                    ("world.pixel.width".to_string(), p.width, W),
                    ("world.pixel.layers".to_string(), p.layers, 1 << 9),
                    ("world.pixel.heads".to_string(), p.heads, 1 << 9),
                    ("world.pixel.image_size".to_string(), p.image_size, 1 << 12),
                    ("world.pixel.patch_size".to_string(), p.patch_size, 1 << 12),
                ]);
            }
        }
        for (key, got, max) in sizes {
            if got == 0 || got > max {
                anyhow::bail!("key '{key}' = {got}: expected 1..={max}");
            }
        }
        // (A patch size that does not divide the map is refused below, with its own message.)
        if v.tokens_per_image_checked().is_some_and(|t| t > N) {
            anyhow::bail!(
                "keys 'vision.image_size' / 'vision.patch_size' ({} / {}): more than {N} tokens per image",
                v.image_size,
                v.patch_size
            );
        }
        Ok(())
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        self.check_sizes()?;
        let (b, a) = (&self.backbone, &self.action_expert);
        for (name, g) in [("backbone", b), ("action_expert", a)] {
            if g.num_kv_heads == 0 || g.num_heads % g.num_kv_heads != 0 {
                anyhow::bail!(
                    "key '{name}.num_heads' ({}) must be a multiple of '{name}.num_kv_heads' ({})",
                    g.num_heads,
                    g.num_kv_heads
                );
            }
            if g.head_dim % 2 != 0 {
                anyhow::bail!("key '{name}.head_dim' = {}: expected an even number (RoPE rotates halves)", g.head_dim);
            }
        }
        if (b.depth, b.num_heads, b.num_kv_heads, b.head_dim) != (a.depth, a.num_heads, a.num_kv_heads, a.head_dim) {
            anyhow::bail!(
                "keys 'action_expert.depth/num_heads/num_kv_heads/head_dim' must equal the backbone's ({} {} {} {}): the experts share one attention per layer",
                b.depth, b.num_heads, b.num_kv_heads, b.head_dim
            );
        }
        let v = &self.vision;
        if v.stem.len() > 4 || v.stem.contains(&0) || !v.image_size.is_multiple_of(1 << v.stem.len()) {
            anyhow::bail!(
                "key 'vision.stem' ({:?}): expected at most 4 stages of >= 1 channels, and 'vision.image_size' ({}) divisible by 2^stages",
                v.stem,
                v.image_size
            );
        }
        if v.patch_size == 0 || !v.embed_size().is_multiple_of(v.patch_size) {
            anyhow::bail!(
                "key 'vision.image_size' ({}, {} after the stem) must be a multiple of 'vision.patch_size' ({})",
                v.image_size,
                v.embed_size(),
                v.patch_size
            );
        }
        if !v.width.is_multiple_of(v.num_heads) {
            anyhow::bail!("key 'vision.width' ({}) must be a multiple of 'vision.num_heads' ({})", v.width, v.num_heads);
        }
        if self.state_encoding == StateEncoding::PrefixTokens && self.state_bins >= self.vocab_size {
            anyhow::bail!("key 'state_bins' ({}) must be below 'vocab_size' ({})", self.state_bins, self.vocab_size);
        }
        if let Some(w) = &self.world {
            let e = &w.expert;
            if (b.depth, b.num_heads, b.num_kv_heads, b.head_dim) != (e.depth, e.num_heads, e.num_kv_heads, e.head_dim) {
                anyhow::bail!(
                    "keys 'world.expert.depth/num_heads/num_kv_heads/head_dim' must equal the backbone's ({} {} {} {}): the streams share one attention per layer",
                    b.depth, b.num_heads, b.num_kv_heads, b.head_dim
                );
            }
            if w.tokens == 0 || w.latent_tokens != w.tokens || w.latent_views == 0 || w.latent_dim == 0 {
                anyhow::bail!(
                    "key 'world': tokens ({}) must be >= 1 and equal latent_tokens ({}); latent_views ({}) and latent_dim ({}) >= 1",
                    w.tokens, w.latent_tokens, w.latent_views, w.latent_dim
                );
            }
            if let Some(p) = &w.pixel {
                if (p.world_width, p.world_tokens) != (e.width, w.tokens) {
                    anyhow::bail!(
                        "keys 'world.pixel.world_width/world_tokens' = {}/{}: expected the World Expert's width {} and tokens {}",
                        p.world_width,
                        p.world_tokens,
                        e.width,
                        w.tokens
                    );
                }
                if p.patch_size == 0
                    || !p.image_size.is_multiple_of(p.patch_size)
                    || p.heads == 0
                    || !p.width.is_multiple_of(p.heads)
                {
                    anyhow::bail!(
                        "key 'world.pixel': image_size {} must be a multiple of patch_size {}, width {} of heads {}",
                        p.image_size,
                        p.patch_size,
                        p.width,
                        p.heads
                    );
                }
            }
        }
        for (k, n) in
            [("views", self.views), ("chunk", self.chunk), ("action_dim", self.action_dim), ("denoise_steps", self.denoise_steps)]
        {
            if n == 0 {
                anyhow::bail!("key '{k}' = 0: expected >= 1");
            }
        }
        Ok(())
    }

    /// Prefix length in tokens (images, instruction, state tokens).
    pub fn prefix_len(&self) -> usize {
        self.views * self.vision.tokens_per_image()
            + self.max_text_tokens
            + if self.state_encoding == StateEncoding::PrefixTokens { self.state_dim } else { 0 }
            + usize::from(self.privileged_token)
    }

    /// Action-block length (state token + K action tokens).
    pub fn suffix_len(&self) -> usize {
        self.chunk + usize::from(self.state_encoding == StateEncoding::SuffixToken)
    }

    /// Text ids available to the tokenizer (the top `state_bins` ids are state bins).
    pub fn text_vocab(&self) -> usize {
        match self.state_encoding {
            StateEncoding::PrefixTokens => self.vocab_size - self.state_bins,
            StateEncoding::SuffixToken => self.vocab_size,
        }
    }
}

/// Deep merge of YAML mappings: `over` wins, nested mappings merge key by key.
pub fn merge(base: serde_yaml::Value, over: serde_yaml::Value) -> serde_yaml::Value {
    use serde_yaml::Value;
    match (base, over) {
        (Value::Mapping(mut b), Value::Mapping(o)) => {
            for (k, v) in o {
                let merged = match b.remove(&k) {
                    Some(old) => merge(old, v),
                    None => v,
                };
                b.insert(k, merged);
            }
            Value::Mapping(b)
        }
        (_, o) => o,
    }
}
