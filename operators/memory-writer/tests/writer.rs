//! Online memory growth: a successful rollout fed to the node frame by
//! frame (images as the sim sends them, executed actions) becomes bank
//! entries equal to the offline bank of the same episode (built from the
//! feature cache by `build_bank`); failed rollouts and GROW=0 add nothing;
//! the action prior sees the new entries at its next episode.

use arrow::array::Float32Array;
use std::sync::Arc;
use unimpa_model::bank::Bank;
use unimpa_msg::{Dispatcher, ImageMsg, MetadataParameters, Parameter, TensorMsg};

fn ids(e: i64, t: i64) -> MetadataParameters {
    let mut m = MetadataParameters::new();
    m.insert("episode".into(), Parameter::Integer(e));
    m.insert("step".into(), Parameter::Integer(t));
    m
}

fn feed(
    d: &mut Dispatcher<memory_writer::MemoryWriterNode>,
    ds: &unimpa_datasets::LeRobotDataset,
    ep: usize,
    sim_ep: i64,
    success: bool,
    reset_after: Option<i64>,
    done_before: Option<i64>,
) {
    let e = &ds.episodes[ep];
    let (ad, actions) = ds.column("action").unwrap();
    let mut reset = ids(sim_ep, 0);
    reset.insert("event".into(), Parameter::String("reset".into()));
    let send_reset = |d: &mut Dispatcher<memory_writer::MemoryWriterNode>| {
        assert!(d.handle("episode", unimpa_msg::tensor::encode_text(&["reset"]), &reset).is_empty());
    };
    if reset_after.is_none() {
        send_reset(d);
    }
    let mut done = ids(sim_ep, (e.to - e.from) as i64);
    done.insert("event".into(), Parameter::String("done".into()));
    done.insert("success".into(), Parameter::Bool(success));
    if done_before.is_some() {
        done.insert("steps".into(), Parameter::Integer((e.to - e.from) as i64));
    }
    let send_done = |d: &mut Dispatcher<memory_writer::MemoryWriterNode>| {
        assert!(d.handle("episode", unimpa_msg::tensor::encode_text(&["done"]), &done).is_empty());
    };
    for f in e.from..e.to {
        let t = (f - e.from) as i64;
        if reset_after == Some(t) {
            send_reset(d);
        }
        if done_before == Some(t) {
            send_done(d);
        }
        for (port, view) in memory_writer::VIEW_PORTS.iter().zip(unimpa_datasets::synthetic::VIEWS) {
            let (w, h, rgb) = ds.image(view, f).unwrap();
            let (mut m, a) = ImageMsg::from_rgb8(w, h, rgb).unwrap().encode();
            m.extend(ids(sim_ep, t));
            assert!(d.handle(port, a, &m).is_empty());
        }
        let tm = TensorMsg::from_vec(&[ad], actions[f * ad..(f + 1) * ad].to_vec()).unwrap();
        let mut m = tm.params();
        m.extend(ids(sim_ep, t));
        assert!(d.handle("action", Arc::new(Float32Array::from(actions[f * ad..(f + 1) * ad].to_vec())), &m).is_empty());
    }
    if done_before.is_none() {
        send_done(d);
    }
}

/// Counters of dropped and failed inputs, summed.
fn failures(d: &Dispatcher<memory_writer::MemoryWriterNode>) -> u64 {
    d.counters.failed.values().sum::<u64>() + d.counters.rejected.values().sum::<u64>()
}

#[test]
fn a_successful_rollout_grows_the_bank_like_an_offline_episode() {
    let tmp = tempfile::tempdir().unwrap();
    let t = memory_trainer::testing::tiny_memory(tmp.path(), 4, 10).unwrap();
    let grown = tmp.path().join("grown.umb");
    std::fs::copy(&t.bank, &grown).unwrap();
    let before = Bank::open(&grown).unwrap().len();
    let fx = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/vjepa2/tiny_a_seed1");
    let (run, bank, vj) = (t.run.display().to_string(), grown.display().to_string(), fx.display().to_string());
    let env = move |k: &str| match k {
        "GROW" => Some("1".into()),
        "MEMORY" => Some(run.clone()),
        "BANK" => Some(bank.clone()),
        "VJEPA" => Some(vj.clone()),
        "ACTION_DIM" => Some("2".into()),
        "IMAGE_SIZE" => Some("24".into()),
        "EPISODE_OFFSET" => Some("1000".into()),
        _ => None,
    };
    let mut d = Dispatcher::<memory_writer::MemoryWriterNode>::new(&env).unwrap();
    let ds = unimpa_datasets::LeRobotDataset::open(&tmp.path().join("ds")).unwrap();
    let (_, held) = t.data.split();
    let ep = held[0];
    // A failed rollout adds nothing.
    feed(&mut d, &ds, ep, 6, false, None, None);
    d.op.sync().unwrap();
    assert_eq!(Bank::open(&grown).unwrap().len(), before);
    // A successful one adds one entry per frame, as bank episode 1000 + 7.
    feed(&mut d, &ds, ep, 7, true, None, None);
    d.op.sync().unwrap();
    assert_eq!(failures(&d), 0);
    let after = Bank::open(&grown).unwrap();
    let n = ds.episodes[ep].to - ds.episodes[ep].from;
    assert_eq!(after.len(), before + n);
    let new: Vec<_> = after.entries.iter().enumerate().filter(|(_, e)| e.episode == 1007).collect();
    assert_eq!(new.len(), n);
    // The same episode through the offline path (feature cache + build_bank).
    let mem = memory_trainer::LoadedMemory::load(&t.run, &candle_core::Device::Cpu).unwrap();
    let offline = memory_trainer::build_bank(&mem, &t.data, &[ep], &tmp.path().join("offline.umb"), true).unwrap();
    assert_eq!(offline.len(), n);
    let close = |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-4);
    for ((j, o), (i, g)) in offline.entries.iter().enumerate().zip(new) {
        assert_eq!(o.t, g.t);
        let (vo, vg) = (offline.entry_values_v(j), after.entry_values_v(i));
        assert!(close(&o.keys_v, &g.keys_v) && close(&vo, &vg), "visual entry t={} differs", o.t);
        assert!(close(&o.key_a, &g.key_a) && close(&o.value_a, &g.value_a), "action entry t={} differs", o.t);
        assert!(close(&o.chunk, &g.chunk), "chunk t={} differs", o.t);
    }
    // Within a run the sim never repeats an episode: frames and events of an episode that
    // is done are stale, dropped. Another run on the same bank (a new process, the sim's
    // episodes from 0 again) with the same ids is refused (it would mix two rollouts in one
    // bank episode), reported by the next sync or input, and nothing is appended.
    feed(&mut d, &ds, ep, 7, true, None, None);
    d.op.sync().unwrap();
    let mut again = Dispatcher::<memory_writer::MemoryWriterNode>::new(&env).unwrap();
    feed(&mut again, &ds, ep, 7, true, None, None);
    let err = again.op.sync().unwrap_err().to_string();
    assert!(err.contains("already has an episode with this id"), "{err}");
    assert_eq!(Bank::open(&grown).unwrap().len(), before + n);
    // A reader that loaded the bank before sees the growth when it reloads.
    let mut old = Bank::open(&t.bank).unwrap();
    std::fs::copy(&grown, &t.bank).unwrap();
    assert!(old.reload_if_grown().unwrap());
    assert_eq!(old.len(), before + n);
    assert!(!old.reload_if_grown().unwrap());
    // The sim's `reset` may reach the writer after the episode's first frames (its own
    // input queue): the frames already buffered for that episode are kept. (Found by the
    // 500-episode soak: 81 of 196 successful rollouts were lost this way.)
    feed(&mut d, &ds, ep, 8, true, Some(2), None);
    d.op.sync().unwrap();
    assert_eq!(failures(&d), 0);
    let grown_again = Bank::open(&grown).unwrap();
    assert_eq!(grown_again.len(), before + 2 * n);
    let late: Vec<_> = grown_again.entries.iter().filter(|e| e.episode == 1008).collect();
    assert_eq!(late.iter().map(|e| e.t).collect::<Vec<_>>(), (0..n as u32).collect::<Vec<_>>());
    // The `done` (with the sim's `steps`) may also overtake the rollout's last frames
    // (the camera queues lag while the writer encodes the rollout before): the writer
    // waits for them and appends the whole rollout, not the prefix before the `done`.
    // (Found by the second 500-episode soak: one rollout of 450, kept=0 buffered=1.)
    let late_at = n as i64 - 3;
    feed(&mut d, &ds, ep, 9, true, None, Some(late_at));
    d.op.sync().unwrap();
    assert_eq!(failures(&d), 0);
    let b = Bank::open(&grown).unwrap();
    let overtaken: Vec<u32> = b.entries.iter().filter(|e| e.episode == 1009).map(|e| e.t).collect();
    assert_eq!(overtaken, (0..n as u32).collect::<Vec<_>>());
    // Overtaking from the first frame: the whole rollout once its frames come.
    feed(&mut d, &ds, ep, 10, true, None, Some(0));
    d.op.sync().unwrap();
    let b = Bank::open(&grown).unwrap();
    assert_eq!(b.entries.iter().filter(|e| e.episode == 1010).count(), n);
    // A `done` whose frames never come (a sim that says it ran 2 steps, none sent): the
    // next rollout's `done` writes what arrived (nothing, so nothing is appended and the
    // reason is logged) and that next rollout is appended whole.
    let mut reset = ids(12, 0);
    reset.insert("event".into(), Parameter::String("reset".into()));
    assert!(d.handle("episode", unimpa_msg::tensor::encode_text(&["reset"]), &reset).is_empty());
    let mut lost = ids(12, 2);
    lost.insert("event".into(), Parameter::String("done".into()));
    lost.insert("success".into(), Parameter::Bool(true));
    lost.insert("steps".into(), Parameter::Integer(2));
    assert!(d.handle("episode", unimpa_msg::tensor::encode_text(&["done"]), &lost).is_empty());
    feed(&mut d, &ds, ep, 13, true, None, None);
    d.op.sync().unwrap();
    let b = Bank::open(&grown).unwrap();
    assert_eq!(b.entries.iter().filter(|e| e.episode == 1012).count(), 0);
    assert_eq!(b.entries.iter().filter(|e| e.episode == 1013).count(), n);
    assert_eq!(b.len(), before + 5 * n);
    assert_eq!(failures(&d), 0);
}

#[test]
fn grow_off_loads_nothing_and_drops_inputs() {
    let env = |k: &str| (k == "GROW").then(|| "0".to_string());
    let mut d = Dispatcher::<memory_writer::MemoryWriterNode>::new(&env).unwrap();
    assert!(!d.op.is_growing());
    assert!(d
        .handle(
            "action",
            Arc::new(Float32Array::from(vec![0.0f32; 4])),
            &TensorMsg::from_vec(&[4], vec![0f32; 4]).unwrap().params()
        )
        .is_empty());
    let bad = |k: &str| (k == "GROW").then(|| "2".to_string());
    let err = Dispatcher::<memory_writer::MemoryWriterNode>::new(&bad).err().unwrap().to_string();
    assert!(err.contains("GROW"), "{err}");
}
