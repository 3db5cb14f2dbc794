//! `unimpa graph check`: every malformed graph in tests/graphs/bad is
//! rejected with its own message; every graph shipped in graphs/ passes.

use std::path::{Path, PathBuf};
use unimpa::graph::{check_file, Level, Registry};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn yml_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            yml_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "yml" || x == "yaml") {
            out.push(p);
        }
    }
    out.sort();
}

#[test]
fn each_malformed_graph_is_rejected_with_its_message() {
    let reg = Registry::builtin();
    let mut files = Vec::new();
    yml_files(&root().join("tests/graphs/bad"), &mut files);
    assert!(files.len() >= 10, "need at least 10 malformed graphs, found {}", files.len());
    let mut seen = std::collections::BTreeSet::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        let expect = text
            .lines()
            .next()
            .and_then(|l| l.strip_prefix("# expect: "))
            .unwrap_or_else(|| panic!("{}: first line must be '# expect: ...'", f.display()));
        let diags = check_file(f, &reg);
        let errors: Vec<String> = diags.iter().filter(|d| d.level == Level::Error).map(|d| d.to_string()).collect();
        assert!(
            errors.iter().any(|e| e.contains(expect)),
            "{}: expected an error containing\n  {expect}\ngot:\n  {}",
            f.display(),
            errors.join("\n  ")
        );
        // The message names the file.
        assert!(errors.iter().all(|e| e.contains(&f.display().to_string())));
        assert!(seen.insert(expect.to_string()), "two fixtures expect the same message: {expect}");
    }
}

#[test]
fn every_shipped_graph_checks() {
    let reg = Registry::builtin();
    let mut files = Vec::new();
    yml_files(&root().join("graphs"), &mut files);
    assert!(!files.is_empty());
    for f in &files {
        let errors: Vec<String> = check_file(f, &reg).iter().filter(|d| d.level == Level::Error).map(|d| d.to_string()).collect();
        assert!(errors.is_empty(), "{}:\n{}", f.display(), errors.join("\n"));
    }
}

#[test]
fn unconsumed_output_is_a_warning_not_an_error() {
    let reg = Registry::builtin();
    let f = root().join("graphs/data/generate.yml");
    let diags = check_file(&f, &reg);
    assert!(diags.iter().all(|d| d.level == Level::Warning));
    // the sim's image outputs are all consumed, nothing else is expected to warn
    assert!(!diags.iter().any(|d| d.msg.contains("image_corner4")), "{diags:?}");
}

#[test]
fn cli_exit_codes() {
    let exe = env!("CARGO_BIN_EXE_unimpa");
    let ok =
        std::process::Command::new(exe).args(["graph", "check"]).arg(root().join("graphs/data/generate.yml")).output().unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let bad = std::process::Command::new(exe)
        .args(["graph", "check"])
        .arg(root().join("tests/graphs/bad/05-shape-mismatch.yml"))
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(1));
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("shape mismatch at dim 0"), "{err}");
}

/// A newcomer's mistake: a checkpoint path that is not a trained run gets one line naming the
/// fix (before any graph starts).
#[test]
fn eval_with_a_missing_checkpoint_names_what_a_run_directory_is() {
    let exe = env!("CARGO_BIN_EXE_unimpa");
    let d = tempfile::tempdir().unwrap();
    for ckpt in [d.path().join("no-such-run"), d.path().to_path_buf()] {
        let out = std::process::Command::new(exe)
            .args(["eval", "--episodes", "1", "--checkpoint"])
            .arg(&ckpt)
            .current_dir(root())
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("not a trained run") && err.contains("checkpoints/small"), "{err}");
    }
}

/// A newcomer's mistakes (issue K item 5), each answered by one line naming the fix: running
/// outside the venv (no `dora` on PATH), and running a graph whose nodes were never built.
#[test]
fn eval_outside_the_venv_or_before_the_build_names_the_fix() {
    let ckpt = root().join("checkpoints/small-mw100-dart");
    let path = tempfile::tempdir().unwrap();
    // `unimpa eval` with only `path` on PATH; its stderr, after checking that it failed.
    let eval_err = |graph: &Path| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_unimpa"))
            .args(["eval", "--episodes", "1", "--checkpoint"])
            .arg(&ckpt)
            .arg("--graph")
            .arg(graph)
            .env("PATH", path.path())
            .env("RUST_BACKTRACE", "0")
            .current_dir(root())
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let graph = root().join("graphs/deploy/metaworld-baseline.yml");
    let err = eval_err(&graph);
    assert!(err.contains("the dora CLI was not found on PATH") && err.contains(". .venv/bin/activate"), "{err}");

    // The same graph in a checkout without target/: its node paths do not resolve (checked
    // before dora starts; a stand-in `dora` on PATH keeps the test off the real one).
    std::fs::write(path.path().join("dora"), "#!/bin/sh\nexit 1\n").unwrap();
    let clone = tempfile::tempdir().unwrap();
    let deploy = clone.path().join("graphs/deploy");
    std::fs::create_dir_all(&deploy).unwrap();
    std::fs::copy(&graph, deploy.join("metaworld-baseline.yml")).unwrap();
    let err = eval_err(&deploy.join("metaworld-baseline.yml"));
    assert!(err.contains("not found") && err.contains("cargo build --workspace"), "{err}");
}
