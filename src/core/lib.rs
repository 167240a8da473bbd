//! impedance-lfd core: data, motion and impedance learning, robot model, metrics and
//! figures. Pure Rust with no game engine, so it builds and tests on its own
//! (`cargo test -p impedance-lfd-core`).

pub mod comanipulation_figure;
pub mod fsutil;
pub mod gmm;
pub mod impedance;
pub mod lasa;
pub mod limits;
pub mod matfile;
pub mod metrics;
pub mod motion;
pub mod mutation;
pub mod phase_reference;
pub mod plot;
pub mod protocol;
pub mod recording;
pub mod robot;
pub mod skill;
pub mod take_check;

#[cfg(test)]
mod architecture_tests {
    /// `src/core` must never depend on or name the game engine, so it stays buildable and
    /// testable on its own (a deny-list check, as rapier's CI keeps).
    #[test]
    fn core_never_names_the_engine() {
        let forbidden = ["be", "vy"].concat();
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let mut stack = vec![root.to_owned()];
        let mut checked = 0;
        while let Some(dir) = stack.pop() {
            for entry in std::fs::read_dir(&dir).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    stack.push(path);
                } else if path.extension().is_some_and(|e| e == "rs" || e == "toml") {
                    let text = std::fs::read_to_string(&path).unwrap().to_lowercase();
                    assert!(
                        !text.contains(&forbidden),
                        "{} names {forbidden}",
                        path.display()
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked >= 5, "only {checked} files checked");
    }

    /// The longest a function may be outside tests, lines from its `fn` to its closing
    /// brace (issue 16).
    const MAX_FUNCTION_LINES: usize = 120;

    /// Functions allowed to stay longer than [`MAX_FUNCTION_LINES`] for now, by file and
    /// name (none today). The test fails on an entry whose function is short enough, or
    /// gone, so the list only shrinks.
    const LONG_FUNCTIONS_TO_SPLIT: [(&str, &str); 0] = [];

    /// The functions of one Rust source, formatted by rustfmt, as (name, first line
    /// (1-based), lines): a function runs from its `fn` line to the first line holding
    /// only `}` at the `fn`'s indentation. Items under `#[cfg(test)]` are left out.
    fn function_lengths(text: &str) -> Vec<(String, usize, usize)> {
        let lines: Vec<&str> = text.lines().collect();
        let indent = |l: &str| l.len() - l.trim_start().len();
        let closing = |from: usize, width: usize| {
            (from..lines.len()).find(|&k| indent(lines[k]) == width && lines[k].trim() == "}")
        };
        let mut functions = Vec::new();
        let mut k = 0;
        while k < lines.len() {
            let line = lines[k];
            let width = indent(line);
            if line.trim() == "#[cfg(test)]" {
                // Skip the attributes and the item they open (a module or a function).
                let mut item = k + 1;
                while item < lines.len() && lines[item].trim_start().starts_with("#[") {
                    item += 1;
                }
                let opens = lines.get(item).is_some_and(|l| l.trim_end().ends_with('{'));
                k = if opens {
                    closing(item + 1, width).map_or(lines.len(), |end| end + 1)
                } else {
                    item + 1
                };
                continue;
            }
            let mut words = line.trim_start();
            for prefix in [
                "pub(crate) ",
                "pub(super) ",
                "pub ",
                "const ",
                "async ",
                "unsafe ",
            ] {
                words = words.strip_prefix(prefix).unwrap_or(words);
            }
            let Some(rest) = words.strip_prefix("fn ") else {
                k += 1;
                continue;
            };
            let name: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            // The signature ends at the line that opens the body (or declares without one).
            let Some(open) = (k..lines.len()).find(|&j| {
                let t = lines[j].trim_end();
                t.ends_with('{') || t.ends_with(';') || t.ends_with('}')
            }) else {
                break;
            };
            let t = lines[open].trim_end();
            if t.ends_with('{') {
                let end = closing(open + 1, width).unwrap_or(lines.len() - 1);
                functions.push((name, k + 1, end - k + 1));
            } else if t.ends_with('}') {
                functions.push((name, k + 1, open - k + 1));
            }
            k += 1;
        }
        functions
    }

    #[test]
    fn function_lengths_follow_rustfmt_layout() {
        let text = "fn short() -> u8 { 1 }\n\
                    pub(crate) fn long(\n    a: u8,\n) -> u8 {\n    let b = a;\n    b\n}\n\
                    trait T {\n    fn declared(&self);\n    fn given(&self) {\n    }\n}\n\
                    #[cfg(test)]\nmod tests {\n    fn hidden() {\n    }\n}\n\
                    #[cfg(test)]\nfn helper() {\n}\n";
        let found = function_lengths(text);
        let expected = [("short", 1, 1), ("long", 2, 6), ("given", 10, 2)];
        let expected: Vec<(String, usize, usize)> = expected
            .iter()
            .map(|(n, l, c)| (n.to_string(), *l, *c))
            .collect();
        assert_eq!(found, expected);
    }

    /// No function outside tests is longer than [`MAX_FUNCTION_LINES`] in `src/` and
    /// `benches/`, but those of [`LONG_FUNCTIONS_TO_SPLIT`]. Test files are left out: files
    /// under a `tests` directory, `tests.rs` and `*_tests.rs`, and `#[cfg(test)]` items.
    #[test]
    fn no_function_outside_tests_is_over_the_length_limit() {
        let workspace = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let mut stack = vec![workspace.join("src"), workspace.join("benches")];
        let (mut too_long, mut listed) = (Vec::new(), Vec::new());
        let mut checked = 0;
        while let Some(dir) = stack.pop() {
            for entry in std::fs::read_dir(&dir).unwrap() {
                let path = entry.unwrap().path();
                let name = path.file_name().unwrap().to_string_lossy().into_owned();
                if path.is_dir() {
                    if name != "tests" {
                        stack.push(path);
                    }
                    continue;
                }
                if !name.ends_with(".rs") || name == "tests.rs" || name.ends_with("_tests.rs") {
                    continue;
                }
                let relative = path.strip_prefix(&workspace).unwrap().to_string_lossy();
                let relative = relative.replace('\\', "/");
                let text = std::fs::read_to_string(&path).unwrap();
                for (function, line, count) in function_lengths(&text) {
                    let entry = (relative.as_str(), function.as_str());
                    if LONG_FUNCTIONS_TO_SPLIT.contains(&entry) {
                        listed.push((relative.clone(), function.clone(), count));
                    } else if count > MAX_FUNCTION_LINES {
                        too_long.push(format!("{relative}:{line} fn {function}: {count} lines"));
                    }
                }
                checked += 1;
            }
        }
        assert!(checked >= 50, "only {checked} files checked");
        assert!(
            too_long.is_empty(),
            "functions over {MAX_FUNCTION_LINES} lines outside tests (split them into named \
             steps):\n{}",
            too_long.join("\n")
        );
        for (file, function) in LONG_FUNCTIONS_TO_SPLIT {
            let lengths: Vec<usize> = listed
                .iter()
                .filter(|(f, n, _)| f == file && n == function)
                .map(|(_, _, count)| *count)
                .collect();
            assert!(
                lengths.iter().any(|&count| count > MAX_FUNCTION_LINES),
                "{file} fn {function} is no longer over {MAX_FUNCTION_LINES} lines ({lengths:?}): \
                 remove it from LONG_FUNCTIONS_TO_SPLIT"
            );
        }
    }
}
