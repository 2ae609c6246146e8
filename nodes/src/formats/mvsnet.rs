//! The MVSNet scene files (docs/formats.md): `cam.txt` (extrinsic, intrinsic,
//! depth line) and `pair.txt` (ranked neighbours per reference view), and
//! the file-name template of ground-truth depth maps.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::str::FromStr;

use nalgebra::{Matrix3, Matrix4};

/// Hypothesis count MVSNet assumes when a `cam.txt` gives no DEPTH_NUM
/// (its `max_d` default), used to turn DEPTH_INTERVAL into a maximum depth.
const DEFAULT_DEPTH_NUM: f64 = 192.0;

super::format_error!(
    /// A `cam.txt` or `pair.txt` that cannot be read.
    MvsnetError
);

/// `template` with `{id}`, `{id:04}` and `{id:08}` replaced by `id`.
pub fn depth_file(template: &str, id: usize) -> String {
    template
        .replace("{id:08}", &format!("{id:08}"))
        .replace("{id:04}", &format!("{id:04}"))
        .replace("{id}", &id.to_string())
}

/// The contents of one `cam.txt`.
#[derive(Clone, Debug, PartialEq)]
pub struct CamFile {
    pub cam_from_world: Matrix4<f64>,
    pub pixel_from_cam: Matrix3<f64>,
    /// The first number of the depth line (the T&T scale rule reads it).
    pub depth_min: f64,
    pub depth_range: (f64, f64),
}

impl CamFile {
    /// The camera, with width and height 0: a `cam.txt` does not state the
    /// image size (the decoded image does).
    pub fn camera(&self) -> crate::scene::Camera {
        crate::scene::Camera {
            pixel_from_cam: self.pixel_from_cam,
            cam_from_world: self.cam_from_world,
            width: 0,
            height: 0,
        }
    }
}

fn parse_number<T: FromStr>(
    path: &Path,
    line: usize,
    token: &str,
    what: &str,
) -> Result<T, MvsnetError> {
    token
        .parse()
        .map_err(|_| MvsnetError::at_line(path, line, format!("expected {what}, found `{token}`")))
}

/// Parse a `cam.txt`: `extrinsic` + 4x4, `intrinsic` + 3x3, then the depth
/// line `DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]` (docs/formats.md).
///
/// The depth range is read as follows:
/// - 4 numbers: (DEPTH_MIN, DEPTH_MAX), the T&T files.
/// - 3 numbers: DEPTH_MAX = DEPTH_MIN + (DEPTH_NUM - 1) * DEPTH_INTERVAL,
///   MVSNet's `depth_end`.
/// - 2 numbers: ambiguous, as some tools write `DEPTH_MIN DEPTH_MAX`. A
///   second number larger than the first is a maximum: as an interval it
///   would make a 192-plane sweep end beyond 193x its start, which no
///   dataset does. Otherwise it is an interval (DTU: `425 2.5`) and the
///   sweep has MVSNet's default 192 planes.
pub fn parse_cam(path: &Path, text: &str) -> Result<CamFile, MvsnetError> {
    let lines: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty())
        .collect();
    let header = |word: &str| {
        lines.iter().position(|(_, l)| l.eq_ignore_ascii_case(word)).ok_or_else(|| {
            MvsnetError::invalid(path, format!("no `{word}` line (cam.txt layout: `extrinsic`, 4x4, `intrinsic`, 3x3, depth line)"))
        })
    };
    let ext_at = header("extrinsic")?;
    let int_at = header("intrinsic")?;
    if int_at < ext_at {
        return Err(MvsnetError::at_line(
            path,
            lines[int_at].0,
            "`intrinsic` comes before `extrinsic`",
        ));
    }
    let numbers = |range: &[(usize, &str)]| -> Result<Vec<f64>, MvsnetError> {
        let mut out = vec![];
        for &(line, l) in range {
            for tok in l.split_whitespace() {
                out.push(parse_number::<f64>(path, line, tok, "a number")?);
            }
        }
        Ok(out)
    };
    let extrinsic = numbers(&lines[ext_at + 1..int_at])?;
    // The intrinsic matrix is the lines up to 9 numbers (3 lines of 3, or
    // one of 9); the next line is the depth line.
    let mut k_end = int_at + 1;
    let mut intrinsic = vec![];
    while k_end < lines.len() && intrinsic.len() < 9 {
        intrinsic.extend(numbers(&lines[k_end..k_end + 1])?);
        k_end += 1;
    }
    if extrinsic.len() != 16 || intrinsic.len() != 9 {
        let line = if extrinsic.len() != 16 {
            lines[ext_at].0
        } else {
            lines[int_at].0
        };
        return Err(MvsnetError::at_line(
            path,
            line,
            format!(
                "expected 16 extrinsic numbers + 9 intrinsic numbers, found {} + {} = {}",
                extrinsic.len(),
                intrinsic.len(),
                extrinsic.len() + intrinsic.len()
            ),
        ));
    }
    let cam_from_world = Matrix4::from_row_slice(&extrinsic);
    let pixel_from_cam = Matrix3::from_row_slice(&intrinsic);
    check_pose(path, lines[ext_at].0, &cam_from_world)?;
    check_intrinsics(path, lines[int_at].0, &pixel_from_cam)?;

    let Some(&(depth_line, _)) = lines.get(k_end) else {
        let last = lines.last().map_or(1, |(l, _)| *l);
        return Err(MvsnetError::at_line(
            path,
            last,
            "missing the depth line `DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]` after the intrinsic matrix",
        ));
    };
    if let Some(&(extra, _)) = lines.get(k_end + 1) {
        return Err(MvsnetError::at_line(
            path,
            extra,
            "unexpected line after the depth line",
        ));
    }
    let depth = numbers(&lines[k_end..k_end + 1])?;
    let at = |msg: String| MvsnetError::at_line(path, depth_line, msg);
    let (min, max) = match depth[..] {
        [min, second] if second > min => (min, second),
        [min, interval] => (min, min + (DEFAULT_DEPTH_NUM - 1.0) * interval),
        [min, interval, num] => (min, min + (num - 1.0) * interval),
        [min, _, _, max] => (min, max),
        _ => {
            return Err(at(format!(
                "expected 2 to 4 numbers `DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]`, found {}",
                depth.len()
            )));
        }
    };
    if min <= 0.0 || !min.is_finite() {
        return Err(at(format!(
            "DEPTH_MIN must be a positive depth, found {min}"
        )));
    }
    if max <= min || !max.is_finite() {
        return Err(at(format!(
            "the depth range ({min}, {max}) is empty: the maximum must exceed DEPTH_MIN"
        )));
    }
    Ok(CamFile {
        cam_from_world,
        pixel_from_cam,
        depth_min: min,
        depth_range: (min, max),
    })
}

fn check_pose(path: &Path, line: usize, cam_from_world: &Matrix4<f64>) -> Result<(), MvsnetError> {
    if cam_from_world.iter().any(|x| !x.is_finite()) {
        return Err(MvsnetError::at_line(
            path,
            line,
            "extrinsic holds a non-finite number",
        ));
    }
    let last_row = cam_from_world.row(3);
    if (last_row - nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0))
        .abs()
        .max()
        > 1e-6
    {
        return Err(MvsnetError::at_line(
            path,
            line,
            format!(
                "extrinsic last row must be `0 0 0 1`, found `{} {} {} {}`",
                last_row[0], last_row[1], last_row[2], last_row[3]
            ),
        ));
    }
    let rotation = cam_from_world.fixed_view::<3, 3>(0, 0).into_owned();
    let det = rotation.determinant();
    if det.abs() < 1e-9 {
        return Err(MvsnetError::at_line(
            path,
            line,
            format!("extrinsic rotation is singular (det = {det:e}): the pose cannot be inverted"),
        ));
    }
    // Files store 6 or so digits, so a true rotation is orthonormal to ~1e-6;
    // more means a scaled or sheared matrix. Usable, but likely a mistake.
    let off = (rotation * rotation.transpose() - Matrix3::identity())
        .abs()
        .max();
    if off > 1e-3 || det < 0.0 {
        tracing::warn!(
            "{}:{line}: extrinsic rotation is not a proper rotation (det = {det:.4}, |R Rᵀ - I| = {off:.1e})",
            path.display()
        );
    }
    Ok(())
}

fn check_intrinsics(path: &Path, line: usize, k: &Matrix3<f64>) -> Result<(), MvsnetError> {
    let last_row_ok = k[(2, 0)] == 0.0 && k[(2, 1)] == 0.0 && k[(2, 2)] == 1.0;
    // Written so that NaN fails every test.
    let focal_ok = k[(0, 0)] > 0.0 && k[(1, 1)] > 0.0;
    if !last_row_ok || !focal_ok || k[(1, 0)] != 0.0 || k.iter().any(|x| !x.is_finite()) {
        return Err(MvsnetError::at_line(
            path,
            line,
            format!(
                "intrinsic must be `fx s cx / 0 fy cy / 0 0 1` with fx, fy > 0, found `{} {} {} / {} {} {} / {} {} {}`",
                k[(0, 0)],
                k[(0, 1)],
                k[(0, 2)],
                k[(1, 0)],
                k[(1, 1)],
                k[(1, 2)],
                k[(2, 0)],
                k[(2, 1)],
                k[(2, 2)]
            ),
        ));
    }
    Ok(())
}

/// Lengthen every list shorter than `count` with the neighbours of its
/// neighbours: for each neighbour in rank order, that view's own list in
/// rank order, skipping the reference and views already taken.
pub fn extend_neighbours(entries: &mut [PairEntry], count: usize) {
    let lists: BTreeMap<usize, Vec<(usize, f64)>> = entries
        .iter()
        .map(|e| (e.reference, e.neighbours.clone()))
        .collect();
    for e in entries.iter_mut() {
        let first: Vec<(usize, f64)> = e.neighbours.clone();
        for (j, _) in first {
            if e.neighbours.len() >= count {
                break;
            }
            for &(k, score) in lists.get(&j).into_iter().flatten() {
                if e.neighbours.len() >= count {
                    break;
                }
                if k != e.reference && !e.neighbours.iter().any(|(id, _)| *id == k) {
                    e.neighbours.push((k, score));
                }
            }
        }
    }
}

/// One reference view of `pair.txt` with its ranked neighbours.
#[derive(Clone, Debug, PartialEq)]
pub struct PairEntry {
    pub reference: usize,
    /// Line of the reference id; the neighbour list is on the next line.
    pub line: usize,
    /// (view id, score), best first.
    pub neighbours: Vec<(usize, f64)>,
}

/// Parse `pair.txt`: `N`, then per reference view a line `ref_id` and a line
/// `K id0 score0 id1 score1 ...`. Blank lines are ignored.
pub fn parse_pair(path: &Path, text: &str) -> Result<Vec<PairEntry>, MvsnetError> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    let Some((first, count)) = lines.next() else {
        return Err(MvsnetError::invalid(
            path,
            "empty file; expected the view count N on line 1",
        ));
    };
    let count: usize = parse_number(path, first, count, "the view count N")?;
    let mut entries: Vec<PairEntry> = Vec::with_capacity(count.min(text.len()));
    let mut seen: HashMap<usize, usize> = HashMap::new();
    let mut last_line = first;
    while let Some((line, l)) = lines.next() {
        if entries.len() == count {
            return Err(MvsnetError::at_line(
                path,
                line,
                format!("line 1 declares {count} views, but more follow"),
            ));
        }
        let reference: usize = match l.split_whitespace().collect::<Vec<_>>()[..] {
            [id] => parse_number(path, line, id, "a reference view id")?,
            ref toks => {
                return Err(MvsnetError::at_line(
                    path,
                    line,
                    format!(
                        "expected one reference view id, found {} numbers",
                        toks.len()
                    ),
                ));
            }
        };
        if let Some(first) = seen.insert(reference, line) {
            return Err(MvsnetError::at_line(
                path,
                line,
                format!("view {reference} is listed twice (first on line {first})"),
            ));
        }
        let Some((nline, nl)) = lines.next() else {
            return Err(MvsnetError::at_line(
                path,
                line,
                format!("view {reference} has no neighbour line `K id0 score0 ...`"),
            ));
        };
        last_line = nline;
        // Blank lines were filtered out, so the line has a first token.
        let toks: Vec<&str> = nl.split_whitespace().collect();
        let k: usize = parse_number(path, nline, toks[0], "the neighbour count K")?;
        let expected = k.saturating_mul(2).saturating_add(1);
        if toks.len() != expected {
            return Err(MvsnetError::at_line(
                path,
                nline,
                format!(
                    "expected 1 + 2 x {k} = {expected} numbers (K = {k}, then K pairs `id score`), found {}",
                    toks.len()
                ),
            ));
        }
        let mut neighbours = Vec::with_capacity(k);
        for pair in toks[1..].chunks_exact(2) {
            let id: usize = parse_number(path, nline, pair[0], "a neighbour view id")?;
            let score: f64 = parse_number(path, nline, pair[1], "a score")?;
            neighbours.push((id, score));
        }
        entries.push(PairEntry {
            reference,
            line,
            neighbours,
        });
    }
    if entries.len() != count {
        return Err(MvsnetError::at_line(
            path,
            last_line,
            format!(
                "line 1 declares {count} views, but the file lists {}",
                entries.len()
            ),
        ));
    }
    Ok(entries)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neighbours_of_neighbours_fill_short_lists() {
        let entry = |reference: usize, ids: &[usize]| PairEntry {
            reference,
            line: 0,
            neighbours: ids.iter().map(|&i| (i, 1.0)).collect(),
        };
        let mut e = vec![
            entry(0, &[1, 2]),
            entry(1, &[0, 3, 2]),
            entry(2, &[4, 1]),
            entry(3, &[1]),
        ];
        extend_neighbours(&mut e, 4);
        let ids = |x: &PairEntry| x.neighbours.iter().map(|n| n.0).collect::<Vec<_>>();
        // 0: own [1, 2], then 1's list without 0 and 2 -> 3, then 2's -> 4.
        assert_eq!(ids(&e[0]), vec![1, 2, 3, 4]);
        // 3: own [1], then 1's list: 0, (3 is itself), 2.
        assert_eq!(ids(&e[3]), vec![1, 0, 2]);
        // Lists already long enough are unchanged.
        let before = ids(&e[1]);
        extend_neighbours(&mut e, 2);
        assert_eq!(ids(&e[1]), before);
    }

    #[test]
    fn malformed_pair_files() {
        let p = Path::new("pair.txt");
        let e = |text: &str| parse_pair(p, text).unwrap_err().to_string();
        assert_eq!(
            e("2\n0\n2 1 3.0\n1\n1 0 2.0\n"),
            "pair.txt:3: expected 1 + 2 x 2 = 5 numbers (K = 2, then K pairs `id score`), found 3"
        );
        assert_eq!(
            e("3\n0\n1 1 3.0\n1\n1 0 2.0\n"),
            "pair.txt:5: line 1 declares 3 views, but the file lists 2"
        );
        assert_eq!(
            e("1\n0\n1 1 3.0\n1\n1 0 2.0\n"),
            "pair.txt:4: line 1 declares 1 views, but more follow"
        );
        assert_eq!(
            e("2\n0\n1 1 3.0\n0\n1 1 2.0\n"),
            "pair.txt:4: view 0 is listed twice (first on line 2)"
        );
        assert_eq!(
            e("2\n0 1\n"),
            "pair.txt:2: expected one reference view id, found 2 numbers"
        );
        assert_eq!(
            e("1\n0\n"),
            "pair.txt:2: view 0 has no neighbour line `K id0 score0 ...`"
        );
        assert_eq!(e("x\n"), "pair.txt:1: expected the view count N, found `x`");
        assert_eq!(
            e("1\n0\n1 -3 1.0\n"),
            "pair.txt:3: expected a neighbour view id, found `-3`"
        );
    }
}
