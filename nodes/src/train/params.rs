//! Learnable parameters of the network nodes. Inference nodes borrow
//! immutable modules from the checkpoint store (`net::weights`); nodes built
//! for training get a [`Shared`] module registered with the training session
//! under its checkpoint prefix, so every node naming the same `weights`
//! trains the same parameters, and the trainer reads gradients and writes
//! updated values through [`Trainable`] without knowing the module types.

use std::any::Any;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, RwLock};

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Device, Gradients, Tensor, TensorData};
use mvsflow_core::{BuildCtx, NodeError};

use crate::net::weights::{load_checkpoint_prefix, shared_weights};
use crate::tensor::device::DeviceKey;

/// A module some nodes use and a trainer may update between samples.
pub struct Shared<M>(Arc<RwLock<Arc<M>>>);

impl<M> Clone for Shared<M> {
    fn clone(&self) -> Self {
        Shared(self.0.clone())
    }
}

impl<M> Shared<M> {
    pub fn new(module: Arc<M>) -> Self {
        Shared(Arc::new(RwLock::new(module)))
    }
    /// The current parameters.
    pub fn get(&self) -> Arc<M> {
        self.0.read().unwrap_or_else(|p| p.into_inner()).clone()
    }
    fn set(&self, module: M) {
        *self.0.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(module);
    }
}

/// One parameter tensor: checkpoint key, shape, values.
#[derive(Clone, Debug, PartialEq)]
pub struct NamedTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// A parameter's name and its gradient (`None`: it did not take part).
pub type NamedGradient = (String, Option<Vec<f32>>);

/// A trainable module seen by the trainer: full checkpoint keys
/// (`module.fnet.conv1.weight`), values, gradients, updates.
pub trait Trainable: Send + Sync {
    /// Key prefix of its tensors (`module.fnet`).
    fn prefix(&self) -> &str;
    /// Every parameter with its current values, in a fixed order.
    fn values(&self) -> Result<Vec<NamedTensor>, NodeError>;
    /// The gradient of every parameter (`None`: it did not take part).
    fn gradients(&self, grads: &Gradients) -> Result<Vec<NamedGradient>, NodeError>;
    /// Replace the values of the named parameters.
    fn set(&self, values: &HashMap<String, Vec<f32>>) -> Result<(), NodeError>;
}

struct Cell<M> {
    prefix: String,
    shared: Shared<M>,
}

/// Visits float parameters with their dotted field paths, giving each as a
/// 1-D tensor with its shape, and its gradient when `grads` is given (taken
/// from the parameter tensor itself, before any reshape).
struct Named<'g, F> {
    path: Vec<String>,
    grads: Option<&'g Gradients>,
    visit: F,
}

impl<F: FnMut(String, Tensor<1>, Option<Tensor<1>>, &[usize])> ModuleVisitor for Named<'_, F> {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        let t = p.val();
        let dims = t.dims().to_vec();
        let n: usize = dims.iter().product();
        let g = self.grads.and_then(|g| t.grad(g)).map(|g| g.reshape([n]));
        let name = self.path.join(".");
        (self.visit)(name, t.reshape([n]), g, &dims);
    }
}

struct Setter<'a> {
    path: Vec<String>,
    values: &'a HashMap<String, Vec<f32>>,
    prefix: &'a str,
    errors: Vec<String>,
}

impl ModuleMapper for Setter<'_> {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let key = format!("{}.{}", self.prefix, self.path.join("."));
        let Some(v) = self.values.get(&key) else {
            return param;
        };
        let (id, old, mapper) = param.consume();
        let dims = old.dims();
        if dims.iter().product::<usize>() != v.len() {
            self.errors
                .push(format!("`{key}`: {} values for shape {dims:?}", v.len()));
            return Param::from_mapped_value(id, old, mapper);
        }
        let device = old.device();
        let t = Tensor::<D>::from_data(TensorData::new(v.clone(), dims), &device).require_grad();
        Param::from_mapped_value(id, t, mapper)
    }
}

fn host(t: Tensor<1>) -> Result<Vec<f32>, NodeError> {
    crate::tensor::device::host_values(t)
}

impl<M: Module + Clone + Send + Sync + 'static> Trainable for Cell<M> {
    fn prefix(&self) -> &str {
        &self.prefix
    }

    fn values(&self) -> Result<Vec<NamedTensor>, NodeError> {
        let module = self.shared.get();
        let mut out = Vec::new();
        let mut err = None;
        let mut v = Named {
            path: vec![],
            grads: None,
            visit: |name: String, t: Tensor<1>, _g, dims: &[usize]| match host(t) {
                Ok(values) => out.push(NamedTensor {
                    name: format!("{}.{name}", self.prefix),
                    shape: dims.to_vec(),
                    values,
                }),
                Err(e) => err = Some(e),
            },
        };
        module.visit(&mut v);
        match err {
            Some(e) => Err(e),
            None => Ok(out),
        }
    }

    fn gradients(&self, grads: &Gradients) -> Result<Vec<NamedGradient>, NodeError> {
        let module = self.shared.get();
        let mut out = Vec::new();
        let mut err = None;
        let mut v = Named {
            path: vec![],
            grads: Some(grads),
            visit: |name: String, _t, g: Option<Tensor<1>>, _dims: &[usize]| {
                let g = match g {
                    Some(g) => match host(g) {
                        Ok(h) => Some(h),
                        Err(e) => {
                            err = Some(e);
                            None
                        }
                    },
                    None => None,
                };
                out.push((format!("{}.{name}", self.prefix), g));
            },
        };
        module.visit(&mut v);
        match err {
            Some(e) => Err(e),
            None => Ok(out),
        }
    }

    fn set(&self, values: &HashMap<String, Vec<f32>>) -> Result<(), NodeError> {
        let module = (*self.shared.get()).clone();
        let mut setter = Setter {
            path: vec![],
            values,
            prefix: &self.prefix,
            errors: vec![],
        };
        let module = module.map(&mut setter);
        if !setter.errors.is_empty() {
            return Err(NodeError::msg(setter.errors.join("; ")));
        }
        self.shared.set(module);
        Ok(())
    }
}

type SessionEntry = (String, Arc<dyn Any + Send + Sync>, Arc<dyn Trainable>);

/// The modules a training run updates (a run resource): one per key
/// prefix, in registration order, shared by every node naming the prefix.
#[derive(Default)]
pub struct TrainSession {
    entries: Mutex<Vec<SessionEntry>>,
}

impl TrainSession {
    /// The trainable modules registered so far, in registration order.
    pub fn params(&self) -> Vec<Arc<dyn Trainable>> {
        self.lock().iter().map(|(_, _, t)| t.clone()).collect()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<SessionEntry>> {
        self.entries.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// The randomly initialised inference modules of a run (a run resource).
#[derive(Default)]
struct RandomModules {
    modules: Mutex<HashMap<RandomKey, Arc<dyn Any + Send + Sync>>>,
}

/// Field paths and shapes of a module's parameters.
fn structure<M: Module>(m: &M) -> Vec<String> {
    let mut out = Vec::new();
    let mut v = Named {
        path: vec![],
        grads: None,
        visit: |name: String, _t, _g, dims: &[usize]| out.push(format!("{name}{dims:?}")),
    };
    m.visit(&mut v);
    out
}

/// The checkpoint key prefix of a node's parameters: `module.<prefix>` of
/// its `weights` (like the published checkpoints), or `node.<id>`.
pub fn key_prefix(ctx: &BuildCtx) -> String {
    match ctx.weights {
        Some(w) => {
            let p = w.prefix.trim_end_matches('.');
            let p = p.strip_prefix("module.").unwrap_or(p);
            if p.is_empty() || p == "module" {
                "module".to_string()
            } else {
                format!("module.{p}")
            }
        }
        None => format!("node.{}", ctx.node_id.replace('/', ".")),
    }
}

type RandomKey = (String, DeviceKey, std::any::TypeId, Vec<String>);

/// A randomly initialised inference module: nodes naming the same
/// `weights` resource and prefix (with an empty path) share one, as they
/// would share a checkpoint's; a node without `weights` gets its own.
fn random_module<M>(ctx: &BuildCtx, device: &Device, build: impl FnOnce(&Device) -> M) -> Shared<M>
where
    M: Module + Clone + Send + Sync + 'static,
{
    let Some(w) = ctx.weights else {
        return Shared::new(Arc::new(seeded_module(device, ctx.node_id, build)));
    };
    let name = format!("{}:{}", w.resource, key_prefix(ctx));
    let module = seeded_module(device, &name, build);
    let key: RandomKey = (
        name,
        DeviceKey::of(device),
        std::any::TypeId::of::<M>(),
        structure(&module),
    );
    let store = ctx.resources.get_or_init(RandomModules::default);
    let mut map = store.modules.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(hit) = map.get(&key)
        && let Ok(shared) = hit.clone().downcast::<Shared<M>>()
    {
        return (*shared).clone();
    }
    let shared = Shared::new(Arc::new(module));
    map.insert(key, Arc::new(shared.clone()));
    shared
}

/// burn draws initial parameters from one process-wide generator per
/// backend (process state, not run state); seeding it and drawing a
/// module's parameters must not interleave with another thread doing the
/// same, e.g. another run in this process.
static INIT_RNG: Mutex<()> = Mutex::new(());

/// `build` on `device`, its random initial values drawn now from a
/// generator seeded by `name`: a run without a checkpoint is reproducible.
fn seeded_module<M: Module>(device: &Device, name: &str, build: impl FnOnce(&Device) -> M) -> M {
    let _guard = INIT_RNG.lock().unwrap_or_else(|p| p.into_inner());
    let seed = name
        .bytes()
        .fold(0u64, |h, b| mvsflow_core::rng::mix64(h ^ b as u64));
    device.seed(seed);
    let module = build(device);
    // Parameters initialise lazily; visiting them draws every value now.
    let _ = structure(&module);
    module
}

/// The module of a network node. Inference: loaded once per checkpoint,
/// prefix and device (or randomly initialised when the node has no
/// checkpoint, with a warning). Training: one module per session and key
/// prefix, initialised from the checkpoint when one is given, registered
/// as trainable.
pub fn node_module<M>(
    ctx: &BuildCtx,
    device: &Device,
    what: &str,
    build: impl FnOnce(&Device) -> M,
) -> Result<Shared<M>, NodeError>
where
    M: Module + Clone + Send + Sync + 'static,
{
    let checkpoint = ctx.weights.filter(|w| !w.path.as_os_str().is_empty());
    if !ctx.training {
        return match checkpoint {
            Some(w) => Ok(Shared::new(shared_weights(
                ctx.resources,
                &w.path,
                &w.prefix,
                device,
                build,
            )?)),
            None => {
                tracing::warn!(
                    node = ctx.node_id,
                    "no checkpoint: the {what} is randomly initialised"
                );
                Ok(random_module(ctx, device, build))
            }
        };
    }
    let prefix = key_prefix(ctx);
    let session = ctx.resources.get_or_init(TrainSession::default);
    let mut entries = session.lock();
    if let Some((_, any, _)) = entries.iter().find(|(p, _, _)| *p == prefix) {
        return match any.clone().downcast::<Shared<M>>() {
            Ok(shared) if structure(&*shared.get()) == structure(&build(device)) => {
                Ok((*shared).clone())
            }
            _ => Err(NodeError::msg(format!(
                "another node trains parameters under `{prefix}` with a different structure; \
                 nodes sharing `weights` must have the same parameters (same aggregation list?)"
            ))),
        };
    }
    let mut module = build(device);
    // Parameters initialise lazily, from burn's global RNG; touch them all
    // now, in build order, so the seeded initialisation does not depend on
    // which node runs first on the worker pool.
    let _ = structure(&module);
    if let Some(w) = checkpoint {
        load_checkpoint_prefix(&w.path, &w.prefix, &mut module)?;
    }
    let shared = Shared::new(Arc::new(module));
    let cell: Arc<dyn Trainable> = Arc::new(Cell {
        prefix: prefix.clone(),
        shared: shared.clone(),
    });
    entries.push((prefix, Arc::new(shared.clone()), cell));
    Ok(shared)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::encoder::{BasicEncoder, FEATURE_DIM};

    #[test]
    fn names_are_the_checkpoint_keys_and_set_round_trips() {
        let device = Device::flex().autodiff();
        let shared = Shared::new(Arc::new(BasicEncoder::new(&device, FEATURE_DIM)));
        let cell = Cell {
            prefix: "module.fnet".into(),
            shared: shared.clone(),
        };
        let values = cell.values().expect("values");
        use burn::store::ModuleSnapshot;
        let collected: Vec<String> = shared
            .get()
            .collect(None, None, false)
            .iter()
            .map(|t| format!("module.fnet.{}", t.name))
            .collect();
        let names: Vec<String> = values.iter().map(|v| v.name.clone()).collect();
        assert_eq!(names, collected);
        assert!(names.contains(&"module.fnet.conv1.weight".to_string()));
        let changed: HashMap<String, Vec<f32>> = values
            .iter()
            .map(|v| (v.name.clone(), v.values.iter().map(|x| x + 1.0).collect()))
            .collect();
        cell.set(&changed).expect("set");
        let after = cell.values().expect("values");
        for (a, b) in values.iter().zip(&after) {
            assert_eq!(a.shape, b.shape);
            assert!(
                a.values
                    .iter()
                    .zip(&b.values)
                    .all(|(x, y)| (x + 1.0 - y).abs() < 1e-6)
            );
        }
        // Updated parameters still take gradients.
        let x = Tensor::<4>::ones([1, 3, 16, 16], &device);
        let y = shared
            .get()
            .forward(x, crate::net::encoder::Norm::Instance)
            .sum();
        let grads = y.backward();
        let g = cell.gradients(&grads).expect("grads");
        assert!(g.iter().any(|(_, g)| g.is_some()));
    }
}
