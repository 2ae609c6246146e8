//! Point clouds as the evaluators see them: f64 points without non-finite
//! coordinates, decimation to a spacing (DTU's radius rule, Open3D's voxel
//! mean) and nearest-neighbour distances. Shared by `eval.pointcloud` and
//! the Tanks and Temples alignment (`eval::tnt`).

use std::collections::HashMap;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use mvsflow_core::NodeError;
use rayon::prelude::*;
use serde::Serialize;

use crate::scene::PointCloud;

pub type Point = [f64; 3];

mvsflow_core::param_enum! {
    #[derive(Serialize)]
    #[serde(rename_all = "snake_case")]
    pub enum Decimation {
        /// Keep a point unless a kept one is closer than the spacing (DTU).
        Radius = "radius",
        /// One mean point per voxel of side the spacing (Open3D, T&T).
        Voxel = "voxel",
    }
}

/// The voxel of side `side` that holds `p`.
pub fn voxel_of(p: &Point, side: f64) -> [i64; 3] {
    [
        (p[0] / side).floor() as i64,
        (p[1] / side).floor() as i64,
        (p[2] / side).floor() as i64,
    ]
}

/// Points of `cloud` as f64, without those with a non-finite coordinate;
/// returns the points and how many were dropped.
pub fn finite_points(cloud: &PointCloud) -> (Vec<Point>, usize) {
    let pts: Vec<Point> = cloud
        .positions
        .iter()
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
        .collect();
    let dropped = cloud.len() - pts.len();
    (pts, dropped)
}

/// Decimate to `spacing` (module docs, step 2); `spacing <= 0` returns the
/// points unchanged.
pub fn decimate(points: &[Point], spacing: f64, how: Decimation) -> Vec<Point> {
    // NaN counts as "off" too.
    if spacing.is_nan() || spacing <= 0.0 {
        return points.to_vec();
    }
    match how {
        Decimation::Radius => {
            let r2 = spacing * spacing;
            let mut grid: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
            let mut kept: Vec<Point> = Vec::new();
            for p in points {
                let c = voxel_of(p, spacing);
                // A kept point closer than `spacing` lies in one of the 27
                // cells around p's cell (cells have side `spacing`).
                let mut near = false;
                'cells: for dx in -1..=1 {
                    for dy in -1..=1 {
                        for dz in -1..=1 {
                            let Some(ids) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) else {
                                continue;
                            };
                            for &i in ids {
                                let q = &kept[i as usize];
                                let d2 = (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>();
                                if d2 < r2 {
                                    near = true;
                                    break 'cells;
                                }
                            }
                        }
                    }
                }
                if !near {
                    grid.entry(c).or_default().push(kept.len() as u32);
                    kept.push(*p);
                }
            }
            kept
        }
        Decimation::Voxel => {
            let mut sums: HashMap<[i64; 3], ([f64; 3], usize)> = HashMap::new();
            for p in points {
                let e = sums.entry(voxel_of(p, spacing)).or_insert(([0.0; 3], 0));
                for (sum, x) in e.0.iter_mut().zip(p) {
                    *sum += x;
                }
                e.1 += 1;
            }
            let mut cells: Vec<_> = sums.into_iter().collect();
            cells.sort_unstable_by_key(|(key, _)| *key);
            cells
                .into_iter()
                .map(|(_, (s, n))| [s[0] / n as f64, s[1] / n as f64, s[2] / n as f64])
                .collect()
        }
    }
}

/// Distance from each query to its nearest reference point (KD-tree,
/// queries in parallel); `+inf` for every query when `reference` is empty.
pub fn nearest_distances(queries: &[Point], reference: &[Point]) -> Result<Vec<f64>, NodeError> {
    if reference.is_empty() {
        return Ok(vec![f64::INFINITY; queries.len()]);
    }
    if u32::try_from(reference.len()).is_err() {
        return Err(NodeError::msg(format!(
            "a cloud of {} points is more than the KD-tree holds (2^32)",
            reference.len()
        )));
    }
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(reference)
        .map_err(|e| NodeError::msg(format!("cannot build the KD-tree: {e:?}")))?;
    Ok(queries
        .par_iter()
        .map(|q| {
            tree.query(q)
                .nearest_one::<SquaredEuclidean<f64>>()
                .execute()
                .distance
                .sqrt()
        })
        .collect())
}
