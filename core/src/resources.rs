//! Run-scoped resources: values that the nodes of one run share (loaded
//! checkpoints, the modules a training session updates, per-image caches),
//! created by the executor for the run and dropped with it. Nodes reach
//! them through `BuildCtx::resources` and `RunCtx::resources`, so two runs
//! in one process (tests, a library user, `mvsflow ablate`) never share
//! state by accident. One value per type, as bevy's `World` resources: a
//! node crate defines a type for each kind of shared state it keeps.

use std::any::{Any, TypeId};
use std::collections::HashMap;
use std::fmt;
use std::sync::{Arc, Mutex};

/// The resources of one run (cheap to share: hand out `&Resources` or clone
/// the `Arc` the executor holds).
#[derive(Default)]
pub struct Resources {
    map: Mutex<HashMap<TypeId, Arc<dyn Any + Send + Sync>>>,
}

impl Resources {
    pub fn new() -> Self {
        Self::default()
    }

    /// The resource of type `T`, made by `init` the first time it is asked
    /// for. `init` runs without the lock held (it may use other
    /// resources); when two threads race, the first value stored wins.
    pub fn get_or_init<T: Any + Send + Sync>(&self, init: impl FnOnce() -> T) -> Arc<T> {
        if let Some(v) = self.get::<T>() {
            return v;
        }
        let fresh: Arc<dyn Any + Send + Sync> = Arc::new(init());
        let stored = self
            .lock()
            .entry(TypeId::of::<T>())
            .or_insert(fresh)
            .clone();
        stored
            .downcast::<T>()
            .unwrap_or_else(|_| unreachable!("resources are keyed by their own TypeId"))
    }

    /// The resource of type `T`, if one was stored.
    pub fn get<T: Any + Send + Sync>(&self) -> Option<Arc<T>> {
        let v = self.lock().get(&TypeId::of::<T>())?.clone();
        v.downcast::<T>().ok()
    }

    /// Store `value` as the resource of type `T`, replacing any before.
    pub fn insert<T: Any + Send + Sync>(&self, value: T) {
        self.lock().insert(TypeId::of::<T>(), Arc::new(value));
    }

    /// How many resources the run holds.
    pub fn len(&self) -> usize {
        self.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<TypeId, Arc<dyn Any + Send + Sync>>> {
        // A panic while holding the lock left the map itself consistent
        // (every operation is one insert or lookup).
        self.map.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl fmt::Debug for Resources {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Resources({} held)", self.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Default)]
    struct Counter(std::sync::atomic::AtomicUsize);

    #[test]
    fn one_value_per_type_and_per_run() {
        let run = Resources::new();
        let a = run.get_or_init(Counter::default);
        a.0.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let b = run.get_or_init(|| -> Counter { unreachable!("already there") });
        assert!(Arc::ptr_eq(&a, &b));
        assert_eq!(b.0.load(std::sync::atomic::Ordering::Relaxed), 1);
        // Another run starts empty.
        let other = Resources::new();
        assert!(other.get::<Counter>().is_none());
        other.insert(7u32);
        assert_eq!(*other.get::<u32>().unwrap(), 7);
        assert_eq!((run.len(), other.len()), (1, 1));
    }
}
