//! The action prior against the equations: H_t from the executed actions,
//! the prior equal to h_prior over the retrieved value, nearest-neighbour
//! copy of an exact match returns that entry's chunk, `none` is zero; as a
//! node, malformed messages are dropped and the node goes on.

use action_prior::{ActionPrior, ActionPriorNode, Variant};
use arrow::array::{Float32Array, StringArray};
use candle_core::{Device, Tensor};
use memory_trainer::{LoadedMemory, MemoryData};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use unimpa_model::bank::{Bank, Direction};
use unimpa_model::retrieval::{Mode, Window};
use unimpa_msg::node::Outgoing;
use unimpa_msg::{Dispatcher, MetadataParameters, Parameter};

struct Setup {
    _tmp: tempfile::TempDir,
    run: PathBuf,
    bank: PathBuf,
    md: MemoryData,
    train: Vec<usize>,
}

fn setup() -> Setup {
    let tmp = tempfile::tempdir().unwrap();
    let t = memory_trainer::testing::tiny_memory(tmp.path(), 4, 10).unwrap();
    Setup { _tmp: tmp, run: t.run, bank: t.bank, md: t.data, train: t.train }
}

fn prior(s: &Setup, v: Variant) -> ActionPrior {
    let mem = LoadedMemory::load(&s.run, &Device::Cpu).unwrap();
    let mode = Mode::CoarseToFine { tau: 0.1, window: Window::Causal(8) };
    ActionPrior::new(mem, Bank::open(&s.bank).unwrap(), v, mode).unwrap()
}

fn raw_action(md: &MemoryData, ep: usize, t: usize) -> Vec<f32> {
    md.chunk(ep, t, true)[..2].to_vec()
}

#[test]
fn prior_follows_the_equations() {
    let s = setup();
    let (ep, t) = (s.train[1], 6usize);
    let mut p = prior(&s, Variant::BiasedFlow);
    // Replay the episode's first t actions; H_t must equal the dataset's.
    for k in 0..t {
        p.observe(7, k as i64, &raw_action(&s.md, ep, k)).unwrap();
    }
    let h = p.history(7, t as i64);
    let want = s.md.history(ep, t);
    assert!(h.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5), "{h:?} vs {want:?}");
    assert!(p.history(8, t as i64).iter().all(|v| *v == 0.0), "another episode has no history");
    // The prior = unnormalise(h_prior([phi_prev(H), u_bar_a])) with u_bar_a from the bank.
    let got = p.prior(7, t as i64).unwrap();
    let c = p.mem.cfg.clone();
    let ht = Tensor::from_vec(h.clone(), (1, c.history, c.action_dim), &Device::Cpu).unwrap();
    let q = p.mem.model.encoders.action_key(&ht).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let w = p.bank.retrieve(Direction::Action, &q, p.mode).unwrap();
    let ubar = Tensor::from_vec(p.bank.pool(Direction::Action, &w), (1, c.history, c.d_m), &Device::Cpu).unwrap();
    let mut want = p.mem.model.proposer.forward(&ht, &ubar).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for row in want.chunks_exact_mut(c.action_dim) {
        p.mem.norm.unnormalize(row);
    }
    assert_eq!(got.values, want);
    // Without the proposer ("w/o Action Proposer"): the same retrieval, decoded by D_a alone.
    p.proposer = false;
    let proto = p.prior(7, t as i64).unwrap();
    let mut want_proto = p.mem.model.encoders.decode_action(&ubar).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for row in want_proto.chunks_exact_mut(c.action_dim) {
        p.mem.norm.unnormalize(row);
    }
    assert_eq!(proto.values, want_proto);
    assert_eq!((proto.entry, proto.similarity), (got.entry, got.similarity));
    assert!(proto.values.iter().zip(&got.values).any(|(a, b)| (a - b).abs() > 1e-4), "the proposer changes the prior");
    p.proposer = true;
    // The query is an exact bank entry: its similarity is 1.
    assert!((got.similarity - 1.0).abs() < 1e-4, "{}", got.similarity);
    // Out-of-order and malformed actions are refused without touching the history.
    assert!(p.observe(7, 2, &[0.0, 0.0]).is_ok());
    assert_eq!(p.history(7, t as i64), h);
    assert!(p.observe(7, 9, &[f32::NAN, 0.0]).is_err());
    assert!(p.observe(7, 9, &[0.0]).is_err());

    // nn-copy: the nearest entry of an exact history is that entry; its stored chunk comes back normalised.
    let mut nn = prior(&s, Variant::NnCopy);
    for k in 0..t {
        nn.observe(1, k as i64, &raw_action(&s.md, ep, k)).unwrap();
    }
    let got = nn.prior(1, t as i64).unwrap();
    let e = &nn.bank.entries[got.entry];
    let mut chunk = e.chunk.clone();
    for row in chunk.chunks_exact_mut(2) {
        nn.mem.norm.normalize(row);
    }
    assert_eq!(got.values, chunk);
    assert!((got.similarity - 1.0).abs() < 1e-4);

    let none = prior(&s, Variant::None);
    assert!(none.prior(1, 3).unwrap().values.iter().all(|v| *v == 0.0));
}

fn env_for<'a>(s: &'a Setup, variant: &'a str) -> impl Fn(&str) -> Option<String> + 'a {
    move |k: &str| match k {
        "MEMORY" => Some(s.run.to_string_lossy().into()),
        "BANK" => Some(s.bank.to_string_lossy().into()),
        "VARIANT" => Some(variant.into()),
        "CHUNK" => Some("4".into()),
        "ACTION_DIM" => Some("2".into()),
        _ => None,
    }
}

fn ids(e: i64, t: i64) -> MetadataParameters {
    let mut p = MetadataParameters::new();
    p.insert("episode".into(), Parameter::Integer(e));
    p.insert("step".into(), Parameter::Integer(t));
    p
}

#[test]
fn node_answers_plans_and_drops_malformed_messages() {
    let s = setup();
    let mut d = Dispatcher::<ActionPriorNode>::new(&env_for(&s, "biased-flow")).unwrap();
    let plan = || Arc::new(StringArray::from(vec!["plan"])) as arrow::array::ArrayRef;
    let act = |v: Vec<f32>| Arc::new(Float32Array::from(v)) as arrow::array::ArrayRef;
    assert!(d.handle("action", act(vec![0.1, 0.2]), &ids(0, 0)).is_empty());
    // NaN, wrong length, missing step: each dropped and counted.
    assert!(d.handle("action", act(vec![f32::NAN, 0.2]), &ids(0, 1)).is_empty());
    assert!(d.handle("action", act(vec![0.1, 0.2, 0.3]), &ids(0, 1)).is_empty());
    let mut no_step = ids(0, 1);
    no_step.remove("step");
    assert!(d.handle("plan_request", plan(), &no_step).is_empty());
    let bad = d.counters.failed.values().sum::<u64>() + d.counters.rejected.values().sum::<u64>();
    assert_eq!(bad, 3);
    let out = d.handle("plan_request", plan(), &ids(0, 1));
    assert_eq!(out.len(), 1);
    let (port, Outgoing::Array(meta, arr)) = &out[0] else { panic!("expected an array") };
    assert_eq!(port, "prior");
    assert_eq!(meta.get("variant"), Some(&Parameter::String("biased-flow".into())));
    assert_eq!(meta.get("step"), Some(&Parameter::Integer(1)));
    let v = arr.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec();
    assert_eq!(v.len(), 8);
    assert!(v.iter().all(|x| x.is_finite()));
    assert_eq!(d.op.answered, 1);
    // The answered plan's similarity is what the end-of-run summary averages.
    let Some(Parameter::Float(sim)) = meta.get("similarity") else { panic!("no similarity metadata") };
    assert_eq!(d.op.similarity.len(), 1);
    assert!((f64::from(d.op.similarity.summary().unwrap().0) - sim).abs() < 1e-6);
    // The best entry's origin: its bank episode and frame.
    let Some(Parameter::Integer(entry)) = meta.get("entry") else { panic!("no entry metadata") };
    let e = &d.op.prior.bank.entries[*entry as usize];
    assert_eq!(meta.get("match_episode"), Some(&Parameter::Integer(e.episode as i64)));
    assert_eq!(meta.get("match_t"), Some(&Parameter::Integer(i64::from(e.t))));

    let mut nn = Dispatcher::<ActionPriorNode>::new(&env_for(&s, "nn-copy")).unwrap();
    let out = nn.handle("plan_request", plan(), &ids(3, 0));
    assert_eq!(out.first().map(|o| o.0.as_str()), Some("action_chunk"));
    // Config errors name the key.
    let e = Dispatcher::<ActionPriorNode>::new(&env_for(&s, "copy")).err().unwrap().to_string();
    assert!(e.contains("VARIANT"), "{e}");
}

#[test]
fn a_bank_of_other_encoders_is_refused() {
    let s = setup();
    let mem = LoadedMemory::load(&s.run, &Device::Cpu).unwrap();
    let other = Path::new(&s.bank).with_file_name("other.umb");
    let layout = unimpa_model::bank::BankLayout::from_config(&mem.cfg);
    let mut b = Bank::create(&other, layout, "not-these-encoders", &s.md.views).unwrap();
    b.append(vec![Bank::open(&s.bank).unwrap().entry(0)]).unwrap();
    let e = ActionPrior::new(mem, Bank::open(&other).unwrap(), Variant::BiasedFlow, Mode::Nearest).err().unwrap().to_string();
    assert!(e.contains("not-these-encoders"), "{e}");
}

#[test]
fn similarity_summary_is_mean_p10_and_min() {
    use action_prior::SimilarityStats;
    let mut s = SimilarityStats::default();
    assert_eq!(s.summary(), None);
    // 0.0, 0.1, .., 1.9 shuffled, plus a NaN that must not count.
    for i in [7, 3, 19, 0, 11, 5, 14, 1, 9, 18, 2, 16, 6, 12, 4, 17, 8, 13, 10, 15] {
        s.push(i as f32 / 10.0);
    }
    s.push(f32::NAN);
    assert_eq!(s.len(), 20);
    let (mean, p10, min) = s.summary().unwrap();
    assert!((mean - 0.95).abs() < 1e-6, "mean {mean}");
    assert!((p10 - 0.1).abs() < 1e-6, "p10 {p10}"); // the 2nd of 20 sorted values
    assert_eq!(min, 0.0);
}
