//! The safety envelope under random, hostile input: whatever arrives (NaN,
//! inf, 1e30, wrong sizes), what leaves is finite and inside every limit; the
//! watchdog holds within its deadline and recovers.

use arrow::array::Float32Array;
use nalgebra::{DVector, Vector3};
use proptest::prelude::*;
use safety_envelope::{Hold, SafetyConfig, SafetyEnvelope, SafetyNode, Watch, Watchdog, Workspace};
use std::sync::Arc;
use std::time::{Duration, Instant};
use unimpa_msg::node::Outgoing;
use unimpa_msg::{Dispatcher, MetadataParameters, Outputs, Parameter, TensorMsg};

fn cfg() -> SafetyConfig {
    SafetyConfig {
        low: DVector::from_vec(vec![-1.0, -1.0, -0.5, -1.0]),
        high: DVector::from_vec(vec![1.0, 0.8, 1.0, 1.0]),
        translation: Some((0, 3)),
        max_step: Some(1.2),
        max_delta: Some(0.3),
        workspace: Some(Workspace { low: Vector3::new(-0.5, 0.4, 0.05), high: Vector3::new(0.5, 0.9, 0.3), delta_scale: 0.01 }),
        gripper: Some((3, 0.2)),
        hold: Hold::ZeroMotion,
    }
}

fn hostile() -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => -2.0f32..2.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => prop_oneof![Just(1e30f32), Just(-1e30f32), Just(f32::MAX)],
    ]
}

fn position() -> impl Strategy<Value = Vector3<f32>> {
    // Mostly inside the box, sometimes outside it (drift, a bad reading).
    (-0.7f32..0.7, 0.3f32..1.0, 0.0f32..0.4).prop_map(|(x, y, z)| Vector3::new(x, y, z))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]
    #[test]
    fn nothing_unsafe_leaves_the_envelope(
        steps in prop::collection::vec((prop::collection::vec(hostile(), 3..6), position()), 1..40)
    ) {
        let c = cfg();
        let mut env = SafetyEnvelope::new(c.clone()).unwrap();
        let mut prev = env.last().to_vec();
        let mut grip: Option<f32> = None;
        for (raw, p) in &steps {
            let f = env.filter(raw, Some(*p));
            let a = &f.action;
            prop_assert_eq!(a.len(), 4);
            prop_assert!(a.iter().all(|v| v.is_finite()), "non-finite out: {:?}", a);
            for i in 0..4 {
                prop_assert!(a[i] >= c.low[i] && a[i] <= c.high[i], "dim {} = {} outside limits", i, a[i]);
            }
            let dp = Vector3::new(a[0], a[1], a[2]);
            prop_assert!(dp.norm() <= 1.2 + 1e-5, "step {}", dp.norm());
            let w = c.workspace.as_ref().unwrap();
            for j in 0..3 {
                let next = p[j] + w.delta_scale * dp[j];
                if p[j] >= w.low[j] && p[j] <= w.high[j] {
                    prop_assert!(next >= w.low[j] - 1e-6 && next <= w.high[j] + 1e-6, "axis {} leaves the box: {} -> {}", j, p[j], next);
                } else if p[j] > w.high[j] {
                    prop_assert!(dp[j] <= 0.0, "axis {} moves further out", j);
                } else {
                    prop_assert!(dp[j] >= 0.0, "axis {} moves further out", j);
                }
            }
            let held = f.clamps.iter().any(|k| *k == "nonfinite" || *k == "wrong_dim");
            if held {
                // The hold: no motion, the gripper as it was.
                prop_assert_eq!(&a[..3], &[0.0, 0.0, 0.0]);
                prop_assert_eq!(a[3], prev[3]);
            } else {
                prop_assert!(a[3] == 1.0 || a[3] == -1.0);
                let cmd = raw[3];
                if cmd.abs() <= 0.2 {
                    if let Some(g) = grip { prop_assert_eq!(a[3], g, "hysteresis band must keep the state"); }
                }
                grip = Some(a[3]);
                if !f.clamps.contains(&"workspace") {
                    for i in 0..3 {
                        prop_assert!((a[i] - prev[i]).abs() <= 0.3 + 1e-5, "dim {} jumps {} -> {}", i, prev[i], a[i]);
                    }
                }
            }
            prev = a.clone();
        }
        let counted: u64 = env.counts.values().sum();
        prop_assert!(counted >= steps.iter().filter(|(r, _)| r.len() != 4 || r.iter().any(|v| !v.is_finite())).count() as u64);
    }
}

#[test]
fn clean_actions_pass_unchanged_and_each_clamp_is_counted() {
    let mut env = SafetyEnvelope::new(SafetyConfig::metaworld()).unwrap();
    let f = env.filter(&[0.3, -0.2, 0.1, 0.5], None);
    assert_eq!(f.action, vec![0.3, -0.2, 0.1, 0.5]);
    assert!(f.clamps.is_empty());
    let f = env.filter(&[3.0, -0.2, 0.1, 0.5], None);
    assert_eq!(f.action, vec![1.0, -0.2, 0.1, 0.5]);
    assert_eq!(f.clamps, vec!["limit"]);
    let f = env.filter(&[f32::NAN, 0.0, 0.0, 0.7], None);
    assert_eq!(f.action, vec![0.0, 0.0, 0.0, 0.5], "hold: no motion, last gripper");
    assert_eq!(env.counts.get("limit"), Some(&1));
    assert_eq!(env.counts.get("nonfinite"), Some(&1));
    // Config errors name the key.
    let mut bad = SafetyConfig::metaworld();
    bad.low[2] = 0.5;
    let e = SafetyEnvelope::new(bad).unwrap_err().to_string();
    assert!(e.contains("ACTION_LOW/ACTION_HIGH"), "{e}");
}

#[test]
fn watchdog_trips_at_its_deadline_and_recovers() {
    let t0 = Instant::now();
    let ms = |n: u64| t0 + Duration::from_millis(n);
    let mut w = Watchdog::new(Duration::from_millis(40));
    assert_eq!(w.check(ms(500)), Watch::Ok, "not armed before the first action");
    w.fed(ms(1000));
    assert_eq!(w.check(ms(1039)), Watch::Ok);
    assert_eq!(w.check(ms(1040)), Watch::Hold { first: true });
    assert_eq!(w.check(ms(1060)), Watch::Hold { first: false });
    assert!(w.fed(ms(1070)), "recovery is reported once");
    assert!(!w.fed(ms(1080)));
    assert_eq!(w.check(ms(1100)), Watch::Ok);
    assert_eq!(w.trips, 1);
}

fn meta(step: i64) -> MetadataParameters {
    let mut m = TensorMsg::from_vec(&[4], vec![0f32; 4]).unwrap().params();
    m.insert("episode".into(), Parameter::Integer(0));
    m.insert("step".into(), Parameter::Integer(step));
    m
}

#[test]
fn the_node_holds_on_nan_and_on_silence() {
    let env = |k: &str| match k {
        "DEADLINE_MS" => Some("400".into()),
        "MAX_DELTA" => Some("0.5".into()),
        _ => None,
    };
    let mut d = Dispatcher::<SafetyNode>::new(&env).unwrap();
    let out = d.handle("action", Arc::new(Float32Array::from(vec![0.4f32, 0.0, 0.0, 1.0])), &meta(0));
    let actions: Vec<Vec<f32>> = out
        .iter()
        .filter(|(p, _)| p == "action")
        .map(|(_, o)| match o {
            Outgoing::Array(_, a) => a.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec(),
            Outgoing::Raw(..) => panic!("raw"),
        })
        .collect();
    assert_eq!(actions, vec![vec![0.4, 0.0, 0.0, 0.5]], "rate limit from the start point (0) on the gripper too");
    // NaN reaches the node (it is not dropped) and becomes the hold, with an event.
    let out = d.handle("action", Arc::new(Float32Array::from(vec![f32::NAN, 0.0, 0.0, 1.0])), &meta(1));
    let ports: Vec<&str> = out.iter().map(|(p, _)| p.as_str()).collect();
    assert_eq!(ports, vec!["event", "action"]);
    assert_eq!(d.op.sent, 2);
    // Silence: the tick after the deadline sends the hold and a watchdog event; actions resume -> recovered.
    // (A wide deadline, so a loaded machine's delay between the handle and this tick can't reach it.)
    let mut o = Outputs::new(&d.schema, &d.bindings);
    d.op.tick(Instant::now() + Duration::from_millis(100), &mut o).unwrap();
    assert!(o.take().is_empty());
    let mut o = Outputs::new(&d.schema, &d.bindings);
    d.op.tick(Instant::now() + Duration::from_millis(450), &mut o).unwrap();
    let out = o.take();
    assert_eq!(out.iter().map(|(p, _)| p.as_str()).collect::<Vec<_>>(), vec!["event", "action"]);
    assert_eq!(d.op.holds, 1);
    let out = d.handle("action", Arc::new(Float32Array::from(vec![0.1f32, 0.0, 0.0, 1.0])), &meta(2));
    assert!(out.iter().any(|(p, o)| p == "event"
        && matches!(o, Outgoing::Array(m, _) if m.get("kind") == Some(&Parameter::String("recovered".into())))));
    // An upstream fault holds at once (no deadline to wait for) and at every tick, until actions resume.
    let out = d.handle("fault", unimpa_msg::tensor::encode_text(&["policy lost"]), &MetadataParameters::new());
    assert_eq!(out.iter().map(|(p, _)| p.as_str()).collect::<Vec<_>>(), vec!["event", "action"]);
    let Outgoing::Array(m, a) = &out[1].1 else { panic!() };
    assert_eq!(m.get("hold"), Some(&Parameter::Bool(true)));
    assert_eq!(&a.as_any().downcast_ref::<Float32Array>().unwrap().values()[..3], &[0.0, 0.0, 0.0]);
    let mut o = Outputs::new(&d.schema, &d.bindings);
    d.op.tick(Instant::now(), &mut o).unwrap();
    assert_eq!(o.take().len(), 1, "a hold on every tick while faulted");
    let out = d.handle("action", Arc::new(Float32Array::from(vec![0.1f32, 0.0, 0.0, 1.0])), &meta(3));
    assert!(out.iter().any(|(p, o)| p == "event"
        && matches!(o, Outgoing::Array(m, _) if m.get("kind") == Some(&Parameter::String("recovered".into())))));
    assert!(!d.op.faulted);
    // A bad config names the key.
    let bad = |k: &str| (k == "ACTION_LOW").then(|| "-1,-1".to_string());
    let e = Dispatcher::<SafetyNode>::new(&bad).err().unwrap().to_string();
    assert!(e.contains("ACTION_LOW"), "{e}");
}
