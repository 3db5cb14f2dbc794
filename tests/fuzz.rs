//! The fuzz harness (`unimpa fuzz`, issue J item 3) at CI size: every target
//! runs a few thousand mutated inputs with no panic, and each reaches both the
//! accepting and the rejecting paths of its decoder. Inputs that once made a
//! decoder panic are replayed here as regression tests.

use std::path::Path;
use unimpa::fuzz::{mutate, mutate_text, run_target, TARGETS};
use unimpa_model::Rng;

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn every_target_survives_two_thousand_mutated_inputs() {
    let work = tempfile::tempdir().unwrap();
    for t in TARGETS {
        let r = run_target(t, 2000, 1, 0, repo(), work.path(), None).unwrap();
        assert_eq!(r.panics, 0, "{t}: {:?}", r.first_panics);
        assert_eq!(r.accepted + r.rejected, 2000, "{t}");
        // A mutator that only produced garbage (or only valid inputs) would test one path.
        assert!(r.accepted > 0 && r.rejected > 0, "{t}: accepted {} rejected {}", r.accepted, r.rejected);
    }
}

#[test]
fn cases_are_reproducible_from_their_number() {
    let work = tempfile::tempdir().unwrap();
    let a = run_target("graph", 50, 9, 100, repo(), work.path(), None).unwrap();
    let b = run_target("graph", 50, 9, 100, repo(), work.path(), None).unwrap();
    assert_eq!((a.accepted, a.rejected), (b.accepted, b.rejected));
    let (x, y) = (
        mutate(&mut Rng::derive(1, 2, 3), b"0123456789abcdef", None),
        mutate(&mut Rng::derive(1, 2, 3), b"0123456789abcdef", None),
    );
    assert_eq!(x, y);
    let changed =
        (0..100).filter(|&i| mutate(&mut Rng::derive(1, 2, i), b"0123456789abcdef", None) != b"0123456789abcdef").count();
    assert!(changed >= 95, "{changed} of 100 mutations changed the input");
    let text = "a: 1\nb:\n  - x\n  - y\n";
    let changed = (0..100).filter(|&i| mutate_text(&mut Rng::derive(1, 2, i), text) != text.as_bytes()).count();
    assert!(changed >= 90, "{changed} of 100 text mutations changed the input");
}

/// Found by `unimpa fuzz --target lerobot` (seed 0, case 164): a parquet file whose
/// footer's embedded Arrow schema (`ARROW:schema`) was corrupted made arrow-ipc
/// panic ("Type NONE not supported"). The reader now ignores the embedded schema;
/// the file is refused (or read) by the parquet decoder itself, with no panic
/// caught on the way.
#[test]
fn a_corrupt_embedded_arrow_schema_is_an_error_not_a_panic() {
    let bad = std::fs::read(repo().join("tests/fixtures/fuzz/lerobot-arrow-schema-footer.parquet")).unwrap();
    let d = tempfile::tempdir().unwrap();
    unimpa_datasets::synthetic::moving_square(d.path(), 2, 3, 8).unwrap();
    let mut parquet = Vec::new();
    let mut stack = vec![d.path().to_path_buf()];
    while let Some(p) = stack.pop() {
        for e in std::fs::read_dir(&p).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                parquet.push(p);
            }
        }
    }
    assert!(!parquet.is_empty());
    for p in parquet {
        let good = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bad).unwrap();
        let r = std::panic::catch_unwind(|| unimpa_datasets::reader::LeRobotDataset::open(d.path()));
        let r = r.expect("the reader must not panic");
        if let Err(e) = r {
            let msg = e.to_string();
            assert!(!msg.contains("the decoder failed"), "a panic was caught on the way: {msg}");
        }
        std::fs::write(&p, good).unwrap();
    }
}

/// Found by `unimpa fuzz --target policy-checkpoint` (seed 0, cases 17482 and 22199): a run's
/// `config.yml` with a size of 2^63 - 1 (`state_dim`, `backbone.width`; also `action_dim` and
/// `mlp_dim`) made the model's constructor panic with a capacity overflow. Sizes are now
/// bounded by the config's validation, and the loader checks the parameter count before it
/// allocates; the run is refused with the key.
#[test]
fn a_run_config_with_an_absurd_size_is_refused_by_key() {
    let d = tempfile::tempdir().unwrap();
    let cfg = unimpa_model::run::tiny_train_config();
    let stats = unimpa_model::run::unit_stats_json(&[("observation.state", 4), ("action", 4)]);
    unimpa_model::run::init_run(d.path(), &cfg, 3, &stats).unwrap();
    for (fixture, key) in
        [("policy-config-state-dim-i64-max.yml", "state_dim"), ("policy-config-width-i64-max.yml", "backbone.width")]
    {
        std::fs::copy(repo().join("tests/fixtures/fuzz").join(fixture), d.path().join("config.yml")).unwrap();
        let r = std::panic::catch_unwind(|| unimpa_model::run::load_run(d.path(), &candle_core::Device::Cpu));
        let err = match r.expect("the loader must not panic") {
            Ok(_) => panic!("{fixture}: accepted"),
            Err(e) => format!("{e:#}"),
        };
        assert!(err.contains(&format!("key '{key}' = 9223372036854775807")), "{fixture}: {err}");
    }
}
