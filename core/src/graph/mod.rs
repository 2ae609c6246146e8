//! The graph language: TOML files with `[graph]`, `[params]`,
//! `[weights.NAME]` and `[nodes.ID]` tables, flattened (subgraphs
//! inlined) and validated against the registry before anything runs.
//! See the README section "Writing a graph" for the language itself.

mod check;
pub(crate) mod load;
pub(crate) mod tv;

use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use crate::diag::suggest;
pub use load::WeightsRef;
pub use tv::Loc;

use crate::device::DeviceChoice;
use crate::diag::{Diagnostic, Diagnostics, SourceMap};
use crate::node::{NodeDescriptor, NodeFactory};
use crate::param::Params;
use crate::registry::Registry;

/// Whether a node runs once per item (view) or once per scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rate {
    Stream,
    Once,
}

/// A validated, flattened graph.
pub struct Graph {
    pub name: String,
    pub description: String,
    /// Whether a run writes `report.html` (`[graph] report = false` turns
    /// it off).
    pub report: bool,
    pub nodes: Vec<GraphNode>,
    pub edges: Vec<Edge>,
    /// Node indices in topological order.
    pub order: Vec<usize>,
    /// The `[train]` table, validated against the executor's keys and the
    /// registry's trainer, when the graph has one (`mvsflow train`).
    pub train: Option<Params>,
    /// The GPU of the registry the graph was checked against.
    pub gpu: Arc<dyn crate::device::GpuProvider>,
}

pub struct GraphNode {
    /// Flat id (`net1/fnet` inside subgraph node `net1`).
    pub id: String,
    pub type_name: String,
    pub descriptor: NodeDescriptor,
    pub factory: Arc<dyn NodeFactory>,
    pub params: Params,
    pub device: DeviceChoice,
    /// Directory of the file that declared the node.
    pub graph_dir: PathBuf,
    pub weights: Option<WeightsRef>,
    /// Where `weights = "..."` is written.
    pub weights_loc: Option<Loc>,
    pub loc: Loc,
    pub type_loc: Loc,
    pub rate: Rate,
}

#[derive(Clone, Debug)]
pub struct Edge {
    pub from: usize,
    pub from_port: String,
    pub to: usize,
    pub to_port: String,
    pub loc: Loc,
}

/// The result of reading a graph: the sources (for rendering diagnostics),
/// every diagnostic, and the graph when there was no error.
pub struct Loaded {
    pub sources: SourceMap,
    pub diagnostics: Diagnostics,
    pub graph: Option<Graph>,
}

fn load_plugins(
    plugins: &[load::PluginRef],
    registry: &Registry,
    diagnostics: &mut Diagnostics,
) -> Registry {
    let mut registry = registry.clone();
    for p in plugins {
        // A plugin is native code with the user's rights: say which one a
        // graph file brings in before it runs.
        if p.path.is_file() {
            tracing::warn!(
                "loading plugin `{}`, named by the graph's [plugins] (native code that runs with your rights)",
                p.path.display()
            );
        }
        if let Err(e) = crate::plugin::load_plugin(&mut registry, &p.path) {
            let d = Diagnostic::error(e.to_string()).at_opt(p.loc.pair());
            diagnostics.push(match e {
                crate::plugin::PluginError::NotFound { .. } => {
                    d.label("resolved relative to this graph file").help(
                        "build the plugin (`cargo build --release` in its crate) or fix the path",
                    )
                }
                _ => d.label("plugin loaded from here"),
            });
        }
    }
    registry
}

/// Every node that reads a checkpoint is built once on the CPU, so a
/// checkpoint that does not fit the node (missing or unexpected keys,
/// shapes, unreadable file) is a validation error at its `weights` entry,
/// not a failure after a run has started.
fn check_checkpoints(graph: &Graph, diagnostics: &mut Diagnostics) {
    for n in &graph.nodes {
        let Some(weights) = &n.weights else { continue };
        if weights.path.as_os_str().is_empty() {
            continue; // random initialisation
        }
        // Resources of the check alone: what it loads is dropped with it.
        let resources = crate::resources::Resources::new();
        let ctx = crate::node::BuildCtx {
            node_id: &n.id,
            weights: Some(weights),
            graph_dir: &n.graph_dir,
            placement: &crate::device::Placement::Cpu,
            training: false,
            resources: &resources,
        };
        if let Err(e) = n.factory.build(&n.params, &ctx) {
            let loc = n.weights_loc.as_ref().unwrap_or(&n.loc);
            diagnostics.push(
                Diagnostic::error(format!(
                    "node `{}`: weights `{}` do not fit: {e}",
                    n.id, weights.resource
                ))
                .at_opt(loc.pair())
                .label("checkpoint does not fit this node"),
            );
        }
    }
}

/// Read, flatten and validate the graph at `path` with `--set` overrides.
pub fn load(path: &Path, sets: &[(String, String)], registry: &Registry) -> Loaded {
    let mut sources = SourceMap::new();
    let mut diagnostics = Diagnostics::default();
    let abs = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    let flat = load::Loader::new(&mut sources, &mut diagnostics).load_top(&abs, sets);
    // A graph's plugins extend a copy of the registry, for this graph only.
    let before = diagnostics.items.len();
    let with_plugins = flat
        .as_ref()
        .filter(|f| !f.plugins.is_empty())
        .map(|f| load_plugins(&f.plugins, registry, &mut diagnostics));
    let after = diagnostics.items.len();
    let registry = with_plugins.as_ref().unwrap_or(registry);
    let graph = flat.and_then(|f| check::check(f, registry, &mut diagnostics));
    if after > before {
        // Unknown node types are most likely those of the plugin that failed.
        for d in &mut diagnostics.items[after..] {
            if d.message.contains(": unknown node type `") {
                d.notes
                    .push("a plugin in [plugins] failed to load (see above)".into());
            }
        }
    }
    if let Some(g) = &graph
        && !diagnostics.has_errors()
    {
        check_checkpoints(g, &mut diagnostics);
    }
    diagnostics.sort();
    let graph = if diagnostics.has_errors() {
        None
    } else {
        graph
    };
    Loaded {
        sources,
        diagnostics,
        graph,
    }
}

/// A file or folder a graph reads or writes, and who names it.
#[derive(Clone, Debug, PartialEq)]
pub struct FileUse {
    /// `node.param`, or `[weights.NAME]`.
    pub by: String,
    pub path: PathBuf,
    pub kind: crate::param::PathKind,
}

impl Graph {
    /// Every file and folder the graph's nodes read (inputs as resolved,
    /// checkpoints) and write (relative to the run's output directory),
    /// in node order: what `mvsflow validate --files` shows before a
    /// stranger's graph runs.
    pub fn files(&self) -> Vec<FileUse> {
        use crate::param::{ParamType, ParamValue, PathKind};
        let mut out = Vec::new();
        let mut weights_seen = std::collections::HashSet::new();
        for n in &self.nodes {
            for spec in &n.descriptor.params {
                let ParamType::Path { path: kind } = spec.ty else {
                    continue;
                };
                if let Some(ParamValue::Path(p)) = n.params.get(&spec.name)
                    && !p.as_os_str().is_empty()
                {
                    out.push(FileUse {
                        by: format!("{}.{}", n.id, spec.name),
                        path: p.clone(),
                        kind,
                    });
                }
            }
            if let Some(w) = &n.weights
                && !w.path.as_os_str().is_empty()
                && weights_seen.insert(w.path.clone())
            {
                out.push(FileUse {
                    by: format!("[weights.{}]", w.resource),
                    path: w.path.clone(),
                    kind: PathKind::InputFile,
                });
            }
        }
        out
    }
}
