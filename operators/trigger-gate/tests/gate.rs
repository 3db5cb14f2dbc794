//! The trigger-gate node: inputs pair by episode/step in any order, the
//! output equals the equations, the random variant is reproducible per
//! frame, malformed inputs are dropped and the node goes on.

use arrow::array::{ArrayRef, Float32Array};
use std::sync::Arc;
use trigger_gate::TriggerGate;
use unimpa_msg::node::Outgoing;
use unimpa_msg::{Dispatcher, MetadataParameters, Parameter, TensorMsg};

fn env(variant: &'static str) -> impl Fn(&str) -> Option<String> {
    move |k: &str| match k {
        "VARIANT" => Some(variant.into()),
        "RATE" => Some("0.5".into()),
        "VIEWS" => Some("2".into()),
        "TOKENS" => Some("1".into()),
        "FEATURE_DIM" => Some("2".into()),
        "CHUNK_PLUS_PREV" => Some("3".into()),
        "ACTION_DIM" => Some("4".into()),
        "ETA_LAT" => Some("0.25".into()),
        _ => None,
    }
}

fn msg(shape: &[usize], v: Vec<f32>, e: i64, t: i64) -> (ArrayRef, MetadataParameters) {
    let m = TensorMsg::from_vec(shape, v.clone()).unwrap();
    let mut p = m.params();
    p.insert("episode".into(), Parameter::Integer(e));
    p.insert("step".into(), Parameter::Integer(t));
    (Arc::new(Float32Array::from(v)), p)
}

fn feed(d: &mut Dispatcher<TriggerGate>, e: i64, t: i64, predicted_main: [f32; 2], actions: Vec<f32>) -> Vec<(String, Outgoing)> {
    // Main view F = [3, 4] (|F| = 5); the second view never matters.
    let (a, p) = msg(&[3, 4], actions, e, t);
    assert!(d.handle("actions", a, &p).is_empty());
    let (a, p) = msg(&[2, 1, 2], vec![3.0, 4.0, 9.0, 9.0], e, t);
    assert!(d.handle("current", a, &p).is_empty());
    let (a, p) = msg(&[2, 1, 2], vec![predicted_main[0], predicted_main[1], -9.0, 9.0], e, t);
    d.handle("predicted", a, &p)
}

fn gate_of(out: &[(String, Outgoing)]) -> (f32, f64) {
    let (port, Outgoing::Array(m, arr)) = &out[0] else { panic!("expected an array") };
    assert_eq!(port, "gate");
    let Some(Parameter::Float(r)) = m.get("r_lat") else { panic!("no r_lat") };
    (arr.as_any().downcast_ref::<Float32Array>().unwrap().value(0), *r)
}

#[test]
fn pairs_inputs_and_follows_the_equations() {
    let mut d = Dispatcher::<TriggerGate>::new(&env("latent+action")).unwrap();
    let still = vec![0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0];
    // r_lat = |[3, 5.5] - [3, 4]| / 5 = 0.3 > 0.25: fires on the latent alone.
    let (m, r) = gate_of(&feed(&mut d, 1, 4, [3.0, 5.5], still.clone()));
    assert!((r - 0.3).abs() < 1e-6);
    assert_eq!(m, 1.0);
    // Small latent change and no motion: closed.
    let (m, _) = gate_of(&feed(&mut d, 1, 5, [3.0, 4.5], still.clone()));
    assert_eq!(m, 0.0);
    // A gripper switch inside the chunk opens it.
    let mut grip = still.clone();
    grip[11] = 1.0;
    let (m, _) = gate_of(&feed(&mut d, 1, 6, [3.0, 4.5], grip));
    assert_eq!(m, 1.0);
    assert_eq!((d.op.frames, d.op.fired), (3, 2));
    // Latent-only ignores the gripper switch.
    let mut lo = Dispatcher::<TriggerGate>::new(&env("latent-only")).unwrap();
    let mut grip = still.clone();
    grip[11] = 1.0;
    assert_eq!(gate_of(&feed(&mut lo, 1, 6, [3.0, 4.5], grip)).0, 0.0);
}

#[test]
fn random_gate_is_reproducible_and_malformed_inputs_are_dropped() {
    let still = vec![0.0f32; 12];
    let run = || {
        let mut d = Dispatcher::<TriggerGate>::new(&env("random")).unwrap();
        (0..40).map(|t| gate_of(&feed(&mut d, 2, t, [3.0, 4.0], still.clone())).0).collect::<Vec<_>>()
    };
    let (a, b) = (run(), run());
    assert_eq!(a, b);
    let ones = a.iter().filter(|m| **m == 1.0).count();
    assert!((8..=32).contains(&ones), "{ones} of 40 at rate 0.5");
    let mut d = Dispatcher::<TriggerGate>::new(&env("dense")).unwrap();
    let (arr, p) = msg(&[2, 1, 2], vec![f32::NAN, 4.0, 9.0, 9.0], 0, 0);
    assert!(d.handle("current", arr, &p).is_empty());
    let (arr, mut p) = msg(&[3, 4], still.clone(), 0, 0);
    p.remove("step");
    assert!(d.handle("actions", arr, &p).is_empty());
    assert_eq!(d.counters.failed.values().sum::<u64>() + d.counters.rejected.values().sum::<u64>(), 2);
    assert_eq!(gate_of(&feed(&mut d, 0, 0, [3.0, 4.0], still)).0, 1.0);
    assert!(Dispatcher::<TriggerGate>::new(&env("sometimes")).is_err());
}
