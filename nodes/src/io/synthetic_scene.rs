//! `io.synthetic_scene`: one procedural scene (`crate::synthetic`) with
//! exact ground-truth depth, one item per camera.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, Weak};

use mvsflow_core::{
    BuildCtx, ItemKey, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs, Params,
    Port, RunCtx, SourceNode,
};

use crate::scene::{DepthMap, View, ViewSet};
use crate::synthetic::{SceneParams, SyntheticScene, auto_scale, view_name};

const VIEWS: Port<ViewSet> = Port::new(
    "views",
    "Reference view and its neighbours (scene scale per `scale`)",
);
const DEPTH: Port<DepthMap> = Port::new("depth", "Exact ground-truth depth of the reference view");

mvsflow_core::node_params! {
    /// Parameters of `io.synthetic_scene`.
    pub struct SyntheticSceneParams {
        /// Image width in pixels
        pub width: u32 = 160, in [16, 4096];
        /// Image height in pixels
        pub height: u32 = 120, in [16, 4096];
        /// Number of cameras on the arc
        pub views: usize = 5, in [2, 256];
        /// Neighbours per reference view, nearest by viewing angle
        pub neighbours: usize = 4, in [1, 255];
        /// Seed of object placement, textures and noise (negative seeds wrap)
        pub seed: i64 = 0;
        /// Gaussian image noise, std in 8-bit levels
        pub noise: f64 = 0.0, in [0.0, 64.0];
        /// Boxes and spheres on the ground
        pub objects: usize = 4, in [0, 32];
        /// Scene scale s: auto = 425 / nearest depth of the reference view (the network sees depths >= 400 like DTU's mm); unit = 1
        pub scale: SceneScale = SceneScale::Auto;
    }
}

mvsflow_core::param_enum! {
    /// The scene scale `s` of a synthetic item.
    pub enum SceneScale {
        /// `425 / nearest depth` of the reference view ([`auto_scale`]).
        Auto = "auto",
        Unit = "unit",
    }
}

impl SyntheticSceneParams {
    /// The scene these parameters describe.
    pub fn scene(&self) -> SceneParams {
        SceneParams {
            width: self.width,
            height: self.height,
            views: self.views.max(1),
            neighbours: self.neighbours,
            seed: self.seed as u64,
            noise: self.noise.max(0.0),
            objects: self.objects,
            ..SceneParams::default()
        }
    }
}

/// The scale of an item whose reference view is `reference`.
pub fn item_scale(rule: SceneScale, reference: &View) -> f64 {
    match rule {
        SceneScale::Unit => 1.0,
        SceneScale::Auto => auto_scale(reference),
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.synthetic_scene",
            NodeKind::Source,
            "Procedural textured scene with exact ground-truth depth (test fixture)",
        )
        .output(VIEWS.spec())
        .output(DEPTH.spec())
        .params(SyntheticSceneParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = SyntheticSceneParams::from_params(params)?;
        let scene = SyntheticScene::new(p.scene());
        let items = (0..scene.cameras.len())
            .map(|i| ItemKey::new(i, view_name(i)))
            .collect();
        Ok(NodeImpl::Source(Box::new(SyntheticSource {
            scene,
            items,
            cache: Mutex::new(HashMap::new()),
            scale: p.scale,
        })))
    }
}

struct SyntheticSource {
    scene: SyntheticScene,
    items: Vec<ItemKey>,
    /// Each view is rendered once while any item still holds it; a view is
    /// the reference of one item and the neighbour of several.
    cache: Mutex<HashMap<usize, Weak<View>>>,
    scale: SceneScale,
}

impl SyntheticSource {
    fn view(&self, index: usize) -> Result<Arc<View>, NodeError> {
        // A poisoned lock only means a panic elsewhere; the map stays valid.
        let cached = {
            let cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
            cache.get(&index).and_then(Weak::upgrade)
        };
        if let Some(v) = cached {
            return Ok(v);
        }
        // Render outside the lock so items render their views in parallel;
        // two items racing for one view render it twice, identically, and
        // the first one stored wins so all items share it.
        let view = Arc::new(
            self.scene
                .render(index)
                .ok_or_else(|| NodeError::msg(format!("synthetic scene has no view {index}")))?,
        );
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(existing) = cache.get(&index).and_then(Weak::upgrade) {
            return Ok(existing);
        }
        cache.insert(index, Arc::downgrade(&view));
        Ok(view)
    }
}

impl SourceNode for SyntheticSource {
    fn items(&self) -> &[ItemKey] {
        &self.items
    }

    fn load(&self, _ctx: &RunCtx, item: &ItemKey) -> Result<Outputs, NodeError> {
        let neighbour_ids =
            self.scene.neighbours.get(item.index).ok_or_else(|| {
                NodeError::msg(format!("synthetic scene has no view {}", item.index))
            })?;
        let reference = self.view(item.index)?;
        let neighbours = neighbour_ids
            .iter()
            .map(|&j| self.view(j))
            .collect::<Result<Vec<_>, _>>()?;
        let depth = reference
            .gt_depth
            .clone()
            .ok_or_else(|| NodeError::msg("synthetic view without depth (implementation error)"))?;
        let scale = item_scale(self.scale, &reference);
        Ok(Outputs::new()
            .with(
                VIEWS,
                ViewSet {
                    reference,
                    neighbours,
                    scale,
                },
            )
            .with_arc(DEPTH, depth))
    }
}
