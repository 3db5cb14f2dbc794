use super::*;
use arrow::array::{ArrayRef, Float32Array, StringArray, UInt8Array};
use std::sync::Arc;
use unimpa_datasets::LeRobotDataset;
use unimpa_msg::{Dispatcher, MetadataParameters, Parameter};

fn ids(e: i64, t: i64) -> MetadataParameters {
    let mut p = MetadataParameters::new();
    p.insert("episode".into(), Parameter::Integer(e));
    p.insert("step".into(), Parameter::Integer(t));
    p
}

fn image(e: i64, t: i64, s: usize, seed: u8) -> (ArrayRef, MetadataParameters) {
    let mut p = ids(e, t);
    p.insert("encoding".into(), Parameter::String("rgb8".into()));
    p.insert("width".into(), Parameter::Integer(s as i64));
    p.insert("height".into(), Parameter::Integer(s as i64));
    let data: Vec<u8> = (0..s * s * 3).map(|i| (i as u8).wrapping_mul(seed).wrapping_add(t as u8)).collect();
    (Arc::new(UInt8Array::from(data)), p)
}

fn vec4(e: i64, t: i64, v: [f32; 4]) -> (ArrayRef, MetadataParameters) {
    let mut p = ids(e, t);
    p.insert("dtype".into(), Parameter::String("float32".into()));
    p.insert("shape".into(), Parameter::ListInt(vec![4]));
    (Arc::new(Float32Array::from(v.to_vec())), p)
}

fn event(name: &str, e: i64, extra: &[(&str, Parameter)]) -> (ArrayRef, MetadataParameters) {
    let mut p = MetadataParameters::new();
    p.insert("event".into(), Parameter::String(name.into()));
    p.insert("episode".into(), Parameter::Integer(e));
    p.insert("task".into(), Parameter::String("reach".into()));
    for (k, v) in extra {
        p.insert((*k).into(), v.clone());
    }
    (Arc::new(StringArray::from(vec![name])), p)
}

/// A recorder writing 8 px frames to `<dir>/ds`, with `extra` env on top.
fn recorder(dir: &std::path::Path, extra: &'static [(&'static str, &'static str)]) -> (std::path::PathBuf, Dispatcher<Recorder>) {
    let out = dir.join("ds");
    let out_s = out.to_string_lossy().to_string();
    let env = move |k: &str| match k {
        "OUT" => Some(out_s.clone()),
        "IMAGE_SIZE" => Some("8".into()),
        _ => extra.iter().find(|(key, _)| *key == k).map(|(_, v)| v.to_string()),
    };
    (out, Dispatcher::<Recorder>::new(&env).unwrap())
}

fn feed(d: &mut Dispatcher<Recorder>, port: &str, (a, p): (ArrayRef, MetadataParameters)) {
    d.handle(port, a, &p);
}

#[test]
fn records_successful_episodes_in_step_order_and_drops_bad_messages() {
    let dir = tempfile::tempdir().unwrap();
    let (out, mut d) = recorder(dir.path(), &[]);
    // Episode 0 (succeeds after 3 steps). Actions arrive before the images of
    // the same step, and one state message is malformed (7 values) — the good
    // one follows.
    feed(&mut d, "episode", event("reset", 0, &[]));
    feed(&mut d, "instruction", (Arc::new(StringArray::from(vec!["reach the goal"])), ids(0, 0)));
    for t in 0..3 {
        feed(&mut d, "action", vec4(0, t, [t as f32, 0.5, -0.5, 1.0]));
        feed(&mut d, "image_main", image(0, t, 8, 3));
        feed(&mut d, "image_wrist", image(0, t, 8, 5));
        if t == 1 {
            let mut bad = vec4(0, t, [0.0; 4]);
            bad.0 = Arc::new(Float32Array::from(vec![0.0; 7]));
            feed(&mut d, "state", bad);
            let mut nan = vec4(0, t, [0.0; 4]);
            nan.0 = Arc::new(Float32Array::from(vec![f32::NAN; 4]));
            feed(&mut d, "state", nan);
        }
        feed(&mut d, "state", vec4(0, t, [10.0 + t as f32, 1.0, 2.0, 3.0]));
    }
    feed(&mut d, "episode", event("done", 0, &[("success", Parameter::Bool(true)), ("steps", Parameter::Integer(3))]));
    // Episode 1 fails: dropped. Its reset overtakes nothing, but a late
    // message of the closed episode 0 arrives in the middle and is ignored.
    feed(&mut d, "episode", event("reset", 1, &[]));
    feed(&mut d, "state", vec4(0, 1, [99.0; 4]));
    for t in 0..2 {
        feed(&mut d, "image_main", image(1, t, 8, 7));
        feed(&mut d, "image_wrist", image(1, t, 8, 7));
        feed(&mut d, "state", vec4(1, t, [0.0; 4]));
        feed(&mut d, "action", vec4(1, t, [0.0; 4]));
    }
    feed(&mut d, "episode", event("done", 1, &[("success", Parameter::Bool(false)), ("steps", Parameter::Integer(2))]));
    // Episode 2: `done` arrives before its last action.
    feed(&mut d, "episode", event("reset", 2, &[]));
    feed(&mut d, "image_main", image(2, 0, 8, 9));
    feed(&mut d, "image_wrist", image(2, 0, 8, 9));
    feed(&mut d, "state", vec4(2, 0, [7.0; 4]));
    feed(&mut d, "episode", event("done", 2, &[("success", Parameter::Bool(true)), ("steps", Parameter::Integer(1))]));
    assert_eq!(d.op.kept, 1, "episode 2 must wait for its action");
    feed(&mut d, "action", vec4(2, 0, [0.25; 4]));
    feed(&mut d, "episode", event("end_of_run", 2, &[]));

    assert_eq!(d.counters.rejected.get("state"), Some(&2));
    assert_eq!((d.op.kept, d.op.dropped), (2, 1));
    let ds = LeRobotDataset::open(&out).unwrap();
    assert_eq!(ds.episodes.len(), 2);
    assert_eq!(ds.num_frames(), 4);
    assert_eq!(ds.tasks, vec!["reach the goal".to_string(), "reach".to_string()]);
    assert_eq!(ds.row("observation.state", 1).unwrap(), &[11.0, 1.0, 2.0, 3.0]);
    assert_eq!(ds.row("action", 2).unwrap(), &[2.0, 0.5, -0.5, 1.0]);
    assert_eq!(ds.row("action", 3).unwrap(), &[0.25; 4]);
    let (w, h, px) = ds.image("observation.images.corner4", 2).unwrap();
    assert_eq!((w, h), (8, 8));
    assert_eq!(px, image(0, 2, 8, 3).0.as_any().downcast_ref::<UInt8Array>().unwrap().values().to_vec());
    let log = std::fs::read_to_string(out.join("generation.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 3);
    assert!(log.lines().nth(1).unwrap().contains("\"why\":\"failed\""));
}

#[test]
fn missing_out_is_a_clear_config_error() {
    let e = Dispatcher::<Recorder>::new(&|_| None).err().unwrap();
    assert_eq!(e.to_string(), "env OUT: expected the output dataset directory");
    let e = Dispatcher::<Recorder>::new(&|k| match k {
        "OUT" => Some("/tmp/x".into()),
        "IMAGE_SIZE" => Some("big".into()),
        _ => None,
    })
    .err()
    .unwrap();
    assert_eq!(e.to_string(), "env 'IMAGE_SIZE' = \"big\" sets dimension S: expected a positive integer");
}

fn floats(e: i64, t: i64, v: Vec<f32>) -> (ArrayRef, MetadataParameters) {
    let (_, mut p) = vec4(e, t, [0.0; 4]);
    p.insert("shape".into(), Parameter::ListInt(vec![v.len() as i64]));
    (Arc::new(Float32Array::from(v)), p)
}

#[test]
fn environment_state_is_recorded_when_set_and_a_frame_waits_for_it() {
    let dir = tempfile::tempdir().unwrap();
    let (out, mut d) = recorder(dir.path(), &[("WRIST_VIEW", "none"), ("ENV_STATE_DIM", "6")]);
    feed(&mut d, "episode", event("reset", 0, &[]));
    for t in 0..2 {
        feed(&mut d, "image_main", image(0, t, 8, 3));
        feed(&mut d, "state", vec4(0, t, [t as f32; 4]));
        feed(&mut d, "action", vec4(0, t, [0.5; 4]));
    }
    feed(&mut d, "environment_state", floats(0, 0, (0..6).map(|i| i as f32).collect()));
    // A wrong size is refused by the port's shape; the frame keeps waiting for a good one.
    feed(&mut d, "environment_state", floats(0, 1, vec![1.0; 5]));
    feed(&mut d, "episode", event("done", 0, &[("success", Parameter::Bool(true)), ("steps", Parameter::Integer(2))]));
    assert_eq!(d.op.kept, 0, "frame 1 has no environment_state yet");
    feed(&mut d, "environment_state", floats(0, 1, (10..16).map(|i| i as f32).collect()));
    assert_eq!(d.op.kept, 1);
    feed(&mut d, "episode", event("end_of_run", 0, &[]));
    assert_eq!(d.counters.rejected.get("environment_state"), Some(&1));
    let ds = LeRobotDataset::open(&out).unwrap();
    assert_eq!(ds.row(ENV_STATE_KEY, 0).unwrap(), &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
    assert_eq!(ds.row(ENV_STATE_KEY, 1).unwrap(), &[10.0, 11.0, 12.0, 13.0, 14.0, 15.0]);
    assert_eq!(ds.row("observation.state", 1).unwrap(), &[1.0; 4]);
}
