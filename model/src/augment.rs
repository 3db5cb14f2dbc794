//! Training-time image augmentation (key `data.augment` of a training config).
//!
//! - **Random shift** (DrQ, Kostrikov et al. 2020; the standard remedy for
//!   overfitting of image policies trained on few demonstrations): each view
//!   is padded by `shift` pixels with its border replicated and cropped back
//!   to its size at a random offset, i.e. translated by `(dx, dy)` with
//!   `dx, dy` uniform in `[-shift, shift]`, drawn independently per sample
//!   and per view.
//!
//! Offsets come from [`Rng`] streams derived from (training seed, batch
//! number), so a run, its resume and the training graph see the same
//! augmented batches.

use crate::Rng;
use serde::{Deserialize, Serialize};

/// What augmentation a training run applies (key `data.augment`); all off by default.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Random shift: translate each view by up to `shift` pixels in x and y
    /// (border replicated), at the model's resolution; 0 = off. DrQ uses 4 at 84 px.
    #[serde(default)]
    pub shift: usize,
}

impl AugmentConfig {
    pub fn is_off(&self) -> bool {
        self.shift == 0
    }

    /// Augments a batch `[B, V, S, S, 3]` of RGB8 views in place (one offset
    /// pair per sample and view), with the stream of batch `batch` of the run
    /// seeded `seed`. Returns the offsets `(dx, dy)` applied, sample-major.
    pub fn apply(&self, images: &mut [u8], size: usize, seed: u64, batch: u64) -> Vec<(isize, isize)> {
        let px = size * size * 3;
        if self.is_off() || px == 0 {
            return Vec::new();
        }
        let mut rng = Rng::derive(seed, batch, AUGMENT_STREAM);
        let s = self.shift as isize;
        let span = 2 * self.shift as u64 + 1;
        let mut scratch = vec![0u8; px];
        let mut offsets = Vec::with_capacity(images.len() / px);
        for view in images.chunks_exact_mut(px) {
            let dx = (rng.next_u64() % span) as isize - s;
            let dy = (rng.next_u64() % span) as isize - s;
            shift_rgb8(view, size, dx, dy, &mut scratch);
            view.copy_from_slice(&scratch);
            offsets.push((dx, dy));
        }
        offsets
    }
}

/// The purpose index of the augmentation stream in [`Rng::derive`] (the
/// trainer uses 1 for flow noise and 2 for the gate's random draws).
pub const AUGMENT_STREAM: u64 = 3;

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
        let cfg = AugmentConfig { shift: 3 };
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
}
