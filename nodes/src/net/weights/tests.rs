use super::*;
use crate::net::encoder::{BasicEncoder, FEATURE_DIM};
use crate::tensor::parity::parity_dir;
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
        load_checkpoint(&dir.join("weights.safetensors"), &mut from_st).expect("safetensors loads"),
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
        err.contains("\n  missing key `fnet.conv1.weight`\n  unexpected key `fnet.extra.weight`"),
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
    let run = Resources::new();
    let path = dir.join("weights.pth");
    let build = |d: &Device| BasicEncoder::new(d, FEATURE_DIM);
    let a = shared_weights(&run, &path, "module.fnet", &device, build).expect("loads");
    let b = shared_weights(&run, &path, "fnet", &device, build).expect("loads");
    assert!(Arc::ptr_eq(&a, &b));
    let c = shared_weights(&run, &path, "module.cnet", &device, |d| {
        BasicEncoder::new(d, crate::net::encoder::CONTEXT_DIM)
    })
    .expect("loads");
    assert_eq!(c.conv2.weight.val().dims(), [128, 64, 1, 1]);
    let autodiff = shared_weights(
        &run,
        &path,
        "module.fnet",
        &device.clone().autodiff(),
        build,
    )
    .expect("loads");
    assert!(!Arc::ptr_eq(&a, &autodiff));
    // Same type, other shapes: a separate entry, which fails to load.
    let err = shared_weights(&run, &path, "", &device, |d| CerMvs::new(d, 2))
        .expect_err("66 vs 33")
        .to_string();
    assert!(err.contains("corr_encoder.0.weight"), "{err}");
    assert!(shared_weights(&run, &path, "", &device, |d| CerMvs::new(d, 1)).is_ok());
    // Another run loads its own copy.
    let other = shared_weights(&Resources::new(), &path, "fnet", &device, build).expect("loads");
    assert!(!Arc::ptr_eq(&a, &other));
}
