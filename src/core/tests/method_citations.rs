//! Every `docs/method.md#section` cited in the repository names a heading of that page,
//! and nothing cites the method notes that were kept outside the repository, so a renamed
//! section or a stale citation fails here instead of sending a reader nowhere.

use std::path::{Path, PathBuf};

/// The repository root (this crate lives in `src/core`).
fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The anchors of the page's `## ` headings, as GitHub derives them: lower case, spaces to
/// hyphens, punctuation other than hyphens dropped.
fn section_anchors(page: &str) -> Vec<String> {
    page.lines()
        .filter_map(|line| line.strip_prefix("## "))
        .map(|title| {
            title
                .to_lowercase()
                .chars()
                .filter_map(|c| match c {
                    ' ' => Some('-'),
                    c if c.is_alphanumeric() || c == '-' || c == '_' => Some(c),
                    _ => None,
                })
                .collect()
        })
        .collect()
}

/// The text files that may cite the page: sources, scripts and docs.
fn citing_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()))
        .map(|entry| entry.expect("a directory entry").path())
        .collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            citing_files(&path, out);
        } else if matches!(
            path.extension().and_then(|e| e.to_str()),
            Some("rs" | "md" | "py" | "sh" | "urdf" | "toml")
        ) {
            out.push(path);
        }
    }
}

#[test]
fn every_method_citation_names_a_section_of_docs_method_md() {
    let root = repo();
    let page = std::fs::read_to_string(root.join("docs/method.md")).expect("docs/method.md");
    let anchors = section_anchors(&page);
    let mut files = vec![root.join("README.md")];
    for dir in [
        "src",
        "tests",
        "benches",
        "scripts",
        "docs",
        "assets/robots",
    ] {
        citing_files(&root.join(dir), &mut files);
    }
    let outside = ["METHOD.md", "FACTS.md"];
    let citation = "docs/method.md#";
    let mut problems = Vec::new();
    let mut cited = 0;
    for file in &files {
        let Ok(text) = std::fs::read_to_string(file) else {
            continue;
        };
        let name = file
            .strip_prefix(&root)
            .unwrap_or(file)
            .display()
            .to_string();
        if name == "src/core/tests/method_citations.rs" {
            continue;
        }
        for (number, line) in text.lines().enumerate() {
            for old in outside {
                if line.contains(old) {
                    problems.push(format!("{name}:{}: cites {old}", number + 1));
                }
            }
            for (at, _) in line.match_indices(citation) {
                let anchor: String = line[at + citation.len()..]
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '-' || *c == '_')
                    .collect();
                if anchor == "section-name" && name == "docs/method.md" {
                    continue; // the page's own description of the citation form
                }
                cited += 1;
                if !anchors.contains(&anchor) {
                    problems.push(format!("{name}:{}: no section #{anchor}", number + 1));
                }
            }
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
    assert!(
        cited > 10,
        "only {cited} citations found: is the search looking in the right place?"
    );
}
