//! The registry of node types: built-in nodes and, later, plugins.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::node::{NodeDescriptor, NodeFactory};

pub struct RegisteredNode {
    pub descriptor: NodeDescriptor,
    pub factory: Arc<dyn NodeFactory>,
}

#[derive(Default)]
pub struct Registry {
    nodes: BTreeMap<String, RegisteredNode>,
}

impl Registry {
    pub fn new() -> Self {
        Self::default()
    }

    /// Add a node type. A second type under the same name replaces the first
    /// and is reported, since that is almost always a plugin clash.
    pub fn register(&mut self, factory: Arc<dyn NodeFactory>) {
        let descriptor = factory.descriptor();
        let name = descriptor.name.clone();
        if self.nodes.contains_key(&name) {
            tracing::warn!(node_type = %name, "node type registered twice; the later one wins");
        }
        self.nodes.insert(name, RegisteredNode { descriptor, factory });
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
}
