//! The documentation stays true (issue K item 2, "README as a front page, docs as a book"):
//! the README is a short front page, it links every page under docs/, every relative link or
//! image of README.md and docs/*.md points at a file of the repository, and every `unimpa`
//! command of a code block marked `<!-- check -->` runs with exit status 0.
//!
//! Marking a command: put the line `<!-- check -->` directly before a fenced or indented code
//! block. Every line of that block that starts with `unimpa ` is run with the built binary
//! from the repository root (arguments split on whitespace, a trailing `# comment` dropped).
//! Mark only cheap commands that need no data, no dora and no network.

use std::path::{Path, PathBuf};
use std::process::Command;

const MAX_README_LINES: usize = 260;
const CHECK_MARKER: &str = "<!-- check -->";

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()))
}

/// `path` relative to the repository root, for messages.
fn rel(path: &Path) -> String {
    path.strip_prefix(root()).unwrap_or(path).display().to_string()
}

/// docs/*.md, sorted.
fn docs_pages() -> Vec<PathBuf> {
    let dir = root().join("docs");
    let mut pages: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("cannot list {}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "md"))
        .collect();
    pages.sort();
    pages
}

/// README.md and docs/*.md.
fn markdown_files() -> Vec<PathBuf> {
    let mut files = vec![root().join("README.md")];
    files.extend(docs_pages());
    files
}

/// A code fence opener or closer (three or more backticks or tildes, indented by at most
/// three spaces): its character and length.
fn fence(line: &str) -> Option<(char, usize)> {
    let t = line.trim_start_matches(' ');
    if line.len() - t.len() > 3 {
        return None;
    }
    let c = t.chars().next()?;
    if c != '`' && c != '~' {
        return None;
    }
    let n = t.chars().take_while(|&x| x == c).count();
    if n >= 3 {
        Some((c, n))
    } else {
        None
    }
}

/// Whether `line` closes a fence opened with `n` times `c`.
fn closes(line: &str, c: char, n: usize) -> bool {
    match fence(line) {
        Some((c2, m)) => c2 == c && m >= n && line.trim().chars().all(|x| x == c),
        None => false,
    }
}

fn is_indented(line: &str) -> bool {
    line.starts_with("    ") || line.starts_with('\t')
}

fn flush(cur: &mut Option<(usize, String)>, out: &mut Vec<(usize, String)>) {
    if let Some(p) = cur.take() {
        out.push(p);
    }
}

/// The prose of a markdown text as paragraphs (line number of the first line, text), without
/// fenced code blocks and without indented code blocks (indented lines after a blank line).
fn paragraphs(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut cur: Option<(usize, String)> = None;
    let mut open_fence: Option<(char, usize)> = None;
    let mut prev_blank = true;
    let mut in_indented = false;
    for (i, line) in text.lines().enumerate() {
        if let Some((c, n)) = open_fence {
            if closes(line, c, n) {
                open_fence = None;
            }
            prev_blank = false;
            continue;
        }
        if let Some(f) = fence(line) {
            flush(&mut cur, &mut out);
            open_fence = Some(f);
            in_indented = false;
            continue;
        }
        if line.trim().is_empty() {
            flush(&mut cur, &mut out);
            prev_blank = true;
            continue;
        }
        if cur.is_none() && is_indented(line) && (prev_blank || in_indented) {
            in_indented = true;
            prev_blank = false;
            continue;
        }
        in_indented = false;
        prev_blank = false;
        let (_, s) = cur.get_or_insert_with(|| (i + 1, String::new()));
        if !s.is_empty() {
            s.push('\n');
        }
        s.push_str(line);
    }
    flush(&mut cur, &mut out);
    out
}

fn backtick_run(chars: &[char], i: usize) -> usize {
    chars[i..].iter().take_while(|&&c| c == '`').count()
}

/// `text` with each inline code span (a run of n backticks up to the next run of exactly n)
/// replaced by a space; an unclosed run stays as it is.
fn strip_code_spans(text: &str) -> String {
    let chars: Vec<char> = text.chars().collect();
    let mut out = String::new();
    let mut i = 0;
    while i < chars.len() {
        if chars[i] != '`' {
            out.push(chars[i]);
            i += 1;
            continue;
        }
        let n = backtick_run(&chars, i);
        let mut j = i + n;
        let mut close = None;
        while j < chars.len() {
            if chars[j] == '`' {
                let m = backtick_run(&chars, j);
                if m == n {
                    close = Some(j);
                    break;
                }
                j += m;
            } else {
                j += 1;
            }
        }
        match close {
            Some(j) => {
                out.push(' ');
                i = j + n;
            }
            None => {
                for _ in 0..n {
                    out.push('`');
                }
                i += n;
            }
        }
    }
    out
}

/// The link and image targets of a paragraph, outside inline code: `[text](target)`,
/// `![alt](target "title")`, `[text](<target>)`, and reference definitions `[label]: target`.
fn link_targets(paragraph: &str) -> Vec<String> {
    let prose = strip_code_spans(paragraph);
    let mut out = Vec::new();
    let mut rest = prose.as_str();
    while let Some(k) = rest.find("](") {
        let after = &rest[k + 2..];
        let end = after.find(')').unwrap_or(after.len());
        let inner = after[..end].trim();
        let target = match inner.strip_prefix('<') {
            Some(s) => s.split('>').next().unwrap_or(""),
            None => inner.split_whitespace().next().unwrap_or(""),
        };
        if !target.is_empty() {
            out.push(target.to_string());
        }
        rest = &after[end..];
    }
    for line in prose.lines() {
        if let Some(body) = line.trim_start().strip_prefix('[') {
            if let Some(k) = body.find("]:") {
                if let Some(target) = body[k + 2..].split_whitespace().next() {
                    out.push(target.trim_start_matches('<').trim_end_matches('>').to_string());
                }
            }
        }
    }
    out
}

/// Anchors within the page, web addresses and mail addresses are not files.
fn is_external(target: &str) -> bool {
    target.starts_with('#') || target.contains("://") || target.starts_with("mailto:")
}

/// The file a relative link of `file` names (anchor and query dropped).
fn resolve(file: &Path, target: &str) -> PathBuf {
    let path = target.split('#').next().unwrap_or("");
    let path = path.split('?').next().unwrap_or("").replace("%20", " ");
    file.parent().unwrap().join(path)
}

/// The relative link targets of a markdown file: (line of the paragraph, target).
fn relative_links(file: &Path) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    for (line, paragraph) in paragraphs(&read(file)) {
        for target in link_targets(&paragraph) {
            if !is_external(&target) {
                out.push((line, target));
            }
        }
    }
    out
}

/// The `unimpa` commands of the code blocks marked `<!-- check -->` in `text`:
/// (where, arguments after `unimpa`).
fn marked_commands(text: &str, name: &str) -> Vec<(String, Vec<String>)> {
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        if lines[i].trim() != CHECK_MARKER {
            i += 1;
            continue;
        }
        let marker = i + 1;
        let mut j = i + 1;
        let mut block: Vec<(usize, String)> = Vec::new();
        if let Some((c, n)) = lines.get(j).and_then(|l| fence(l)) {
            j += 1;
            while j < lines.len() && !closes(lines[j], c, n) {
                block.push((j + 1, lines[j].to_string()));
                j += 1;
            }
            assert!(j < lines.len(), "{name}:{marker}: the code block after {CHECK_MARKER} is not closed");
            j += 1;
        } else {
            while j < lines.len() {
                let continues_block =
                    lines[j].trim().is_empty() && !block.is_empty() && lines.get(j + 1).is_some_and(|l| is_indented(l));
                if !is_indented(lines[j]) && !continues_block {
                    break;
                }
                block.push((j + 1, lines[j].to_string()));
                j += 1;
            }
        }
        assert!(!block.is_empty(), "{name}:{marker}: {CHECK_MARKER} must stand directly before a fenced or indented code block");
        for (n, line) in block {
            let Some(rest) = line.trim().strip_prefix("unimpa ") else { continue };
            assert!(!rest.trim_end().ends_with('\\'), "{name}:{n}: a marked command must be on one line (no `\\` continuation)");
            let args: Vec<String> = rest.split_whitespace().take_while(|a| !a.starts_with('#')).map(String::from).collect();
            out.push((format!("{name}:{n}"), args));
        }
        i = j;
    }
    out
}

#[test]
fn the_markdown_reader_finds_links_outside_code() {
    let md = "Intro [a](x/a.md) and `[not](code.md)` and ![img](i.png \"title\").\n\
              \n    [indented](no.md)\n\n```sh\n[fenced](no2.md)\n```\n\n[ref]: r.md\n\n\
              | t | [cell](c.md#frag) |\n| u | [web](https://example.invalid/x) [top](#anchor) |\n";
    let targets: Vec<String> = paragraphs(md).iter().flat_map(|(_, p)| link_targets(p)).collect();
    assert_eq!(targets, ["x/a.md", "i.png", "r.md", "c.md#frag", "https://example.invalid/x", "#anchor"]);
    let local: Vec<&str> = targets.iter().map(String::as_str).filter(|t| !is_external(t)).collect();
    assert_eq!(local, ["x/a.md", "i.png", "r.md", "c.md#frag"]);
    assert_eq!(resolve(Path::new("/r/docs/p.md"), "../c.md#frag"), PathBuf::from("/r/docs/../c.md"));
}

#[test]
fn the_markdown_reader_finds_marked_commands() {
    let md = "<!-- check -->\n```sh\nunimpa a --help\necho not run\n```\n\ntext\n\n\
              <!-- check -->\n    unimpa b c   # a comment\n\n    unimpa d\n\nafter\n\n    unimpa not-marked\n";
    let cmds: Vec<Vec<String>> = marked_commands(md, "t.md").into_iter().map(|(_, a)| a).collect();
    assert_eq!(cmds, [vec!["a", "--help"], vec!["b", "c"], vec!["d"]]);
}

#[test]
fn readme_is_a_front_page() {
    let readme = root().join("README.md");
    let n = read(&readme).lines().count();
    assert!(n <= MAX_README_LINES, "README.md has {n} lines, at most {MAX_README_LINES}: move the details to a page under docs/");
}

#[test]
fn readme_keeps_the_results_markers() {
    let text = read(&root().join("README.md"));
    let (b, e) = ("<!-- results:begin -->", "<!-- results:end -->");
    assert_eq!(text.matches(b).count(), 1, "README.md needs exactly one {b}");
    assert_eq!(text.matches(e).count(), 1, "README.md needs exactly one {e}");
    assert!(text.find(b) < text.find(e), "README.md: {b} must come before {e}");
}

#[test]
fn readme_links_every_docs_page() {
    let readme = root().join("README.md");
    let linked: Vec<PathBuf> =
        relative_links(&readme).iter().filter_map(|(_, t)| resolve(&readme, t).canonicalize().ok()).collect();
    let pages = docs_pages();
    assert!(!pages.is_empty(), "docs/ has no pages");
    let missing: Vec<String> = pages.iter().filter(|p| !linked.contains(&p.canonicalize().unwrap())).map(|p| rel(p)).collect();
    assert!(
        missing.is_empty(),
        "pages not linked from README.md (add them to its documentation map):\n  {}",
        missing.join("\n  ")
    );
}

#[test]
fn every_docs_page_says_what_it_is_for() {
    for page in docs_pages() {
        let text = read(&page);
        assert!(
            text.lines().take(6).any(|l| l.starts_with("What this page is for:")),
            "{}: a page starts (after its title) with a line \"What this page is for: ...\"",
            rel(&page)
        );
    }
}

#[test]
fn every_relative_link_and_image_points_at_a_file() {
    let repo = root().canonicalize().unwrap();
    let mut bad = Vec::new();
    let mut checked = 0;
    for file in markdown_files() {
        for (line, target) in relative_links(&file) {
            checked += 1;
            let path = resolve(&file, &target);
            match path.canonicalize() {
                Ok(p) if p.starts_with(&repo) => {}
                Ok(p) => bad.push(format!(
                    "{} (paragraph at line {line}): {target} -> {} is outside the repository",
                    rel(&file),
                    p.display()
                )),
                Err(_) => {
                    bad.push(format!("{} (paragraph at line {line}): {target} -> {} does not exist", rel(&file), path.display()))
                }
            }
        }
    }
    assert!(checked > 0, "no relative links found in README.md and docs/*.md");
    assert!(bad.is_empty(), "{} broken link(s):\n  {}", bad.len(), bad.join("\n  "));
}

#[test]
fn marked_commands_run() {
    let mut cmds: Vec<(String, Vec<String>)> = Vec::new();
    for file in markdown_files() {
        for (at, args) in marked_commands(&read(&file), &rel(&file)) {
            if !cmds.iter().any(|(_, a)| *a == args) {
                cmds.push((at, args));
            }
        }
    }
    assert!(cmds.len() >= 5, "only {} marked command(s) found in README.md and docs/*.md", cmds.len());
    let mut failures = Vec::new();
    for (at, args) in &cmds {
        let out = Command::new(env!("CARGO_BIN_EXE_unimpa"))
            .args(args)
            .current_dir(root())
            .output()
            .unwrap_or_else(|e| panic!("{at}: cannot run `unimpa {}`: {e}", args.join(" ")));
        if !out.status.success() {
            failures.push(format!(
                "{at}: `unimpa {}` exited with {}\n--- stdout\n{}\n--- stderr\n{}",
                args.join(" "),
                out.status,
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            ));
        }
    }
    assert!(failures.is_empty(), "{} of {} marked command(s) failed:\n\n{}", failures.len(), cmds.len(), failures.join("\n\n"));
}
