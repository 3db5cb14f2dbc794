use super::*;
use arrow::array::{ArrayRef, Float32Array};
use std::sync::Arc;
use std::time::{Duration, Instant};
use unimpa_msg::node::Outgoing;
use unimpa_msg::Outputs;
use unimpa_msg::{Dispatcher, Parameter};

fn ids(e: i64, t: i64) -> MetadataParameters {
    let mut p = MetadataParameters::new();
    p.insert("episode".into(), Parameter::Integer(e));
    p.insert("step".into(), Parameter::Integer(t));
    p
}

fn tensor(e: i64, t: i64, shape: &[i64], v: Vec<f32>) -> (ArrayRef, MetadataParameters) {
    let mut p = ids(e, t);
    p.insert("dtype".into(), Parameter::String("float32".into()));
    p.insert("shape".into(), Parameter::ListInt(shape.to_vec()));
    (Arc::new(Float32Array::from(v)), p)
}

/// A chunk whose action i is [base + i, -(base + i)] (D = 2).
fn chunk(e: i64, t0: i64, k: usize, base: f32) -> (ArrayRef, MetadataParameters) {
    tensor(e, t0, &[k as i64, 2], (0..k).flat_map(|i| [base + i as f32, -(base + i as f32)]).collect())
}

/// What one input produced: ("action", values) or ("plan_request", []).
fn feed(
    d: &mut Dispatcher<ChunkBroker>,
    port: &str,
    (a, p): (ArrayRef, MetadataParameters),
) -> Vec<(String, Vec<f32>, MetadataParameters)> {
    d.handle(port, a, &p)
        .into_iter()
        .map(|(port, o)| match o {
            Outgoing::Array(p, arr) => {
                let v = arr.as_any().downcast_ref::<Float32Array>().map(|a| a.values().to_vec()).unwrap_or_default();
                (port, v, p)
            }
            Outgoing::Raw(p, _) => (port, vec![], p),
        })
        .collect()
}

fn env(vars: &'static [(&'static str, &'static str)]) -> impl Fn(&str) -> Option<String> {
    move |k: &str| vars.iter().find(|(n, _)| *n == k).map(|(_, v)| v.to_string())
}

fn tick(e: i64, t: i64) -> (ArrayRef, MetadataParameters) {
    tensor(e, t, &[4], vec![0.0; 4])
}

#[test]
fn executes_chunks_and_replans_every_n_steps() {
    let mut d = Dispatcher::<ChunkBroker>::new(&env(&[
        ("CHUNK", "6"),
        ("ACTION_DIM", "2"),
        ("REPLAN_STEPS", "3"),
        ("ACTION_HIGH", "100"),
        ("ACTION_LOW", "-100"),
    ]))
    .unwrap();
    // first tick: no chunk yet -> plan request carrying the tick's ids
    let out = feed(&mut d, "state", tick(0, 0));
    assert_eq!(out.len(), 1);
    assert_eq!(out[0].0, "plan_request");
    assert_eq!(out[0].2.get("step"), Some(&Parameter::Integer(0)));
    // the chunk answers it with its first action
    let out = feed(&mut d, "action_chunk", chunk(0, 0, 6, 10.0));
    assert_eq!(out.len(), 1);
    assert_eq!((out[0].0.as_str(), &out[0].1), ("action", &vec![10.0, -10.0]));
    assert_eq!(out[0].2.get("step"), Some(&Parameter::Integer(0)), "the action carries the tick's ids");
    // the next two ticks use the same chunk
    assert_eq!(feed(&mut d, "state", tick(0, 1))[0].1, vec![11.0, -11.0]);
    assert_eq!(feed(&mut d, "state", tick(0, 2))[0].1, vec![12.0, -12.0]);
    // after REPLAN_STEPS actions: ask again, even though the chunk has more
    let out = feed(&mut d, "state", tick(0, 3));
    assert_eq!(out[0].0, "plan_request");
    let out = feed(&mut d, "action_chunk", chunk(0, 3, 6, 50.0));
    assert_eq!(out[0].1, vec![50.0, -50.0]);
    // a new episode drops old chunks
    assert_eq!(feed(&mut d, "state", tick(1, 0))[0].0, "plan_request");
    // a stale chunk of the previous episode is ignored
    assert!(feed(&mut d, "action_chunk", chunk(0, 4, 6, 70.0)).is_empty());
    assert_eq!(d.op.sent, 4);
    // Three requests, two answered by their chunk, the third still open; one stale chunk dropped.
    assert_eq!(d.op.plans, PlanCounts { requests: 3, chunks: 3, answered: 2, reasked: 0, dropped: 1, ..Default::default() });
    // A chunk that does not cover the waiting step (planned for step 5 while step 0 waits) is re-asked.
    let out = feed(&mut d, "action_chunk", chunk(1, 5, 6, 1.0));
    assert_eq!(out[0].0, "plan_request");
    assert_eq!(d.op.plans, PlanCounts { requests: 4, chunks: 4, answered: 2, reasked: 1, dropped: 1, ..Default::default() });
}

#[test]
fn temporal_ensembling_weights_older_chunks_more() {
    let mut d = Dispatcher::<ChunkBroker>::new(&env(&[
        ("CHUNK", "6"),
        ("ACTION_DIM", "2"),
        ("REPLAN_STEPS", "2"),
        ("ENSEMBLE", "0.5"),
        ("ACTION_HIGH", "100"),
        ("ACTION_LOW", "-100"),
    ]))
    .unwrap();
    feed(&mut d, "state", tick(0, 0));
    feed(&mut d, "action_chunk", chunk(0, 0, 6, 0.0));
    feed(&mut d, "state", tick(0, 1));
    feed(&mut d, "state", tick(0, 2)); // replan
    let out = feed(&mut d, "action_chunk", chunk(0, 2, 6, 10.0));
    // step 2: old chunk says 2, new says 10; weights 1 (oldest) and e^-0.5
    let w = (-0.5f32).exp();
    let want = (2.0 + w * 10.0) / (1.0 + w);
    assert!((out[0].1[0] - want).abs() < 1e-5, "{:?} vs {want}", out[0].1);
    assert!((out[0].1[1] + want).abs() < 1e-5);
}

#[test]
fn unnormalises_with_dataset_stats_and_clips_and_never_sends_nan() {
    let dir = std::env::temp_dir().join(format!("chunk-broker-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let stats = dir.join("stats.json");
    std::fs::write(&stats, r#"{"action": {"mean": [1.0, 0.0], "std": [2.0, 0.5], "min": [0,0], "max": [1,1], "count": [10]}}"#)
        .unwrap();
    let stats_s: &'static str = Box::leak(stats.display().to_string().into_boxed_str());
    let vars: &'static [(&'static str, &'static str)] = Box::leak(
        vec![("CHUNK", "2"), ("ACTION_DIM", "2"), ("REPLAN_STEPS", "2"), ("NORM", "mean_std"), ("STATS", stats_s)]
            .into_boxed_slice(),
    );
    let mut d = Dispatcher::<ChunkBroker>::new(&env(vars)).unwrap();
    feed(&mut d, "state", tick(0, 0));
    // normalised [0.25, 1.0] -> [1 + 0.25*2, 0 + 1.0*0.5] = [1.5, 0.5] -> clipped to [1.0, 0.5]
    let out = feed(&mut d, "action_chunk", tensor(0, 0, &[2, 2], vec![0.25, 1.0, -0.25, -1.0]));
    let a = &out[0].1;
    assert!((a[0] - 1.0).abs() < 1e-5 && (a[1] - 0.5).abs() < 1e-5, "{a:?}");
    let b = feed(&mut d, "state", tick(0, 1));
    assert!((b[0].1[0] - 0.5).abs() < 1e-5 && (b[0].1[1] + 0.5).abs() < 1e-5, "{:?}", b[0].1);
    // a NaN chunk never reaches on_input: the port check drops it
    feed(&mut d, "state", tick(0, 2));
    assert!(feed(&mut d, "action_chunk", tensor(0, 2, &[2, 2], vec![f32::NAN, 0.0, 0.0, 0.0])).is_empty());
    assert_eq!(d.counters.rejected.get("action_chunk"), Some(&1));
    // huge values overflow to inf after un-normalising: the last safe action is held
    let out = feed(&mut d, "action_chunk", tensor(0, 2, &[2, 2], vec![f32::MAX, 0.0, 0.0, 0.0]));
    assert_eq!(out[0].1, b[0].1);
    assert_eq!(d.op.held, 1);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn config_errors_name_the_variable() {
    let e = |vars: &'static [(&'static str, &'static str)]| Dispatcher::<ChunkBroker>::new(&env(vars)).err().unwrap().to_string();
    assert_eq!(e(&[("REPLAN_STEPS", "20")]), "env REPLAN_STEPS = 20: expected 1..=10 (the chunk length CHUNK)");
    assert_eq!(e(&[("NORM", "zscore")]), "env NORM = \"zscore\": expected mean_std, quantile or identity");
    assert!(e(&[("NORM", "quantile")]).starts_with("env STATS:"));
    assert_eq!(e(&[("ENSEMBLE", "fast")]), "env ENSEMBLE = \"fast\": expected a number >= 0 (0 = off)");
}

/// The outputs of one timer check at `now`: (port, step of the request).
fn check_at(d: &mut Dispatcher<ChunkBroker>, now: Instant) -> Vec<(String, Option<Parameter>)> {
    let mut o = Outputs::new(&d.schema, &d.bindings);
    d.op.reask_overdue(now, &mut o).unwrap();
    o.take()
        .into_iter()
        .map(|(port, m)| match m {
            Outgoing::Array(p, _) | Outgoing::Raw(p, _) => (port, p.get("step").cloned()),
        })
        .collect()
}

#[test]
fn a_plan_request_left_open_is_asked_again_on_the_timer_and_a_late_duplicate_is_dropped() {
    let vars = [("CHUNK", "6"), ("ACTION_DIM", "2"), ("REPLAN_STEPS", "3"), ("ACTION_HIGH", "100"), ("ACTION_LOW", "-100")];
    let mut d = Dispatcher::<ChunkBroker>::new(&env(Box::leak(
        vars.iter().copied().chain([("REASK_MS", "1000")]).collect::<Vec<_>>().into_boxed_slice(),
    )))
    .unwrap();
    let asked = Instant::now();
    assert_eq!(feed(&mut d, "state", tick(0, 0))[0].0, "plan_request");
    // Within REASK_MS: nothing; past it: the same step is asked for again, once per expiry.
    assert!(check_at(&mut d, asked).is_empty());
    let later = Instant::now() + Duration::from_millis(1500);
    assert_eq!(check_at(&mut d, later), vec![("plan_request".to_string(), Some(Parameter::Integer(0)))]);
    assert!(check_at(&mut d, later).is_empty(), "the re-ask restarts the clock");
    assert_eq!(d.op.plans, PlanCounts { requests: 2, chunks: 0, answered: 0, reasked: 1, timed_out: 1, dropped: 0, stale: 0 });
    // The first answer is executed; the second answer to the same step is dropped, so the
    // next ticks still read the first chunk (11, 12), not the duplicate (100, 101).
    assert_eq!(feed(&mut d, "action_chunk", chunk(0, 0, 6, 10.0))[0].1, vec![10.0, -10.0]);
    assert!(feed(&mut d, "action_chunk", chunk(0, 0, 6, 99.0)).is_empty());
    assert_eq!(feed(&mut d, "state", tick(0, 1))[0].1, vec![11.0, -11.0]);
    assert_eq!(feed(&mut d, "state", tick(0, 2))[0].1, vec![12.0, -12.0]);
    // Nothing open, nothing to ask for.
    assert!(check_at(&mut d, later + Duration::from_secs(10)).is_empty());
    assert_eq!(d.op.plans, PlanCounts { requests: 2, chunks: 2, answered: 1, reasked: 1, timed_out: 1, dropped: 0, stale: 1 });
    // An answer older than the newest chunk is stale too.
    assert_eq!(feed(&mut d, "state", tick(0, 3))[0].0, "plan_request");
    assert_eq!(feed(&mut d, "action_chunk", chunk(0, 3, 6, 30.0))[0].1, vec![30.0, -30.0]);
    assert!(feed(&mut d, "action_chunk", chunk(0, 0, 6, 99.0)).is_empty());
    assert_eq!(d.op.plans.stale, 2);

    // Without REASK_MS the timer never asks again.
    let mut d = Dispatcher::<ChunkBroker>::new(&env(Box::leak(vars.to_vec().into_boxed_slice()))).unwrap();
    feed(&mut d, "state", tick(0, 0));
    assert!(check_at(&mut d, Instant::now() + Duration::from_secs(3600)).is_empty());
}

#[test]
fn the_tick_port_runs_the_timer_check() {
    let mut d =
        Dispatcher::<ChunkBroker>::new(&env(&[("CHUNK", "6"), ("ACTION_DIM", "2"), ("REPLAN_STEPS", "3"), ("REASK_MS", "1")]))
            .unwrap();
    feed(&mut d, "state", tick(0, 4));
    std::thread::sleep(Duration::from_millis(5));
    // A dora timer tick: empty payload, no metadata.
    let out = feed(&mut d, "tick", (Arc::new(arrow::array::NullArray::new(0)), MetadataParameters::new()));
    assert_eq!(out.len(), 1);
    assert_eq!((out[0].0.as_str(), out[0].2.get("step")), ("plan_request", Some(&Parameter::Integer(4))));
    assert_eq!((d.op.plans.reasked, d.op.plans.timed_out), (1, 1));
    let e = Dispatcher::<ChunkBroker>::new(&env(&[("REASK_MS", "soon")])).err().unwrap().to_string();
    assert_eq!(e, "env REASK_MS = \"soon\": expected milliseconds (0 = never ask again on a timer)");
}
