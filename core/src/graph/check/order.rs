//! The order of a graph: topological sort, cycles reported with their full path, and which nodes run per item or once per scene.

use super::*;

/// Topological order (Kahn's algorithm on petgraph, stable by declaration
/// order), or the nodes of one cycle.
pub(super) fn topo_order(nodes: &[GraphNode], edges: &[Edge]) -> Result<Vec<usize>, Vec<usize>> {
    let mut g = petgraph::graph::DiGraph::<usize, ()>::new();
    let ix: Vec<_> = (0..nodes.len()).map(|i| g.add_node(i)).collect();
    for e in edges {
        g.update_edge(ix[e.from], ix[e.to], ());
    }
    match petgraph::algo::toposort(&g, None) {
        Ok(order) => Ok(order.into_iter().map(|n| g[n]).collect()),
        Err(cycle) => Err(find_cycle(&g, cycle.node_id())),
    }
}

pub(super) fn find_cycle(
    g: &petgraph::graph::DiGraph<usize, ()>,
    start: petgraph::graph::NodeIndex,
) -> Vec<usize> {
    // The strongly connected component of `start` holds a cycle through it;
    // walk a shortest path back to `start` by BFS inside it.
    let sccs = petgraph::algo::tarjan_scc(g);
    let comp = sccs
        .into_iter()
        .find(|c| c.contains(&start))
        .unwrap_or_default();
    let mut prev = HashMap::new();
    let mut queue = std::collections::VecDeque::from([start]);
    while let Some(n) = queue.pop_front() {
        for m in g.neighbors(n) {
            if !comp.contains(&m) || prev.contains_key(&m) {
                continue;
            }
            prev.insert(m, n);
            if m == start {
                let mut path = vec![g[start]];
                let mut cur = n;
                while cur != start {
                    path.push(g[cur]);
                    cur = prev[&cur];
                }
                path.push(g[start]);
                path.reverse();
                return path;
            }
            queue.push_back(m);
        }
    }
    vec![g[start], g[start]]
}

pub(super) fn report_cycle(
    cycle: &[usize],
    nodes: &[GraphNode],
    edges: &[Edge],
    diags: &mut Diagnostics,
) {
    let names: Vec<String> = cycle
        .iter()
        .map(|&i| format!("`{}`", nodes[i].id))
        .collect();
    let first = cycle[0];
    let mut d = Diagnostic::error(format!("the graph has a cycle: {}", names.join(" -> ")))
        .at_opt(nodes[first].loc.pair())
        .label("the cycle starts here")
        .note("a graph must be acyclic: every value flows from sources to sinks");
    for w in cycle.windows(2) {
        if let Some(e) = edges.iter().find(|e| e.from == w[0] && e.to == w[1]) {
            d = d.note(format!(
                "`{}.{}` feeds `{}` input `{}`",
                nodes[e.from].id, e.from_port, nodes[e.to].id, e.to_port
            ));
        }
    }
    diags.push(d);
}

/// Per-view or scene-level: sources stream, gathers produce one value, and a
/// per-item node streams when any input streams. A streaming node may not
/// read a value that exists only after a gather has seen every view.
pub(super) fn assign_rates(
    nodes: &mut [GraphNode],
    edges: &[Edge],
    order: &[usize],
    diags: &mut Diagnostics,
) {
    let mut after_gather = vec![false; nodes.len()];
    for &i in order {
        let incoming: Vec<&Edge> = edges.iter().filter(|e| e.to == i).collect();
        let any_stream = incoming.iter().any(|e| nodes[e.from].rate == Rate::Stream);
        let post = incoming
            .iter()
            .any(|e| after_gather[e.from] || nodes[e.from].descriptor.kind == NodeKind::Gather);
        let rate = match nodes[i].descriptor.kind {
            NodeKind::Source => Rate::Stream,
            NodeKind::Gather => {
                if !any_stream && !incoming.is_empty() {
                    diags.push(
                        Diagnostic::error(format!(
                            "gather node `{}` has no per-view input",
                            nodes[i].id
                        ))
                        .at_opt(nodes[i].loc.pair())
                        .note(
                            "a gather node collects a per-view value from every view of the scene",
                        ),
                    );
                }
                Rate::Once
            }
            NodeKind::Map if any_stream => Rate::Stream,
            NodeKind::Map => Rate::Once,
        };
        if rate == Rate::Stream && post {
            let e = incoming.iter().find(|e| {
                after_gather[e.from] || nodes[e.from].descriptor.kind == NodeKind::Gather
            });
            if let Some(e) = e {
                diags.push(
                    Diagnostic::error(format!(
                        "node `{}` runs per view, but input `{}` comes from `{}`, which exists only after every view was gathered",
                        nodes[i].id, e.to_port, nodes[e.from].id
                    ))
                    .at_opt(e.loc.pair())
                    .help("feed it from per-view nodes, or make the consumer run after the gather on scene-level values only"),
                );
            }
        }
        after_gather[i] = post || nodes[i].descriptor.kind == NodeKind::Gather;
        nodes[i].rate = rate;
    }
}
