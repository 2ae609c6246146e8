//! Tanks and Temples evaluation inputs: the alignment of a reconstruction
//! to the ground truth (`<scene>_trans.txt`, a 4x4 matrix in text) and the
//! crop volume (`<scene>.json`, an Open3D `SelectionPolygonVolume`: a
//! polygon in two axes, a range along the orthogonal one). As the T&T
//! script does, the prediction is aligned first, then both clouds are
//! cropped, before decimation and distances. (The script's ICP refinement
//! of the alignment is not reproduced: give the refined matrix.)

use std::path::Path;

use mvsflow_core::NodeError;

use crate::eval::pointcloud::Point;

/// A 4x4 transform, row-major, applied as `T · [x y z 1]`.
pub type Alignment = [[f64; 4]; 4];

/// Read a 4x4 matrix: 16 numbers separated by whitespace (or commas), row
/// by row, as `numpy.loadtxt` reads the T&T `_trans.txt` files.
pub fn read_alignment(path: &Path) -> Result<Alignment, NodeError> {
    let text = std::fs::read_to_string(path).map_err(|e| NodeError::io(path, e))?;
    let mut nums = Vec::with_capacity(16);
    for (line_no, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("");
        for tok in line.split(|c: char| c.is_whitespace() || c == ',') {
            if tok.is_empty() {
                continue;
            }
            let x: f64 = tok.parse().map_err(|_| {
                NodeError::at_line(path, line_no + 1, format!("`{tok}` is not a number"))
            })?;
            if !x.is_finite() {
                return Err(NodeError::at_line(
                    path,
                    line_no + 1,
                    format!("{x} is not finite"),
                ));
            }
            nums.push(x);
        }
    }
    if nums.len() != 16 {
        return Err(NodeError::file(
            path,
            format!(
                "an alignment is a 4x4 matrix (16 numbers), found {}",
                nums.len()
            ),
        ));
    }
    let mut t = [[0.0; 4]; 4];
    for (i, x) in nums.into_iter().enumerate() {
        t[i / 4][i % 4] = x;
    }
    if t[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(NodeError::file(
            path,
            format!("the last row of an alignment is 0 0 0 1, found {:?}", t[3]),
        ));
    }
    Ok(t)
}

pub fn apply(t: &Alignment, p: &Point) -> Point {
    let mut q = [0.0; 3];
    for (r, out) in q.iter_mut().enumerate() {
        *out = t[r][0] * p[0] + t[r][1] * p[1] + t[r][2] * p[2] + t[r][3];
    }
    q
}

/// Open3D's `SelectionPolygonVolume`: points whose `orthogonal_axis`
/// coordinate lies in `[axis_min, axis_max]` and whose other two
/// coordinates lie inside the polygon (even-odd rule).
#[derive(Clone, Debug, PartialEq)]
pub struct CropVolume {
    /// 0, 1 or 2 (x, y, z).
    pub axis: usize,
    pub axis_min: f64,
    pub axis_max: f64,
    /// The polygon's vertices in the two other axes, in axis order.
    pub polygon: Vec<[f64; 2]>,
}

impl CropVolume {
    pub fn read(path: &Path) -> Result<CropVolume, NodeError> {
        let text = std::fs::read_to_string(path).map_err(|e| NodeError::io(path, e))?;
        let json: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| NodeError::at_line(path, e.line(), format!("not JSON: {e}")))?;
        let bad = |what: &str| {
            NodeError::file(
                path,
                format!("an Open3D SelectionPolygonVolume needs {what}"),
            )
        };
        let axis = match json["orthogonal_axis"]
            .as_str()
            .map(str::to_ascii_uppercase)
        {
            Some(a) if a == "X" => 0,
            Some(a) if a == "Y" => 1,
            Some(a) if a == "Z" => 2,
            _ => return Err(bad("`orthogonal_axis` \"X\", \"Y\" or \"Z\"")),
        };
        let num = |k: &str| {
            json[k]
                .as_f64()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(&format!("a number `{k}`")))
        };
        let (axis_min, axis_max) = (num("axis_min")?, num("axis_max")?);
        if axis_min > axis_max {
            return Err(NodeError::file(
                path,
                format!("axis_min {axis_min} exceeds axis_max {axis_max}"),
            ));
        }
        let others: Vec<usize> = (0..3).filter(|&a| a != axis).collect();
        let polygon = json["bounding_polygon"]
            .as_array()
            .ok_or_else(|| bad("`bounding_polygon`, a list of [x, y, z] vertices"))?
            .iter()
            .map(|v| {
                let c: Option<Vec<f64>> = v
                    .as_array()
                    .map(|a| a.iter().filter_map(serde_json::Value::as_f64).collect());
                match c {
                    Some(c) if c.len() == 3 => Ok([c[others[0]], c[others[1]]]),
                    _ => Err(bad("`bounding_polygon` vertices of 3 numbers each")),
                }
            })
            .collect::<Result<Vec<_>, _>>()?;
        if polygon.len() < 3 {
            return Err(NodeError::file(
                path,
                format!(
                    "`bounding_polygon` has {} vertices, a polygon needs 3",
                    polygon.len()
                ),
            ));
        }
        Ok(CropVolume {
            axis,
            axis_min,
            axis_max,
            polygon,
        })
    }

    pub fn contains(&self, p: &Point) -> bool {
        let h = p[self.axis];
        if !(h >= self.axis_min && h <= self.axis_max) {
            return false;
        }
        let others: Vec<usize> = (0..3).filter(|&a| a != self.axis).collect();
        let (x, y) = (p[others[0]], p[others[1]]);
        let mut inside = false;
        let n = self.polygon.len();
        for i in 0..n {
            let (a, b) = (self.polygon[i], self.polygon[(i + n - 1) % n]);
            if (a[1] > y) != (b[1] > y) && x < (b[0] - a[0]) * (y - a[1]) / (b[1] - a[1]) + a[0] {
                inside = !inside;
            }
        }
        inside
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_files_are_read_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("Barn_trans.txt");
        std::fs::write(&p, "0 -1 0 1\n1 0 0 2\n0 0 1 3\n0 0 0 1\n").unwrap();
        let t = read_alignment(&p).unwrap();
        assert_eq!(apply(&t, &[1.0, 0.0, 0.0]), [1.0, 3.0, 3.0]);
        std::fs::write(&p, "1 0 0 0\n0 1 0 0\n0 0 1 0\n").unwrap();
        let e = read_alignment(&p).unwrap_err().to_string();
        assert!(
            e.contains("Barn_trans.txt") && e.contains("16 numbers), found 12"),
            "{e}"
        );
        std::fs::write(&p, "1 0 0 0\n0 1 x 0\n0 0 1 0\n0 0 0 1\n").unwrap();
        let e = read_alignment(&p).unwrap_err().to_string();
        assert!(
            e.contains("Barn_trans.txt:2") && e.contains("`x` is not a number"),
            "{e}"
        );
        std::fs::write(&p, "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n").unwrap();
        assert!(
            read_alignment(&p)
                .unwrap_err()
                .to_string()
                .contains("last row")
        );
    }

    #[test]
    fn crop_volume_selects_inside_the_polygon_and_range() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("Barn.json");
        // An L-shaped polygon in x/y, z in [0, 1].
        std::fs::write(
            &p,
            r#"{"class_name": "SelectionPolygonVolume", "orthogonal_axis": "Z",
                "axis_min": 0.0, "axis_max": 1.0, "version_major": 1, "version_minor": 0,
                "bounding_polygon": [[0,0,0],[2,0,0],[2,1,0],[1,1,0],[1,2,0],[0,2,0]]}"#,
        )
        .unwrap();
        let c = CropVolume::read(&p).unwrap();
        assert!(c.contains(&[0.5, 0.5, 0.5]));
        assert!(c.contains(&[1.5, 0.5, 1.0]));
        assert!(c.contains(&[0.5, 1.5, 0.0]));
        assert!(!c.contains(&[1.5, 1.5, 0.5]), "the notch of the L");
        assert!(!c.contains(&[0.5, 0.5, 1.5]), "above the range");
        assert!(!c.contains(&[-0.1, 0.5, 0.5]));
        assert!(!c.contains(&[f64::NAN, 0.5, 0.5]));

        std::fs::write(
            &p,
            r#"{"orthogonal_axis": "Z", "axis_min": 0, "axis_max": 1}"#,
        )
        .unwrap();
        let e = CropVolume::read(&p).unwrap_err().to_string();
        assert!(
            e.contains("Barn.json") && e.contains("`bounding_polygon`"),
            "{e}"
        );
        std::fs::write(&p, "{").unwrap();
        assert!(
            CropVolume::read(&p)
                .unwrap_err()
                .to_string()
                .contains("not JSON")
        );
    }
}
