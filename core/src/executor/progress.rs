//! Progress bars: one per long stage (per-item nodes and gathers).

use super::*;

pub(super) fn progress_bars(
    graph: &Graph,
    opts: &ExecOptions,
    items: usize,
) -> Vec<Option<ProgressBar>> {
    let target = if opts.progress {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    };
    let multi = MultiProgress::with_draw_target(target);
    let style = ProgressStyle::with_template(
        "{prefix:>24.bold} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar())
    .progress_chars("=> ");
    graph
        .nodes
        .iter()
        .map(|n| {
            // One bar per long stage: per-item nodes and gathers. Writers and
            // cheap scene-level nodes stay silent.
            let len = match (n.rate, n.descriptor.kind) {
                (Rate::Stream, _) if items > 1 => items as u64,
                (Rate::Once, NodeKind::Gather) => 1,
                _ => return None,
            };
            let bar = multi.add(ProgressBar::new(len));
            bar.set_style(style.clone());
            bar.set_prefix(n.id.clone());
            Some(bar)
        })
        .collect()
}
