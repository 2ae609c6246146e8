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
use std::sync::{Arc, Mutex, OnceLock};

use burn::module::Module;
use burn::store::{
    ApplyError, ApplyResult, ModuleSnapshot, ModuleStore, PytorchStore, SafetensorsStore,
    burn_pack, map_indices_contiguous,
};
use burn::tensor::{Bytes, DType, Device};
use mvsflow_core::NodeError;

use crate::net::model::CerMvs;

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
type SharedKey = (PathBuf, String, String, TypeId, String);

fn shared_store() -> &'static Mutex<HashMap<SharedKey, Arc<dyn Any + Send + Sync>>> {
    static STORE: OnceLock<Mutex<HashMap<SharedKey, Arc<dyn Any + Send + Sync>>>> = OnceLock::new();
    STORE.get_or_init(Default::default)
}

/// The process-wide parameter store (design.md "Nodes"): every node that
/// names the same checkpoint, key prefix and device gets the same loaded
/// module. `build` makes an empty module of the wanted structure; modules of
/// one type but different parameter shapes (e.g. other `aggregations`) are
/// kept apart. The device is keyed by its `Debug` form, so an autodiff
/// device and its plain inner device hold separate copies.
pub fn shared_weights<M>(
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
        format!("{device:?}"),
        TypeId::of::<M>(),
        structure,
    );
    // Held while loading, so concurrent first users load once.
    let mut store = shared_store().lock().unwrap_or_else(|p| p.into_inner());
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::encoder::{BasicEncoder, FEATURE_DIM};
    use crate::net::parity::parity_dir;
    use burn::module::{ModuleVisitor, Param};
    use burn::tensor::Tensor;

    fn assert_send_sync<T: Send + Sync>() {}

    #[test]
    fn modules_are_send_and_sync() {
        assert_send_sync::<Tensor<4>>();
        assert_send_sync::<CerMvs>();
        assert_send_sync::<Arc<CerMvs>>();
    }

    /// Every parameter's values, in visiting order.
    struct Values(Vec<(Vec<usize>, Vec<f32>)>);
    impl ModuleVisitor for Values {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            let t = p.val();
            self.0.push((
                t.dims().to_vec(),
                t.into_data().try_to_vec::<f32>().expect("f32 parameter"),
            ));
        }
    }
    fn values<M: Module>(m: &M) -> Vec<(Vec<usize>, Vec<f32>)> {
        let mut v = Values(vec![]);
        m.visit(&mut v);
        v.0
    }

    #[test]
    fn pth_and_safetensors_load_identically() {
        let Some(dir) = parity_dir() else { return };
        let device = Device::flex();
        let mut from_pth = CerMvs::new(&device, 1);
        let mut from_st = CerMvs::new(&device, 1);
        assert_eq!(
            load_checkpoint(&dir.join("weights.pth"), &mut from_pth).expect("pth loads"),
            62
        );
        assert_eq!(
            load_checkpoint(&dir.join("weights.safetensors"), &mut from_st)
                .expect("safetensors loads"),
            62
        );
        let (a, b) = (values(&from_pth), values(&from_st));
        assert_eq!(a.len(), 62);
        assert!(a == b, "the .pth and .safetensors loads differ");
        // The first parameter is fnet.conv1.weight; its sum as torch computes it.
        let sum: f64 = a[0].1.iter().map(|&v| v as f64).sum();
        assert_eq!(a[0].0, vec![32, 3, 7, 7]);
        assert!(
            (sum - -2.007065).abs() < 1e-4,
            "fnet.conv1.weight sum {sum}"
        );
        // The loaded values replaced the random init.
        assert!(values(&CerMvs::new(&device, 1))[0].1 != a[0].1);
    }

    #[test]
    fn sub_tree_loads_under_its_prefix() {
        let Some(dir) = parity_dir() else { return };
        let device = Device::flex();
        let path = dir.join("weights.pth");
        let mut whole = CerMvs::new(&device, 1);
        load_checkpoint(&path, &mut whole).expect("whole model loads");
        for prefix in ["module.fnet", "fnet"] {
            let mut fnet = BasicEncoder::new(&device, FEATURE_DIM);
            let applied = load_checkpoint_prefix(&path, prefix, &mut fnet).expect("fnet loads");
            assert_eq!(applied, 22);
            assert!(values(&fnet) == values(&whole.fnet));
        }
        let mut block = crate::net::update::UpdateBlock::new(&device, 1);
        assert_eq!(
            load_checkpoint_prefix(&path, "module.update_block", &mut block)
                .expect("update block loads"),
            18
        );
    }

    #[test]
    fn shape_mismatch_names_key_and_both_shapes() {
        let Some(dir) = parity_dir() else { return };
        let path = dir.join("weights.pth");
        let mut model = CerMvs::new(&Device::flex(), 2);
        let err = load_checkpoint(&path, &mut model)
            .expect_err("corr encoder input differs")
            .to_string();
        eprintln!("{err}");
        assert!(
            err.contains(&format!(
                "{}: checkpoint does not fit the model (1 problem",
                path.display()
            )),
            "{err}"
        );
        assert!(
            err.contains("key `update_block.corr_encoder.0.weight`: checkpoint shape [64, 33, 1, 1], model expects [64, 66, 1, 1]"),
            "{err}"
        );
    }

    #[test]
    fn renumbered_key_names_the_checkpoint_slot() {
        let Some(dir) = parity_dir() else { return };
        // cnet's keys loaded into a 64-channel encoder: the output conv differs.
        let path = dir.join("weights.safetensors");
        let mut cnet_as_fnet = BasicEncoder::new(&Device::flex(), FEATURE_DIM);
        let err = load_checkpoint_prefix(&path, "module.cnet", &mut cnet_as_fnet)
            .expect_err("128 vs 64")
            .to_string();
        assert!(err.contains("key `cnet.conv2.weight`: checkpoint shape [128, 64, 1, 1], model expects [64, 64, 1, 1]"), "{err}");
        assert!(
            err.contains("key `cnet.conv2.bias`: checkpoint shape [128], model expects [64]"),
            "{err}"
        );
        // delta0.2 in the file is element 1 of `delta0`.
        let mut block = crate::net::update::UpdateBlock::new(&Device::flex(), 1);
        block.delta0.swap(0, 1);
        let err = load_checkpoint_prefix(&path, "module.update_block", &mut block)
            .expect_err("swapped convs")
            .to_string();
        assert!(
            err.contains("key `update_block.delta0.1.weight` (checkpoint `update_block.delta0.2.weight`): checkpoint shape [1, 256, 3, 3], model expects [256, 64, 3, 3]"),
            "{err}"
        );
        assert!(err.contains("key `update_block.delta0.0.weight`: checkpoint shape [256, 64, 3, 3], model expects [1, 256, 3, 3]"), "{err}");
    }

    /// Writes the checkpoint's tensors, minus `drop`, plus one made-up key.
    fn filtered_copy(dir: &Path, drop: &str, out: &Path) {
        let bytes = std::fs::read(dir.join("weights.safetensors")).expect("weights readable");
        let st = safetensors::SafeTensors::deserialize(&bytes).expect("valid safetensors");
        let extra = vec![0u8; 16];
        let mut views: Vec<(String, safetensors::tensor::TensorView)> = st
            .tensors()
            .into_iter()
            .filter(|(name, _)| name != drop)
            .collect();
        views.push((
            "module.fnet.extra.weight".into(),
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![4], &extra)
                .expect("4 f32"),
        ));
        safetensors::serialize_to_file(views, None, out).expect("write filtered copy");
    }

    #[test]
    fn missing_and_unexpected_keys_are_all_listed() {
        let Some(dir) = parity_dir() else { return };
        let tmp = tempfile::tempdir().expect("tempdir");
        let path = tmp.path().join("filtered.safetensors");
        filtered_copy(&dir, "module.fnet.conv1.weight", &path);
        let mut model = CerMvs::new(&Device::flex(), 1);
        let err = load_checkpoint(&path, &mut model)
            .expect_err("one key missing, one extra")
            .to_string();
        eprintln!("{err}");
        assert!(
            err.contains("(2 problems; keys without the leading `module.`)"),
            "{err}"
        );
        assert!(
            err.contains(
                "\n  missing key `fnet.conv1.weight`\n  unexpected key `fnet.extra.weight`"
            ),
            "{err}"
        );
        // Loading only cnet from the same file is fine: fnet's problems are outside the prefix.
        let mut cnet = BasicEncoder::new(&Device::flex(), crate::net::encoder::CONTEXT_DIM);
        assert_eq!(
            load_checkpoint_prefix(&path, "module.cnet", &mut cnet).expect("cnet loads"),
            22
        );
        // A prefix that names nothing.
        let mut none = BasicEncoder::new(&Device::flex(), FEATURE_DIM);
        let err = load_checkpoint_prefix(&path, "module.fnett", &mut none)
            .expect_err("nothing there")
            .to_string();
        assert!(
            err.contains("no key of the checkpoint starts with `fnett.`"),
            "{err}"
        );
    }

    #[test]
    fn unknown_extension_and_missing_file() {
        let mut m = BasicEncoder::new(&Device::flex(), FEATURE_DIM);
        let err = load_checkpoint(Path::new("weights.bin"), &mut m)
            .expect_err("extension")
            .to_string();
        assert!(err.contains("unknown checkpoint format"), "{err}");
        let err = load_checkpoint(Path::new("/nonexistent/weights.pth"), &mut m)
            .expect_err("no file")
            .to_string();
        assert!(
            err.starts_with("/nonexistent/weights.pth: cannot read checkpoint"),
            "{err}"
        );
    }

    #[test]
    fn shared_weights_are_loaded_once_per_prefix_and_device() {
        let Some(dir) = parity_dir() else { return };
        let device = Device::flex();
        let path = dir.join("weights.pth");
        let build = |d: &Device| BasicEncoder::new(d, FEATURE_DIM);
        let a = shared_weights(&path, "module.fnet", &device, build).expect("loads");
        let b = shared_weights(&path, "fnet", &device, build).expect("loads");
        assert!(Arc::ptr_eq(&a, &b));
        let c = shared_weights(&path, "module.cnet", &device, |d| {
            BasicEncoder::new(d, crate::net::encoder::CONTEXT_DIM)
        })
        .expect("loads");
        assert_eq!(c.conv2.weight.val().dims(), [128, 64, 1, 1]);
        let autodiff =
            shared_weights(&path, "module.fnet", &device.clone().autodiff(), build).expect("loads");
        assert!(!Arc::ptr_eq(&a, &autodiff));
        // Same type, other shapes: a separate entry, which fails to load.
        let err = shared_weights(&path, "", &device, |d| CerMvs::new(d, 2))
            .expect_err("66 vs 33")
            .to_string();
        assert!(err.contains("corr_encoder.0.weight"), "{err}");
        assert!(shared_weights(&path, "", &device, |d| CerMvs::new(d, 1)).is_ok());
    }
}
