//! The per-image store: values computed from one image (its encoder
//! features at one resolution, say) that several items of a run use. In
//! multi-view stereo every image is a neighbour of about as many reference
//! views as it has neighbours itself, so a node that computes per-image
//! values once and looks them up afterwards saves that many passes.
//!
//! The store is a run resource ([`crate::Resources`]) with a byte bound:
//! the least recently used values are evicted when a new one would exceed
//! it, and a later miss computes the value again. It counts what that costs
//! (values recomputed, seconds spent on them), and the executor reports it
//! with the run.
//!
//! Keys are an image's identity, a hash of its pixels that the node crate
//! computes ([`ImageId`]: the same image decoded twice, after its first copy
//! was freed, is the same image), and a slot naming the value
//! (`"<node id>@1"`).

use std::any::Any;
use std::collections::HashMap;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Bytes the store may hold when the run sets no memory budget.
pub const DEFAULT_CAPACITY: u64 = 1 << 30;

/// The share of `--memory-budget` given to the store (the rest bounds the
/// items in flight).
pub const BUDGET_SHARE: f64 = 0.5;

type AnyArc = Arc<dyn Any + Send + Sync>;

/// The identity of an image: a hash of its size and pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ImageId(pub u64);

impl ImageId {
    /// The id of an image of `width` x `height` with these `pixels`.
    pub fn of_pixels(width: u32, height: u32, pixels: &[u8]) -> Self {
        use std::hash::Hasher;
        let mut h = std::collections::hash_map::DefaultHasher::new();
        h.write_u32(width);
        h.write_u32(height);
        h.write(pixels);
        ImageId(h.finish())
    }
}

enum State {
    /// A worker is computing it.
    Pending,
    Ready(AnyArc),
    /// Dropped to stay within the capacity (or too large to keep).
    Evicted,
}

struct Entry {
    state: State,
    bytes: u64,
    last_use: u64,
    /// What computing the value took, charged again if it is recomputed.
    cost: Duration,
}

#[derive(Default)]
struct Inner {
    entries: HashMap<(ImageId, String), Entry>,
    held: u64,
    clock: u64,
    stats: StoreStats,
}

/// What the store did during a run.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StoreStats {
    /// Values computed for the first time.
    pub computed: u64,
    /// Lookups answered from the store.
    pub reused: u64,
    /// Values dropped to stay within the capacity.
    pub evicted: u64,
    /// Values computed again after an eviction.
    pub recomputed: u64,
    /// Seconds spent recomputing evicted values: the price of the bound.
    pub recompute_seconds: f64,
    /// Values computed by a second worker while the first was computing
    /// them (not stored twice).
    pub raced: u64,
    /// The most bytes held at once.
    pub peak_bytes: u64,
}

impl StoreStats {
    /// One line for the run's log.
    pub fn summary(&self, capacity: u64) -> String {
        format!(
            "per-image store: {} computed, {} reused, {} evicted, {} recomputed ({:.1} s), {} computed twice by concurrent views, peak {:.0} MiB of {:.0} MiB",
            self.computed,
            self.reused,
            self.evicted,
            self.recomputed,
            self.recompute_seconds,
            self.raced,
            self.peak_bytes as f64 / (1u64 << 20) as f64,
            capacity as f64 / (1u64 << 20) as f64,
        )
    }
}

/// Per-image values shared by the items of one run, within a byte bound.
pub struct ImageStore {
    capacity: u64,
    inner: Mutex<Inner>,
    /// Signalled whenever a pending value is stored or released.
    settled: Condvar,
}

impl Default for ImageStore {
    fn default() -> Self {
        Self::new(DEFAULT_CAPACITY)
    }
}

/// What a lookup found for one image.
enum Found {
    Hit(AnyArc),
    /// This caller computes it (it was missing, and is now pending).
    Mine,
    /// Another worker is computing it.
    Wait,
}

impl ImageStore {
    /// A store that holds at most `capacity` bytes (a value larger than
    /// that is returned but not kept).
    pub fn new(capacity: u64) -> Self {
        ImageStore {
            capacity,
            inner: Mutex::new(Inner::default()),
            settled: Condvar::new(),
        }
    }

    /// The store for a run with `memory_budget` (its [`BUDGET_SHARE`]), or
    /// [`DEFAULT_CAPACITY`] without one; `capacity` overrides either (kept
    /// within the budget).
    pub fn for_budget(memory_budget: Option<u64>, capacity: Option<u64>) -> Self {
        let share = memory_budget.map_or(DEFAULT_CAPACITY, |b| (b as f64 * BUDGET_SHARE) as u64);
        Self::new(match (capacity, memory_budget) {
            (Some(c), Some(b)) => c.min(b),
            (Some(c), None) => c,
            (None, _) => share,
        })
    }

    pub fn capacity(&self) -> u64 {
        self.capacity
    }

    pub fn stats(&self) -> StoreStats {
        self.lock().stats
    }

    /// The value of `slot` for `image`: from the store, or made by
    /// `compute` (which returns the value and its size in bytes) and stored.
    pub fn get_or_compute<T: Any + Send + Sync, E>(
        &self,
        image: ImageId,
        slot: &str,
        compute: impl FnOnce() -> Result<(T, u64), E>,
    ) -> Result<Arc<T>, E> {
        let mut compute = Some(compute);
        let mut values = self.get_or_compute_many(&[image], slot, |_| {
            let compute = compute.take().expect("one batch per call");
            compute().map(|v| vec![v])
        })?;
        Ok(values.pop().expect("one value per image"))
    }

    /// The values of `slot` for `images`, in order: those the store holds,
    /// and the missing ones made by one call of `compute` with their
    /// positions in `images` (it returns each value and its size in bytes,
    /// in that order).
    ///
    /// A value another worker is computing at that moment is waited for,
    /// after this caller has computed the values that are its own (so a
    /// waiting caller holds no pending value, and waits cannot form a
    /// cycle). The executor runs node jobs on threads of their own, never
    /// on the compute pool, so a wait never holds up the computation it
    /// waits for. Called from a compute-pool thread instead (where rayon
    /// may have nested the call inside another computation's join), it
    /// computes such values itself rather than wait, and counts the race.
    pub fn get_or_compute_many<T: Any + Send + Sync, E>(
        &self,
        images: &[ImageId],
        slot: &str,
        mut compute: impl FnMut(&[usize]) -> Result<Vec<(T, u64)>, E>,
    ) -> Result<Vec<Arc<T>>, E> {
        let mut values: Vec<Option<Arc<T>>> = vec![None; images.len()];
        let mut todo: Vec<usize> = (0..images.len()).collect();
        // Round 1 computes this caller's own values; round 2 re-checks the
        // ones another worker was computing and computes what is left.
        for round in 0..2 {
            let found: Vec<(usize, Found)> = {
                let mut guard = self.lock();
                todo.iter()
                    .map(|&i| (i, guard.find(images[i], slot)))
                    .collect()
            };
            let mut waiting = Vec::new();
            let mut batch = Vec::new();
            for (i, f) in found {
                match f {
                    Found::Hit(v) => values[i] = Some(downcast(v)),
                    Found::Mine => batch.push((i, true)),
                    Found::Wait if round == 0 => waiting.push(i),
                    // Still pending after round 1: this is a compute-pool
                    // thread, which does not wait; compute it here too.
                    Found::Wait => batch.push((i, false)),
                }
            }
            if !batch.is_empty() {
                let positions: Vec<usize> = batch.iter().map(|&(i, _)| i).collect();
                let mine: Vec<usize> = batch.iter().filter(|b| b.1).map(|b| b.0).collect();
                let start = Instant::now();
                let made = match self.unwind_safe(images, slot, &mine, || compute(&positions)) {
                    Ok(made) => made,
                    Err(e) => {
                        self.release(images, slot, &mine);
                        return Err(e);
                    }
                };
                assert_eq!(made.len(), positions.len(), "one value per missing image");
                let cost = start.elapsed() / positions.len() as u32;
                let mut guard = self.lock();
                self.settled.notify_all();
                for (&(i, own), (value, bytes)) in batch.iter().zip(made) {
                    let value = Arc::new(value);
                    if own {
                        guard.store(images[i], slot, value.clone(), bytes, cost, self.capacity);
                    } else {
                        guard.stats.raced += 1;
                    }
                    values[i] = Some(value);
                }
            }
            if waiting.is_empty() {
                break;
            }
            if rayon::current_thread_index().is_none() {
                self.wait_settled(images, slot, &waiting);
            }
            todo = waiting;
        }
        Ok(values
            .into_iter()
            .map(|v| v.expect("every image has its value"))
            .collect())
    }

    /// Block until none of `images[i]` (i in `which`) is pending.
    fn wait_settled(&self, images: &[ImageId], slot: &str, which: &[usize]) {
        let mut guard = self.lock();
        while which.iter().any(|&i| guard.is_pending(images[i], slot)) {
            guard = self.settled.wait(guard).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Drop the pending marks of `mine` (their computation failed), so a
    /// later lookup computes them.
    fn release(&self, images: &[ImageId], slot: &str, mine: &[usize]) {
        let mut guard = self.lock();
        self.settled.notify_all();
        for &i in mine {
            let k = key(images[i], slot);
            // An evicted value's entry keeps its cost (for the recompute
            // count); a new one goes.
            match guard.entries.get_mut(&k) {
                Some(e) if e.cost > Duration::ZERO => e.state = State::Evicted,
                _ => {
                    guard.entries.remove(&k);
                }
            }
        }
    }

    /// Run `f`, the computation of the pending `mine`; if it panics, drop
    /// their pending marks and go on unwinding.
    fn unwind_safe<R>(
        &self,
        images: &[ImageId],
        slot: &str,
        mine: &[usize],
        f: impl FnOnce() -> R,
    ) -> R {
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
            Ok(r) => r,
            Err(payload) => {
                self.release(images, slot, mine);
                std::panic::resume_unwind(payload)
            }
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // Every operation leaves the map consistent before it can panic.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl Inner {
    fn is_pending(&self, image: ImageId, slot: &str) -> bool {
        self.entries
            .get(&key(image, slot))
            .is_some_and(|e| matches!(e.state, State::Pending))
    }

    /// Look `image`'s `slot` up; a missing (or evicted) one becomes
    /// pending, for the caller to compute.
    fn find(&mut self, image: ImageId, slot: &str) -> Found {
        self.clock += 1;
        let clock = self.clock;
        let k = key(image, slot);
        match self.entries.get_mut(&k) {
            Some(e) => match &e.state {
                State::Ready(v) => {
                    e.last_use = clock;
                    self.stats.reused += 1;
                    Found::Hit(v.clone())
                }
                State::Pending => Found::Wait,
                State::Evicted => {
                    e.state = State::Pending;
                    Found::Mine
                }
            },
            None => {
                self.entries.insert(
                    k,
                    Entry {
                        state: State::Pending,
                        bytes: 0,
                        last_use: clock,
                        cost: Duration::ZERO,
                    },
                );
                Found::Mine
            }
        }
    }

    /// Store a value computed for a pending key, evicting the least
    /// recently used values to make room.
    fn store(
        &mut self,
        image: ImageId,
        slot: &str,
        value: AnyArc,
        bytes: u64,
        cost: Duration,
        capacity: u64,
    ) {
        self.clock += 1;
        let clock = self.clock;
        let k = key(image, slot);
        let before = self.entries.get(&k).map_or(Duration::ZERO, |e| e.cost);
        if before > Duration::ZERO {
            self.stats.recomputed += 1;
            self.stats.recompute_seconds += before.as_secs_f64();
        } else {
            self.stats.computed += 1;
        }
        // Remember the first cost: a later recomputation is charged that.
        let cost = if before > Duration::ZERO {
            before
        } else {
            cost.max(Duration::from_nanos(1))
        };
        let state = if bytes > capacity {
            // Too large to keep: remember the key so a second miss counts
            // as a recomputation.
            State::Evicted
        } else {
            while self.held + bytes > capacity {
                let Some(oldest) = self
                    .entries
                    .iter()
                    .filter(|(_, e)| matches!(e.state, State::Ready(_)))
                    .min_by_key(|(_, e)| e.last_use)
                    .map(|(k, _)| k.clone())
                else {
                    break;
                };
                let e = self.entries.get_mut(&oldest).expect("key just found");
                e.state = State::Evicted;
                let freed = e.bytes;
                self.held -= freed;
                self.stats.evicted += 1;
            }
            self.held += bytes;
            self.stats.peak_bytes = self.stats.peak_bytes.max(self.held);
            State::Ready(value)
        };
        self.entries.insert(
            k,
            Entry {
                state,
                bytes,
                last_use: clock,
                cost,
            },
        );
    }
}

fn downcast<T: Any + Send + Sync>(v: AnyArc) -> Arc<T> {
    v.downcast::<T>()
        .unwrap_or_else(|_| panic!("a per-image store slot holds values of one type"))
}

fn key(image: ImageId, slot: &str) -> (ImageId, String) {
    (image, slot.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn never() -> Result<(u64, u64), ()> {
        panic!("the value is in the store")
    }

    fn compute(n: u64) -> impl FnOnce() -> Result<(u64, u64), ()> {
        move || Ok((n, 100))
    }

    #[test]
    fn a_value_is_computed_once_per_image_and_slot() {
        let store = ImageStore::new(1000);
        let a = ImageId::of_pixels(2, 1, &[0, 1, 2, 3, 4, 5]);
        let b = ImageId::of_pixels(1, 2, &[0, 1, 2, 3, 4, 5]);
        assert_ne!(a, b, "the size is part of the identity");
        assert_eq!(a, ImageId::of_pixels(2, 1, &[0, 1, 2, 3, 4, 5]));
        assert_eq!(*store.get_or_compute(a, "f", compute(7)).unwrap(), 7);
        assert_eq!(*store.get_or_compute(a, "f", compute(8)).unwrap(), 7);
        assert_eq!(*store.get_or_compute(b, "f", compute(9)).unwrap(), 9);
        assert_eq!(*store.get_or_compute(a, "g", compute(10)).unwrap(), 10);
        let s = store.stats();
        assert_eq!((s.computed, s.reused, s.evicted), (3, 1, 0));
        assert_eq!(s.peak_bytes, 300);
    }

    #[test]
    fn the_bound_evicts_the_least_recently_used_and_counts_recomputation() {
        let store = ImageStore::new(250);
        let imgs: Vec<_> = (0..3).map(ImageId).collect();
        store.get_or_compute(imgs[0], "f", compute(0)).unwrap();
        store.get_or_compute(imgs[1], "f", compute(1)).unwrap();
        // Touch 0 so 1 is the oldest.
        store.get_or_compute(imgs[0], "f", never).unwrap();
        store.get_or_compute(imgs[2], "f", compute(2)).unwrap();
        assert_eq!(*store.get_or_compute(imgs[0], "f", never).unwrap(), 0);
        // 1 was evicted: computed again (and 2, the oldest now, evicted).
        assert_eq!(
            *store.get_or_compute(imgs[1], "f", compute(11)).unwrap(),
            11
        );
        let s = store.stats();
        assert_eq!((s.computed, s.evicted, s.recomputed), (3, 2, 1));
        assert!(s.peak_bytes <= 250);
    }

    #[test]
    fn a_value_larger_than_the_capacity_is_returned_not_kept() {
        let store = ImageStore::new(50);
        let a = ImageId(0);
        assert_eq!(*store.get_or_compute(a, "f", compute(5)).unwrap(), 5);
        assert_eq!(*store.get_or_compute(a, "f", compute(6)).unwrap(), 6);
        let s = store.stats();
        assert_eq!((s.peak_bytes, s.computed, s.recomputed), (0, 1, 1));
    }

    #[test]
    fn errors_are_not_stored() {
        let store = ImageStore::new(1000);
        let a = ImageId(0);
        let r: Result<Arc<u64>, &str> = store.get_or_compute(a, "f", || Err("no"));
        assert!(r.is_err());
        assert_eq!(*store.get_or_compute(a, "f", compute(3)).unwrap(), 3);
    }

    #[test]
    fn a_batch_computes_only_the_missing_values_in_order() {
        let store = ImageStore::new(10_000);
        let ids: Vec<_> = (0..4).map(ImageId).collect();
        store.get_or_compute(ids[2], "f", compute(20)).unwrap();
        let mut asked = vec![];
        let got = store
            .get_or_compute_many(&ids, "f", |missing: &[usize]| {
                asked.extend_from_slice(missing);
                Ok::<_, ()>(missing.iter().map(|&i| (i as u64 * 10, 100)).collect())
            })
            .unwrap();
        assert_eq!(asked, [0, 1, 3]);
        assert_eq!(got.iter().map(|v| **v).collect::<Vec<_>>(), [0, 10, 20, 30]);
    }

    #[test]
    fn a_worker_computes_its_own_values_before_taking_over_anothers() {
        // A is computing images 0 and 1 when B asks for 0, 1 and 2: B makes
        // 2 first, and finds 0 and 1 stored by A when it looks again.
        let store = ImageStore::new(1 << 20);
        let ids: Vec<_> = (0..3).map(ImageId).collect();
        let (go_tx, go_rx) = std::sync::mpsc::channel::<()>();
        let (started_tx, started_rx) = std::sync::mpsc::channel::<()>();
        std::thread::scope(|s| {
            let (store, ids) = (&store, &ids);
            s.spawn(move || {
                store
                    .get_or_compute_many(&ids[..2], "f", |missing: &[usize]| {
                        started_tx.send(()).unwrap();
                        go_rx.recv().unwrap();
                        Ok::<_, ()>(missing.iter().map(|&i| (i as u64, 8)).collect())
                    })
                    .unwrap();
            });
            started_rx.recv().unwrap();
            let mut asked = vec![];
            let got = store
                .get_or_compute_many(ids, "f", |missing: &[usize]| {
                    asked.push(missing.to_vec());
                    go_tx.send(()).unwrap();
                    while store.stats().computed < 2 {
                        std::thread::yield_now();
                    }
                    Ok::<_, ()>(missing.iter().map(|&i| (i as u64, 8)).collect())
                })
                .unwrap();
            assert_eq!(asked, [vec![2]], "only its own image");
            assert_eq!(got.iter().map(|v| **v).collect::<Vec<_>>(), [0, 1, 2]);
        });
        let st = store.stats();
        assert_eq!((st.computed, st.raced), (3, 0));
    }

    #[test]
    fn concurrent_workers_store_each_value_once() {
        let store = ImageStore::new(1 << 20);
        let ids: Vec<_> = (0..8).map(ImageId).collect();
        let calls = std::sync::atomic::AtomicUsize::new(0);
        std::thread::scope(|s| {
            for t in 0..4 {
                let (store, ids, calls) = (&store, &ids, &calls);
                s.spawn(move || {
                    // Each worker asks for all ids, starting at another one.
                    let mut order = ids.clone();
                    order.rotate_left(t * 2);
                    let got = store
                        .get_or_compute_many(&order, "f", |missing: &[usize]| {
                            calls.fetch_add(missing.len(), std::sync::atomic::Ordering::SeqCst);
                            std::thread::sleep(Duration::from_millis(5));
                            Ok::<_, ()>(missing.iter().map(|&i| (order[i].0, 8)).collect())
                        })
                        .unwrap();
                    for (id, v) in order.iter().zip(got) {
                        assert_eq!(id.0, *v);
                    }
                });
            }
        });
        let s = store.stats();
        assert_eq!(s.computed, 8, "each value stored once");
        assert_eq!(calls.into_inner() as u64, 8 + s.raced);
    }

    #[test]
    fn a_budget_gives_the_store_its_share() {
        assert_eq!(
            ImageStore::for_budget(None, None).capacity(),
            DEFAULT_CAPACITY
        );
        assert_eq!(ImageStore::for_budget(Some(1000), None).capacity(), 500);
        assert_eq!(
            ImageStore::for_budget(Some(1000), Some(100)).capacity(),
            100
        );
        assert_eq!(
            ImageStore::for_budget(Some(1000), Some(5000)).capacity(),
            1000
        );
        assert_eq!(ImageStore::for_budget(None, Some(7)).capacity(), 7);
    }
}
