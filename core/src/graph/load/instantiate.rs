//! Instantiating a graph's nodes under a prefix: plain nodes, subgraph nodes (`type = "graph"`) inlined with their parameters and aliases, and the plugins a graph names.

use super::*;

impl Loader<'_> {
    /// Add the nodes of `raw` under `prefix`, with parameter overrides and
    /// the weights resources visible from the parent.
    pub(super) fn instantiate(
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

    pub(super) fn instantiate_subgraph(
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
                    self.diags.push(d.did_you_mean(&port, &declared));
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
    pub(super) fn plugins(&mut self, raw: &RawGraph, params: &HashMap<String, Tv>) {
        for e in &raw.plugins {
            if e.key != "paths" {
                let d = Diagnostic::error(format!("unknown key `{}` in [plugins]", e.key))
                    .at_opt(e.key_loc.pair())
                    .note("[plugins] has one key, `paths = [\"libmyplugin.so\", ...]`");
                self.diags.push(d.did_you_mean(&e.key, &["paths"]));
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
}
