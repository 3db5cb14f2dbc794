//! Training-time image augmentation (key `data.augment` of a training config).
//!
//! - **Random shift** (DrQ, Kostrikov et al. 2020; the standard remedy for
//!   overfitting of image policies trained on few demonstrations): each view
//!   is padded by `shift` pixels with its border replicated and cropped back
//!   to its size at a random offset, i.e. translated by `(dx, dy)` with
//!   `dx, dy` uniform in `[-shift, shift]`, drawn independently per sample
//!   and per view.
//!
//! - **Colour jitter** (as torchvision's `ColorJitter`, for the appearance
//!   perturbations of issue M: lighting, background, sensor): per sample and
//!   view, brightness x `[1-b, 1+b]`, contrast about the image's mean grey
//!   x `[1-c, 1+c]`, saturation (blend with the grey image) x `[1-s, 1+s]`,
//!   hue rotated by up to `h` turns in YIQ space, then Gaussian pixel noise of
//!   up to `noise` (of 255; drawn from 4096 quantiles, [`gaussian_quantiles`]),
//!   applied in that order after the shift.
//!
//! - **Instruction augmentation** (for the `language` perturbation of issue
//!   M): per sample, with probability `p` the dataset's instruction is
//!   replaced by one of its training paraphrases (a YAML file mapping each
//!   instruction to alternatives), then each word is dropped with
//!   probability `word_dropout` (one word always kept). The small presets
//!   hash words into ids ([`crate::tokenizer`]), so a paraphrase is a
//!   different id sequence that shares its content words ("puck", "drawer").
//!
//! Draws come from [`Rng`] streams derived from (training seed, batch
//! number), so a run, its resume and the training graph see the same
//! augmented batches.

use crate::Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// What augmentation a training run applies (key `data.augment`); all off by default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Random shift: translate each view by up to `shift` pixels in x and y
    /// (border replicated), at the model's resolution; 0 = off. DrQ uses 4 at 84 px.
    #[serde(default)]
    pub shift: usize,
    /// Colour jitter and pixel noise; off when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color: Option<ColorJitter>,
    /// Instruction paraphrases and word dropout; off when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub language: Option<LanguageAugment>,
}

/// Instruction augmentation (key `data.augment.language`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LanguageAugment {
    /// YAML file: `instruction: [paraphrase, ...]` for the dataset's instructions
    /// (e.g. `configs/train/paraphrases-mt5.yml`); none = word dropout only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub paraphrases: Option<PathBuf>,
    /// Probability that a sample's instruction is replaced by one of its paraphrases.
    #[serde(default = "LanguageAugment::default_p")]
    pub p: f32,
    /// Probability that each word is dropped (at least one word is kept).
    #[serde(default)]
    pub word_dropout: f32,
}

/// Training paraphrases, keyed by the dataset's instruction.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Paraphrases(pub BTreeMap<String, Vec<String>>);

impl LanguageAugment {
    fn default_p() -> f32 {
        0.5
    }

    pub fn validate(&self) -> Result<(), String> {
        for (k, v, hi) in [("p", self.p, 1.0), ("word_dropout", self.word_dropout, 0.5)] {
            if !(v.is_finite() && (0.0..=hi).contains(&v)) {
                return Err(format!("key 'data.augment.language.{k}' = {v}: expected a number in [0, {hi}]"));
            }
        }
        Ok(())
    }

    /// Reads the paraphrase file (empty table when none is configured).
    pub fn load(&self) -> Result<Paraphrases, String> {
        self.paraphrases.as_deref().map_or(Ok(Paraphrases::default()), Paraphrases::read)
    }

    /// One sample's training instruction. Draws the same number of values for
    /// a given instruction whatever the outcome, so the stream stays aligned.
    pub fn apply(&self, table: &Paraphrases, instruction: &str, rng: &mut Rng) -> String {
        let (u, pick) = (rng.uniform(), rng.next_u64());
        let text = match table.0.get(instruction.trim()) {
            Some(alts) if !alts.is_empty() && u < f64::from(self.p) => alts[(pick % alts.len() as u64) as usize].as_str(),
            _ => instruction,
        };
        let words: Vec<&str> = text.split_whitespace().collect();
        let keep: Vec<bool> = words.iter().map(|_| rng.uniform() >= f64::from(self.word_dropout)).collect();
        let forced = (rng.next_u64() % words.len().max(1) as u64) as usize;
        let kept: Vec<&str> =
            words.iter().zip(&keep).enumerate().filter(|(i, (_, &k))| k || *i == forced).map(|(_, (w, _))| *w).collect();
        kept.join(" ")
    }
}

impl Paraphrases {
    /// Parses and checks a paraphrase file: a mapping from instruction to a
    /// non-empty list of different, non-empty strings.
    pub fn read(path: &Path) -> Result<Self, String> {
        let where_ = format!("key 'data.augment.language.paraphrases': {}", path.display());
        let text = std::fs::read_to_string(path).map_err(|e| format!("{where_}: cannot read ({e})"))?;
        Self::parse(&text).map_err(|e| format!("{where_}: {e}"))
    }

    pub fn parse(text: &str) -> Result<Self, String> {
        let map: BTreeMap<String, Vec<String>> = serde_yaml::from_str(text)
            .map_err(|e| format!("expected a mapping from instruction to a list of paraphrases ({e})"))?;
        for (ins, alts) in &map {
            if alts.is_empty() {
                return Err(format!("instruction '{ins}': expected at least one paraphrase"));
            }
            if let Some(a) = alts.iter().find(|a| a.trim().is_empty() || a.trim() == ins.trim()) {
                return Err(format!("instruction '{ins}': paraphrase '{a}' is empty or the instruction itself"));
            }
        }
        Ok(Self(map.into_iter().map(|(k, v)| (k.trim().to_string(), v)).collect()))
    }

    /// Augments a batch's instructions in place with the stream of batch
    /// `batch` of the run seeded `seed`.
    pub fn apply_batch(&self, aug: &LanguageAugment, instructions: &mut [String], seed: u64, batch: u64) {
        let mut rng = Rng::derive(seed, batch, LANGUAGE_STREAM);
        for ins in instructions {
            *ins = aug.apply(self, ins, &mut rng);
        }
    }
}

/// Colour jitter amounts (key `data.augment.color`); each 0 = off.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColorJitter {
    #[serde(default)]
    pub brightness: f32,
    #[serde(default)]
    pub contrast: f32,
    #[serde(default)]
    pub saturation: f32,
    /// Largest hue rotation, in turns (0.5 = half the colour wheel).
    #[serde(default)]
    pub hue: f32,
    /// Largest standard deviation of the Gaussian pixel noise, of 255 (drawn per view in [0, noise]).
    #[serde(default)]
    pub noise: f32,
}

/// The factors drawn for one view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JitterDraw {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    /// Hue rotation in turns.
    pub hue: f32,
    pub noise_std: f32,
}

impl ColorJitter {
    pub fn validate(&self) -> Result<(), String> {
        for (k, v, hi) in [
            ("brightness", self.brightness, 1.0),
            ("contrast", self.contrast, 1.0),
            ("saturation", self.saturation, 1.0),
            ("hue", self.hue, 0.5),
            ("noise", self.noise, 64.0),
        ] {
            if !(v.is_finite() && (0.0..=hi).contains(&v)) {
                return Err(format!("key 'data.augment.color.{k}' = {v}: expected a number in [0, {hi}]"));
            }
        }
        Ok(())
    }

    /// Draws one view's factors.
    pub fn draw(&self, rng: &mut Rng) -> JitterDraw {
        let mut around = |a: f32| 1.0 + a * (2.0 * rng.uniform() as f32 - 1.0);
        let (brightness, contrast, saturation) = (around(self.brightness), around(self.contrast), around(self.saturation));
        let hue = self.hue * (2.0 * rng.uniform() as f32 - 1.0);
        let noise_std = self.noise * rng.uniform() as f32;
        JitterDraw { brightness, contrast, saturation, hue, noise_std }
    }
}

/// The standard normal's quantiles at `(i + 0.5) / 4096`, rescaled to variance 1: the pixel
/// noise picks one by a uniform 12-bit index. A Box-Muller draw per value (`ln`, `sqrt`, `cos`)
/// was ~80% of the colour jitter's time, 27 of the 34 ms it took per training batch; this is a
/// normal truncated at +-3.7 sigma in 4096 equiprobable steps (the noise is rounded to whole
/// levels of 255 after it). Built once per process from `erf`'s power series by bisection.
pub fn gaussian_quantiles() -> &'static [f32; 4096] {
    static TABLE: std::sync::OnceLock<[f32; 4096]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        // Phi(x) = (1 + erf(x / sqrt 2)) / 2, erf(z) = 2 / sqrt(pi) sum_n (-1)^n z^(2n+1) / (n! (2n+1)),
        // accurate in f64 for the |x| < 4 needed here.
        let phi = |x: f64| {
            let z = x / std::f64::consts::SQRT_2;
            let (mut term, mut sum, mut n) = (z, z, 0.0);
            while term.abs() > 1e-17 * sum.abs().max(1e-300) && n < 200.0 {
                n += 1.0;
                term *= -z * z / n;
                sum += term / (2.0 * n + 1.0);
            }
            0.5 * (1.0 + 2.0 / std::f64::consts::PI.sqrt() * sum)
        };
        let mut upper = [0f64; 2048];
        for (i, u) in upper.iter_mut().enumerate() {
            let p = (2048.0 + i as f64 + 0.5) / 4096.0;
            let (mut lo, mut hi) = (0.0f64, 5.0f64);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if phi(mid) < p {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            *u = 0.5 * (lo + hi);
        }
        // Symmetric (mean exactly 0), then unit variance.
        let var = upper.iter().map(|x| x * x).sum::<f64>() / 2048.0;
        let s = 1.0 / var.sqrt();
        let mut t = [0f32; 4096];
        for (i, u) in upper.iter().enumerate() {
            t[2048 + i] = (u * s) as f32;
            t[2047 - i] = (-u * s) as f32;
        }
        t
    })
}

/// Applies one view's jitter to an RGB8 image in place (noise from `rng`).
pub fn jitter_rgb8(img: &mut [u8], d: &JitterDraw, rng: &mut Rng) {
    let grey = |p: &[f32]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
    let mut x: Vec<f32> = img.iter().map(|&v| f32::from(v) * d.brightness).collect();
    x.iter_mut().for_each(|v| *v = v.clamp(0.0, 255.0));
    let n = (x.len() / 3).max(1) as f32;
    let mean = x.chunks_exact(3).map(grey).sum::<f32>() / n;
    x.iter_mut().for_each(|v| *v = (mean + d.contrast * (*v - mean)).clamp(0.0, 255.0));
    for p in x.chunks_exact_mut(3) {
        let g = grey(p);
        p.iter_mut().for_each(|v| *v = (g + d.saturation * (*v - g)).clamp(0.0, 255.0));
    }
    if d.hue != 0.0 {
        // Rotate the chroma (I, Q) of YIQ by the hue angle; Y (luma) is kept.
        let (sn, cs) = (2.0 * std::f32::consts::PI * d.hue).sin_cos();
        for p in x.chunks_exact_mut(3) {
            let y = 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
            let i = 0.596 * p[0] - 0.274 * p[1] - 0.322 * p[2];
            let q = 0.211 * p[0] - 0.523 * p[1] + 0.312 * p[2];
            let (i, q) = (cs * i - sn * q, sn * i + cs * q);
            p[0] = (y + 0.956 * i + 0.621 * q).clamp(0.0, 255.0);
            p[1] = (y - 0.272 * i - 0.647 * q).clamp(0.0, 255.0);
            p[2] = (y - 1.106 * i + 1.703 * q).clamp(0.0, 255.0);
        }
    }
    if d.noise_std > 0.0 {
        // Five 12-bit indices into the normal's quantiles per 64-bit draw.
        let q = gaussian_quantiles();
        for five in x.chunks_mut(5) {
            let mut bits = rng.next_u64();
            for v in five {
                *v += d.noise_std * q[(bits & 4095) as usize];
                bits >>= 12;
            }
        }
    }
    for (o, v) in img.iter_mut().zip(x) {
        *o = v.round().clamp(0.0, 255.0) as u8;
    }
}

impl AugmentConfig {
    /// No augmentation of any kind (the key is then left out of a saved config).
    pub fn is_off(&self) -> bool {
        self.images_off() && self.language.is_none()
    }

    /// No image augmentation.
    pub fn images_off(&self) -> bool {
        self.shift == 0 && self.color.is_none()
    }

    /// Augments a batch `[B, V, S, S, 3]` of RGB8 views in place (one offset
    /// pair per sample and view), with the stream of batch `batch` of the run
    /// seeded `seed`. Returns the offsets `(dx, dy)` applied, sample-major.
    pub fn apply(&self, images: &mut [u8], size: usize, seed: u64, batch: u64) -> Vec<(isize, isize)> {
        let px = size * size * 3;
        if self.images_off() || px == 0 {
            return Vec::new();
        }
        let mut rng = Rng::derive(seed, batch, AUGMENT_STREAM);
        // Colour draws (and noise) come from their own stream: turning jitter on does not move the shifts.
        let mut color_rng = Rng::derive(seed, batch, COLOR_STREAM);
        let s = self.shift as isize;
        let span = 2 * self.shift as u64 + 1;
        let mut scratch = vec![0u8; px];
        let mut offsets = Vec::with_capacity(images.len() / px);
        for view in images.chunks_exact_mut(px) {
            let dx = (rng.next_u64() % span) as isize - s;
            let dy = (rng.next_u64() % span) as isize - s;
            if self.shift > 0 {
                shift_rgb8(view, size, dx, dy, &mut scratch);
                view.copy_from_slice(&scratch);
            }
            offsets.push((dx, dy));
            if let Some(c) = &self.color {
                let d = c.draw(&mut color_rng);
                jitter_rgb8(view, &d, &mut color_rng);
            }
        }
        offsets
    }
}

/// The purpose index of the augmentation stream in [`Rng::derive`] (the
/// trainer uses 1 for flow noise and 2 for the gate's random draws).
pub const AUGMENT_STREAM: u64 = 3;
/// The purpose index of the colour-jitter stream.
pub const COLOR_STREAM: u64 = 4;
/// The purpose index of the instruction-augmentation stream ("lang").
pub const LANGUAGE_STREAM: u64 = 0x6c61_6e67;

/// `out(y, x) = img(clamp(y + dy), clamp(x + dx))` for an `S x S` RGB8 image:
/// the image padded by replicating its border and cropped at offset `(dx, dy)`
/// (content moves by `(-dx, -dy)`).
pub fn shift_rgb8(img: &[u8], size: usize, dx: isize, dy: isize, out: &mut [u8]) {
    let last = size as isize - 1;
    let row = size * 3;
    for y in 0..size {
        let sy = (y as isize + dy).clamp(0, last) as usize;
        let src = &img[sy * row..(sy + 1) * row];
        let dst = &mut out[y * row..(y + 1) * row];
        for x in 0..size {
            let sx = (x as isize + dx).clamp(0, last) as usize;
            dst[x * 3..x * 3 + 3].copy_from_slice(&src[sx * 3..sx * 3 + 3]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An image whose pixel (y, x) holds (y, x, y * 16 + x).
    fn ramp(size: usize) -> Vec<u8> {
        let mut v = Vec::with_capacity(size * size * 3);
        for y in 0..size {
            for x in 0..size {
                v.extend([y as u8, x as u8, (y * 16 + x) as u8]);
            }
        }
        v
    }

    #[test]
    fn shift_moves_content_and_replicates_the_border() {
        let s = 8;
        let img = ramp(s);
        let mut out = vec![0; img.len()];
        shift_rgb8(&img, s, 2, -1, &mut out);
        for y in 0..s {
            for x in 0..s {
                let p = &out[(y * s + x) * 3..(y * s + x) * 3 + 3];
                let (sy, sx) = ((y as isize - 1).clamp(0, 7) as u8, (x + 2).min(7) as u8);
                assert_eq!(p, [sy, sx, sy * 16 + sx], "pixel ({y}, {x})");
            }
        }
        // Zero shift is the identity.
        shift_rgb8(&img, s, 0, 0, &mut out);
        assert_eq!(out, img);
    }

    #[test]
    fn batch_offsets_are_seeded_bounded_and_cover_the_range() {
        let (s, views, batch) = (8, 2, 64);
        let cfg = AugmentConfig { shift: 3, color: None, language: None };
        let base: Vec<u8> = (0..batch * views).flat_map(|_| ramp(s)).collect();
        let mut a = base.clone();
        let oa = cfg.apply(&mut a, s, 7, 5);
        let mut b = base.clone();
        let ob = cfg.apply(&mut b, s, 7, 5);
        assert_eq!((oa.clone(), a.clone()), (ob, b), "same seed and batch, same augmentation");
        let mut c = base.clone();
        assert_ne!(cfg.apply(&mut c, s, 7, 6), oa, "another batch draws other offsets");
        assert_eq!(oa.len(), batch * views);
        for &(dx, dy) in &oa {
            assert!((-3..=3).contains(&dx) && (-3..=3).contains(&dy));
        }
        for v in -3..=3 {
            assert!(oa.iter().any(|o| o.0 == v), "dx = {v} never drawn in {} draws", oa.len());
        }
        // Each view was shifted by its own offset: its centre pixel moved accordingly.
        let px = s * s * 3;
        for (i, &(dx, dy)) in oa.iter().enumerate() {
            let (y, x) = (4usize, 4usize);
            let p = &a[i * px + (y * s + x) * 3..i * px + (y * s + x) * 3 + 2];
            assert_eq!(p, [(4 + dy) as u8, (4 + dx) as u8], "view {i}");
        }
        // Off: untouched.
        let mut d = base.clone();
        assert!(AugmentConfig::default().apply(&mut d, s, 7, 5).is_empty());
        assert_eq!(d, base);
    }

    fn mean(v: &[u8]) -> f32 {
        v.iter().map(|&x| f32::from(x)).sum::<f32>() / v.len() as f32
    }

    fn draw(brightness: f32, contrast: f32, saturation: f32, hue: f32, noise_std: f32) -> JitterDraw {
        JitterDraw { brightness, contrast, saturation, hue, noise_std }
    }

    #[test]
    fn colour_jitter_factors_do_what_they_say() {
        let mut rng = Rng::new(1);
        let img: Vec<u8> = (0..16 * 16).flat_map(|i| [(i % 200) as u8 + 20, 90, (255 - i % 200) as u8 - 20]).collect();
        // Identity draw: unchanged.
        let mut a = img.clone();
        jitter_rgb8(&mut a, &draw(1.0, 1.0, 1.0, 0.0, 0.0), &mut rng);
        assert_eq!(a, img);
        // Brightness scales every channel (no clipping at x 0.5).
        let mut b = img.clone();
        jitter_rgb8(&mut b, &draw(0.5, 1.0, 1.0, 0.0, 0.0), &mut rng);
        for (o, i) in b.iter().zip(&img) {
            assert!((f32::from(*o) - f32::from(*i) * 0.5).abs() <= 0.5 + 1e-3);
        }
        // Contrast 0 and saturation 0 each give one grey level / grey pixels.
        let mut c = img.clone();
        jitter_rgb8(&mut c, &draw(1.0, 0.0, 1.0, 0.0, 0.0), &mut rng);
        let spread = c.chunks_exact(3).map(|p| p[1]).max().unwrap() - c.chunks_exact(3).map(|p| p[1]).min().unwrap();
        assert!(spread <= 1, "contrast 0 leaves a spread of {spread}");
        let mut g = img.clone();
        jitter_rgb8(&mut g, &draw(1.0, 1.0, 0.0, 0.0, 0.0), &mut rng);
        assert!(g.chunks_exact(3).all(|p| p[0].abs_diff(p[1]) <= 1 && p[1].abs_diff(p[2]) <= 1));
        // A full turn of hue is the identity (to rounding), half a turn is not; luma is kept.
        let mut h1 = img.clone();
        jitter_rgb8(&mut h1, &draw(1.0, 1.0, 1.0, 1.0, 0.0), &mut rng);
        assert!(h1.iter().zip(&img).all(|(a, b)| a.abs_diff(*b) <= 1));
        let mut h2 = img.clone();
        jitter_rgb8(&mut h2, &draw(1.0, 1.0, 1.0, 0.25, 0.0), &mut rng);
        assert!(h2.iter().zip(&img).filter(|(a, b)| a.abs_diff(**b) > 10).count() > 100);
        // Noise: zero mean, the drawn spread.
        let flat = vec![128u8; 3 * 64 * 64];
        let mut n = flat.clone();
        jitter_rgb8(&mut n, &draw(1.0, 1.0, 1.0, 0.0, 8.0), &mut rng);
        let m = mean(&n);
        let sd = (n.iter().map(|&x| (f32::from(x) - m).powi(2)).sum::<f32>() / n.len() as f32).sqrt();
        assert!((m - 128.0).abs() < 0.5 && (sd - 8.0).abs() < 0.5, "mean {m} std {sd}");
    }

    #[test]
    fn colour_jitter_in_a_batch_is_seeded_and_leaves_the_shifts_alone() {
        let s = 8;
        let base: Vec<u8> = (0..4).flat_map(|_| ramp(s)).collect();
        let shift_only = AugmentConfig { shift: 2, color: None, language: None };
        let jitter = AugmentConfig {
            shift: 2,
            color: Some(ColorJitter { brightness: 0.3, contrast: 0.3, saturation: 0.3, hue: 0.05, noise: 4.0 }),
            language: None,
        };
        let (mut a, mut b, mut c) = (base.clone(), base.clone(), base.clone());
        let oa = shift_only.apply(&mut a, s, 9, 2);
        let ob = jitter.apply(&mut b, s, 9, 2);
        assert_eq!(oa, ob, "the same shifts with and without jitter");
        assert_ne!(a, b);
        jitter.apply(&mut c, s, 9, 2);
        assert_eq!(b, c, "seeded");
        assert!(ColorJitter { hue: 0.7, ..Default::default() }.validate().unwrap_err().contains("data.augment.color.hue"));
    }

    const TABLE: &str = "push the puck to the goal:\n  - shove the puck toward the goal\n  - nudge the puck onto the target\n";

    #[test]
    fn instruction_augmentation_paraphrases_at_rate_p_drops_words_and_is_seeded() {
        let table = Paraphrases::parse(TABLE).unwrap();
        let ins = "push the puck to the goal";
        let aug = LanguageAugment { paraphrases: None, p: 0.5, word_dropout: 0.0 };
        let mut rng = Rng::derive(3, 0, LANGUAGE_STREAM);
        let outs: Vec<String> = (0..4000).map(|_| aug.apply(&table, ins, &mut rng)).collect();
        let count = |t: &str| outs.iter().filter(|o| o.as_str() == t).count() as f64 / outs.len() as f64;
        // p = 0.5 split evenly over two paraphrases: 0.5 / 0.25 / 0.25, binomial sd ~0.008.
        assert!((count(ins) - 0.5).abs() < 0.03, "kept {}", count(ins));
        assert!((count("shove the puck toward the goal") - 0.25).abs() < 0.03);
        assert!((count("nudge the puck onto the target") - 0.25).abs() < 0.03);
        // An instruction the table does not list is never replaced; p = 0 never replaces.
        let other = "pull the drawer open";
        assert!((0..200).all(|_| aug.apply(&table, other, &mut rng) == other));
        let never = LanguageAugment { p: 0.0, ..aug.clone() };
        assert!((0..200).all(|_| never.apply(&table, ins, &mut rng) == ins));
        // Word dropout 0.3 on 6 words: each word goes with probability 0.3 except one drawn to stay,
        // so the kept fraction is 0.7 + 0.3 / 6 = 0.75; never all of them, order kept.
        let drop = LanguageAugment { paraphrases: None, p: 0.0, word_dropout: 0.3 };
        let words: usize = (0..2000)
            .map(|_| {
                let o = drop.apply(&table, ins, &mut rng);
                let w: Vec<&str> = o.split(' ').collect();
                assert!(!w.is_empty() && !o.is_empty());
                let mut it = ins.split(' ');
                assert!(w.iter().all(|x| it.any(|y| y == *x)), "'{o}' is not a subsequence of '{ins}'");
                w.len()
            })
            .sum();
        let kept = words as f64 / (2000.0 * 6.0);
        assert!((kept - 0.75).abs() < 0.02, "kept {kept} of the words");
        // Seeded per (seed, batch): the same batch twice is the same, another batch differs.
        let full = LanguageAugment { paraphrases: None, p: 0.5, word_dropout: 0.2 };
        let batch = |seed, n| {
            let mut v = vec![ins.to_string(); 32];
            table.apply_batch(&full, &mut v, seed, n);
            v
        };
        assert_eq!(batch(1, 7), batch(1, 7));
        assert_ne!(batch(1, 7), batch(1, 8));
        assert_ne!(batch(1, 7), batch(2, 7));
    }

    #[test]
    fn paraphrase_files_and_amounts_are_checked() {
        assert!(Paraphrases::parse("a b: []").unwrap_err().contains("at least one paraphrase"));
        assert!(Paraphrases::parse("a b: [a b]").unwrap_err().contains("the instruction itself"));
        assert!(Paraphrases::parse("- a\n- b").unwrap_err().contains("expected a mapping"));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.yml");
        let aug = LanguageAugment { paraphrases: Some(path.clone()), p: 0.5, word_dropout: 0.1 };
        let e = aug.load().unwrap_err();
        assert!(e.contains("data.augment.language.paraphrases") && e.contains("p.yml"), "{e}");
        std::fs::write(&path, TABLE).unwrap();
        assert_eq!(aug.load().unwrap().0["push the puck to the goal"].len(), 2);
        assert!(LanguageAugment { word_dropout: 0.9, ..aug.clone() }.validate().unwrap_err().contains("word_dropout"));
        assert!(LanguageAugment { p: -0.1, ..aug }.validate().unwrap_err().contains("data.augment.language.p"));
    }

    /// The noise table: sorted, symmetric, mean 0 and variance 1, its quantiles the normal's
    /// (1.96 at 97.5%, 1.0 at 84.1%, the largest ~3.7), and the noise it adds to a flat grey
    /// image has the drawn standard deviation and no bias.
    #[test]
    fn pixel_noise_is_the_normal_of_the_drawn_deviation() {
        let q = gaussian_quantiles();
        assert!(q.windows(2).all(|w| w[0] < w[1]), "not increasing");
        assert!(q.iter().zip(q.iter().rev()).all(|(a, b)| a == &-b), "not symmetric");
        let var = q.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / 4096.0;
        assert!((var - 1.0).abs() < 1e-6, "variance {var}");
        // Index i sits at probability (i + 0.5) / 4096; rescaling moved the values by < 0.2%.
        let at = |p: f64| q[(p * 4096.0 - 0.5).round() as usize] as f64;
        assert!((at(0.975) - 1.959964).abs() < 0.01, "{}", at(0.975));
        assert!((at(0.841345) - 1.0).abs() < 0.01, "{}", at(0.841345));
        assert!((at(0.5 + 0.5 / 4096.0)).abs() < 1e-3);
        assert!(q[4095] > 3.5 && q[4095] < 3.9, "largest {}", q[4095]);

        let mut img = vec![128u8; 64 * 64 * 3];
        let d = JitterDraw { brightness: 1.0, contrast: 1.0, saturation: 1.0, hue: 0.0, noise_std: 6.0 };
        jitter_rgb8(&mut img, &d, &mut Rng::new(3));
        let dev: Vec<f64> = img.iter().map(|&v| v as f64 - 128.0).collect();
        let mean = dev.iter().sum::<f64>() / dev.len() as f64;
        let sd = (dev.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / dev.len() as f64).sqrt();
        assert!(mean.abs() < 0.1, "bias {mean}");
        // Rounding to whole levels adds 1/12 to the variance.
        assert!((sd - (36.0f64 + 1.0 / 12.0).sqrt()).abs() < 0.1, "standard deviation {sd}");
        assert!(dev.iter().any(|v| v.abs() > 15.0), "no value beyond 2.5 sigma in 12288 draws");
    }
}
