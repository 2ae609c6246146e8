//! Loading the published CER-MVS checkpoints (`.pth` state dicts of
//! `nn.DataParallel(RAFT)`, or the same tensors as `.safetensors`) into the
//! module tree of `net::model`, whole or one sub-tree by key prefix, with
//! every mismatch reported at once, and a process-wide store that shares one
//! loaded module between all nodes naming the same weights.
//!
//! Keys: a leading `module.` (DataParallel) is stripped, then the key must
//! equal the module's field path. `nn.Sequential` indices are renumbered
//! contiguously first: `update_block.corr_encoder` is `Sequential(conv, ReLU,
//! conv, ReLU)`, so the checkpoint has slots 0 and 2, which are elements 0
//! and 1 of our `Vec<Conv2d>` (likewise `delta0`, `delta1`). `PytorchStore`
//! does that by default; `SafetensorsStore` needs `map_indices_contiguous(true)`.

use std::any::{Any, TypeId};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use burn::module::Module;
use burn::store::{
    ApplyError, ApplyResult, ModuleSnapshot, ModuleStore, PytorchStore, SafetensorsStore,
    burn_pack, map_indices_contiguous,
};
use burn::tensor::{Bytes, DType, Device};
use mvsflow_core::{NodeError, Resources};

use crate::net::model::CerMvs;
use crate::tensor::device::DeviceKey;

#[cfg(test)]
mod tests;

/// Marks checkpoint keys outside the requested prefix during remapping. No
/// field path starts with it, so such keys can never be applied.
const OUTSIDE: &str = "!";

/// The checkpoint formats we read, chosen by file extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CheckpointFormat {
    /// `torch.save` of a state dict (`.pth`, `.pt`).
    Pytorch,
    /// `.safetensors`.
    Safetensors,
}

impl CheckpointFormat {
    pub fn of(path: &Path) -> Result<Self, NodeError> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("pth" | "pt") => Ok(CheckpointFormat::Pytorch),
            Some("safetensors") => Ok(CheckpointFormat::Safetensors),
            _ => Err(NodeError::file(
                path,
                "unknown checkpoint format; expected a `.pth`/`.pt` or `.safetensors` file",
            )),
        }
    }
}

/// `module.fnet` -> `fnet`, `module` -> ``: prefixes are written with or
/// without the DataParallel `module.`, like the keys.
fn normalize_prefix(prefix: &str) -> &str {
    let p = prefix.trim_end_matches('.');
    if p == "module" {
        ""
    } else {
        p.strip_prefix("module.").unwrap_or(p)
    }
}

/// The remapping rules, applied in order to every key: strip `module.`,
/// then (for a sub-tree) mark every key as outside and unmark those under
/// the prefix while stripping it.
fn remapping(prefix: &str) -> Vec<(String, String)> {
    let mut rules = vec![(r"^module\.".to_string(), String::new())];
    if !prefix.is_empty() {
        rules.push(("^".to_string(), OUTSIDE.to_string()));
        rules.push((
            format!("^{}{}\\.", regex_escape(OUTSIDE), regex_escape(prefix)),
            String::new(),
        ));
    }
    rules
}

fn regex_escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len() * 2);
    for c in s.chars() {
        if !(c.is_ascii_alphanumeric() || c == '_') {
            out.push('\\');
        }
        out.push(c);
    }
    out
}

enum Store {
    Pytorch(PytorchStore),
    Safetensors(SafetensorsStore),
}

impl Store {
    /// Every rule is a valid regex (literal text escaped by `regex_escape`),
    /// so `with_key_remapping` (which panics on an invalid one) cannot fail.
    fn open(path: &Path, prefix: &str, contiguous: bool) -> Result<Store, NodeError> {
        let rules = remapping(prefix);
        Ok(match CheckpointFormat::of(path)? {
            CheckpointFormat::Pytorch => {
                let mut s = PytorchStore::from_file(path)
                    .map_indices_contiguous(contiguous)
                    .allow_partial(true)
                    .validate(false);
                for (from, to) in rules {
                    s = s.with_key_remapping(from, to);
                }
                Store::Pytorch(s)
            }
            CheckpointFormat::Safetensors => {
                let mut s = SafetensorsStore::from_file(path)
                    .map_indices_contiguous(contiguous)
                    .allow_partial(true)
                    .validate(false);
                for (from, to) in rules {
                    s = s.with_key_remapping(from, to);
                }
                Store::Safetensors(s)
            }
        })
    }

    fn apply<M: ModuleSnapshot>(
        &mut self,
        path: &Path,
        module: &mut M,
    ) -> Result<ApplyResult, NodeError> {
        let read_err = |e: String| NodeError::file(path, format!("cannot read checkpoint: {e}"));
        match self {
            Store::Pytorch(s) => module.load_from(s).map_err(|e| read_err(e.to_string())),
            Store::Safetensors(s) => module.load_from(s).map_err(|e| read_err(e.to_string())),
        }
    }

    fn keys(&mut self, path: &Path) -> Result<Vec<String>, NodeError> {
        let read_err = |e: String| NodeError::file(path, format!("cannot read checkpoint: {e}"));
        match self {
            Store::Pytorch(s) => s.keys().map_err(|e| read_err(e.to_string())),
            Store::Safetensors(s) => s.keys().map_err(|e| read_err(e.to_string())),
        }
    }
}

/// For the error report: renumbered key -> key as written in the file
/// (after stripping `module.` and the prefix), computed by the same burn
/// function the stores use, over the same (remapped) key list.
fn original_names(path: &Path, prefix: &str) -> Result<HashMap<String, String>, NodeError> {
    let raw = Store::open(path, prefix, false)?.keys(path)?;
    let dummies = raw
        .into_iter()
        .map(|name| {
            burn_pack::Tensor::new(
                name,
                DType::F32,
                [0usize],
                None,
                Bytes::from_elems(Vec::<f32>::new()),
            )
        })
        .collect();
    let (_, renamed) = map_indices_contiguous(dummies);
    Ok(renamed.into_iter().collect())
}

/// Loads the checkpoint tensors whose keys start with `prefix` (e.g.
/// `module.fnet`, written with or without `module.`; empty for the whole
/// model) into `module`, whose field paths must equal the rest of the keys.
/// Returns how many tensors were applied. Every missing key, unexpected key
/// under the prefix and shape mismatch is reported in one error; on error
/// `module` may have been partly overwritten.
pub fn load_checkpoint_prefix<M: Module>(
    path: &Path,
    prefix: &str,
    module: &mut M,
) -> Result<usize, NodeError> {
    let prefix = normalize_prefix(prefix);
    let valid_segment =
        |seg: &str| !seg.is_empty() && seg.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    if !prefix.is_empty() && !prefix.split('.').all(valid_segment) {
        return Err(NodeError::file(
            path,
            format!(
                "invalid key prefix `{prefix}`; expected dot-separated names like `module.fnet`"
            ),
        ));
    }
    let result = Store::open(path, prefix, true)?.apply(path, module)?;
    let unexpected: Vec<&String> = result
        .unused
        .iter()
        .filter(|k| !k.starts_with(OUTSIDE))
        .collect();
    if result.missing.is_empty() && result.errors.is_empty() && unexpected.is_empty() {
        let bad = non_finite_parameters(module);
        if !bad.is_empty() {
            let scope = if prefix.is_empty() {
                String::new()
            } else {
                format!("{prefix}.")
            };
            return Err(NodeError::file(
                path,
                format!(
                    "checkpoint holds NaN or infinite values (a diverged training run?): {}",
                    bad.iter()
                        .map(|(k, n, of)| format!("`{scope}{k}` ({n} of {of})"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ));
        }
        return Ok(result.applied.len());
    }

    let originals = original_names(path, prefix)?;
    let full = |key: &str| {
        if prefix.is_empty() {
            key.to_string()
        } else {
            format!("{prefix}.{key}")
        }
    };
    let file_key = |key: &str| {
        originals
            .get(key)
            .map(String::as_str)
            .unwrap_or(key)
            .to_string()
    };
    let named = |key: &str| {
        let in_file = file_key(key);
        if in_file == key {
            format!("key `{}`", full(key))
        } else {
            format!("key `{}` (checkpoint `{}`)", full(key), full(&in_file))
        }
    };
    let mut problems: Vec<String> = result
        .missing
        .iter()
        .map(|(key, _)| format!("missing key `{}`", full(key)))
        .collect();
    for e in &result.errors {
        problems.push(match e {
            ApplyError::ShapeMismatch {
                path: key,
                expected,
                found,
            } => format!(
                "{}: checkpoint shape {:?}, model expects {:?}",
                named(key),
                found.as_slice(),
                expected.as_slice()
            ),
            ApplyError::DTypeMismatch {
                path: key,
                expected,
                found,
            } => {
                format!(
                    "{}: checkpoint dtype {found:?}, model expects {expected:?}",
                    named(key)
                )
            }
            ApplyError::AdapterError { path: key, message }
            | ApplyError::LoadError { path: key, message } => {
                format!("{}: {message}", named(key))
            }
        });
    }
    let mut unexpected: Vec<String> = unexpected
        .iter()
        .map(|k| format!("unexpected key `{}`", full(&file_key(k))))
        .collect();
    unexpected.sort();
    problems.extend(unexpected);

    let scope = if prefix.is_empty() {
        String::new()
    } else {
        format!(" under `{prefix}.`")
    };
    let mut message = format!(
        "checkpoint does not fit the model{scope} ({} problem{}; keys without the leading `module.`):",
        problems.len(),
        if problems.len() == 1 { "" } else { "s" }
    );
    if result.applied.is_empty() && result.errors.is_empty() && !prefix.is_empty() {
        message.push_str(&format!(
            "\n  no key of the checkpoint starts with `{prefix}.`"
        ));
    }
    for p in &problems {
        message.push_str("\n  ");
        message.push_str(p);
    }
    Err(NodeError::file(path, message))
}

/// Parameters holding NaN or ±inf: (field path, how many, of how many).
fn non_finite_parameters<M: Module>(module: &M) -> Vec<(String, usize, usize)> {
    module
        .collect(None, None, false)
        .iter()
        .filter_map(|t| {
            if t.dtype != DType::F32 {
                return None; // the network's parameters are all f32
            }
            let bytes = t.to_bytes().ok()?;
            let values: Vec<f32> = bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            let bad = values.iter().filter(|v| !v.is_finite()).count();
            (bad > 0).then(|| (t.name.clone(), bad, values.len()))
        })
        .collect()
}

/// [`load_checkpoint_prefix`] for the whole checkpoint.
pub fn load_checkpoint<M: Module>(path: &Path, module: &mut M) -> Result<usize, NodeError> {
    load_checkpoint_prefix(path, "", module)
}

/// The whole network from a published checkpoint.
pub fn load_cer_mvs(
    path: &Path,
    device: &Device,
    aggregations: usize,
) -> Result<CerMvs, NodeError> {
    let mut model = CerMvs::new(device, aggregations);
    load_checkpoint(path, &mut model)?;
    Ok(model)
}

/// (canonical checkpoint path, normalised prefix, device, module type,
/// parameter names and shapes of the module).
type SharedKey = (PathBuf, String, DeviceKey, TypeId, String);

/// The run's loaded checkpoints (a run resource, docs/architecture.md "State belongs to a run"): every
/// node that names the same checkpoint, key prefix and device gets the same
/// loaded module.
#[derive(Default)]
pub struct WeightStore {
    modules: Mutex<HashMap<SharedKey, Arc<dyn Any + Send + Sync>>>,
}

/// The module of `prefix` in the checkpoint at `path`, loaded once per run
/// (`resources`) and device. `build` makes an empty module of the wanted
/// structure; modules of one type but different parameter shapes (e.g.
/// other `aggregations`) are kept apart.
pub fn shared_weights<M>(
    resources: &Resources,
    path: &Path,
    prefix: &str,
    device: &Device,
    build: impl FnOnce(&Device) -> M,
) -> Result<Arc<M>, NodeError>
where
    M: Module + Send + Sync + 'static,
{
    let canonical = std::fs::canonicalize(path).map_err(|e| NodeError::io(path, e))?;
    let mut module = build(device);
    let structure: String = module
        .collect(None, None, false)
        .iter()
        .map(|t| format!("{}{:?};", t.name, t.shape.as_slice()))
        .collect();
    let key: SharedKey = (
        canonical.clone(),
        normalize_prefix(prefix).to_string(),
        DeviceKey::of(device),
        TypeId::of::<M>(),
        structure,
    );
    let store = resources.get_or_init(WeightStore::default);
    // Held while loading, so concurrent first users load once.
    let mut store = store.modules.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(hit) = store.get(&key)
        && let Ok(shared) = Arc::clone(hit).downcast::<M>()
    {
        return Ok(shared);
    }
    load_checkpoint_prefix(&canonical, prefix, &mut module)?;
    let shared = Arc::new(module);
    store.insert(key, shared.clone());
    Ok(shared)
}
