//! PFM disparity files in the Middlebury layout: header `Pf` (one channel), `width height`,
//! scale `-1.0` (negative = little endian), rows stored bottom to top, `+inf` where invalid.

use crate::disparity::Disparity;
use crate::error::{Result, StereoError};
use std::path::Path;

/// Writes `disp` as a little-endian grayscale PFM (temp file + rename).
pub fn write_pfm(path: impl AsRef<Path>, disp: &Disparity) -> Result<()> {
    let (w, h) = disp.size();
    let mut bytes = format!("Pf\n{w} {h}\n-1.0\n").into_bytes();
    bytes.reserve(4 * w * h);
    for y in (0..h).rev() {
        for &v in &disp.data()[y * w..(y + 1) * w] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    crate::fsio::write_atomically(path.as_ref(), &bytes)
}

/// Reads a grayscale PFM (either endianness); non-finite values become `+inf` (invalid).
pub fn read_pfm(path: impl AsRef<Path>) -> Result<Disparity> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| StereoError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let bad = |reason: &str| StereoError::PfmFormat {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    };
    // Three whitespace-separated header tokens after the magic, then exactly one whitespace
    // byte before the raster.
    let mut pos = 0;
    let mut tokens = Vec::with_capacity(4);
    while tokens.len() < 4 {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos {
            return Err(bad("truncated header"));
        }
        tokens.push(std::str::from_utf8(&bytes[start..pos]).map_err(|_| bad("non-ASCII header"))?);
    }
    if pos >= bytes.len() {
        return Err(bad("no raster after header"));
    }
    pos += 1;
    match tokens[0] {
        "Pf" => {}
        "PF" => return Err(bad("colour PFM (PF) is not a disparity map; expected Pf")),
        _ => return Err(bad("missing Pf magic")),
    }
    let w: usize = tokens[1].parse().map_err(|_| bad("width is not a number"))?;
    let h: usize = tokens[2].parse().map_err(|_| bad("height is not a number"))?;
    let scale: f32 = tokens[3].parse().map_err(|_| bad("scale is not a number"))?;
    if scale == 0.0 || !scale.is_finite() {
        return Err(bad("scale must be a non-zero number"));
    }
    let little_endian = scale < 0.0;
    let n = w.checked_mul(h).ok_or_else(|| bad("size overflows"))?;
    let raster = &bytes[pos..];
    if raster.len() != 4 * n {
        return Err(bad(&format!(
            "raster has {} bytes, {w}x{h} needs {}",
            raster.len(),
            4 * n
        )));
    }
    let mut data = vec![0f32; n];
    for (i, c) in raster.chunks_exact(4).enumerate() {
        let b = [c[0], c[1], c[2], c[3]];
        let v = if little_endian {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        };
        let (row_from_bottom, x) = (i / w, i % w);
        data[(h - 1 - row_from_bottom) * w + x] = v;
    }
    Disparity::new(w, h, data)
}
