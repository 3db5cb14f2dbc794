//! The image transform against HF's `VJEPA2VideoProcessor` (fixture from
//! `tests/fixtures/vjepa2/make_fixture.py --preprocess`): shortest edge to
//! `int(crop * 256 / 224)`, bilinear with antialiasing, centre crop, ImageNet
//! normalisation. Both round the resized frame to uint8; torchvision's uint8
//! resampler uses fixed-point weights, so a pixel may land one grey level
//! away (1 / 255 / 0.224 = 0.0175 in normalised units), never more.

use candle_core::Device;
use std::path::PathBuf;
use unimpa_model::vjepa::preprocess_rgb8;

#[test]
fn matches_the_hf_video_processor() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/vjepa2/preprocess");
    let png = std::fs::read(dir.join("input.png")).unwrap();
    let (w, h, rgb) = unimpa_msg::image::decode_png(&png).unwrap();
    assert_eq!((w, h), (120, 90));
    let hf = candle_core::safetensors::load(dir.join("hf.safetensors"), &Device::Cpu).unwrap();
    for crop in [64usize, 32] {
        let want = hf[&format!("crop{crop}")].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let got = preprocess_rgb8(&rgb, w, h, crop).unwrap();
        assert_eq!(got.len(), want.len());
        let max = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        let mean = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).sum::<f32>() / got.len() as f32;
        let same = got.iter().zip(&want).filter(|(a, b)| (*a - *b).abs() < 1e-4).count() as f32 / got.len() as f32;
        eprintln!("crop {crop}: max |diff| {max:.4}, mean {mean:.5}, {:.0}% identical", 100.0 * same);
        let one_level = 1.0 / 255.0 / 0.224 + 1e-4;
        assert!(max <= one_level && mean < 0.004 && same > 0.75, "crop {crop}: max {max}, mean {mean}, identical {same}");
    }
}

/// Where HF resizes and crops (`get_resize_output_image_size`: the long edge is
/// `int(short * long / short_in)`, truncated; `center_crop`: the window starts at
/// `int((size - crop) / 2)`), for the cases where truncation and rounding differ,
/// odd margins, portrait frames and frames already at the crop or resize size.
/// The expected values are worked out by hand from those two formulas.
#[test]
fn resize_and_crop_land_where_hf_puts_them() {
    use unimpa_model::vjepa::preprocess_geometry;
    // (w, h, crop) -> (resized w, resized h, top, left)
    let cases = [
        // 80x96 (HxW) at crop 64: short 73, long 73 * 96 / 80 = 87.6 -> 87 (rounding gave 88).
        ((96, 80, 64), (87, 73, 4, 11)),
        ((80, 96, 64), (73, 87, 11, 4)), // the same, portrait
        // 100x150: 109.5 -> 109, margin 45 (odd) -> left 22.
        ((150, 100, 64), (109, 73, 4, 22)),
        ((100, 150, 64), (73, 109, 22, 4)),
        ((120, 90, 64), (97, 73, 4, 16)),  // 97.33 (the fixture above)
        ((120, 90, 32), (48, 36, 2, 8)),   // exact
        ((160, 80, 64), (146, 73, 4, 41)), // exact 146.0
        ((64, 64, 64), (73, 73, 4, 4)),    // at the crop size: upsized to 73 first
        ((73, 73, 64), (73, 73, 4, 4)),    // at the resize size
        ((64, 64, 32), (36, 36, 2, 2)),
    ];
    for ((w, h, crop), want) in cases {
        assert_eq!(preprocess_geometry(w, h, crop), want, "{w}x{h} (WxH) at crop {crop}");
    }
}

/// On random noise a one-pixel shift of the window changes most values, so this
/// checks that the output is exactly the resized frame's window at the offsets above
/// (and not one pixel beside it), after the uint8 rounding and normalisation.
#[test]
fn the_crop_window_is_exact_on_noise() {
    use unimpa_model::preprocess::resize_bilinear_aa;
    use unimpa_model::vjepa::{preprocess_geometry, IMAGENET_MEAN, IMAGENET_STD};
    let mut seed = 0x9e3779b97f4a7c15u64;
    for (w, h, crop) in [(96usize, 80usize, 64usize), (80, 96, 64), (150, 100, 64), (73, 73, 64), (64, 64, 32)] {
        let rgb: Vec<u8> = (0..w * h * 3)
            .map(|_| {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                (seed >> 24) as u8
            })
            .collect();
        let got = preprocess_rgb8(&rgb, w, h, crop).unwrap();
        let (nw, nh, top, left) = preprocess_geometry(w, h, crop);
        let resized = resize_bilinear_aa(&rgb, w, h, nw, nh);
        let window = |t: usize, l: usize| -> Vec<f32> {
            let mut out = vec![0f32; 3 * crop * crop];
            for y in 0..crop {
                for x in 0..crop {
                    for c in 0..3 {
                        let v = resized[((t + y) * nw + l + x) * 3 + c].round().clamp(0.0, 255.0);
                        out[c * crop * crop + y * crop + x] = (v / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
                    }
                }
            }
            out
        };
        assert_eq!(got, window(top, left), "{w}x{h} at crop {crop}");
        if left + crop < nw {
            let beside = window(top, left + 1);
            let differ = got.iter().zip(&beside).filter(|(a, b)| (*a - *b).abs() > 1e-3).count();
            assert!(differ > got.len() / 2, "{w}x{h}: a 1-px shift changes only {differ} of {} values", got.len());
        }
        if (nw, nh) == (w, h) {
            // Already at the resize size: the resize is the identity, the output is the raw window.
            assert!(resized.iter().zip(&rgb).all(|(a, b)| (a - f32::from(*b)).abs() < 1e-3));
        }
    }
}
