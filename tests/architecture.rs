//! Invariants of the code's shape (ARCHITECTURE.md), checked on the sources: the science
//! modules do no I/O and know nothing of the service around them, every test file is
//! compiled, and no file grows past about 800 lines.

use std::path::{Path, PathBuf};

/// The pure modules: algorithms and their data, callable from a notebook or a benchmark
/// without a runtime, a database or a network.
const PURE: &[&str] = &[
    "cluster", "metrics", "eval", "sorting", "robot", "trajopt", "views", "semantic", "datagen",
    "work", "stereo",
];

/// What a pure module may not name: I/O, async runtimes, SQL, logging, the transports, and
/// the layers above it.
const FORBIDDEN: &[&str] = &[
    "tokio",
    "sqlx",
    "axum",
    "tonic",
    "hyper",
    "tower",
    "reqwest",
    "tracing",
    "async_trait",
    "prost",
    "futures",
    "std::fs",
    "std::net",
    "std::process",
    "std::env",
    "std::io::stdin",
    "crate::service",
    "crate::store",
    "crate::http",
    "crate::grpc",
    "crate::server",
    "crate::worker",
    "crate::cli",
    "crate::bench",
    "crate::features",
];

fn rust_files(path: &Path, out: &mut Vec<PathBuf>) {
    if path.is_dir() {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(path)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        entries.sort();
        for p in entries {
            rust_files(&p, out);
        }
    } else if path.is_file() && path.extension().is_some_and(|e| e == "rs") {
        out.push(path.to_path_buf());
    }
}

/// The code of a source file without its comments (line comments, doc comments, block
/// comments) and string literals, so that prose may mention what code may not use.
fn code_only(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while i < b.len() {
        if b[i..].starts_with(b"//") {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if b[i..].starts_with(b"/*") {
            let mut depth = 0;
            while i < b.len() {
                if b[i..].starts_with(b"/*") {
                    depth += 1;
                    i += 2;
                } else if b[i..].starts_with(b"*/") {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
        } else if b[i] == b'"' {
            i += 1;
            while i < b.len() && b[i] != b'"' {
                i += if b[i] == b'\\' { 2 } else { 1 };
            }
            i += 1;
            out.push_str("\"\"");
        } else {
            out.push(b[i] as char);
            i += 1;
        }
    }
    out
}

/// The forbidden names `code` uses, as paths (`tokio::`, `use tokio`, `tokio {`), with the
/// line of each.
fn violations(code: &str) -> Vec<(usize, &'static str)> {
    let mut found = Vec::new();
    for (line_no, line) in code.lines().enumerate() {
        for name in FORBIDDEN {
            let mut rest = line;
            while let Some(at) = rest.find(name) {
                let before = rest[..at].chars().next_back();
                let after = rest[at + name.len()..].chars().next();
                let starts_word = !before.is_some_and(|c| c.is_alphanumeric() || c == '_');
                let ends_path = matches!(
                    after,
                    Some(':') | Some(';') | Some(' ') | Some(',') | Some('}') | None
                );
                if starts_word && ends_path {
                    found.push((line_no + 1, *name));
                    break;
                }
                rest = &rest[at + name.len()..];
            }
        }
    }
    found
}

#[test]
fn the_checker_sees_what_it_must_and_ignores_prose() {
    let bad =
        "use tokio::sync::Mutex;\nfn f() { let _ = std::fs::read(\"x\"); }\nuse crate::store;";
    let names: Vec<&str> = violations(&code_only(bad))
        .into_iter()
        .map(|v| v.1)
        .collect();
    assert_eq!(names, ["tokio", "std::fs", "crate::store"]);
    let fine = "//! Called by crate::service, never tokio::spawn.\n/* std::fs */ fn f() -> &'static str { \"tokio::x\" }\nlet tokio_like = 1; let x = mytokio::y;";
    assert!(violations(&code_only(fine)).is_empty());
}

#[test]
fn pure_modules_do_no_io_and_know_nothing_of_the_service() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut report = Vec::new();
    let mut checked = 0;
    for module in PURE {
        let mut files = Vec::new();
        rust_files(&src.join(module), &mut files);
        rust_files(&src.join(format!("{module}.rs")), &mut files);
        assert!(!files.is_empty(), "module {module} not found under src/");
        for file in files {
            let text = std::fs::read_to_string(&file).unwrap();
            checked += 1;
            for (line, name) in violations(&code_only(&text)) {
                report.push(format!(
                    "{}:{line}: a pure module uses `{name}`",
                    file.strip_prefix(&src).unwrap().display()
                ));
            }
        }
    }
    assert!(checked > 20, "only {checked} files checked");
    assert!(report.is_empty(), "\n{}", report.join("\n"));
}

/// With `autotests = false` a test file that no target names is never compiled: every file
/// of `tests/` is a module of `tests/suite.rs`, or one of the targets of its own.
#[test]
fn every_test_file_is_compiled() {
    let tests = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests");
    let suite = std::fs::read_to_string(tests.join("suite.rs")).unwrap();
    let manifest =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml")).unwrap();
    let mut missing = Vec::new();
    for entry in std::fs::read_dir(&tests).unwrap() {
        let path = entry.unwrap().path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let Some(module) = name.strip_suffix(".rs") else {
            continue;
        };
        let own_target = manifest.contains(&format!("path = \"tests/{name}\""));
        let in_suite = suite.contains(&format!("#[path = \"{name}\"]\nmod {module};"));
        if !own_target && !in_suite {
            missing.push(name.to_string());
        }
    }
    assert!(
        missing.is_empty(),
        "not compiled by any test target: {missing:?}"
    );
}

/// A file that grows past about 800 lines holds more than one concern and is split along
/// them. The limit has 50 lines of slack so that a file near 800 does not fail on a comment.
#[test]
fn no_rust_file_grows_past_about_800_lines() {
    const LIMIT: usize = 850;
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    // `fuzz/fuzz_targets`, not `fuzz/`: a fuzz build keeps generated code under `fuzz/target`.
    for dir in ["src", "tests", "benches", "fuzz/fuzz_targets"] {
        rust_files(&root.join(dir), &mut files);
    }
    assert!(files.len() > 50, "only {} files found", files.len());
    let too_long: Vec<String> = files
        .iter()
        .filter_map(|path| {
            let lines = std::fs::read_to_string(path).unwrap().lines().count();
            (lines > LIMIT).then(|| format!("{} ({lines} lines)", path.display()))
        })
        .collect();
    assert!(
        too_long.is_empty(),
        "split along their concerns (over {LIMIT} lines): {too_long:?}"
    );
}
