//! `mvsflow-fuzz`: a mutation fuzzer for every reader of outside data, on
//! the stable toolchain. Each target starts from valid files written in
//! code, mutates them (bit flips, byte runs inserted, deleted, repeated or
//! overwritten, numbers in text replaced by extreme values, truncation,
//! splices of two seeds) and hands them to the reader, which must return
//! `Ok` or `Err`: a panic, a case slower than `--max-case-seconds`, or an
//! allocation beyond a bound derived from the input's size fails the run.
//! The run is deterministic for a `--seed`; the input of a failing case is
//! written to `--crash-dir` for a regression test.
//!
//! ```sh
//! cargo run --release --bin mvsflow-fuzz -- --seconds 600       # the long run
//! cargo run --release --bin mvsflow-fuzz -- --target ply --seed 7
//! ```
//!
//! One JSON line per target: cases, errors (inputs the reader refused),
//! seconds, the largest allocation peak and its bound.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write as _;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use clap::Parser;
use mvsflow_nodes::formats::{matlab, mvsnet, pfm, ply, tnt};
use mvsflow_nodes::scene::{DepthMap, PointCloud};

/// Counts live heap bytes and their peak, so each case's allocation can be
/// checked against its bound (the fuzzer is single-threaded).
struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(live, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            if new_size >= layout.size() {
                let live = LIVE.fetch_add(new_size - layout.size(), Ordering::Relaxed)
                    + (new_size - layout.size());
                PEAK.fetch_max(live, Ordering::Relaxed);
            } else {
                LIVE.fetch_sub(layout.size() - new_size, Ordering::Relaxed);
            }
        }
        p
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

#[derive(Parser)]
#[command(about = "Mutation fuzzing of every reader of outside data")]
struct Args {
    /// Total time, shared by the targets.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Seed of the mutations (the run is deterministic for a seed).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Only this target (repeatable); see --list.
    #[arg(long = "target")]
    targets: Vec<String>,
    /// List the targets and exit.
    #[arg(long)]
    list: bool,
    /// A single case slower than this fails the run (a hang).
    #[arg(long, default_value_t = 5.0)]
    max_case_seconds: f64,
    /// Where the input of a failing case is written.
    #[arg(long, default_value = "fuzz-crashes")]
    crash_dir: PathBuf,
}

/// splitmix64: small, seedable, good enough to drive mutations.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
}

/// Values that break parsers that trust numbers.
const EXTREMES: [&str; 14] = [
    "0",
    "-1",
    "1",
    "-0",
    "2147483647",
    "4294967296",
    "18446744073709551615",
    "100000",
    "1e308",
    "-1e308",
    "nan",
    "inf",
    "99999999999999999999",
    "0.000000000001",
];

fn mutate(rng: &mut Rng, seeds: &[Vec<u8>], input: &mut Vec<u8>) {
    let rounds = 1 + rng.below(4);
    for _ in 0..rounds {
        let len = input.len();
        match rng.below(9) {
            0 if len > 0 => {
                let i = rng.below(len);
                input[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                input[i] = [0u8, 0xff, 0x7f, 0x80, b'\n', b' ', b'-', b'9'][rng.below(8)];
            }
            2 if len > 0 => {
                let a = rng.below(len);
                let b = (a + 1 + rng.below(64)).min(len);
                input.drain(a..b);
            }
            3 => {
                let at = rng.below(len + 1);
                let n = 1 + rng.below(16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                input.splice(at..at, bytes);
            }
            4 if len > 0 => {
                let a = rng.below(len);
                let b = (a + 1 + rng.below(256)).min(len);
                let chunk = input[a..b].to_vec();
                let at = rng.below(len + 1);
                input.splice(at..at, chunk);
            }
            5 => {
                // Replace one number of a text format by an extreme value.
                let text = String::from_utf8_lossy(input).into_owned();
                let starts: Vec<usize> = text
                    .char_indices()
                    .filter(|&(i, c)| {
                        c.is_ascii_digit()
                            && (i == 0 || !text.as_bytes()[i - 1].is_ascii_alphanumeric())
                    })
                    .map(|(i, _)| i)
                    .collect();
                if !starts.is_empty() {
                    let s = starts[rng.below(starts.len())];
                    let e = text[s..]
                        .find(|c: char| !(c.is_ascii_digit() || c == '.' || c == 'e' || c == '-'))
                        .map_or(text.len(), |k| s + k);
                    let v = EXTREMES[rng.below(EXTREMES.len())];
                    *input = format!("{}{v}{}", &text[..s], &text[e..]).into_bytes();
                }
            }
            6 if len > 0 => input.truncate(rng.below(len)),
            7 if len >= 8 => {
                // A little-endian integer field set to an extreme.
                let i = rng.below(len - 7);
                let v: u64 = [0, u32::MAX as u64, u64::MAX, 1 << 40, 0x8000_0000][rng.below(5)];
                let n = [2usize, 4, 8][rng.below(3)];
                input[i..i + n].copy_from_slice(&v.to_le_bytes()[..n]);
            }
            _ => {
                let other = &seeds[rng.below(seeds.len())];
                let cut = rng.below(input.len() + 1);
                let from = rng.below(other.len() + 1);
                input.truncate(cut);
                input.extend_from_slice(&other[from..]);
            }
        }
    }
}

/// One reader and its seeds.
struct Target {
    name: &'static str,
    seeds: Vec<Vec<u8>>,
    /// Read one input; `true` when accepted, `false` when refused.
    run: Box<dyn Fn(&[u8], &Path) -> bool>,
    /// The most it may allocate for an input of this many bytes.
    bound: fn(usize) -> usize,
}

/// The allocation a reader may make for an input of `len` bytes: a
/// multiple of the input plus a fixed allowance (buffers, tables, the
/// decoder's state).
fn alloc_bound(len: usize) -> usize {
    64 * len + (64 << 20)
}

/// Loading a checkpoint allocates the module it loads into and the
/// tensors' bytes (the fixed part of the input) besides the header.
fn alloc_bound_with_model(len: usize) -> usize {
    alloc_bound(len) + (64 << 20)
}

/// A `.pth` also holds its pickle (up to the reader's 100 MiB limit on
/// `data.pkl`) and each storage it reads while loading.
fn pth_bound(len: usize) -> usize {
    alloc_bound_with_model(len) + (128 << 20)
}

/// Image decoders allocate what the header claims, up to the `image`
/// crate's default limit (512 MiB), which the scene loaders keep: a
/// photo's size is not bounded by its compressed bytes.
fn image_bound(len: usize) -> usize {
    alloc_bound(len) + (512 << 20)
}

fn pfm_seed(w: u32, h: u32) -> Vec<u8> {
    let d = DepthMap {
        width: w,
        height: h,
        data: (0..w * h).map(|i| 1.0 + i as f32 * 0.01).collect(),
    };
    let mut out = Vec::new();
    pfm::write_pfm(&mut out, &d).unwrap();
    out
}

fn ply_seeds() -> Vec<Vec<u8>> {
    let cloud = PointCloud {
        positions: (0..20).map(|i| [i as f32, (i * 2) as f32, 0.5]).collect(),
        colors: (0..20).map(|i| [i as u8, 100, 200]).collect(),
    };
    let mut bin = Vec::new();
    ply::write_ply(&mut bin, &cloud).unwrap();
    let mut ascii = String::from(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\n\
         property list uchar int vertex_indices\nend_header\n",
    );
    ascii.push_str("0 0 0 255 0 0\n1 0 0 0 255 0\n0 1 0 0 0 255\n3 0 1 2\n");
    vec![bin, ascii.into_bytes()]
}

const CAM: &str = "extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n361.5 0 82.9\n0 361.5 66.2\n0 0 1\n\n425 2.5 192 935\n";
const PAIR: &str = "3\n0\n2 1 10.5 2 3.25\n1\n2 0 10.5 2 8.0\n2\n1 0 3.25\n";

fn mat_seed(compressed: bool) -> Vec<u8> {
    fn element(ty: u32, body: &[u8]) -> Vec<u8> {
        let mut v = Vec::new();
        v.extend_from_slice(&ty.to_le_bytes());
        v.extend_from_slice(&(body.len() as u32).to_le_bytes());
        v.extend_from_slice(body);
        while v.len() % 8 != 0 {
            v.push(0);
        }
        v
    }
    let mut body = Vec::new();
    body.extend(element(6, &[6, 0, 0, 0, 0, 0, 0, 0])); // array flags: double
    body.extend(element(
        5,
        &[2i32.to_le_bytes(), 3i32.to_le_bytes()].concat(),
    ));
    body.extend(element(1, b"BB"));
    let data: Vec<u8> = (0..6).flat_map(|i| (i as f64).to_le_bytes()).collect();
    body.extend(element(9, &data));
    let matrix = element(14, &body);
    let mut out = vec![b' '; 116];
    out[..22].copy_from_slice(b"MATLAB 5.0 MAT-file, P");
    out.extend_from_slice(&[0; 8]);
    out.extend_from_slice(&0x0100u16.to_le_bytes());
    out.extend_from_slice(b"IM");
    if compressed {
        let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        z.write_all(&matrix).unwrap();
        let packed = z.finish().unwrap();
        out.extend_from_slice(&15u32.to_le_bytes());
        out.extend_from_slice(&(packed.len() as u32).to_le_bytes());
        out.extend_from_slice(&packed);
    } else {
        out.extend(matrix);
    }
    out
}

const CAMERAS_TXT: &str =
    "# Camera list\n1 PINHOLE 64 48 50 50 32 24\n2 SIMPLE_RADIAL 64 48 50 32 24 0.01\n";
const IMAGES_TXT: &str =
    "# Image list\n1 1 0 0 0 0 0 0 1 a.png\n10 20 1\n2 1 0 0 0 1 0 0 1 b.png\n12 22 1\n";
const POINTS_TXT: &str = "# 3D points\n1 0.5 0.5 5 200 100 50 0.3 1 0 2 0\n";

fn colmap_bin() -> [Vec<u8>; 3] {
    let mut cams = Vec::new();
    cams.extend(1u64.to_le_bytes());
    cams.extend(1i32.to_le_bytes());
    cams.extend(1i32.to_le_bytes()); // PINHOLE
    cams.extend(64u64.to_le_bytes());
    cams.extend(48u64.to_le_bytes());
    for p in [50.0f64, 50.0, 32.0, 24.0] {
        cams.extend(p.to_le_bytes());
    }
    let mut imgs = Vec::new();
    imgs.extend(2u64.to_le_bytes());
    for (id, name) in [(1i32, "a.png"), (2, "b.png")] {
        imgs.extend(id.to_le_bytes());
        for q in [1.0f64, 0.0, 0.0, 0.0, id as f64, 0.0, 0.0] {
            imgs.extend(q.to_le_bytes());
        }
        imgs.extend(1i32.to_le_bytes());
        imgs.extend(name.as_bytes());
        imgs.push(0);
        imgs.extend(1u64.to_le_bytes());
        for v in [10.0f64, 20.0] {
            imgs.extend(v.to_le_bytes());
        }
        imgs.extend(1i64.to_le_bytes());
    }
    let mut pts = Vec::new();
    pts.extend(1u64.to_le_bytes());
    pts.extend(1u64.to_le_bytes());
    for v in [0.5f64, 0.5, 5.0] {
        pts.extend(v.to_le_bytes());
    }
    pts.extend([200u8, 100, 50]);
    pts.extend(0.3f64.to_le_bytes());
    pts.extend(2u64.to_le_bytes());
    for (img, idx) in [(1i32, 0i32), (2, 0)] {
        pts.extend(img.to_le_bytes());
        pts.extend(idx.to_le_bytes());
    }
    [cams, imgs, pts]
}

const CROP: &str = r#"{"axis_max": 4.5, "axis_min": -2.0, "bounding_polygon": [[0,0,0],[1,0,0],[1,1,0],[0,1,0]], "class_name": "SelectionPolygonVolume", "orthogonal_axis": "Z", "version_major": 1, "version_minor": 0}"#;
const ALIGN: &str = "1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";

const GRAPH: &str = r#"[graph]
name = "fuzz"
[params]
views = 3
[nodes.scene]
type = "io.synthetic_scene"
views = "${views}"
width = 64
height = 48
[nodes.cloud]
type = "fusion.backproject"
inputs = { depth = "scene.depth", views = "scene.views" }
[nodes.ply]
type = "io.ply_writer"
inputs = { points = "cloud.points" }
file = "points.ply"
"#;

fn image_seed(format: image::ImageFormat) -> Vec<u8> {
    let img = image::RgbImage::from_fn(16, 12, |x, y| {
        image::Rgb([(x * 16) as u8, (y * 20) as u8, 77])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, format).unwrap();
    out.into_inner()
}

/// The feature encoder's tensors of the bundled demo model: the `module.`
/// keys, shapes and little-endian f32 bytes, sorted by key.
fn fnet_tensors() -> Vec<(String, Vec<usize>, Vec<u8>)> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/demo-synthetic.safetensors");
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let body = &bytes[8 + n..];
    let mut out: Vec<(String, Vec<usize>, Vec<u8>)> = header
        .iter()
        .filter(|(k, _)| k.starts_with("module.fnet."))
        .map(|(k, t)| {
            assert_eq!(t["dtype"], "F32", "{k}");
            let off = &t["data_offsets"];
            let (a, b) = (
                off[0].as_u64().unwrap() as usize,
                off[1].as_u64().unwrap() as usize,
            );
            let shape = t["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize)
                .collect();
            (k.clone(), shape, body[a..b].to_vec())
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// A safetensors checkpoint as the header part a mutation may touch (the
/// 8-byte length and the JSON) and the tensor bytes it leaves alone.
fn safetensors_seed(tensors: &[(String, Vec<usize>, Vec<u8>)]) -> (Vec<u8>, Vec<u8>) {
    let (mut header, mut data) = (serde_json::Map::new(), Vec::new());
    for (k, shape, bytes) in tensors {
        header.insert(
            k.clone(),
            serde_json::json!({"dtype": "F32", "shape": shape, "data_offsets": [data.len(), data.len() + bytes.len()]}),
        );
        data.extend_from_slice(bytes);
    }
    let json = serde_json::to_vec(&header).unwrap();
    let mut head = (json.len() as u64).to_le_bytes().to_vec();
    head.extend(json);
    (head, data)
}

/// The pickle `torch.save(state_dict)` writes (protocol 2): an
/// `OrderedDict` of `torch._utils._rebuild_tensor_v2` calls whose storages
/// are persistent ids `('storage', FloatStorage, key, 'cpu', numel)`.
fn state_dict_pickle(tensors: &[(String, Vec<usize>, Vec<u8>)]) -> Vec<u8> {
    fn int(p: &mut Vec<u8>, v: usize) {
        match v {
            0..=0xff => p.extend([b'K', v as u8]),
            0x100..=0xffff => {
                p.push(b'M');
                p.extend((v as u16).to_le_bytes());
            }
            _ => {
                p.push(b'J');
                p.extend((v as i32).to_le_bytes());
            }
        }
    }
    fn text(p: &mut Vec<u8>, s: &str) {
        p.push(b'X');
        p.extend((s.len() as u32).to_le_bytes());
        p.extend(s.as_bytes());
    }
    fn tuple(p: &mut Vec<u8>, items: &[usize]) {
        p.push(b'(');
        for &v in items {
            int(p, v);
        }
        p.push(b't');
    }
    let mut p = vec![0x80, 2];
    p.extend(b"ccollections\nOrderedDict\n)R(");
    for (i, (key, shape, bytes)) in tensors.iter().enumerate() {
        let numel = bytes.len() / 4;
        let mut strides = vec![1usize; shape.len()];
        for d in (0..shape.len().saturating_sub(1)).rev() {
            strides[d] = strides[d + 1] * shape[d + 1];
        }
        text(&mut p, key);
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n((");
        text(&mut p, "storage");
        p.extend(b"ctorch\nFloatStorage\n");
        text(&mut p, &i.to_string());
        text(&mut p, "cpu");
        int(&mut p, numel);
        p.extend(b"tQ");
        int(&mut p, 0);
        tuple(&mut p, shape);
        tuple(&mut p, &strides);
        p.push(0x89); // requires_grad = False
        p.extend(b"ccollections\nOrderedDict\n)RtR");
    }
    p.extend(b"u.");
    p
}

/// A `.pth` (ZIP, PyTorch 1.6 and later): `archive/data.pkl`, one
/// `archive/data/<key>` entry per storage, `version` and `byteorder`.
fn pth_zip(pickle: &[u8], tensors: &[(String, Vec<usize>, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut entry = |name: &str, bytes: &[u8]| {
        w.start_file(name, opts).unwrap();
        w.write_all(bytes).unwrap();
    };
    entry("archive/data.pkl", pickle);
    entry("archive/byteorder", b"little");
    for (i, (_, _, bytes)) in tensors.iter().enumerate() {
        entry(&format!("archive/data/{i}"), bytes);
    }
    entry("archive/version", b"3\n");
    w.finish().unwrap().into_inner()
}

const SHARD_GRAPH: &str = r#"[graph]
name = "fuzz-shards"
[nodes.scene]
type = "io.synthetic_scene"
views = 3
width = 32
height = 24
[nodes.cloud]
type = "fusion.backproject"
inputs = { depth = "scene.depth", views = "scene.views" }
stride = 4
[nodes.ply]
type = "io.ply_writer"
inputs = { points = "cloud.points" }
file = "points.ply"
"#;

/// A shard store as a `--shard 0/1` run of [`SHARD_GRAPH`] writes it: the
/// graph, the run's options, and every file of the store (path relative
/// to the output directory, bytes), the manifest first.
struct ShardStore {
    graph: mvsflow_core::Graph,
    opts: mvsflow_core::ExecOptions,
    files: Vec<(PathBuf, Vec<u8>)>,
}

fn shard_store(work: &Path, registry: &mvsflow_core::Registry) -> ShardStore {
    let dir = work.join("shard");
    std::fs::create_dir_all(&dir).unwrap();
    let path = file(&dir, "graph.toml", SHARD_GRAPH.as_bytes());
    let graph = mvsflow_core::graph::load(&path, &[], registry)
        .graph
        .expect("the shard graph is valid");
    let mut opts = mvsflow_core::ExecOptions::new(dir.join("out"));
    opts.threads = 1;
    opts.progress = false;
    let shard: mvsflow_core::Shard = "0/1".parse().unwrap();
    mvsflow_core::executor::run_shard(&graph, &opts, shard, registry)
        .unwrap_or_else(|e| panic!("the seed shard run failed: {e:?}"));
    fn walk(root: &Path, d: &Path, out: &mut Vec<(PathBuf, Vec<u8>)>) {
        let mut entries: Vec<_> = std::fs::read_dir(d)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.push((
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    let mut files = Vec::new();
    walk(
        &opts.out_dir,
        &mvsflow_core::shard::store_dir(&opts.out_dir),
        &mut files,
    );
    files.sort_by_key(|(p, _)| !p.ends_with("manifest.json"));
    assert!(
        files.len() >= 2 && files[0].0.ends_with("manifest.json"),
        "{:?}",
        files.iter().map(|f| &f.0).collect::<Vec<_>>()
    );
    ShardStore { graph, opts, files }
}

/// Write `bytes` to `dir/name` and return the path.
fn file(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn targets(work: &Path) -> Vec<Target> {
    let registry = std::rc::Rc::new(mvsflow_nodes::builtin_registry());
    let colmap_text_dir = work.join("colmap-text");
    let colmap_bin_dir = work.join("colmap-bin");
    let [cb, ib, pb] = colmap_bin();
    // A COLMAP model is three files: each case mutates one of them (the
    // seed's first byte says which) and writes the others as they are.
    let tagged = |parts: [Vec<u8>; 3]| -> Vec<Vec<u8>> {
        (0..3u8)
            .map(|k| {
                let mut v = vec![k];
                v.extend_from_slice(&parts[k as usize]);
                v
            })
            .collect()
    };
    let colmap = |dir: PathBuf, names: [&'static str; 3], parts: [Vec<u8>; 3]| {
        move |input: &[u8], _: &Path| {
            let which = input.first().map_or(0, |b| (*b % 3) as usize);
            std::fs::create_dir_all(&dir).unwrap();
            for k in 0..3 {
                let bytes = if k == which {
                    input.get(1..).unwrap_or(&[])
                } else {
                    &parts[k][..]
                };
                std::fs::write(dir.join(names[k]), bytes).unwrap();
            }
            mvsflow_nodes::formats::colmap::ColmapModel::read(&dir).is_ok()
        }
    };
    let text_parts = [
        CAMERAS_TXT.as_bytes().to_vec(),
        IMAGES_TXT.as_bytes().to_vec(),
        POINTS_TXT.as_bytes().to_vec(),
    ];
    let bin_parts = [cb, ib, pb];
    let reg = registry.clone();
    let fnet = std::rc::Rc::new(fnet_tensors());
    let (st_head, st_data) = safetensors_seed(&fnet);
    let pickle = state_dict_pickle(&fnet);
    let device = burn::tensor::Device::flex();
    // The checkpoint loader as the network nodes call it, on the feature
    // encoder's sub-tree.
    let load = move |f: &Path| {
        let mut m = mvsflow_nodes::net::encoder::BasicEncoder::new(
            &device,
            mvsflow_nodes::net::encoder::FEATURE_DIM,
        );
        mvsflow_nodes::net::weights::load_checkpoint_prefix(f, "module.fnet", &mut m).is_ok()
    };
    let load = std::rc::Rc::new(load);
    let (load_st, load_pth) = (load.clone(), load);
    let pth_tensors = fnet.clone();
    // Each seed's first byte says which part of the file it is; the
    // rest of the file is written as it is. Safetensors: 0, the header
    // (length and JSON); 1, the tensor bytes. `.pth`: 0, the whole file
    // (the ZIP container); 1, the pickle, zipped at each case (valid CRCs,
    // so the mutations reach the unpickler); 2, the first storage's bytes.
    let tag = |t: u8, bytes: &[u8]| {
        let mut v = vec![t];
        v.extend_from_slice(bytes);
        v
    };
    let st_seeds = vec![tag(0, &st_head), tag(1, &st_data)];
    let pth_seeds = vec![
        tag(0, &pth_zip(&pickle, &fnet)),
        tag(1, &pickle),
        tag(2, &fnet[0].2),
    ];
    let safetensors_file = move |input: &[u8]| match input.split_first() {
        Some((t, rest)) if t % 2 == 1 => [&st_head[..], rest].concat(),
        Some((_, rest)) => [rest, &st_data[..]].concat(),
        None => Vec::new(),
    };
    let pth_file = move |input: &[u8]| match input.split_first() {
        Some((t, rest)) if t % 3 == 1 => pth_zip(rest, &pth_tensors),
        Some((t, rest)) if t % 3 == 2 => {
            let mut tensors = (*pth_tensors).clone();
            tensors[0].2 = rest.to_vec();
            pth_zip(&pickle, &tensors)
        }
        Some((_, rest)) => rest.to_vec(),
        None => Vec::new(),
    };
    // A shard store: each case mutates one of its files (the seed's first
    // byte says which: the manifest, an item, a shared record) and gathers.
    let store = shard_store(work, &registry);
    let shard_seeds = (0..store.files.len())
        .map(|k| tag(k as u8, &store.files[k].1))
        .collect();
    let shard_reg = registry.clone();
    vec![
        Target {
            name: "shard-store",
            seeds: shard_seeds,
            run: Box::new(move |input, _| {
                let which = input.first().map_or(0, |b| *b as usize % store.files.len());
                let out = &store.opts.out_dir;
                let _ = std::fs::remove_dir_all(out);
                for (k, (rel, bytes)) in store.files.iter().enumerate() {
                    let p = out.join(rel);
                    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
                    std::fs::write(
                        &p,
                        if k == which {
                            input.get(1..).unwrap_or(&[])
                        } else {
                            bytes
                        },
                    )
                    .unwrap();
                }
                mvsflow_core::executor::run_gather(&store.graph, &store.opts, &shard_reg).is_ok()
            }),
            bound: alloc_bound,
        },
        Target {
            name: "safetensors",
            seeds: st_seeds,
            run: Box::new(move |input, p| {
                load_st(&file(
                    p.parent().unwrap(),
                    "fnet.safetensors",
                    &safetensors_file(input),
                ))
            }),
            bound: alloc_bound_with_model,
        },
        Target {
            name: "pth",
            seeds: pth_seeds,
            run: Box::new(move |input, p| {
                load_pth(&file(p.parent().unwrap(), "fnet.pth", &pth_file(input)))
            }),
            bound: pth_bound,
        },
        Target {
            name: "pfm",
            seeds: vec![pfm_seed(4, 3), pfm_seed(1, 1)],
            run: Box::new(|b, p| pfm::parse_pfm(b, p).is_ok()),
            bound: alloc_bound,
        },
        Target {
            name: "ply",
            seeds: ply_seeds(),
            run: Box::new(|b, p| ply::parse_ply(b, p).is_ok()),
            bound: alloc_bound,
        },
        Target {
            name: "mvsnet-cam",
            seeds: vec![CAM.as_bytes().to_vec()],
            run: Box::new(|b, p| mvsnet::parse_cam(p, &String::from_utf8_lossy(b)).is_ok()),
            bound: alloc_bound,
        },
        Target {
            name: "mvsnet-pair",
            seeds: vec![PAIR.as_bytes().to_vec()],
            run: Box::new(|b, p| mvsnet::parse_pair(p, &String::from_utf8_lossy(b)).is_ok()),
            bound: alloc_bound,
        },
        Target {
            name: "mat",
            seeds: vec![mat_seed(false), mat_seed(true)],
            run: Box::new(|b, p| matlab::parse_mat(b, p).is_ok()),
            bound: alloc_bound,
        },
        Target {
            name: "colmap-text",
            seeds: tagged(text_parts.clone()),
            run: Box::new(colmap(
                colmap_text_dir,
                ["cameras.txt", "images.txt", "points3D.txt"],
                text_parts,
            )),
            bound: alloc_bound,
        },
        Target {
            name: "colmap-bin",
            seeds: tagged(bin_parts.clone()),
            run: Box::new(colmap(
                colmap_bin_dir,
                ["cameras.bin", "images.bin", "points3D.bin"],
                bin_parts,
            )),
            bound: alloc_bound,
        },
        Target {
            name: "tnt-alignment",
            seeds: vec![ALIGN.as_bytes().to_vec()],
            run: Box::new(move |b, p| {
                let f = file(p.parent().unwrap(), "trans.txt", b);
                tnt::read_alignment(&f).is_ok()
            }),
            bound: alloc_bound,
        },
        Target {
            name: "tnt-crop",
            seeds: vec![CROP.as_bytes().to_vec()],
            run: Box::new(move |b, p| {
                let f = file(p.parent().unwrap(), "crop.json", b);
                tnt::CropVolume::read(&f).is_ok()
            }),
            bound: alloc_bound,
        },
        Target {
            name: "image",
            seeds: vec![
                image_seed(image::ImageFormat::Png),
                image_seed(image::ImageFormat::Jpeg),
            ],
            // As the scene loaders decode: format sniffed, default limits.
            run: Box::new(|b, _| {
                image::ImageReader::new(std::io::Cursor::new(b))
                    .with_guessed_format()
                    .is_ok_and(|r| r.decode().is_ok())
            }),
            bound: image_bound,
        },
        Target {
            name: "graph-toml",
            seeds: vec![GRAPH.as_bytes().to_vec()],
            run: Box::new(move |b, p| {
                let f = file(p.parent().unwrap(), "graph.toml", b);
                mvsflow_core::graph::load(&f, &[], &reg).graph.is_some()
            }),
            bound: alloc_bound,
        },
    ]
}

#[derive(serde::Serialize)]
struct Summary {
    target: &'static str,
    cases: u64,
    accepted: u64,
    refused: u64,
    seconds: f64,
    slowest_case_ms: f64,
    peak_alloc_ratio: f64,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    // The readers' errors are the expected outcome; panics are reported
    // by the harness itself.
    std::panic::set_hook(Box::new(|_| {}));
    let work = tempfile_dir();
    let mut all = targets(&work);
    if args.list {
        for t in &all {
            println!("{}", t.name);
        }
        return std::process::ExitCode::SUCCESS;
    }
    if !args.targets.is_empty() {
        let unknown: Vec<&String> = args
            .targets
            .iter()
            .filter(|n| !all.iter().any(|t| t.name == n.as_str()))
            .collect();
        if !unknown.is_empty() {
            eprintln!("error: unknown target(s) {unknown:?}; --list shows them");
            return std::process::ExitCode::from(2);
        }
        all.retain(|t| args.targets.iter().any(|n| n == t.name));
    }
    let per_target = Duration::from_secs_f64(args.seconds / all.len() as f64);
    let mut failed = false;
    for (k, t) in all.iter().enumerate() {
        let mut rng = Rng(args.seed ^ (k as u64 + 1).wrapping_mul(0xD6E8_FEB8_6659_FD93));
        let path = work.join(format!("input-{}", t.name));
        let (s, problems) = fuzz(t, &mut rng, &path, per_target, args.max_case_seconds);
        for (case, problem, input) in &problems {
            let _ = std::fs::create_dir_all(&args.crash_dir);
            let saved = args
                .crash_dir
                .join(format!("{}-seed{}-case{case}", t.name, args.seed));
            let _ = std::fs::write(&saved, input);
            eprintln!(
                "FAIL target {} case {case}: {problem}; input saved to {}",
                t.name,
                saved.display()
            );
            failed = true;
        }
        println!("{}", serde_json::to_string(&s).unwrap());
    }
    let _ = std::fs::remove_dir_all(&work);
    if failed {
        std::process::ExitCode::FAILURE
    } else {
        std::process::ExitCode::SUCCESS
    }
}

/// Fuzz one target for `duration`: its summary and every failing case
/// (case number, what went wrong, the input).
fn fuzz(
    t: &Target,
    rng: &mut Rng,
    path: &Path,
    duration: Duration,
    max_case_seconds: f64,
) -> (Summary, Vec<(u64, String, Vec<u8>)>) {
    let mut problems = Vec::new();
    let mut s = Summary {
        target: t.name,
        cases: 0,
        accepted: 0,
        refused: 0,
        seconds: 0.0,
        slowest_case_ms: 0.0,
        peak_alloc_ratio: 0.0,
    };
    // The seeds themselves must be accepted: a harness whose seeds are
    // refused would only fuzz the first line of each reader.
    for (i, seed) in t.seeds.iter().enumerate() {
        if !(t.run)(seed, path) {
            problems.push((
                0,
                format!("seed {i} is refused by its reader"),
                seed.clone(),
            ));
        }
    }
    let began = Instant::now();
    while began.elapsed() < duration {
        let mut input = t.seeds[rng.below(t.seeds.len())].clone();
        mutate(rng, &t.seeds, &mut input);
        let base = LIVE.load(Ordering::Relaxed);
        PEAK.store(base, Ordering::Relaxed);
        let start = Instant::now();
        let outcome = catch_unwind(AssertUnwindSafe(|| (t.run)(&input, path)));
        let took = start.elapsed();
        let peak = PEAK.load(Ordering::Relaxed).saturating_sub(base);
        let bound = (t.bound)(input.len());
        s.cases += 1;
        s.slowest_case_ms = s.slowest_case_ms.max(took.as_secs_f64() * 1e3);
        s.peak_alloc_ratio = s.peak_alloc_ratio.max(peak as f64 / bound as f64);
        let problem = match outcome {
            Err(p) => Some(format!("panicked: {}", panic_text(&p))),
            Ok(_) if took.as_secs_f64() > max_case_seconds => {
                Some(format!("took {:.1} s (a hang?)", took.as_secs_f64()))
            }
            Ok(_) if peak > bound => Some(format!(
                "allocated {peak} bytes for a {}-byte input (bound {bound})",
                input.len()
            )),
            Ok(true) => {
                s.accepted += 1;
                None
            }
            Ok(false) => {
                s.refused += 1;
                None
            }
        };
        if let Some(p) = problem {
            problems.push((s.cases, p, input));
        }
    }
    s.seconds = began.elapsed().as_secs_f64();
    (s, problems)
}

fn panic_text(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(not a string)".into())
}

/// A private scratch directory for the readers that take paths.
fn tempfile_dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("mvsflow-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    fn target(run: Box<dyn Fn(&[u8], &Path) -> bool>) -> Target {
        Target {
            name: "test",
            seeds: vec![b"ply 12 34\n".to_vec()],
            run,
            bound: alloc_bound,
        }
    }

    #[test]
    fn mutations_are_deterministic_per_seed() {
        let seeds = vec![b"abc 123 def".to_vec(), vec![1, 2, 3, 4, 5, 6, 7, 8, 9]];
        let run = |seed| {
            let mut rng = Rng(seed);
            (0..200)
                .map(|i| {
                    let mut v = seeds[i % 2].clone();
                    mutate(&mut rng, &seeds, &mut v);
                    v
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }

    #[test]
    fn a_panic_a_hang_and_an_oversized_allocation_are_caught() {
        std::panic::set_hook(Box::new(|_| {}));
        let p = Path::new("x");
        let d = Duration::from_millis(200);
        let panics = target(Box::new(|b, _| {
            assert!(!b.contains(&b'9'), "a nine");
            true
        }));
        let (s, problems) = fuzz(&panics, &mut Rng(1), p, d, 5.0);
        assert!(
            s.cases > 10 && problems.iter().any(|(_, m, _)| m.contains("a nine")),
            "{problems:?}"
        );
        let greedy = target(Box::new(|b, _| {
            let v: Vec<u8> = Vec::with_capacity(if b.len() > 12 { 200 << 20 } else { 16 });
            v.capacity() > 0
        }));
        let (_, problems) = fuzz(&greedy, &mut Rng(1), p, d, 5.0);
        assert!(
            problems.iter().any(|(_, m, _)| m.contains("allocated")),
            "{problems:?}"
        );
        let slow = target(Box::new(|_, _| {
            std::thread::sleep(Duration::from_millis(30));
            true
        }));
        let (_, problems) = fuzz(&slow, &mut Rng(1), p, d, 0.01);
        assert!(
            problems.iter().any(|(_, m, _)| m.contains("hang")),
            "{problems:?}"
        );
        let refused_seed = target(Box::new(|_, _| false));
        let (_, problems) = fuzz(&refused_seed, &mut Rng(1), p, Duration::ZERO, 5.0);
        assert!(problems[0].1.contains("seed 0 is refused"));
    }
}
