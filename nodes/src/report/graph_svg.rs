//! The run's graph drawn as SVG: nodes of one subgraph instance (`net/…`)
//! folded into one box, boxes in columns by their longest path from a
//! source, edges as curves from output to input.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;

use mvsflow_core::executor::manifest::GraphRecord;

use super::esc;

const BOX_W: f64 = 190.0;
const BOX_H: f64 = 46.0;
const GAP_X: f64 = 70.0;
const GAP_Y: f64 = 22.0;
const PAD: f64 = 12.0;

/// A box: one node, or one subgraph instance with its node count.
struct GBox {
    id: String,
    label: String,
    members: usize,
}

/// The group a flat node id belongs to: its first path segment.
fn group_of(id: &str) -> &str {
    id.split('/').next().unwrap_or(id)
}

pub fn render(g: &GraphRecord) -> String {
    let mut boxes: Vec<GBox> = Vec::new();
    let mut index: BTreeMap<&str, usize> = BTreeMap::new();
    for n in &g.nodes {
        let group = group_of(&n.id);
        match index.get(group) {
            Some(&i) => {
                boxes[i].members += 1;
                boxes[i].label = format!("subgraph · {} nodes", boxes[i].members);
            }
            None => {
                index.insert(group, boxes.len());
                boxes.push(GBox {
                    id: group.to_string(),
                    label: n.type_name.clone(),
                    members: 1,
                });
            }
        }
    }
    let mut edges: BTreeSet<(usize, usize)> = BTreeSet::new();
    for e in &g.edges {
        let (a, b) = (index[group_of(&e.from)], index[group_of(&e.to)]);
        if a != b {
            edges.insert((a, b));
        }
    }
    // Longest path from a source; the graph is acyclic (checked at load),
    // and folding subgraphs keeps it so unless a subgraph feeds itself
    // through an outside node, which the iteration bound cuts.
    let mut layer = vec![0usize; boxes.len()];
    for _ in 0..boxes.len() {
        let mut changed = false;
        for &(a, b) in &edges {
            if layer[b] < layer[a] + 1 && layer[a] < boxes.len() {
                layer[b] = layer[a] + 1;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    let columns = layer.iter().max().map_or(0, |m| m + 1);
    let mut rows = vec![0usize; columns];
    let mut pos = vec![(0.0, 0.0); boxes.len()];
    for (i, &l) in layer.iter().enumerate() {
        pos[i] = (
            PAD + l as f64 * (BOX_W + GAP_X),
            PAD + rows[l] as f64 * (BOX_H + GAP_Y),
        );
        rows[l] += 1;
    }
    let width = PAD * 2.0 + columns as f64 * (BOX_W + GAP_X) - GAP_X;
    let height =
        PAD * 2.0 + rows.iter().max().copied().unwrap_or(0) as f64 * (BOX_H + GAP_Y) - GAP_Y;
    let mut svg = format!(
        "<div class=\"scroll\"><svg class=\"graph\" xmlns=\"http://www.w3.org/2000/svg\" width=\"{width:.0}\" height=\"{height:.0}\" viewBox=\"0 0 {width:.0} {height:.0}\" role=\"img\" aria-label=\"the run's node graph\">\
         <defs><marker id=\"arrow\" viewBox=\"0 0 10 10\" refX=\"10\" refY=\"5\" markerWidth=\"7\" markerHeight=\"7\" orient=\"auto\"><path d=\"M0,0 L10,5 L0,10 z\" fill=\"#777\"/></marker></defs>"
    );
    for &(a, b) in &edges {
        let (x0, y0) = (pos[a].0 + BOX_W, pos[a].1 + BOX_H / 2.0);
        let (x1, y1) = (pos[b].0, pos[b].1 + BOX_H / 2.0);
        let dx = ((x1 - x0) / 2.0).max(30.0);
        let _ = write!(
            svg,
            "<path d=\"M{x0:.1},{y0:.1} C{:.1},{y0:.1} {:.1},{y1:.1} {x1:.1},{y1:.1}\" fill=\"none\" stroke=\"#777\" stroke-width=\"1.3\" marker-end=\"url(#arrow)\"/>",
            x0 + dx,
            x1 - dx
        );
    }
    for (i, b) in boxes.iter().enumerate() {
        let (x, y) = pos[i];
        let class = if b.members > 1 { "sub" } else { "node" };
        let _ = write!(
            svg,
            "<g class=\"{class}\"><title>{}</title><rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{BOX_W}\" height=\"{BOX_H}\" rx=\"6\"/>\
             <text x=\"{:.1}\" y=\"{:.1}\" class=\"id\">{}</text><text x=\"{:.1}\" y=\"{:.1}\" class=\"ty\">{}</text></g>",
            esc(&format!("{} ({})", b.id, b.label)),
            x + 10.0,
            y + 19.0,
            esc(&truncate(&b.id, 24)),
            x + 10.0,
            y + 36.0,
            esc(&truncate(&b.label, 28))
        );
    }
    svg.push_str("</svg></div>");
    svg
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        let mut t: String = s.chars().take(n - 1).collect();
        t.push('…');
        t
    }
}
