//! The registry of node types (built-in nodes and those plugins add), and
//! of the port types that cross the plugin boundary as tensors.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::codec::PortCodec;
use crate::device::{GpuProvider, WgpuProvider};
use crate::node::{NodeDescriptor, NodeFactory};
use crate::tensor::TensorPort;
use crate::train::TrainerSpec;

#[derive(Clone)]
pub struct RegisteredNode {
    pub descriptor: NodeDescriptor,
    pub factory: Arc<dyn NodeFactory>,
}

/// Cloning is cheap (descriptors and shared factories): a graph that loads
/// plugins extends a copy of the registry it was given. The GPU provider
/// travels with the registry, so copies share one GPU.
#[derive(Clone)]
pub struct Registry {
    nodes: BTreeMap<String, RegisteredNode>,
    tensor_ports: BTreeMap<&'static str, Arc<dyn TensorPort>>,
    codecs: BTreeMap<&'static str, Arc<dyn PortCodec>>,
    gpu: Arc<dyn GpuProvider>,
    trainer: TrainerSpec,
}

impl Default for Registry {
    fn default() -> Self {
        Registry {
            nodes: BTreeMap::new(),
            tensor_ports: BTreeMap::new(),
            codecs: BTreeMap::new(),
            gpu: Arc::new(WgpuProvider::default()),
            trainer: TrainerSpec::default(),
        }
    }
}

impl Registry {
    pub fn new() -> Self {
        Self::default()
    }

    /// The GPU that nodes placed on one share (wgpu's default adapter
    /// unless a node crate provides its own).
    pub fn gpu_provider(&self) -> Arc<dyn GpuProvider> {
        self.gpu.clone()
    }

    pub fn set_gpu_provider(&mut self, provider: Arc<dyn GpuProvider>) {
        self.gpu = provider;
    }

    /// The `[train]` keys of the trainer that `mvsflow train` uses, beside
    /// the executor's own ([`crate::train::TrainLoop`]).
    pub fn trainer(&self) -> &TrainerSpec {
        &self.trainer
    }

    pub fn set_trainer(&mut self, spec: TrainerSpec) {
        self.trainer = spec;
    }

    /// Add a node type. A second type under the same name replaces the first
    /// and is reported, since that is almost always a plugin clash.
    pub fn register(&mut self, factory: Arc<dyn NodeFactory>) {
        let descriptor = factory.descriptor();
        let name = descriptor.name.clone();
        if self.nodes.contains_key(&name) {
            tracing::warn!(node_type = %name, "node type registered twice; the later one wins");
        }
        self.nodes.insert(
            name,
            RegisteredNode {
                descriptor,
                factory,
            },
        );
    }

    pub fn get(&self, name: &str) -> Option<&RegisteredNode> {
        self.nodes.get(name)
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.nodes.keys().map(String::as_str)
    }

    pub fn descriptors(&self) -> impl Iterator<Item = &NodeDescriptor> {
        self.nodes.values().map(|n| &n.descriptor)
    }

    /// Let plugin ports of this type exchange values with the host as tensors.
    pub fn register_tensor_port(&mut self, port: Arc<dyn TensorPort>) {
        self.tensor_ports.insert(port.port_type().0, port);
    }

    pub fn tensor_port(&self, port_type: &str) -> Option<Arc<dyn TensorPort>> {
        self.tensor_ports.get(port_type).cloned()
    }

    /// Port types plugins may use, sorted.
    pub fn tensor_port_names(&self) -> impl Iterator<Item = &str> {
        self.tensor_ports.keys().copied()
    }

    /// Let values of this port type be stored on disk (the shard store of
    /// `--shard`/`--gather`).
    pub fn register_codec(&mut self, codec: Arc<dyn PortCodec>) {
        self.codecs.insert(codec.port_type().0, codec);
    }

    pub fn codec(&self, port_type: &str) -> Option<Arc<dyn PortCodec>> {
        self.codecs.get(port_type).cloned()
    }

    /// Port types that can be stored on disk (registered codecs and tensor
    /// ports), sorted.
    pub fn storable_port_names(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self
            .codecs
            .keys()
            .chain(self.tensor_ports.keys())
            .copied()
            .collect();
        v.sort();
        v.dedup();
        v
    }
}

impl Registry {
    /// The registry as a readable table (for `mvsflow nodes`).
    pub fn render_table(&self) -> String {
        let mut out = String::new();
        for d in self.descriptors() {
            out.push_str(&render_node_text(d));
            out.push('\n');
        }
        out
    }

    /// The registry as Markdown (the README's node reference is this text).
    pub fn render_markdown(&self) -> String {
        let mut out = String::new();
        for d in self.descriptors() {
            let origin = d
                .origin
                .as_ref()
                .map(|o| format!(", plugin `{o}`"))
                .unwrap_or_default();
            out.push_str(&format!(
                "### `{}` ({}{origin})\n\n{}\n\n",
                d.name, d.kind, d.doc
            ));
            let ports = |title: &str, ports: &[crate::node::PortSpec], out: &mut String| {
                if ports.is_empty() {
                    return;
                }
                out.push_str(&format!("{title}: "));
                let items: Vec<String> = ports
                    .iter()
                    .map(|p| {
                        format!(
                            "`{}`: {}{}",
                            p.name,
                            p.ty,
                            if p.optional { " (optional)" } else { "" }
                        )
                    })
                    .collect();
                out.push_str(&items.join(", "));
                out.push_str("\n\n");
            };
            ports("Inputs", &d.inputs, &mut out);
            ports("Outputs", &d.outputs, &mut out);
            if !d.params.is_empty() {
                out.push_str(
                    "| parameter | type | default | range | description |\n|---|---|---|---|---|\n",
                );
                for p in &d.params {
                    out.push_str(&format!(
                        "| `{}` | {} | {} | {} | {} |\n",
                        p.name,
                        p.ty,
                        p.default
                            .as_ref()
                            .map(|v| format!("`{v}`"))
                            .unwrap_or_else(|| "required".into()),
                        p.range
                            .map(|(lo, hi)| crate::node::describe_range(lo, hi))
                            .unwrap_or_default(),
                        p.doc
                    ));
                }
                out.push('\n');
            }
        }
        out
    }
}

/// One node type as text: header, ports, then an aligned parameter table.
pub fn render_node_text(d: &NodeDescriptor) -> String {
    let mut out = format!(
        "{}  [{}{}]\n  {}\n",
        d.name,
        d.kind,
        if d.gpu { ", gpu" } else { "" },
        d.doc
    );
    if let Some(origin) = &d.origin {
        out.push_str(&format!("  from plugin {origin}\n"));
    }
    for (title, ports) in [("in ", &d.inputs), ("out", &d.outputs)] {
        for p in ports.iter() {
            let opt = if p.optional { " (optional)" } else { "" };
            out.push_str(&format!(
                "  {title} {:<14} {:<12} {}{opt}\n",
                p.name, p.ty.0, p.doc
            ));
        }
    }
    if !d.params.is_empty() {
        let rows: Vec<[String; 4]> = d
            .params
            .iter()
            .map(|p| {
                [
                    p.name.clone(),
                    p.ty.to_string(),
                    match (&p.default, p.range) {
                        (Some(v), Some((lo, hi))) => {
                            let r = crate::node::describe_range(lo, hi);
                            if r.starts_with('[') {
                                format!("= {v}  in {r}")
                            } else {
                                format!("= {v}  ({r})")
                            }
                        }
                        (Some(v), None) => format!("= {v}"),
                        (None, _) => "required".into(),
                    },
                    p.doc.clone(),
                ]
            })
            .collect();
        let w: Vec<usize> = (0..3)
            .map(|c| rows.iter().map(|r| r[c].chars().count()).max().unwrap_or(0))
            .collect();
        out.push_str("  parameters:\n");
        for r in rows {
            out.push_str(&format!(
                "    {:<w0$}  {:<w1$}  {:<w2$}  {}\n",
                r[0],
                r[1],
                r[2],
                r[3],
                w0 = w[0],
                w1 = w[1],
                w2 = w[2]
            ));
        }
    }
    out
}
