//! Parameters of a graph: declared defaults and overrides, `${name}` substitution, the weights resources in scope, and `node.port` references.

use super::*;

impl Loader<'_> {
    /// The graph's parameter values: declared defaults, replaced by overrides
    /// of a compatible type.
    pub(super) fn param_values(
        &mut self,
        raw: &RawGraph,
        overrides: &[Entry],
    ) -> HashMap<String, Tv> {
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
                self.diags.push(d.did_you_mean(&o.key, &names));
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
                        // Diagnostics point at the default; paths resolve
                        // where the value came from.
                        Loc {
                            base: o.value.loc.base.clone(),
                            ..default.loc.clone()
                        }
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

    pub(super) fn weights_scope(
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
                    let path = loc.base.as_deref().unwrap_or(&raw.dir).join(&p);
                    if !path.is_file() && !parent.contains_key(&w.key) {
                        self.diags.push(
                            Diagnostic::error(format!(
                                "weights `{}`: file `{}` not found",
                                w.key,
                                path.display()
                            ))
                            .at_opt(loc.pair())
                            .label(if loc.base.is_some() {
                                "given with --set: resolved relative to the current directory"
                            } else {
                                "resolved relative to this graph file"
                            }),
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
    pub(super) fn subst(&mut self, value: &Tv, params: &HashMap<String, Tv>) -> Tv {
        match &value.kind {
            TvKind::Str(s) if s.contains("${") => {
                if let Some(name) = s.strip_prefix("${").and_then(|r| r.strip_suffix('}'))
                    && !name.contains('}')
                {
                    return match params.get(name) {
                        Some(p) => Tv {
                            kind: p.kind.clone(),
                            loc: Loc {
                                base: p.loc.base.clone(),
                                ..value.loc.clone()
                            },
                        },
                        None => {
                            self.unknown_param(name, &value.loc, params);
                            value.clone()
                        }
                    };
                }
                let mut out = String::new();
                let mut rest = s.as_str();
                // A string that starts with a parameter is a path under it
                // when it is one: it resolves where that parameter's does.
                let mut base = None;
                while let Some(start) = rest.find("${") {
                    out.push_str(&rest[..start]);
                    let after = &rest[start + 2..];
                    match after.find('}') {
                        Some(end) => {
                            let name = &after[..end];
                            match params.get(name) {
                                Some(p) => {
                                    if out.is_empty() && start == 0 {
                                        base = p.loc.base.clone();
                                    }
                                    out.push_str(&p.to_string())
                                }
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
                    loc: Loc {
                        base,
                        ..value.loc.clone()
                    },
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
    pub(super) fn subst_entries(
        &mut self,
        entries: &[Entry],
        params: &HashMap<String, Tv>,
    ) -> Vec<Entry> {
        entries
            .iter()
            .map(|e| Entry {
                key: e.key.clone(),
                key_loc: e.key_loc.clone(),
                value: self.subst(&e.value, params),
            })
            .collect()
    }

    pub(super) fn unknown_param(&mut self, name: &str, loc: &Loc, params: &HashMap<String, Tv>) {
        let mut names: Vec<&str> = params.keys().map(String::as_str).collect();
        names.sort();
        let d = Diagnostic::error(format!("unknown parameter `${{{name}}}`"))
            .at_opt(loc.pair())
            .note(if names.is_empty() {
                "the graph declares no [params]".to_string()
            } else {
                format!("declared in [params]: {}", names.join(", "))
            });
        self.diags.push(d.did_you_mean(name, &names));
    }

    pub(super) fn parse_ref(&mut self, value: &Tv, scope: &str, what: &str) -> Option<Ref> {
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
