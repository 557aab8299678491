//! Minimal owned 8-bit images (row-major, contiguous) and PNG/JPEG loading.
//!
//! Our own types rather than `image` crate types so that the matcher sees plain slices and the
//! public API does not change when the decoder crate does.

use crate::error::{Result, StereoError};
use std::path::Path;

/// 8-bit grayscale image, row-major, `data[y * width + x]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrayImage {
    width: usize,
    height: usize,
    data: Vec<u8>,
}

/// 8-bit RGB image, row-major, interleaved `r, g, b`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    width: usize,
    height: usize,
    data: Vec<u8>,
}

fn check_len(width: usize, height: usize, channels: usize, got: usize) -> Result<()> {
    let expected = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels))
        .unwrap_or(usize::MAX);
    if expected != got {
        return Err(StereoError::BufferLength {
            width,
            height,
            channels,
            expected,
            got,
        });
    }
    Ok(())
}

impl GrayImage {
    /// Wraps a pixel buffer; fails if its length is not `width * height`.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self> {
        check_len(width, height, 1, data.len())?;
        Ok(Self { width, height, data })
    }

    /// For buffers whose length is right by construction.
    pub(crate) fn from_parts(width: usize, height: usize, data: Vec<u8>) -> Self {
        debug_assert_eq!(data.len(), width * height);
        Self { width, height, data }
    }

    /// Image filled with one value.
    pub fn filled(width: usize, height: usize, value: u8) -> Self {
        Self {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// `(width, height)`, the order used in size errors.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    pub fn data(&self) -> &[u8] {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    /// Pixel at `(x, y)`; panics when out of bounds like slice indexing.
    pub fn get(&self, x: usize, y: usize) -> u8 {
        self.data[y * self.width + x]
    }

    pub fn row(&self, y: usize) -> &[u8] {
        &self.data[y * self.width..(y + 1) * self.width]
    }

    /// Resamples to `new_width x new_height` by area averaging (each output pixel is the mean
    /// of the input area it covers), which is what keeps texture statistics honest when
    /// shrinking; a factor-2 shrink is exactly the mean of 2x2 blocks.
    pub fn resize_area(&self, new_width: usize, new_height: usize) -> Result<Self> {
        let plane = resize_area_plane(&self.data, 1, (self.width, self.height), (new_width, new_height))?;
        Ok(Self {
            width: new_width,
            height: new_height,
            data: plane,
        })
    }
}

impl RgbImage {
    /// Wraps an interleaved RGB buffer; fails if its length is not `3 * width * height`.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self> {
        check_len(width, height, 3, data.len())?;
        Ok(Self { width, height, data })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// `[r, g, b]` at `(x, y)`.
    pub fn get(&self, x: usize, y: usize) -> [u8; 3] {
        let i = 3 * (y * self.width + x);
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// Luma with ITU-R BT.601 weights (as OpenCV's `COLOR_RGB2GRAY`), rounded.
    pub fn to_gray(&self) -> GrayImage {
        let data = self
            .data
            .chunks_exact(3)
            .map(|p| {
                let y = 299 * p[0] as u32 + 587 * p[1] as u32 + 114 * p[2] as u32;
                ((y + 500) / 1000) as u8
            })
            .collect();
        GrayImage {
            width: self.width,
            height: self.height,
            data,
        }
    }

    /// Area-averaging resize, as [`GrayImage::resize_area`].
    pub fn resize_area(&self, new_width: usize, new_height: usize) -> Result<Self> {
        let plane = resize_area_plane(&self.data, 3, (self.width, self.height), (new_width, new_height))?;
        Ok(Self {
            width: new_width,
            height: new_height,
            data: plane,
        })
    }
}

/// For each output index, the input indices it covers and their weights (summing to 1).
fn area_weights(src: usize, dst: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|o| {
            let start = o as f64 * scale;
            let end = (o + 1) as f64 * scale;
            let mut taps = Vec::new();
            let mut i = start.floor() as usize;
            while (i as f64) < end && i < src {
                let lo = start.max(i as f64);
                let hi = end.min((i + 1) as f64);
                if hi > lo {
                    taps.push((i, ((hi - lo) / scale) as f32));
                }
                i += 1;
            }
            taps
        })
        .collect()
}

fn resize_area_plane(
    data: &[u8],
    channels: usize,
    (w, h): (usize, usize),
    (nw, nh): (usize, usize),
) -> Result<Vec<u8>> {
    if nw == 0 || nh == 0 || w == 0 || h == 0 {
        return Err(crate::error::invalid(
            "new size",
            format!("cannot resize {w}x{h} to {nw}x{nh}: sizes must be positive"),
        ));
    }
    let wx = area_weights(w, nw);
    let wy = area_weights(h, nh);
    // Horizontal pass into f32 rows, then vertical pass.
    let mut tmp = vec![0f32; h * nw * channels];
    for y in 0..h {
        let src = &data[y * w * channels..(y + 1) * w * channels];
        let dst = &mut tmp[y * nw * channels..(y + 1) * nw * channels];
        for (ox, taps) in wx.iter().enumerate() {
            for c in 0..channels {
                dst[ox * channels + c] = taps.iter().map(|&(ix, wgt)| src[ix * channels + c] as f32 * wgt).sum();
            }
        }
    }
    let mut out = vec![0u8; nh * nw * channels];
    for (oy, taps) in wy.iter().enumerate() {
        let dst = &mut out[oy * nw * channels..(oy + 1) * nw * channels];
        for (i, v) in dst.iter_mut().enumerate() {
            let s: f32 = taps.iter().map(|&(iy, wgt)| tmp[iy * nw * channels + i] * wgt).sum();
            *v = s.round().clamp(0.0, 255.0) as u8;
        }
    }
    Ok(out)
}

fn open(path: &Path) -> Result<image::DynamicImage> {
    image::open(path).map_err(|source| StereoError::ImageRead {
        path: path.to_path_buf(),
        source,
    })
}

/// Loads a PNG or JPEG as 8-bit grayscale (colour is converted to luma).
pub fn load_gray(path: impl AsRef<Path>) -> Result<GrayImage> {
    let img = open(path.as_ref())?.into_luma8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    GrayImage::new(w, h, img.into_raw())
}

/// Loads a rectified left/right pair as grayscale, rejecting pairs of different sizes.
pub fn load_gray_pair(left: impl AsRef<Path>, right: impl AsRef<Path>) -> Result<(GrayImage, GrayImage)> {
    let (l, r) = (load_gray(left)?, load_gray(right)?);
    if l.size() != r.size() {
        return Err(StereoError::SizeMismatch {
            left: l.size(),
            right: r.size(),
        });
    }
    Ok((l, r))
}

/// Loads a PNG or JPEG as 8-bit RGB (grayscale is replicated).
pub fn load_rgb(path: impl AsRef<Path>) -> Result<RgbImage> {
    let img = open(path.as_ref())?.into_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    RgbImage::new(w, h, img.into_raw())
}

/// Saves a grayscale image as PNG (temp file + rename).
pub fn save_gray_png(path: impl AsRef<Path>, img: &GrayImage) -> Result<()> {
    save_png(path.as_ref(), img.data(), img.size(), image::ExtendedColorType::L8)
}

/// Saves an RGB image as PNG (temp file + rename).
pub fn save_rgb_png(path: impl AsRef<Path>, img: &RgbImage) -> Result<()> {
    save_png(path.as_ref(), img.data(), img.size(), image::ExtendedColorType::Rgb8)
}

fn save_png(path: &Path, data: &[u8], (w, h): (usize, usize), colour: image::ExtendedColorType) -> Result<()> {
    use image::ImageEncoder;
    let mut bytes = Vec::new();
    image::codecs::png::PngEncoder::new(&mut bytes)
        .write_image(data, w as u32, h as u32, colour)
        .map_err(|source| StereoError::ImageWrite {
            path: path.to_path_buf(),
            source,
        })?;
    crate::fsio::write_atomically(path, &bytes)
}
