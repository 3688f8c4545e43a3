//! The one-way house: every module of `src/` imports only from the layers below it, no two
//! files import each other in a circle, and the crates that belong to one layer (SQL, the
//! wire, the async runtime) stay out of the others. The layer table is the one in
//! `docs/ARCHITECTURE.md`; a change that needs an upward import belongs one floor up.
//!
//! The check reads the sources: `use crate::…` paths (with their `{…}` groups), inline
//! `crate::…` paths and `super::…` paths, with comments, string literals and the `#[cfg(test)]`
//! modules at the end of a file left out (a test may reach upwards to set up its case).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Top-level modules and their floors; a module may import only from lower floors (and from
/// itself). The programs at the top may use each other.
const LAYERS: &[(&str, u8, &str)] = &[
    ("clock", 0, "the time source (a leaf)"),
    ("domain", 1, "plain checked types"),
    ("learn", 2, "learners (pure)"),
    ("envs", 2, "built-in simulators (pure)"),
    ("algo", 3, "the algorithms' rules (pure)"),
    ("artifact", 3, "a policy's stored, wire and JSON forms"),
    ("irl", 4, "reward and RL players (pure)"),
    ("store", 5, "the only SQL"),
    ("service", 6, "the core"),
    ("trainer", 7, "background fits"),
    ("webhook", 7, "the webhook expert"),
    ("proto", 8, "generated wire types"),
    ("server", 9, "gRPC and HTTP transports"),
    ("report", 10, "programs"),
    ("worker", 10, "programs"),
    ("config", 10, "programs"),
    ("ops", 10, "programs"),
    ("demo", 10, "programs"),
    ("experiment", 10, "programs"),
    ("bench", 10, "programs"),
    ("main", 10, "programs"),
];

/// The floor from which the programs may use each other.
const PROGRAMS: u8 = 10;

/// External crates and the modules allowed to name them.
const CRATE_HOMES: &[(&str, &[&str])] = &[
    ("sqlx", &["store"]),
    // The stored form of a policy version: one owner of its layout.
    ("postcard", &["artifact"]),
    // The group commit's writer thread; and the plain-SQLite baseline of `bench ingest`.
    ("rusqlite", &["store", "bench"]),
    (
        "tonic",
        &["proto", "server", "worker", "ops", "bench", "main"],
    ),
    ("prost", &["proto", "server", "worker"]),
    ("axum", &["server", "demo"]),
    ("reqwest", &["webhook", "demo", "bench", "main"]),
    (
        "tokio",
        &[
            // The store: only tokio's sync primitives (the writer thread's answers, the write
            // turn) and the wait for its thread to end.
            "store",
            "service",
            "trainer",
            "webhook",
            "server",
            "worker",
            "ops",
            "demo",
            "experiment",
            "bench",
            "main",
        ],
    ),
];

fn floor(module: &str) -> Option<u8> {
    LAYERS
        .iter()
        .find(|(name, _, _)| *name == module)
        .map(|(_, floor, _)| *floor)
}

/// A source file: its module path (`service::run`) and its code without comments, strings
/// and test modules.
struct Source {
    file: String,
    module: Vec<String>,
    code: String,
}

fn sources() -> Vec<Source> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    walk(&root, &mut files);
    files
        .into_iter()
        .map(|path| {
            let relative = path.strip_prefix(&root).expect("under src").to_path_buf();
            let text = std::fs::read_to_string(&path).expect("readable source");
            Source {
                file: relative.display().to_string(),
                module: module_path(&relative),
                code: strip(&text),
            }
        })
        .collect()
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("a readable folder") {
        let path = entry.expect("an entry").path();
        if path.is_dir() {
            walk(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// `service/run.rs` → `[service, run]`, `service/mod.rs` → `[service]`, `lib.rs` → `[]`,
/// `main.rs` → `[main]`.
fn module_path(relative: &Path) -> Vec<String> {
    let mut parts: Vec<String> = relative
        .with_extension("")
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    if matches!(parts.last().map(String::as_str), Some("mod" | "lib")) {
        parts.pop();
    }
    parts
}

/// The code before the first `#[cfg(test)]` at the start of a line, without comments and
/// string literals.
fn strip(text: &str) -> String {
    let code = match text.find("\n#[cfg(test)]") {
        Some(at) => &text[..at],
        None => text,
    };
    let bytes = code.as_bytes();
    let mut out = String::with_capacity(code.len());
    let mut i = 0;
    while i < bytes.len() {
        let rest = &code[i..];
        if rest.starts_with("//") {
            i += rest.find('\n').unwrap_or(rest.len());
        } else if rest.starts_with("/*") {
            i += rest.find("*/").map_or(rest.len(), |end| end + 2);
        } else if rest.starts_with("r#\"") {
            i += rest.find("\"#").map_or(rest.len(), |end| end + 2);
            out.push_str("\"\"");
        } else if rest.starts_with('"') {
            let mut j = 1;
            while j < rest.len() {
                match rest.as_bytes()[j] {
                    b'\\' => j += 2,
                    b'"' => break,
                    _ => j += 1,
                }
            }
            i += (j + 1).min(rest.len());
            out.push_str("\"\"");
        } else if rest.starts_with("'\"'") {
            i += 3;
        } else {
            let c = rest.chars().next().expect("not empty");
            out.push(c);
            i += c.len_utf8();
        }
    }
    out
}

/// Every path the code names from inside the crate, as absolute module paths.
fn crate_paths(source: &Source) -> Vec<Vec<String>> {
    let code = &source.code;
    let mut paths = Vec::new();
    // `use` trees: `use crate::{a::b, c::{d, e}};` and `use super::x::{y, z};`.
    for (start, _) in code.match_indices("use ") {
        let before = code[..start].chars().next_back();
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue;
        }
        let Some(end) = code[start..].find(';') else {
            continue;
        };
        let tree: String = code[start + 4..start + end]
            .chars()
            .filter(|c| !c.is_whitespace())
            .collect();
        expand(&tree, &mut Vec::new(), &mut paths);
    }
    // Inline paths: `crate::a::b` and `super::a` anywhere else.
    for head in ["crate::", "super::"] {
        for (at, _) in code.match_indices(head) {
            let before = code[..at].chars().next_back();
            if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
                continue;
            }
            let path: String = code[at..]
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':')
                .collect();
            paths.push(path.split("::").map(str::to_string).collect());
        }
    }
    paths
        .into_iter()
        .filter_map(|path| absolute(source, path))
        .collect()
}

/// Expands a `use` tree into its paths.
fn expand(tree: &str, prefix: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    let mut depth = 0;
    let mut start = 0;
    let mut items = Vec::new();
    for (i, c) in tree.char_indices() {
        match c {
            '{' => depth += 1,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                items.push(&tree[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    items.push(&tree[start..]);
    for item in items.into_iter().filter(|i| !i.is_empty()) {
        match item.find('{') {
            Some(open) => {
                let head: Vec<String> = item[..open]
                    .split("::")
                    .filter(|s| !s.is_empty())
                    .map(str::to_string)
                    .collect();
                let inner = &item[open + 1..item.len().saturating_sub(1)];
                let depth = prefix.len();
                prefix.extend(head);
                expand(inner, prefix, out);
                prefix.truncate(depth);
            }
            None => {
                let item = item.split(" as ").next().unwrap_or(item);
                let mut path = prefix.clone();
                path.extend(item.split("::").map(str::to_string));
                out.push(path);
            }
        }
    }
}

/// A path as seen from the crate root: `crate::x` → `x`, `super::x` relative to the file's
/// module, `apprentice::x` from the binary; `None` for anything outside the crate.
fn absolute(source: &Source, path: Vec<String>) -> Option<Vec<String>> {
    let first = path.first()?.as_str();
    match first {
        "crate" => Some(path[1..].to_vec()),
        "apprentice" if source.module == ["main"] => Some(path[1..].to_vec()),
        "super" => {
            // A `mod.rs` or `lib.rs` is its folder's module; `super` is the folder above.
            let mut base = source.module.clone();
            let mut rest = &path[..];
            while rest.first().is_some_and(|p| p == "super") {
                base.pop()?;
                rest = &rest[1..];
            }
            base.extend(rest.iter().cloned());
            Some(base)
        }
        _ => None,
    }
}

/// The file a module path lives in: the longest prefix that is a source file.
fn resolve<'a>(files: &'a BTreeMap<Vec<String>, String>, path: &[String]) -> Option<&'a String> {
    (1..=path.len())
        .rev()
        .find_map(|k| files.get(&path[..k].to_vec()))
}

#[test]
fn every_module_imports_only_from_the_layers_below_it() {
    let mut violations = Vec::new();
    for source in sources() {
        let Some(home) = source.module.first() else {
            continue; // lib.rs declares the modules and holds `proto`.
        };
        let home_floor = floor(home)
            .unwrap_or_else(|| panic!("src/{} is in no layer of the table", source.file));
        for path in crate_paths(&source) {
            let Some(target) = path.first() else { continue };
            if target == home {
                continue;
            }
            let Some(target_floor) = floor(target) else {
                continue; // a macro or item of the crate root
            };
            let allowed =
                target_floor < home_floor || (home_floor == PROGRAMS && target_floor == PROGRAMS);
            if !allowed {
                violations.push(format!(
                    "src/{} ({home}, floor {home_floor}) uses {} ({target}, floor {target_floor})",
                    source.file,
                    path.join("::")
                ));
            }
        }
    }
    violations.sort();
    violations.dedup();
    assert!(
        violations.is_empty(),
        "imports that point up the layer table:\n{}",
        violations.join("\n")
    );
}

#[test]
fn no_two_files_import_each_other_in_a_circle() {
    let sources = sources();
    let files: BTreeMap<Vec<String>, String> = sources
        .iter()
        .map(|s| (s.module.clone(), s.file.clone()))
        .collect();
    // Edges between files; a file naming its own folder's `mod.rs` (its parent) is not an
    // edge: a folder's face declares its children and may hold what they share.
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for source in &sources {
        for path in crate_paths(source) {
            let Some(target) = resolve(&files, &path) else {
                continue;
            };
            let target_module: Vec<String> = files
                .iter()
                .find(|(_, f)| *f == target)
                .map(|(m, _)| m.clone())
                .expect("a known file");
            let is_ancestor = source.module.starts_with(&target_module);
            if *target != source.file && !is_ancestor {
                edges
                    .entry(source.file.clone())
                    .or_default()
                    .insert(target.clone());
            }
        }
    }
    let circles = circles(&edges);
    assert!(
        circles.is_empty(),
        "files that import each other in a circle:\n{}",
        circles
            .iter()
            .map(|c| c.join(" -> "))
            .collect::<Vec<_>>()
            .join("\n")
    );
}

/// The strongly connected components of more than one file (Tarjan's algorithm).
fn circles(edges: &BTreeMap<String, BTreeSet<String>>) -> Vec<Vec<String>> {
    struct State<'a> {
        edges: &'a BTreeMap<String, BTreeSet<String>>,
        index: BTreeMap<&'a str, usize>,
        low: BTreeMap<&'a str, usize>,
        stack: Vec<&'a str>,
        on_stack: BTreeSet<&'a str>,
        next: usize,
        found: Vec<Vec<String>>,
    }
    fn visit<'a>(state: &mut State<'a>, v: &'a str) {
        state.index.insert(v, state.next);
        state.low.insert(v, state.next);
        state.next += 1;
        state.stack.push(v);
        state.on_stack.insert(v);
        if let Some(targets) = state.edges.get(v) {
            for w in targets {
                let w = w.as_str();
                if !state.index.contains_key(w) {
                    visit(state, w);
                    let low = state.low[v].min(state.low[w]);
                    state.low.insert(v, low);
                } else if state.on_stack.contains(w) {
                    let low = state.low[v].min(state.index[w]);
                    state.low.insert(v, low);
                }
            }
        }
        if state.low[v] == state.index[v] {
            let mut component = Vec::new();
            while let Some(w) = state.stack.pop() {
                state.on_stack.remove(w);
                component.push(w.to_string());
                if w == v {
                    break;
                }
            }
            if component.len() > 1 {
                component.sort();
                state.found.push(component);
            }
        }
    }
    let mut state = State {
        edges,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on_stack: BTreeSet::new(),
        next: 0,
        found: Vec::new(),
    };
    for v in edges.keys() {
        if !state.index.contains_key(v.as_str()) {
            visit(&mut state, v);
        }
    }
    state.found
}

#[test]
fn sql_the_wire_and_the_runtime_stay_on_their_floors() {
    let mut violations = Vec::new();
    for source in sources() {
        let Some(home) = source.module.first() else {
            continue;
        };
        for (name, homes) in CRATE_HOMES {
            let named = source
                .code
                .match_indices(&format!("{name}::"))
                .any(|(at, _)| {
                    !source.code[..at]
                        .chars()
                        .next_back()
                        .is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':')
                });
            if named && !homes.contains(&home.as_str()) {
                violations.push(format!("src/{} ({home}) uses {name}", source.file));
            }
        }
    }
    assert!(
        violations.is_empty(),
        "crates used outside their floors:\n{}",
        violations.join("\n")
    );
}

#[test]
fn the_check_sees_imports_and_ignores_comments_and_tests() {
    // The reader the other checks rely on: `use` groups, inline and `super` paths count;
    // comments, strings and test modules do not.
    let source = Source {
        file: "service/run.rs".into(),
        module: vec!["service".into(), "run".into()],
        code: strip(
            "use crate::{domain::{Run, RunSpec}, learn::model::Policy};\n\
             use super::queue::Lease;\n\
             // use crate::server::grpc;\n\
             /* crate::trainer::fit */\n\
             fn f() { let s = \"crate::webhook::x\"; crate::clock::now_ms(); }\n\
             #[cfg(test)]\n\
             mod tests { use crate::server::Grpc; }\n",
        ),
    };
    let paths: BTreeSet<String> = crate_paths(&source).iter().map(|p| p.join("::")).collect();
    for expected in [
        "domain::Run",
        "domain::RunSpec",
        "learn::model::Policy",
        "service::queue::Lease",
        "clock::now_ms",
    ] {
        assert!(
            paths.contains(expected),
            "{expected} missing from {paths:?}"
        );
    }
    assert!(
        paths.iter().all(|p| !p.starts_with("server")
            && !p.starts_with("trainer")
            && !p.starts_with("webhook")),
        "{paths:?}"
    );
    let mut edges = BTreeMap::new();
    edges.insert("a.rs".to_string(), BTreeSet::from(["b.rs".to_string()]));
    edges.insert("b.rs".to_string(), BTreeSet::from(["a.rs".to_string()]));
    edges.insert("c.rs".to_string(), BTreeSet::from(["a.rs".to_string()]));
    assert_eq!(
        circles(&edges),
        vec![vec!["a.rs".to_string(), "b.rs".to_string()]]
    );
}
