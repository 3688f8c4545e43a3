//! The one-way house: every module of `src/` imports only from the layers below it, no two
//! files import each other in a circle, and the crates that belong to one layer (SQL, the
//! wire, the async runtime) stay out of the others, as the numeric and data crates stay out of
//! the floors below theirs. The layer table is the one in `docs/ARCHITECTURE.md`; a change that
//! needs an upward import belongs one floor up.
//!
//! The check reads the sources: `use` trees (with their `{…}` groups) and inline paths that
//! start at `crate::`, `super::`, `self::` or a child module the file declares (`mod x;`),
//! followed through the re-exports (`pub use`) to the file that holds the item. Comments,
//! string and character literals and the `#[cfg(test)]` modules (a `mod tests;` declaration
//! or a `mod tests { … }` block, matched by its braces) are left out: a test may reach upwards
//! to set up its case. Everything else in a file, after its test module too, is checked.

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
    ("export", 3, "what leaves in the field's formats"),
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
    // LeRobotDataset's parquet files: one owner of the format.
    ("parquet", &["export"]),
    ("arrow_array", &["export"]),
    ("arrow_schema", &["export"]),
    // The group commit's writer thread; and the plain-SQLite baseline of `bench ingest`.
    ("rusqlite", &["store", "bench"]),
    (
        "tonic",
        &["proto", "server", "worker", "ops", "bench", "main"],
    ),
    // The wire; and the ONNX file format, whose messages `export::onnx` writes.
    ("prost", &["proto", "server", "worker", "export"]),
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

/// External crates that belong to a floor, and may be named from that floor upwards only (as
/// a module of the crate may be imported), per the "may use" column of `docs/ARCHITECTURE.md`:
/// the domain's plain types are serde's and name URLs; the numbers (nalgebra) and the random
/// draws (rand and its seeded ChaCha generator and distributions) start with the learners and
/// the simulators. Every module above may use them (the store keeps matrices, the trainer and
/// the programs draw seeds), the time source and the domain may not.
const CRATE_FLOORS: &[(&str, u8)] = &[
    ("serde", 1),
    ("url", 1),
    ("nalgebra", 2),
    ("rand", 2),
    ("rand_chacha", 2),
    ("rand_distr", 2),
];

fn floor(module: &str) -> Option<u8> {
    LAYERS
        .iter()
        .find(|(name, _, _)| *name == module)
        .map(|(_, floor, _)| *floor)
}

/// A source file: its module path (`service::run`), its code without comments, literals and
/// test modules, and the child modules it declares.
struct Source {
    file: String,
    module: Vec<String>,
    code: String,
    children: BTreeSet<String>,
    /// The test modules it declares as files of their own (`#[cfg(test)] mod tests;`).
    test_children: BTreeSet<String>,
}

impl Source {
    fn new(file: &str, text: &str) -> Source {
        let (code, test_children) = without_test_modules(&without_comments_and_literals(text));
        Source {
            file: file.to_string(),
            module: module_path(Path::new(file)),
            children: declared_children(&code),
            code,
            test_children,
        }
    }
}

fn sources() -> Vec<Source> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    walk(&root, &mut files);
    let all: Vec<Source> = files
        .into_iter()
        .map(|path| {
            let relative = path.strip_prefix(&root).expect("under src").to_path_buf();
            let text = std::fs::read_to_string(&path).expect("readable source");
            Source::new(&relative.display().to_string(), &text)
        })
        .collect();
    // A test module in a file of its own (`learn/cnn/tests.rs`) is left out like a block.
    let tests: BTreeSet<Vec<String>> = all
        .iter()
        .flat_map(|s| {
            s.test_children
                .iter()
                .map(|child| [s.module.clone(), vec![child.clone()]].concat())
        })
        .collect();
    all.into_iter()
        .filter(|s| !tests.contains(&s.module))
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

fn is_ident(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

/// Whether `code[at..]` starts a word (the character before is not part of an identifier).
fn starts_word(code: &str, at: usize) -> bool {
    !code[..at].chars().next_back().is_some_and(is_ident)
}

/// `text` with comments removed and every string literal (raw and byte ones too) replaced by
/// `""` and every character literal by `' '`, so that neither a path nor a brace inside one is
/// read as code. Lifetimes and labels (`'a`) stay.
fn without_comments_and_literals(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while i < text.len() {
        let rest = &text[i..];
        if rest.starts_with("//") {
            i += rest.find('\n').unwrap_or(rest.len());
        } else if rest.starts_with("/*") {
            i += rest.find("*/").map_or(rest.len(), |end| end + 2);
        } else if let Some(len) = raw_string(text, i) {
            i += len;
            out.push_str("\"\"");
        } else if rest.starts_with('"') {
            let bytes = rest.as_bytes();
            let mut j = 1;
            while j < bytes.len() {
                match bytes[j] {
                    b'\\' => j += 2,
                    b'"' => break,
                    _ => j += 1,
                }
            }
            i += (j + 1).min(rest.len());
            out.push_str("\"\"");
        } else if let Some(len) = char_literal(rest) {
            i += len;
            out.push_str("' '");
        } else {
            let c = rest.chars().next().expect("not empty");
            out.push(c);
            i += c.len_utf8();
        }
    }
    out
}

/// The length of the raw string literal (`r"…"`, `r#"…"#`, `br"…"`) starting at `text[at..]`.
fn raw_string(text: &str, at: usize) -> Option<usize> {
    if !starts_word(text, at) {
        return None;
    }
    let rest = &text[at..];
    let after_b = rest.strip_prefix('b').unwrap_or(rest);
    let after_r = after_b.strip_prefix('r')?;
    let hashes = after_r.len() - after_r.trim_start_matches('#').len();
    let body = after_r[hashes..].strip_prefix('"')?;
    let close = format!("\"{}", "#".repeat(hashes));
    let end = body
        .find(&close)
        .map_or(body.len(), |end| end + close.len());
    Some(rest.len() - body.len() + end)
}

/// The length of the character literal (`'x'`, `'\n'`, `'\u{7f}'`) at the start of `rest`;
/// `None` for a lifetime or a label.
fn char_literal(rest: &str) -> Option<usize> {
    let inner = rest.strip_prefix('\'')?;
    if let Some(escaped) = inner.strip_prefix('\\') {
        let close = escaped.char_indices().skip(1).find(|&(_, c)| c == '\'')?.0;
        return (close <= 10).then_some(1 + 1 + close + 1);
    }
    let c = inner.chars().next()?;
    inner[c.len_utf8()..]
        .starts_with('\'')
        .then_some(1 + c.len_utf8() + 1)
}

/// `code` without its `#[cfg(test)]` modules: a `mod x;` declaration (its file is left out
/// by [`sources`], and its name returned) or a `mod x { … }` block, up to its matching brace.
/// Other `#[cfg(test)]` items stay.
fn without_test_modules(code: &str) -> (String, BTreeSet<String>) {
    const MARK: &str = "#[cfg(test)]";
    let mut out = String::with_capacity(code.len());
    let mut declared = BTreeSet::new();
    let mut from = 0;
    while let Some(found) = code[from..].find(MARK) {
        let at = from + found;
        match test_module_end(code, at + MARK.len()) {
            Some((end, file)) => {
                out.push_str(&code[from..at]);
                declared.extend(file);
                from = end;
            }
            None => {
                out.push_str(&code[from..at + MARK.len()]);
                from = at + MARK.len();
            }
        }
    }
    out.push_str(&code[from..]);
    (out, declared)
}

/// Where the module item that starts at `code[at..]` (after its `#[cfg(test)]`) ends: past
/// its `;` (with the module's name: its file is a test module) or its closing brace. `None`
/// when the item is not a module.
fn test_module_end(code: &str, mut at: usize) -> Option<(usize, Option<String>)> {
    let skip_space = |at: usize| at + (code[at..].len() - code[at..].trim_start().len());
    at = skip_space(at);
    // More attributes, then a visibility.
    while code[at..].starts_with("#[") {
        at += matching(&code[at + 1..], '[', ']')? + 1;
        at = skip_space(at);
    }
    if let Some(rest) = code[at..].strip_prefix("pub") {
        at += 3;
        if rest.trim_start().starts_with('(') {
            at = skip_space(at);
            at += matching(&code[at..], '(', ')')?;
        }
        at = skip_space(at);
    }
    let rest = code[at..].strip_prefix("mod")?;
    let name = rest.trim_start();
    if name.len() == rest.len() {
        return None; // `module`, not `mod x`
    }
    let name_len = name.find(|c: char| !is_ident(c)).unwrap_or(name.len());
    at = skip_space(code.len() - name.len() + name_len);
    match code[at..].chars().next()? {
        ';' => Some((at + 1, Some(name[..name_len].to_string()))),
        '{' => Some((at + matching(&code[at..], '{', '}')?, None)),
        _ => None,
    }
}

/// The length of `text` up to and including the `close` that matches its first `open`.
fn matching(text: &str, open: char, close: char) -> Option<usize> {
    let mut depth = 0usize;
    for (i, c) in text.char_indices() {
        if c == open {
            depth += 1;
        } else if c == close {
            depth = depth.checked_sub(1)?;
            if depth == 0 {
                return Some(i + c.len_utf8());
            }
        }
    }
    None
}

/// The child modules a file declares as files of their own (`mod x;`, `pub mod x;`).
fn declared_children(code: &str) -> BTreeSet<String> {
    let mut children = BTreeSet::new();
    for (at, _) in code.match_indices("mod ") {
        if !starts_word(code, at) {
            continue;
        }
        let rest = code[at + 4..].trim_start();
        let name_len = rest.find(|c: char| !is_ident(c)).unwrap_or(rest.len());
        if name_len > 0 && rest[name_len..].trim_start().starts_with(';') {
            children.insert(rest[..name_len].to_string());
        }
    }
    children
}

/// A path the code names inside the crate, as an absolute module path; for a re-export
/// (`pub use a::B as C;`), the name it binds in the file's module.
struct Named {
    path: Vec<String>,
    reexport: Option<String>,
}

/// Every path the code names from inside the crate, as absolute module paths (re-exports
/// included: re-exporting an item is using it).
fn crate_paths(source: &Source) -> Vec<Vec<String>> {
    named_paths(source).into_iter().map(|n| n.path).collect()
}

/// Every path the code names from inside the crate: in `use` trees (`use crate::{a::b,
/// c::{d, e}};`, `use super::x::{y, z};`, `pub use child::Item;`) and inline (`crate::a::b`,
/// `super::a`, `self::a`, `child::f` anywhere else).
fn named_paths(source: &Source) -> Vec<Named> {
    let code = &source.code;
    let mut named = Vec::new();
    let mut statements = Vec::new();
    for (start, _) in code.match_indices("use") {
        let after = code[start + 3..].chars().next();
        if !starts_word(code, start) || !after.is_some_and(char::is_whitespace) {
            continue;
        }
        let Some(end) = code[start..].find(';').map(|end| start + end) else {
            continue;
        };
        statements.push(start..end);
        let public = is_public(&code[..start]);
        // Whitespace goes, but for the spaces around `as`.
        let tree = code[start + 3..end]
            .split_whitespace()
            .map(|token| if token == "as" { " as " } else { token })
            .collect::<String>();
        let mut trees = Vec::new();
        expand(&tree, &mut Vec::new(), &mut trees);
        for (path, bound) in trees {
            if let Some(path) = absolute(source, path) {
                named.push(Named {
                    path,
                    reexport: public.then_some(bound).filter(|b| b.as_str() != "*"),
                });
            }
        }
    }
    let heads = ["crate", "super", "self"]
        .into_iter()
        .map(str::to_string)
        .chain(source.children.iter().cloned());
    for head in heads {
        for (at, _) in code.match_indices(&format!("{head}::")) {
            let before = code[..at].chars().next_back();
            if before.is_some_and(|c| is_ident(c) || c == ':')
                || statements.iter().any(|s| s.contains(&at))
            {
                continue;
            }
            let path: String = code[at..]
                .chars()
                .take_while(|c| is_ident(*c) || *c == ':')
                .collect();
            let path = path
                .split("::")
                .filter(|s| !s.is_empty())
                .map(str::to_string);
            if let Some(path) = absolute(source, path.collect()) {
                named.push(Named {
                    path,
                    reexport: None,
                });
            }
        }
    }
    named
}

/// Whether the code before a `use` ends with a visibility (`pub`, `pub(crate)`, …).
fn is_public(before: &str) -> bool {
    let before = before.trim_end();
    let before = match before.strip_suffix(')') {
        Some(inner) => match inner.rfind('(') {
            Some(open) => inner[..open].trim_end(),
            None => return false,
        },
        None => before,
    };
    before.ends_with("pub") && starts_word(before, before.len() - 3)
}

/// Expands a `use` tree into its paths, each with the name it binds (`a::B as C` binds `C`,
/// `a::{self}` binds `a`).
fn expand(tree: &str, prefix: &mut Vec<String>, out: &mut Vec<(Vec<String>, String)>) {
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
                let (item, alias) = match item.split_once(" as ") {
                    Some((item, alias)) => (item, Some(alias)),
                    None => (item, None),
                };
                let mut path = prefix.clone();
                path.extend(item.split("::").map(str::to_string));
                if path.len() > 1 && path.last().is_some_and(|p| p == "self") {
                    path.pop();
                }
                let bound = alias
                    .map(str::to_string)
                    .or_else(|| path.last().cloned())
                    .unwrap_or_default();
                out.push((path, bound));
            }
        }
    }
}

/// A path as seen from the crate root: `crate::x` → `x`, `super::x` and `self::x` relative to
/// the file's module, `child::x` for a child the file declares, `apprentice::x` from the
/// binary; `None` for anything outside the crate.
fn absolute(source: &Source, path: Vec<String>) -> Option<Vec<String>> {
    let first = path.first()?.clone();
    match first.as_str() {
        "crate" => Some(path[1..].to_vec()),
        "apprentice" if source.module == ["main"] => Some(path[1..].to_vec()),
        "self" => Some([source.module.clone(), path[1..].to_vec()].concat()),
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
        child if source.children.contains(child) => Some([source.module.clone(), path].concat()),
        _ => None,
    }
}

/// The files of the crate by module path, and what each re-export stands for.
struct Files {
    files: BTreeMap<Vec<String>, String>,
    /// `[store, Store]` → `[store, mod_or_child, Store]`: the path a `pub use` binds, and the
    /// path it names.
    reexports: BTreeMap<Vec<String>, Vec<String>>,
}

impl Files {
    fn new(sources: &[Source]) -> Files {
        let files = sources
            .iter()
            .map(|s| (s.module.clone(), s.file.clone()))
            .collect();
        let mut reexports = BTreeMap::new();
        for source in sources {
            for named in named_paths(source) {
                if let Some(bound) = named.reexport {
                    let mut at = source.module.clone();
                    at.push(bound);
                    reexports.insert(at, named.path);
                }
            }
        }
        Files { files, reexports }
    }

    /// The file that holds what `path` names: through the re-exports, then the longest prefix
    /// that is a source file.
    fn resolve(&self, path: &[String]) -> Option<&String> {
        let mut path = path.to_vec();
        // Re-exports of re-exports are followed a few times; a circle of them stops.
        for _ in 0..16 {
            let hit = (1..=path.len()).rev().find(|&k| {
                self.files.contains_key(&path[..k - 1]) && self.reexports.contains_key(&path[..k])
            });
            let Some(k) = hit else { break };
            let mut next = self.reexports[&path[..k]].clone();
            next.extend_from_slice(&path[k..]);
            if next == path {
                break;
            }
            path = next;
        }
        (1..=path.len())
            .rev()
            .find_map(|k| self.files.get(&path[..k]))
    }
}

/// Imports that point up the layer table (or to a module the table lacks, which panics).
fn floor_violations(sources: &[Source]) -> Vec<String> {
    let mut violations = Vec::new();
    for source in sources {
        let Some(home) = source.module.first() else {
            continue; // lib.rs declares the modules and holds `proto`.
        };
        let home_floor = floor(home)
            .unwrap_or_else(|| panic!("src/{} is in no layer of the table", source.file));
        for path in crate_paths(source) {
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
    violations
}

/// The edges between files: a file names an item another file holds. A child naming what its
/// own folder's face (an ancestor `mod.rs`, or `x.rs` for the folder `x/`) defines is an edge
/// like any other, so a face that declares children, holds what they share and uses one of
/// them makes a circle: what the children share belongs in a sibling file of theirs, which the
/// face re-exports. An item a face re-exports from a sibling is that sibling's: the edge goes
/// there.
fn file_edges(sources: &[Source]) -> BTreeMap<String, BTreeSet<String>> {
    let files = Files::new(sources);
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for source in sources {
        // A re-export declares (the face presents its child); what names it is the edge.
        for named in named_paths(source)
            .into_iter()
            .filter(|n| n.reexport.is_none())
        {
            let Some(target) = files.resolve(&named.path) else {
                continue;
            };
            if *target != source.file {
                edges
                    .entry(source.file.clone())
                    .or_default()
                    .insert(target.clone());
            }
        }
    }
    edges
}

/// Whether `code` names the crate `name` (`name::…`, not `other_name::…` or `a::name::…`).
fn names_crate(code: &str, name: &str) -> bool {
    code.match_indices(&format!("{name}::")).any(|(at, _)| {
        !code[..at]
            .chars()
            .next_back()
            .is_some_and(|c| is_ident(c) || c == ':')
    })
}

/// Files that name a crate outside its floors: a crate of a few modules (CRATE_HOMES) in
/// another, a crate of a floor (CRATE_FLOORS) below it.
fn crate_violations(sources: &[Source]) -> Vec<String> {
    let mut violations = Vec::new();
    for source in sources {
        let Some(home) = source.module.first() else {
            continue;
        };
        let home_floor = floor(home)
            .unwrap_or_else(|| panic!("src/{} is in no layer of the table", source.file));
        for (name, homes) in CRATE_HOMES {
            if names_crate(&source.code, name) && !homes.contains(&home.as_str()) {
                violations.push(format!("src/{} ({home}) uses {name}", source.file));
            }
        }
        for (name, crate_floor) in CRATE_FLOORS {
            if names_crate(&source.code, name) && home_floor < *crate_floor {
                violations.push(format!(
                    "src/{} ({home}, floor {home_floor}) uses {name} (floor {crate_floor} and up)",
                    source.file
                ));
            }
        }
    }
    violations
}

#[test]
fn every_module_imports_only_from_the_layers_below_it() {
    let violations = floor_violations(&sources());
    assert!(
        violations.is_empty(),
        "imports that point up the layer table:\n{}",
        violations.join("\n")
    );
}

#[test]
fn no_two_files_import_each_other_in_a_circle() {
    let circles = circles(&file_edges(&sources()));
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
    let violations = crate_violations(&sources());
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
    let source = Source::new(
        "service/run.rs",
        "use crate::{domain::{Run, RunSpec}, learn::model::Policy};\n\
         use super::queue::Lease;\n\
         use self::inner::Detail as Renamed;\n\
         // use crate::server::grpc;\n\
         /* crate::trainer::fit */\n\
         fn f() { let s = \"crate::webhook::x\"; let r = r#\"crate::server::y\"#; crate::clock::now_ms(); }\n\
         #[cfg(test)]\n\
         mod tests { use crate::server::Grpc; }\n",
    );
    let paths: BTreeSet<String> = crate_paths(&source).iter().map(|p| p.join("::")).collect();
    for expected in [
        "domain::Run",
        "domain::RunSpec",
        "learn::model::Policy",
        "service::queue::Lease",
        "service::run::inner::Detail",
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

/// The modules that may name the store: the core's components, which own its tables; the
/// core's composition (`service/mod.rs`), which opens it and names its settings; and the
/// benchmarks, which measure the store itself beside plain SQLite.
const STORE_DOORS: &[&str] = &[
    "service",
    "service::runs",
    "service::ingest",
    "service::aggregate",
    "service::labeling",
    "service::policies",
    "service::evaluations",
    "service::rewards",
    "service::live",
    "bench",
];

/// Whether `module` (`service::ingest::sessions`) is one of `doors` or inside one of them
/// other than the bare `service` (which admits only its own `mod.rs`).
fn opens_a_door(module: &[String], doors: &[&str]) -> bool {
    let path = module.join("::");
    doors
        .iter()
        .any(|door| path == *door || (*door != "service" && path.starts_with(&format!("{door}::"))))
}

/// Every use of `crate::store` from a module outside `doors`.
fn store_reached_outside(sources: &[Source], doors: &[&str]) -> Vec<String> {
    let mut violations: Vec<String> = sources
        .iter()
        .filter(|source| source.module.first().is_some_and(|home| home != "store"))
        .filter(|source| !opens_a_door(&source.module, doors))
        .flat_map(|source| {
            crate_paths(source)
                .into_iter()
                .filter(|path| path.first().is_some_and(|target| target == "store"))
                .map(|path| format!("src/{} uses {}", source.file, path.join("::")))
        })
        .collect();
    violations.sort();
    violations.dedup();
    violations
}

#[test]
fn the_store_is_reached_only_through_the_components_that_own_its_tables() {
    let sources = sources();
    let violations = store_reached_outside(&sources, STORE_DOORS);
    assert!(
        violations.is_empty(),
        "the store reached around the core's components:\n{}",
        violations.join("\n")
    );
    // The rule can fail: a transport or a trainer file naming the store is caught, and a
    // component's child file is not.
    let planted = [
        Source::new("trainer/fit.rs", "use crate::store::NewVersion;\n"),
        Source::new("server/http.rs", "fn f(s: &crate::store::Store) {}\n"),
        Source::new("service/run.rs", "use crate::store::IterationStats;\n"),
        Source::new(
            "service/ingest/sessions.rs",
            "use crate::store::SessionRow;\n",
        ),
    ];
    assert_eq!(
        store_reached_outside(&planted, STORE_DOORS),
        vec![
            "src/server/http.rs uses store::Store".to_string(),
            "src/service/run.rs uses store::IterationStats".to_string(),
            "src/trainer/fit.rs uses store::NewVersion".to_string(),
        ]
    );
}

#[test]
fn only_the_test_module_is_left_out_and_the_rest_of_the_file_is_read() {
    let paths = |file: &str, text: &str| -> BTreeSet<String> {
        crate_paths(&Source::new(file, text))
            .iter()
            .map(|p| p.join("::"))
            .collect()
    };
    // A declared test module (its file is left out), then more code: read.
    let declared = Source::new(
        "learn/cnn/mod.rs",
        "mod config;\n#[cfg(test)]\nmod tests;\n\nuse crate::server::Grpc;\nfn f() { config::im2col(); }\n",
    );
    assert_eq!(
        declared.test_children,
        BTreeSet::from(["tests".to_string()])
    );
    assert_eq!(declared.children, BTreeSet::from(["config".to_string()]));
    let seen: BTreeSet<String> = crate_paths(&declared)
        .iter()
        .map(|p| p.join("::"))
        .collect();
    assert!(seen.contains("server::Grpc"), "{seen:?}");
    assert!(seen.contains("learn::cnn::config::im2col"), "{seen:?}");
    assert!(
        !floor_violations(&[declared]).is_empty(),
        "learn naming the server after its test module is reported"
    );
    // A test module block, matched by its braces (a brace in a literal does not count), then
    // more code: the block is left out, the code after it read.
    let block = paths(
        "learn/cnn/mod.rs",
        "#[cfg(test)]\n#[allow(unused)]\npub(crate) mod tests {\n    fn f() { let c = '}'; let s = \"}}\"; if true { } }\n    use crate::server::A;\n}\nfn g() { crate::trainer::fit(); }\n",
    );
    assert!(block.contains("trainer::fit"), "{block:?}");
    assert!(!block.iter().any(|p| p.starts_with("server")), "{block:?}");
    // Another item under `#[cfg(test)]` is no test module: read.
    let helper = paths(
        "learn/cnn/mod.rs",
        "#[cfg(test)]\npub fn helper() { crate::server::x(); }\n",
    );
    assert!(helper.contains("server::x"), "{helper:?}");
}

#[test]
fn each_rule_reports_a_violation() {
    // Floors: the domain naming the core.
    let up = floor_violations(&[Source::new("domain/run.rs", "use crate::service::Service;")]);
    assert_eq!(up.len(), 1, "{up:?}");
    assert!(up[0].contains("src/domain/run.rs"), "{up:?}");
    // Crates: SQL outside the store, and floor crates below their floor; allowed ones pass.
    let crates = crate_violations(&[
        Source::new("server/http.rs", "fn f() { sqlx::query(\"\"); }"),
        Source::new("domain/space.rs", "use nalgebra::DMatrix;"),
        Source::new("domain/beta.rs", "use rand::Rng;"),
        Source::new("clock.rs", "#[derive(serde::Serialize)] struct T;"),
        Source::new(
            "learn/ridge.rs",
            "use nalgebra::DMatrix; use rand_chacha::ChaCha8Rng;",
        ),
        Source::new(
            "store/runs.rs",
            "use nalgebra::DMatrix; use serde::Serialize;",
        ),
        Source::new("domain/run.rs", "use serde::Deserialize; use url::Url;"),
    ]);
    assert_eq!(
        crates,
        [
            "src/server/http.rs (server) uses sqlx",
            "src/domain/space.rs (domain, floor 1) uses nalgebra (floor 2 and up)",
            "src/domain/beta.rs (domain, floor 1) uses rand (floor 2 and up)",
            "src/clock.rs (clock, floor 0) uses serde (floor 1 and up)",
        ],
        "{crates:#?}"
    );
}

#[test]
fn circles_through_a_folder_face_are_found() {
    // The face re-exports its children's items; each child names the other's through it
    // (`super::Renamed` is b's, `super::Thing` a's): a circle, which reading both as uses of
    // the face would hide.
    let sources = [
        Source::new(
            "store/mod.rs",
            "mod a;\nmod b;\npub use a::Thing;\npub use b::{Other as Renamed};\nfn g() { a::helper(); }\n",
        ),
        Source::new("store/a.rs", "use super::Renamed;\npub struct Thing;\n"),
        Source::new(
            "store/b.rs",
            "pub struct Other;\nfn f() { super::Thing::new(); }\n",
        ),
    ];
    let edges = file_edges(&sources);
    assert_eq!(
        edges.get("store/mod.rs"),
        Some(&BTreeSet::from(["store/a.rs".to_string()])),
        "the face names its child a relative to itself (its re-exports are no edges): {edges:?}"
    );
    assert_eq!(
        edges.get("store/a.rs"),
        Some(&BTreeSet::from(["store/b.rs".to_string()])),
        "a re-exported item is its own file's: {edges:?}"
    );
    assert_eq!(
        circles(&edges),
        vec![vec!["store/a.rs".to_string(), "store/b.rs".to_string()]]
    );
}

#[test]
fn a_child_using_what_its_face_defines_is_an_edge() {
    // The face `envs/mod.rs` defines `Held` and uses its child a, which names `Held`: a
    // circle. c names `Held` too, but the face uses nothing of c: an edge, no circle. What the
    // face re-exports from the sibling `shared` (`Moved`) is the sibling's, so b's use of it
    // is an edge to `shared.rs`, not to the face. The same holds for a face `x.rs` of the
    // folder `x/` (`store/commit.rs`, whose child `rows` names its `Decision`).
    let sources = [
        Source::new(
            "envs/mod.rs",
            "mod a;\nmod b;\nmod c;\nmod shared;\npub use shared::Moved;\npub struct Held;\nfn make() { a::build(); }\n",
        ),
        Source::new("envs/a.rs", "use super::Held;\npub fn build() {}\n"),
        Source::new("envs/b.rs", "use super::Moved;\n"),
        Source::new("envs/c.rs", "fn f(_: super::Held) {}\n"),
        Source::new("envs/shared.rs", "pub struct Moved;\n"),
        Source::new(
            "store/commit.rs",
            "mod rows;\npub struct Decision;\nfn write() { rows::insert(); }\n",
        ),
        Source::new(
            "store/commit/rows.rs",
            "use super::Decision;\npub fn insert() {}\n",
        ),
    ];
    let edges = file_edges(&sources);
    let targets = |file: &str| {
        edges
            .get(file)
            .map(|t| t.iter().map(String::as_str).collect::<Vec<_>>())
    };
    assert_eq!(
        targets("envs/a.rs"),
        Some(vec!["envs/mod.rs"]),
        "a child naming what its face defines is an edge: {edges:?}"
    );
    assert_eq!(targets("envs/c.rs"), Some(vec!["envs/mod.rs"]), "{edges:?}");
    assert_eq!(
        targets("envs/b.rs"),
        Some(vec!["envs/shared.rs"]),
        "an item the face re-exports from a sibling is the sibling's: {edges:?}"
    );
    assert_eq!(targets("envs/mod.rs"), Some(vec!["envs/a.rs"]), "{edges:?}");
    assert_eq!(
        targets("store/commit/rows.rs"),
        Some(vec!["store/commit.rs"]),
        "{edges:?}"
    );
    let found: BTreeSet<Vec<String>> = circles(&edges).into_iter().collect();
    let expected: BTreeSet<Vec<String>> = [
        vec!["envs/a.rs".to_string(), "envs/mod.rs".to_string()],
        vec![
            "store/commit.rs".to_string(),
            "store/commit/rows.rs".to_string(),
        ],
    ]
    .into_iter()
    .collect();
    assert_eq!(found, expected);
}

#[test]
fn the_checks_read_the_real_tree() {
    // The reader sees `src/` as it is, so the checks above cannot pass on nothing: the code
    // after a test module declaration, the face's paths to its children, and the re-exports.
    let sources = sources();
    let cnn = sources
        .iter()
        .find(|s| s.file == "learn/cnn/mod.rs")
        .expect("the CNN's face");
    assert!(cnn.code.contains("struct Pass"), "read past `mod tests;`");
    assert!(
        !sources.iter().any(|s| s.file == "learn/cnn/tests.rs"),
        "the CNN's test module is left out"
    );
    let edges = file_edges(&sources);
    for (from, to) in [
        ("learn/cnn/mod.rs", "learn/cnn/config.rs"),
        ("envs/mod.rs", "envs/track/mod.rs"),
        // `super::Env`, re-exported by the face from the sibling that holds it.
        ("envs/cartpole.rs", "envs/env.rs"),
        // `crate::domain::ActionSpace`, re-exported by the domain's face.
        ("learn/linear.rs", "domain/space.rs"),
    ] {
        assert!(
            edges.get(from).is_some_and(|targets| targets.contains(to)),
            "no edge {from} -> {to}: {:?}",
            edges.get(from)
        );
    }
    let count: usize = edges.values().map(BTreeSet::len).sum();
    assert!(count > 300, "only {count} edges between files");
}
