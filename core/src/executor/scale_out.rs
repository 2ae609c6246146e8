//! Scale-out runs: `--shard i/n` runs a share of the items up to the
//! gather nodes and stores their inputs; `--gather` runs the gathers on
//! every shard's stored inputs.

use super::*;

/// Run shard `shard` of a graph: the per-item nodes (and the scene-level
/// nodes before any gather) for the items at positions `k % n == i`, their
/// per-view outputs, and the gather nodes' inputs into
/// `OUT/shards/shard-I-of-N/` (manifest written last). `registry` holds
/// the codecs of the stored port types.
pub fn run_shard(
    graph: &Graph,
    opts: &ExecOptions,
    shard: Shard,
    registry: &Registry,
) -> Result<RunReport, Box<RunFailure>> {
    run_with(graph, opts, ScaleOut::Shard(shard, registry))
}

/// Run the gather nodes (and everything after them) of a graph on the
/// inputs every shard stored; a missing shard or item, or a shard of
/// another graph, is an error before anything runs.
pub fn run_gather(
    graph: &Graph,
    opts: &ExecOptions,
    registry: &Registry,
) -> Result<RunReport, Box<RunFailure>> {
    run_with(graph, opts, ScaleOut::Gather(registry))
}

pub(super) enum ScaleOut<'r> {
    Whole,
    Shard(Shard, &'r Registry),
    Gather(&'r Registry),
}

/// What a scale-out mode gives the scheduler.
pub(super) struct Prepared {
    /// The items to stream (a shard's; none for a gather run).
    pub(super) items: Vec<ItemKey>,
    /// Gather inputs loaded from the store.
    pub(super) gathered: HashMap<usize, Vec<(ItemKey, Inputs)>>,
    pub(super) writer: Option<ShardWriter>,
}

impl ScaleOut<'_> {
    pub(super) fn nodes_in_run(&self, graph: &Graph) -> Vec<bool> {
        match self {
            ScaleOut::Whole => vec![true; graph.nodes.len()],
            ScaleOut::Shard(..) => shard::nodes_in_shard_run(graph),
            ScaleOut::Gather(_) => shard::nodes_in_gather_run(graph),
        }
    }

    pub(super) fn prepare(
        &self,
        graph: &Graph,
        opts: &ExecOptions,
        items: Vec<ItemKey>,
        log: &Arc<OutputLog>,
    ) -> Result<Prepared, ExecError> {
        match self {
            ScaleOut::Whole => Ok(Prepared {
                items,
                gathered: HashMap::new(),
                writer: None,
            }),
            ScaleOut::Shard(s, registry) => {
                let writer = ShardWriter::new(graph, &opts.out_dir, *s, registry, log.clone())?;
                let total = items.len();
                let mine: Vec<ItemKey> = items
                    .into_iter()
                    .enumerate()
                    .filter(|(k, _)| s.owns(*k))
                    .map(|(_, it)| it)
                    .collect();
                if mine.is_empty() {
                    tracing::warn!(
                        "shard {s}: the run has {total} items, none of them in this shard"
                    );
                } else {
                    tracing::info!("shard {s}: {} of {total} items", mine.len());
                }
                Ok(Prepared {
                    items: mine,
                    gathered: HashMap::new(),
                    writer: Some(writer),
                })
            }
            ScaleOut::Gather(registry) => {
                let loaded = shard::load_store(graph, &opts.out_dir, &items, registry)?;
                tracing::info!(
                    "gather: {} items from {} shards",
                    items.len(),
                    loaded.shards
                );
                Ok(Prepared {
                    items: Vec::new(),
                    gathered: loaded.gathered,
                    writer: None,
                })
            }
        }
    }
}

/// [`build_nodes`] for the nodes a scale-out run runs; the others get a
/// placeholder that is never scheduled (no checkpoint is read for them).
pub(super) fn build_nodes_in_run(
    graph: &Graph,
    placements: &[Placement],
    in_run: &[bool],
    resources: &Resources,
) -> Result<Vec<Arc<NodeImpl>>, ExecError> {
    (0..graph.nodes.len())
        .map(|i| {
            if in_run[i] {
                build_node(graph, placements, i, false, resources)
            } else {
                Ok(Arc::new(not_in_this_run()))
            }
        })
        .collect()
}

/// A node a scale-out run leaves out (never scheduled).
pub(super) fn not_in_this_run() -> NodeImpl {
    struct NotInRun;
    impl crate::node::MapNode for NotInRun {
        fn run(&self, ctx: &RunCtx, _inputs: &Inputs) -> Result<Outputs, NodeError> {
            Err(NodeError::msg(format!(
                "node `{}` is not part of this --shard/--gather run (internal error)",
                ctx.node_id
            )))
        }
    }
    NodeImpl::Map(Box::new(NotInRun))
}

impl Scheduler<'_> {
    /// `--shard`: move the gather inputs of retired items to the store,
    /// one file per item, so memory holds only the items in flight.
    pub(super) fn flush_to_shard_store(&mut self) -> Result<(), ExecError> {
        let Some(writer) = self.shard_writer.as_mut() else {
            return Ok(());
        };
        if self.gathered.is_empty() {
            return Ok(());
        }
        let mut by_item: BTreeMap<ItemKey, Vec<(String, String, Value)>> = BTreeMap::new();
        for (g, list) in self.gathered.drain() {
            for (key, inputs) in list {
                let entries = by_item.entry(key).or_default();
                for (port, v) in inputs.iter() {
                    entries.push((self.graph.nodes[g].id.clone(), port.clone(), v.clone()));
                }
            }
        }
        for (key, mut entries) in by_item {
            entries.sort_by(|a, b| (&a.0, &a.1).cmp(&(&b.0, &b.1)));
            writer.write_item(&key, &entries)?;
        }
        Ok(())
    }
}
