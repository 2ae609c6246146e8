//! PFM (portable float map) depth files, as the MVSNet tools write them:
//! `Pf`, `W H`, a scale whose sign gives the byte order, then float32 rows
//! bottom-to-top (docs/formats.md "PFM").

use std::io::{self, Write};
use std::path::Path;

use crate::scene::DepthMap;

super::format_error!(
    /// A PFM file that cannot be read.
    PfmError
);

/// Read a PFM file as a depth map (top row first, as `DepthMap` stores it).
/// `Pf` files give their single channel; `PF` (3-channel) files give their
/// first channel, since depth tools that write `PF` repeat the value.
pub fn read_pfm(path: impl AsRef<Path>) -> Result<DepthMap, PfmError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| PfmError::io(path, e))?;
    parse_pfm(&bytes, path)
}

/// The size of a PFM file's depth map, from its header alone.
pub fn read_pfm_size(path: impl AsRef<Path>) -> Result<(u32, u32), PfmError> {
    use std::io::Read;
    let path = path.as_ref();
    let mut head = Vec::with_capacity(HEADER_BYTES);
    std::fs::File::open(path)
        .and_then(|f| f.take(HEADER_BYTES as u64).read_to_end(&mut head))
        .map_err(|e| PfmError::io(path, e))?;
    let h = parse_header(&head, path)?;
    Ok((h.width, h.height))
}

/// A PFM header is three short lines: no more than this many bytes.
const HEADER_BYTES: usize = 256;

/// What the three header lines say, and where the floats start.
struct Header {
    width: u32,
    height: u32,
    channels: usize,
    little_endian: bool,
    data_start: usize,
}

fn parse_header(bytes: &[u8], path: &Path) -> Result<Header, PfmError> {
    let mut pos = 0usize;
    let mut token = |what: &str| -> Result<String, PfmError> {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        // A header token is never longer than a float literal; a long run of
        // bytes means this is not a PFM file at all.
        if start == pos || pos - start > 64 {
            return Err(PfmError::invalid(
                path,
                format!("PFM header: expected {what}, found end of file or garbage"),
            ));
        }
        Ok(String::from_utf8_lossy(&bytes[start..pos]).into_owned())
    };
    let magic = token("`Pf` or `PF`")?;
    let channels = match magic.as_str() {
        "Pf" => 1usize,
        "PF" => 3,
        other => {
            return Err(PfmError::invalid(
                path,
                format!("not a PFM file: expected `Pf` or `PF`, found `{other}`"),
            ));
        }
    };
    let width_s = token("the width")?;
    let height_s = token("the height")?;
    let scale_s = token("the scale")?;
    let width: u32 = width_s.parse().ok().filter(|w| *w > 0).ok_or_else(|| {
        PfmError::invalid(
            path,
            format!("PFM header: expected a positive width, found `{width_s}`"),
        )
    })?;
    let height: u32 = height_s.parse().ok().filter(|h| *h > 0).ok_or_else(|| {
        PfmError::invalid(
            path,
            format!("PFM header: expected a positive height, found `{height_s}`"),
        )
    })?;
    let scale: f64 = scale_s
        .parse()
        .ok()
        .filter(|s: &f64| s.is_finite() && *s != 0.0)
        .ok_or_else(|| {
            PfmError::invalid(
                path,
                format!("PFM header: expected a non-zero scale, found `{scale_s}`"),
            )
        })?;
    let little_endian = scale < 0.0;

    // Exactly one whitespace byte ends the header; tolerate a CRLF pair
    // written by tools on Windows.
    if pos < bytes.len() {
        pos += 1;
        if bytes[pos - 1] == b'\r' && bytes.get(pos) == Some(&b'\n') {
            pos += 1;
        }
    }

    Ok(Header {
        width,
        height,
        channels,
        little_endian,
        data_start: pos,
    })
}

/// Parse PFM bytes; `path` only names the source in errors.
pub fn parse_pfm(bytes: &[u8], path: &Path) -> Result<DepthMap, PfmError> {
    let Header {
        width,
        height,
        channels,
        little_endian,
        data_start: pos,
    } = parse_header(bytes, path)?;
    // u128: 2^32 x 2^32 x 3 x 4 bytes would overflow u64.
    let needed = width as u128 * height as u128 * channels as u128 * 4;
    let available = (bytes.len() - pos.min(bytes.len())) as u128;
    if available < needed {
        return Err(PfmError::invalid(
            path,
            format!(
                "truncated PFM: {width}x{height}x{channels} floats need {needed} bytes of data, found {available}"
            ),
        ));
    }
    let data_bytes = &bytes[pos..pos + needed as usize];

    let (w, h) = (width as usize, height as usize);
    let mut depth = DepthMap {
        width,
        height,
        data: vec![0.0; w * h],
    };
    let row_bytes = w * channels * 4;
    for (file_row, chunk) in data_bytes.chunks_exact(row_bytes).enumerate() {
        // File rows run bottom-to-top.
        let row = h - 1 - file_row;
        let out = &mut depth.data[row * w..(row + 1) * w];
        for (col, px) in chunk.chunks_exact(channels * 4).enumerate() {
            let b = [px[0], px[1], px[2], px[3]];
            out[col] = if little_endian {
                f32::from_le_bytes(b)
            } else {
                f32::from_be_bytes(b)
            };
        }
    }
    Ok(depth)
}

/// Write `depth` as a 1-channel little-endian PFM (`Pf`, scale -1), rows
/// bottom-to-top, as the MVSNet tools do.
pub fn write_pfm(w: &mut dyn Write, depth: &DepthMap) -> io::Result<()> {
    let (width, height) = (depth.width as usize, depth.height as usize);
    if depth.data.len() != width * height {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "depth map is {}x{} but holds {} values",
                width,
                height,
                depth.data.len()
            ),
        ));
    }
    write!(w, "Pf\n{} {}\n-1\n", depth.width, depth.height)?;
    let mut row_buf = Vec::with_capacity(width * 4);
    for row in (0..height).rev() {
        row_buf.clear();
        for v in &depth.data[row * width..(row + 1) * width] {
            row_buf.extend_from_slice(&v.to_le_bytes());
        }
        w.write_all(&row_buf)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> DepthMap {
        let mut d = DepthMap::new(5, 3);
        for (i, v) in d.data.iter_mut().enumerate() {
            *v = 1.0 + i as f32 * 0.25;
        }
        d.set(2, 1, 0.0);
        d.set(4, 2, f32::NAN);
        d
    }

    #[test]
    fn round_trip() {
        let d = sample();
        let mut buf = Vec::new();
        write_pfm(&mut buf, &d).unwrap();
        assert!(buf.starts_with(b"Pf\n5 3\n-1\n"));
        let back = parse_pfm(&buf, Path::new("mem.pfm")).unwrap();
        assert_eq!((back.width, back.height), (5, 3));
        for (a, b) in d.data.iter().zip(&back.data) {
            assert!(a == b || (a.is_nan() && b.is_nan()), "{a} vs {b}");
        }
        // First data row in the file is the image's bottom row.
        let header = b"Pf\n5 3\n-1\n".len();
        let first = f32::from_le_bytes(buf[header..header + 4].try_into().unwrap());
        assert_eq!(first, d.get(0, 2));
    }

    #[test]
    fn round_trip_through_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.pfm");
        let d = sample();
        let mut f = std::fs::File::create(&path).unwrap();
        write_pfm(&mut f, &d).unwrap();
        drop(f);
        let back = read_pfm(&path).unwrap();
        assert_eq!(back.get(1, 0), d.get(1, 0));
        assert_eq!(back.get(3, 2), d.get(3, 2));
    }

    #[test]
    fn reads_big_endian() {
        // 2x2, positive scale = big-endian, rows bottom-to-top.
        let mut buf = b"Pf\n2 2\n1.0\n".to_vec();
        for v in [3.0f32, 4.0, 1.0, 2.0] {
            buf.extend_from_slice(&v.to_be_bytes());
        }
        let d = parse_pfm(&buf, Path::new("be.pfm")).unwrap();
        assert_eq!(d.data, vec![1.0, 2.0, 3.0, 4.0]);
    }

    #[test]
    fn reads_three_channel_first_channel() {
        let mut buf = b"PF\n2 1\n-1.0\n".to_vec();
        for v in [5.0f32, 9.0, 9.0, 6.0, 9.0, 9.0] {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        let d = parse_pfm(&buf, Path::new("rgb.pfm")).unwrap();
        assert_eq!(d.data, vec![5.0, 6.0]);
    }

    #[test]
    fn truncated_file_is_an_error() {
        let mut buf = Vec::new();
        write_pfm(&mut buf, &sample()).unwrap();
        buf.truncate(buf.len() - 3);
        let err = parse_pfm(&buf, Path::new("cut.pfm"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("cut.pfm") && err.contains("truncated"),
            "{err}"
        );
        assert!(
            err.contains("need 60 bytes") && err.contains("found 57"),
            "{err}"
        );
    }

    #[test]
    fn bad_headers_are_errors() {
        for (bytes, want) in [
            (&b"P6\n2 2\n255\n"[..], "expected `Pf` or `PF`, found `P6`"),
            (b"Pf\n2", "expected the height"),
            (b"Pf\n0 2\n-1\n", "positive width"),
            (b"Pf\n2 2\nabc\n", "non-zero scale"),
            (b"", "expected `Pf` or `PF`"),
        ] {
            let err = parse_pfm(bytes, Path::new("x.pfm"))
                .unwrap_err()
                .to_string();
            assert!(err.contains(want), "{err} should contain {want}");
        }
    }

    #[test]
    fn huge_header_does_not_allocate() {
        let err = parse_pfm(b"Pf\n4000000000 4000000000\n-1\n", Path::new("big.pfm")).unwrap_err();
        assert!(err.to_string().contains("truncated"));
    }
}
