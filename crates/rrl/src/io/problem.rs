//! Problem files (TOML) to and from [`ProblemSpec`]: `[mdp]`, `[ambiguity]`, `[utility]`,
//! `[policy]`, `[solver]`, documented in `docs/problem-format.md`.
//!
//! A file names each choice by a key (`[mdp] source = "garnet"`) beside that choice's own
//! keys. Reading moves those keys under the name (`{garnet = {...}}`, serde's form of the
//! spec's enums) and deserializes the whole document in one pass from the parsed, spanned
//! TOML, so that every error has the key path, the line and the column, and a key that
//! belongs to another variant is refused by that variant's own list of keys.

use std::ops::Range;
use std::path::Path;

use serde::de::Deserialize;
use toml::de::{DeTable, DeValue};
use toml::Spanned;

use crate::problem::{AlgorithmName, ProblemError, ProblemSpec};

/// Reads a problem file. Errors name the file, the key path, the line and the column.
pub fn load(path: &Path) -> Result<ProblemSpec, ProblemError> {
    load_for(path, None).map(|(spec, _)| spec)
}

/// One tagged choice of a section: the tag key, the keys every variant shares (they stay in
/// the section), and the variant taken when the tag is absent.
struct Tagged<'a> {
    tag: &'a str,
    common: &'a [&'a str],
    default: Option<&'a str>,
}

/// Parses problem-file text; `origin` names it in errors.
pub fn from_toml(text: &str, origin: &str) -> Result<ProblemSpec, ProblemError> {
    from_toml_for(text, origin, None)
}

/// Reads a problem file for a run of `algorithm` where one is given (a command line's
/// choice): `[solver]` keys without an `algorithm` are that algorithm's settings, and a file
/// that names another algorithm has its settings set aside (the note says so).
pub fn load_for(
    path: &Path,
    algorithm: Option<AlgorithmName>,
) -> Result<(ProblemSpec, Option<String>), ProblemError> {
    let text = std::fs::read_to_string(path).map_err(|e| ProblemError {
        file: path.display().to_string(),
        field: "(file)".into(),
        message: e.to_string(),
        location: None,
    })?;
    let mut spec = from_toml_for(&text, &path.display().to_string(), algorithm)?;
    spec.file = Some(path.to_path_buf());
    spec.text = crate::problem::SourceText(Some(text.into()));
    let note = algorithm.and_then(|a| spec.solver.replace_algorithm(a));
    Ok((spec, note))
}

fn from_toml_for(
    text: &str,
    origin: &str,
    algorithm: Option<AlgorithmName>,
) -> Result<ProblemSpec, ProblemError> {
    let fail = |field: String, message: String, span: Option<Range<usize>>| ProblemError {
        file: origin.to_string(),
        field,
        message,
        location: span.map(|s| line_col(text, s.start)),
    };
    let root = DeTable::parse(text)
        .map_err(|e| fail("(syntax)".into(), e.message().trim().to_string(), e.span()))?;
    let original = root.get_ref().clone();
    let span = root.span();
    let mut table = root.into_inner();
    // The default algorithm follows the utility: robust DP for a linear one.
    let linear = match table.get("utility").map(|u| u.get_ref()) {
        Some(DeValue::Table(u)) => match u.get("kind").map(|k| k.get_ref()) {
            None => true,
            Some(DeValue::String(k)) => k == "linear",
            Some(_) => false,
        },
        _ => true,
    };
    let sections: [(&str, Tagged<'_>); 4] = [
        (
            "mdp",
            Tagged {
                tag: "source",
                common: &["gamma", "sense", "initial"],
                default: None,
            },
        ),
        (
            "utility",
            Tagged {
                tag: "kind",
                common: &["occupancy"],
                default: Some("linear"),
            },
        ),
        (
            "policy",
            Tagged {
                tag: "parameterization",
                common: &["start"],
                default: Some("direct"),
            },
        ),
        (
            "solver",
            Tagged {
                tag: "algorithm",
                common: &["seed", "log_every"],
                default: Some(match algorithm {
                    Some(a) => a.as_str(),
                    None if linear => "ppi",
                    None => "algorithm1",
                }),
            },
        ),
    ];
    for (name, tagged) in &sections {
        if let Some(v) = table.get_mut(*name) {
            let at = format!("[{name}]");
            if *name == "utility" {
                nest_terms(v, &at).map_err(|(f, m, s)| fail(f, m, s))?;
            }
            if let DeValue::Table(t) = v.get_mut() {
                nest(t, v_span(&original, name), tagged, &at).map_err(|(f, m, s)| fail(f, m, s))?;
            }
        }
    }
    let de = toml::de::ValueDeserializer::from(Spanned::new(span, DeValue::Table(table)));
    ProblemSpec::deserialize(de).map_err(|e| {
        let field = e
            .span()
            .map_or_else(|| "(problem)".to_string(), |s| key_path(&original, &s));
        let mut message = e.message().trim().to_string();
        if message.starts_with("unknown field") && message.contains("expected one of `mdp`") {
            message = message.replacen("unknown field", "unknown section", 1);
        }
        if let Some(rest) = message.strip_prefix("unexpected keys in table: ") {
            // toml's words for a key the variant does not take: say which variant, and the
            // keys every variant of the section takes besides its own.
            let (keys, own) = rest.split_once(", available keys:").unwrap_or((rest, ""));
            let section = field
                .trim_start_matches('[')
                .split(']')
                .next()
                .unwrap_or("");
            if let Some((_, t)) = sections.iter().find(|(n, _)| *n == section) {
                let variant = match original.get(section).map(|v| v.get_ref()) {
                    Some(DeValue::Table(st)) => match st.get(t.tag).map(|v| v.get_ref()) {
                        Some(DeValue::String(v)) => v.to_string(),
                        _ => t.default.unwrap_or("").to_string(),
                    },
                    _ => String::new(),
                };
                let own = own.trim();
                message = format!(
                    "unknown key {keys} for {} {variant:?}; its keys: {}; keys of every {}: {}",
                    t.tag,
                    if own.is_empty() { "none" } else { own },
                    t.tag,
                    t.common.join(", ")
                );
            }
        }
        fail(field, message, e.span())
    })
}

type Located = (String, String, Option<Range<usize>>);

fn v_span(root: &DeTable<'_>, name: &str) -> Range<usize> {
    root.get(name).map_or(0..0, |v| v.span())
}

/// Moves the keys of the variant named by `tagged.tag` under that name:
/// `{tag = "v", a = 1, common = 2}` becomes `{tag = {v = {a = 1}}, common = 2}`.
fn nest(
    t: &mut DeTable<'_>,
    span: Range<usize>,
    tagged: &Tagged<'_>,
    at: &str,
) -> Result<(), Located> {
    let keys: Vec<_> = t
        .keys()
        .filter(|k| {
            let k = k.get_ref().as_ref();
            k != tagged.tag && !tagged.common.contains(&k)
        })
        .cloned()
        .collect();
    let (variant, vspan) = match t.remove(tagged.tag) {
        Some(v) => {
            let vspan = v.span();
            match v.into_inner() {
                DeValue::String(s) => (s, vspan),
                other => {
                    return Err((
                        format!("{at} {}", tagged.tag),
                        format!("must be a string, not a {}", other.type_str()),
                        Some(vspan),
                    ))
                }
            }
        }
        // Without the tag, keys of its own go to the default variant; with none the
        // section's own default stands.
        None => match tagged.default {
            Some(d) if !keys.is_empty() => (d.to_string().into(), span.clone()),
            _ => return Ok(()),
        },
    };
    let mut inner = DeTable::new();
    for k in keys {
        if let Some(v) = t.remove(k.get_ref().as_ref()) {
            inner.insert(k, v);
        }
    }
    let mut wrapped = DeTable::new();
    wrapped.insert(
        Spanned::new(vspan.clone(), variant),
        Spanned::new(span.clone(), DeValue::Table(inner)),
    );
    t.insert(
        Spanned::new(vspan, tagged.tag.to_string().into()),
        Spanned::new(span, DeValue::Table(wrapped)),
    );
    Ok(())
}

/// Nests the terms of a `sum` (recursively), each by its `kind` with its `weight` kept.
fn nest_terms(v: &mut Spanned<DeValue<'_>>, at: &str) -> Result<(), Located> {
    let DeValue::Table(t) = v.get_mut() else {
        return Ok(());
    };
    let Some(terms) = t.get_mut("terms") else {
        return Ok(());
    };
    let DeValue::Array(items) = terms.get_mut() else {
        return Ok(());
    };
    for (i, item) in items.iter_mut().enumerate() {
        let here = format!("{at} terms[{i}]");
        nest_terms(item, &here)?;
        let span = item.span();
        if let DeValue::Table(t) = item.get_mut() {
            nest(
                t,
                span,
                &Tagged {
                    tag: "kind",
                    common: &["weight"],
                    default: Some("linear"),
                },
                &here,
            )?;
        }
    }
    Ok(())
}

/// 1-based line and column of byte `at` (columns count characters).
fn line_col(text: &str, at: usize) -> (usize, usize) {
    let before = &text[..at.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

/// Where the key `field` (`[mdp] states`, `[utility] terms[1].mu`, `[ambiguity]`) sits in the
/// problem file `text`: the line and column of its key (of its section's header for a section
/// alone), where the file has it.
pub(crate) fn locate(text: &str, field: &str) -> Option<(usize, usize)> {
    let root = DeTable::parse(text).ok()?;
    let field = field.strip_prefix('[')?;
    let (section, rest) = field.split_once(']')?;
    // The path's steps: keys (after a space or a dot) and indices ("[i]").
    let mut steps: Vec<String> = Vec::new();
    let mut cur = String::new();
    let mut chars = rest.trim().chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '.' | '[' => {
                if !cur.is_empty() {
                    steps.push(std::mem::take(&mut cur));
                }
                if c == '[' {
                    let idx: String = chars.by_ref().take_while(|&c| c != ']').collect();
                    steps.push(format!("[{idx}"));
                }
            }
            _ => cur.push(c),
        }
    }
    if !cur.is_empty() {
        steps.push(cur);
    }
    let (key, table) = root
        .get_ref()
        .iter()
        .find(|(k, _)| k.get_ref() == section)?;
    let mut at = key.span().start;
    let mut value: &Spanned<DeValue<'_>> = table;
    for step in &steps {
        match (value.get_ref(), step.strip_prefix('[')) {
            (DeValue::Array(a), Some(i)) => {
                value = a.get(i.parse::<usize>().ok()?)?;
                at = value.span().start;
            }
            (DeValue::Table(t), None) => {
                let (k, v) = t.iter().find(|(k, _)| k.get_ref() == step.as_str())?;
                at = k.span().start;
                value = v;
            }
            _ => break,
        }
    }
    Some(line_col(text, at))
}

/// The key path (`[solver] tolerance`, `[utility] terms[1].mu`) of the innermost key or value
/// of the file that holds `span`.
fn key_path(root: &DeTable<'_>, span: &Range<usize>) -> String {
    fn inside(outer: &Range<usize>, inner: &Range<usize>) -> bool {
        outer.start <= inner.start && inner.end <= outer.end && outer.start < outer.end
    }
    // Section tables span their header only, so every child is searched.
    fn walk(v: &DeValue<'_>, span: &Range<usize>, path: &mut Vec<String>) -> bool {
        let enter = |name: String, val: &Spanned<DeValue<'_>>, path: &mut Vec<String>| {
            path.push(name);
            let container = matches!(val.get_ref(), DeValue::Table(_) | DeValue::Array(_));
            if (container && walk(val.get_ref(), span, path)) || inside(&val.span(), span) {
                return true;
            }
            path.pop();
            false
        };
        match v {
            DeValue::Table(t) => t.iter().any(|(k, val)| {
                if inside(&k.span(), span) {
                    path.push(k.get_ref().to_string());
                    return true;
                }
                enter(k.get_ref().to_string(), val, path)
            }),
            DeValue::Array(a) => a
                .iter()
                .enumerate()
                .any(|(i, val)| enter(format!("[{i}]"), val, path)),
            _ => false,
        }
    }
    let mut path = Vec::new();
    walk(&DeValue::Table(root.clone()), span, &mut path);
    match path.split_first() {
        None => "(problem)".into(),
        Some((section, rest)) => {
            let mut out = format!("[{section}]");
            for (i, p) in rest.iter().enumerate() {
                if p.starts_with('[') {
                    out.push_str(p);
                } else {
                    out.push_str(if i == 0 { " " } else { "." });
                    out.push_str(p);
                }
            }
            out
        }
    }
}

/// A specification as problem-file TOML (the inverse of [`from_toml`]: reading the text
/// back gives the same specification).
pub fn to_toml(spec: &ProblemSpec) -> String {
    toml::to_string(&to_table(spec)).unwrap_or_default()
}

/// A specification as the tables of a problem file.
pub fn to_table(spec: &ProblemSpec) -> toml::Table {
    let mut t = match toml::Value::try_from(spec) {
        Ok(toml::Value::Table(t)) => t,
        _ => toml::Table::new(),
    };
    for (section, tag) in [
        ("mdp", "source"),
        ("utility", "kind"),
        ("policy", "parameterization"),
        ("solver", "algorithm"),
    ] {
        if let Some(toml::Value::Table(s)) = t.get_mut(section) {
            if section == "utility" {
                flatten_terms(s);
            }
            flatten(s, tag);
        }
    }
    t
}

/// `{tag = {v = {a = 1}}}` back to `{tag = "v", a = 1}`.
fn flatten(t: &mut toml::Table, tag: &str) {
    if let Some(toml::Value::Table(w)) = t.remove(tag) {
        if let Some((variant, inner)) = w.into_iter().next() {
            t.insert(tag.to_string(), toml::Value::String(variant));
            if let toml::Value::Table(inner) = inner {
                // A key the section holds itself wins (`[solver] seed` over Algorithm 1's own
                // `seed`, which the run sets from it).
                for (k, v) in inner {
                    t.entry(k).or_insert(v);
                }
            }
        }
    }
}

fn flatten_terms(t: &mut toml::Table) {
    let Some(toml::Value::Table(kind)) = t.get_mut("kind") else {
        return;
    };
    let Some(toml::Value::Table(sum)) = kind.get_mut("sum") else {
        return;
    };
    if let Some(toml::Value::Array(terms)) = sum.get_mut("terms") {
        for term in terms {
            if let toml::Value::Table(term) = term {
                if let Some(toml::Value::Table(k)) = term.get_mut("kind") {
                    // A nested sum sits one level further in.
                    let mut holder = toml::Table::new();
                    holder.insert("kind".into(), toml::Value::Table(k.clone()));
                    flatten_terms(&mut holder);
                    *k = match holder.remove("kind") {
                        Some(toml::Value::Table(k)) => k,
                        _ => continue,
                    };
                }
                flatten(term, "kind");
            }
        }
    }
}
