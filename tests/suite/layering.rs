//! The library's dependency direction, read from its source: every `crate::…` path outside
//! comments and test code names a top-level module, and each module may use only the ones
//! `docs/ARCHITECTURE.md` allows it (the table below is that document's). A wrong arrow — the
//! sidecar reaching into the simulator, the router into the sidecar — fails here with the file
//! and line that drew it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// What each module may use. A module missing here may use nothing of the crate.
const ALLOWED: &[(&str, &[&str])] = &[
    ("kernels", &[]),
    ("clock", &[]),
    ("diag", &[]),
    ("policy", &[]),
    ("timeline", &[]),
    ("latency", &[]),
    ("heads", &[]),
    ("ipc", &["clock", "diag"]),
    ("logfile", &["clock", "diag", "kernels"]),
    ("attention_select", &["kernels", "timeline"]),
    ("sim", &["kernels", "logfile", "policy"]),
    ("examples", &["sim"]),
    ("inspect", &[]),
    (
        "sidecar",
        &["attention_select", "clock", "heads", "kernels", "timeline"],
    ),
    (
        "router",
        &[
            "clock", "diag", "ipc", "kernels", "latency", "policy", "timeline",
        ],
    ),
    (
        "offline",
        &["clock", "kernels", "latency", "logfile", "sidecar", "sim"],
    ),
];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("src") {
        let p = entry.expect("entry").path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// The top-level modules a line's `crate::` paths name (`crate::a::b`, `crate::{a::b, c}`).
fn named(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = line;
    while let Some(i) = rest.find("crate::") {
        rest = &rest[i + "crate::".len()..];
        if let Some(list) = rest.strip_prefix('{') {
            // Items at the list's top level: an identifier after `{` or a `,` at depth 0.
            let (mut depth, mut start) = (0usize, true);
            for (j, ch) in list.char_indices() {
                match ch {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => start = true,
                    c if start && (c.is_alphanumeric() || c == '_') => {
                        let id: String = list[j..]
                            .chars()
                            .take_while(|c| c.is_alphanumeric() || *c == '_')
                            .collect();
                        out.push(id);
                        start = false;
                    }
                    _ => {}
                }
            }
        } else {
            let id: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            out.push(id);
        }
    }
    // Items of the crate root (`crate::Named`) are not modules.
    out.retain(|m| m.chars().next().is_some_and(|c| c.is_lowercase()));
    out
}

#[test]
fn every_module_uses_only_the_modules_the_architecture_allows() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let allowed: BTreeMap<&str, BTreeSet<&str>> = ALLOWED
        .iter()
        .map(|(m, d)| (*m, d.iter().copied().collect()))
        .collect();
    let mut wrong = Vec::new();
    let mut seen = 0;
    for path in &files {
        let rel = path.strip_prefix(&src).expect("under src");
        let top = rel
            .components()
            .next()
            .and_then(|c| c.as_os_str().to_str())
            .expect("name")
            .trim_end_matches(".rs")
            .to_string();
        let name = rel.file_name().and_then(|n| n.to_str()).unwrap_or("");
        // The binary and its commands may use everything; test modules are not the library.
        if matches!(top.as_str(), "main" | "cmd" | "lib")
            || name == "tests.rs"
            || name.ends_with("_tests.rs")
        {
            continue;
        }
        let text = std::fs::read_to_string(path).expect("read");
        let code = text.split("#[cfg(test)]").next().unwrap_or("");
        for (n, line) in code.lines().enumerate() {
            if line.trim_start().starts_with("//") {
                continue;
            }
            for m in named(line) {
                seen += 1;
                if m == top {
                    continue;
                }
                let ok = allowed
                    .get(top.as_str())
                    .is_some_and(|a| a.contains(m.as_str()));
                if !ok {
                    wrong.push(format!(
                        "{}:{}: {top} → {m}: {}",
                        rel.display(),
                        n + 1,
                        line.trim()
                    ));
                }
            }
        }
    }
    assert!(
        seen > 100,
        "{seen} crate paths read: the scan is not reading the source"
    );
    assert!(
        wrong.is_empty(),
        "dependencies docs/ARCHITECTURE.md does not allow:\n{}",
        wrong.join("\n")
    );
}

#[test]
fn the_scan_reads_lists_and_paths() {
    assert_eq!(named("use crate::sim::world::Episode;"), ["sim"]);
    assert_eq!(
        named("use crate::{clock::Clock, kernels::{a, b}, diag};"),
        ["clock", "kernels", "diag"]
    );
    assert_eq!(named("let x = crate::Named::ALL;"), Vec::<String>::new());
    assert_eq!(
        named("crate::sidecar::x(crate::offline::y)"),
        ["sidecar", "offline"]
    );
}
