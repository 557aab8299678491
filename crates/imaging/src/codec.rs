//! Image files: PNG and JPEG in (through the `image` crate), PNG out, and Middlebury PFM for
//! float images. Every error names the file. Writes are atomic ([`crate::write_atomic`]).

use std::path::Path;

use crate::error::{ImageError, Result};
use crate::fsio::write_atomic;
use crate::image::{luma, Gray16Image, GrayImage, Image, ImageView, RgbImage};

fn decode(path: &Path) -> Result<image::DynamicImage> {
    image::ImageReader::open(path)
        .map_err(|source| ImageError::Io {
            path: path.to_path_buf(),
            source,
        })?
        .with_guessed_format()
        .map_err(|source| ImageError::Io {
            path: path.to_path_buf(),
            source,
        })?
        .decode()
        .map_err(|source| ImageError::Decode {
            path: path.to_path_buf(),
            source,
        })
}

fn from_rgb8(img: image::RgbImage) -> Result<RgbImage> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    RgbImage::new(w, h, img.into_raw())
}

/// Reads a PNG or JPEG as 8-bit RGB (grey files are replicated into the three channels).
pub fn read_rgb(path: impl AsRef<Path>) -> Result<RgbImage> {
    from_rgb8(decode(path.as_ref())?.into_rgb8())
}

/// Reads a PNG or JPEG as 8-bit grey: grey files as they are, colour files through [`luma`],
/// the same conversion as [`RgbImage::to_gray`], so a file and its decoded colours give one grey.
pub fn read_gray(path: impl AsRef<Path>) -> Result<GrayImage> {
    let img = decode(path.as_ref())?;
    if img.color().has_color() {
        return Ok(from_rgb8(img.into_rgb8())?.map(|p| [luma(p)]));
    }
    let g = img.into_luma8();
    let (w, h) = (g.width() as usize, g.height() as usize);
    GrayImage::new(w, h, g.into_raw())
}

/// Reads a left/right pair as grey, refusing pairs of different sizes.
pub fn read_gray_pair(left: impl AsRef<Path>, right: impl AsRef<Path>) -> Result<(GrayImage, GrayImage)> {
    let (l, r) = (read_gray(left)?, read_gray(right)?);
    if l.size() != r.size() {
        return Err(ImageError::SizeMismatch {
            what: "left and right images",
            left: l.size(),
            right: r.size(),
        });
    }
    Ok((l, r))
}

/// Images that can be stored as PNG.
pub trait PngPixels {
    #[doc(hidden)]
    fn png_parts(&self) -> (u32, u32, image::ExtendedColorType, Vec<u8>);
}

impl PngPixels for ImageView<'_, u8, 1> {
    fn png_parts(&self) -> (u32, u32, image::ExtendedColorType, Vec<u8>) {
        let (w, h) = self.size();
        (w as u32, h as u32, image::ExtendedColorType::L8, self.data().to_vec())
    }
}

impl PngPixels for ImageView<'_, u8, 3> {
    fn png_parts(&self) -> (u32, u32, image::ExtendedColorType, Vec<u8>) {
        let (w, h) = self.size();
        (w as u32, h as u32, image::ExtendedColorType::Rgb8, self.data().to_vec())
    }
}

impl PngPixels for ImageView<'_, u16, 1> {
    fn png_parts(&self) -> (u32, u32, image::ExtendedColorType, Vec<u8>) {
        let (w, h) = self.size();
        // The encoder takes native-endian samples as bytes (PNG stores them big-endian).
        let bytes = self.data().iter().flat_map(|v| v.to_ne_bytes()).collect();
        (w as u32, h as u32, image::ExtendedColorType::L16, bytes)
    }
}

impl<const C: usize, T: Copy> PngPixels for Image<T, C>
where
    for<'a> ImageView<'a, T, C>: PngPixels,
{
    fn png_parts(&self) -> (u32, u32, image::ExtendedColorType, Vec<u8>) {
        self.view().png_parts()
    }
}

/// PNG bytes of an 8-bit grey, 8-bit RGB or 16-bit grey image (fast compression: datasets
/// write thousands of frames; the files stay lossless).
pub fn encode_png(img: &impl PngPixels) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let (w, h, colour, bytes) = img.png_parts();
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Adaptive,
    )
    .write_image(&bytes, w, h, colour)
    .map_err(|source| ImageError::Encode {
        path: "<memory>".into(),
        source,
    })?;
    Ok(out)
}

/// Writes an image as PNG, atomically.
pub fn write_png(path: impl AsRef<Path>, img: &impl PngPixels) -> Result<()> {
    let path = path.as_ref();
    let bytes = encode_png(img).map_err(|e| match e {
        ImageError::Encode { source, .. } => ImageError::Encode {
            path: path.to_path_buf(),
            source,
        },
        other => other,
    })?;
    write_atomic(path, &bytes)
}

/// Reads a 16-bit grey PNG (instance label images).
pub fn read_gray16(path: impl AsRef<Path>) -> Result<Gray16Image> {
    let g = decode(path.as_ref())?.into_luma16();
    let (w, h) = (g.width() as usize, g.height() as usize);
    Gray16Image::new(w, h, g.into_raw())
}
