//! Where the network's time goes, by op class, for `mvsflow-bench`: wall
//! time spent in the encoders, the correlation (pyramid build, lookups and
//! aggregation), the update block's convolutions and the rest of the update
//! block (gates, concatenations, disparity features).
//!
//! Off unless [`enable`] is called: then every timed region adds its
//! nanoseconds to a process-wide counter. On the CPU (burn flex) every op
//! has finished when it returns, so a region's wall time is its ops' time;
//! on wgpu ops are queued and the split is not meaningful.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

/// An op class of the forward pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OpClass {
    /// Feature and context encoders, convolutions included.
    Encoders = 0,
    /// Correlation pyramid, lookups and neighbour aggregation.
    Correlation = 1,
    /// The whole update block (its convolutions are also in `UpdateConvs`).
    Update = 2,
    /// The update block's convolutions.
    UpdateConvs = 3,
}

static ENABLED: AtomicBool = AtomicBool::new(false);
static NANOS: [AtomicU64; 4] = [const { AtomicU64::new(0) }; 4];

/// Start (or stop) accumulating.
pub fn enable(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

/// Seconds per class since the last call, and the counters reset.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Breakdown {
    pub encoders: f64,
    pub correlation: f64,
    /// The update block's convolutions.
    pub update_convs: f64,
    /// The update block less its convolutions.
    pub update_other: f64,
}

/// The accumulated seconds, and reset to zero.
pub fn take() -> Breakdown {
    let s = |c: OpClass| NANOS[c as usize].swap(0, Ordering::Relaxed) as f64 * 1e-9;
    let (encoders, correlation) = (s(OpClass::Encoders), s(OpClass::Correlation));
    let (update, update_convs) = (s(OpClass::Update), s(OpClass::UpdateConvs));
    Breakdown {
        encoders,
        correlation,
        update_convs,
        update_other: (update - update_convs).max(0.0),
    }
}

/// `f()`, its wall time added to `class` when profiling is on.
pub fn timed<T>(class: OpClass, f: impl FnOnce() -> T) -> T {
    if !ENABLED.load(Ordering::Relaxed) {
        return f();
    }
    let t = Instant::now();
    let out = f();
    NANOS[class as usize].fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn regions_add_up_and_reset() {
        enable(true);
        timed(OpClass::Update, || {
            timed(OpClass::UpdateConvs, || {
                std::thread::sleep(std::time::Duration::from_millis(20))
            });
            std::thread::sleep(std::time::Duration::from_millis(10));
        });
        enable(false);
        // Other tests may time regions concurrently; they only add.
        let b = take();
        assert!(b.update_convs >= 0.019, "{b:?}");
        assert!(b.update_other >= 0.009, "{b:?}");
    }
}
