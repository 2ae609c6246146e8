//! COLMAP's binary model files (`cameras.bin`, `images.bin`, `points3D.bin`; `read_write_model.py` layout), read with every count and length checked against the bytes there are.

use super::*;

/// A little-endian cursor whose reads fail (rather than panic) past the end.
pub(super) struct Bytes<'a> {
    pub(super) data: &'a [u8],
    pub(super) pos: usize,
}

impl<'a> Bytes<'a> {
    pub(super) fn take<const N: usize>(&mut self) -> Option<[u8; N]> {
        let end = self.pos.checked_add(N)?;
        let bytes = self.data.get(self.pos..end)?.try_into().ok()?;
        self.pos = end;
        Some(bytes)
    }
    pub(super) fn u8(&mut self) -> Option<u8> {
        self.take::<1>().map(|b| b[0])
    }
    pub(super) fn u32(&mut self) -> Option<u32> {
        self.take().map(u32::from_le_bytes)
    }
    pub(super) fn i32(&mut self) -> Option<i32> {
        self.take().map(i32::from_le_bytes)
    }
    pub(super) fn u64(&mut self) -> Option<u64> {
        self.take().map(u64::from_le_bytes)
    }
    pub(super) fn f64(&mut self) -> Option<f64> {
        self.take().map(f64::from_le_bytes)
    }
    pub(super) fn f64s<const N: usize>(&mut self) -> Option<[f64; N]> {
        let mut out = [0.0; N];
        for x in &mut out {
            *x = self.f64()?;
        }
        Some(out)
    }
    /// A NUL-terminated string (COLMAP image names).
    pub(super) fn cstr(&mut self) -> Option<String> {
        let rest = self.data.get(self.pos..)?;
        let len = rest.iter().position(|&b| b == 0)?;
        self.pos += len + 1;
        Some(String::from_utf8_lossy(&rest[..len]).into_owned())
    }
    pub(super) fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }
}

/// Read a binary model file: `u64 n`, then `n` records. `record` returns
/// `None` when the file ends inside a record. Counts come from the file, so
/// nothing is allocated from them beyond what the remaining bytes can hold.
pub(super) fn read_bin<K: Ord, T>(
    path: &Path,
    what: &str,
    mut record: impl FnMut(&mut Bytes) -> Option<Result<(K, T), String>>,
) -> Result<BTreeMap<K, T>, ColmapError> {
    let data = fs::read(path).map_err(|e| ColmapError::io(path, e))?;
    let mut r = Bytes {
        data: &data,
        pos: 0,
    };
    let truncated = |ctx: String| {
        ColmapError::invalid(path, format!("truncated at byte {} ({ctx})", data.len()))
    };
    let n = r
        .u64()
        .ok_or_else(|| truncated(format!("no {what} count")))?;
    let mut out = BTreeMap::new();
    for i in 0..n {
        let (key, value) = match record(&mut r) {
            None => return Err(truncated(format!("{what} {} of {n}", i + 1))),
            Some(Err(msg)) => {
                return Err(ColmapError::invalid(
                    path,
                    format!("{what} {} of {n}: {msg}", i + 1),
                ));
            }
            Some(Ok(kv)) => kv,
        };
        if out.insert(key, value).is_some() {
            return Err(ColmapError::invalid(
                path,
                format!("{what} {} of {n}: duplicate id", i + 1),
            ));
        }
    }
    if r.remaining() > 0 {
        tracing::warn!(
            "{}: {} bytes after the last {what} ignored",
            path.display(),
            r.remaining()
        );
    }
    Ok(out)
}

/// Capacity for `n` records of at least `record_bytes` each, capped by what
/// the rest of the file can hold (a corrupt count must not allocate).
pub(super) fn capacity(r: &Bytes, n: u64, record_bytes: usize) -> usize {
    usize::try_from(n)
        .unwrap_or(usize::MAX)
        .min(r.remaining() / record_bytes)
}

pub(super) fn read_cameras_bin(path: &Path) -> Result<BTreeMap<u32, ColmapCamera>, ColmapError> {
    read_bin(path, "camera", |r| {
        let id = r.u32()?;
        let model_id = r.i32()?;
        let width = r.u64()?;
        let height = r.u64()?;
        let Some(model) = CameraModel::from_id(model_id) else {
            // The parameter count depends on the model, so reading stops here.
            return Some(Err(format!("camera {id} has unknown model id {model_id}")));
        };
        let mut params = Vec::with_capacity(model.param_count);
        for _ in 0..model.param_count {
            params.push(r.f64()?);
        }
        Some(Ok((
            id,
            ColmapCamera {
                id,
                model,
                width,
                height,
                params,
            },
        )))
    })
}

/// `u64::MAX` (-1 as i64) marks a feature without a 3D point.
pub(super) const NO_POINT3D: u64 = u64::MAX;

pub(super) fn read_images_bin(path: &Path) -> Result<BTreeMap<u32, ColmapImage>, ColmapError> {
    read_bin(path, "image", |r| {
        let id = r.u32()?;
        let qvec = r.f64s::<4>()?;
        let tvec = r.f64s::<3>()?;
        let camera_id = r.u32()?;
        let name = r.cstr()?;
        let n2d = r.u64()?;
        let mut points2d = Vec::with_capacity(capacity(r, n2d, 24));
        for _ in 0..n2d {
            let xy = r.f64s::<2>()?;
            let id3 = r.u64()?;
            points2d.push(Point2D {
                xy,
                point3d_id: (id3 != NO_POINT3D).then_some(id3),
            });
        }
        Some(Ok((
            id,
            ColmapImage {
                id,
                qvec,
                tvec,
                camera_id,
                name,
                points2d,
            },
        )))
    })
}

pub(super) fn read_points_bin(path: &Path) -> Result<BTreeMap<u64, ColmapPoint>, ColmapError> {
    read_bin(path, "point", |r| {
        let id = r.u64()?;
        let xyz = r.f64s::<3>()?;
        let rgb = [r.u8()?, r.u8()?, r.u8()?];
        let error = r.f64()?;
        let len = r.u64()?;
        let mut track = Vec::with_capacity(capacity(r, len, 8));
        for _ in 0..len {
            track.push((r.u32()?, r.u32()?));
        }
        Some(Ok((
            id,
            ColmapPoint {
                id,
                xyz,
                rgb,
                error,
                track,
            },
        )))
    })
}
