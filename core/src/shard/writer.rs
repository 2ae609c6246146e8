//! Writing a shard's store: each retired item's gather inputs as one file, values shared between items once, and the manifest.

use super::*;

/// Writes one shard's store as its items retire.
pub(crate) struct ShardWriter {
    pub(super) dir: PathBuf,
    pub(super) shard: Shard,
    pub(super) graph_name: String,
    pub(super) fingerprint: String,
    pub(super) gather_nodes: Vec<String>,
    pub(super) registry: Registry,
    pub(super) shared_written: HashSet<String>,
    pub(super) items: Vec<ManifestItem>,
    pub(super) log: Arc<OutputLog>,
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
    fn put(&mut self, key: &str, bytes: Vec<u8>) -> Result<(), CodecError> {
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
