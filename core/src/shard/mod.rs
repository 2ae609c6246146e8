//! Scale-out over reference views: `mvsflow run g.toml --shard i/n` runs the
//! per-view part of a graph for every n-th item and stores what its gather
//! nodes would receive; `mvsflow run g.toml --gather` loads every shard's
//! store and runs only the gather nodes and what follows them.
//!
//! The store lives in the run's output directory:
//!
//! ```text
//! OUT/shards/shard-I-of-N/manifest.json    written last: the shard is complete
//! OUT/shards/shard-I-of-N/items/IDX.bin    one item's gather inputs
//! OUT/shards/shard-I-of-N/shared/KEY.bin   records several items share (view images)
//! ```
//!
//! Every file is written atomically; a shard without a manifest is
//! incomplete and the gather refuses it. The manifest names the graph, a
//! fingerprint of its nodes, parameters and edges, the shard, and its items.

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::{Arc, Mutex};

use serde::{Deserialize, Serialize};

use crate::codec::{self, CodecError, Decoder, Encoder, SharedCache, SharedSink, SharedSource};
use crate::executor::ExecError;
use crate::graph::{Graph, Rate};
use crate::node::{Inputs, ItemKey, NodeKind};
use crate::output::{OutputLog, write_atomic};
use crate::param::ParamValue;
use crate::registry::Registry;
use crate::value::Value;

mod reader;
#[cfg(test)]
mod tests;
mod writer;
pub(crate) use reader::*;
pub(crate) use writer::*;

/// One shard of a run: the items at positions `k` (0-based, in source
/// order) with `k % count == index`. `index` is 0-based, so a Slurm array
/// `--array=0-(N-1)` passes `$SLURM_ARRAY_TASK_ID/N` unchanged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// Whether the item at position `k` of the run belongs to this shard.
    pub fn owns(&self, k: usize) -> bool {
        k % self.count == self.index
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let usage = || format!("expected `i/n` with 0 <= i < n (e.g. 0/4), found `{s}`");
        let (i, n) = s.split_once('/').ok_or_else(usage)?;
        let index: usize = i.trim().parse().map_err(|_| usage())?;
        let count: usize = n.trim().parse().map_err(|_| usage())?;
        if count == 0 {
            return Err(format!("`{s}`: the shard count n must be at least 1"));
        }
        if index >= count {
            return Err(format!(
                "`{s}`: shard index {index} is out of range for {count} shards \
                 (indices are 0-based: 0..={})",
                count - 1
            ));
        }
        Ok(Shard { index, count })
    }
}

/// The store directory of all shards of a run.
pub fn store_dir(out_dir: &Path) -> PathBuf {
    out_dir.join("shards")
}

pub fn shard_dir(out_dir: &Path, shard: Shard) -> PathBuf {
    store_dir(out_dir).join(format!("shard-{}-of-{}", shard.index, shard.count))
}

const MANIFEST: &str = "manifest.json";
const FORMAT: &str = "mvsflow-shard/1";
const ITEM_MAGIC: &[u8; 8] = b"MVSFITM1";
const SHARED_MAGIC: &[u8; 8] = b"MVSFSHR1";

#[derive(Serialize, Deserialize, Debug, Clone)]
struct ManifestItem {
    index: usize,
    name: String,
    file: String,
}

#[derive(Serialize, Deserialize, Debug, Clone)]
struct Manifest {
    format: String,
    mvsflow_version: String,
    graph: String,
    /// Of the graph's nodes, parameters and edges: a store written by
    /// another graph (or other `--set` values) is refused.
    fingerprint: String,
    shard: usize,
    shards: usize,
    /// Items of the whole run (every shard).
    run_items: usize,
    /// Gather nodes whose inputs the items hold.
    gather_nodes: Vec<String>,
    items: Vec<ManifestItem>,
}

/// Nodes that run only after a gather (a gather, or fed by one).
pub(crate) fn post_gather(graph: &Graph) -> Vec<bool> {
    let mut post = vec![false; graph.nodes.len()];
    for &i in &graph.order {
        post[i] = graph.nodes[i].descriptor.kind == NodeKind::Gather
            || graph.edges.iter().any(|e| e.to == i && post[e.from]);
    }
    post
}

/// Which nodes a scale-out run builds and runs: a shard runs every node
/// that does not wait for a gather; a gather run runs the scene-level ones
/// (gathers, what follows them, and scene-level nodes that feed them), and
/// builds sources only to list the items.
pub(crate) fn nodes_in_shard_run(graph: &Graph) -> Vec<bool> {
    post_gather(graph).into_iter().map(|p| !p).collect()
}

pub(crate) fn nodes_in_gather_run(graph: &Graph) -> Vec<bool> {
    graph
        .nodes
        .iter()
        .map(|n| n.rate == Rate::Once || n.descriptor.kind == NodeKind::Source)
        .collect()
}

/// A stable 64-bit FNV-1a hash of what decides the values a gather
/// receives: node ids, types, parameters (input paths relative to the
/// graph file, so shards may run from other mounts), weights and edges.
/// Devices are left out: shards may run on CPU and GPU machines alike.
pub fn fingerprint(graph: &Graph) -> String {
    let mut text = format!("graph {}\n", graph.name);
    for n in &graph.nodes {
        text.push_str(&format!("node {} {}\n", n.id, n.type_name));
        for (k, v) in n.params.iter() {
            let v = match v {
                ParamValue::Path(p) => {
                    ParamValue::Path(p.strip_prefix(&n.graph_dir).unwrap_or(p).to_path_buf())
                }
                other => other.clone(),
            };
            text.push_str(&format!("  {k} = {v}\n"));
        }
        if let Some(w) = &n.weights {
            let p = w.path.strip_prefix(&n.graph_dir).unwrap_or(&w.path);
            text.push_str(&format!(
                "  weights {} {} {}\n",
                w.resource,
                p.display(),
                w.prefix
            ));
        }
    }
    for e in &graph.edges {
        text.push_str(&format!(
            "edge {}.{} -> {}.{}\n",
            graph.nodes[e.from].id, e.from_port, graph.nodes[e.to].id, e.to_port
        ));
    }
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

fn fnv_hex(s: &str) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

fn plan_err(m: impl Into<String>) -> ExecError {
    ExecError::Plan(m.into())
}

/// The per-item input ports of each gather node: (gather, port, source
/// node, source port), and the port type the source declares.
fn gather_ports(graph: &Graph) -> Vec<(usize, String, usize, String)> {
    let mut v = Vec::new();
    for (g, n) in graph.nodes.iter().enumerate() {
        if n.descriptor.kind != NodeKind::Gather {
            continue;
        }
        for e in graph.edges.iter().filter(|e| e.to == g) {
            if graph.nodes[e.from].rate == Rate::Stream {
                v.push((g, e.to_port.clone(), e.from, e.from_port.clone()));
            }
        }
    }
    v
}
