//! Instruction tokenizer for the `tiny` / `small` presets.
//!
//! Why not SentencePiece: the small policy trains its text embedding from
//! scratch on a handful of task sentences, so a learned sub-word vocabulary
//! buys nothing and would need a 4 MB model file. Words (lower-cased,
//! split on anything that is not a letter or digit) are hashed (FNV-1a) into
//! `vocab` ids; id 0 is padding. The same sentence always gives the same ids,
//! on any machine, with no file to ship. Collisions between the few dozen
//! words of a benchmark are possible but harmless to a model trained on them.
//! The `paper` preset expects Gemma's SentencePiece ids (not implemented
//! here: the ids come with the checkpoint's tokenizer).

/// Ids and validity, padded / truncated to `max_len`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tokens {
    pub ids: Vec<u32>,
    pub valid: Vec<bool>,
}

#[derive(Debug, Clone)]
pub struct WordHashTokenizer {
    pub vocab: usize,
    pub max_len: usize,
}

impl WordHashTokenizer {
    pub fn new(vocab: usize, max_len: usize) -> Self {
        Self { vocab: vocab.max(2), max_len }
    }

    fn id(&self, word: &str) -> u32 {
        let h = crate::fnv1a(crate::FNV_OFFSET, word.as_bytes());
        1 + (h % (self.vocab as u64 - 1)) as u32
    }

    pub fn encode(&self, text: &str) -> Tokens {
        let lower = text.to_lowercase();
        let mut ids: Vec<u32> =
            lower.split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty()).map(|w| self.id(w)).collect();
        ids.truncate(self.max_len);
        let mut valid = vec![true; ids.len()];
        ids.resize(self.max_len, 0);
        valid.resize(self.max_len, false);
        Tokens { ids, valid }
    }
}

/// pi0.5 state tokens: each normalised dim (expected in [-1, 1]) -> one of
/// `bins` ids placed at `offset..offset + bins`.
pub fn state_tokens(state: &[f32], bins: usize, offset: usize) -> Vec<u32> {
    state
        .iter()
        .map(|&v| {
            let v = if v.is_finite() { v.clamp(-1.0, 1.0) } else { 0.0 };
            let b = (((v + 1.0) * 0.5) * bins as f32).floor() as usize;
            (offset + b.min(bins - 1)) as u32
        })
        .collect()
}
