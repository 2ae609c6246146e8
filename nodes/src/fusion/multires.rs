//! `fusion.multires`: the multi-resolution fusion of CER-MVS (paper Sec. 3.3;
//! reference `multires.py`): the low-resolution depth map (network at
//! rescale 1) is resized bilinearly to the high-resolution map's size
//! (rescale 2) and each pixel takes the high-resolution depth where the two
//! agree within `threshold` relative to the low-resolution depth.

use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};

use crate::fusion::invalid_to_zero;
use crate::fusion::resample::resize_linear;
use crate::scene::DepthMap;

const LOW: Port<DepthMap> = Port::new(
    "low",
    "Depth from the network at rescale 1 (1/4 resolution)",
);
const HIGH: Port<DepthMap> = Port::new(
    "high",
    "Depth from the network at rescale 2 (1/2 resolution)",
);
const DEPTH: Port<DepthMap> = Port::new("depth", "Fused depth at the high-resolution map's size");

/// What [`multires`] computed, with the intermediates the parity test reads.
#[derive(Clone, Debug)]
pub struct Multires {
    /// The fused map, at the high-resolution map's size.
    pub depth: DepthMap,
    /// The low-resolution map resized to that size (OpenCV `INTER_LINEAR`).
    pub low_resized: Vec<f32>,
    /// Where the high-resolution depth was taken.
    pub took_high: Vec<bool>,
}

/// Fuse `low` and `high` (maps of one view at two resolutions): resize
/// `low` to `high`'s size and take `high` where `|low - high| < threshold *
/// low`, else `low` — in f32, as the reference computes it. A 0 ("no depth")
/// in `low` keeps 0. Maps must be clean (no NaN, inf or negative values; see
/// [`invalid_to_zero`]).
pub fn multires(low: &DepthMap, high: &DepthMap, threshold: f32) -> Result<Multires, NodeError> {
    for (what, m) in [("low-resolution", low), ("high-resolution", high)] {
        if m.width == 0 || m.height == 0 || m.data.len() != m.width as usize * m.height as usize {
            return Err(NodeError::msg(format!(
                "the {what} depth map is {}x{} but holds {} values",
                m.width,
                m.height,
                m.data.len()
            )));
        }
    }
    // The two maps must show the same view: equal aspect ratios (up to the
    // rounding of the network's 1/4-resolution sizes).
    let aspect = |m: &DepthMap| m.width as f64 / m.height as f64;
    if (aspect(low) / aspect(high) - 1.0).abs() > 0.05 {
        return Err(NodeError::msg(format!(
            "the low-resolution depth map is {}x{} and the high-resolution one {}x{}: \
             not one view at two resolutions (aspect ratios differ)",
            low.width, low.height, high.width, high.height
        )));
    }
    let (w, h) = (high.width as usize, high.height as usize);
    let low_resized = resize_linear(&low.data, low.width as usize, low.height as usize, w, h);
    let mut depth = DepthMap::new(high.width, high.height);
    let mut took_high = vec![false; w * h];
    for (i, (&l, &hd)) in low_resized.iter().zip(&high.data).enumerate() {
        let take = (l - hd).abs() < threshold * l;
        took_high[i] = take;
        depth.data[i] = if take { hd } else { l };
    }
    Ok(Multires {
        depth,
        low_resized,
        took_high,
    })
}

mvsflow_core::node_params! {
    /// Parameters of `fusion.multires`.
    pub struct MultiresParams {
        /// Take the high-resolution depth where |low - high| < threshold · low (paper t)
        pub threshold: f64 = 0.02, in [0.0, 1.0];
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "fusion.multires",
            NodeKind::Map,
            "Fuse a view's low- and high-resolution depth maps (CER-MVS multi-resolution fusion)",
        )
        .input(LOW.spec())
        .input(HIGH.spec())
        .output(DEPTH.spec())
        .params(MultiresParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = MultiresParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(MultiresNode {
            threshold: p.threshold as f32,
        })))
    }
}

struct MultiresNode {
    threshold: f32,
}

impl MapNode for MultiresNode {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let view = ctx.item.map_or("scene", |k| k.name.as_str());
        let mut clean = Vec::with_capacity(2);
        for port in [LOW, HIGH] {
            let (map, bad) = invalid_to_zero(inputs.get(port)?);
            if bad > 0 {
                tracing::warn!(
                    "{}: view `{view}`: {bad} values of the `{}` depth map are NaN, infinite \
                     or negative; treated as no depth",
                    ctx.node_id,
                    port.name()
                );
            }
            clean.push(map);
        }
        let fused = multires(&clean[0], &clean[1], self.threshold)
            .map_err(|e| NodeError::msg(format!("view `{view}`: {e}")))?;
        Ok(Outputs::new().with(DEPTH, fused.depth))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::parity::{Vectors, check};

    fn map(width: u32, height: u32, data: Vec<f32>) -> DepthMap {
        DepthMap {
            width,
            height,
            data,
        }
    }

    #[test]
    fn takes_high_where_the_two_agree() {
        let low = map(1, 1, vec![100.0]);
        let high = map(2, 2, vec![101.0, 103.0, 99.0, 0.0]);
        let out = multires(&low, &high, 0.02).unwrap();
        assert_eq!((out.depth.width, out.depth.height), (2, 2));
        // 1 % and -1 % agree; 3 % does not; 0 (no high depth) keeps low.
        assert_eq!(out.depth.data, vec![101.0, 100.0, 99.0, 100.0]);
        assert_eq!(out.took_high, vec![true, false, true, false]);
        // No low depth stays no depth.
        let out = multires(&map(1, 1, vec![0.0]), &high, 0.02).unwrap();
        assert!(out.depth.data.iter().all(|d| *d == 0.0));
    }

    #[test]
    fn bad_values_become_no_depth_before_fusion() {
        let low = map(2, 1, vec![f32::NAN, 100.0]);
        let high = map(
            4,
            2,
            vec![100.0, f32::INFINITY, -5.0, 100.5, 100.0, 1.0, 2.0, 100.5],
        );
        let (low, bad_low) = invalid_to_zero(&low);
        let (high, bad_high) = invalid_to_zero(&high);
        assert_eq!((bad_low, bad_high), (1, 2));
        let out = multires(&low, &high, 0.02).unwrap();
        assert!(out.depth.data.iter().all(|d| d.is_finite() && *d >= 0.0));
        // The clean pixel far from the NaN takes the agreeing high depth.
        assert_eq!(out.depth.data[3], 100.5);
    }

    #[test]
    fn mismatched_maps_are_an_error() {
        let err = multires(&map(4, 3, vec![1.0; 12]), &map(8, 3, vec![1.0; 24]), 0.02)
            .unwrap_err()
            .to_string();
        assert!(err.contains("4x3") && err.contains("8x3"), "{err}");
        let err = multires(&map(4, 3, vec![1.0; 11]), &map(8, 6, vec![1.0; 48]), 0.02)
            .unwrap_err()
            .to_string();
        assert!(err.contains("holds 11 values"), "{err}");
    }

    /// `multires.*` of the parity vectors, view by view.
    #[test]
    fn matches_reference_multires() {
        let Some(v) = Vectors::load("fusion") else {
            return;
        };
        let (low, high) = (v.get("multires.im1"), v.get("multires.im2"));
        let (views, lh, lw) = (low.shape[0], low.shape[1], low.shape[2]);
        let (hh, hw) = (high.shape[1], high.shape[2]);
        let (mut resized, mut fused, mut mask) = (vec![], vec![], vec![]);
        for i in 0..views {
            let l = map(
                lw as u32,
                lh as u32,
                low.data[i * lh * lw..(i + 1) * lh * lw].to_vec(),
            );
            let h = map(
                hw as u32,
                hh as u32,
                high.data[i * hh * hw..(i + 1) * hh * hw].to_vec(),
            );
            let out = multires(&l, &h, 0.02).unwrap();
            resized.extend(out.low_resized);
            fused.extend(out.depth.data);
            mask.extend(out.took_high.iter().map(|&b| b as u8 as f32));
        }
        check(
            "multires.im1_resized_cv2",
            &resized,
            v.get("multires.im1_resized_cv2"),
            1e-6,
        );
        let expected = &v.get("multires.mask").data;
        let differ = mask.iter().zip(expected).filter(|(a, b)| a != b).count();
        assert_eq!(differ, 0, "multires.mask: {differ} pixels differ");
        check("multires.out", &fused, v.get("multires.out"), 1e-6);
    }
}
