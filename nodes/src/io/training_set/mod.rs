//! `io.training_set`: the public training sets as their downloads lay them
//! out (DTU as MVSNet distributes it, BlendedMVS) and the photoreal world,
//! as one seeded stream of (scene, reference view) samples, so a training
//! graph trains on DTU, on BlendedMVS, or on a weighted mix of them and
//! the world. Every sample is scaled and cropped as the reference augments
//! (the draw depends on the training step, so a resumed run sees the same
//! crops). A sample whose reference view has no ground-truth depth is
//! replaced by the next pair of its scene, and the log counts it.

mod blendedmvs;
mod dtu;

pub use dtu::TEST as DTU_TEST_SCANS;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use mvsflow_core::param::InputDir;
use mvsflow_core::rng::{SplitMix64, mix64};
use mvsflow_core::{
    BuildCtx, ItemKey, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamValue, Params, Port, RunCtx, SourceNode,
};

use crate::formats::pfm::read_pfm;
use crate::io::view_select::load_rgb;
use crate::io::world_stream::WorldStream;
use crate::scene::{Camera, DepthMap, View, ViewSet};
use crate::train::augment::{Augment, sample_key};

const VIEWS: Port<ViewSet> = Port::new(
    "views",
    "Reference view and its neighbours (pair.txt order), scaled and cropped",
);
const DEPTH: Port<DepthMap> = Port::new(
    "depth",
    "Ground-truth depth of the reference view at the image resolution, scaled and cropped",
);

pub const NODE_TYPE: &str = "io.training_set";

mvsflow_core::node_params! {
    /// Parameters of `io.training_set`.
    pub struct TrainingSetParams {
        /// DTU training folder as MVSNet distributes it (Cameras/, Depths/, Rectified/); "" = not used
        pub dtu: InputDir = "";
        /// DTU scans: names (scan2) or numbers, a split (train: MVSNet's 79 scans; val; test; cer-mvs: the published CER-MVS training list), or a list file (.txt, relative to `dtu`)
        pub dtu_scans: Vec<String> = vec!["train".to_string()];
        /// DTU lighting conditions 0-6; each (scan, light, view) is a sample, all its views under that light
        pub dtu_lights: Vec<f64> = vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        /// DTU image folder inside `dtu` (scanN_train/ or scanN/ with rect_{view+1:03}_{light}_r5000.png)
        pub dtu_images: String = "Rectified";
        /// DTU depth folder inside `dtu` (Depths: 160x128 beside the 640x512 images; Depths_raw: full resolution)
        pub dtu_depths: String = "Depths";
        /// DTU camera folder inside `dtu`, for the depth maps' resolution ("" = Cameras/train with Depths, else Cameras)
        pub dtu_cams: String = "";
        /// Share of DTU in the mix (relative to the other weights)
        pub dtu_weight: f64 = 1.0, in [0.0, 1e6];
        /// BlendedMVS folder holding the scene folders ({scene}/blended_images, cams, rendered_depth_maps; the full-resolution {scene}/{scene}/{scene} nesting and subset folders too); "" = not used
        pub blendedmvs: InputDir = "";
        /// BlendedMVS scenes: names, a list file (.txt, relative to `blendedmvs`, e.g. BlendedMVS_training.txt), or "all" (every scene folder)
        pub blendedmvs_scenes: Vec<String> = vec!["all".to_string()];
        /// Read blended_images/{view:08}_masked.jpg instead of {view:08}.jpg
        pub blendedmvs_masked: bool = false;
        /// Share of BlendedMVS in the mix
        pub blendedmvs_weight: f64 = 1.0, in [0.0, 1e6];
        /// Share of the photoreal procedural world (io.world_stream's defaults, this node's neighbours and crop) in the mix; 0 = none
        pub world_weight: f64 = 0.0, in [0.0, 1e6];
        /// Neighbours per reference view, best pair.txt score first (the paper: DTU 10, BlendedMVS 8); BlendedMVS references with fewer are left out, as the reference does
        pub neighbours: usize = 2, in [1, 63];
        /// Length of the sample list; 0 = every pair of the datasets once (a file dataset then gets its weight's share, cycling its pairs if that is more)
        pub samples: usize = 0, in [0, 1e9];
        /// Crop width after the random scale (0 = the whole image; multiple of 8)
        pub crop_width: usize = 0, in [0, 16384];
        /// Crop height after the random scale (0 = the whole image; multiple of 8)
        pub crop_height: usize = 0, in [0, 16384];
        /// Random scale 2^U(-0.15, 0.5) before the crop (the reference augmentation)
        pub augment: bool = true;
        /// Seed of the sample list, the mix and the augmentation draws
        pub seed: i64 = 0;
    }
}

/// The reference's random scale range, log2.
const LOG2_SCALE: (f64, f64) = (-0.15, 0.5);
/// A reference view with less valid ground truth than this is degenerate.
const MIN_VALID: f64 = 0.01;
/// Pairs tried for one sample before the stream gives up.
const ATTEMPTS: usize = 32;

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            NODE_TYPE,
            NodeKind::Source,
            "Training samples from DTU and BlendedMVS as downloaded and the photoreal world, mixed by weight, augmented as the reference does",
        )
        .output(VIEWS.spec())
        .output(DEPTH.spec())
        .params(TrainingSetParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        Ok(NodeImpl::Source(Box::new(TrainingSet::open(params)?)))
    }
}

/// One view of a scene on disk, its camera at the image resolution.
#[derive(Clone, Debug)]
pub(crate) struct FileView {
    pub index: usize,
    pub name: String,
    pub image: PathBuf,
    pub depth: PathBuf,
    pub camera: Camera,
    pub depth_range: Option<(f64, f64)>,
}

impl FileView {
    /// View `index` (named by it, `{index:08}`), its camera still for the
    /// depth maps' resolution until [`camera_at`] scales it.
    pub(crate) fn new(
        index: usize,
        image: PathBuf,
        depth: PathBuf,
        camera: Camera,
        depth_range: (f64, f64),
    ) -> Self {
        FileView {
            index,
            name: format!("{index:08}"),
            image,
            depth,
            camera,
            depth_range: Some(depth_range),
        }
    }
}

/// How a sample's scene scale `s` is chosen (cer-mvs-reference.md).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum SampleScale {
    /// `s = 1` (DTU, millimetres).
    Unit,
    /// `s = target / median` of the valid GT depth of all the sample's views
    /// (BlendedMVS: 600).
    Median(f64),
}

/// One scene of a dataset: its views and every usable (reference,
/// neighbours) pair.
pub(crate) struct FileScene {
    /// `dtu-scan2-l3`, `blendedmvs-5a3f...`: the prefix of its item names.
    pub label: String,
    pub views: Vec<FileView>,
    /// (reference, neighbours) as positions in `views`.
    pub pairs: Vec<(usize, Vec<usize>)>,
    pub scale: SampleScale,
    /// Size of the depth maps; every image is `factor` times it.
    pub depth_size: (u32, u32),
    pub factor: u32,
}

/// Image and depth sizes of a scene's first view, and the integer factor
/// between them (the cameras are for the depth maps' resolution, as the
/// reference reads them).
pub(crate) fn size_factor(view: &FileView) -> Result<((u32, u32), u32), NodeError> {
    let (iw, ih) = image::image_dimensions(&view.image)
        .map_err(|e| NodeError::file(&view.image, format!("cannot read the image size: {e}")))?;
    let (dw, dh) = crate::formats::pfm::read_pfm_size(&view.depth)?;
    let factor = iw / dw;
    if factor == 0 || iw != dw * factor || ih != dh * factor {
        return Err(NodeError::file(
            &view.depth,
            format!(
                "depth map is {dw}x{dh} but image {} is {iw}x{ih}: the image must be the depth map's size or a whole multiple of it (its camera is for the depth map's resolution)",
                view.image.display()
            ),
        ));
    }
    Ok(((dw, dh), factor))
}

/// `camera` (for the depth maps' resolution) at `factor` times it: rows 0
/// and 1 of K multiplied, no half-pixel shift, as the reference does.
pub(crate) fn camera_at(mut camera: Camera, depth_size: (u32, u32), factor: u32) -> Camera {
    let f = factor as f64;
    for c in 0..3 {
        camera.pixel_from_cam[(0, c)] *= f;
        camera.pixel_from_cam[(1, c)] *= f;
    }
    camera.width = depth_size.0 * factor;
    camera.height = depth_size.1 * factor;
    camera
}

/// Scene names from a list parameter: names as given, `.txt` entries read
/// (one name per line, relative to `root`), `expand` turning split names
/// into names.
pub(crate) fn list_entries(
    root: &Path,
    entries: &[String],
    param: &str,
    expand: impl Fn(&str) -> Option<Vec<String>>,
) -> Result<Vec<String>, NodeError> {
    let mut names = Vec::new();
    for e in entries {
        let e = e.trim();
        if let Some(list) = expand(e) {
            names.extend(list);
        } else if e.ends_with(".txt") {
            let path = root.join(e);
            let text = std::fs::read_to_string(&path).map_err(|err| {
                NodeError::file(
                    &path,
                    format!("cannot read the list `{e}` named by `{param}`: {err}"),
                )
            })?;
            names.extend(
                text.lines()
                    .map(str::trim)
                    .filter(|l| !l.is_empty() && !l.starts_with('#'))
                    .map(String::from),
            );
        } else if !e.is_empty() {
            names.push(e.to_string());
        }
    }
    if names.is_empty() {
        return Err(NodeError::msg(format!(
            "`{param}` names no scene: {entries:?}"
        )));
    }
    Ok(names)
}

/// The file named `rel` inside `dir`, or an error naming it and `what`.
pub(crate) fn existing(dir: &Path, rel: &str, what: &str) -> Result<PathBuf, NodeError> {
    let path = dir.join(rel);
    if path.is_file() {
        Ok(path)
    } else {
        Err(NodeError::file(&path, format!("{what}: file not found")))
    }
}

/// A dataset on disk: its scenes and the flat list of its pairs.
struct FileSet {
    name: &'static str,
    scenes: Vec<FileScene>,
    /// (scene, pair) of every pair, scene by scene.
    pairs: Vec<(usize, usize)>,
}

impl FileSet {
    fn new(name: &'static str, scenes: Vec<FileScene>) -> Self {
        let pairs = scenes
            .iter()
            .enumerate()
            .flat_map(|(s, scene)| (0..scene.pairs.len()).map(move |p| (s, p)))
            .collect();
        FileSet {
            name,
            scenes,
            pairs,
        }
    }
}

/// One item of the stream.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Entry {
    File {
        set: usize,
        scene: usize,
        pair: usize,
    },
    World(usize),
}

pub struct TrainingSet {
    sets: Vec<FileSet>,
    world: Option<WorldStream>,
    entries: Vec<Entry>,
    keys: Vec<ItemKey>,
    augment: Option<Augment>,
    skipped: AtomicUsize,
}

impl TrainingSet {
    pub fn open(params: &Params) -> Result<Self, NodeError> {
        let p = TrainingSetParams::from_params(params)?;
        let crop = (p.crop_width, p.crop_height);
        let augment = if p.augment || crop != (0, 0) {
            let scale = if p.augment { LOG2_SCALE } else { (0.0, 0.0) };
            Some(Augment::new(scale, crop, p.seed)?)
        } else {
            None
        };
        let mut sets = Vec::new();
        let mut weights = Vec::new();
        if let Some(root) = p.dtu.given().filter(|_| p.dtu_weight > 0.0) {
            let scenes = dtu::scenes(&dtu::Settings {
                root,
                scans: &p.dtu_scans,
                lights: &p.dtu_lights,
                images: &p.dtu_images,
                depths: &p.dtu_depths,
                cams: &p.dtu_cams,
                neighbours: p.neighbours,
            })?;
            sets.push(FileSet::new("dtu", scenes));
            weights.push(p.dtu_weight);
        }
        if let Some(root) = p.blendedmvs.given().filter(|_| p.blendedmvs_weight > 0.0) {
            let scenes = blendedmvs::scenes(&blendedmvs::Settings {
                root,
                scenes: &p.blendedmvs_scenes,
                masked: p.blendedmvs_masked,
                neighbours: p.neighbours,
            })?;
            sets.push(FileSet::new("blendedmvs", scenes));
            weights.push(p.blendedmvs_weight);
        }
        for set in &sets {
            if set.pairs.is_empty() {
                return Err(NodeError::msg(format!(
                    "{}: no reference view has {} neighbours",
                    set.name, p.neighbours
                )));
            }
        }
        let world = if p.world_weight > 0.0 {
            // The world renders only the window of its own random scale and
            // crop (the same draw as the reference's), so it is not augmented again.
            Some(WorldStream::with(&[
                ("neighbours", ParamValue::Int(p.neighbours as i64)),
                ("crop_width", ParamValue::Int(p.crop_width as i64)),
                ("crop_height", ParamValue::Int(p.crop_height as i64)),
                ("augment", ParamValue::Bool(p.augment)),
                ("seed", ParamValue::Int(p.seed)),
            ])?)
        } else {
            None
        };
        if sets.is_empty() && world.is_none() {
            return Err(NodeError::msg(
                "no training data: set `dtu` or `blendedmvs` to a dataset folder, or `world_weight` above 0",
            ));
        }
        if p.samples == 0 && sets.is_empty() {
            return Err(NodeError::msg(
                "samples = 0 means every pair of the datasets once, but only the world is used: set `samples`",
            ));
        }
        if world.is_some() {
            weights.push(p.world_weight);
        }
        let entries = mix(&sets, world.is_some(), &weights, p.samples, p.seed as u64);
        // A pair listed again (a share larger than the dataset) gets `-2`, `-3`, ...
        let mut seen = std::collections::HashMap::new();
        let keys = entries
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let name = entry_name(&sets, e);
                let n = seen.entry(name.clone()).or_insert(0usize);
                *n += 1;
                let name = if *n == 1 { name } else { format!("{name}-{n}") };
                ItemKey::new(i, name)
            })
            .collect();
        for set in &sets {
            tracing::info!(
                "{}: {} scenes, {} samples",
                set.name,
                set.scenes.len(),
                set.pairs.len()
            );
        }
        Ok(TrainingSet {
            sets,
            world,
            entries,
            keys,
            augment,
            skipped: AtomicUsize::new(0),
        })
    }

    /// Item `k`, its augmentation drawn with `key` ([`sample_key`]).
    fn sample(&self, k: usize, key: u64) -> Result<(ViewSet, DepthMap), NodeError> {
        let (views, depth) = match self.entries[k] {
            Entry::World(j) => {
                let world = self.world.as_ref().ok_or_else(|| {
                    NodeError::msg("world sample without a world (implementation error)")
                })?;
                let (views, depth) = world.sample(j)?;
                return Ok((views, Arc::unwrap_or_clone(depth)));
            }
            Entry::File { set, scene, pair } => self.file_sample(set, scene, pair)?,
        };
        match &self.augment {
            Some(a) => a.apply(&views, &depth, key),
            None => Ok((views, depth)),
        }
    }

    /// The pair `pair` of a scene, or the next usable one.
    fn file_sample(
        &self,
        set: usize,
        scene: usize,
        pair: usize,
    ) -> Result<(ViewSet, DepthMap), NodeError> {
        let scene = &self.sets[set].scenes[scene];
        for attempt in 0..ATTEMPTS.min(scene.pairs.len()) {
            let (r, ns) = &scene.pairs[(pair + attempt) % scene.pairs.len()];
            match load_pair(scene, *r, ns)? {
                Some(sample) => return Ok(sample),
                None => {
                    let total = self.skipped.fetch_add(1, Ordering::Relaxed) + 1;
                    tracing::info!(
                        "{}/{}: less than {:.0} % of the reference view has ground-truth depth; the next pair is used ({total} skipped in this run)",
                        scene.label,
                        scene.views[*r].name,
                        MIN_VALID * 100.0
                    );
                }
            }
        }
        Err(NodeError::msg(format!(
            "{}: no pair near {pair} has ground-truth depth in its reference view",
            scene.label
        )))
    }
}

/// Decode a view, checking its size against the scene's.
fn load_view(scene: &FileScene, v: &FileView) -> Result<View, NodeError> {
    let image = load_rgb(&v.image)?;
    if image.dimensions() != (v.camera.width, v.camera.height) {
        return Err(NodeError::file(
            &v.image,
            format!(
                "image is {}x{}, but the scene's images are {}x{} ({} times its depth maps)",
                image.width(),
                image.height(),
                v.camera.width,
                v.camera.height,
                scene.factor
            ),
        ));
    }
    Ok(View {
        index: v.index,
        name: v.name.clone(),
        image: Arc::new(image),
        camera: v.camera.clone(),
        depth_range: v.depth_range,
        gt_depth: None,
    })
}

/// A view's depth map, checked against the scene's depth size.
fn load_depth(scene: &FileScene, v: &FileView) -> Result<DepthMap, NodeError> {
    let depth = read_pfm(&v.depth)?;
    if (depth.width, depth.height) != scene.depth_size {
        return Err(NodeError::file(
            &v.depth,
            format!(
                "depth map is {}x{}, but the scene's are {}x{}",
                depth.width, depth.height, scene.depth_size.0, scene.depth_size.1
            ),
        ));
    }
    Ok(depth)
}

/// `depth` at `factor` times its size, nearest (every image pixel gets the
/// depth of the depth pixel it lies in).
fn upsampled(depth: DepthMap, factor: u32) -> DepthMap {
    if factor == 1 {
        return depth;
    }
    let (w, h) = (depth.width * factor, depth.height * factor);
    let mut out = DepthMap::new(w, h);
    for y in 0..h {
        for x in 0..w {
            out.set(x, y, depth.get(x / factor, y / factor));
        }
    }
    out
}

fn valid_values(depth: &DepthMap) -> impl Iterator<Item = f32> + '_ {
    depth
        .data
        .iter()
        .copied()
        .filter(|z| z.is_finite() && *z > 0.0)
}

/// One sample: `None` when the reference view has (almost) no ground truth.
fn load_pair(
    scene: &FileScene,
    reference: usize,
    neighbours: &[usize],
) -> Result<Option<(ViewSet, DepthMap)>, NodeError> {
    let r = &scene.views[reference];
    let depth = load_depth(scene, r)?;
    let valid = valid_values(&depth).count();
    if (valid as f64) < MIN_VALID * depth.data.len() as f64 {
        return Ok(None);
    }
    let scale = match scene.scale {
        SampleScale::Unit => 1.0,
        SampleScale::Median(target) => {
            let mut all: Vec<f32> = valid_values(&depth).collect();
            for &n in neighbours {
                all.extend(valid_values(&load_depth(scene, &scene.views[n])?));
            }
            let mid = all.len() / 2;
            let (_, median, _) = all.select_nth_unstable_by(mid, f32::total_cmp);
            target / *median as f64
        }
    };
    let views = ViewSet {
        reference: Arc::new(load_view(scene, r)?),
        neighbours: neighbours
            .iter()
            .map(|&n| load_view(scene, &scene.views[n]).map(Arc::new))
            .collect::<Result<_, _>>()?,
        scale,
    };
    Ok(Some((views, upsampled(depth, scene.factor))))
}

/// The item list: `samples` items shared out by `weights` (largest
/// remainder), each file set's share taken from a seeded order of its
/// pairs (cycled when the share is larger), the world's as its samples
/// 0, 1, ...; several sources are shuffled together so the held-out tail
/// mixes them. `samples = 0` gives each file set its pairs exactly once
/// instead, and the world as many as the file sets.
fn mix(sets: &[FileSet], world: bool, weights: &[f64], samples: usize, seed: u64) -> Vec<Entry> {
    let sources = sets.len() + usize::from(world);
    let shares = if samples == 0 {
        let mut s: Vec<usize> = sets.iter().map(|s| s.pairs.len()).collect();
        if world {
            s.push(s.iter().sum());
        }
        s
    } else {
        apportion(weights, samples)
    };
    let mut rng = SplitMix64::new(mix64(seed ^ 0x7472_6169_6e73_6574));
    let mut entries = Vec::with_capacity(shares.iter().sum());
    for (i, &n) in shares.iter().enumerate() {
        if i < sets.len() {
            let pairs = &sets[i].pairs;
            let mut order: Vec<usize> = (0..pairs.len()).collect();
            if n != pairs.len() {
                shuffle(&mut order, &mut rng);
            }
            entries.extend((0..n).map(|j| {
                let (scene, pair) = pairs[order[j % order.len()]];
                Entry::File {
                    set: i,
                    scene,
                    pair,
                }
            }));
        } else {
            entries.extend((0..n).map(Entry::World));
        }
    }
    if sources > 1 {
        shuffle(&mut entries, &mut rng);
    }
    entries
}

/// `total` split in proportion to `weights`, summing to `total` exactly.
fn apportion(weights: &[f64], total: usize) -> Vec<usize> {
    let sum: f64 = weights.iter().sum();
    let exact: Vec<f64> = weights.iter().map(|w| w / sum * total as f64).collect();
    let mut shares: Vec<usize> = exact.iter().map(|x| x.floor() as usize).collect();
    let mut order: Vec<usize> = (0..weights.len()).collect();
    order.sort_by(|&a, &b| {
        let (ra, rb) = (exact[a] - exact[a].floor(), exact[b] - exact[b].floor());
        rb.total_cmp(&ra).then(a.cmp(&b))
    });
    let left = total - shares.iter().sum::<usize>();
    for &i in order.iter().take(left) {
        shares[i] += 1;
    }
    shares
}

/// Fisher-Yates with the stream's generator.
fn shuffle<T>(v: &mut [T], rng: &mut SplitMix64) {
    for i in (1..v.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        v.swap(i, j);
    }
}

fn entry_name(sets: &[FileSet], e: &Entry) -> String {
    match *e {
        Entry::World(j) => format!("world-{j:06}"),
        Entry::File { set, scene, pair } => {
            let scene = &sets[set].scenes[scene];
            format!("{}-{}", scene.label, scene.views[scene.pairs[pair].0].name)
        }
    }
}

impl SourceNode for TrainingSet {
    fn items(&self) -> &[ItemKey] {
        &self.keys
    }

    fn load(&self, ctx: &RunCtx, item: &ItemKey) -> Result<Outputs, NodeError> {
        if self.keys.get(item.index).map(|k| &k.name) != Some(&item.name) {
            return Err(NodeError::msg(format!(
                "unknown item `{item}` (index {})",
                item.index
            )));
        }
        let (views, depth) = self.sample(item.index, sample_key(ctx))?;
        Ok(Outputs::new().with(VIEWS, views).with(DEPTH, depth))
    }
}

#[cfg(test)]
mod tests;
