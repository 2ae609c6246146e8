//! Checking a node's parameters against its descriptor (types, ranges, choices, paths) and its `device` and `weights` entries.

use super::*;
use crate::graph::tv::Entry;

/// Whose parameters are checked: a node's, or the `[train]` table's.
pub(super) enum Owner<'a> {
    Node {
        node: &'a FlatNode,
        type_name: &'a str,
    },
    Train,
}

impl Owner<'_> {
    /// How messages name the owner: "node `x`" or "[train]".
    fn who(&self) -> String {
        match self {
            Owner::Node { node, .. } => format!("node `{}`", node.id),
            Owner::Train => "[train]".into(),
        }
    }
}

pub(super) fn check_params(
    node: &FlatNode,
    specs: &[ParamSpec],
    type_name: &str,
    diags: &mut Diagnostics,
) -> Params {
    check_entries(
        &node.params,
        specs,
        &Owner::Node { node, type_name },
        &node.graph_dir,
        diags,
    )
}

/// The `[train]` table against the executor's keys and the trainer's, with
/// the trainer's own rules.
pub(super) fn check_train(
    entries: &[Entry],
    registry: &Registry,
    diags: &mut Diagnostics,
) -> Params {
    let mut specs = crate::train::TrainLoop::specs();
    specs.extend(registry.trainer().params.iter().cloned());
    let params = check_entries(entries, &specs, &Owner::Train, Path::new("."), diags);
    if !diags.has_errors() {
        for problem in (registry.trainer().validate)(&params) {
            let loc = problem
                .param
                .as_ref()
                .and_then(|p| entries.iter().find(|e| &e.key == p))
                .map(|e| e.value.loc.clone());
            let what = match &problem.param {
                Some(p) => format!("[train] `{p}`"),
                None => "[train]".into(),
            };
            let mut d = Diagnostic::error(format!("{what}: {}", problem.message));
            if let Some(loc) = loc {
                d = d.at_opt(loc.pair());
            }
            if let Some(h) = problem.help {
                d = d.help(h);
            }
            diags.push(d);
        }
    }
    params
}

/// `entries` checked against `specs`: every value of its declared type and
/// range, unknown keys reported with a suggestion, defaults filled in.
fn check_entries(
    entries: &[Entry],
    specs: &[ParamSpec],
    owner: &Owner,
    graph_dir: &Path,
    diags: &mut Diagnostics,
) -> Params {
    let who = owner.who();
    let mut params = Params::new();
    for e in entries {
        let Some(spec) = specs.iter().find(|s| s.name == e.key) else {
            let mut names: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
            let params_list = names.join(", ");
            let (d, note) = match owner {
                Owner::Node { type_name, .. } => {
                    names.extend(RESERVED_NODE_KEYS.iter());
                    (
                        Diagnostic::error(format!(
                            "{who}: unknown parameter `{}` for `{type_name}`",
                            e.key
                        )),
                        if params_list.is_empty() {
                            format!("`{type_name}` has no parameters")
                        } else {
                            format!("its parameters: {params_list}")
                        },
                    )
                }
                Owner::Train => (
                    Diagnostic::error(format!("unknown key `{}` in [train]", e.key)),
                    format!("[train] has the keys {params_list}"),
                ),
            };
            diags.push(
                d.at_opt(e.key_loc.pair())
                    .did_you_mean(&e.key, &names)
                    .note(note),
            );
            continue;
        };
        if e.value
            .as_str()
            .is_some_and(|s| s.starts_with("${") && s.ends_with('}'))
        {
            // An unknown `${param}`: already reported where it was substituted.
            continue;
        }
        if let Some(v) = convert(&e.value, spec, &who, graph_dir, diags) {
            params.insert(&spec.name, v);
        }
    }
    for spec in specs {
        if params.get(&spec.name).is_some() || entries.iter().any(|e| e.key == spec.name) {
            continue;
        }
        match (&spec.default, owner) {
            (Some(d), _) => params.insert(&spec.name, d.clone()),
            (None, Owner::Node { node, .. }) => diags.push(
                Diagnostic::error(format!(
                    "{who}: missing required parameter `{}` ({})",
                    spec.name, spec.ty
                ))
                .at_opt(node.id_loc.pair())
                .note(format!("`{}`: {}", spec.name, spec.doc)),
            ),
            (None, Owner::Train) => diags.push(Diagnostic::error(format!(
                "{who}: missing required key `{}` ({})",
                spec.name, spec.ty
            ))),
        }
    }
    params
}

pub(super) fn convert(
    v: &Tv,
    spec: &ParamSpec,
    who: &str,
    graph_dir: &Path,
    diags: &mut Diagnostics,
) -> Option<ParamValue> {
    let name = &spec.name;
    let mismatch = |diags: &mut Diagnostics| {
        diags.push(
            Diagnostic::error(format!(
                "{who}: parameter `{name}` expects {}, found {}",
                article(&spec.ty),
                v.kind_name()
            ))
            .at_opt(v.loc.pair()),
        );
        None
    };
    let in_range = |x: f64, diags: &mut Diagnostics| -> bool {
        match spec.range {
            Some((lo, hi)) if !(lo..=hi).contains(&x) => {
                diags.push(
                    Diagnostic::error(format!(
                        "{who}: parameter `{name}` = {x} is out of range {}",
                        crate::node::describe_range(lo, hi)
                    ))
                    .at_opt(v.loc.pair())
                    .note(format!("`{name}`: {}", spec.doc)),
                );
                false
            }
            _ => true,
        }
    };
    match (&spec.ty, &v.kind) {
        (ParamType::Bool, TvKind::Bool(b)) => Some(ParamValue::Bool(*b)),
        (ParamType::Int, TvKind::Int(i)) => {
            in_range(*i as f64, diags).then_some(ParamValue::Int(*i))
        }
        (ParamType::Float, TvKind::Float(x)) => {
            in_range(*x, diags).then_some(ParamValue::Float(*x))
        }
        (ParamType::Float, TvKind::Int(i)) => {
            in_range(*i as f64, diags).then_some(ParamValue::Float(*i as f64))
        }
        (ParamType::Str, TvKind::Str(s)) => Some(ParamValue::Str(s.clone())),
        (ParamType::Enum { choices }, TvKind::Str(s)) => {
            if choices.contains(s) {
                Some(ParamValue::Str(s.clone()))
            } else {
                let names: Vec<&str> = choices.iter().map(String::as_str).collect();
                let d = Diagnostic::error(format!(
                    "{who}: parameter `{name}` must be one of {}, found \"{s}\"",
                    quoted_list(choices)
                ))
                .at_opt(v.loc.pair());
                diags.push(d.did_you_mean(s, &names));
                None
            }
        }
        (ParamType::Path { path: kind }, TvKind::Str(s)) => {
            if *kind == PathKind::Output && leaves_output_dir(s) {
                diags.push(
                    Diagnostic::error(format!(
                        "{who}: parameter `{name}`: output path `{s}` leaves the run's output directory"
                    ))
                    .at_opt(v.loc.pair())
                    .label("outputs resolve relative to --out and stay inside it")
                    .help("write a path relative to the output directory; to write elsewhere, pass another --out"),
                );
                return None;
            }
            if s.is_empty() || *kind == PathKind::Output {
                return Some(ParamValue::Path(s.into()));
            }
            let p = v.loc.base.as_deref().unwrap_or(graph_dir).join(s);
            let ok = match kind {
                PathKind::InputFile => p.is_file(),
                PathKind::InputDir => p.is_dir(),
                PathKind::Output => true,
            };
            if !ok {
                let what = if *kind == PathKind::InputDir {
                    "directory"
                } else {
                    "file"
                };
                let found = if p.exists() {
                    format!("is not a {what}")
                } else {
                    "does not exist".into()
                };
                diags.push(
                    Diagnostic::error(format!(
                        "{who}: parameter `{name}`: {what} `{}` {found}",
                        p.display()
                    ))
                    .at_opt(v.loc.pair())
                    .label(if v.loc.base.is_some() {
                        "paths given with --set resolve relative to the current directory"
                    } else {
                        "paths resolve relative to the graph file"
                    }),
                );
                return None;
            }
            Some(ParamValue::Path(p))
        }
        (ParamType::StrList { choices }, TvKind::Array(items)) => {
            let mut out = Vec::new();
            for item in items {
                let Some(s) = item.as_str() else {
                    diags.push(
                        Diagnostic::error(format!(
                            "{who}: parameter `{name}` expects a list of strings, found {} in it",
                            item.kind_name()
                        ))
                        .at_opt(item.loc.pair()),
                    );
                    return None;
                };
                if let Some(c) = choices
                    && !c.iter().any(|x| x == s)
                {
                    let names: Vec<&str> = c.iter().map(String::as_str).collect();
                    let d = Diagnostic::error(format!(
                        "{who}: `{name}` entries must be among {}, found \"{s}\"",
                        quoted_list(c)
                    ))
                    .at_opt(item.loc.pair());
                    diags.push(d.did_you_mean(s, &names));
                    return None;
                }
                out.push(s.to_string());
            }
            if out.is_empty() {
                diags.push(
                    Diagnostic::error(format!("{who}: `{name}` must not be empty"))
                        .at_opt(v.loc.pair()),
                );
                return None;
            }
            Some(ParamValue::StrList(out))
        }
        (ParamType::FloatList, TvKind::Array(items)) => {
            let mut out = Vec::new();
            for item in items {
                match item.kind {
                    TvKind::Float(x) => out.push(x),
                    TvKind::Int(i) => out.push(i as f64),
                    _ => return mismatch(diags),
                }
            }
            Some(ParamValue::FloatList(out))
        }
        _ => mismatch(diags),
    }
}

pub(super) fn article(t: &ParamType) -> String {
    match t {
        ParamType::Int => "an integer".into(),
        ParamType::Enum { .. } | ParamType::StrList { .. } | ParamType::FloatList => t.to_string(),
        other => format!("a {other}"),
    }
}

pub(super) fn check_device(
    node: &FlatNode,
    has_gpu: bool,
    registry: &Registry,
    diags: &mut Diagnostics,
) -> DeviceChoice {
    let Some((name, loc)) = &node.device else {
        return DeviceChoice::Auto;
    };
    let Some(choice) = DeviceChoice::parse(name) else {
        let d = Diagnostic::error(format!(
            "node `{}`: device must be \"auto\", \"cpu\" or \"gpu\", found \"{name}\"",
            node.id
        ))
        .at_opt(loc.pair());
        diags.push(d.did_you_mean(name, &DeviceChoice::NAMES));
        return DeviceChoice::Auto;
    };
    if choice == DeviceChoice::Gpu {
        if !has_gpu {
            diags.push(
                Diagnostic::error(format!(
                    "node `{}`: this node type has no GPU implementation",
                    node.id
                ))
                .at_opt(loc.pair())
                .help("remove `device` or use \"auto\" (runs on CPU)"),
            );
        } else if let Err(why) = registry.gpu_provider().gpu() {
            diags.push(
                Diagnostic::error(format!(
                    "node `{}` asks for device \"gpu\", but no GPU is available: {why}",
                    node.id
                ))
                .at_opt(loc.pair())
                .help("use device = \"auto\" to fall back to the CPU"),
            );
        }
    }
    choice
}

pub(super) fn check_weights(
    node: &FlatNode,
    takes: bool,
    diags: &mut Diagnostics,
) -> Option<crate::graph::WeightsRef> {
    let (text, loc) = node.weights.as_ref()?;
    if !takes {
        diags.push(
            Diagnostic::error(format!(
                "node `{}`: this node type has no learnable parameters",
                node.id
            ))
            .at_opt(loc.pair())
            .help("remove `weights`"),
        );
        return None;
    }
    let (resource, prefix) = text.split_once(':').unwrap_or((text.as_str(), ""));
    match node.weights_scope.get(resource) {
        Some(w) => Some(crate::graph::WeightsRef {
            prefix: prefix.to_string(),
            ..w.clone()
        }),
        None => {
            let mut names: Vec<&str> = node.weights_scope.keys().map(String::as_str).collect();
            names.sort();
            let d = Diagnostic::error(format!(
                "node `{}`: unknown weights resource `{resource}`",
                node.id
            ))
            .at_opt(loc.pair())
            .note(if names.is_empty() {
                "declare it with `[weights.NAME] path = \"checkpoint.pth\"`".to_string()
            } else {
                format!("declared resources: {}", names.join(", "))
            });
            diags.push(d.did_you_mean(resource, &names));
            None
        }
    }
}

/// Whether output path `s` (relative to the run's output directory) is
/// absolute or climbs out of it with `..`: a graph from someone else must
/// not write over the user's files.
fn leaves_output_dir(s: &str) -> bool {
    use std::path::Component;
    let mut depth = 0usize;
    for c in Path::new(s).components() {
        match c {
            Component::Prefix(_) | Component::RootDir => return true,
            Component::ParentDir if depth == 0 => return true,
            Component::ParentDir => depth -= 1,
            Component::Normal(_) => depth += 1,
            Component::CurDir => {}
        }
    }
    false
}

#[cfg(test)]
mod output_path_tests {
    use super::leaves_output_dir;

    #[test]
    fn output_paths_stay_inside_the_output_directory() {
        for inside in ["points.ply", "depth", "a/../b.ply", "./x/y.pfm", ""] {
            assert!(!leaves_output_dir(inside), "{inside}");
        }
        for outside in [
            "/home/someone/absolute.ply",
            "../../escaped.ply",
            "a/../../b",
            "..",
        ] {
            assert!(leaves_output_dir(outside), "{outside}");
        }
    }
}
