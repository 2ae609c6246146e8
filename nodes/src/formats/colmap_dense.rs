//! COLMAP's dense maps (`stereo/depth_maps/*.bin`, `normal_maps/*.bin`):
//! an ASCII `W&H&C&` header, then little-endian f32 channel planes, each row
//! by row (COLMAP `Mat::Read`/`Mat::Write`).

use std::io::{self, Write};
use std::path::Path;

super::format_error!(
    /// A COLMAP `.bin` map that cannot be read.
    ColmapDenseError
);

/// Write a COLMAP `.bin` map: ASCII `W&H&C&`, then little-endian f32,
/// channel planes one after another, each row by row.
pub fn write_colmap_bin(
    w: &mut dyn Write,
    width: u32,
    height: u32,
    channels: u32,
    data: &[f32],
) -> io::Result<()> {
    let n = width as usize * height as usize * channels as usize;
    if data.len() != n {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "{width}x{height}x{channels} map holds {} values",
                data.len()
            ),
        ));
    }
    write!(w, "{width}&{height}&{channels}&")?;
    let mut buf = Vec::with_capacity(n * 4);
    for v in data {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    w.write_all(&buf)
}

/// A COLMAP `.bin` map: (width, height, channels, planar data).
pub type ColmapMap = (u32, u32, u32, Vec<f32>);

/// Read a COLMAP `.bin` map (as COLMAP's `Mat::Read` does).
pub fn read_colmap_bin(path: &Path) -> Result<ColmapMap, ColmapDenseError> {
    let bytes = std::fs::read(path).map_err(|e| ColmapDenseError::io(path, e))?;
    let mut fields = [0u32; 3];
    let mut pos = 0;
    for f in &mut fields {
        let start = pos;
        while pos < bytes.len() && bytes[pos] != b'&' && pos - start < 12 {
            pos += 1;
        }
        let text = std::str::from_utf8(&bytes[start..pos]).unwrap_or("");
        *f = text
            .trim()
            .parse()
            .ok()
            .filter(|_| bytes.get(pos) == Some(&b'&'))
            .ok_or_else(|| {
                ColmapDenseError::invalid(path, "not a COLMAP map: the header is not `W&H&C&`")
            })?;
        pos += 1;
    }
    let [w, h, c] = fields;
    let n = w as usize * h as usize * c as usize;
    let body = &bytes[pos..];
    if body.len() != n * 4 {
        return Err(ColmapDenseError::invalid(
            path,
            format!(
                "COLMAP map of {w}x{h}x{c} needs {} bytes of data, the file has {}",
                n * 4,
                body.len()
            ),
        ));
    }
    let data = body
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok((w, h, c, data))
}
