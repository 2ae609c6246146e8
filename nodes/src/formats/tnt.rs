//! Tanks and Temples evaluation files: the alignment of a reconstruction
//! to the ground truth (`<scene>_trans.txt`, a 4x4 matrix in text) and the
//! crop volume (`<scene>.json`, an Open3D `SelectionPolygonVolume`: a
//! polygon in two axes, a range along the orthogonal one).

use std::path::Path;

super::format_error!(
    /// A T&T alignment or crop file that cannot be read.
    TntError
);

/// A 4x4 transform, row-major, applied as `T · [x y z 1]`.
pub type Alignment = [[f64; 4]; 4];

/// Read a 4x4 matrix: 16 numbers separated by whitespace (or commas), row
/// by row, as `numpy.loadtxt` reads the T&T `_trans.txt` files.
pub fn read_alignment(path: &Path) -> Result<Alignment, TntError> {
    let text = std::fs::read_to_string(path).map_err(|e| TntError::io(path, e))?;
    let mut nums = Vec::with_capacity(16);
    for (line_no, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("");
        for tok in line.split(|c: char| c.is_whitespace() || c == ',') {
            if tok.is_empty() {
                continue;
            }
            let x: f64 = tok.parse().map_err(|_| {
                TntError::at_line(path, line_no + 1, format!("`{tok}` is not a number"))
            })?;
            if !x.is_finite() {
                return Err(TntError::at_line(
                    path,
                    line_no + 1,
                    format!("{x} is not finite"),
                ));
            }
            nums.push(x);
        }
    }
    if nums.len() != 16 {
        return Err(TntError::invalid(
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
        return Err(TntError::invalid(
            path,
            format!("the last row of an alignment is 0 0 0 1, found {:?}", t[3]),
        ));
    }
    Ok(t)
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
    pub fn read(path: &Path) -> Result<CropVolume, TntError> {
        let text = std::fs::read_to_string(path).map_err(|e| TntError::io(path, e))?;
        let json: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| TntError::at_line(path, e.line(), format!("not JSON: {e}")))?;
        let bad = |what: &str| {
            TntError::invalid(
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
            return Err(TntError::invalid(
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
            return Err(TntError::invalid(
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

    pub fn contains(&self, p: &[f64; 3]) -> bool {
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

/// One camera of a trajectory `.log` (the Redwood format the T&T toolbox
/// reads): a metadata line of three integers, then the 4x4 camera-to-world
/// pose, row by row.
#[derive(Clone, Debug, PartialEq)]
pub struct LogPose {
    pub metadata: [i64; 3],
    pub world_from_cam: Alignment,
}

/// Write a trajectory `.log`: per camera `id id 0` (as the toolbox's
/// converters write them), then its camera-to-world pose.
pub fn write_log(w: &mut dyn std::io::Write, poses: &[LogPose]) -> std::io::Result<()> {
    for p in poses {
        let [a, b, c] = p.metadata;
        writeln!(w, "{a} {b} {c}")?;
        for row in &p.world_from_cam {
            let cells: Vec<String> = row.iter().map(|x| format!("{x:.12}")).collect();
            writeln!(w, "{}", cells.join(" "))?;
        }
    }
    Ok(())
}

/// Read a trajectory `.log` (blank lines between entries are allowed).
pub fn read_log(path: &Path) -> Result<Vec<LogPose>, TntError> {
    let text = std::fs::read_to_string(path).map_err(|e| TntError::io(path, e))?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let mut out = Vec::new();
    while let Some((no, meta)) = lines.next() {
        let m: Vec<i64> = meta
            .split_whitespace()
            .map(str::parse)
            .collect::<Result<_, _>>()
            .map_err(|_| TntError::at_line(path, no + 1, format!("`{meta}` is not 3 integers")))?;
        let metadata: [i64; 3] = m
            .try_into()
            .map_err(|_| TntError::at_line(path, no + 1, format!("`{meta}` is not 3 integers")))?;
        let mut pose = [[0.0; 4]; 4];
        for row in &mut pose {
            let Some((no, line)) = lines.next() else {
                return Err(TntError::invalid(
                    path,
                    format!("the pose of camera {metadata:?} ends early"),
                ));
            };
            let nums: Vec<f64> = line
                .split_whitespace()
                .map(str::parse)
                .collect::<Result<_, _>>()
                .map_err(|_| TntError::at_line(path, no + 1, "a pose row is 4 numbers"))?;
            *row = nums
                .try_into()
                .map_err(|_| TntError::at_line(path, no + 1, "a pose row is 4 numbers"))?;
        }
        out.push(LogPose {
            metadata,
            world_from_cam: pose,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod log_tests {
    use super::*;

    #[test]
    fn a_log_reads_back_what_was_written_and_names_a_short_pose() {
        let poses = vec![
            LogPose {
                metadata: [0, 0, 0],
                world_from_cam: [
                    [1.0, 0.0, 0.0, 0.5],
                    [0.0, 0.0, -1.0, 2.25],
                    [0.0, 1.0, 0.0, -3.0],
                    [0.0, 0.0, 0.0, 1.0],
                ],
            },
            LogPose {
                metadata: [7, 7, 0],
                world_from_cam: [
                    [0.0, 1.0, 0.0, 1e-3],
                    [-1.0, 0.0, 0.0, 0.0],
                    [0.0, 0.0, 1.0, 10.0],
                    [0.0, 0.0, 0.0, 1.0],
                ],
            },
        ];
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.log");
        let mut bytes = Vec::new();
        write_log(&mut bytes, &poses).unwrap();
        std::fs::write(&path, &bytes).unwrap();
        assert_eq!(read_log(&path).unwrap(), poses);
        let text = String::from_utf8(bytes).unwrap();
        assert!(
            text.starts_with(
                "0 0 0\n1.000000000000 0.000000000000 0.000000000000 0.500000000000\n"
            )
        );
        let short: String = text.lines().take(8).collect::<Vec<_>>().join("\n");
        std::fs::write(&path, short).unwrap();
        let err = read_log(&path).unwrap_err().to_string();
        assert!(err.contains("ends early"), "{err}");
    }
}
