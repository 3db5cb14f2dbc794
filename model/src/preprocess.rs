//! Observation preprocessing shared by training and the `vlm-prefix`
//! operator, so the policy sees the same pixels in both: RGB8 `[H, W, 3]`
//! -> area-averaged to the model's `S x S` -> `[3, S, S]` in [-1, 1].

/// Resizes an RGB8 image to `size x size` by area averaging (each output
/// pixel is the mean of the input pixels its footprint covers; exact box
/// filter for integer factors, e.g. 128 -> 64), then maps to [-1, 1] CHW.
pub fn rgb8_to_pixels(rgb: &[u8], width: usize, height: usize, size: usize) -> Result<Vec<f32>, String> {
    if rgb.len() != width * height * 3 {
        return Err(format!("image: {} bytes for {width}x{height} RGB (expected {})", rgb.len(), width * height * 3));
    }
    if width == 0 || height == 0 || size == 0 {
        return Err(format!("image: empty size {width}x{height} -> {size}"));
    }
    let mut out = vec![0f32; 3 * size * size];
    let (sx, sy) = (width as f64 / size as f64, height as f64 / size as f64);
    for oy in 0..size {
        let (y0, y1) = ((oy as f64 * sy).floor() as usize, (((oy + 1) as f64 * sy).ceil() as usize).min(height));
        for ox in 0..size {
            let (x0, x1) = ((ox as f64 * sx).floor() as usize, (((ox + 1) as f64 * sx).ceil() as usize).min(width));
            let mut acc = [0f64; 3];
            let mut n = 0f64;
            for y in y0..y1.max(y0 + 1) {
                for x in x0..x1.max(x0 + 1) {
                    let i = (y * width + x) * 3;
                    for c in 0..3 {
                        acc[c] += f64::from(rgb[i + c]);
                    }
                    n += 1.0;
                }
            }
            for c in 0..3 {
                out[c * size * size + oy * size + ox] = (acc[c] / n / 127.5 - 1.0) as f32;
            }
        }
    }
    Ok(out)
}

/// The same resize, kept as RGB8 (the trainer caches every frame this way: 4x smaller than f32).
pub fn resize_rgb8(rgb: &[u8], width: usize, height: usize, size: usize) -> Result<Vec<u8>, String> {
    let px = rgb8_to_pixels(rgb, width, height, size)?;
    let mut out = vec![0u8; size * size * 3];
    for c in 0..3 {
        for i in 0..size * size {
            out[i * 3 + c] = ((px[c * size * size + i] + 1.0) * 127.5).round().clamp(0.0, 255.0) as u8;
        }
    }
    Ok(out)
}

/// PIL-style separable bilinear resize of an RGB8 image (HWC) to `nw x nh`:
/// a triangle filter whose support widens by the shrink factor (antialiasing,
/// like PIL `BILINEAR` and torchvision `antialias=True`), evaluated at pixel
/// centres. Returns HWC f32 in [0, 255], not rounded between the passes.
pub fn resize_bilinear_aa(rgb: &[u8], w: usize, h: usize, nw: usize, nh: usize) -> Vec<f32> {
    // (first input index, weights) per output index along one axis.
    fn coeffs(inn: usize, out: usize) -> Vec<(usize, Vec<f32>)> {
        let scale = inn as f64 / out as f64;
        let fs = scale.max(1.0);
        let support = fs;
        (0..out)
            .map(|i| {
                let center = (i as f64 + 0.5) * scale;
                let lo = ((center - support + 0.5).max(0.0)) as usize;
                let hi = ((center + support + 0.5) as usize).min(inn);
                let mut k: Vec<f64> = (lo..hi).map(|x| (1.0 - ((x as f64 - center + 0.5) / fs).abs()).max(0.0)).collect();
                let sum: f64 = k.iter().sum();
                if sum > 0.0 {
                    k.iter_mut().for_each(|v| *v /= sum);
                }
                (lo, k.into_iter().map(|v| v as f32).collect())
            })
            .collect()
    }
    let (cx, cy) = (coeffs(w, nw), coeffs(h, nh));
    // Horizontal pass: [h, nw, 3].
    let mut tmp = vec![0f32; h * nw * 3];
    for y in 0..h {
        for (ox, (x0, k)) in cx.iter().enumerate() {
            for (j, &kw) in k.iter().enumerate() {
                let s = (y * w + x0 + j) * 3;
                for c in 0..3 {
                    tmp[(y * nw + ox) * 3 + c] += kw * f32::from(rgb[s + c]);
                }
            }
        }
    }
    let mut out = vec![0f32; nh * nw * 3];
    for (oy, (y0, k)) in cy.iter().enumerate() {
        for (j, &kw) in k.iter().enumerate() {
            let src = &tmp[(y0 + j) * nw * 3..(y0 + j + 1) * nw * 3];
            for (o, s) in out[oy * nw * 3..(oy + 1) * nw * 3].iter_mut().zip(src) {
                *o += kw * s;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_filter_and_range() {
        // 2x2 -> 1x1 averages; values map 0 -> -1, 255 -> 1.
        let img = [0u8, 0, 0, 255, 255, 255, 0, 0, 0, 255, 255, 255];
        let p = rgb8_to_pixels(&img, 2, 2, 1).unwrap();
        assert_eq!(p.len(), 3);
        assert!(p.iter().all(|v| v.abs() < 1e-6));
        let same = rgb8_to_pixels(&[255, 0, 128], 1, 1, 1).unwrap();
        assert_eq!(same[0], 1.0);
        assert_eq!(same[1], -1.0);
        assert!((same[2] - (128.0 / 127.5 - 1.0)).abs() < 1e-6);
        // Channel planes are laid out CHW.
        let img: Vec<u8> = (0..4).flat_map(|i| [i * 10, 100, 200]).collect();
        let p = rgb8_to_pixels(&img, 2, 2, 2).unwrap();
        assert!((p[1] - (10.0 / 127.5 - 1.0)).abs() < 1e-6);
        assert!((p[4] - (100.0 / 127.5 - 1.0)).abs() < 1e-6);
        assert!(rgb8_to_pixels(&img, 3, 2, 2).unwrap_err().contains("expected 18"));
        // Round trip through the cached u8 form changes nothing at the same size.
        assert_eq!(resize_rgb8(&img, 2, 2, 2).unwrap(), img);
    }

    #[test]
    fn antialiased_bilinear_resize() {
        // Same size: identity. 4 -> 2 px: each output is the 2-tap mean with
        // the triangle's tails (weights 1/8, 3/8, 3/8, 1/8 for a factor 2).
        let row: Vec<u8> = [0u8, 40, 80, 120].iter().flat_map(|&v| [v, v, v]).collect();
        let same = resize_bilinear_aa(&row, 4, 1, 4, 1);
        assert!(same.iter().zip(&row).all(|(a, &b)| (a - f32::from(b)).abs() < 1e-4));
        let half = resize_bilinear_aa(&row, 4, 1, 2, 1);
        let first = (0.0 * 3.0 + 40.0 * 3.0 + 80.0 * 1.0) / 7.0; // left edge: taps 0,1,2 with 3/8,3/8,1/8 renormalised
        assert!((half[0] - first).abs() < 1e-3, "{} vs {first}", half[0]);
        let last = (40.0 + 80.0 * 3.0 + 120.0 * 3.0) / 7.0;
        assert!((half[3] - last).abs() < 1e-3, "{} vs {last}", half[3]);
        // A constant image stays constant at any size.
        let flat = vec![77u8; 5 * 3 * 3];
        assert!(resize_bilinear_aa(&flat, 5, 3, 8, 7).iter().all(|v| (v - 77.0).abs() < 1e-3));
    }
}
