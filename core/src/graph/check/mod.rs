//! Checking a flattened graph against the registry: node types and
//! parameters, devices and weights, edges and port types, cycles, and the
//! per-view / scene-level rate of every node.

use std::collections::HashMap;
use std::path::Path;

use super::load::{Alias, FlatNode, Flattened, RESERVED_NODE_KEYS, Ref};
use super::tv::{Loc, Tv, TvKind};
use super::{Edge, Graph, GraphNode, Rate};
use crate::device::DeviceChoice;
use crate::diag::{Diagnostic, Diagnostics};
use crate::node::{NodeKind, ParamSpec};
use crate::param::{ParamType, ParamValue, Params, PathKind, quoted_list};
use crate::registry::Registry;

mod order;
mod params;
use order::*;
use params::*;

/// An input of a node waiting to be resolved: port, where, reference.
type PendingInput = (String, Loc, Ref);
/// A name and where it is written.
type NamedLoc = (String, Loc);

pub fn check(flat: Flattened, registry: &Registry, diags: &mut Diagnostics) -> Option<Graph> {
    let mut nodes = Vec::new();
    let mut index: HashMap<String, usize> = HashMap::new();
    let mut pending_inputs: Vec<(usize, Vec<PendingInput>)> = Vec::new();
    // Where each node's parameter values are written, for its own rules.
    let mut param_locs: Vec<HashMap<String, Loc>> = Vec::new();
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
            let d = d.did_you_mean(&type_name, &type_names);
            diags.push(d.note("`mvsflow nodes` lists every node type"));
            continue;
        };
        let desc = reg.descriptor.clone();
        let params = check_params(&fnode, &desc.params, &desc.name, diags);
        let device = check_device(&fnode, desc.gpu, registry, diags);
        let weights = check_weights(&fnode, desc.weights, diags);
        let weights_loc = fnode.weights.as_ref().map(|(_, loc)| loc.clone());
        let i = nodes.len();
        param_locs.push(
            fnode
                .params
                .iter()
                .map(|e| (e.key.clone(), e.value.loc.clone()))
                .collect(),
        );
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
                diags.push(d.did_you_mean(&port, &names));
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

    if !diags.has_errors() {
        check_node_rules(&nodes, &edges, &param_locs, diags);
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
    let train = flat.train.as_ref().map(|t| check_train(t, registry, diags));
    if diags.has_errors() {
        return None;
    }
    Some(Graph {
        train,
        gpu: registry.gpu_provider(),
        name: flat.name,
        description: flat.description,
        report: flat.report,
        nodes,
        edges,
        order,
    })
}

/// Each node type's own rules ([`NodeFactory::validate`]), at the value of
/// the parameter they name.
fn check_node_rules(
    nodes: &[GraphNode],
    edges: &[Edge],
    param_locs: &[HashMap<String, Loc>],
    diags: &mut Diagnostics,
) {
    for (i, node) in nodes.iter().enumerate() {
        let upstream = edges
            .iter()
            .filter(|e| e.to == i)
            .map(|e| crate::node::Upstream {
                port: &e.to_port,
                node_id: &nodes[e.from].id,
                type_name: &nodes[e.from].type_name,
                params: &nodes[e.from].params,
            })
            .collect();
        let ctx = crate::node::ValidateCtx {
            node_id: &node.id,
            upstream,
        };
        for problem in node.factory.validate(&node.params, &ctx) {
            let loc = problem
                .param
                .as_ref()
                .and_then(|p| param_locs[i].get(p))
                .unwrap_or(&node.loc);
            let what = match &problem.param {
                Some(p) => format!("node `{}`, parameter `{p}`", node.id),
                None => format!("node `{}`", node.id),
            };
            let mut d =
                Diagnostic::error(format!("{what}: {}", problem.message)).at_opt(loc.pair());
            if let Some(h) = problem.help {
                d = d.help(h);
            }
            diags.push(d);
        }
    }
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
                diags.push(d.did_you_mean(&r.port, &names));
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
            diags.push(d.did_you_mean(&r.port, &names));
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
        diags.push(d.did_you_mean(&r.node, &ids));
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
