//! COLMAP's text model files (`cameras.txt`, `images.txt`, `points3D.txt`), with the line of every error.

use super::*;

pub(super) fn read_text(path: &Path) -> Result<String, ColmapError> {
    fs::read_to_string(path).map_err(|e| ColmapError::io(path, e))
}

/// Lines that carry data: 1-based line number and trimmed text, without
/// comments (`#`) and blank lines.
pub(super) fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

pub(super) fn field<T: FromStr>(
    path: &Path,
    line: usize,
    tok: &str,
    what: &str,
) -> Result<T, ColmapError> {
    tok.parse()
        .map_err(|_| ColmapError::at_line(path, line, format!("expected {what}, found `{tok}`")))
}

pub(super) fn insert_unique<K: Ord + std::fmt::Display, T>(
    map: &mut BTreeMap<K, T>,
    key: K,
    value: T,
    path: &Path,
    line: usize,
    what: &str,
) -> Result<(), ColmapError> {
    let msg = format!("duplicate {what} id {key}");
    match map.insert(key, value) {
        Some(_) => Err(ColmapError::at_line(path, line, msg)),
        None => Ok(()),
    }
}

pub(super) fn read_cameras_txt(path: &Path) -> Result<BTreeMap<u32, ColmapCamera>, ColmapError> {
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    for (line, l) in data_lines(&text) {
        let toks: Vec<&str> = l.split_whitespace().collect();
        if toks.len() < 4 {
            return Err(ColmapError::at_line(
                path,
                line,
                format!(
                    "expected `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`, found {} fields",
                    toks.len()
                ),
            ));
        }
        let id = field(path, line, toks[0], "a camera id")?;
        let model = CameraModel::from_name(toks[1]).ok_or_else(|| {
            ColmapError::at_line(path, line, format!("unknown camera model `{}`", toks[1]))
        })?;
        let width = field(path, line, toks[2], "a width")?;
        let height = field(path, line, toks[3], "a height")?;
        let params = toks[4..]
            .iter()
            .map(|t| field(path, line, t, "a camera parameter"))
            .collect::<Result<Vec<f64>, _>>()?;
        if params.len() != model.param_count {
            return Err(ColmapError::at_line(
                path,
                line,
                format!(
                    "{} takes {} parameters, found {}",
                    model.name,
                    model.param_count,
                    params.len()
                ),
            ));
        }
        insert_unique(
            &mut out,
            id,
            ColmapCamera {
                id,
                model,
                width,
                height,
                params,
            },
            path,
            line,
            "camera",
        )?;
    }
    Ok(out)
}

pub(super) fn read_images_txt(path: &Path) -> Result<BTreeMap<u32, ColmapImage>, ColmapError> {
    let text = read_text(path)?;
    let lines: Vec<&str> = text.lines().collect();
    let mut out = BTreeMap::new();
    let mut i = 0;
    while i < lines.len() {
        let (line, l) = (i + 1, lines[i].trim());
        i += 1;
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let toks: Vec<&str> = l.split_whitespace().collect();
        if toks.len() < 10 {
            return Err(ColmapError::at_line(
                path,
                line,
                format!(
                    "expected `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`, found {} fields",
                    toks.len()
                ),
            ));
        }
        let id = field(path, line, toks[0], "an image id")?;
        let mut pose = [0.0; 7];
        for (x, tok) in pose.iter_mut().zip(&toks[1..8]) {
            *x = field(path, line, tok, "a number")?;
        }
        let camera_id = field(path, line, toks[8], "a camera id")?;
        let name = toks[9..].join(" ");
        // The points line always follows, even when empty (an image
        // without features), so it is not skipped like blank lines.
        let mut points2d = vec![];
        if let Some(points_line) = lines.get(i) {
            let pline = i + 1;
            i += 1;
            let toks: Vec<&str> = points_line.split_whitespace().collect();
            if !toks.len().is_multiple_of(3) {
                return Err(ColmapError::at_line(
                    path,
                    pline,
                    format!(
                        "expected `X Y POINT3D_ID` triples, found {} numbers",
                        toks.len()
                    ),
                ));
            }
            points2d.reserve(toks.len() / 3);
            for t in toks.chunks_exact(3) {
                let xy = [
                    field(path, pline, t[0], "a coordinate")?,
                    field(path, pline, t[1], "a coordinate")?,
                ];
                let id3: i64 = field(path, pline, t[2], "a point id (or -1)")?;
                points2d.push(Point2D {
                    xy,
                    point3d_id: u64::try_from(id3).ok(),
                });
            }
        }
        let image = ColmapImage {
            id,
            qvec: [pose[0], pose[1], pose[2], pose[3]],
            tvec: [pose[4], pose[5], pose[6]],
            camera_id,
            name,
            points2d,
        };
        insert_unique(&mut out, id, image, path, line, "image")?;
    }
    Ok(out)
}

pub(super) fn read_points_txt(path: &Path) -> Result<BTreeMap<u64, ColmapPoint>, ColmapError> {
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    for (line, l) in data_lines(&text) {
        let toks: Vec<&str> = l.split_whitespace().collect();
        if toks.len() < 8 || !toks.len().is_multiple_of(2) {
            return Err(ColmapError::at_line(
                path,
                line,
                format!(
                    "expected `POINT3D_ID X Y Z R G B ERROR` then `IMAGE_ID POINT2D_IDX` pairs, found {} fields",
                    toks.len()
                ),
            ));
        }
        let id = field(path, line, toks[0], "a point id")?;
        let xyz = [
            field(path, line, toks[1], "a coordinate")?,
            field(path, line, toks[2], "a coordinate")?,
            field(path, line, toks[3], "a coordinate")?,
        ];
        let rgb = [
            field(path, line, toks[4], "a colour byte")?,
            field(path, line, toks[5], "a colour byte")?,
            field(path, line, toks[6], "a colour byte")?,
        ];
        let error = field(path, line, toks[7], "a reprojection error")?;
        let track = toks[8..]
            .chunks_exact(2)
            .map(|t| {
                Ok((
                    field(path, line, t[0], "an image id")?,
                    field(path, line, t[1], "a 2D point index")?,
                ))
            })
            .collect::<Result<Vec<_>, ColmapError>>()?;
        insert_unique(
            &mut out,
            id,
            ColmapPoint {
                id,
                xyz,
                rgb,
                error,
                track,
            },
            path,
            line,
            "point",
        )?;
    }
    Ok(out)
}
