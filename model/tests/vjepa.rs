//! V-JEPA 2: numeric parity with HF transformers' `VJEPA2Model` on the
//! fixtures written by `tests/fixtures/vjepa2/make_fixture.py` (two random
//! configs, two seeds), the original fused-qkv layout through the converter,
//! clear errors for bad checkpoints, and exact parameter counts.

use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::PathBuf;
use unimpa_model::vjepa::{adaptive_pool_matrix, pool_tokens, VJepaConfig, VJepaModel};
use unimpa_model::vjepa_ckpt::{load, Layout};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/vjepa2")
}

fn io(dir: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join(dir).join("io.safetensors"), &Device::Cpu).unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    unimpa_model::max_abs_diff(a, b).unwrap() as f32
}

fn ids(t: &Tensor) -> Vec<Vec<u32>> {
    t.to_dtype(DType::U32).unwrap().to_vec2::<u32>().unwrap()
}

fn check_parity(dir: &str, layout_file: Option<&str>) {
    let d = fixtures().join(dir);
    let m = match layout_file {
        None => load(&d, None, &Device::Cpu).unwrap(),
        Some(f) => load(&d.join(f), Some(d.join("config.json").to_str().unwrap()), &Device::Cpu).unwrap(),
    };
    let io = io(dir);
    let out = m.encoder.forward(&io["pixel_values_videos"]).unwrap();
    let diff = max_diff(&out, &io["last_hidden_state"]);
    assert!(diff <= 1e-4, "{dir}: last_hidden_state max |diff| = {diff}");
    // A single image is a 1-frame clip, repeated to one tubelet.
    let img = m.encoder.forward(&io["image_pixels"]).unwrap();
    let diff_img = max_diff(&img, &io["image_last_hidden_state"]);
    assert!(diff_img <= 1e-4, "{dir}: image last_hidden_state max |diff| = {diff_img}");
    // Predictor on a random context/target split (mask token 1, HF's default index).
    let ctx_ids = ids(&io["context_mask"]);
    let tgt_ids = ids(&io["target_mask"]);
    let ctx = unimpa_model::vjepa::gather_tokens(&out, &ctx_ids).unwrap();
    let pred = m.predictor.as_ref().unwrap().forward(&ctx, &ctx_ids, &tgt_ids, 1).unwrap();
    let diff_p = max_diff(&pred, &io["predictor_hidden_state"]);
    assert!(diff_p <= 1e-4, "{dir}: predictor max |diff| = {diff_p}");
    eprintln!("{dir} ({:?}): encoder {diff:.2e}, image {diff_img:.2e}, predictor {diff_p:.2e}", m.layout);
}

#[test]
fn hf_parity_tiny_a_seed1() {
    check_parity("tiny_a_seed1", None);
}

#[test]
fn hf_parity_tiny_b_seed7() {
    check_parity("tiny_b_seed7", None);
}

#[test]
fn original_fused_qkv_layout_converts_to_the_same_model() {
    check_parity("tiny_a_seed1", Some("original.safetensors"));
    let d = fixtures().join("tiny_a_seed1");
    let m = load(&d.join("original.safetensors"), Some(d.join("config.json").to_str().unwrap()), &Device::Cpu).unwrap();
    assert_eq!(m.layout, Layout::Original);
    assert!(m.unused.is_empty(), "unused keys: {:?}", m.unused);
}

#[test]
fn an_image_is_a_two_frame_clip_of_itself() {
    let io = io("tiny_a_seed1");
    let m = load(&fixtures().join("tiny_a_seed1"), None, &Device::Cpu).unwrap();
    let img = &io["image_pixels"];
    let two = Tensor::cat(&[img, img], 1).unwrap();
    let a = m.encoder.forward(img).unwrap();
    let b = m.encoder.forward(&two).unwrap();
    assert_eq!(a.dims(), &[2, 16, 64]);
    assert_eq!(max_diff(&a, &b), 0.0);
}

fn with_tensor(dir: &str, key: &str, t: Option<Tensor>) -> tempfile::TempDir {
    let src = fixtures().join(dir);
    let mut w = candle_core::safetensors::load(src.join("model.safetensors"), &Device::Cpu).unwrap();
    match t {
        Some(t) => {
            w.insert(key.to_string(), t);
        }
        None => {
            w.remove(key);
        }
    }
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(src.join("config.json"), tmp.path().join("config.json")).unwrap();
    candle_core::safetensors::save(&w, tmp.path().join("model.safetensors")).unwrap();
    tmp
}

#[test]
fn bad_checkpoints_are_refused_with_the_key_and_shapes() {
    let key = "encoder.layer.1.mlp.fc1.weight";
    let bad = with_tensor("tiny_a_seed1", key, Some(Tensor::zeros((127, 64), DType::F32, &Device::Cpu).unwrap()));
    let err = load(bad.path(), None, &Device::Cpu).err().unwrap().to_string();
    assert!(err.contains(key) && err.contains("[127, 64]") && err.contains("[128, 64]"), "{err}");
    let missing = with_tensor("tiny_a_seed1", "encoder.layernorm.bias", None);
    let err = load(missing.path(), None, &Device::Cpu).err().unwrap().to_string();
    assert!(err.contains("encoder.layernorm.bias") && err.contains("missing") && err.contains("[64]"), "{err}");
    // A truncated file is refused, never a panic.
    let tmp = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(fixtures().join("tiny_a_seed1/model.safetensors")).unwrap();
    std::fs::write(tmp.path().join("model.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    std::fs::copy(fixtures().join("tiny_a_seed1/config.json"), tmp.path().join("config.json")).unwrap();
    let err = load(tmp.path(), None, &Device::Cpu).err().unwrap().to_string();
    assert!(err.contains("truncated or corrupt"), "{err}");
    // A config that cannot describe a model names the problem.
    let cfg = tmp.path().join("config.json");
    std::fs::write(&cfg, r#"{"hidden_size": 64, "num_attention_heads": 3}"#).unwrap();
    let err = VJepaConfig::from_json_file(&cfg).err().unwrap().to_string();
    assert!(err.contains("config.json") && err.contains("not a multiple of 3"), "{err}");
}

fn count(cfg: &VJepaConfig, prefix: &str) -> usize {
    unimpa_model::shapes::record(|vb| VJepaModel::new(cfg, vb))
        .unwrap()
        .iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum()
}

#[test]
fn parameter_counts_match_hf_exactly() {
    let text = std::fs::read_to_string(fixtures().join("hf_param_counts.json")).unwrap();
    let hf: HashMap<String, HashMap<String, usize>> = serde_json::from_str(&text).unwrap();
    for preset in ["vitl", "vith", "vitg"] {
        let cfg = VJepaConfig::preset(preset).unwrap();
        assert_eq!(count(&cfg, "encoder."), hf[preset]["encoder"], "{preset} encoder");
        assert_eq!(count(&cfg, "predictor."), hf[preset]["predictor"], "{preset} predictor");
    }
    // `paper` is ViT-g: ~1.0 B encoder parameters.
    let g = count(&VJepaConfig::preset("paper").unwrap(), "encoder.");
    assert!((1.0e9..1.02e9).contains(&(g as f64)), "{g}");
}

#[test]
fn pooling_is_adaptive_average_over_the_grid_and_mean_over_time() {
    // 8x8 -> 4x4: each cell is the mean of a 2x2 block; 3x3 -> 2x2 overlaps like torch.
    let m = adaptive_pool_matrix(3, 3, 2);
    let row0: Vec<f32> = m[..9].to_vec();
    assert_eq!(row0, vec![0.25, 0.25, 0.0, 0.25, 0.25, 0.0, 0.0, 0.0, 0.0]);
    let row3: Vec<f32> = m[27..36].to_vec();
    assert_eq!(row3, vec![0.0, 0.0, 0.0, 0.0, 0.25, 0.25, 0.0, 0.25, 0.25]);
    let dev = Device::Cpu;
    let (b, gt, g, d) = (2, 2, 8, 5);
    let x = Tensor::randn(0f32, 1.0, (b, gt * g * g, d), &dev).unwrap();
    let p = pool_tokens(&x, (gt, g, g), 16).unwrap();
    assert_eq!(p.dims(), &[b, 16, d]);
    let xv = x.to_vec3::<f32>().unwrap();
    let pv = p.to_vec3::<f32>().unwrap();
    // Cell (1, 2) = rows 2..4, cols 4..6, both tubelets.
    let mut want = 0.0;
    for t in 0..gt {
        for r in 2..4 {
            for c in 4..6 {
                want += xv[1][t * 64 + r * 8 + c][3];
            }
        }
    }
    want /= 8.0;
    assert!((pv[1][4 + 2][3] - want).abs() < 1e-5);
    assert!(pool_tokens(&x, (gt, g, g), 15).is_err());
}
