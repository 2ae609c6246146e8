//! Reading one graph file: TOML syntax, the top-level tables and the `[graph]` header, each checked with its location.

use super::*;

impl Loader<'_> {
    /// Read and structurally check one graph file.
    pub(super) fn parse_file(&mut self, path: &Path, from: Option<&Loc>) -> Option<RawGraph> {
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
            report: None,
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
                    self.diags.push(d.did_you_mean(other, &TOP_LEVEL_KEYS));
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

    pub(super) fn parse_header(&mut self, table: &[Entry], raw: &mut RawGraph) {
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
                ("report", TvKind::Bool(b)) => raw.report = Some(*b),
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
                    self.diags.push(d.did_you_mean(k, &GRAPH_KEYS));
                }
            }
        }
    }
}
