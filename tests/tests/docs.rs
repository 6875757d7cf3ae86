//! The manual (`docs/`, an mdBook) stays true to the code and to itself: the command reference is what the
//! binary prints from its clap definitions now, and every internal link of the book, and every link from
//! `README.md` into it, lands on a page and a heading that exist.

use ratectl_tests::ratectl;
use std::collections::{BTreeMap, HashMap};
use std::path::{Component, Path, PathBuf};

/// The repository's root: this crate is `tests/` in it.
fn repo() -> PathBuf {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    manifest.parent().expect("tests/ has a parent").to_path_buf()
}

const REFERENCE: &str = "docs/src/reference/commands.md";

#[test]
fn the_command_reference_is_what_ratectl_prints_now() {
    let out = ratectl(&["command-reference"]);
    assert!(
        out.status.success(),
        "ratectl command-reference failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let now = String::from_utf8(out.stdout).expect("the reference is UTF-8");
    let committed = std::fs::read_to_string(repo().join(REFERENCE)).unwrap_or_default();
    if now != committed {
        let (line, want, have) = now
            .lines()
            .map(Some)
            .chain(std::iter::repeat(None))
            .zip(committed.lines().map(Some).chain(std::iter::repeat(None)))
            .take(now.lines().count().max(committed.lines().count()) + 1)
            .enumerate()
            .find(|(_, (a, b))| a != b)
            .map(|(i, (a, b))| (i + 1, a.unwrap_or("(end)"), b.unwrap_or("(end)")))
            .unwrap_or((0, "", ""));
        panic!(
            "{REFERENCE} is not what `ratectl command-reference` prints now: run scripts/command-reference.sh \
             to regenerate it, and commit the result.\nfirst difference at line {line}:\n  the binary prints: \
             {want}\n  the file has:      {have}"
        );
    }
}

#[test]
fn every_internal_link_of_the_book_and_the_readme_resolves() {
    let root = repo();
    let src = root.join("docs/src");
    let mut pages = Vec::new();
    markdown_files(&src, &mut pages);
    pages.sort();
    assert!(pages.len() > 10, "no book under {}", src.display());

    // Every page's anchors, as mdBook makes them from its headings.
    let mut anchors: HashMap<PathBuf, Vec<String>> = HashMap::new();
    for page in &pages {
        let text = std::fs::read_to_string(page).expect("read a page");
        anchors.insert(page.clone(), heading_ids(&text));
    }

    let mut broken = Vec::new();
    let mut linked_from_summary = Vec::new();
    let readme = root.join("README.md");
    for file in pages.iter().chain(std::iter::once(&readme)) {
        let text = std::fs::read_to_string(file).expect("read a page");
        let rel_file = file.strip_prefix(&root).unwrap_or(file).display().to_string();
        for (line, target) in links(&text) {
            if is_external(&target) {
                continue;
            }
            let (path, anchor) = match target.split_once('#') {
                Some((p, a)) => (p, Some(a)),
                None => (target.as_str(), None),
            };
            let dest = if path.is_empty() {
                file.clone()
            } else {
                normalise(&file.parent().expect("a page is in a folder").join(path))
            };
            let what = format!("{rel_file}:{line}: ({target})");
            if path.is_empty() && *file == readme {
                continue; // the README's own headings: GitHub's anchors, not the book's
            }
            if *file == readme && !dest.starts_with(root.join("docs")) {
                continue;
            }
            if !dest.exists() {
                broken.push(format!("{what}: no such file {}", dest.display()));
                continue;
            }
            if file.ends_with("docs/src/SUMMARY.md") {
                linked_from_summary.push(dest.clone());
            }
            if let Some(anchor) = anchor {
                match anchors.get(&dest) {
                    Some(ids) if ids.iter().any(|id| id == anchor) => {}
                    Some(ids) => broken.push(format!(
                        "{what}: no heading with the anchor #{anchor} (the page has: {})",
                        ids.iter().map(|i| format!("#{i}")).collect::<Vec<_>>().join(" ")
                    )),
                    None => broken.push(format!("{what}: #{anchor} on a file outside the book")),
                }
            }
        }
    }
    // A page that SUMMARY.md does not list is not in the book at all.
    for page in &pages {
        if !page.ends_with("SUMMARY.md") && !linked_from_summary.contains(page) {
            broken.push(format!(
                "{}: not listed in docs/src/SUMMARY.md",
                page.strip_prefix(&root).unwrap_or(page).display()
            ));
        }
    }
    assert!(
        broken.is_empty(),
        "{} broken links in the book:\n{}",
        broken.len(),
        broken.join("\n")
    );
}

/// The anchor algorithm itself, on headings whose ids mdBook (0.4) gives.
#[test]
fn heading_ids_are_made_as_mdbook_makes_them() {
    let ids = heading_ids(
        "# The fit\n\
         ## Crashed runs: `ratectl recover` and `ratectl run --resume`\n\
         ```sh\n# not a heading\n```\n\
         ### `ratectl db list [--serial S] [--result PASS|FAIL|NONE]`\n\
         ## Magnetometer calibration: the run\n\
         ## The fit\n",
    );
    assert_eq!(
        ids,
        [
            "the-fit",
            "crashed-runs-ratectl-recover-and-ratectl-run---resume",
            "ratectl-db-list---serial-s---result-passfailnone",
            "magnetometer-calibration-the-run",
            "the-fit-1",
        ]
    );
}

fn markdown_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let entries = std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    for entry in entries {
        let path = entry.expect("read a folder entry").path();
        if path.is_dir() {
            markdown_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "md") {
            out.push(path);
        }
    }
}

fn is_external(target: &str) -> bool {
    target.starts_with("http://") || target.starts_with("https://") || target.starts_with("mailto:")
}

/// `a/b/../c` as `a/c`, without touching the file system (a missing file must still be named).
fn normalise(path: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in path.components() {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            other => out.push(other),
        }
    }
    out
}

/// The text outside fenced code blocks, line by line (1-based numbers), with code spans blanked out: what
/// Markdown would read links and headings from.
fn prose_lines(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut fence: Option<String> = None;
    for (i, line) in text.lines().enumerate() {
        let trimmed = line.trim_start();
        if let Some(f) = &fence {
            if trimmed.starts_with(f.as_str()) {
                fence = None;
            }
            continue;
        }
        if trimmed.starts_with("```") || trimmed.starts_with("~~~") {
            let marker: String = trimmed.chars().take_while(|&c| c == '`' || c == '~').collect();
            fence = Some(marker);
            continue;
        }
        out.push((i + 1, line.to_string()));
    }
    out
}

/// Replaces every code span (a run of n backticks up to the next run of exactly n) by its content or by
/// nothing; a run with no partner is kept as text.
fn code_spans(line: &str, keep_content: bool) -> String {
    let chars: Vec<char> = line.chars().collect();
    let mut out = String::new();
    let mut i = 0;
    while i < chars.len() {
        if chars[i] != '`' {
            out.push(chars[i]);
            i += 1;
            continue;
        }
        let n = chars[i..].iter().take_while(|&&c| c == '`').count();
        let mut j = i + n;
        let mut close = None;
        while j < chars.len() {
            if chars[j] == '`' {
                let m = chars[j..].iter().take_while(|&&c| c == '`').count();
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
                if keep_content {
                    out.extend(&chars[i + n..j]);
                }
                i = j + n;
            }
            None => {
                out.extend(&chars[i..i + n]);
                i += n;
            }
        }
    }
    out
}

/// Every inline link `[text](target)` outside code, with its line. Links are written on one line here.
fn links(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    for (n, line) in prose_lines(text) {
        let line = code_spans(&line, false);
        let mut rest = line.as_str();
        while let Some(at) = rest.find("](") {
            let after = &rest[at + 2..];
            let Some(end) = after.find(')') else { break };
            let target = after[..end].trim();
            // `[text](<path with spaces>)` and a title after the target
            let target = target.split_whitespace().next().unwrap_or("");
            out.push((n, target.trim_start_matches('<').trim_end_matches('>').to_string()));
            rest = &after[end..];
        }
    }
    out
}

/// The ids mdBook gives a page's headings: the heading's text as rendered (code spans, emphasis and link
/// syntax gone), its alphanumerics, `-` and `_` lower-cased, whitespace as `-`, everything else dropped; a
/// repeated id gets `-1`, `-2`, ….
fn heading_ids(text: &str) -> Vec<String> {
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    let mut ids = Vec::new();
    for (_, line) in prose_lines(text) {
        let hashes = line.chars().take_while(|&c| c == '#').count();
        if hashes == 0 || hashes > 6 || !line[hashes..].starts_with(' ') {
            continue;
        }
        let content = code_spans(line[hashes..].trim(), true);
        let content = strip_link_syntax(&content);
        let mut id = String::new();
        for ch in content.trim().chars() {
            if ch.is_alphanumeric() || ch == '_' || ch == '-' {
                id.push(ch.to_ascii_lowercase());
            } else if ch.is_whitespace() {
                id.push('-');
            }
        }
        let count = seen.entry(id.clone()).or_insert(0);
        if *count > 0 {
            ids.push(format!("{id}-{count}"));
        } else {
            ids.push(id);
        }
        *count += 1;
    }
    ids
}

/// `[text](target)` as `text`.
fn strip_link_syntax(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(at) = rest.find("](") {
        let Some(end) = rest[at..].find(')') else { break };
        out.push_str(&rest[..at]);
        rest = &rest[at + end + 1..];
    }
    out.push_str(rest);
    out
}
