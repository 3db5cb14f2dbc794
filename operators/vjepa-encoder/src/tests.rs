use super::*;
use arrow::array::{Array, ArrayRef, Float32Array, UInt8Array};
use std::sync::Arc;
use unimpa_model::Rng;
use unimpa_msg::node::Outgoing;
use unimpa_msg::{Dispatcher, Parameter};

/// The HF parity fixture (crop 32, patch 8: a 4x4 grid, hidden 64).
fn fixture() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/vjepa2/tiny_a_seed1")
}

fn env(k: &str) -> Option<String> {
    match k {
        "MODEL" => Some(fixture().display().to_string()),
        "TOKENS" => Some("4".into()),
        "FEATURE_DIM" => Some("64".into()),
        _ => None,
    }
}

fn ids(e: i64, t: i64) -> MetadataParameters {
    let mut p = MetadataParameters::new();
    p.insert("episode".into(), Parameter::Integer(e));
    p.insert("step".into(), Parameter::Integer(t));
    p
}

fn rgb(w: usize, h: usize, seed: u64) -> Vec<u8> {
    let mut r = Rng::new(seed);
    (0..w * h * 3).map(|_| (r.next_u64() % 256) as u8).collect()
}

fn image(e: i64, t: i64, w: usize, h: usize, bytes: Vec<u8>) -> (ArrayRef, MetadataParameters) {
    let mut p = ids(e, t);
    p.insert("encoding".into(), Parameter::String("rgb8".into()));
    p.insert("width".into(), Parameter::Integer(w as i64));
    p.insert("height".into(), Parameter::Integer(h as i64));
    (Arc::new(UInt8Array::from(bytes)), p)
}

fn floats(out: &[(String, Outgoing)]) -> Vec<f32> {
    match &out[0].1 {
        Outgoing::Array(_, a) => a.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec(),
        Outgoing::Raw(..) => panic!("features are sent as an array"),
    }
}

#[test]
fn one_feature_message_per_complete_step_equal_to_the_library() {
    let mut d = Dispatcher::<VJepaEncoderNode>::new(&env).unwrap();
    let (main, wrist) = (rgb(48, 40, 1), rgb(32, 32, 2));
    let (a, p) = image(0, 5, 48, 40, main.clone());
    assert!(d.handle("image_main", a, &p).is_empty(), "waits for the wrist view");
    let (a, p) = image(0, 5, 32, 32, wrist.clone());
    let out = d.handle("image_wrist", a, &p);
    assert_eq!(out.len(), 1);
    assert_eq!(out[0].0, "features");
    let meta = match &out[0].1 {
        Outgoing::Array(m, _) | Outgoing::Raw(m, _) => m.clone(),
    };
    assert_eq!(get_int(&meta, "features", "step").unwrap(), Some(5));
    assert_eq!(meta.get("shape"), Some(&Parameter::ListInt(vec![2, 4, 64])));
    let got = floats(&out);
    let enc = FrozenEncoder::load(&fixture(), None, 4).unwrap();
    let want = enc.encode_rgb8(&[(48, 40, &main), (32, 32, &wrist)]).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(got, want, "the node sends exactly the library's batched features");
    // Batching over views changes nothing: each view alone gives the same tokens.
    let alone = enc.encode_rgb8(&[(32, 32, &wrist)]).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let diff = alone.iter().zip(&want[4 * 64..]).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(diff < 1e-5, "{diff}");
    assert_eq!(d.op.emitted, 1);
}

#[test]
fn malformed_images_are_dropped_and_the_node_goes_on() {
    let mut d = Dispatcher::<VJepaEncoderNode>::new(&env).unwrap();
    // Size metadata that does not match the bytes.
    let (a, p) = image(1, 0, 32, 32, rgb(31, 32, 3));
    assert!(d.handle("image_main", a, &p).is_empty());
    // Empty.
    let (a, p) = image(1, 0, 32, 32, Vec::new());
    assert!(d.handle("image_main", a, &p).is_empty());
    // Not UInt8.
    let (_, p) = image(1, 0, 2, 2, Vec::new());
    assert!(d.handle("image_main", Arc::new(Float32Array::from(vec![0.5f32; 12])), &p).is_empty());
    // No episode/step.
    let (a, mut p) = image(1, 0, 32, 32, rgb(32, 32, 4));
    p.remove("step");
    assert!(d.handle("image_wrist", a, &p).is_empty());
    let c = &d.counters;
    assert_eq!(c.rejected.values().sum::<u64>() + c.failed.values().sum::<u64>(), 4, "{:?} {:?}", c.rejected, c.failed);
    // Good images afterwards still produce features.
    for port in ["image_main", "image_wrist"] {
        let (a, p) = image(1, 0, 32, 32, rgb(32, 32, 5));
        let out = d.handle(port, a, &p);
        if port == "image_wrist" {
            assert_eq!(out.len(), 1);
            assert!(floats(&out).iter().all(|v| v.is_finite()));
        }
    }
}

#[test]
fn refuses_a_wrong_feature_dim_or_token_count() {
    let e = Dispatcher::<VJepaEncoderNode>::new(&|k: &str| match k {
        "FEATURE_DIM" => Some("128".into()),
        k => env(k),
    })
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("FEATURE_DIM") && e.contains("64"), "{e}");
    let e = FrozenEncoder::load(&fixture(), None, 5).err().unwrap().to_string();
    assert!(e.contains("TOKENS = 5"), "{e}");
}
