//! Which points are scored: the observation mask (box, DTU ObsMask grid, voxels of a mask cloud) and DTU's table plane.

use super::*;

/// Which prediction points are scored (DTU's observation mask).
#[derive(Clone, Debug, Default)]
pub struct ObservationMask {
    /// Inclusive axis-aligned box (min, max).
    pub bounds: Option<(Point, Point)>,
    /// Occupied voxels of side `voxel`; a point counts when its voxel is one.
    pub voxels: Option<VoxelSet>,
    /// DTU's `ObsMask{scan}_10.mat` grid.
    pub grid: Option<ObsGrid>,
}

/// DTU's observation mask: a logical 3-D grid `ObsMask` of voxels of side
/// `Res` from the corner `BB(1,:)`. As the DTU evaluation
/// (`BaseEvalMain_web.m`) indexes it, a point p is inside when
/// `round((p - BB(1,:)) / Res) + 1` is a true voxel (MATLAB `round`: half
/// away from zero; 1-based, column-major).
#[derive(Clone, Debug)]
pub struct ObsGrid {
    pub dims: [usize; 3],
    pub origin: Point,
    pub res: f64,
    /// Column-major, x fastest.
    pub occupied: Vec<bool>,
}

impl ObsGrid {
    /// Read `ObsMask`, `BB` and `Res` from a DTU MAT file.
    pub fn from_mat(path: &Path) -> Result<ObsGrid, NodeError> {
        let arrays = crate::formats::matlab::read_mat(path)?;
        let find = |name: &str| {
            crate::formats::matlab::variable(
                &arrays,
                path,
                name,
                "a DTU observation mask holds ObsMask, BB and Res",
            )
        };
        let (mask, bb, res) = (find("ObsMask")?, find("BB")?, find("Res")?);
        let bad = |m: String| NodeError::file(path, m);
        let dims: [usize; 3] = match mask.dims[..] {
            [x, y, z] => [x, y, z],
            [x, y] => [x, y, 1],
            _ => return Err(bad(format!("`ObsMask` is {:?}, expected 3-D", mask.dims))),
        };
        if bb.data.len() != 6 || bb.dims.first() != Some(&2) {
            return Err(bad(format!("`BB` is {:?}, expected 2x3", bb.dims)));
        }
        let res = match res.data.len() {
            1 => res.data.get(0),
            n => return Err(bad(format!("`Res` holds {n} numbers, expected 1"))),
        };
        if !(res.is_finite() && res > 0.0) {
            return Err(bad(format!(
                "`Res` = {res}, expected a positive voxel size"
            )));
        }
        // BB(1, :) is the minimum corner: elements 0, 2, 4 column-major.
        let origin = [bb.data.get(0), bb.data.get(2), bb.data.get(4)];
        if origin.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("`BB` has a non-finite corner {origin:?}")));
        }
        let occupied = (0..mask.data.len())
            .map(|i| mask.data.get(i) != 0.0)
            .collect();
        Ok(ObsGrid {
            dims,
            origin,
            res,
            occupied,
        })
    }

    pub fn contains(&self, p: &Point) -> bool {
        let mut idx = [0usize; 3];
        for a in 0..3 {
            // f64::round is half away from zero, as MATLAB's.
            let v = ((p[a] - self.origin[a]) / self.res).round();
            if !(v >= 0.0 && v < self.dims[a] as f64) {
                return false;
            }
            idx[a] = v as usize;
        }
        self.occupied[idx[0] + self.dims[0] * (idx[1] + self.dims[1] * idx[2])]
    }
}

/// DTU's table plane `P` (`Plane{scan}.mat`): GT points with
/// `P·[x y z 1] > 0` are above it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundPlane(pub [f64; 4]);

impl GroundPlane {
    /// Read the 4-vector `P` from a DTU plane MAT file.
    pub fn from_mat(path: &Path) -> Result<GroundPlane, NodeError> {
        let arrays = crate::formats::matlab::read_mat(path)?;
        let p = crate::formats::matlab::variable(
            &arrays,
            path,
            "P",
            "a DTU plane file holds the 4-vector P",
        )?;
        if p.data.len() != 4 {
            return Err(NodeError::file(
                path,
                format!("`P` is {:?}, expected 4 numbers", p.dims),
            ));
        }
        let plane = [p.data.get(0), p.data.get(1), p.data.get(2), p.data.get(3)];
        if plane.iter().any(|v| !v.is_finite()) || plane[..3].iter().all(|v| *v == 0.0) {
            return Err(NodeError::file(
                path,
                format!("`P` = {plane:?} is not a plane"),
            ));
        }
        Ok(GroundPlane(plane))
    }

    pub fn above(&self, p: &Point) -> bool {
        let [a, b, c, d] = self.0;
        a * p[0] + b * p[1] + c * p[2] + d > 0.0
    }
}

#[derive(Clone, Debug)]
pub struct VoxelSet {
    pub voxel: f64,
    pub occupied: HashSet<[i64; 3]>,
}

impl VoxelSet {
    pub fn from_points(points: &[Point], voxel: f64) -> Self {
        VoxelSet {
            voxel,
            occupied: points.iter().map(|p| voxel_of(p, voxel)).collect(),
        }
    }
}

impl ObservationMask {
    pub fn contains(&self, p: &Point) -> bool {
        if let Some((lo, hi)) = &self.bounds
            && (0..3).any(|i| p[i] < lo[i] || p[i] > hi[i])
        {
            return false;
        }
        if let Some(v) = &self.voxels
            && !v.occupied.contains(&voxel_of(p, v.voxel))
        {
            return false;
        }
        if let Some(g) = &self.grid
            && !g.contains(p)
        {
            return false;
        }
        true
    }

    pub fn is_empty(&self) -> bool {
        self.bounds.is_none() && self.voxels.is_none() && self.grid.is_none()
    }
}
