//! Reading graph files: TOML structure, `[params]` with `${name}`
//! substitution and `--set` overrides, `[weights.NAME]` resources, and
//! flattening of `type = "graph"` nodes into one graph of plain nodes.
//! Every problem becomes a diagnostic; reading goes on to find the rest.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use super::tv::{self, Entry, Loc, Tv, TvKind};
use crate::diag::{Diagnostic, Diagnostics, FileId, SourceMap};

/// Keys of a node table that are not parameters.
pub const RESERVED_NODE_KEYS: [&str; 4] = ["type", "inputs", "device", "weights"];
const TOP_LEVEL_KEYS: [&str; 6] = ["graph", "params", "weights", "plugins", "nodes", "train"];
const GRAPH_KEYS: [&str; 5] = ["name", "description", "inputs", "outputs", "extends"];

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

pub fn suggest<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<String> {
    let mut best: Option<(f64, &str)> = None;
    for c in candidates {
        // Jaro-Winkler catches shared prefixes; edit distance catches
        // transpositions in short names (`cre` for `cer`).
        let edits = strsim::damerau_levenshtein(name, c);
        let close = edits <= (name.len().max(c.len()) / 3).max(1);
        let score = strsim::jaro_winkler(name, c).max(if close { 0.81 } else { 0.0 });
        if score > 0.8 && best.is_none_or(|(s, _)| score > s) {
            best = Some((score, c));
        }
    }
    best.map(|(_, c)| c.to_string())
}

fn did_you_mean(d: Diagnostic, name: &str, candidates: &[&str]) -> Diagnostic {
    match suggest(name, candidates.iter().copied()) {
        Some(s) => d.help(format!("did you mean `{s}`?")),
        None => d,
    }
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
        let mut overrides = Vec::new();
        if let Some((base, loc)) = raw.extends.take() {
            let (merged, child_params) = self.extend(raw, &base, &loc)?;
            raw = merged;
            overrides = child_params;
        }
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
                self.diags.push(did_you_mean(d, k, &names));
                continue;
            }
            overrides.push(Entry {
                key: k.clone(),
                key_loc: Loc::new(raw.file, None),
                value: Tv {
                    kind,
                    loc: Loc::new(usize::MAX, None),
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
        Some((merged, child.params))
    }

    /// Read and structurally check one graph file.
    fn parse_file(&mut self, path: &Path, from: Option<&Loc>) -> Option<RawGraph> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) => {
                let d =
                    Diagnostic::error(format!("cannot read graph file `{}`: {e}", path.display()));
                self.diags.push(
                    d.at_opt(from.and_then(Loc::pair))
                        .label("graph file used here"),
                );
                return None;
            }
        };
        let file = self.sources.add(path, text);
        let doc = match toml_edit::Document::parse(self.sources.text(file).to_string()) {
            Ok(doc) => doc,
            Err(e) => {
                let span = e.span().unwrap_or(0..0);
                self.diags.push(
                    Diagnostic::error(format!("invalid TOML: {}", e.message().trim()))
                        .at(file, span)
                        .label("here"),
                );
                return None;
            }
        };
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let mut raw = RawGraph {
            file,
            dir,
            name: stem,
            description: String::new(),
            params: vec![],
            inputs: vec![],
            outputs: vec![],
            weights: vec![],
            plugins: vec![],
            nodes: vec![],
            train: vec![],
            extends: None,
        };
        let root = tv::from_item(doc.as_item(), file);
        let Some(TvKind::Table(top)) = root.map(|t| t.kind) else {
            return Some(raw);
        };
        for e in &top {
            let table = match &e.value.kind {
                TvKind::Table(t) => t,
                _ => {
                    let d = Diagnostic::error(format!(
                        "`{}` must be a table, found {}",
                        e.key,
                        e.value.kind_name()
                    ))
                    .at_opt(e.key_loc.pair());
                    self.diags.push(d);
                    continue;
                }
            };
            match e.key.as_str() {
                "graph" => self.parse_header(table, &mut raw),
                "params" => raw.params = table.clone(),
                "weights" => raw.weights = table.clone(),
                "nodes" => raw.nodes = table.clone(),
                "plugins" => raw.plugins = table.clone(),
                "train" => raw.train = table.clone(),
                other => {
                    let d = Diagnostic::error(format!("unknown section `[{other}]`"))
                        .at_opt(e.key_loc.pair())
                        .note(format!(
                            "a graph file has the sections {}",
                            TOP_LEVEL_KEYS.join(", ")
                        ));
                    self.diags.push(did_you_mean(d, other, &TOP_LEVEL_KEYS));
                }
            }
        }
        if raw.nodes.is_empty() && raw.extends.is_none() {
            self.diags.push(
                Diagnostic::error("the graph has no nodes")
                    .at(file, 0..0)
                    .help("add at least one `[nodes.ID]` table with a `type`"),
            );
        }
        Some(raw)
    }

    fn parse_header(&mut self, table: &[Entry], raw: &mut RawGraph) {
        for e in table {
            match (e.key.as_str(), &e.value.kind) {
                ("name", TvKind::Str(s)) => raw.name = s.clone(),
                ("description", TvKind::Str(s)) => raw.description = s.clone(),
                ("inputs", TvKind::Table(inputs)) => {
                    for i in inputs {
                        let ty = match &i.value.kind {
                            TvKind::Str(s) => Some(s.clone()),
                            TvKind::Table(t) => tv::entry(t, "type")
                                .and_then(|t| t.value.as_str().map(String::from)),
                            _ => None,
                        };
                        match ty {
                            Some(ty) => raw.inputs.push(GraphInput {
                                name: i.key.clone(),
                                loc: i.key_loc.clone(),
                                ty,
                            }),
                            None => self.diags.push(
                                Diagnostic::error(format!(
                                    "graph input `{}` needs a port type",
                                    i.key
                                ))
                                .at_opt(i.value.loc.pair())
                                .help(format!(
                                    "write `{} = \"ViewSet\"` or `{} = {{ type = \"ViewSet\" }}`",
                                    i.key, i.key
                                )),
                            ),
                        }
                    }
                }
                ("outputs", TvKind::Table(outputs)) => raw.outputs = outputs.clone(),
                ("extends", TvKind::Str(s)) => raw.extends = Some((s.clone(), e.value.loc.clone())),
                (k, _) if GRAPH_KEYS.contains(&k) => self.diags.push(
                    Diagnostic::error(format!(
                        "`graph.{k}` has the wrong type: found {}",
                        e.value.kind_name()
                    ))
                    .at_opt(e.value.loc.pair()),
                ),
                (k, _) => {
                    let d = Diagnostic::error(format!("unknown key `{k}` in [graph]"))
                        .at_opt(e.key_loc.pair());
                    self.diags.push(did_you_mean(d, k, &GRAPH_KEYS));
                }
            }
        }
    }

    /// Add the nodes of `raw` under `prefix`, with parameter overrides and
    /// the weights resources visible from the parent.
    fn instantiate(
        &mut self,
        raw: &RawGraph,
        prefix: &str,
        overrides: &[Entry],
        parent_weights: &HashMap<String, WeightsRef>,
    ) -> HashMap<String, Tv> {
        let params = self.param_values(raw, overrides);
        let weights = self.weights_scope(raw, &params, parent_weights);
        let ids: Vec<String> = raw.nodes.iter().map(|e| e.key.clone()).collect();
        self.out.scope_ids.insert(prefix.to_string(), ids);

        self.plugins(raw, &params);

        for out in &raw.outputs {
            let value = self.subst(&out.value, &params);
            if let Some(target) =
                self.parse_ref(&value, prefix, &format!("graph output `{}`", out.key))
            {
                let key = (prefix.trim_end_matches('/').to_string(), out.key.clone());
                self.out.aliases.insert(
                    key,
                    Alias {
                        target,
                        declared_type: None,
                    },
                );
            }
        }

        for node in &raw.nodes {
            let id = &node.key;
            let Some(table) = node.value.as_table() else {
                self.diags.push(
                    Diagnostic::error(format!(
                        "node `{id}` must be a table, found {}",
                        node.value.kind_name()
                    ))
                    .at_opt(node.key_loc.pair()),
                );
                continue;
            };
            if id.contains('.') || id.contains('/') || id == "input" {
                self.diags.push(
                    Diagnostic::error(format!("invalid node id `{id}`"))
                        .at_opt(node.key_loc.pair())
                        .note("node ids may not contain `.` or `/`, and `input` names a subgraph's inputs"),
                );
                continue;
            }
            let table = self.subst_entries(table, &params);
            let flat_id = format!("{prefix}{id}");
            let type_name = match tv::entry(&table, "type") {
                Some(e) => match e.value.as_str() {
                    Some(s) => Some((s.to_string(), e.value.loc.clone())),
                    None => {
                        self.diags.push(
                            Diagnostic::error(format!(
                                "node `{flat_id}`: `type` must be a string, found {}",
                                e.value.kind_name()
                            ))
                            .at_opt(e.value.loc.pair()),
                        );
                        continue;
                    }
                },
                None => {
                    self.diags.push(
                        Diagnostic::error(format!("node `{flat_id}` has no `type`"))
                            .at_opt(node.key_loc.pair())
                            .help(
                                "add `type = \"<group>.<node>\"`; `mvsflow nodes` lists the types",
                            ),
                    );
                    None
                }
            };
            let mut inputs = Vec::new();
            if let Some(e) = tv::entry(&table, "inputs") {
                match e.value.as_table() {
                    Some(t) => {
                        for i in t {
                            let what = format!("node `{flat_id}`, input `{}`", i.key);
                            if let Some(r) = self.parse_ref(&i.value, prefix, &what) {
                                inputs.push((i.key.clone(), i.key_loc.clone(), r));
                            }
                        }
                    }
                    None => self.diags.push(
                        Diagnostic::error(format!(
                            "node `{flat_id}`: `inputs` must be a table like {{ port = \"node.port\" }}, found {}",
                            e.value.kind_name()
                        ))
                        .at_opt(e.value.loc.pair()),
                    ),
                }
            }
            let str_field = |this: &mut Self, key: &str| -> Option<(String, Loc)> {
                let e = tv::entry(&table, key)?;
                match e.value.as_str() {
                    Some(s) => Some((s.to_string(), e.value.loc.clone())),
                    None => {
                        this.diags.push(
                            Diagnostic::error(format!(
                                "node `{flat_id}`: `{key}` must be a string, found {}",
                                e.value.kind_name()
                            ))
                            .at_opt(e.value.loc.pair()),
                        );
                        None
                    }
                }
            };
            let device = str_field(self, "device");
            let weights_field = str_field(self, "weights");
            if type_name.as_ref().is_some_and(|(t, _)| t == "graph") {
                let file = str_field(self, "file");
                self.instantiate_subgraph(raw, &flat_id, &table, file, inputs, &weights);
                continue;
            }
            let params = table
                .iter()
                .filter(|e| !RESERVED_NODE_KEYS.contains(&e.key.as_str()))
                .cloned()
                .collect();
            self.out.nodes.push(FlatNode {
                id: flat_id,
                id_loc: node.key_loc.clone(),
                type_name,
                params,
                inputs,
                device,
                weights: weights_field,
                graph_dir: raw.dir.clone(),
                weights_scope: weights.clone(),
            });
        }
        params
    }

    fn instantiate_subgraph(
        &mut self,
        parent: &RawGraph,
        flat_id: &str,
        table: &[Entry],
        file: Option<(String, Loc)>,
        inputs: Vec<(String, Loc, Ref)>,
        weights: &HashMap<String, WeightsRef>,
    ) {
        let id_loc = tv::entry(table, "type").map(|e| e.value.loc.clone());
        let Some((file, file_loc)) = file else {
            self.diags.push(
                Diagnostic::error(format!(
                    "node `{flat_id}` of type \"graph\" needs `file = \"other.toml\"`"
                ))
                .at_opt(id_loc.and_then(|l| l.pair())),
            );
            return;
        };
        for key in ["device", "weights"] {
            if let Some(e) = tv::entry(table, key) {
                self.diags.push(
                    Diagnostic::error(format!("node `{flat_id}`: `{key}` cannot be set on a subgraph node"))
                        .at_opt(e.key_loc.pair())
                        .help(format!("set `{key}` on the nodes inside the subgraph file, or make it one of its [params]")),
                );
            }
        }
        let path = parent.dir.join(&file);
        let canonical = path.canonicalize().unwrap_or_else(|_| path.clone());
        if self.stack.contains(&canonical) {
            self.diags.push(
                Diagnostic::error(format!("subgraph `{file}` includes itself"))
                    .at_opt(file_loc.pair())
                    .note(
                        "a graph file may not instantiate itself, directly or through other files",
                    ),
            );
            return;
        }
        let Some(child) = self.parse_file(&path, Some(&file_loc)) else {
            return;
        };
        self.stack.push(canonical);

        let overrides: Vec<Entry> = table
            .iter()
            .filter(|e| e.key != "file" && !RESERVED_NODE_KEYS.contains(&e.key.as_str()))
            .cloned()
            .collect();
        let child_prefix = format!("{flat_id}/");
        // Bind the subgraph's declared inputs to the parent's sources.
        let declared: Vec<&str> = child.inputs.iter().map(|i| i.name.as_str()).collect();
        let mut bound = HashSet::new();
        for (port, port_loc, source) in inputs {
            match child.inputs.iter().find(|i| i.name == port) {
                Some(decl) => {
                    bound.insert(port.clone());
                    let key = (format!("{child_prefix}input"), port.clone());
                    let alias = Alias {
                        target: source,
                        declared_type: Some((decl.ty.clone(), port_loc)),
                    };
                    self.out.aliases.insert(key, alias);
                }
                None => {
                    let d = Diagnostic::error(format!(
                        "node `{flat_id}`: subgraph `{file}` has no input `{port}`"
                    ))
                    .at_opt(port_loc.pair())
                    .note(if declared.is_empty() {
                        "it declares no [graph.inputs]".to_string()
                    } else {
                        format!("its inputs: {}", declared.join(", "))
                    });
                    self.diags.push(did_you_mean(d, &port, &declared));
                }
            }
        }
        for decl in &child.inputs {
            if !bound.contains(&decl.name) {
                self.diags.push(
                    Diagnostic::error(format!(
                        "node `{flat_id}`: subgraph input `{}` ({}) is not connected",
                        decl.name, decl.ty
                    ))
                    .at_opt(id_loc.as_ref().and_then(Loc::pair))
                    .help(format!(
                        "add `inputs = {{ {} = \"node.port\" }}`",
                        decl.name
                    )),
                );
            }
        }
        self.out.subgraphs.insert(
            flat_id.to_string(),
            child.outputs.iter().map(|o| o.key.clone()).collect(),
        );
        self.instantiate(&child, &child_prefix, &overrides, weights);
        self.stack.pop();
    }

    /// `[plugins] paths = ["lib.so", ...]`, resolved relative to the file.
    fn plugins(&mut self, raw: &RawGraph, params: &HashMap<String, Tv>) {
        for e in &raw.plugins {
            if e.key != "paths" {
                let d = Diagnostic::error(format!("unknown key `{}` in [plugins]", e.key))
                    .at_opt(e.key_loc.pair())
                    .note("[plugins] has one key, `paths = [\"libmyplugin.so\", ...]`");
                self.diags.push(did_you_mean(d, &e.key, &["paths"]));
                continue;
            }
            let value = self.subst(&e.value, params);
            let TvKind::Array(items) = &value.kind else {
                self.diags.push(
                    Diagnostic::error(format!(
                        "`plugins.paths` must be an array of strings, found {}",
                        value.kind_name()
                    ))
                    .at_opt(value.loc.pair()),
                );
                continue;
            };
            for item in items {
                match item.as_str() {
                    Some(p) if !p.is_empty() => self.out.plugins.push(PluginRef {
                        path: normalize(&raw.dir.join(p)),
                        loc: item.loc.clone(),
                    }),
                    _ => self.diags.push(
                        Diagnostic::error(format!(
                            "a plugin path must be a non-empty string, found {}",
                            if item.as_str().is_some() {
                                "\"\""
                            } else {
                                item.kind_name()
                            }
                        ))
                        .at_opt(item.loc.pair()),
                    ),
                }
            }
        }
    }

    /// The graph's parameter values: declared defaults, replaced by overrides
    /// of a compatible type.
    fn param_values(&mut self, raw: &RawGraph, overrides: &[Entry]) -> HashMap<String, Tv> {
        let mut values: HashMap<String, Tv> = raw
            .params
            .iter()
            .map(|e| (e.key.clone(), e.value.clone()))
            .collect();
        let names: Vec<&str> = raw.params.iter().map(|e| e.key.as_str()).collect();
        for o in overrides {
            let Some(default) = values.get(&o.key) else {
                let d = Diagnostic::error(format!(
                    "unknown parameter `{}` for subgraph `{}`",
                    o.key, raw.name
                ))
                .at_opt(o.key_loc.pair())
                .note(if names.is_empty() {
                    "the subgraph declares no [params]".to_string()
                } else {
                    format!("its parameters: {}", names.join(", "))
                });
                self.diags.push(did_you_mean(d, &o.key, &names));
                continue;
            };
            let kind = match (&default.kind, &o.value.kind) {
                (TvKind::Float(_), TvKind::Int(i)) => Some(TvKind::Float(*i as f64)),
                (TvKind::Str(_), TvKind::Int(_) | TvKind::Float(_) | TvKind::Bool(_)) => {
                    Some(TvKind::Str(o.value.to_string()))
                }
                (a, b) if std::mem::discriminant(a) == std::mem::discriminant(b) => Some(b.clone()),
                _ => None,
            };
            match kind {
                Some(kind) => {
                    let loc = if o.value.loc.file == usize::MAX {
                        default.loc.clone()
                    } else {
                        o.value.loc.clone()
                    };
                    values.insert(o.key.clone(), Tv { kind, loc });
                }
                None => {
                    let what = if o.value.loc.file == usize::MAX {
                        format!("--set {}={}", o.key, o.value)
                    } else {
                        format!("parameter `{}`", o.key)
                    };
                    self.diags.push(
                        Diagnostic::error(format!(
                            "{what}: expected {} like the default in [params], found {}",
                            default.kind_name(),
                            o.value.kind_name()
                        ))
                        .at_opt(if o.value.loc.file == usize::MAX {
                            default.loc.pair()
                        } else {
                            o.value.loc.pair()
                        })
                        .label("type taken from here"),
                    );
                }
            }
        }
        values
    }

    fn weights_scope(
        &mut self,
        raw: &RawGraph,
        params: &HashMap<String, Tv>,
        parent: &HashMap<String, WeightsRef>,
    ) -> HashMap<String, WeightsRef> {
        let mut scope = HashMap::new();
        for w in &raw.weights {
            let Some(table) = w.value.as_table() else {
                self.diags.push(
                    Diagnostic::error(format!("`weights.{}` must be a table with `path`", w.key))
                        .at_opt(w.key_loc.pair()),
                );
                continue;
            };
            let path_tv = tv::entry(table, "path").map(|e| self.subst(&e.value, params));
            match path_tv
                .as_ref()
                .and_then(|p| p.as_str().map(|s| (s.to_string(), p.loc.clone())))
            {
                Some((p, _)) if p.is_empty() => {
                    // No checkpoint: nodes start from random initialisation
                    // (smoke runs and tests before a model exists).
                    scope.insert(
                        w.key.clone(),
                        WeightsRef {
                            resource: w.key.clone(),
                            path: PathBuf::new(),
                            prefix: String::new(),
                        },
                    );
                }
                Some((p, loc)) => {
                    let path = raw.dir.join(&p);
                    if !path.is_file() && !parent.contains_key(&w.key) {
                        self.diags.push(
                            Diagnostic::error(format!(
                                "weights `{}`: file `{}` not found",
                                w.key,
                                path.display()
                            ))
                            .at_opt(loc.pair())
                            .label("resolved relative to this graph file"),
                        );
                    }
                    scope.insert(
                        w.key.clone(),
                        WeightsRef {
                            resource: w.key.clone(),
                            path,
                            prefix: String::new(),
                        },
                    );
                }
                None => self.diags.push(
                    Diagnostic::error(format!(
                        "`weights.{}` needs `path = \"checkpoint.pth\"`",
                        w.key
                    ))
                    .at_opt(w.key_loc.pair()),
                ),
            }
            for e in table.iter().filter(|e| e.key != "path") {
                self.diags.push(
                    Diagnostic::error(format!("unknown key `{}` in [weights.{}]", e.key, w.key))
                        .at_opt(e.key_loc.pair())
                        .note("a weights resource has one key, `path`"),
                );
            }
        }
        // The parent's resources win: a graph used as a subgraph runs with
        // the weights its user gives it.
        for (k, v) in parent {
            scope.insert(k.clone(), v.clone());
        }
        scope
    }

    /// Replace `${name}` in strings (recursively in arrays and tables). A
    /// string that is exactly `${name}` takes the parameter's typed value.
    fn subst(&mut self, value: &Tv, params: &HashMap<String, Tv>) -> Tv {
        match &value.kind {
            TvKind::Str(s) if s.contains("${") => {
                if let Some(name) = s.strip_prefix("${").and_then(|r| r.strip_suffix('}'))
                    && !name.contains('}')
                {
                    return match params.get(name) {
                        Some(p) => Tv {
                            kind: p.kind.clone(),
                            loc: value.loc.clone(),
                        },
                        None => {
                            self.unknown_param(name, &value.loc, params);
                            value.clone()
                        }
                    };
                }
                let mut out = String::new();
                let mut rest = s.as_str();
                while let Some(start) = rest.find("${") {
                    out.push_str(&rest[..start]);
                    let after = &rest[start + 2..];
                    match after.find('}') {
                        Some(end) => {
                            let name = &after[..end];
                            match params.get(name) {
                                Some(p) => out.push_str(&p.to_string()),
                                None => {
                                    self.unknown_param(name, &value.loc, params);
                                    out.push_str(&rest[start..start + 3 + end]);
                                }
                            }
                            rest = &after[end + 1..];
                        }
                        None => {
                            self.diags.push(
                                Diagnostic::error("unterminated `${` in string")
                                    .at_opt(value.loc.pair())
                                    .help("write `${name}` to use a parameter"),
                            );
                            out.push_str(&rest[start..]);
                            rest = "";
                        }
                    }
                }
                out.push_str(rest);
                Tv {
                    kind: TvKind::Str(out),
                    loc: value.loc.clone(),
                }
            }
            TvKind::Array(items) => Tv {
                kind: TvKind::Array(items.iter().map(|i| self.subst(i, params)).collect()),
                loc: value.loc.clone(),
            },
            TvKind::Table(entries) => Tv {
                kind: TvKind::Table(self.subst_entries(entries, params)),
                loc: value.loc.clone(),
            },
            _ => value.clone(),
        }
    }

    /// [`Self::subst`] on every value of a table.
    fn subst_entries(&mut self, entries: &[Entry], params: &HashMap<String, Tv>) -> Vec<Entry> {
        entries
            .iter()
            .map(|e| Entry {
                key: e.key.clone(),
                key_loc: e.key_loc.clone(),
                value: self.subst(&e.value, params),
            })
            .collect()
    }

    fn unknown_param(&mut self, name: &str, loc: &Loc, params: &HashMap<String, Tv>) {
        let mut names: Vec<&str> = params.keys().map(String::as_str).collect();
        names.sort();
        let d = Diagnostic::error(format!("unknown parameter `${{{name}}}`"))
            .at_opt(loc.pair())
            .note(if names.is_empty() {
                "the graph declares no [params]".to_string()
            } else {
                format!("declared in [params]: {}", names.join(", "))
            });
        self.diags.push(did_you_mean(d, name, &names));
    }

    fn parse_ref(&mut self, value: &Tv, scope: &str, what: &str) -> Option<Ref> {
        let Some(s) = value.as_str() else {
            self.diags.push(
                Diagnostic::error(format!(
                    "{what}: expected a string \"node.port\", found {}",
                    value.kind_name()
                ))
                .at_opt(value.loc.pair()),
            );
            return None;
        };
        match s.split_once('.') {
            Some((node, port)) if !node.is_empty() && !port.is_empty() && !port.contains('.') => {
                Some(Ref {
                    scope: scope.to_string(),
                    node: node.to_string(),
                    port: port.to_string(),
                    loc: value.loc.clone(),
                })
            }
            _ => {
                self.diags.push(
                    Diagnostic::error(format!("{what}: expected \"node.port\", found \"{s}\""))
                        .at_opt(value.loc.pair())
                        .help("name the source node and its output port, e.g. \"scene.views\""),
                );
                None
            }
        }
    }
}
