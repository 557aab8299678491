//! PFM float images in the Middlebury layout: header `Pf` (one channel), `width height`, scale
//! `-1.0` (negative = little endian), rows stored bottom to top, `+inf` where unknown.

use std::path::Path;

use crate::error::{ImageError, Result};
use crate::fsio::write_atomic;
use crate::image::{FloatImage, FloatView};

/// PFM bytes of a one-channel float image (little endian).
pub fn encode_pfm(img: FloatView<'_>) -> Vec<u8> {
    let (w, h) = img.size();
    let mut bytes = format!("Pf\n{w} {h}\n-1.0\n").into_bytes();
    bytes.reserve(4 * w * h);
    for y in (0..h).rev() {
        for &v in img.row(y) {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
    }
    bytes
}

/// Writes a one-channel float image as PFM, atomically.
pub fn write_pfm(path: impl AsRef<Path>, img: FloatView<'_>) -> Result<()> {
    write_atomic(path.as_ref(), &encode_pfm(img))
}

/// Reads a one-channel PFM of either endianness.
pub fn read_pfm(path: impl AsRef<Path>) -> Result<FloatImage> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| ImageError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode_pfm(&bytes).map_err(|reason| ImageError::Pfm {
        path: path.to_path_buf(),
        reason,
    })
}

fn decode_pfm(bytes: &[u8]) -> std::result::Result<FloatImage, String> {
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
            return Err("truncated header".into());
        }
        tokens.push(std::str::from_utf8(&bytes[start..pos]).map_err(|_| "non-ASCII header".to_string())?);
    }
    if pos >= bytes.len() {
        return Err("no raster after header".into());
    }
    pos += 1;
    match tokens[0] {
        "Pf" => {}
        "PF" => return Err("colour PFM (PF); expected one channel (Pf)".into()),
        _ => return Err("missing Pf magic".into()),
    }
    let w: usize = tokens[1]
        .parse()
        .map_err(|_| format!("width {:?} is not a number", tokens[1]))?;
    let h: usize = tokens[2]
        .parse()
        .map_err(|_| format!("height {:?} is not a number", tokens[2]))?;
    let scale: f32 = tokens[3]
        .parse()
        .map_err(|_| format!("scale {:?} is not a number", tokens[3]))?;
    if scale == 0.0 || !scale.is_finite() {
        return Err(format!("scale {scale} must be a non-zero number"));
    }
    let little_endian = scale < 0.0;
    let n = w.checked_mul(h).ok_or("size overflows")?;
    let raster = &bytes[pos..];
    if raster.len() != 4 * n {
        return Err(format!("raster has {} bytes, {w}x{h} needs {}", raster.len(), 4 * n));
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
    FloatImage::new(w, h, data).map_err(|e| e.to_string())
}
