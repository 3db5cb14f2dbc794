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
