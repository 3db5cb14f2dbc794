//! Coarse-to-fine retrieval equals a straightforward reference on random
//! banks, ties and single-entry episodes included.

use proptest::prelude::*;
use unimpa_model::retrieval::{KeyIndex, Mode, Rows, Window};

/// The paper's equations written out entry by entry, in f64.
fn reference(eps: &[Vec<Vec<f32>>], q: &[f32], mode: Mode) -> Vec<(usize, f64)> {
    let norm = |v: &[f32]| -> Vec<f64> {
        let n = v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
        v.iter().map(|x| if n > 0.0 { f64::from(*x) / n } else { 0.0 }).collect()
    };
    let qn = norm(q);
    let mut entries = Vec::new(); // (global index, episode, t, sim)
    for (e, ep) in eps.iter().enumerate() {
        for (t, k) in ep.iter().enumerate() {
            let s: f64 = norm(k).iter().zip(&qn).map(|(a, b)| a * b).sum();
            entries.push((entries.len(), e, t, s));
        }
    }
    // Best entry: the first with the maximum similarity.
    let mut best = 0;
    for i in 0..entries.len() {
        if entries[i].3 > entries[best].3 + 1e-6 {
            best = i;
        }
    }
    let soft = |cands: Vec<usize>, tau: f64| -> Vec<(usize, f64)> {
        let z: f64 = cands.iter().map(|&j| (entries[j].3 / tau).exp()).sum();
        cands.iter().map(|&j| (j, (entries[j].3 / tau).exp() / z)).collect()
    };
    match mode {
        Mode::Nearest => vec![(best, 1.0)],
        Mode::Global { tau } => soft((0..entries.len()).collect(), f64::from(tau)),
        Mode::CoarseToFine { tau, window } => {
            // argmax_e max_s sim: the earliest episode among ties.
            let mut e_star = 0;
            let mut e_best = f64::NEG_INFINITY;
            for e in 0..eps.len() {
                let m = entries.iter().filter(|x| x.1 == e).map(|x| x.3).fold(f64::NEG_INFINITY, f64::max);
                if m > e_best + 1e-6 {
                    (e_star, e_best) = (e, m);
                }
            }
            let in_ep: Vec<usize> = entries.iter().filter(|x| x.1 == e_star).map(|x| x.0).collect();
            let t_best = entries[in_ep.iter().copied().find(|&j| entries[j].3 >= e_best - 1e-6).unwrap()].2;
            let cands: Vec<usize> = in_ep
                .into_iter()
                .filter(|&j| {
                    let t = entries[j].2;
                    match window {
                        Window::Episode => true,
                        Window::Causal(n) => t <= t_best && t + n.max(1) > t_best,
                        Window::Local(n) => t + n >= t_best && t <= t_best + n,
                    }
                })
                .collect();
            soft(cands, f64::from(tau))
        }
    }
}

fn bank() -> impl Strategy<Value = (Vec<Vec<Vec<f32>>>, Vec<f32>)> {
    // Small integer coordinates make exact ties common; episodes of 1..6 entries.
    let key = prop::collection::vec(-2i8..=2, 4).prop_map(|v| v.into_iter().map(f32::from).collect::<Vec<f32>>());
    let ep = prop::collection::vec(key.clone(), 1..6);
    (prop::collection::vec(ep, 1..7), key).prop_filter("non-zero query and keys", |(eps, q)| {
        q.iter().any(|x| *x != 0.0) && eps.iter().flatten().all(|k| k.iter().any(|x| *x != 0.0))
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]
    #[test]
    fn retrieval_equals_the_reference((eps, q) in bank(), tau in 0.05f32..1.0, n in 1usize..4) {
        let mut idx = KeyIndex::new(4);
        for (e, ep) in eps.iter().enumerate() {
            let flat: Vec<f32> = ep.iter().flatten().copied().collect();
            idx.push_episode(e as u64 + 100, &flat).unwrap();
        }
        for mode in [
            Mode::Nearest,
            Mode::Global { tau },
            Mode::CoarseToFine { tau, window: Window::Episode },
            Mode::CoarseToFine { tau, window: Window::Causal(n) },
            Mode::CoarseToFine { tau, window: Window::Local(n) },
        ] {
            let got = idx.retrieve(&q, mode).unwrap();
            let want = reference(&eps, &q, mode);
            prop_assert_eq!(got.len(), want.len(), "{:?}", mode);
            let sum: f32 = got.iter().map(|x| x.1).sum();
            prop_assert!((sum - 1.0).abs() < 1e-5);
            for ((gj, gw), (wj, ww)) in got.iter().zip(&want) {
                prop_assert_eq!(gj, wj, "{:?}", mode);
                prop_assert!((f64::from(*gw) - ww).abs() < 1e-5, "{:?}: {} vs {}", mode, gw, ww);
            }
        }
    }
}

#[test]
fn retrieved_values_and_errors() {
    let mut idx = KeyIndex::new(2);
    idx.push_episode(7, &[1.0, 0.0, 0.0, 1.0]).unwrap();
    idx.push_episode(9, &[0.0, 2.0]).unwrap(); // a single-entry episode, same direction as entry 1
                                               // Entry 1 and entry 2 tie exactly; the earlier one (episode 7) wins.
    let w = idx.retrieve(&[0.0, 1.0], Mode::CoarseToFine { tau: 0.1, window: Window::Episode }).unwrap();
    assert_eq!(w.iter().map(|x| x.0).collect::<Vec<_>>(), vec![0, 1]);
    let u = KeyIndex::pool_values(&w, &[10.0, 20.0, 30.0], 1);
    assert!((u[0] - (10.0 * w[0].1 + 20.0 * w[1].1)).abs() < 1e-5 && u[0] > 19.0);
    assert!(idx.retrieve(&[1.0], Mode::Nearest).unwrap_err().contains("2"));
    assert!(idx.push_episode(1, &[f32::NAN, 0.0]).unwrap_err().contains("non-finite"));
    assert!(KeyIndex::new(2).retrieve(&[1.0, 0.0], Mode::Nearest).unwrap_err().contains("empty"));
}

#[test]
fn threaded_similarities_equal_a_plain_loop_on_a_big_bank() {
    let (m, d) = (10_000, 37);
    let mut rng = unimpa_model::Rng::new(8);
    let keys = rng.normals(m * d);
    let mut idx = KeyIndex::new(d);
    for (e, chunk) in keys.chunks(100 * d).enumerate() {
        idx.push_episode(e as u64, chunk).unwrap();
    }
    let q = rng.normals(d);
    let qn: f64 = q.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
    let got = idx.similarities(&q);
    assert_eq!(got.len(), m);
    for (j, k) in keys.chunks(d).enumerate() {
        let kn: f64 = k.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
        let want: f64 = k.iter().zip(&q).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum::<f64>() / (kn * qn);
        assert!((f64::from(got[j]) - want).abs() < 1e-5, "entry {j}: {} vs {want}", got[j]);
    }
    // Nearest = the argmax of those similarities.
    let best = idx.retrieve(&q, Mode::Nearest).unwrap()[0].0;
    assert!(got.iter().all(|s| *s <= got[best] + 1e-6));
}

/// A store in blocks: every row where it was put, each block allocated once and never
/// past its size, runs that cover the rows in order, pooling as on a flat buffer.
#[test]
fn rows_in_blocks_keep_every_row_and_never_outgrow_a_block() {
    let (d, n) = (3, 9);
    let mut r = Rows::with_block_floats(d, 7); // 2 rows per block
    let flat: Vec<f32> = (0..n * d).map(|x| x as f32 * 0.5 - 3.0).collect();
    for row in flat.chunks(d) {
        r.push(row);
    }
    assert_eq!((r.len(), r.dim(), r.rows_per_block()), (n, d, 2));
    for i in 0..n {
        assert_eq!(r.row(i), &flat[i * d..(i + 1) * d], "row {i}");
    }
    for parts in 1..=5 {
        for min_rows in [1, 3, 20] {
            let runs = r.runs(parts, min_rows);
            assert!(runs.len() <= parts, "{parts} parts, {min_rows} min rows: {} runs", runs.len());
            let pieces: Vec<(usize, &[f32])> = runs.into_iter().flatten().collect();
            let mut next = 0;
            for (first, vals) in &pieces {
                assert_eq!(*first, next, "runs cover the rows in order");
                assert!(vals.len() / d <= 2 && first / 2 == (first + vals.len() / d - 1) / 2, "a piece inside one block");
                assert_eq!(*vals, &flat[first * d..first * d + vals.len()]);
                next += vals.len() / d;
            }
            assert_eq!(next, n);
        }
    }
    // 5 blocks of at most 2 rows: no block's capacity passes its size.
    assert!(r.held_bytes() <= 5 * 2 * d * 4 + 5 * std::mem::size_of::<Vec<f32>>() * 2, "{} bytes", r.held_bytes());
    let w = [(0, 0.25), (4, 0.5), (8, 0.25)];
    assert_eq!(r.pool(&w), KeyIndex::pool_values(&w, &flat, d));
    // Rows of no values (the default store) count their rows too.
    let mut z = Rows::default();
    z.push(&[]);
    z.push(&[]);
    assert_eq!((z.len(), z.row(1).len(), z.runs(2, 1).len()), (2, 0, 2));
    // The default block is 4 MiB: a 100-float row store of 20,000 rows holds 8 MB of
    // rows and at most one block (4 MiB) more, not the doubling's up to 2x.
    let mut big = Rows::new(100);
    for i in 0..20_000 {
        big.push(&[i as f32; 100]);
    }
    let rows_bytes = 20_000 * 100 * 4;
    assert!(big.held_bytes() <= rows_bytes + (4 << 20) + 4096, "{} bytes for {rows_bytes}", big.held_bytes());
    assert_eq!(big.row(19_999)[99], 19_999.0);
    assert_eq!(big.rows_per_block(), 10_485);
    assert_eq!((big.row(10_484)[0], big.row(10_485)[0]), (10_484.0, 10_485.0), "across the first block boundary");
}

/// Keys in many small blocks give the same similarities, batched similarities,
/// read pass and retrieval as keys in one block (runs cross block boundaries).
#[test]
fn keys_in_many_blocks_retrieve_as_keys_in_one() {
    let (m, d, nq) = (10_000, 37, 5);
    let mut rng = unimpa_model::Rng::new(21);
    let keys = rng.normals(m * d);
    let mut one = KeyIndex::new(d);
    let mut many = KeyIndex::with_block_floats(d, 1000 * d + 5);
    for (e, chunk) in keys.chunks(77 * d).enumerate() {
        one.push_episode(e as u64, chunk).unwrap();
        many.push_episode(e as u64, chunk).unwrap();
    }
    assert_eq!((many.keys().rows_per_block(), many.len()), (1000, m));
    assert_eq!(one.keys().rows_per_block(), (1 << 20) / d);
    let qs = rng.normals(nq * d);
    for q in qs.chunks(d) {
        assert_eq!(many.similarities(q), one.similarities(q), "the same dot products, bit for bit");
    }
    assert_eq!(many.similarities_batch(&qs), one.similarities_batch(&qs));
    assert_eq!(many.similarities_batch_portable(&qs), one.similarities_batch_portable(&qs));
    // The read pass sums every normalised key value: both stores against an f64 sum.
    let want: f64 = (0..m).map(|i| one.keys().row(i).iter().map(|x| f64::from(*x)).sum::<f64>()).sum();
    for got in [many.read_pass(), one.read_pass()] {
        assert!((f64::from(got) - want).abs() < 0.05, "read pass {got} vs {want}");
    }
    for mode in [Mode::Nearest, Mode::CoarseToFine { tau: 0.1, window: Window::Causal(32) }] {
        assert_eq!(many.retrieve_batch(&qs, mode).unwrap(), one.retrieve_batch(&qs, mode).unwrap());
    }
    // A query equal to a key in the last block finds it.
    let j = 9_876;
    assert_eq!(many.retrieve(&keys[j * d..(j + 1) * d], Mode::Nearest).unwrap(), vec![(j, 1.0)]);
}

#[test]
fn batched_queries_equal_single_queries() {
    let (m, d, nq) = (9_000, 33, 7);
    let mut rng = unimpa_model::Rng::new(9);
    let mut idx = KeyIndex::new(d);
    for (e, chunk) in rng.normals(m * d).chunks(90 * d).enumerate() {
        idx.push_episode(e as u64, chunk).unwrap();
    }
    let qs = rng.normals(nq * d);
    let sims = idx.similarities_batch(&qs);
    assert_eq!(sims.len(), nq);
    for (i, q) in qs.chunks(d).enumerate() {
        let one = idx.similarities(q);
        assert_eq!(sims[i].len(), one.len());
        let diff = sims[i].iter().zip(&one).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(diff < 1e-5, "query {i}: batched similarities differ by {diff}");
    }
    // Same retrieval (ties are resolved within TIE, so summation order does not flip them).
    for mode in [Mode::Nearest, Mode::Global { tau: 0.1 }, Mode::CoarseToFine { tau: 0.1, window: Window::Causal(32) }] {
        let batch = idx.retrieve_batch(&qs, mode).unwrap();
        for (i, q) in qs.chunks(d).enumerate() {
            let one = idx.retrieve(q, mode).unwrap();
            assert_eq!(
                batch[i].iter().map(|x| x.0).collect::<Vec<_>>(),
                one.iter().map(|x| x.0).collect::<Vec<_>>(),
                "{mode:?} query {i}"
            );
            assert!(batch[i].iter().zip(&one).all(|(a, b)| (a.1 - b.1).abs() < 1e-4), "{mode:?} query {i}");
        }
    }
    assert!(idx.retrieve_batch(&qs[..d + 1], Mode::Nearest).is_err());
}

#[test]
fn excluding_an_episode_retrieves_from_the_others() {
    let d = 8;
    let mut rng = unimpa_model::Rng::new(12);
    let mut idx = KeyIndex::new(d);
    let keys: Vec<Vec<f32>> = (0..3).map(|_| rng.normals(5 * d)).collect();
    for (e, k) in keys.iter().enumerate() {
        idx.push_episode(10 + e as u64, k).unwrap();
    }
    let q = &keys[1][2 * d..3 * d]; // entry 2 of episode 11 itself
    let mode = Mode::CoarseToFine { tau: 0.1, window: Window::Causal(32) };
    assert_eq!(idx.retrieve(q, Mode::Nearest).unwrap(), vec![(7, 1.0)]);
    let w = idx.retrieve_excluding(q, mode, 11).unwrap();
    assert!(w.iter().all(|(j, _)| !(5..10).contains(j)), "{w:?}");
    assert!((w.iter().map(|x| x.1).sum::<f32>() - 1.0).abs() < 1e-5);
    // The same as retrieving from a bank without that episode (indices shifted).
    let mut other = KeyIndex::new(d);
    other.push_episode(10, &keys[0]).unwrap();
    other.push_episode(12, &keys[2]).unwrap();
    let want: Vec<(usize, f32)> =
        other.retrieve(q, mode).unwrap().into_iter().map(|(j, w)| (if j >= 5 { j + 5 } else { j }, w)).collect();
    assert_eq!(w, want);
    let mut single = KeyIndex::new(d);
    single.push_episode(4, &keys[0]).unwrap();
    assert!(single.retrieve_excluding(q, mode, 4).is_err());
}

/// The blocked batch kernel against an f64 reference, on shapes that hit every
/// edge: rows not a multiple of its 4-row block, queries not a multiple of 3,
/// dimensions below, at and off a multiple of 8 (the SIMD width), and 512. The
/// output has a row stride 3 past `rows` (as when threads fill their columns of one
/// `[queries, bank]` buffer): the gaps must stay as they were.
#[test]
fn blocked_similarity_kernel_matches_an_f64_reference() {
    use unimpa_model::retrieval::{sims_block, sims_block_portable};
    let mut rng = unimpa_model::Rng::new(21);
    for (rows, nq, d) in [(1, 1, 1), (5, 2, 7), (8, 3, 8), (9, 4, 17), (13, 7, 33), (64, 20, 512), (7, 5, 513)] {
        let keys = rng.normals(rows * d);
        let qs = rng.normals(nq * d);
        let ldo = rows + 3;
        let (mut fast, mut portable) = (vec![f32::NAN; ldo * nq], vec![f32::NAN; ldo * nq]);
        sims_block(&keys, rows, &qs, nq, d, &mut fast, ldo);
        sims_block_portable(&keys, rows, &qs, nq, d, &mut portable, ldo);
        for q in 0..nq {
            for r in 0..rows {
                let want: f64 = (0..d).map(|t| f64::from(keys[r * d + t]) * f64::from(qs[q * d + t])).sum();
                let tol = 1e-5 * (d as f64).sqrt().max(1.0);
                for (name, got) in [("fast", fast[q * ldo + r]), ("portable", portable[q * ldo + r])] {
                    assert!(
                        (f64::from(got) - want).abs() < tol,
                        "{name} ({rows} x {nq} x {d}) key {r} query {q}: {got} vs {want}"
                    );
                }
            }
            for r in rows..ldo {
                assert!(fast[q * ldo + r].is_nan() && portable[q * ldo + r].is_nan(), "gap ({rows} x {nq} x {d}) written");
            }
        }
    }
}
