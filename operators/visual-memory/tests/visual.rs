//! The visual-memory operator: a query of a stored frame's features finds
//! that frame (similarity 1) and returns the coarse-to-fine pooled values of
//! its episode; malformed queries are dropped and the node goes on.

use arrow::array::Float32Array;
use candle_core::{Device, Tensor};
use std::sync::Arc;
use unimpa_model::bank::Direction;
use unimpa_msg::node::Outgoing;
use unimpa_msg::{Dispatcher, MetadataParameters, Parameter, TensorMsg};
use visual_memory::VisualMemoryNode;

#[test]
fn stored_frames_are_found_and_bad_queries_dropped() {
    let tmp = tempfile::tempdir().unwrap();
    let t = memory_trainer::testing::tiny_memory(tmp.path(), 4, 10).unwrap();
    let (run, bank) = (t.run.to_string_lossy().to_string(), t.bank.to_string_lossy().to_string());
    let env = move |k: &str| match k {
        "MEMORY" => Some(run.clone()),
        "BANK" => Some(bank.clone()),
        "VIEWS" => Some("2".into()),
        "TOKENS" => Some("4".into()),
        "FEATURE_DIM" => Some("64".into()),
        "VALUE_TOKENS" => Some("16".into()),
        "MEMORY_DIM" => Some("16".into()),
        _ => None,
    };
    let mut d = Dispatcher::<VisualMemoryNode>::new(&env).unwrap();
    let (ep, step) = (t.train[2], 5);
    let (features, _) = t.data.frame_inputs(ep, step);
    let msg = TensorMsg::from_vec(&[2, 4, 64], features.clone()).unwrap();
    let mut meta = msg.params();
    meta.insert("step".into(), Parameter::Integer(17));
    let out = d.handle("query", Arc::new(Float32Array::from(features.clone())), &meta);
    assert_eq!(out.len(), 1);
    let (port, Outgoing::Array(m, arr)) = &out[0] else { panic!("expected an array") };
    assert_eq!(port, "value");
    assert_eq!(m.get("step"), Some(&Parameter::Integer(17)));
    let Some(Parameter::Float(sim)) = m.get("similarity") else { panic!("no similarity") };
    assert!((sim - 1.0).abs() < 1e-4, "{sim}");
    let got = arr.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec();
    // The same by hand: g_v per view, retrieval, pooling.
    let vm = &d.op.vm;
    let mut want = Vec::new();
    for v in 0..2 {
        let f = Tensor::from_slice(&features[v * 256..(v + 1) * 256], (4, 64), &Device::Cpu).unwrap();
        let q = vm.mem.model.encoders.visual_key(v, &f).unwrap().to_vec1::<f32>().unwrap();
        let w = vm.bank.retrieve(Direction::Visual(v), &q, vm.mode).unwrap();
        // The fine stage's window ends at the stored frame (or an identical
        // frame of an earlier synthetic episode) and stays in one episode.
        let e = &vm.bank.entries[w.last().unwrap().0];
        assert_eq!(e.t, step as u32);
        assert!(w.iter().all(|(j, _)| vm.bank.entries[*j].episode == e.episode));
        want.extend(vm.bank.pool(Direction::Visual(v), &w));
    }
    assert_eq!(got, want);
    assert_eq!(got.len(), 2 * 16 * 16);
    // NaN and wrong-size queries: dropped, counted; a good one still works.
    let mut nan = features.clone();
    nan[7] = f32::NAN;
    assert!(d.handle("query", Arc::new(Float32Array::from(nan)), &meta).is_empty());
    let short = TensorMsg::from_vec(&[2, 4, 32], vec![0.5f32; 256]).unwrap();
    assert!(d.handle("query", Arc::new(Float32Array::from(vec![0.5f32; 256])), &short.params()).is_empty());
    assert_eq!(d.counters.failed.values().sum::<u64>() + d.counters.rejected.values().sum::<u64>(), 2);
    assert_eq!(d.handle("query", Arc::new(Float32Array::from(features)), &MetadataParameters::from(msg.params())).len(), 1);
    assert_eq!(d.op.answered, 2);
}

/// Stage 2's pixel-head memory: the sample's own episode is never retrieved,
/// the values are the pooled values of what was retrieved, and the reported
/// similarity is the best among the retrieved entries.
#[test]
fn training_retrieval_leaves_the_own_episode_out() {
    let tmp = tempfile::tempdir().unwrap();
    let t = memory_trainer::testing::tiny_memory(tmp.path(), 4, 10).unwrap();
    let mem = memory_trainer::LoadedMemory::load(&t.run, &Device::Cpu).unwrap();
    let bank = unimpa_model::bank::Bank::open(&t.bank).unwrap();
    let mode = unimpa_model::retrieval::Mode::CoarseToFine { tau: 0.1, window: unimpa_model::retrieval::Window::Causal(8) };
    let vm = visual_memory::VisualMemory::new(mem, bank, mode).unwrap();
    let (ep, step) = (t.train[2], 5);
    let (features, _) = t.data.frame_inputs(ep, step);
    let main = &features[..256];
    // With its own episode in the bank the stored frame's episode is found ...
    let f = Tensor::from_slice(main, (4, 64), &Device::Cpu).unwrap();
    let q = vm.mem.model.encoders.visual_key(0, &f).unwrap().to_vec1::<f32>().unwrap();
    let w_all = vm.bank.retrieve(Direction::Visual(0), &q, vm.mode).unwrap();
    let found = vm.bank.entries[w_all.last().unwrap().0].episode;
    // ... left out, nothing of that episode is pooled.
    let (vals, best) = vm.retrieve_view_excluding(0, main, found).unwrap();
    assert_eq!(vals.len(), 16 * 16);
    let w = vm.bank.retrieve_excluding(Direction::Visual(0), &q, vm.mode, found).unwrap();
    assert!(!w.is_empty() && w.iter().all(|(j, _)| vm.bank.entries[*j].episode != found));
    assert_eq!(vals, vm.bank.pool(Direction::Visual(0), &w));
    let sims = vm.bank.keys(Direction::Visual(0)).similarities(&q);
    let want = w.iter().map(|(j, _)| sims[*j]).fold(f32::NEG_INFINITY, f32::max);
    assert!((best - want).abs() < 1e-5, "{best} vs {want}");
    // A NaN query is refused with a message.
    let mut nan = main.to_vec();
    nan[3] = f32::NAN;
    assert!(vm.retrieve_view_excluding(0, &nan, found).unwrap_err().to_string().contains("non-finite"));
}
