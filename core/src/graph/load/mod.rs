//! Reading graph files: TOML structure, `[params]` with `${name}`
//! substitution and `--set` overrides, `[weights.NAME]` resources, and
//! flattening of `type = "graph"` nodes into one graph of plain nodes.
//! Every problem becomes a diagnostic; reading goes on to find the rest.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use super::tv::{self, Entry, Loc, Tv, TvKind};
use crate::diag::{Diagnostic, Diagnostics, FileId, SourceMap};

mod instantiate;
mod params;
mod parse;

/// Keys of a node table that are not parameters.
pub const RESERVED_NODE_KEYS: [&str; 4] = ["type", "inputs", "device", "weights"];
const TOP_LEVEL_KEYS: [&str; 6] = ["graph", "params", "weights", "plugins", "nodes", "train"];
const GRAPH_KEYS: [&str; 6] = [
    "name",
    "description",
    "inputs",
    "outputs",
    "extends",
    "report",
];

/// A declared input of a graph used as a subgraph.
#[derive(Clone, Debug)]
pub struct GraphInput {
    pub name: String,
    pub loc: Loc,
    pub ty: String,
}

/// One graph file as written.
pub struct RawGraph {
    pub file: FileId,
    pub dir: PathBuf,
    pub name: String,
    pub description: String,
    pub params: Vec<Entry>,
    pub inputs: Vec<GraphInput>,
    pub outputs: Vec<Entry>,
    pub weights: Vec<Entry>,
    pub plugins: Vec<Entry>,
    pub nodes: Vec<Entry>,
    /// The `[train]` table as written.
    pub train: Vec<Entry>,
    /// `[graph] extends = "base.toml"`: this file is the base with its
    /// `[params]`, `[weights]` and `[train]` entries overriding the base's.
    pub extends: Option<(String, Loc)>,
    /// `[graph] report = false`: the run writes no `report.html`.
    pub report: Option<bool>,
}

/// A plugin library a graph file asks for, resolved relative to that file.
#[derive(Clone, Debug)]
pub struct PluginRef {
    pub path: PathBuf,
    pub loc: Loc,
}

/// `a/b/../c` as `a/c`, so messages show the path a reader would write
/// (lexical: the plugin host resolves symbolic links itself).
fn normalize(path: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in path.components() {
        match c {
            Component::ParentDir
                if matches!(out.components().next_back(), Some(Component::Normal(_))) =>
            {
                out.pop();
            }
            Component::CurDir => {}
            other => out.push(other),
        }
    }
    out
}

/// A checkpoint resource a node borrows from, resolved to a file.
#[derive(Clone, Debug, PartialEq)]
pub struct WeightsRef {
    pub resource: String,
    pub path: PathBuf,
    /// Key prefix inside the checkpoint (`module.fnet`), may be empty.
    pub prefix: String,
}

/// A reference `node.port` written in some scope (prefix of flat ids).
#[derive(Clone, Debug)]
pub struct Ref {
    pub scope: String,
    pub node: String,
    pub port: String,
    pub loc: Loc,
}

/// A plain node after flattening, before checking against the registry.
pub struct FlatNode {
    /// Flat id: `net1/fnet` for node `fnet` of subgraph node `net1`.
    pub id: String,
    pub id_loc: Loc,
    pub type_name: Option<(String, Loc)>,
    pub params: Vec<Entry>,
    pub inputs: Vec<(String, Loc, Ref)>,
    pub device: Option<(String, Loc)>,
    pub weights: Option<(String, Loc)>,
    pub graph_dir: PathBuf,
    pub weights_scope: HashMap<String, WeightsRef>,
}

/// Where a subgraph-level name leads: an input leads to the parent's
/// binding, an output to a node port inside the subgraph.
#[derive(Clone, Debug)]
pub struct Alias {
    pub target: Ref,
    /// Declared type of a subgraph input, checked against the bound source.
    pub declared_type: Option<(String, Loc)>,
}

pub struct Flattened {
    pub name: String,
    pub description: String,
    /// Whether a run writes `report.html` (`[graph] report`, default true).
    pub report: bool,
    pub nodes: Vec<FlatNode>,
    pub aliases: HashMap<(String, String), Alias>,
    /// Flat ids of subgraph instances, with their output names (for messages).
    pub subgraphs: HashMap<String, Vec<String>>,
    /// Local ids per scope, for "did you mean".
    pub scope_ids: HashMap<String, Vec<String>>,
    /// Plugins named by `[plugins] paths` in any of the graph's files.
    pub plugins: Vec<PluginRef>,
    /// The top graph's `[train]` table, parameters substituted; `None`
    /// when it has none.
    pub train: Option<Vec<Entry>>,
}

pub struct Loader<'a> {
    pub sources: &'a mut SourceMap,
    pub diags: &'a mut Diagnostics,
    stack: Vec<PathBuf>,
    out: Flattened,
}

impl<'a> Loader<'a> {
    pub fn new(sources: &'a mut SourceMap, diags: &'a mut Diagnostics) -> Self {
        Loader {
            sources,
            diags,
            stack: vec![],
            out: Flattened {
                name: String::new(),
                description: String::new(),
                report: true,
                nodes: vec![],
                aliases: HashMap::new(),
                subgraphs: HashMap::new(),
                scope_ids: HashMap::new(),
                plugins: vec![],
                train: None,
            },
        }
    }

    /// Read `path` as the top-level graph with `--set` overrides.
    pub fn load_top(mut self, path: &Path, sets: &[(String, String)]) -> Option<Flattened> {
        let mut raw = self.parse_file(path, None)?;
        self.stack
            .push(path.canonicalize().unwrap_or_else(|_| path.to_path_buf()));
        self.out.name = raw.name.clone();
        self.out.description = raw.description.clone();
        self.out.report = raw.report.unwrap_or(true);
        let mut overrides = Vec::new();
        if let Some((base, loc)) = raw.extends.take() {
            let (merged, child_params) = self.extend(raw, &base, &loc)?;
            raw = merged;
            overrides = child_params;
        }
        let cwd: Option<std::sync::Arc<Path>> = std::env::current_dir().ok().map(Into::into);
        for (k, v) in sets {
            let kind = tv::parse_cli_value(v);
            if tv::entry(&raw.params, k).is_none() {
                let names: Vec<&str> = raw.params.iter().map(|e| e.key.as_str()).collect();
                let d =
                    Diagnostic::error(format!("--set {k}={v}: the graph has no parameter `{k}`"))
                        .note(if names.is_empty() {
                            "this graph declares no [params]".to_string()
                        } else {
                            format!("its parameters: {}", names.join(", "))
                        });
                self.diags.push(d.did_you_mean(k, &names));
                continue;
            }
            overrides.push(Entry {
                key: k.clone(),
                key_loc: Loc::new(raw.file, None),
                value: Tv {
                    kind,
                    loc: Loc {
                        base: cwd.clone(),
                        ..Loc::new(usize::MAX, None)
                    },
                },
            });
        }
        for input in &raw.inputs {
            self.diags.push(
                Diagnostic::error(format!(
                    "graph input `{}` is not bound: this graph is a subgraph",
                    input.name
                ))
                .at_opt(input.loc.pair())
                .label("declared here")
                .help("use it from another graph: [nodes.X] type = \"graph\", file = \"...\""),
            );
        }
        let params = self.instantiate(&raw, "", &overrides, &HashMap::new());
        if !raw.train.is_empty() {
            let train = self.subst_entries(&raw.train, &params);
            self.out.train = Some(train);
        }
        Some(self.out)
    }

    /// `child` extends the graph file `base` (relative to the child): the
    /// base's nodes, with the child's `[weights]` and `[train]` entries
    /// replacing the base's of the same key, and the child's `[params]`
    /// returned as overrides of the base's parameters.
    fn extend(&mut self, child: RawGraph, base: &str, loc: &Loc) -> Option<(RawGraph, Vec<Entry>)> {
        if !child.nodes.is_empty() {
            self.diags.push(
                Diagnostic::error("a graph that `extends` another may not declare nodes")
                    .at_opt(child.nodes[0].key_loc.pair())
                    .help("change the base's nodes through its [params], or copy the base"),
            );
        }
        let path = normalize(&child.dir.join(base));
        let canonical = path.canonicalize().unwrap_or_else(|_| path.clone());
        if self.stack.contains(&canonical) {
            self.diags.push(
                Diagnostic::error(format!(
                    "`extends` cycle: `{}` extends itself",
                    path.display()
                ))
                .at_opt(loc.pair()),
            );
            return None;
        }
        let mut merged = self.parse_file(&path, Some(loc))?;
        if let Some((_, l)) = &merged.extends {
            self.diags.push(
                Diagnostic::error("the base of `extends` extends another graph itself")
                    .at_opt(l.pair())
                    .note("one level of `extends` is supported; point at the last base"),
            );
        }
        let replace = |base: &mut Vec<Entry>, child: Vec<Entry>| {
            for c in child {
                match base.iter_mut().find(|b| b.key == c.key) {
                    Some(b) => *b = c,
                    None => base.push(c),
                }
            }
        };
        replace(&mut merged.weights, child.weights);
        replace(&mut merged.train, child.train);
        merged.plugins.extend(child.plugins);
        merged.name = child.name;
        if !child.description.is_empty() {
            merged.description = child.description;
        }
        self.out.name = merged.name.clone();
        self.out.description = merged.description.clone();
        self.out.report = child.report.or(merged.report).unwrap_or(true);
        Some((merged, child.params))
    }
}
