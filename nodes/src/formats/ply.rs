//! PLY point clouds (docs/formats.md "PLY"): written as binary little-endian with
//! `float x y z` and `uchar red green blue` in true RGB order; read from
//! binary little-endian or ASCII files, skipping properties we do not use.

use std::io::{self, Write};
use std::path::Path;

use crate::scene::PointCloud;

super::format_error!(
    /// A PLY file that cannot be read.
    PlyError
);

/// Write `cloud` as a binary little-endian PLY.
pub fn write_ply(w: &mut dyn Write, cloud: &PointCloud) -> io::Result<()> {
    if cloud.colors.len() != cloud.positions.len() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "point cloud has {} positions but {} colours",
                cloud.positions.len(),
                cloud.colors.len()
            ),
        ));
    }
    write!(
        w,
        "ply\nformat binary_little_endian 1.0\ncomment written by mvsflow\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        cloud.len()
    )?;
    // Vertices are 15 bytes; batching keeps the number of write calls low
    // for clouds of tens of millions of points.
    const BATCH: usize = 4096;
    let mut buf = Vec::with_capacity(BATCH * 15);
    for (chunk_p, chunk_c) in cloud
        .positions
        .chunks(BATCH)
        .zip(cloud.colors.chunks(BATCH))
    {
        buf.clear();
        for (p, c) in chunk_p.iter().zip(chunk_c) {
            for v in p {
                buf.extend_from_slice(&v.to_le_bytes());
            }
            buf.extend_from_slice(c);
        }
        w.write_all(&buf)?;
    }
    Ok(())
}

/// Read a PLY point cloud. The `vertex` element must have `x y z` (any
/// numeric type); `red green blue` must be `uchar` when present and are
/// filled with white when absent (e.g. ground-truth scans); every other
/// property and element is skipped.
pub fn read_ply(path: impl AsRef<Path>) -> Result<PointCloud, PlyError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| PlyError::io(path, e))?;
    parse_ply(&bytes, path)
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn name(self) -> &'static str {
        match self {
            Scalar::I8 => "char",
            Scalar::U8 => "uchar",
            Scalar::I16 => "short",
            Scalar::U16 => "ushort",
            Scalar::I32 => "int",
            Scalar::U32 => "uint",
            Scalar::F32 => "float",
            Scalar::F64 => "double",
        }
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    /// Decode a little-endian value; `b` has exactly `size()` bytes.
    fn decode_le(self, b: &[u8]) -> f64 {
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    }
}

#[derive(Clone, Debug)]
enum PropType {
    Scalar(Scalar),
    /// `property list COUNT ITEM name`
    List(Scalar, Scalar),
}

#[derive(Clone, Debug)]
struct Property {
    name: String,
    ty: PropType,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Property>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Format {
    Ascii,
    BinaryLe,
}

/// Parse PLY bytes; `path` only names the source in errors.
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<PointCloud, PlyError> {
    let (format, elements, data_start) = parse_header(bytes, path)?;
    let Some(vertex_idx) = elements.iter().position(|e| e.name == "vertex") else {
        return Err(PlyError::invalid(path, "PLY has no `vertex` element"));
    };
    let vertex = &elements[vertex_idx];
    let find = |name: &str| vertex.props.iter().position(|p| p.name == name);
    let mut xyz = [0usize; 3];
    for (slot, name) in xyz.iter_mut().zip(["x", "y", "z"]) {
        let i = find(name).ok_or_else(|| {
            PlyError::invalid(path, format!("PLY vertex element has no property `{name}`"))
        })?;
        if matches!(vertex.props[i].ty, PropType::List(..)) {
            return Err(PlyError::invalid(
                path,
                format!("PLY property `{name}` is a list, expected a number"),
            ));
        }
        *slot = i;
    }
    let mut rgb = None;
    if let (Some(r), Some(g), Some(b)) = (find("red"), find("green"), find("blue")) {
        for i in [r, g, b] {
            if !matches!(vertex.props[i].ty, PropType::Scalar(Scalar::U8)) {
                return Err(PlyError::invalid(
                    path,
                    format!(
                        "PLY property `{}` has type {}, expected uchar",
                        vertex.props[i].name,
                        match vertex.props[i].ty {
                            PropType::Scalar(t) => t.name(),
                            PropType::List(..) => "list",
                        }
                    ),
                ));
            }
        }
        rgb = Some([r, g, b]);
    }

    let body = &bytes[data_start..];
    let mut reader: Box<dyn ValueReader> = match format {
        Format::BinaryLe => Box::new(BinReader {
            bytes: body,
            pos: 0,
        }),
        Format::Ascii => Box::new(AsciiReader {
            tokens: body.split(|b| b.is_ascii_whitespace()),
        }),
    };

    // Skip whatever elements come before the vertices (rare, but legal).
    for e in &elements[..vertex_idx] {
        for _ in 0..e.count {
            for p in &e.props {
                skip_property(reader.as_mut(), &p.ty).map_err(|d| {
                    PlyError::invalid(path, format!("PLY element `{}`: {d}", e.name))
                })?;
            }
        }
    }

    // The count is untrusted: reserve no more than the body could hold.
    let min_vertex_bytes: usize = vertex
        .props
        .iter()
        .map(|p| match p.ty {
            PropType::Scalar(s) => s.size(),
            PropType::List(c, _) => c.size(),
        })
        .sum::<usize>()
        .max(1);
    let reserve = (vertex.count as usize).min(body.len() / min_vertex_bytes + 1);
    let mut cloud = PointCloud {
        positions: Vec::with_capacity(reserve),
        colors: Vec::with_capacity(reserve),
    };
    let mut values = vec![0f64; vertex.props.len()];
    let count = vertex.count;
    for v in 0..count {
        for (slot, p) in values.iter_mut().zip(&vertex.props) {
            let read = match p.ty {
                PropType::Scalar(s) => reader.next(s).map(|x| *slot = x),
                PropType::List(..) => skip_property(reader.as_mut(), &p.ty),
            };
            read.map_err(|d| {
                let what = if d.contains("end of file") {
                    "truncated PLY"
                } else {
                    "bad PLY data"
                };
                PlyError::invalid(
                    path,
                    format!("{what}: vertex {v} of {count}, property `{}`: {d}", p.name),
                )
            })?;
        }
        cloud.positions.push([
            values[xyz[0]] as f32,
            values[xyz[1]] as f32,
            values[xyz[2]] as f32,
        ]);
        cloud.colors.push(match rgb {
            Some([r, g, b]) => [values[r] as u8, values[g] as u8, values[b] as u8],
            None => [255, 255, 255],
        });
    }
    Ok(cloud)
}

/// Reads one value of a given type; errors are a short description of what
/// went wrong, which the caller places (file, element, vertex).
trait ValueReader {
    fn next(&mut self, ty: Scalar) -> Result<f64, String>;
}

struct BinReader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl ValueReader for BinReader<'_> {
    fn next(&mut self, ty: Scalar) -> Result<f64, String> {
        let n = ty.size();
        let b = self
            .bytes
            .get(self.pos..self.pos + n)
            .ok_or("unexpected end of file")?;
        self.pos += n;
        Ok(ty.decode_le(b))
    }
}

struct AsciiReader<I> {
    tokens: I,
}

impl<'a, I: Iterator<Item = &'a [u8]>> ValueReader for AsciiReader<I> {
    fn next(&mut self, _ty: Scalar) -> Result<f64, String> {
        // `split` yields empty tokens between consecutive separators.
        let tok = loop {
            match self.tokens.next() {
                Some([]) => continue,
                Some(t) => break t,
                None => return Err("unexpected end of file".into()),
            }
        };
        let s = String::from_utf8_lossy(tok);
        s.parse::<f64>()
            .map_err(|_| format!("expected a number, found `{s}`"))
    }
}

fn skip_property(r: &mut dyn ValueReader, ty: &PropType) -> Result<(), String> {
    match *ty {
        PropType::Scalar(s) => {
            r.next(s)?;
        }
        PropType::List(count_ty, item_ty) => {
            let n = r.next(count_ty)?;
            for _ in 0..(n.max(0.0) as u64) {
                r.next(item_ty)?;
            }
        }
    }
    Ok(())
}

/// The header: format, elements, and the offset of the first data byte.
fn parse_header(bytes: &[u8], path: &Path) -> Result<(Format, Vec<Element>, usize), PlyError> {
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let Some(rel_end) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            return Err(PlyError::invalid(
                path,
                "PLY header has no `end_header` line",
            ));
        };
        let raw = &bytes[pos..pos + rel_end];
        pos += rel_end + 1;
        line_no += 1;
        let line = String::from_utf8_lossy(raw);
        let line = line.trim_end_matches('\r').trim();
        let words: Vec<&str> = line.split_whitespace().collect();
        if line_no == 1 {
            if line != "ply" {
                return Err(PlyError::at_line(
                    path,
                    1,
                    format!("not a PLY file: expected `ply`, found `{line}`"),
                ));
            }
            continue;
        }
        match words.as_slice() {
            [] => {}
            ["comment" | "obj_info", ..] => {}
            ["format", f, _version] => {
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::BinaryLe,
                    other => {
                        return Err(PlyError::at_line(
                            path,
                            line_no,
                            format!(
                                "PLY format `{other}` is not supported; expected binary_little_endian or ascii"
                            ),
                        ));
                    }
                });
            }
            ["element", name, count] => {
                let count: u64 = count.parse().map_err(|_| {
                    PlyError::at_line(
                        path,
                        line_no,
                        format!("PLY element `{name}`: expected a count, found `{count}`"),
                    )
                })?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: vec![],
                });
            }
            ["property", "list", count_ty, item_ty, name] => {
                let (Some(c), Some(i)) = (Scalar::parse(count_ty), Scalar::parse(item_ty)) else {
                    return Err(PlyError::at_line(
                        path,
                        line_no,
                        format!(
                            "PLY list property `{name}`: unknown type `{count_ty}` or `{item_ty}`"
                        ),
                    ));
                };
                let Some(e) = elements.last_mut() else {
                    return Err(PlyError::at_line(
                        path,
                        line_no,
                        "PLY property before any element",
                    ));
                };
                e.props.push(Property {
                    name: name.to_string(),
                    ty: PropType::List(c, i),
                });
            }
            ["property", ty, name] => {
                let Some(s) = Scalar::parse(ty) else {
                    return Err(PlyError::at_line(
                        path,
                        line_no,
                        format!("PLY property `{name}`: unknown type `{ty}`"),
                    ));
                };
                let Some(e) = elements.last_mut() else {
                    return Err(PlyError::at_line(
                        path,
                        line_no,
                        "PLY property before any element",
                    ));
                };
                e.props.push(Property {
                    name: name.to_string(),
                    ty: PropType::Scalar(s),
                });
            }
            ["end_header"] => break,
            _ => {
                return Err(PlyError::at_line(
                    path,
                    line_no,
                    format!("unexpected PLY header line `{line}`"),
                ));
            }
        }
    }
    let format =
        format.ok_or_else(|| PlyError::invalid(path, "PLY header has no `format` line"))?;
    Ok((format, elements, pos))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PointCloud {
        PointCloud {
            positions: vec![[0.0, 1.0, 2.0], [-1.5, 2.25, 1e6], [3.0, -4.0, 0.125]],
            colors: vec![[255, 0, 0], [0, 128, 255], [7, 8, 9]],
        }
    }

    #[test]
    fn binary_round_trip() {
        let c = sample();
        let mut buf = Vec::new();
        write_ply(&mut buf, &c).unwrap();
        let text = String::from_utf8_lossy(&buf);
        assert!(text.starts_with("ply\nformat binary_little_endian 1.0\n"));
        assert!(text.contains("element vertex 3\n"));
        let back = parse_ply(&buf, Path::new("mem.ply")).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn empty_round_trip_through_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.ply");
        let mut f = std::fs::File::create(&path).unwrap();
        write_ply(&mut f, &PointCloud::default()).unwrap();
        drop(f);
        assert!(read_ply(&path).unwrap().is_empty());
    }

    #[test]
    fn first_colour_byte_is_red() {
        let c = PointCloud {
            positions: vec![[0.0; 3]],
            colors: vec![[10, 20, 30]],
        };
        let mut buf = Vec::new();
        write_ply(&mut buf, &c).unwrap();
        assert_eq!(&buf[buf.len() - 3..], &[10, 20, 30]);
    }

    #[test]
    fn ascii_with_extra_properties() {
        let text = "ply\r\nformat ascii 1.0\r\ncomment hi\r\nelement vertex 2\r\n\
                    property float x\r\nproperty float y\r\nproperty float z\r\n\
                    property float nx\r\nproperty float ny\r\nproperty float nz\r\n\
                    property uchar red\r\nproperty uchar green\r\nproperty uchar blue\r\nproperty uchar alpha\r\n\
                    element face 1\r\nproperty list uchar int vertex_indices\r\nend_header\r\n\
                    1 2 3 0 0 1 10 20 30 255\r\n-1 -2 -3.5 0 1 0 40 50 60 255\r\n3 0 1 1\r\n";
        let c = parse_ply(text.as_bytes(), Path::new("a.ply")).unwrap();
        assert_eq!(c.positions, vec![[1.0, 2.0, 3.0], [-1.0, -2.0, -3.5]]);
        assert_eq!(c.colors, vec![[10, 20, 30], [40, 50, 60]]);
    }

    #[test]
    fn binary_with_extra_properties_and_doubles() {
        let mut buf = b"ply\nformat binary_little_endian 1.0\nelement camera 1\nproperty list uchar float p\n\
                        element vertex 1\nproperty double x\nproperty double y\nproperty double z\n\
                        property float nx\nproperty float ny\nproperty float nz\n\
                        property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\nend_header\n"
            .to_vec();
        buf.push(2);
        buf.extend_from_slice(&1f32.to_le_bytes());
        buf.extend_from_slice(&2f32.to_le_bytes());
        for v in [0.5f64, 1.5, 2.5] {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        for v in [0f32, 0.0, 1.0] {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        buf.extend_from_slice(&[1, 2, 3, 4]);
        let c = parse_ply(&buf, Path::new("b.ply")).unwrap();
        assert_eq!(c.positions, vec![[0.5, 1.5, 2.5]]);
        assert_eq!(c.colors, vec![[1, 2, 3]]);
    }

    #[test]
    fn missing_colours_are_white() {
        let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n";
        let c = parse_ply(text.as_bytes(), Path::new("w.ply")).unwrap();
        assert_eq!(c.colors, vec![[255, 255, 255]]);
    }

    #[test]
    fn rejects_other_formats_and_bad_files() {
        let cases: &[(&[u8], &str)] = &[
            (b"ply\nformat binary_big_endian 1.0\nelement vertex 0\nend_header\n", "binary_big_endian"),
            (b"plx\n", "not a PLY file"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no `end_header`"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n", "no property `z`"),
            (
                b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n\
                  property float red\nproperty float green\nproperty float blue\nend_header\n1 2 3 0.1 0.2 0.3\n",
                "has type float, expected uchar",
            ),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 x\n", "found `x`"),
        ];
        for (bytes, want) in cases {
            let err = parse_ply(bytes, Path::new("bad.ply"))
                .unwrap_err()
                .to_string();
            assert!(
                err.contains("bad.ply") && err.contains(want),
                "{err} should contain {want}"
            );
        }
    }

    #[test]
    fn truncated_binary_is_an_error() {
        let mut buf = Vec::new();
        write_ply(&mut buf, &sample()).unwrap();
        buf.truncate(buf.len() - 5);
        let err = parse_ply(&buf, Path::new("cut.ply"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("truncated PLY: vertex 2 of 3"), "{err}");
    }

    #[test]
    fn mismatched_colours_rejected_by_writer() {
        let c = PointCloud {
            positions: vec![[0.0; 3]],
            colors: vec![],
        };
        assert!(write_ply(&mut Vec::new(), &c).is_err());
    }
}
