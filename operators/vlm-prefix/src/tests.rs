use super::*;
use arrow::array::{ArrayRef, Float32Array, StringArray, UInt8Array};
use std::sync::Arc;
use unimpa_model::run::{init_run, tiny_train_config, unit_stats_json};
use unimpa_model::Rng;
use unimpa_msg::node::Outgoing;
use unimpa_msg::{Dispatcher, Parameter};

fn run_dir() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    init_run(d.path(), &tiny_train_config(), 3, &unit_stats_json(&[("observation.state", 4), ("action", 4)])).unwrap();
    d
}

fn ids(e: i64, t: i64) -> MetadataParameters {
    let mut p = MetadataParameters::new();
    p.insert("episode".into(), Parameter::Integer(e));
    p.insert("step".into(), Parameter::Integer(t));
    p
}

fn image(e: i64, t: i64, s: usize, seed: u64) -> (ArrayRef, MetadataParameters) {
    let mut p = ids(e, t);
    p.insert("encoding".into(), Parameter::String("rgb8".into()));
    p.insert("width".into(), Parameter::Integer(s as i64));
    p.insert("height".into(), Parameter::Integer(s as i64));
    let mut r = Rng::new(seed);
    (Arc::new(UInt8Array::from((0..s * s * 3).map(|_| (r.next_u64() % 256) as u8).collect::<Vec<u8>>())), p)
}

fn state(e: i64, t: i64, v: Vec<f32>) -> (ArrayRef, MetadataParameters) {
    let mut p = ids(e, t);
    p.insert("dtype".into(), Parameter::String("float32".into()));
    p.insert("shape".into(), Parameter::ListInt(vec![v.len() as i64]));
    (Arc::new(Float32Array::from(v)), p)
}

fn text(e: i64, t: i64, s: &str) -> (ArrayRef, MetadataParameters) {
    (Arc::new(StringArray::from(vec![s])), ids(e, t))
}

fn env(dir: &std::path::Path) -> impl Fn(&str) -> Option<String> {
    let d = dir.to_string_lossy().to_string();
    move |k: &str| match k {
        "CHECKPOINT" => Some(d.clone()),
        "IMAGE_SIZE" => Some("48".into()),
        _ => None,
    }
}

#[test]
fn prefix_message_round_trips_exactly() {
    let dir = run_dir();
    let op = VlmPrefix::new(dir.path()).unwrap();
    let cfg = op.config().clone();
    let s = cfg.vision.image_size;
    let obs = Observation {
        images: Tensor::from_vec(Rng::new(1).normals(2 * 3 * s * s), (1, 2, 3, s, s), &Device::Cpu).unwrap(),
        text: WordHashTokenizer::new(cfg.text_vocab(), cfg.max_text_tokens).encode("push the puck").ids,
        text_valid: WordHashTokenizer::new(cfg.text_vocab(), cfg.max_text_tokens).encode("push the puck").valid,
        state: Tensor::new(&[[0.1f32, -0.2, 0.3, 0.0]], &Device::Cpu).unwrap(),
        prior: None,
        privileged: None,
    };
    let cache = op.run.policy.prefix_cache(&obs).unwrap();
    let st = [0.1f32, -0.2, 0.3, 0.0];
    let (mut store, mut valid) = (Vec::new(), Vec::new());
    let b = encode_prefix(&cache, &st, &mut store, &mut valid).unwrap();
    let bytes = {
        let mut buf = vec![0u8; b.byte_len()];
        b.write_into(&mut buf);
        buf
    };
    let bundle = Bundle::decode("prefix", Arc::new(UInt8Array::from(bytes.clone())), &b.params()).unwrap();
    let (c2, s2) = decode_prefix(&bundle, &cfg, &Device::Cpu).unwrap();
    assert_eq!(c2.valid, cache.valid);
    assert_eq!(c2.next_pos, cache.next_pos);
    let noise = Tensor::from_vec(Rng::new(2).normals(cfg.chunk * 4), (1, cfg.chunk, 4), &Device::Cpu).unwrap();
    let a = op.run.policy.sample(&cache, &obs.state, &noise).unwrap();
    let b2 = op.run.policy.sample(&c2, &s2, &noise).unwrap();
    let d = (a - b2).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert_eq!(d, 0.0);
    // A bundle for another model is refused by name and shape.
    let mut other = cfg.clone();
    other.max_text_tokens += 1;
    let e = decode_prefix(&bundle, &other, &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("'k.0' has shape"), "{e}");
    // A non-finite K is refused.
    let mut bad = bytes;
    let off = b.entries()[0].offset;
    bad[off..off + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let bundle = Bundle::decode("prefix", Arc::new(UInt8Array::from(bad)), &b.params()).unwrap();
    let e = decode_prefix(&bundle, &cfg, &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("non-finite"), "{e}");
}

fn outputs(v: Vec<(String, Outgoing)>) -> Vec<(String, MetadataParameters)> {
    v.into_iter()
        .map(|(p, o)| match o {
            Outgoing::Array(m, _) | Outgoing::Raw(m, _) => (p, m),
        })
        .collect()
}

#[test]
fn waits_for_the_whole_step_then_emits_one_prefix() {
    let dir = run_dir();
    let mut d = Dispatcher::<VlmPrefix>::new(&env(dir.path())).unwrap();
    // The request arrives first; then the pieces, in any order.
    assert!(d.handle("instruction", text(0, 0, "push the puck").0, &text(0, 0, "").1).is_empty());
    assert!(outputs(d.handle("plan_request", text(0, 3, "plan").0, &ids(0, 3))).is_empty());
    let (a, p) = image(0, 3, 48, 1);
    assert!(d.handle("image_wrist", a, &p).is_empty());
    let (a, p) = state(0, 3, vec![0.1, 0.2, 0.3, 0.4]);
    assert!(d.handle("state", a, &p).is_empty());
    // Malformed inputs are dropped, nothing is emitted, the node goes on.
    let (a, p) = state(0, 3, vec![0.1, 0.2]);
    assert!(d.handle("state", a, &p).is_empty());
    // Bytes that do not match the metadata's width x height (any size itself is fine: views are resized).
    let (_, p) = image(0, 3, 48, 2);
    assert!(d.handle("image_main", Arc::new(arrow::array::UInt8Array::from(vec![0u8; 100])), &p).is_empty());
    assert_eq!(d.counters.rejected.values().sum::<u64>(), 2);
    let (a, p) = image(0, 3, 48, 2);
    let out = outputs(d.handle("image_main", a, &p));
    assert_eq!(out.len(), 1, "one prefix once the step is complete");
    assert_eq!(out[0].0, "prefix");
    assert_eq!(get_int(&out[0].1, "prefix", "step").unwrap(), Some(3));
    assert_eq!(d.op.computed, 1);
    // Observations of other steps alone do not trigger anything.
    let (a, p) = image(0, 4, 48, 3);
    assert!(d.handle("image_main", a, &p).is_empty());
}

#[test]
fn refuses_a_missing_or_broken_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let e = VlmPrefix::new(d.path()).err().unwrap().to_string();
    assert!(e.contains("config.yml"), "{e}");
    let dir = run_dir();
    let m = dir.path().join(files::MODEL);
    let bytes = std::fs::read(&m).unwrap();
    std::fs::write(&m, &bytes[..bytes.len() - 100]).unwrap();
    let e = VlmPrefix::new(dir.path()).err().unwrap().to_string();
    assert!(e.contains("model.safetensors"), "{e}");
}
