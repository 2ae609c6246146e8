//! A reader for the numeric arrays of MATLAB level-5 MAT files (`save`
//! from MATLAB 5 to 7.x, including v7's zlib-compressed variables): what
//! DTU's evaluation files hold (`ObsMask{scan}_10.mat`: the logical 3-D
//! `ObsMask`, the 2x3 bounding box `BB`, the voxel size `Res`). Layout from
//! MathWorks' "MAT-File Format" (128-byte header; 8-byte tagged data
//! elements, small elements packed into their tag; `miMATRIX` holding array
//! flags, dimensions, name and real part). Cells, structs, sparse and
//! complex arrays are reported, not read; v7.3 files are HDF5 and refused.

use std::io::Read;
use std::path::Path;

super::format_error!(
    /// A MAT file that cannot be read.
    MatError
);

const MI_INT8: u32 = 1;
const MI_UINT8: u32 = 2;
const MI_INT16: u32 = 3;
const MI_UINT16: u32 = 4;
const MI_INT32: u32 = 5;
const MI_UINT32: u32 = 6;
const MI_SINGLE: u32 = 7;
const MI_DOUBLE: u32 = 9;
const MI_INT64: u32 = 12;
const MI_UINT64: u32 = 13;
const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;

/// Array classes that hold plain numbers (mxDOUBLE_CLASS .. mxUINT64_CLASS).
const NUMERIC_CLASSES: std::ops::RangeInclusive<u8> = 6..=15;

/// The elements of one numeric array, column-major as MATLAB stores them.
#[derive(Clone, Debug, PartialEq)]
pub enum MatData {
    /// 8-bit unsigned data (logical arrays, uint8), kept compact.
    U8(Vec<u8>),
    /// Every other element type, widened to f64.
    F64(Vec<f64>),
}

impl MatData {
    pub fn len(&self) -> usize {
        match self {
            MatData::U8(v) => v.len(),
            MatData::F64(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn get(&self, i: usize) -> f64 {
        match self {
            MatData::U8(v) => v[i] as f64,
            MatData::F64(v) => v[i],
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct MatArray {
    pub name: String,
    /// Dimensions, first (fastest-varying) first.
    pub dims: Vec<usize>,
    pub logical: bool,
    pub data: MatData,
}

/// The numeric variable `name` of `arrays` (read from `path`), or an error
/// naming the file, what it should hold (`holds`, e.g. "ObsMask, BB and
/// Res") and the variables it has.
pub fn variable<'a>(
    arrays: &'a [MatArray],
    path: &Path,
    name: &str,
    holds: &str,
) -> Result<&'a MatArray, MatError> {
    arrays.iter().find(|a| a.name == name).ok_or_else(|| {
        let names: Vec<&str> = arrays.iter().map(|a| a.name.as_str()).collect();
        MatError::invalid(
            path,
            format!(
                "no numeric variable `{name}` ({holds}; found: {})",
                if names.is_empty() {
                    "none".to_string()
                } else {
                    names.join(", ")
                }
            ),
        )
    })
}

/// Every numeric array of the MAT file at `path`, in file order; other
/// variables (cells, structs, ...) are skipped with a debug message.
pub fn read_mat(path: &Path) -> Result<Vec<MatArray>, MatError> {
    let bytes = std::fs::read(path).map_err(|e| MatError::io(path, e))?;
    parse_mat(&bytes, path)
}

/// [`read_mat`] on bytes in memory; `path` only names the source in errors.
pub fn parse_mat(bytes: &[u8], path: &Path) -> Result<Vec<MatArray>, MatError> {
    parse_elements(bytes).map_err(|m| MatError::invalid(path, m))
}

/// The variables of a MAT file's bytes, or what is wrong with them.
fn parse_elements(bytes: &[u8]) -> Result<Vec<MatArray>, String> {
    if bytes.len() >= 8 && &bytes[..8] == b"\x89HDF\r\n\x1a\n" {
        return Err("a MATLAB v7.3 (HDF5) file; save it with `save -v7` to read it here".into());
    }
    if bytes.len() < 128 {
        return Err(format!(
            "not a MAT file: {} bytes, the header alone has 128",
            bytes.len()
        ));
    }
    if !bytes[..116].starts_with(b"MATLAB 5.0 MAT-file") {
        return Err("not a MATLAB level-5 MAT file (no `MATLAB 5.0 MAT-file` header)".into());
    }
    match &bytes[126..128] {
        b"IM" => {}
        b"MI" => return Err("a big-endian MAT file; only little-endian files are read".into()),
        other => return Err(format!("bad endian indicator {other:?} in the header")),
    }
    let mut arrays = Vec::new();
    let mut pos = 128;
    while pos < bytes.len() {
        if bytes.len() - pos < 8 {
            // MATLAB never writes a partial tag; trailing padding is zeros.
            if bytes[pos..].iter().all(|&b| b == 0) {
                break;
            }
            return Err(format!("truncated element tag at byte {pos}"));
        }
        let (ty, body, next) = element(bytes, pos)?;
        match ty {
            MI_MATRIX => {
                if let Some(a) = matrix(body).map_err(|e| format!("variable at byte {pos}: {e}"))? {
                    arrays.push(a);
                }
            }
            MI_COMPRESSED => {
                let mut inflated = Vec::new();
                flate2::read::ZlibDecoder::new(body)
                    .read_to_end(&mut inflated)
                    .map_err(|e| format!("compressed variable at byte {pos}: {e}"))?;
                let (ity, ibody, _) = element(&inflated, 0)
                    .map_err(|e| format!("compressed variable at byte {pos}: {e}"))?;
                if ity != MI_MATRIX {
                    return Err(format!(
                        "compressed variable at byte {pos} holds element type {ity}, expected a matrix ({MI_MATRIX})"
                    ));
                }
                if let Some(a) =
                    matrix(ibody).map_err(|e| format!("compressed variable at byte {pos}: {e}"))?
                {
                    arrays.push(a);
                }
            }
            other => tracing::debug!("MAT file: skipping top-level element of type {other}"),
        }
        pos = next;
    }
    Ok(arrays)
}

/// The data element at `pos`: (type, body, position of the next element).
fn element(bytes: &[u8], pos: usize) -> Result<(u32, &[u8], usize), String> {
    let word = |at: usize| -> Result<u32, String> {
        bytes
            .get(at..at + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .ok_or_else(|| format!("truncated element tag at byte {pos}"))
    };
    let first = word(pos)?;
    if first >> 16 != 0 {
        // Small element: type and size (<= 4) share the first word.
        let (ty, size) = (first & 0xffff, (first >> 16) as usize);
        if size > 4 {
            return Err(format!("small element at byte {pos} claims {size} bytes"));
        }
        let body = bytes
            .get(pos + 4..pos + 4 + size)
            .ok_or_else(|| format!("truncated small element at byte {pos}"))?;
        return Ok((ty, body, pos + 8));
    }
    let size = word(pos + 4)? as usize;
    let start = pos + 8;
    let body = start
        .checked_add(size)
        .and_then(|end| bytes.get(start..end))
        .ok_or_else(|| {
            format!(
                "truncated element at byte {pos}: {size} bytes announced, {} left",
                bytes.len().saturating_sub(start)
            )
        })?;
    // Elements are padded to 8 bytes, except compressed ones.
    let next = if first == MI_COMPRESSED {
        start + size
    } else {
        start + size.div_ceil(8) * 8
    };
    Ok((first, body, next.min(bytes.len())))
}

/// One `miMATRIX`: `None` when it is not a real numeric array.
fn matrix(body: &[u8]) -> Result<Option<MatArray>, String> {
    if body.is_empty() {
        return Ok(None); // an empty array element
    }
    let (fty, flags, p) = element(body, 0)?;
    if fty != MI_UINT32 || flags.len() < 8 {
        return Err("array flags missing".into());
    }
    let word = u32::from_le_bytes([flags[0], flags[1], flags[2], flags[3]]);
    let class = (word & 0xff) as u8;
    let complex = word & 0x800 != 0;
    let logical = word & 0x200 != 0;
    let (dty, dims_raw, p) = element(body, p)?;
    if dty != MI_INT32 {
        return Err(format!(
            "dimensions have element type {dty}, expected int32"
        ));
    }
    let dims = dims_raw
        .chunks_exact(4)
        .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .map(|d| usize::try_from(d).map_err(|_| format!("negative dimension {d}")))
        .collect::<Result<Vec<_>, _>>()?;
    let (nty, name, p) = element(body, p)?;
    if nty != MI_INT8 && nty != MI_UINT8 {
        return Err(format!("array name has element type {nty}, expected int8"));
    }
    let name = String::from_utf8_lossy(name).into_owned();
    if !NUMERIC_CLASSES.contains(&class) || complex {
        tracing::debug!(
            "MAT file: variable `{name}` of class {class}{} is not read",
            if complex { " (complex)" } else { "" }
        );
        return Ok(None);
    }
    let (ety, raw, _) = element(body, p).map_err(|e| format!("`{name}`: {e}"))?;
    let data = numbers(ety, raw).map_err(|e| format!("`{name}`: {e}"))?;
    let count = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if count != Some(data.len()) {
        return Err(format!(
            "`{name}` is {dims:?} but holds {} elements",
            data.len()
        ));
    }
    Ok(Some(MatArray {
        name,
        dims,
        logical,
        data,
    }))
}

fn numbers(ty: u32, raw: &[u8]) -> Result<MatData, String> {
    macro_rules! widen {
        ($t:ty, $n:expr) => {
            MatData::F64(
                raw.chunks_exact($n)
                    .map(|c| <$t>::from_le_bytes(c.try_into().unwrap_or([0; $n])) as f64)
                    .collect(),
            )
        };
    }
    Ok(match ty {
        MI_UINT8 => MatData::U8(raw.to_vec()),
        MI_INT8 => MatData::F64(raw.iter().map(|&b| b as i8 as f64).collect()),
        MI_INT16 => widen!(i16, 2),
        MI_UINT16 => widen!(u16, 2),
        MI_INT32 => widen!(i32, 4),
        MI_UINT32 => widen!(u32, 4),
        MI_SINGLE => widen!(f32, 4),
        MI_DOUBLE => widen!(f64, 8),
        MI_INT64 => widen!(i64, 8),
        MI_UINT64 => widen!(u64, 8),
        other => return Err(format!("element type {other} is not a number type")),
    })
}

/// Writers of MAT v5 files (uncompressed or compressed variables): test
/// fixtures generated in code, here and in the integration tests.
pub mod write {
    use std::io::Write;

    fn pad(v: &mut Vec<u8>) {
        while !v.len().is_multiple_of(8) {
            v.push(0);
        }
    }

    fn tagged(ty: u32, body: &[u8]) -> Vec<u8> {
        let mut v = Vec::new();
        v.extend_from_slice(&ty.to_le_bytes());
        v.extend_from_slice(&(body.len() as u32).to_le_bytes());
        v.extend_from_slice(body);
        pad(&mut v);
        v
    }

    /// A `miMATRIX` of class `class` (6 double, 9 uint8) whose real part has
    /// element type `ty` and bytes `raw`.
    pub fn matrix(
        name: &str,
        dims: &[i32],
        class: u8,
        logical: bool,
        ty: u32,
        raw: &[u8],
    ) -> Vec<u8> {
        let mut body = Vec::new();
        let flags = class as u32 | if logical { 0x200 } else { 0 };
        body.extend(tagged(
            super::MI_UINT32,
            &[flags.to_le_bytes(), [0; 4]].concat(),
        ));
        let d: Vec<u8> = dims.iter().flat_map(|d| d.to_le_bytes()).collect();
        body.extend(tagged(super::MI_INT32, &d));
        if name.len() <= 4 {
            // The small-element form MATLAB uses for short names.
            let mut small = Vec::new();
            small.extend_from_slice(&(super::MI_INT8 | (name.len() as u32) << 16).to_le_bytes());
            let mut n = name.as_bytes().to_vec();
            n.resize(4, 0);
            small.extend(n);
            body.extend(small);
        } else {
            body.extend(tagged(super::MI_INT8, name.as_bytes()));
        }
        body.extend(tagged(ty, raw));
        tagged(super::MI_MATRIX, &body)
    }

    pub fn compressed(element: &[u8]) -> Vec<u8> {
        let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
        z.write_all(element).unwrap();
        let data = z.finish().unwrap();
        let mut v = Vec::new();
        v.extend_from_slice(&super::MI_COMPRESSED.to_le_bytes());
        v.extend_from_slice(&(data.len() as u32).to_le_bytes());
        v.extend(data);
        v
    }

    pub fn file(elements: &[Vec<u8>]) -> Vec<u8> {
        let mut h = b"MATLAB 5.0 MAT-file, written by mvsflow tests".to_vec();
        h.resize(116, b' ');
        h.extend_from_slice(&[0; 8]);
        h.extend_from_slice(&0x0100u16.to_le_bytes());
        h.extend_from_slice(b"IM");
        for e in elements {
            h.extend_from_slice(e);
        }
        h
    }

    pub fn doubles(v: &[f64]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::write::{compressed, doubles, file, matrix};
    use super::{MI_DOUBLE, MI_INT16, MI_UINT8, MatData, parse_mat};

    #[test]
    fn reads_plain_and_compressed_numeric_arrays() {
        let bb = matrix(
            "BB",
            &[2, 3],
            6,
            false,
            MI_DOUBLE,
            &doubles(&[0., 10., 1., 11., 2., 12.]),
        );
        let res = matrix("Res", &[1, 1], 6, false, MI_DOUBLE, &doubles(&[0.5]));
        let mask = matrix(
            "ObsMask",
            &[2, 2, 2],
            9,
            true,
            MI_UINT8,
            &[1, 0, 0, 0, 0, 0, 0, 1],
        );
        let int16 = matrix("i16", &[1, 2], 10, false, MI_INT16, &[0xff, 0xff, 7, 0]);
        for compress in [false, true] {
            let els: Vec<Vec<u8>> = [&bb, &res, &mask, &int16]
                .iter()
                .map(|e| if compress { compressed(e) } else { e.to_vec() })
                .collect();
            let arrays = parse_mat(&file(&els), Path::new("m.mat")).unwrap();
            assert_eq!(arrays.len(), 4);
            assert_eq!(arrays[0].name, "BB");
            assert_eq!(arrays[0].dims, vec![2, 3]);
            assert_eq!(
                arrays[0].data,
                MatData::F64(vec![0., 10., 1., 11., 2., 12.])
            );
            assert_eq!(arrays[1].data.get(0), 0.5);
            assert!(arrays[2].logical);
            assert_eq!(arrays[2].data, MatData::U8(vec![1, 0, 0, 0, 0, 0, 0, 1]));
            assert_eq!(arrays[3].data, MatData::F64(vec![-1.0, 7.0]));
        }
    }

    #[test]
    fn bad_files_are_errors_that_say_why() {
        let res = matrix("Res", &[1, 1], 6, false, MI_DOUBLE, &doubles(&[0.5]));
        let good = file(std::slice::from_ref(&res));
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (b"hello".to_vec(), "the header alone has 128"),
            (vec![b'x'; 200], "no `MATLAB 5.0 MAT-file` header"),
            (good[..good.len() - 12].to_vec(), "truncated"),
            (
                file(&[matrix("v", &[2, 2], 6, false, MI_DOUBLE, &doubles(&[1.0]))]),
                "`v` is [2, 2] but holds 1 elements",
            ),
            (
                [b"\x89HDF\r\n\x1a\n".as_slice(), &[0u8; 200]].concat(),
                "v7.3 (HDF5)",
            ),
            (
                {
                    let mut c = compressed(&res);
                    let n = c.len();
                    c[n - 3] ^= 0xff;
                    file(&[c])
                },
                "compressed variable at byte 128",
            ),
        ];
        for (bytes, needle) in cases {
            let e = parse_mat(&bytes, Path::new("m.mat"))
                .unwrap_err()
                .to_string();
            assert!(e.starts_with("m.mat: "), "{e}");
            assert!(e.contains(needle), "missing `{needle}` in: {e}");
        }
        let mut be = good.clone();
        be[126..128].copy_from_slice(b"MI");
        assert!(
            parse_mat(&be, Path::new("m.mat"))
                .unwrap_err()
                .to_string()
                .contains("big-endian")
        );
    }
}
