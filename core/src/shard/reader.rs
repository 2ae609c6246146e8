//! Reading every shard's store for a gather run: manifests checked against the graph and the run's items, records decoded by their codecs.

use super::*;

/// Shared records of every shard, read on demand.
pub(super) struct StoreSource {
    pub(super) dirs: Vec<PathBuf>,
    pub(super) loaded: Mutex<HashMap<String, Arc<Vec<u8>>>>,
}

impl SharedSource for StoreSource {
    fn get(&self, key: &str) -> Result<Arc<Vec<u8>>, CodecError> {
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
                Err(e) => return Err(format!("cannot read {}: {e}", path.display()).into()),
            };
            let bad = |why: &str| format!("{}: {why}", path.display());
            if bytes.len() < 16 || &bytes[..8] != SHARED_MAGIC {
                return Err(bad("not an mvsflow shared record").into());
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
        )
        .into())
    }
}

/// What a gather run found in the store.
pub(crate) struct LoadedStore {
    /// Per gather node: every item's per-item inputs.
    pub gathered: HashMap<usize, Vec<(ItemKey, Inputs)>>,
    pub shards: usize,
}

pub(super) fn read_manifest(path: &Path) -> Result<Manifest, String> {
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

pub(super) enum Stored<'a> {
    Payload(&'a [u8]),
    /// The same value as an earlier entry of the item.
    SameAs(usize),
}

/// One item file: per gather node, its per-item inputs. Every per-item
/// port of every gather must be there, with the type its source declares.
pub(super) fn read_item(
    graph: &Graph,
    path: &Path,
    key: &ItemKey,
    ports: &[(usize, String, usize, String)],
    registry: &Registry,
    source: &StoreSource,
    cache: &SharedCache,
) -> Result<Vec<(usize, Inputs)>, CodecError> {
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
        )
        .into());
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
            t => return Err(format!("entry {k}: unknown entry tag {t}").into()),
        };
        let Some(&(g, _, _, _)) = ports
            .iter()
            .find(|(g, p, _, _)| graph.nodes[*g].id == node && *p == port)
        else {
            return Err(format!(
                "holds input `{port}` of node `{node}`, which is not a per-view input of a \
                 gather node of graph `{}`",
                graph.name
            )
            .into());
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
                    ).into());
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
            )
            .into());
        }
    }
    Ok(by_node.into_iter().collect())
}
