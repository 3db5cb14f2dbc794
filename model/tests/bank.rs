//! Bank files: round trip, within-rollout insertion, refusal of corrupt and
//! foreign files, recovery from torn and uncommitted appends, and a child
//! process killed with SIGKILL while appending loses no acknowledged entry, and
//! a reader reloading while another process appends sees a prefix of the
//! committed entries every time.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use unimpa_model::bank::{read_header, Bank, BankLayout, Direction, Entry, Side};
use unimpa_model::retrieval::{Mode, Window};
use unimpa_model::Rng;

fn layout() -> BankLayout {
    BankLayout { views: 2, d_m: 8, visual_tokens: 4, history: 3, chunk: 2, action_dim: 4 }
}

/// A deterministic entry: the same (episode, t) always gives the same values.
fn entry(episode: u64, t: u32) -> Entry {
    entry_in(layout(), episode, t)
}

fn entry_in(l: BankLayout, episode: u64, t: u32) -> Entry {
    let mut r = Rng::derive(42, episode, t as u64);
    Entry {
        episode,
        t,
        keys_v: r.normals(l.views * l.d_m),
        values_v: r.normals(l.views * l.value_v_len()),
        key_a: r.normals(l.d_m),
        value_a: r.normals(l.value_a_len()),
        chunk: r.normals(l.chunk_len()),
    }
}

fn views() -> Vec<String> {
    vec!["main".into(), "wrist".into()]
}

fn episode(e: u64, n: u32) -> Vec<Entry> {
    (0..n).map(|t| entry(e, t)).collect()
}

#[test]
fn round_trip_and_retrieval() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("bank.umb");
    let mut b = Bank::create(&p, layout(), "enc-1", &views()).unwrap();
    b.append(episode(3, 5)).unwrap();
    b.append(episode(9, 4)).unwrap();
    let r = Bank::open(&p).unwrap();
    assert_eq!(r.entries, b.entries);
    assert_eq!(r.header.encoders, "enc-1");
    assert_eq!(r.episode_ids(), vec![3, 9]);
    let q = entry(9, 2).key_a;
    let mode = Mode::CoarseToFine { tau: 0.1, window: Window::Causal(32) };
    let w = r.retrieve(Direction::Action, &q, mode).unwrap();
    // The query is entry (9, 2): the coarse stage picks episode 9 and the
    // causal window ends at the match.
    assert_eq!(w.iter().map(|x| x.0).collect::<Vec<_>>(), vec![5, 6, 7]);
    assert!((w.iter().map(|x| x.1).sum::<f32>() - 1.0).abs() < 1e-5);
    let pooled = r.pool(Direction::Action, &w);
    let want: Vec<f32> =
        (0..layout().value_a_len()).map(|i| w.iter().map(|&(j, wj)| wj * r.entries[j].value_a[i]).sum()).collect();
    assert_eq!(pooled, want);
    let nn = r.retrieve(Direction::Visual(1), &entry(3, 4).keys_v[8..16], Mode::Nearest).unwrap();
    assert_eq!(nn, vec![(4, 1.0)]);
}

#[test]
fn within_rollout_insertion_extends_the_episode() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("bank.umb");
    let mut b = Bank::create(&p, layout(), "e", &views()).unwrap();
    b.append(episode(1, 3)).unwrap();
    for t in 0..4 {
        b.append(vec![entry(2, t)]).unwrap();
    }
    let r = Bank::open(&p).unwrap();
    assert_eq!(r.len(), 7);
    assert_eq!(r.keys(Direction::Action).episodes(), &[(1, 0, 3), (2, 3, 7)]);
    // An episode that is not the last one cannot be continued.
    let mut r = r;
    let err = r.append(vec![entry(1, 3)]).unwrap_err().to_string();
    assert!(err.contains("contiguous"), "{err}");
    assert_eq!(Bank::open(&p).unwrap().len(), 7);
}

#[test]
fn bad_entries_are_refused_and_nothing_is_written() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("bank.umb");
    let mut b = Bank::create(&p, layout(), "e", &views()).unwrap();
    b.append(episode(1, 2)).unwrap();
    let len = std::fs::metadata(&p).unwrap().len();
    let mut nan = entry(2, 0);
    nan.value_a[1] = f32::NAN;
    assert!(b.append(vec![entry(2, 1), nan]).unwrap_err().to_string().contains("non-finite"));
    let mut short = entry(2, 0);
    short.chunk.pop();
    assert!(b.append(vec![short]).unwrap_err().to_string().contains("'chunk'"));
    assert_eq!(std::fs::metadata(&p).unwrap().len(), len);
    assert!(Bank::create(&p, layout(), "e", &views()).is_err(), "create must not overwrite a bank");
}

#[test]
fn corrupt_or_foreign_files_are_refused_with_a_reason() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("bank.umb");
    let mut b = Bank::create(&p, layout(), "e", &views()).unwrap();
    b.append(episode(1, 3)).unwrap();
    let good = std::fs::read(&p).unwrap();
    // Each refusal is the same through the header-only read (which ignores the records).
    let try_bytes = |bytes: &[u8]| {
        let q = d.path().join("x.umb");
        std::fs::write(&q, bytes).unwrap();
        let full = Bank::open(&q).map(|b| b.len()).map_err(|e| e.to_string());
        let head = read_header(&q).map_err(|e| e.to_string());
        match (&full, &head) {
            (Ok(_), h) => assert_eq!(h.as_ref().unwrap(), &b.header),
            (Err(e), Err(h)) if e.contains("header") || e.contains("bank") && !e.contains("record") => {
                assert_eq!(h, e)
            }
            (Err(_), h) => assert_eq!(h.as_ref().unwrap(), &b.header, "a record's fault is not the header's"),
        }
        full
    };
    // A byte flipped inside the second record's values.
    let rec = layout().payload_len() + 17;
    let start = good.len() - 3 * rec;
    let mut bad = good.clone();
    bad[start + rec + 40] ^= 0x55;
    let err = try_bytes(&bad).unwrap_err();
    assert!(err.contains("record 1") && err.contains("checksum"), "{err}");
    // The header JSON.
    let mut bad = good.clone();
    bad[20] ^= 1;
    assert!(try_bytes(&bad).unwrap_err().contains("header"));
    // Truncated inside the header; another file format; a newer version.
    assert!(try_bytes(&good[..30]).unwrap_err().contains("header"));
    assert!(try_bytes(b"PAR1 not a bank at all, really not").unwrap_err().contains("not a unimpa memory bank"));
    let mut v2 = good.clone();
    v2[8] = 2;
    assert!(try_bytes(&v2).unwrap_err().contains("version 2"));
    assert_eq!(try_bytes(&good).unwrap(), 3);
}

#[test]
fn torn_and_uncommitted_appends_are_dropped_and_overwritten() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("bank.umb");
    let mut b = Bank::create(&p, layout(), "e", &views()).unwrap();
    b.append(episode(1, 2)).unwrap();
    let acked = std::fs::read(&p).unwrap();
    b.append(episode(2, 3)).unwrap();
    let full = std::fs::read(&p).unwrap();
    let rec = layout().payload_len() + 17;
    // Every cut inside the second append: the first append survives intact.
    for cut in (acked.len() + 1..full.len()).step_by(97) {
        std::fs::write(&p, &full[..cut]).unwrap();
        let mut r = Bank::open(&p).unwrap();
        assert_eq!(r.len(), 2, "cut at {cut}");
        let done = (cut - acked.len()) / rec;
        assert_eq!(r.recovery.uncommitted, done.min(2), "cut at {cut}");
        assert_eq!(r.recovery.torn_bytes, (cut - acked.len()) % rec, "cut at {cut}");
        // The next append replaces the leftovers.
        r.append(episode(7, 2)).unwrap();
        let again = Bank::open(&p).unwrap();
        assert_eq!(again.recovery, Default::default());
        assert_eq!(again.episode_ids(), vec![1, 7]);
    }
}

/// Child side of the kill test: appends episodes of 1..24 entries of 32 KB and
/// prints `ack <entries>` after each append returns. Runs only when spawned.
#[test]
#[ignore = "child process of sigkill_during_appends_loses_no_acknowledged_entry"]
fn bank_append_child() {
    let Ok(path) = std::env::var("UNIMPA_BANK_CHILD") else { return };
    let p = Path::new(&path);
    let big = BIG;
    let mut b = match Bank::open(p) {
        Ok(b) => b,
        Err(_) => Bank::create(p, big, "kill-test", &views()).unwrap(),
    };
    let mut total = b.len();
    let first = b.episode_ids().iter().max().map_or(0, |m| m + 1);
    for e in first.. {
        let entries = big_episode(big, e);
        let n = entries.len();
        b.append(entries).unwrap();
        total += n;
        println!("ack {total}");
    }
}

#[test]
fn sigkill_during_appends_loses_no_acknowledged_entry() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("bank.umb");
    let exe = std::env::current_exe().unwrap();
    let mut rng = Rng::new(5);
    for round in 0..8 {
        let mut child = Command::new(&exe)
            .args(["bank_append_child", "--exact", "--ignored", "--nocapture", "--test-threads=1"])
            .env("UNIMPA_BANK_CHILD", &p)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let out = child.stdout.take().unwrap();
        let mut acked = 0usize;
        let stop_after = 3 + (rng.uniform() * 20.0) as usize;
        let mut lines = BufReader::new(out).lines();
        let mut seen = 0;
        while let Some(Ok(line)) = lines.next() {
            if let Some(n) = line.strip_prefix("ack ") {
                acked = n.trim().parse().unwrap();
                seen += 1;
                if seen >= stop_after {
                    break;
                }
            }
        }
        // SIGKILL while the child is in the middle of further appends.
        std::thread::sleep(std::time::Duration::from_micros((rng.uniform() * 3000.0) as u64));
        child.kill().unwrap();
        child.wait().unwrap();
        let b = Bank::open(&p).unwrap_or_else(|e| panic!("round {round}: bank does not load after kill -9: {e}"));
        eprintln!("round {round}: acked {acked}, loaded {}, recovery {:?}", b.len(), b.recovery);
        assert!(acked > 0 && b.len() >= acked, "round {round}: {} entries loaded, {acked} were acknowledged", b.len());
        for (i, e) in b.entries.iter().enumerate() {
            let v = (e.episode * 1000 + e.t as u64) as f32;
            assert!(b.entry_values_v(i).iter().chain(&e.chunk).all(|x| *x == v), "round {round}: entry content changed");
        }
    }
}

#[test]
fn the_deploy_bank_keeps_the_action_side_and_retrieves_the_same() {
    let d = tempfile::tempdir().unwrap();
    let mut b = Bank::create(&d.path().join("full.umb"), layout(), "enc-1", &views()).unwrap();
    b.append(episode(3, 5)).unwrap();
    b.append(episode(9, 4)).unwrap();
    let out = d.path().join("deploy.umb");
    b.export_action_side(&out).unwrap();
    let r = Bank::open(&out).unwrap();
    assert_eq!(r.header.layout.views, 0);
    assert_eq!(r.header.encoders, "enc-1");
    assert_eq!(r.len(), b.len());
    for (x, y) in r.entries.iter().zip(&b.entries) {
        assert_eq!((x.episode, x.t, &x.key_a, &x.value_a, &x.chunk), (y.episode, y.t, &y.key_a, &y.value_a, &y.chunk));
        assert!(x.keys_v.is_empty() && x.values_v.is_empty());
    }
    let mode = Mode::CoarseToFine { tau: 0.1, window: Window::Causal(32) };
    for q in [entry(9, 2).key_a, entry(3, 0).key_a, Rng::new(5).normals(8)] {
        assert_eq!(r.retrieve(Direction::Action, &q, mode).unwrap(), b.retrieve(Direction::Action, &q, mode).unwrap());
    }
    assert!(r.retrieve(Direction::Visual(0), &entry(3, 1).keys_v[..8], mode).is_err(), "no visual side to retrieve from");
    let small = std::fs::metadata(&out).unwrap().len();
    let full = std::fs::metadata(d.path().join("full.umb")).unwrap().len();
    assert!(small * 2 < full, "{small} vs {full} bytes");
}

/// The action prior's view of a full bank: the same action-side entries, retrieval and
/// pooled values as a full load, none of the visual side held (so a bank grown online
/// costs the prior its action side), the same after an incremental reload of what a full
/// bank appended, and an append through it refused without touching the file.
#[test]
fn an_action_side_open_holds_only_the_action_side_and_reloads_the_same() {
    // Visual side at a realistic proportion: T_v = 64 tokens per view against M = 3.
    let l = BankLayout { visual_tokens: 64, ..layout() };
    let ent = |e: u64, t: u32| entry_in(l, e, t);
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("full.umb");
    let mut w = Bank::create(&p, l, "side", &views()).unwrap();
    w.append((0..6).map(|t| ent(4, t)).collect()).unwrap();
    w.append((0..5).map(|t| ent(8, t)).collect()).unwrap();
    let mut a = Bank::open_action_side(&p).unwrap();
    assert_eq!((a.side(), a.len(), a.header.layout), (Side::Action, 11, l));
    let check = |a: &Bank, full: &Bank| {
        assert_eq!(a.episode_ids(), full.episode_ids());
        for (i, (x, y)) in a.entries.iter().zip(&full.entries).enumerate() {
            assert_eq!((x.episode, x.t, &x.chunk), (y.episode, y.t, &y.chunk));
            // u_a is held once, in the value store; the key in the index.
            assert_eq!((a.value(Direction::Action, i), full.value(Direction::Action, i)), (&y.value_a[..], &y.value_a[..]));
            assert!(x.keys_v.is_empty() && x.values_v.is_empty() && x.key_a.is_empty() && x.value_a.is_empty());
        }
        let mode = Mode::CoarseToFine { tau: 0.1, window: Window::Causal(32) };
        for q in [ent(8, 2).key_a, ent(4, 0).key_a, Rng::new(11).normals(8)] {
            let wa = a.retrieve(Direction::Action, &q, mode).unwrap();
            assert_eq!(wa, full.retrieve(Direction::Action, &q, mode).unwrap());
            assert_eq!(a.pool(Direction::Action, &wa), full.pool(Direction::Action, &wa));
        }
        assert!(a.retrieve(Direction::Visual(0), &ent(4, 1).keys_v[..8], mode).is_err());
        // Per entry a full load holds the visual values once (the value store, not the
        // entry) and the visual keys twice (raw in the entry, normalised in the index):
        // 2 views x (512 + 2 x 8) floats, and at most the last growing block of each store
        // more; the action side holds 8 + 24 + 8 floats once, the entry's header and the
        // episode map.
        let (ha, hf) = (a.held_bytes(), full.held_bytes());
        let visual = a.len() * 2 * (512 + 2 * 8) * 4;
        assert!(hf - ha >= visual && ha * 10 < hf, "action side holds {ha} bytes, the full bank {hf}");
        assert!(hf - ha <= visual + 2 * (16 * 512 + 16 * 8) * 4 + 4096, "the full bank holds {hf} bytes: u_v more than once?");
        assert!(full.entries.iter().all(|e| e.values_v.is_empty()), "a full load keeps u_v in the entries too");
        for i in 0..full.len() {
            assert_eq!(full.entry(i), ent(full.entries[i].episode, full.entries[i].t), "entry {i} whole again");
        }
        let once = a.len() * ((8 + 24 + 8) * 4 + std::mem::size_of::<Entry>() + 4);
        let spare = 3 * 16 * 24 * 4 + 4096; // the last block of each store grows by doubling from 16 rows
        assert!(ha <= once + spare, "action side holds {ha} bytes, {once} once");
    };
    check(&a, &Bank::open(&p).unwrap());

    // The writer appends full entries; the prior's incremental reload keeps its side.
    w.append((0..7).map(|t| ent(9, t)).collect()).unwrap();
    assert!(a.reload_if_grown().unwrap());
    assert_eq!((a.len(), a.side()), (18, Side::Action));
    check(&a, &Bank::open(&p).unwrap());
    assert_eq!(a.entries, Bank::open_action_side(&p).unwrap().entries);
    let err =
        a.export_action_side(&d.path().join("x.umb")).err().expect("an export of an action-side bank is refused").to_string();
    assert!(err.contains("action side only"), "{err}");

    let len = std::fs::metadata(&p).unwrap().len();
    let err = a.append(vec![ent(12, 0)]).unwrap_err().to_string();
    assert!(err.contains("action side only"), "{err}");
    assert_eq!((std::fs::metadata(&p).unwrap().len(), a.len()), (len, 18));
}

/// The entries of episode `e` in the concurrency test: 1..24 entries of 32 KB, each
/// value `e * 1000 + t` so a reader can tell a torn or misplaced record.
fn big_episode(big: BankLayout, e: u64) -> Vec<Entry> {
    let n = 1 + (e % 24) as u32;
    (0..n)
        .map(|t| {
            let v = (e * 1000 + t as u64) as f32;
            Entry {
                episode: e,
                t,
                keys_v: vec![v; big.views * big.d_m],
                values_v: vec![v; big.views * big.value_v_len()],
                key_a: vec![v; big.d_m],
                value_a: vec![v; big.value_a_len()],
                chunk: vec![v; big.chunk_len()],
            }
        })
        .collect()
}

const BIG: BankLayout = BankLayout { views: 2, d_m: 64, visual_tokens: 64, history: 10, chunk: 10, action_dim: 4 };
const WRITER_EPISODES: u64 = 60;

/// Writer side of the concurrent-access test (the deployment's memory writer):
/// appends episodes 0..60 to an existing bank, each append fsync'ed, 5 ms apart. Runs only when spawned.
#[test]
#[ignore = "child process of a_reader_sees_a_prefix_of_the_committed_entries_while_another_process_appends"]
fn bank_writer_child() {
    let Ok(path) = std::env::var("UNIMPA_BANK_WRITER") else { return };
    let mut b = Bank::open(Path::new(&path)).unwrap();
    for e in 0..WRITER_EPISODES {
        b.append(big_episode(BIG, e)).unwrap();
        // Episodes end a few ms apart, as a rollout's do (far sooner than a real one).
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

/// `memory-writer` appends while `action-prior` reloads the same file
/// (`reload_if_grown`, and fresh opens): every load is a prefix of the committed
/// sequence (whole episodes, each record's values intact), the count never
/// goes back, no load fails, and the last one sees all 60 episodes.
#[test]
fn a_reader_sees_a_prefix_of_the_committed_entries_while_another_process_appends() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("bank.umb");
    Bank::create(&p, BIG, "concurrent", &views()).unwrap();
    let expected: Vec<(u64, u32)> =
        (0..WRITER_EPISODES).flat_map(|e| big_episode(BIG, e).into_iter().map(|x| (x.episode, x.t))).collect();
    let check = |b: &Bank, what: &str| {
        assert!(b.len() <= expected.len(), "{what}: {} entries, only {} were written", b.len(), expected.len());
        for (i, e) in b.entries.iter().enumerate() {
            assert_eq!((e.episode, e.t), expected[i], "{what}: entry {i} is not the committed entry {i}");
            let v = (e.episode * 1000 + e.t as u64) as f32;
            let values_v = b.entry_values_v(i);
            assert_eq!(values_v.len(), BIG.views * BIG.value_v_len(), "{what}: entry {i}'s visual values");
            assert!(values_v.iter().chain(&e.chunk).chain(&e.key_a).all(|x| *x == v), "{what}: entry {i} torn");
        }
        // Whole appends only: an episode is either absent or complete.
        if let Some(last) = b.entries.last() {
            assert_eq!(last.t + 1, 1 + (last.episode % 24) as u32, "{what}: episode {} is cut short", last.episode);
        }
    };
    let exe = std::env::current_exe().unwrap();
    let mut child = Command::new(&exe)
        .args(["bank_writer_child", "--exact", "--ignored", "--test-threads=1"])
        .env("UNIMPA_BANK_WRITER", &p)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut held = Bank::open(&p).unwrap();
    let (mut loads, mut grew, mut partial, mut last_len) = (0usize, 0usize, 0usize, 0usize);
    loop {
        let done = child.try_wait().unwrap().is_some();
        if held.reload_if_grown().unwrap_or_else(|e| panic!("reload {loads} failed while the writer appends: {e}")) {
            grew += 1;
        }
        check(&held, &format!("reload {loads}"));
        let fresh = Bank::open(&p).unwrap_or_else(|e| panic!("open {loads} failed while the writer appends: {e}"));
        check(&fresh, &format!("open {loads}"));
        if fresh.recovery.torn_bytes > 0 || fresh.recovery.uncommitted > 0 {
            partial += 1;
        }
        assert!(held.len() >= last_len, "reload {loads}: {} entries after {last_len}", held.len());
        last_len = held.len();
        loads += 1;
        if done {
            break;
        }
    }
    assert!(child.wait().unwrap().success(), "the writer failed");
    held.reload_if_grown().unwrap();
    check(&held, "final reload");
    assert_eq!(held.len(), expected.len(), "the final reload sees every committed entry");
    assert_eq!(held.episode_ids(), (0..WRITER_EPISODES).collect::<Vec<_>>());
    eprintln!("{loads} loads during the appends: {grew} saw the bank grow, {partial} found an append in progress");
    assert!(grew >= 2, "the reader should have seen the bank grow while the writer ran ({grew} times)");
}

/// The append-only open (the memory writer's) writes what a loaded bank writes, byte for
/// byte, keeps the same episode ids and count, and handles a torn tail and a repeated
/// episode as `Bank` does, without holding the entries.
#[test]
fn an_append_only_open_writes_the_same_bytes_as_a_loaded_bank() {
    use unimpa_model::bank::BankAppender;
    let d = tempfile::tempdir().unwrap();
    let (a, b) = (d.path().join("a.umb"), d.path().join("b.umb"));
    let mut bank = Bank::create(&a, layout(), "enc-1", &views()).unwrap();
    bank.append(episode(1, 4)).unwrap();
    bank.append(episode(2, 3)).unwrap();
    drop(bank);
    std::fs::copy(&a, &b).unwrap();
    let mut loaded = Bank::open(&a).unwrap();
    let mut app = BankAppender::open(&b).unwrap();
    assert_eq!((app.len(), app.episode_ids()), (7, vec![1, 2]));
    assert_eq!(app.header, loaded.header);
    // Episode 2 continued (within-rollout insertion), then a new episode.
    for batch in [(2..3u32).map(|t| entry(2, t + 3)).collect::<Vec<_>>(), episode(5, 2)] {
        loaded.append(batch.clone()).unwrap();
        app.append(batch).unwrap();
    }
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_eq!((app.len(), app.episode_ids()), (loaded.len(), loaded.episode_ids()));
    // An episode that is not the last one is refused by both.
    let e1 = loaded.append(episode(1, 1)).unwrap_err().to_string();
    let e2 = app.append(episode(1, 1)).unwrap_err().to_string();
    assert!(e1.contains("episodes must be contiguous") && e2.contains("episodes must be contiguous"), "{e1} / {e2}");
    // A torn tail (a killed append) is reported, then truncated by the next append.
    let mut f = std::fs::OpenOptions::new().append(true).open(&b).unwrap();
    std::io::Write::write_all(&mut f, b"ENTR\x01\x02").unwrap();
    drop(f);
    let mut app = BankAppender::open(&b).unwrap();
    assert_eq!(app.recovery.torn_bytes, 6);
    app.append(episode(9, 2)).unwrap();
    let r = Bank::open(&b).unwrap();
    assert_eq!(r.episode_ids(), vec![1, 2, 5, 9]);
    assert_eq!(r.recovery.torn_bytes, 0);
    // A corrupt file is refused with the same message as Bank::open gives.
    let mut bytes = std::fs::read(&b).unwrap();
    let n = bytes.len();
    bytes[n - 20] ^= 0xff;
    std::fs::write(&b, &bytes).unwrap();
    let (x, y) = (Bank::open(&b).err().unwrap().to_string(), BankAppender::open(&b).err().unwrap().to_string());
    assert_eq!(x, y);
    assert!(x.contains("checksum mismatch"), "{x}");
}

/// `reload_if_grown` reads only what was appended after its last commit: the result equals
/// a fresh open (entries, retrieval over the new entries), a torn tail is left out until it
/// is completed, a corrupt appended record is refused and leaves the bank as it was, and a
/// file written over with another header is refused.
#[test]
fn an_incremental_reload_equals_a_fresh_open_and_refuses_corruption() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("bank.umb");
    let mut w = Bank::create(&p, layout(), "inc", &views()).unwrap();
    w.append(episode(1, 3)).unwrap();
    let mut r = Bank::open(&p).unwrap();
    assert!(!r.reload_if_grown().unwrap(), "nothing appended yet");
    w.append(episode(2, 4)).unwrap();
    w.append(episode(5, 2)).unwrap();
    assert!(r.reload_if_grown().unwrap());
    let fresh = Bank::open(&p).unwrap();
    assert_eq!(r.entries, fresh.entries);
    assert_eq!(r.episode_ids(), vec![1, 2, 5]);
    let q = entry(5, 1).key_a;
    assert_eq!(r.retrieve(Direction::Action, &q, Mode::Nearest).unwrap(), vec![(8, 1.0)]);
    let qv = &entry(2, 3).keys_v[8..16];
    assert_eq!(r.retrieve(Direction::Visual(1), qv, Mode::Nearest).unwrap(), vec![(6, 1.0)]);

    // An append in progress (its bytes cut short) is left out; completed, it is read.
    let before = std::fs::read(&p).unwrap();
    w.append(episode(8, 2)).unwrap();
    let full = std::fs::read(&p).unwrap();
    std::fs::write(&p, &full[..before.len() + 100]).unwrap();
    assert!(!r.reload_if_grown().unwrap());
    assert_eq!((r.len(), r.recovery.torn_bytes), (9, 100));
    std::fs::write(&p, &full).unwrap();
    assert!(r.reload_if_grown().unwrap());
    assert_eq!(r.entries, Bank::open(&p).unwrap().entries);

    // A flipped byte inside a new record: refused, nothing of it kept.
    let mut w = Bank::open(&p).unwrap();
    w.append(episode(9, 2)).unwrap();
    let mut bad = std::fs::read(&p).unwrap();
    let at = full.len() + 40;
    bad[at] ^= 0x5a;
    std::fs::write(&p, &bad).unwrap();
    let e = r.reload_if_grown().unwrap_err().to_string();
    assert!(e.contains("checksum mismatch"), "{e}");
    assert_eq!((r.len(), r.episode_ids()), (11, vec![1, 2, 5, 8]));

    // Another bank written over the file: its header differs.
    let other = d.path().join("other.umb");
    let mut o = Bank::create(&other, layout(), "another-encoder", &views()).unwrap();
    for e in 0..6 {
        o.append(episode(e, 3)).unwrap();
    }
    std::fs::copy(&other, &p).unwrap();
    let e = r.reload_if_grown().unwrap_err().to_string();
    assert!(e.contains("header changed"), "{e}");
    assert_eq!(r.len(), 11);
}
