//! Image and ground-truth files: PNG (8-bit RGB, 16-bit labels) and Middlebury PFM.

use std::path::Path;

use anyhow::{bail, Context, Result};

use crate::io::write_atomic;

fn encode_png(width: usize, height: usize, color: image::ExtendedColorType, bytes: &[u8]) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    // Fast compression: datasets write thousands of frames; the files stay lossless.
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(bytes, width as u32, height as u32, color)
    .context("PNG encoding failed")?;
    Ok(out)
}

/// Writes an 8-bit RGB image (row-major) as PNG.
pub fn write_rgb_png(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<()> {
    if rgb.len() != width * height * 3 {
        bail!(
            "{}: {} bytes for a {width}x{height} RGB image",
            path.display(),
            rgb.len()
        );
    }
    write_atomic(path, &encode_png(width, height, image::ExtendedColorType::Rgb8, rgb)?)
}

/// Writes a 16-bit grey image (row-major) as PNG (big-endian samples, as PNG stores them).
pub fn write_gray16_png(path: &Path, width: usize, height: usize, values: &[u16]) -> Result<()> {
    if values.len() != width * height {
        bail!(
            "{}: {} values for a {width}x{height} image",
            path.display(),
            values.len()
        );
    }
    // The encoder takes native-endian u16 samples as bytes.
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
    write_atomic(path, &encode_png(width, height, image::ExtendedColorType::L16, &bytes)?)
}

/// Writes a float image (disparity in pixels or depth in metres, +inf where unknown) as a
/// Middlebury PFM, through the stereo crate's writer.
pub fn write_pfm(path: &Path, width: usize, height: usize, values: &[f32]) -> Result<()> {
    let image =
        stereo::Disparity::new(width, height, values.to_vec()).with_context(|| format!("{}", path.display()))?;
    stereo::write_pfm(path, &image)?;
    Ok(())
}
