//! Checking a flattened graph against the registry: node types and
//! parameters, devices and weights, edges and port types, cycles, and the
//! per-view / scene-level rate of every node.

use std::collections::HashMap;
use std::path::Path;

use super::load::{Alias, FlatNode, Flattened, RESERVED_NODE_KEYS, Ref, suggest};
use super::tv::{Loc, Tv, TvKind};
use super::{Edge, Graph, GraphNode, Rate};
use crate::device::{self, DeviceChoice};
use crate::diag::{Diagnostic, Diagnostics};
use crate::node::{NodeKind, ParamSpec};
use crate::param::{ParamType, ParamValue, Params, PathKind, quoted_list};
use crate::registry::Registry;

/// An input of a node waiting to be resolved: port, where, reference.
type PendingInput = (String, Loc, Ref);
/// A name and where it is written.
type NamedLoc = (String, Loc);

fn did_you_mean(d: Diagnostic, name: &str, candidates: &[&str]) -> Diagnostic {
    match suggest(name, candidates.iter().copied()) {
        Some(s) => d.help(format!("did you mean `{s}`?")),
        None => d,
    }
}

pub fn check(flat: Flattened, registry: &Registry, diags: &mut Diagnostics) -> Option<Graph> {
    let mut nodes = Vec::new();
    let mut index: HashMap<String, usize> = HashMap::new();
    let mut pending_inputs: Vec<(usize, Vec<PendingInput>)> = Vec::new();
    let type_names: Vec<&str> = registry.names().collect();

    let mut flat = flat;
    let flat_nodes = std::mem::take(&mut flat.nodes);
    for fnode in flat_nodes {
        let Some((type_name, type_loc)) = fnode.type_name.clone() else {
            continue;
        };
        let Some(reg) = registry.get(&type_name) else {
            let d = Diagnostic::error(format!(
                "node `{}`: unknown node type `{type_name}`",
                fnode.id
            ))
            .at_opt(type_loc.pair())
            .label("not in the registry");
            let d = did_you_mean(d, &type_name, &type_names);
            diags.push(d.note("`mvsflow nodes` lists every node type"));
            continue;
        };
        let desc = reg.descriptor.clone();
        let params = check_params(&fnode, &desc.params, &desc.name, diags);
        let device = check_device(&fnode, desc.gpu, diags);
        let weights = check_weights(&fnode, desc.weights, diags);
        let weights_loc = fnode.weights.as_ref().map(|(_, loc)| loc.clone());
        let i = nodes.len();
        index.insert(fnode.id.clone(), i);
        pending_inputs.push((i, fnode.inputs));
        nodes.push(GraphNode {
            id: fnode.id,
            type_name,
            descriptor: desc,
            factory: reg.factory.clone(),
            params,
            device,
            graph_dir: fnode.graph_dir,
            weights,
            weights_loc,
            loc: fnode.id_loc,
            type_loc,
            rate: Rate::Stream,
        });
    }

    // Edges: resolve every `node.port` through subgraph aliases.
    let mut edges = Vec::new();
    for (to, inputs) in pending_inputs {
        let mut connected = Vec::new();
        for (port, port_loc, source) in inputs {
            let to_node = &nodes[to];
            let Some(spec) = to_node.descriptor.input_spec(&port) else {
                let names: Vec<&str> = to_node
                    .descriptor
                    .inputs
                    .iter()
                    .map(|p| p.name.as_str())
                    .collect();
                let d = Diagnostic::error(format!(
                    "node `{}`: `{}` has no input port `{port}`",
                    to_node.id, to_node.type_name
                ))
                .at_opt(port_loc.pair())
                .note(if names.is_empty() {
                    "it has no inputs".to_string()
                } else {
                    format!("its inputs: {}", names.join(", "))
                });
                diags.push(did_you_mean(d, &port, &names));
                continue;
            };
            let what = format!("node `{}`, input `{port}`", to_node.id);
            let Some((from, from_port, declared)) =
                resolve(&source, &flat, &index, &nodes, &what, diags)
            else {
                connected.push(port.clone());
                continue;
            };
            connected.push(port.clone());
            let from_ty = match nodes[from].descriptor.output_spec(&from_port) {
                Some(s) => s.ty,
                None => continue,
            };
            for (ty, loc) in declared {
                if from_ty.0 != ty {
                    diags.push(
                        Diagnostic::error(format!(
                            "{what}: the subgraph input is declared as `{ty}`, but `{}.{from_port}` gives `{from_ty}`",
                            nodes[from].id
                        ))
                        .at_opt(loc.pair()),
                    );
                }
            }
            if !from_ty.feeds(spec.ty) {
                diags.push(
                    Diagnostic::error(format!(
                        "{what}: port type mismatch: `{}.{from_port}` gives `{from_ty}`, the input takes `{}`",
                        nodes[from].id, spec.ty
                    ))
                    .at_opt(source.loc.pair())
                    .label(format!("this is a {from_ty}")),
                );
                continue;
            }
            edges.push(Edge {
                from,
                from_port,
                to,
                to_port: port,
                loc: source.loc.clone(),
            });
        }
        let node = &nodes[to];
        for spec in &node.descriptor.inputs {
            if !spec.optional && !connected.contains(&spec.name) {
                diags.push(
                    Diagnostic::error(format!(
                        "node `{}`: required input `{}` ({}) is not connected",
                        node.id, spec.name, spec.ty
                    ))
                    .at_opt(node.loc.pair())
                    .help(format!(
                        "add `inputs = {{ {} = \"node.port\" }}`",
                        spec.name
                    )),
                );
            }
        }
    }

    let order = match topo_order(&nodes, &edges) {
        Ok(order) => order,
        Err(cycle) => {
            report_cycle(&cycle, &nodes, &edges, diags);
            return None;
        }
    };
    assign_rates(&mut nodes, &edges, &order, diags);
    if diags.has_errors() {
        return None;
    }
    let train = flat
        .train
        .as_ref()
        .map(|t| crate::train::TrainSettings::from_entries(t, diags));
    if diags.has_errors() {
        return None;
    }
    Some(Graph {
        train,
        name: flat.name,
        description: flat.description,
        nodes,
        edges,
        order,
    })
}

/// Follow `source` through subgraph aliases to a plain node's output port.
fn resolve(
    source: &Ref,
    flat: &Flattened,
    index: &HashMap<String, usize>,
    nodes: &[GraphNode],
    what: &str,
    diags: &mut Diagnostics,
) -> Option<(usize, String, Vec<NamedLoc>)> {
    let mut r = source.clone();
    let mut declared = Vec::new();
    for _ in 0..64 {
        let flat_id = format!("{}{}", r.scope, r.node);
        if let Some(&i) = index.get(&flat_id) {
            let desc = &nodes[i].descriptor;
            if desc.output_spec(&r.port).is_none() {
                let names: Vec<&str> = desc.outputs.iter().map(|p| p.name.as_str()).collect();
                let d = Diagnostic::error(format!(
                    "{what}: node `{}` ({}) has no output port `{}`",
                    nodes[i].id, nodes[i].type_name, r.port
                ))
                .at_opt(r.loc.pair())
                .note(if names.is_empty() {
                    "it has no outputs".to_string()
                } else {
                    format!("its outputs: {}", names.join(", "))
                });
                diags.push(did_you_mean(d, &r.port, &names));
                return None;
            }
            return Some((i, r.port, declared));
        }
        if let Some(Alias {
            target,
            declared_type,
        }) = flat.aliases.get(&(flat_id.clone(), r.port.clone()))
        {
            if let Some(d) = declared_type {
                declared.push(d.clone());
            }
            r = target.clone();
            continue;
        }
        if let Some(outputs) = flat.subgraphs.get(&flat_id) {
            let names: Vec<&str> = outputs.iter().map(String::as_str).collect();
            let d = Diagnostic::error(format!(
                "{what}: subgraph node `{flat_id}` has no output `{}`",
                r.port
            ))
            .at_opt(r.loc.pair())
            .note(format!("its [graph.outputs]: {}", names.join(", ")));
            diags.push(did_you_mean(d, &r.port, &names));
            return None;
        }
        if r.node == "input" {
            // An input of a subgraph that was never bound (reported there), or
            // of a top-level graph (reported at load).
            return None;
        }
        if flat.nodes_with_errors(&flat_id) {
            return None;
        }
        let ids: Vec<&str> = flat
            .scope_ids
            .get(&r.scope)
            .map(|v| v.iter().map(String::as_str).collect())
            .unwrap_or_default();
        let d = Diagnostic::error(format!("{what}: unknown source node `{}`", r.node))
            .at_opt(r.loc.pair())
            .label("no node with this id");
        diags.push(did_you_mean(d, &r.node, &ids));
        return None;
    }
    diags.push(
        Diagnostic::error(format!(
            "{what}: subgraph inputs and outputs refer to each other in a loop"
        ))
        .at_opt(r.loc.pair()),
    );
    None
}

impl Flattened {
    /// Whether `flat_id` names a node that exists but failed its own checks
    /// (so a reference to it should not add an "unknown node" error).
    fn nodes_with_errors(&self, flat_id: &str) -> bool {
        self.scope_ids
            .iter()
            .any(|(scope, ids)| ids.iter().any(|id| format!("{scope}{id}") == flat_id))
    }
}

fn check_params(
    node: &FlatNode,
    specs: &[ParamSpec],
    type_name: &str,
    diags: &mut Diagnostics,
) -> Params {
    let mut params = Params::new();
    for e in &node.params {
        let Some(spec) = specs.iter().find(|s| s.name == e.key) else {
            let mut names: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
            names.extend(RESERVED_NODE_KEYS.iter());
            let d = Diagnostic::error(format!(
                "node `{}`: unknown parameter `{}` for `{type_name}`",
                node.id, e.key
            ))
            .at_opt(e.key_loc.pair());
            let params_list: Vec<&str> = specs.iter().map(|s| s.name.as_str()).collect();
            let d = did_you_mean(d, &e.key, &names);
            diags.push(d.note(if params_list.is_empty() {
                format!("`{type_name}` has no parameters")
            } else {
                format!("its parameters: {}", params_list.join(", "))
            }));
            continue;
        };
        if e.value
            .as_str()
            .is_some_and(|s| s.starts_with("${") && s.ends_with('}'))
        {
            // An unknown `${param}`: already reported where it was substituted.
            continue;
        }
        if let Some(v) = convert(&e.value, spec, &node.id, &node.graph_dir, diags) {
            params.insert(&spec.name, v);
        }
    }
    for spec in specs {
        if params.get(&spec.name).is_some() || node.params.iter().any(|e| e.key == spec.name) {
            continue;
        }
        match &spec.default {
            Some(d) => params.insert(&spec.name, d.clone()),
            None => diags.push(
                Diagnostic::error(format!(
                    "node `{}`: missing required parameter `{}` ({})",
                    node.id, spec.name, spec.ty
                ))
                .at_opt(node.id_loc.pair())
                .note(format!("`{}`: {}", spec.name, spec.doc)),
            ),
        }
    }
    params
}

fn convert(
    v: &Tv,
    spec: &ParamSpec,
    node: &str,
    graph_dir: &Path,
    diags: &mut Diagnostics,
) -> Option<ParamValue> {
    let name = &spec.name;
    let mismatch = |diags: &mut Diagnostics| {
        diags.push(
            Diagnostic::error(format!(
                "node `{node}`: parameter `{name}` expects {}, found {}",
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
                        "node `{node}`: parameter `{name}` = {x} is out of range {}",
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
                    "node `{node}`: parameter `{name}` must be one of {}, found \"{s}\"",
                    quoted_list(choices)
                ))
                .at_opt(v.loc.pair());
                diags.push(did_you_mean(d, s, &names));
                None
            }
        }
        (ParamType::Path { path: kind }, TvKind::Str(s)) => {
            if s.is_empty() || *kind == PathKind::Output {
                return Some(ParamValue::Path(s.into()));
            }
            let p = graph_dir.join(s);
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
                        "node `{node}`: parameter `{name}`: {what} `{}` {found}",
                        p.display()
                    ))
                    .at_opt(v.loc.pair())
                    .label("paths resolve relative to the graph file"),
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
                            "node `{node}`: parameter `{name}` expects a list of strings, found {} in it",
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
                        "node `{node}`: `{name}` entries must be among {}, found \"{s}\"",
                        quoted_list(c)
                    ))
                    .at_opt(item.loc.pair());
                    diags.push(did_you_mean(d, s, &names));
                    return None;
                }
                out.push(s.to_string());
            }
            if out.is_empty() {
                diags.push(
                    Diagnostic::error(format!("node `{node}`: `{name}` must not be empty"))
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

fn article(t: &ParamType) -> String {
    match t {
        ParamType::Int => "an integer".into(),
        ParamType::Enum { .. } | ParamType::StrList { .. } | ParamType::FloatList => t.to_string(),
        other => format!("a {other}"),
    }
}

fn check_device(node: &FlatNode, has_gpu: bool, diags: &mut Diagnostics) -> DeviceChoice {
    let Some((name, loc)) = &node.device else {
        return DeviceChoice::Auto;
    };
    let Some(choice) = DeviceChoice::parse(name) else {
        let d = Diagnostic::error(format!(
            "node `{}`: device must be \"auto\", \"cpu\" or \"gpu\", found \"{name}\"",
            node.id
        ))
        .at_opt(loc.pair());
        diags.push(did_you_mean(d, name, &DeviceChoice::NAMES));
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
        } else if let Err(why) = device::gpu() {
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

fn check_weights(
    node: &FlatNode,
    takes: bool,
    diags: &mut Diagnostics,
) -> Option<super::WeightsRef> {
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
        Some(w) => Some(super::WeightsRef {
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
            diags.push(did_you_mean(d, resource, &names));
            None
        }
    }
}

/// Topological order (Kahn's algorithm on petgraph, stable by declaration
/// order), or the nodes of one cycle.
fn topo_order(nodes: &[GraphNode], edges: &[Edge]) -> Result<Vec<usize>, Vec<usize>> {
    let mut g = petgraph::graph::DiGraph::<usize, ()>::new();
    let ix: Vec<_> = (0..nodes.len()).map(|i| g.add_node(i)).collect();
    for e in edges {
        g.update_edge(ix[e.from], ix[e.to], ());
    }
    match petgraph::algo::toposort(&g, None) {
        Ok(order) => Ok(order.into_iter().map(|n| g[n]).collect()),
        Err(cycle) => Err(find_cycle(&g, cycle.node_id())),
    }
}

fn find_cycle(
    g: &petgraph::graph::DiGraph<usize, ()>,
    start: petgraph::graph::NodeIndex,
) -> Vec<usize> {
    // The strongly connected component of `start` holds a cycle through it;
    // walk a shortest path back to `start` by BFS inside it.
    let sccs = petgraph::algo::tarjan_scc(g);
    let comp = sccs
        .into_iter()
        .find(|c| c.contains(&start))
        .unwrap_or_default();
    let mut prev = HashMap::new();
    let mut queue = std::collections::VecDeque::from([start]);
    while let Some(n) = queue.pop_front() {
        for m in g.neighbors(n) {
            if !comp.contains(&m) || prev.contains_key(&m) {
                continue;
            }
            prev.insert(m, n);
            if m == start {
                let mut path = vec![g[start]];
                let mut cur = n;
                while cur != start {
                    path.push(g[cur]);
                    cur = prev[&cur];
                }
                path.push(g[start]);
                path.reverse();
                return path;
            }
            queue.push_back(m);
        }
    }
    vec![g[start], g[start]]
}

fn report_cycle(cycle: &[usize], nodes: &[GraphNode], edges: &[Edge], diags: &mut Diagnostics) {
    let names: Vec<String> = cycle
        .iter()
        .map(|&i| format!("`{}`", nodes[i].id))
        .collect();
    let first = cycle[0];
    let mut d = Diagnostic::error(format!("the graph has a cycle: {}", names.join(" -> ")))
        .at_opt(nodes[first].loc.pair())
        .label("the cycle starts here")
        .note("a graph must be acyclic: every value flows from sources to sinks");
    for w in cycle.windows(2) {
        if let Some(e) = edges.iter().find(|e| e.from == w[0] && e.to == w[1]) {
            d = d.note(format!(
                "`{}.{}` feeds `{}` input `{}`",
                nodes[e.from].id, e.from_port, nodes[e.to].id, e.to_port
            ));
        }
    }
    diags.push(d);
}

/// Per-view or scene-level: sources stream, gathers produce one value, and a
/// per-item node streams when any input streams. A streaming node may not
/// read a value that exists only after a gather has seen every view.
fn assign_rates(nodes: &mut [GraphNode], edges: &[Edge], order: &[usize], diags: &mut Diagnostics) {
    let mut after_gather = vec![false; nodes.len()];
    for &i in order {
        let incoming: Vec<&Edge> = edges.iter().filter(|e| e.to == i).collect();
        let any_stream = incoming.iter().any(|e| nodes[e.from].rate == Rate::Stream);
        let post = incoming
            .iter()
            .any(|e| after_gather[e.from] || nodes[e.from].descriptor.kind == NodeKind::Gather);
        let rate = match nodes[i].descriptor.kind {
            NodeKind::Source => Rate::Stream,
            NodeKind::Gather => {
                if !any_stream && !incoming.is_empty() {
                    diags.push(
                        Diagnostic::error(format!(
                            "gather node `{}` has no per-view input",
                            nodes[i].id
                        ))
                        .at_opt(nodes[i].loc.pair())
                        .note(
                            "a gather node collects a per-view value from every view of the scene",
                        ),
                    );
                }
                Rate::Once
            }
            NodeKind::Map if any_stream => Rate::Stream,
            NodeKind::Map => Rate::Once,
        };
        if rate == Rate::Stream && post {
            let e = incoming.iter().find(|e| {
                after_gather[e.from] || nodes[e.from].descriptor.kind == NodeKind::Gather
            });
            if let Some(e) = e {
                diags.push(
                    Diagnostic::error(format!(
                        "node `{}` runs per view, but input `{}` comes from `{}`, which exists only after every view was gathered",
                        nodes[i].id, e.to_port, nodes[e.from].id
                    ))
                    .at_opt(e.loc.pair())
                    .help("feed it from per-view nodes, or make the consumer run after the gather on scene-level values only"),
                );
            }
        }
        after_gather[i] = post || nodes[i].descriptor.kind == NodeKind::Gather;
        nodes[i].rate = rate;
    }
}
