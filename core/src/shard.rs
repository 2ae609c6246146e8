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

use crate::codec::{self, Decoder, Encoder, SharedCache, SharedSink, SharedSource};
use crate::executor::ExecError;
use crate::graph::{Graph, Rate};
use crate::node::{Inputs, ItemKey, NodeKind};
use crate::output::{OutputLog, write_atomic};
use crate::param::ParamValue;
use crate::registry::Registry;
use crate::value::Value;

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

/// Writes one shard's store as its items retire.
pub(crate) struct ShardWriter {
    dir: PathBuf,
    shard: Shard,
    graph_name: String,
    fingerprint: String,
    gather_nodes: Vec<String>,
    registry: Registry,
    shared_written: HashSet<String>,
    items: Vec<ManifestItem>,
    log: Arc<OutputLog>,
}

impl ShardWriter {
    /// Check that every value reaching a gather can be stored, and clear a
    /// previous manifest of this shard (the shard is incomplete until this
    /// run writes its own).
    pub(crate) fn new(
        graph: &Graph,
        out_dir: &Path,
        shard: Shard,
        registry: &Registry,
        log: Arc<OutputLog>,
    ) -> Result<Self, ExecError> {
        let mut problems = Vec::new();
        for (g, port, from, from_port) in gather_ports(graph) {
            let ty = graph.nodes[from]
                .descriptor
                .output_spec(&from_port)
                .map(|p| p.ty.0)
                .unwrap_or("?");
            if ty != crate::value::PortType::ANY.0 && codec::codec_for(registry, ty).is_none() {
                problems.push(format!(
                    "gather node `{}` input `{port}` receives `{ty}` (from `{}.{from_port}`), \
                     a port type that cannot be stored",
                    graph.nodes[g].id, graph.nodes[from].id
                ));
            }
        }
        if !problems.is_empty() {
            return Err(plan_err(format!(
                "cannot run graph `{}` as shards: {}; storable types: {}",
                graph.name,
                problems.join("; "),
                registry.storable_port_names().join(", ")
            )));
        }
        let dir = shard_dir(out_dir, shard);
        let manifest = dir.join(MANIFEST);
        match std::fs::remove_file(&manifest) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                return Err(plan_err(format!(
                    "cannot remove the previous manifest {}: {e}",
                    manifest.display()
                )));
            }
        }
        let gather_nodes = graph
            .nodes
            .iter()
            .filter(|n| n.descriptor.kind == NodeKind::Gather)
            .map(|n| n.id.clone())
            .collect();
        Ok(ShardWriter {
            dir,
            shard,
            graph_name: graph.name.clone(),
            fingerprint: fingerprint(graph),
            gather_nodes,
            registry: registry.clone(),
            shared_written: HashSet::new(),
            items: Vec::new(),
            log,
        })
    }

    /// Store one item's gather inputs: (gather node id, port, value).
    pub(crate) fn write_item(
        &mut self,
        item: &ItemKey,
        entries: &[(String, String, Value)],
    ) -> Result<(), ExecError> {
        let shard = self.shard;
        let rel = format!("items/{:08}.bin", item.index);
        let path = self.dir.join(&rel);
        let mut buf = Vec::new();
        buf.extend_from_slice(ITEM_MAGIC);
        {
            let mut head = Encoder::new(self);
            head.usize(item.index);
            head.str(&item.name);
            head.u32(entries.len() as u32);
            let head = head.into_bytes();
            buf.extend_from_slice(&head);
        }
        for (k, (node, port, value)) in entries.iter().enumerate() {
            let ty = value.port_type();
            // One value feeding several gather inputs (a depth map into the
            // stitch and the back-projection) is stored once, and shared
            // again when loaded.
            if let Some(first) = entries[..k].iter().position(|e| e.2.ptr_eq(value)) {
                let mut enc = Encoder::new(self);
                enc.str(node);
                enc.str(port);
                enc.str(ty.0);
                enc.u8(1);
                enc.u32(first as u32);
                buf.extend_from_slice(&enc.into_bytes());
                continue;
            }
            let codec = codec::codec_for(&self.registry, ty.0).ok_or_else(|| {
                plan_err(format!(
                    "shard {}: gather node `{node}` input `{port}` on item {item} holds a `{ty}`, \
                     a port type that cannot be stored (storable: {})",
                    shard,
                    self.registry.storable_port_names().join(", ")
                ))
            })?;
            let payload = {
                let mut enc = Encoder::new(self);
                codec.encode(value, &mut enc).map_err(|e| {
                    plan_err(format!(
                        "shard {shard}: cannot store gather node `{node}` input `{port}` ({ty}) of item {item}: {e}"
                    ))
                })?;
                enc.into_bytes()
            };
            let mut enc = Encoder::new(self);
            enc.str(node);
            enc.str(port);
            enc.str(ty.0);
            enc.u8(0);
            enc.bytes(&payload);
            buf.extend_from_slice(&enc.into_bytes());
        }
        write_atomic(&path, |w| w.write_all(&buf))
            .map_err(|e| plan_err(format!("cannot write {}: {e}", path.display())))?;
        self.log.record(&path);
        self.items.push(ManifestItem {
            index: item.index,
            name: item.name.clone(),
            file: rel,
        });
        Ok(())
    }

    /// The shard is complete: write its manifest.
    pub(crate) fn finish(mut self, run_items: usize) -> Result<PathBuf, ExecError> {
        self.items.sort_by_key(|i| i.index);
        let manifest = Manifest {
            format: FORMAT.into(),
            mvsflow_version: env!("CARGO_PKG_VERSION").into(),
            graph: self.graph_name.clone(),
            fingerprint: self.fingerprint.clone(),
            shard: self.shard.index,
            shards: self.shard.count,
            run_items,
            gather_nodes: self.gather_nodes.clone(),
            items: std::mem::take(&mut self.items),
        };
        let path = self.dir.join(MANIFEST);
        let json = serde_json::to_vec_pretty(&manifest)
            .map_err(|e| plan_err(format!("cannot encode {}: {e}", path.display())))?;
        write_atomic(&path, |w| w.write_all(&json))
            .map_err(|e| plan_err(format!("cannot write {}: {e}", path.display())))?;
        self.log.record(&path);
        Ok(path)
    }
}

impl SharedSink for ShardWriter {
    fn contains(&self, key: &str) -> bool {
        self.shared_written.contains(key)
    }
    fn put(&mut self, key: &str, bytes: Vec<u8>) -> Result<(), String> {
        let path = self
            .dir
            .join("shared")
            .join(format!("{}.bin", fnv_hex(key)));
        write_atomic(&path, |w| {
            w.write_all(SHARED_MAGIC)?;
            w.write_all(&(key.len() as u64).to_le_bytes())?;
            w.write_all(key.as_bytes())?;
            w.write_all(&bytes)
        })
        .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        self.log.record(&path);
        self.shared_written.insert(key.to_string());
        Ok(())
    }
}

/// Shared records of every shard, read on demand.
struct StoreSource {
    dirs: Vec<PathBuf>,
    loaded: Mutex<HashMap<String, Arc<Vec<u8>>>>,
}

impl SharedSource for StoreSource {
    fn get(&self, key: &str) -> Result<Arc<Vec<u8>>, String> {
        if let Some(b) = self
            .loaded
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(key)
        {
            return Ok(b.clone());
        }
        let name = format!("{}.bin", fnv_hex(key));
        for dir in &self.dirs {
            let path = dir.join("shared").join(&name);
            let bytes = match std::fs::read(&path) {
                Ok(b) => b,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                Err(e) => return Err(format!("cannot read {}: {e}", path.display())),
            };
            let bad = |why: &str| format!("{}: {why}", path.display());
            if bytes.len() < 16 || &bytes[..8] != SHARED_MAGIC {
                return Err(bad("not an mvsflow shared record"));
            }
            let mut n = [0u8; 8];
            n.copy_from_slice(&bytes[8..16]);
            let n = u64::from_le_bytes(n) as usize;
            let stored = bytes
                .get(16..16usize.saturating_add(n))
                .ok_or_else(|| bad("truncated"))?;
            if stored != key.as_bytes() {
                // A hash collision between two keys: look in the next shard.
                continue;
            }
            let body = Arc::new(bytes[16 + n..].to_vec());
            self.loaded
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .insert(key.to_string(), body.clone());
            return Ok(body);
        }
        Err(format!(
            "no shard holds the shared record `{key}` (shared/{name} in {})",
            self.dirs
                .iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ))
    }
}

/// What a gather run found in the store.
pub(crate) struct LoadedStore {
    /// Per gather node: every item's per-item inputs.
    pub gathered: HashMap<usize, Vec<(ItemKey, Inputs)>>,
    pub shards: usize,
}

fn read_manifest(path: &Path) -> Result<Manifest, String> {
    let text = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let m: Manifest = serde_json::from_slice(&text)
        .map_err(|e| format!("{}: not a shard manifest: {e}", path.display()))?;
    if m.format != FORMAT {
        return Err(format!(
            "{}: format `{}`, this mvsflow reads `{FORMAT}`",
            path.display(),
            m.format
        ));
    }
    Ok(m)
}

/// Load every shard's stored gather inputs for `graph`, whose run lists
/// `items`; any missing shard or item, or a shard of another graph, is an
/// error that names it.
pub(crate) fn load_store(
    graph: &Graph,
    out_dir: &Path,
    items: &[ItemKey],
    registry: &Registry,
) -> Result<LoadedStore, ExecError> {
    let root = store_dir(out_dir);
    let how = |shards: &str| {
        format!(
            "run `mvsflow run <graph> --shard i/n --out {}` for {shards} first",
            out_dir.display()
        )
    };
    let entries = match std::fs::read_dir(&root) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(plan_err(format!(
                "--gather: no shard store in {}/ ({})",
                root.display(),
                how("every i in 0..n")
            )));
        }
        Err(e) => return Err(plan_err(format!("cannot read {}: {e}", root.display()))),
    };
    // Complete shards (with a manifest) and incomplete ones, by count n.
    let mut complete: BTreeMap<usize, BTreeMap<usize, (PathBuf, Manifest)>> = BTreeMap::new();
    let mut incomplete: Vec<String> = Vec::new();
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(shard) = name
            .strip_prefix("shard-")
            .and_then(|r| r.split_once("-of-"))
            .and_then(|(i, n)| format!("{i}/{n}").parse::<Shard>().ok())
        else {
            continue;
        };
        let dir = entry.path();
        let mpath = dir.join(MANIFEST);
        if !mpath.exists() {
            incomplete.push(format!("{shard} ({}/ has no {MANIFEST})", dir.display()));
            continue;
        }
        let m = read_manifest(&mpath).map_err(plan_err)?;
        if m.shard != shard.index || m.shards != shard.count {
            return Err(plan_err(format!(
                "{}: the manifest says shard {}/{}, its directory says {shard}",
                mpath.display(),
                m.shard,
                m.shards
            )));
        }
        complete
            .entry(shard.count)
            .or_default()
            .insert(shard.index, (dir, m));
    }
    incomplete.sort();
    if complete.len() > 1 {
        let counts: Vec<String> = complete.keys().map(|n| format!("of {n}")).collect();
        return Err(plan_err(format!(
            "--gather: {} holds shards of {} different splits ({}); remove the stale ones",
            root.display(),
            counts.len(),
            counts.join(", ")
        )));
    }
    let Some((count, shards)) = complete.into_iter().next() else {
        let extra = if incomplete.is_empty() {
            String::new()
        } else {
            format!("; incomplete: {}", incomplete.join(", "))
        };
        return Err(plan_err(format!(
            "--gather: no complete shard in {}/ ({}){extra}",
            root.display(),
            how("every i in 0..n")
        )));
    };
    let missing: Vec<String> = (0..count)
        .filter(|i| !shards.contains_key(i))
        .map(|i| format!("{i}/{count}"))
        .collect();
    if !missing.is_empty() {
        let extra = if incomplete.is_empty() {
            String::new()
        } else {
            format!(
                "; incomplete (still running or failed): {}",
                incomplete.join(", ")
            )
        };
        return Err(plan_err(format!(
            "--gather: missing shard{} {} of {count} in {}/ ({}){extra}",
            if missing.len() == 1 { "" } else { "s" },
            missing.join(", "),
            root.display(),
            how(&missing.join(", "))
        )));
    }
    let want = fingerprint(graph);
    for (i, (dir, m)) in &shards {
        if m.fingerprint != want {
            return Err(plan_err(format!(
                "--gather: shard {i}/{count} ({}) was written by graph `{}` with other nodes, \
                 parameters or `--set` values (fingerprint {}, this graph `{}` has {want}); \
                 rerun that shard with this graph",
                dir.display(),
                m.graph,
                m.fingerprint,
                graph.name
            )));
        }
    }
    // The items: exactly the run's, each in its own shard.
    let mut seen: BTreeMap<usize, (String, usize)> = BTreeMap::new();
    for (i, (dir, m)) in &shards {
        for it in &m.items {
            if let Some((_, other)) = seen.insert(it.index, (it.name.clone(), *i)) {
                return Err(plan_err(format!(
                    "--gather: item {} is in shard {other}/{count} and in shard {i}/{count} ({})",
                    it.name,
                    dir.display()
                )));
            }
        }
    }
    let expected: BTreeSet<(usize, &str)> =
        items.iter().map(|k| (k.index, k.name.as_str())).collect();
    let found: BTreeSet<(usize, &str)> = seen
        .iter()
        .map(|(idx, (name, _))| (*idx, name.as_str()))
        .collect();
    let lacking: Vec<String> = items
        .iter()
        .enumerate()
        .filter(|(_, k)| !found.contains(&(k.index, k.name.as_str())))
        .map(|(pos, k)| format!("{k} (shard {}/{count})", pos % count))
        .collect();
    let foreign: Vec<String> = seen
        .iter()
        .filter(|(idx, (name, _))| !expected.contains(&(**idx, name.as_str())))
        .map(|(_, (name, s))| format!("{name} (shard {s}/{count})"))
        .collect();
    if !lacking.is_empty() || !foreign.is_empty() {
        let mut parts = Vec::new();
        if !lacking.is_empty() {
            parts.push(format!(
                "missing item{} {}",
                if lacking.len() == 1 { "" } else { "s" },
                lacking.join(", ")
            ));
        }
        if !foreign.is_empty() {
            parts.push(format!(
                "item{} not in this run's {} items: {}",
                if foreign.len() == 1 { "" } else { "s" },
                items.len(),
                foreign.join(", ")
            ));
        }
        return Err(plan_err(format!(
            "--gather: the shards in {}/ do not hold this run's items: {}",
            root.display(),
            parts.join("; ")
        )));
    }
    // Decode every item; shared records are decoded once across shards.
    let source = StoreSource {
        dirs: shards.values().map(|(d, _)| d.clone()).collect(),
        loaded: Mutex::new(HashMap::new()),
    };
    let cache = SharedCache::default();
    let ports = gather_ports(graph);
    let mut gathered: HashMap<usize, Vec<(ItemKey, Inputs)>> = HashMap::new();
    for (dir, m) in shards.values() {
        for it in &m.items {
            let key = ItemKey::new(it.index, it.name.clone());
            let path = dir.join(&it.file);
            let per_node = read_item(graph, &path, &key, &ports, registry, &source, &cache)
                .map_err(|e| plan_err(format!("--gather: {}: {e}", path.display())))?;
            for (g, inputs) in per_node {
                gathered.entry(g).or_default().push((key.clone(), inputs));
            }
        }
    }
    Ok(LoadedStore {
        gathered,
        shards: count,
    })
}

enum Stored<'a> {
    Payload(&'a [u8]),
    /// The same value as an earlier entry of the item.
    SameAs(usize),
}

/// One item file: per gather node, its per-item inputs. Every per-item
/// port of every gather must be there, with the type its source declares.
fn read_item(
    graph: &Graph,
    path: &Path,
    key: &ItemKey,
    ports: &[(usize, String, usize, String)],
    registry: &Registry,
    source: &StoreSource,
    cache: &SharedCache,
) -> Result<Vec<(usize, Inputs)>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read: {e}"))?;
    if bytes.len() < 8 || &bytes[..8] != ITEM_MAGIC {
        return Err("not an mvsflow shard item file".into());
    }
    let mut dec = Decoder::new(&bytes[8..], source, cache);
    let index = dec.usize()?;
    let name = dec.str()?;
    if index != key.index || name != key.name {
        return Err(format!(
            "holds item {name} (index {index}), the manifest says {} (index {})",
            key.name, key.index
        ));
    }
    let n = dec.u32()?;
    let mut by_node: BTreeMap<usize, Inputs> = BTreeMap::new();
    let mut values: Vec<Value> = Vec::new();
    for k in 0..n {
        let node = dec.str()?;
        let port = dec.str()?;
        let ty = dec.str()?;
        let stored = match dec.u8()? {
            0 => Stored::Payload(dec.bytes()?),
            1 => Stored::SameAs(dec.u32()? as usize),
            t => return Err(format!("entry {k}: unknown entry tag {t}")),
        };
        let Some(&(g, _, _, _)) = ports
            .iter()
            .find(|(g, p, _, _)| graph.nodes[*g].id == node && *p == port)
        else {
            return Err(format!(
                "holds input `{port}` of node `{node}`, which is not a per-view input of a \
                 gather node of graph `{}`",
                graph.name
            ));
        };
        let value = match stored {
            Stored::SameAs(first) => values
                .get(first)
                .filter(|v| v.port_type().0 == ty)
                .cloned()
                .ok_or_else(|| {
                    format!("node `{node}` input `{port}`: refers to entry {first}, which is not an earlier `{ty}`")
                })?,
            Stored::Payload(payload) => {
                let codec = codec::codec_for(registry, &ty).ok_or_else(|| {
                    format!("node `{node}` input `{port}`: no codec for `{ty}`")
                })?;
                let mut vdec = Decoder::new(payload, source, cache);
                let value = codec
                    .decode(&mut vdec)
                    .map_err(|e| format!("node `{node}` input `{port}` ({ty}): {e}"))?;
                if !vdec.is_at_end() {
                    return Err(format!(
                        "node `{node}` input `{port}` ({ty}): bytes left over after the value"
                    ));
                }
                value
            }
        };
        values.push(value.clone());
        by_node.entry(g).or_default().insert(port, value);
    }
    if !dec.is_at_end() {
        return Err("bytes left over after the last entry".into());
    }
    for (g, port, _, _) in ports {
        let has = by_node.get(g).is_some_and(|i| i.has(port));
        if !has {
            return Err(format!(
                "item {key} lacks input `{port}` of gather node `{}`",
                graph.nodes[*g].id
            ));
        }
    }
    Ok(by_node.into_iter().collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shard_parses_zero_based_and_rejects_bad_input() {
        assert_eq!("0/2".parse::<Shard>(), Ok(Shard { index: 0, count: 2 }));
        assert_eq!("3/4".parse::<Shard>().unwrap().to_string(), "3/4");
        let e = "2/2".parse::<Shard>().unwrap_err();
        assert!(e.contains("out of range for 2 shards"), "{e}");
        assert!(e.contains("0-based"), "{e}");
        assert!("1/0".parse::<Shard>().unwrap_err().contains("at least 1"));
        assert!(
            "a/3"
                .parse::<Shard>()
                .unwrap_err()
                .contains("expected `i/n`")
        );
        assert!("3".parse::<Shard>().is_err());
        let s = Shard { index: 1, count: 3 };
        let owned: Vec<usize> = (0..8).filter(|&k| s.owns(k)).collect();
        assert_eq!(owned, vec![1, 4, 7]);
    }
}
