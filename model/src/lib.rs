//! Model library of unimpa, in candle: the pi0.5-style baseline policy that
//! UniMPA builds on (paper Sec. 3.1 and 3.5, appendix "Hierarchical
//! Cross-Expert Attention").
//!
//! - [`nn`]: Gemma blocks (RMSNorm, adaptive RMSNorm, GeGLU, RoPE), LayerNorm
//!   and GELU from primitive ops (every one has a backward pass).
//! - [`multistream`]: streams with their own weights meeting in one masked
//!   attention per layer (cumulative block mask); K/V caches are values that
//!   are read, never extended. A third stream (the World Expert) is another
//!   `Stream` with its own block index.
//! - [`vision`], [`tokenizer`], [`policy`]: the VLM prefix and the flow-matching
//!   action expert; [`train`]: optimiser, schedule, checkpoints.
//!
//! ## Presets
//!
//! `paper` has the PaliGemma-2B / pi0.5 sizes (SigLIP-So400m/14 at 224,
//! Gemma-2B 2048 x 18, 8 heads, 1 K/V head, head dim 256; action expert
//! 1024 x 18, MLP 4096). `small` is sized for training on 2 CPU cores: 64 px
//! views cut into 16 px patches (16 tokens per view, so two views + a 12-token
//! instruction make a 44-token prefix), a 2-layer 96-wide vision tower, a
//! 4-layer 128-wide backbone and a 4-layer 64-wide action expert sharing 4
//! heads of dim 32 with one K/V head (multi-query, as Gemma-2B), chunk K = 10.
//! The robot state enters as one continuous token (pi0) in `small` — on a
//! from-scratch model the continuous value is more precise than 256 bins —
//! and as pi0.5 state tokens in `paper`; time conditioning is pi0.5's
//! adaptive RMSNorm in all presets (switch `time_conditioning: mlp` for pi0).
//! `tiny` is the same structure at test size.

pub mod augment;
pub mod bank;
pub mod config;
pub mod denoise_plan;
pub mod fused;
pub mod jepa;
pub mod mamba;
pub mod memory;
#[cfg(feature = "mkl")]
mod mkl_shim;
pub mod multistream;
pub mod nn;
pub mod pixel;
mod plan_kernels;
pub mod policy;
pub mod preprocess;
pub mod retrieval;
pub mod rng;
pub mod run;
pub mod shapes;
pub mod tokenizer;
pub mod train;
pub mod trigger;
pub mod vision;
pub mod vjepa;
pub mod vjepa_ckpt;

pub use config::{GemmaConfig, PolicyConfig, StateEncoding, TimeConditioning, VisionConfig, WorldConfig};
pub use multistream::{KvCache, MultiStream, Stream, StreamTokens};
pub use policy::{Observation, Policy};
pub use rng::Rng;

/// Parameter names and shapes of a policy config, without allocating weights.
pub fn policy_parameters(cfg: &PolicyConfig) -> candle_core::Result<Vec<(String, Vec<usize>)>> {
    shapes::record(|vb| Policy::new(cfg, vb))
}

/// FNV-1a (64 bit) of `bytes`, continuing from `h` (start with [`FNV_OFFSET`]):
/// the one stable hash behind word ids, seeded weights and cache checksums.
pub fn fnv1a(h: u64, bytes: &[u8]) -> u64 {
    bytes.iter().fold(h, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// FNV-1a's offset basis.
pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// `max |a - b|` over all elements (shapes must match), as f64: the
/// comparison every parity test makes.
pub fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> candle_core::Result<f64> {
    if a.dims() != b.dims() {
        candle_core::bail!("max_abs_diff: shapes {:?} and {:?}", a.dims(), b.dims());
    }
    (a - b)?.abs()?.flatten_all()?.max(0)?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()
}
