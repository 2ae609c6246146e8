//! The scheduler: ready (node, item) pairs run on the node threads (their
//! kernels on the rayon compute pool) or the GPU queue, items admitted
//! within `--max-in-flight` and the memory budget, values retired when no
//! consumer needs them.

use super::*;

pub(super) struct Scheduler<'g> {
    pub(super) graph: &'g Graph,
    pub(super) opts: &'g ExecOptions,
    pub(super) built: Vec<Arc<NodeImpl>>,
    pub(super) placements: Vec<Placement>,
    pub(super) items: Vec<ItemKey>,
    pub(super) log: Arc<OutputLog>,
    pub(super) resources: Arc<Resources>,
    /// Per node: (input port, source node, source port).
    pub(super) inputs: Vec<Vec<(String, usize, String)>>,
    pub(super) stream_nodes: Vec<usize>,
    pub(super) once_nodes: Vec<usize>,
    pub(super) feeds_scene: Vec<bool>,
    pub(super) active: BTreeMap<usize, ItemState>,
    pub(super) next_item: usize,
    pub(super) once_values: HashMap<(usize, String), Value>,
    pub(super) once_started: Vec<bool>,
    pub(super) once_done: Vec<bool>,
    pub(super) gathered: HashMap<usize, Vec<(ItemKey, Inputs)>>,
    pub(super) in_flight: usize,
    pub(super) runs: Vec<usize>,
    pub(super) time: Vec<Duration>,
    pub(super) items_skipped: usize,
    pub(super) retired: usize,
    pub(super) max_in_flight_seen: usize,
    /// Largest memory held by one item so far (for the budget).
    pub(super) max_item_bytes: u64,
    pub(super) bars: Vec<Option<ProgressBar>>,
    pub(super) tx: Sender<Done>,
    pub(super) rx: Receiver<Done>,
    pub(super) gpu_tx: Option<Sender<Job>>,
    /// Training mode: the step the items belong to, and what receives the
    /// loss values (node index, item, value) as they are computed.
    pub(super) train: Option<TrainProgress>,
    pub(super) loss_tap: Option<LossTap<'g>>,
    /// `--shard`: where retired items' gather inputs go instead of `gathered`.
    pub(super) shard_writer: Option<ShardWriter>,
}

pub(super) type LossTap<'g> = Box<dyn FnMut(usize, &ItemKey, &Value) -> Result<(), ExecError> + 'g>;

impl<'g> Scheduler<'g> {
    pub(super) fn new(
        graph: &'g Graph,
        opts: &'g ExecOptions,
        built: Vec<Arc<NodeImpl>>,
        placements: Vec<Placement>,
        items: Vec<ItemKey>,
        log: Arc<OutputLog>,
        resources: Arc<Resources>,
    ) -> Self {
        let n = graph.nodes.len();
        let mut inputs = vec![Vec::new(); n];
        let mut feeds_scene = vec![false; n];
        for e in &graph.edges {
            inputs[e.to].push((e.to_port.clone(), e.from, e.from_port.clone()));
            if graph.nodes[e.to].rate == Rate::Once {
                feeds_scene[e.from] = true;
            }
        }
        let stream_nodes: Vec<usize> = graph
            .order
            .iter()
            .copied()
            .filter(|&i| graph.nodes[i].rate == Rate::Stream)
            .collect();
        let once_nodes: Vec<usize> = graph
            .order
            .iter()
            .copied()
            .filter(|&i| graph.nodes[i].rate == Rate::Once)
            .collect();
        let (tx, rx) = crossbeam_channel::unbounded();
        let bars = progress_bars(graph, opts, items.len());
        Scheduler {
            graph,
            opts,
            built,
            placements,
            items,
            log,
            resources,
            inputs,
            stream_nodes,
            once_nodes,
            feeds_scene,
            active: BTreeMap::new(),
            next_item: 0,
            once_values: HashMap::new(),
            once_started: vec![false; n],
            once_done: vec![false; n],
            gathered: HashMap::new(),
            in_flight: 0,
            runs: vec![0; n],
            time: vec![Duration::ZERO; n],
            items_skipped: 0,
            retired: 0,
            max_in_flight_seen: 0,
            max_item_bytes: 0,
            bars,
            tx,
            rx,
            gpu_tx: None,
            train: None,
            loss_tap: None,
            shard_writer: None,
        }
    }

    pub(super) fn run(&mut self) -> Result<(), ExecError> {
        let threads = if self.opts.threads == 0 {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2)
        } else {
            self.opts.threads
        };
        // The compute pool (rayon's global pool: kernels parallelise on it
        // from any thread) has `threads` workers if this process has not
        // started it yet; node jobs run on threads of their own.
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("mvsflow-cpu-{i}"))
            .build_global();
        let pool = NodePool::new(threads)?;
        let gpu_thread = if self.placements.iter().any(Placement::is_gpu) {
            // The GPU queue: one thread submits GPU nodes in order, so the
            // device sees one command stream while the CPU pool works on.
            let (gtx, grx) = crossbeam_channel::unbounded::<Job>();
            self.gpu_tx = Some(gtx);
            Some(
                std::thread::Builder::new()
                    .name("mvsflow-gpu".into())
                    .spawn(move || {
                        for job in grx {
                            job();
                        }
                    })
                    .map_err(|e| {
                        ExecError::Plan(format!("cannot start the GPU queue thread: {e}"))
                    })?,
            )
        } else {
            None
        };
        let result = self.main_loop(&pool);
        self.gpu_tx = None;
        if let Some(t) = gpu_thread {
            let _ = t.join();
        }
        for bar in self.bars.iter().flatten() {
            bar.finish_and_clear();
        }
        result
    }

    pub(super) fn main_loop(&mut self, pool: &NodePool) -> Result<(), ExecError> {
        let mut failure: Option<ExecError> = None;
        loop {
            if failure.is_none() {
                self.admit();
                self.schedule(pool);
            }
            if self.in_flight == 0 {
                if failure.is_some() || self.finished() {
                    break;
                }
                return Err(ExecError::Plan(
                    "the executor has no runnable task left but the graph is not finished (internal error)".into(),
                ));
            }
            let Ok(done) = self.rx.recv() else {
                return Err(ExecError::Plan(
                    "worker channel closed unexpectedly (internal error)".into(),
                ));
            };
            self.in_flight -= 1;
            self.runs[done.node] += 1;
            self.time[done.node] += done.elapsed;
            match done.result {
                Err(e) => {
                    if failure.is_none() {
                        tracing::error!(
                            "{e}; waiting for {} running task(s) to finish",
                            self.in_flight
                        );
                        failure = Some(e);
                    }
                }
                Ok(outputs) => {
                    if let Err(e) = self.complete(done.node, done.item, outputs)
                        && failure.is_none()
                    {
                        failure = Some(e);
                    }
                    if let Err(e) = self.flush_to_shard_store() {
                        tracing::error!(
                            "{e}; waiting for {} running task(s) to finish",
                            self.in_flight
                        );
                        failure.get_or_insert(e);
                    }
                }
            }
        }
        match failure {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    pub(super) fn finished(&self) -> bool {
        self.next_item >= self.items.len()
            && self.active.is_empty()
            && self.once_nodes.iter().all(|&i| self.once_done[i])
    }

    pub(super) fn held_bytes(&self) -> u64 {
        self.active.values().map(|s| s.bytes).sum()
    }

    /// The items' share of the memory budget (the per-image store holds
    /// the rest).
    fn items_budget(&self) -> Option<u64> {
        self.opts.memory_budget.map(|b| {
            let store = self
                .resources
                .get::<crate::image_store::ImageStore>()
                .map_or(0, |s| s.capacity());
            b.saturating_sub(store)
        })
    }

    /// Start new items while the in-flight bound and memory budget allow.
    pub(super) fn admit(&mut self) {
        while self.next_item < self.items.len()
            && self.active.len() < self.opts.max_in_flight.max(1)
        {
            // The memory budget: admit an item only when the largest item
            // seen so far still fits beside those in flight. While an item
            // is loading its size is unknown, so wait for it.
            if let Some(budget) = self.items_budget()
                && !self.active.is_empty()
                && (self.active.values().any(|s| s.loading > 0)
                    || self.held_bytes() + self.max_item_bytes > budget)
            {
                break;
            }
            let idx = self.next_item;
            self.next_item += 1;
            let needed = self.needed_for(idx);
            let remaining = needed.iter().filter(|&&b| b).count();
            if remaining == 0 {
                self.items_skipped += 1;
                tracing::info!(item = %self.items[idx], "outputs exist; skipped (--resume)");
                for bar in self.bars.iter().flatten() {
                    if bar.length() == Some(self.items.len() as u64) {
                        bar.inc(1);
                    }
                }
                continue;
            }
            let n = self.graph.nodes.len();
            let loading = self
                .stream_nodes
                .iter()
                .filter(|&&i| needed[i] && self.graph.nodes[i].descriptor.kind == NodeKind::Source)
                .count();
            self.active.insert(
                idx,
                ItemState {
                    values: HashMap::new(),
                    bytes: 0,
                    needed,
                    started: vec![false; n],
                    remaining,
                    loading,
                },
            );
            self.max_in_flight_seen = self.max_in_flight_seen.max(self.active.len());
        }
    }

    /// Which per-item nodes must run for item `idx`: with `--resume`, a
    /// writer whose files exist is skipped, and so is everything only it needed.
    pub(super) fn needed_for(&self, idx: usize) -> Vec<bool> {
        let n = self.graph.nodes.len();
        let mut needed = vec![false; n];
        let item = &self.items[idx];
        for &i in self.stream_nodes.iter().rev() {
            let consumers_needed = self.graph.edges.iter().any(|e| e.from == i && needed[e.to]);
            let is_sink = !self.graph.edges.iter().any(|e| e.from == i);
            let base = if self.feeds_scene[i] || !self.opts.resume {
                true
            } else if is_sink {
                match self.built[i].as_ref() {
                    NodeImpl::Map(m) => {
                        let ctx = RunCtx {
                            node_id: &self.graph.nodes[i].id,
                            item: Some(item),
                            placement: &self.placements[i],
                            out_dir: &self.opts.out_dir,
                            outputs: &self.log,
                            train: None,
                            resources: &self.resources,
                        };
                        !m.outputs_exist(&ctx)
                    }
                    _ => true,
                }
            } else {
                false
            };
            needed[i] = base || consumers_needed;
        }
        needed
    }

    pub(super) fn schedule(&mut self, pool: &NodePool) {
        // Per-item nodes, oldest item first so items drain in order.
        let mut ready: Vec<(usize, usize, Inputs)> = Vec::new();
        for (&idx, state) in &self.active {
            for &i in &self.stream_nodes {
                if !state.needed[i] || state.started[i] {
                    continue;
                }
                if let Some(inputs) = self.collect_inputs(i, Some(state)) {
                    ready.push((i, idx, inputs));
                }
            }
        }
        for (i, idx, inputs) in ready {
            if let Some(state) = self.active.get_mut(&idx) {
                state.started[i] = true;
            }
            self.spawn(pool, i, Some(idx), TaskInput::Item(inputs));
        }
        // Scene-level nodes.
        let all_items_done = self.next_item >= self.items.len() && self.active.is_empty();
        for k in 0..self.once_nodes.len() {
            let i = self.once_nodes[k];
            if self.once_started[i] {
                continue;
            }
            let is_gather = self.graph.nodes[i].descriptor.kind == NodeKind::Gather;
            if is_gather && !all_items_done {
                continue;
            }
            let Some(inputs) = self.collect_inputs(i, None) else {
                continue;
            };
            self.once_started[i] = true;
            let task = if is_gather {
                let mut items = self.gathered.remove(&i).unwrap_or_default();
                items.sort_by(|a, b| a.0.cmp(&b.0));
                // Scene-level inputs of a gather are given to every item.
                for (_, item_inputs) in &mut items {
                    for (port, v) in inputs.iter() {
                        item_inputs.insert(port.clone(), v.clone());
                    }
                }
                TaskInput::Gather(GatherInputs { items })
            } else {
                TaskInput::Item(inputs)
            };
            self.spawn(pool, i, None, task);
        }
    }

    /// The inputs of node `i`, or `None` while one is not available yet.
    /// For a gather, only its scene-level inputs (per-item ones are gathered).
    pub(super) fn collect_inputs(&self, i: usize, state: Option<&ItemState>) -> Option<Inputs> {
        let mut inputs = Inputs::new();
        for (port, from, from_port) in &self.inputs[i] {
            let key = (*from, from_port.clone());
            let v = match self.graph.nodes[*from].rate {
                Rate::Stream => match state {
                    Some(s) => s.values.get(&key)?.clone(),
                    None => continue,
                },
                Rate::Once => self.once_values.get(&key)?.clone(),
            };
            inputs.insert(port.clone(), v);
        }
        Some(inputs)
    }

    pub(super) fn spawn(
        &mut self,
        pool: &NodePool,
        i: usize,
        item: Option<usize>,
        input: TaskInput,
    ) {
        self.in_flight += 1;
        let node = self.built[i].clone();
        let id = self.graph.nodes[i].id.clone();
        let placement = self.placements[i].clone();
        let key = item.map(|idx| self.items[idx].clone());
        let out_dir = self.opts.out_dir.clone();
        let log = self.log.clone();
        let resources = self.resources.clone();
        let tx = self.tx.clone();
        let train = self.train;
        let budget = self.opts.memory_budget.zip(self.items_budget());
        let fixed_store = self.opts.feature_store.is_some();
        let job = move || {
            let start = Instant::now();
            let ctx = RunCtx {
                node_id: &id,
                item: key.as_ref(),
                placement: &placement,
                out_dir: &out_dir,
                outputs: &log,
                train,
                resources: &resources,
            };
            let outcome = catch_unwind(AssertUnwindSafe(|| match (node.as_ref(), &input) {
                (NodeImpl::Source(s), _) => match key.as_ref() {
                    Some(k) => s.load(&ctx, k),
                    None => Err(NodeError::msg(
                        "a source node was scheduled without an item (internal error)",
                    )),
                },
                (NodeImpl::Map(m), TaskInput::Item(inputs)) => {
                    match (budget, m.working_memory(inputs)) {
                        (Some((total, room)), Some(need)) if need > room => {
                            Err(over_budget(need, room, total, fixed_store))
                        }
                        _ => m.run(&ctx, inputs),
                    }
                }
                (NodeImpl::Gather(g), TaskInput::Gather(inputs)) => g.run(&ctx, inputs),
                _ => Err(NodeError::msg(
                    "node scheduled with the wrong kind of input (internal error)",
                )),
            }));
            let item_name = key.as_ref().map(|k| k.name.clone());
            let result = match outcome {
                Ok(Ok(out)) => Ok(out),
                Ok(Err(source)) => Err(ExecError::Node {
                    node: id.clone(),
                    item: item_name,
                    source,
                }),
                Err(panic) => Err(ExecError::Panic {
                    node: id.clone(),
                    item: item_name,
                    message: panic_message(&panic),
                }),
            };
            // The receiver lives until every task has reported.
            let _ = tx.send(Done {
                node: i,
                item,
                result,
                elapsed: start.elapsed(),
            });
        };
        match (&self.placements[i], &self.gpu_tx) {
            (Placement::Gpu(_), Some(gtx)) => {
                if let Err(e) = gtx.send(Box::new(job)) {
                    // The GPU thread is gone; run the job here rather than lose it.
                    (e.into_inner())();
                }
            }
            _ => pool.spawn(Box::new(job)),
        }
    }

    pub(super) fn complete(
        &mut self,
        i: usize,
        item: Option<usize>,
        outputs: Outputs,
    ) -> Result<(), ExecError> {
        let declared = &self.graph.nodes[i].descriptor.outputs;
        if let Some(bar) = &self.bars[i] {
            bar.inc(1);
        }
        match item {
            Some(idx) => {
                let item_name = self.items[idx].name.clone();
                let Some(state) = self.active.get_mut(&idx) else {
                    return Ok(());
                };
                for (port, v) in outputs.values {
                    let spec = declared.iter().find(|p| p.name == port);
                    if let (Some(tap), Some(spec)) = (self.loss_tap.as_mut(), spec)
                        && spec.ty == LOSS
                    {
                        // Back-propagated now, so the sample's autodiff graph
                        // is freed before the next sample runs.
                        tap(i, &self.items[idx], &v)?;
                        continue;
                    }
                    if spec.is_some() {
                        state.bytes += v.bytes() as u64;
                        state.values.insert((i, port), v);
                    }
                }
                // A declared output that a node downstream needs but this
                // run did not produce would leave the item waiting forever.
                if let Some(e) = self.graph.edges.iter().find(|e| {
                    e.from == i
                        && state.needed[e.to]
                        && !state.values.contains_key(&(i, e.from_port.clone()))
                }) {
                    return Err(ExecError::Node {
                        node: self.graph.nodes[i].id.clone(),
                        item: Some(item_name),
                        source: NodeError::msg(format!(
                            "produced no `{}` output, which node `{}` needs (is the node configured to produce it?)",
                            e.from_port, self.graph.nodes[e.to].id
                        )),
                    });
                }
                state.remaining -= 1;
                if self.graph.nodes[i].descriptor.kind == NodeKind::Source {
                    state.loading = state.loading.saturating_sub(1);
                }
                self.max_item_bytes = self.max_item_bytes.max(state.bytes);
                tracing::debug!(node = %self.graph.nodes[i].id, item = %item_name, "done");
                if state.remaining == 0 {
                    self.retire(idx);
                }
            }
            None => {
                self.once_done[i] = true;
                for (port, v) in outputs.values {
                    self.once_values.insert((i, port), v);
                }
                tracing::debug!(node = %self.graph.nodes[i].id, "done");
            }
        }
        Ok(())
    }

    /// Every per-item node is done for item `idx`: hand its values to the
    /// gather nodes and free the rest.
    pub(super) fn retire(&mut self, idx: usize) {
        let Some(state) = self.active.remove(&idx) else {
            return;
        };
        self.retired += 1;
        tracing::info!(
            "view {} done ({}/{}, {} in flight)",
            self.items[idx],
            self.retired + self.items_skipped,
            self.items.len(),
            self.active.len()
        );
        // Every gather, also those a `--shard` run leaves out of `once_nodes`.
        for g in 0..self.graph.nodes.len() {
            if self.graph.nodes[g].descriptor.kind != NodeKind::Gather {
                continue;
            }
            let mut inputs = Inputs::new();
            for (port, from, from_port) in &self.inputs[g] {
                if let Some(v) = state.values.get(&(*from, from_port.clone())) {
                    inputs.insert(port.clone(), v.clone());
                }
            }
            self.gathered
                .entry(g)
                .or_default()
                .push((self.items[idx].clone(), inputs));
        }
    }
}

pub(super) enum TaskInput {
    Item(Inputs),
    Gather(GatherInputs),
}

pub(super) fn panic_message(p: &Box<dyn std::any::Any + Send>) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "unknown panic payload".into()
    }
}

/// The threads node jobs run on: plain threads, not the compute pool's.
/// A node job may wait (the per-image store waits for a value another job
/// is computing); on a compute-pool thread such a wait can sit inside the
/// join of the very computation it waits for (rayon runs queued jobs while
/// a worker joins), and deadlock. Here a waiting job holds no compute
/// worker, and no compute worker ever runs a node job.
pub(super) struct NodePool {
    tx: Option<crossbeam_channel::Sender<Job>>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl NodePool {
    pub(super) fn new(threads: usize) -> Result<Self, ExecError> {
        let (tx, rx) = crossbeam_channel::unbounded::<Job>();
        let threads = (0..threads.max(1))
            .map(|i| {
                let rx = rx.clone();
                std::thread::Builder::new()
                    .name(format!("mvsflow-node-{i}"))
                    .spawn(move || {
                        for job in rx {
                            job();
                        }
                    })
                    .map_err(|e| ExecError::Plan(format!("cannot start the node threads: {e}")))
            })
            .collect::<Result<_, _>>()?;
        Ok(NodePool {
            tx: Some(tx),
            threads,
        })
    }

    pub(super) fn spawn(&self, job: Job) {
        if let Some(tx) = &self.tx
            && let Err(e) = tx.send(job)
        {
            // Every node thread is gone (they end only when the pool is
            // dropped); run the job here rather than lose it.
            (e.into_inner())();
        }
    }
}

impl Drop for NodePool {
    fn drop(&mut self) {
        self.tx = None;
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// The error of an item that needs more working memory than the budget
/// leaves for the items in flight: what it needs and the budget that
/// would hold it (the per-image store keeps its share of any budget).
/// The error of an item that needs `need` bytes where the items have
/// `room` of the `total` budget. The store takes a share of the budget, so
/// the budget to suggest is scaled by need/room, unless `--feature-store`
/// fixed its size: then the store stays and the items need `need` beside it.
fn over_budget(need: u64, room: u64, total: u64, fixed_store: bool) -> NodeError {
    use crate::output::human_bytes;
    let store = total.saturating_sub(room);
    let wanted = if fixed_store {
        (need + store) as f64
    } else {
        need as f64 / (room as f64 / total.max(1) as f64).max(1e-9)
    };
    let wanted = if wanted < 1e9 {
        format!("{}M", (wanted / 1e6).ceil().max(1.0))
    } else {
        format!("{}G", (wanted / 1e9).ceil())
    };
    NodeError::msg(format!(
        "needs about {} of working memory for this item, more than the {} that \
         --memory-budget {} leaves for the items in flight (the per-image store takes {}); \
         pass --memory-budget {wanted} or more, or lower the resolution or the neighbour count",
        human_bytes(need),
        human_bytes(room),
        human_bytes(total),
        human_bytes(store)
    ))
}

#[cfg(test)]
mod tests {
    use super::over_budget;

    #[test]
    fn over_budget_suggests_a_budget_that_fits() {
        // The store takes half of a 1 GB budget; 2 GB needed: 4 GB (the
        // store grows with the budget).
        let e = over_budget(2_000_000_000, 500_000_000, 1_000_000_000, false).to_string();
        assert!(e.contains("--memory-budget 4G or more"), "{e}");
        // --feature-store fixed the store at 900 MB: it stays, so 2.9 GB.
        let e = over_budget(2_000_000_000, 100_000_000, 1_000_000_000, true).to_string();
        assert!(e.contains("--memory-budget 3G or more"), "{e}");
        // A store as large as the budget leaves no room: still a finite budget.
        let e = over_budget(5_000_000, 0, 8_000_000, true).to_string();
        assert!(e.contains("--memory-budget 13M or more"), "{e}");
    }
}
