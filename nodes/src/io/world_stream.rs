//! `io.world_stream`: the photoreal training world (`crate::world`) as a
//! deterministic stream of samples. Sample k is a new random scene from
//! (seed, k) of one of the chosen kinds, rendered at the resolution users
//! run, one random reference view and its best neighbours by the MVSNet
//! view-selection score, randomly scaled and cropped as the reference
//! augments DTU. Degenerate samples (mostly sky, a camera inside or under
//! something, no neighbour with overlap and baseline) are redrawn, and
//! every redraw is counted in the log.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use mvsflow_core::rng::{SplitMix64, mix64};
use mvsflow_core::{
    BuildCtx, ItemKey, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs, Params,
    Port, RunCtx, SourceNode,
};

use crate::io::synthetic_scene::{SceneScale, item_scale};
use crate::io::synthetic_stream::{ScaleCrop, check_crop};
use crate::scene::{DepthMap, ViewSet};
use crate::world::{SceneKind, Sensor, World};

const VIEWS: Port<ViewSet> = Port::new(
    "views",
    "Reference view and its neighbours, best view-selection score first (scene scale per `scale`)",
);
const DEPTH: Port<DepthMap> = Port::new("depth", "Exact ground-truth depth of the reference view");

mvsflow_core::node_params! {
    /// Parameters of `io.world_stream`.
    pub struct WorldStreamParams {
        /// Rendered image width in pixels, before the random scale and crop (users run 640 and up)
        pub width: u32 = 640, in [16, 8192];
        /// Rendered image height in pixels, before the random scale and crop
        pub height: u32 = 480, in [16, 8192];
        /// Scene kinds to draw from, uniformly: table, facade, room, terrain
        pub kinds: Vec<SceneKind> = vec![SceneKind::Table, SceneKind::Facade, SceneKind::Room, SceneKind::Terrain];
        /// Cameras in each scene's rig (the neighbours are chosen among them)
        pub views: usize = 8, in [2, 64];
        /// Neighbours per reference view, best MVSNet view-selection score first
        pub neighbours: usize = 2, in [1, 63];
        /// Seed of the stream (negative seeds wrap)
        pub seed: i64 = 0;
        /// Length of the sample stream
        pub samples: usize = 100_000, in [1, 1e9];
        /// Crop width after the random scale (0 = the whole image)
        pub crop_width: u32 = 0, in [0, 8192];
        /// Crop height after the random scale (0 = the whole image)
        pub crop_height: u32 = 0, in [0, 8192];
        /// Random scale 2^U(-0.15, 0.5) of every sample before the crop (reference augmentation)
        pub augment: bool = true;
        /// Rays per pixel along each axis at silhouettes and material edges (1 = no anti-aliasing; 2 = 4 rays there)
        pub supersample: u32 = 2, in [1, 4];
        /// Camera effects per view: exposure and white-balance changes, vignetting, blur, sensor noise, JPEG (false = ideal camera)
        pub photometric: bool = true;
        /// Scene scale s: auto = 425 / nearest depth of the reference view; unit = 1
        pub scale: SceneScale = SceneScale::Auto;
    }
}

/// A reference view must see a surface in this share of its pixels.
const MIN_VALID: f64 = 0.4;
/// More back-facing pixels than this: the camera is inside or under something.
const MAX_BACK_FACING: f64 = 0.02;
/// Redraws of one sample before the stream gives up.
const ATTEMPTS: u64 = 32;

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.world_stream",
            NodeKind::Source,
            "Photoreal procedural world (tables, facades, rooms, terrain; textures, lights, shadows, speculars, camera effects) as a deterministic training stream with exact depth",
        )
        .output(VIEWS.spec())
        .output(DEPTH.spec())
        .params(WorldStreamParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = WorldStreamParams::from_params(params)?;
        let crop = checked_crop(&p)?;
        let items = (0..p.samples)
            .map(|k| ItemKey::new(k, format!("sample{k:06}")))
            .collect();
        Ok(NodeImpl::Source(Box::new(WorldStream {
            p,
            crop,
            items,
            skipped: AtomicUsize::new(0),
        })))
    }
}

/// The crop of a stream with `p`, after checking the settings fit together.
fn checked_crop(p: &WorldStreamParams) -> Result<(u32, u32), NodeError> {
    if p.kinds.is_empty() {
        return Err(NodeError::msg(
            "kinds is empty: name at least one of table, facade, room, terrain",
        ));
    }
    if p.neighbours >= p.views {
        return Err(NodeError::msg(format!(
            "neighbours = {} needs at least {} views per scene (views = {})",
            p.neighbours,
            p.neighbours + 1,
            p.views
        )));
    }
    check_crop(
        (p.width, p.height),
        (p.crop_width, p.crop_height),
        p.augment,
    )
}

pub(crate) struct WorldStream {
    p: WorldStreamParams,
    crop: (u32, u32),
    items: Vec<ItemKey>,
    skipped: AtomicUsize,
}

/// Why a drawn sample was not used.
#[derive(Debug, PartialEq)]
pub(crate) enum Skip {
    Neighbours(usize),
    Sky(f64),
    Inside(f64),
}

impl std::fmt::Display for Skip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Skip::Neighbours(n) => write!(
                f,
                "only {n} views overlap the reference with a usable baseline"
            ),
            Skip::Sky(v) => write!(
                f,
                "the reference sees a surface in only {:.0} % of its pixels",
                v * 100.0
            ),
            Skip::Inside(b) => write!(
                f,
                "{:.0} % back-facing pixels: the camera is inside or under an object",
                b * 100.0
            ),
        }
    }
}

impl WorldStream {
    /// Draw attempt `attempt` of sample `k`.
    fn attempt(
        &self,
        k: usize,
        attempt: u64,
    ) -> Result<Result<(ViewSet, Arc<DepthMap>), Skip>, NodeError> {
        let p = &self.p;
        let mut rng = SplitMix64::new(mix64(
            (p.seed as u64)
                ^ mix64(k as u64 ^ 0x0077_6F72_6C64)
                ^ attempt.wrapping_mul(0x9E37_79B9),
        ));
        let kind = p.kinds[(rng.next_u64() % p.kinds.len() as u64) as usize];
        let world = World::generate(kind, rng.next_u64(), p.views, p.width, p.height);
        let reference = (rng.next_u64() % p.views as u64) as usize;
        let window = ScaleCrop::draw(&mut rng, (p.width, p.height), self.crop, p.augment);
        // Neighbours as the crops see the scene: overlap within the window.
        let cropped: Vec<_> = world.cameras.iter().map(|c| window.apply(c)).collect();
        let scores = world.neighbour_scores(&cropped, reference);
        if scores.len() < p.neighbours {
            return Ok(Err(Skip::Neighbours(scores.len())));
        }
        let gain =
            world.exposure(&world.cameras[reference]) * 2f64.powf(rng.range(-0.4, 0.4)) as f32;
        let render = |i: usize| {
            let sensor = Sensor::draw(world.seed, i, gain, p.photometric);
            world
                .render(i, cropped[i].clone(), &sensor, p.supersample)
                .ok_or_else(|| {
                    NodeError::msg(format!("world sample {k}: camera {i} has no inverse pose"))
                })
        };
        let (ref_view, stats) = render(reference)?;
        if stats.valid < MIN_VALID {
            return Ok(Err(Skip::Sky(stats.valid)));
        }
        if stats.back_facing > MAX_BACK_FACING {
            return Ok(Err(Skip::Inside(stats.back_facing)));
        }
        let neighbours = scores[..p.neighbours]
            .iter()
            .map(|&(j, _)| render(j).map(|(v, _)| Arc::new(v)))
            .collect::<Result<Vec<_>, _>>()?;
        let depth = ref_view
            .gt_depth
            .clone()
            .ok_or_else(|| NodeError::msg("world view without depth (implementation error)"))?;
        let scale = item_scale(p.scale, &ref_view);
        Ok(Ok((
            ViewSet {
                reference: Arc::new(ref_view),
                neighbours,
                scale,
            },
            depth,
        )))
    }

    /// The stream with its defaults but `set` (another source mixing world
    /// samples into its own).
    pub(crate) fn with(set: &[(&str, mvsflow_core::ParamValue)]) -> Result<Self, NodeError> {
        let params = crate::io::view_select::with_defaults(&WorldStreamParams::specs(), set);
        let p = WorldStreamParams::from_params(&params)?;
        let crop = checked_crop(&p)?;
        Ok(WorldStream {
            p,
            crop,
            items: Vec::new(),
            skipped: AtomicUsize::new(0),
        })
    }

    /// Sample `k`: the first usable draw (degenerate draws are redrawn and
    /// counted in the log).
    pub(crate) fn sample(&self, k: usize) -> Result<(ViewSet, Arc<DepthMap>), NodeError> {
        for attempt in 0..ATTEMPTS {
            match self.attempt(k, attempt)? {
                Ok(sample) => return Ok(sample),
                Err(why) => {
                    let total = self.skipped.fetch_add(1, Ordering::Relaxed) + 1;
                    tracing::info!(
                        "world sample {k}: draw {attempt} skipped ({why}); {total} skipped in this run"
                    );
                }
            }
        }
        Err(NodeError::msg(format!(
            "world sample {k}: no usable scene in {ATTEMPTS} draws (kinds {:?}, {} views, {} neighbours); allow more views or fewer neighbours",
            self.p.kinds, self.p.views, self.p.neighbours
        )))
    }
}

/// The first usable draw of sample `k` for a stream with `params` (tests,
/// benchmarks): the views and the number of redraws it took.
pub fn sample_for(params: &Params, k: usize) -> Result<(ViewSet, usize), NodeError> {
    let p = WorldStreamParams::from_params(params)?;
    let crop = checked_crop(&p)?;
    let stream = WorldStream {
        p,
        crop,
        items: Vec::new(),
        skipped: AtomicUsize::new(0),
    };
    let (views, _) = stream.sample(k)?;
    Ok((views, stream.skipped.load(Ordering::Relaxed)))
}

impl SourceNode for WorldStream {
    fn items(&self) -> &[ItemKey] {
        &self.items
    }

    fn load(&self, _ctx: &RunCtx, item: &ItemKey) -> Result<Outputs, NodeError> {
        let (views, depth) = self.sample(item.index)?;
        Ok(Outputs::new().with(VIEWS, views).with_arc(DEPTH, depth))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::view_select::testing::params;
    use mvsflow_core::ParamValue;

    fn small(set: &[(&str, ParamValue)]) -> Params {
        let mut all = vec![
            ("width", ParamValue::Int(96)),
            ("height", ParamValue::Int(72)),
            ("crop_width", ParamValue::Int(64)),
            ("crop_height", ParamValue::Int(48)),
            ("supersample", ParamValue::Int(1)),
        ];
        all.extend(set.iter().cloned());
        params(&Factory.descriptor(), &all)
    }

    #[test]
    fn samples_are_cropped_deterministic_and_usable() {
        for kind in ["table", "facade", "room", "terrain"] {
            let p = small(&[("kinds", ParamValue::StrList(vec![kind.into()]))]);
            let (a, _) = sample_for(&p, 3).unwrap();
            let (b, _) = sample_for(&p, 3).unwrap();
            assert_eq!(
                a.reference.image, b.reference.image,
                "{kind}: deterministic"
            );
            assert_eq!(a.neighbours.len(), 2, "{kind}");
            for v in std::iter::once(&a.reference).chain(&a.neighbours) {
                assert_eq!(
                    (v.image.width(), v.image.height()),
                    (64, 48),
                    "{kind}: the crop"
                );
            }
            let d = a.reference.gt_depth.as_ref().unwrap();
            let valid = d.data.iter().filter(|&&z| z > 0.0).count() as f64 / d.data.len() as f64;
            assert!(
                valid >= MIN_VALID,
                "{kind}: the reference sees surfaces ({valid})"
            );
            assert!(a.scale.is_finite() && a.scale > 0.0);
            let (c, _) = sample_for(&p, 4).unwrap();
            assert_ne!(
                a.reference.image, c.reference.image,
                "{kind}: a new scene per sample"
            );
        }
    }

    #[test]
    fn bad_settings_are_refused_with_the_fix() {
        let build = |set: &[(&str, ParamValue)]| match sample_for(&small(set), 0) {
            Ok(_) => String::new(),
            Err(e) => e.to_string(),
        };
        assert!(
            build(&[
                ("views", ParamValue::Int(2)),
                ("neighbours", ParamValue::Int(2))
            ])
            .contains("at least 3 views")
        );
        assert!(build(&[("crop_width", ParamValue::Int(60))]).contains("multiples of 8"));
        assert!(build(&[("kinds", ParamValue::StrList(vec![]))]).contains("kinds is empty"));
        assert_eq!(build(&[]), "");
    }

    #[test]
    fn skip_reasons_say_what_was_wrong() {
        assert!(Skip::Sky(0.1).to_string().contains("10 %"));
        assert!(Skip::Inside(0.3).to_string().contains("inside"));
        assert!(Skip::Neighbours(1).to_string().contains("only 1 views"));
    }
}
