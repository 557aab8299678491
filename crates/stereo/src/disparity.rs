//! Disparity maps: left-view disparity `d = x_left - x_right` in pixels, `f32`, `+inf` where
//! no reliable match exists.

use crate::error::Result;
use imaging::GrayImage;

/// A left-view disparity map, row-major `data[y * width + x]`; invalid pixels hold `+inf`.
#[derive(Debug, Clone, PartialEq)]
pub struct Disparity {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl Disparity {
    /// Wraps a buffer; any non-finite value is normalised to `+inf` (the invalid marker).
    pub fn new(width: usize, height: usize, mut data: Vec<f32>) -> Result<Self> {
        if width.checked_mul(height) != Some(data.len()) {
            return Err(imaging::ImageError::BufferLength {
                width,
                height,
                channels: 1,
                expected: width.saturating_mul(height),
                got: data.len(),
            }
            .into());
        }
        for v in &mut data {
            if !v.is_finite() {
                *v = f32::INFINITY;
            }
        }
        Ok(Self { width, height, data })
    }

    /// A map with every pixel invalid.
    pub fn invalid(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![f32::INFINITY; width * height],
        }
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

    /// Raw values, `+inf` where invalid.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// The values as a float image view (`+inf` where invalid).
    pub fn view(&self) -> imaging::FloatView<'_> {
        imaging::FloatView::new(self.width, self.height, &self.data).expect("one value per pixel")
    }

    /// Disparity in pixels at `(x, y)`, or `None` where invalid.
    pub fn get(&self, x: usize, y: usize) -> Option<f32> {
        let v = self.data[y * self.width + x];
        v.is_finite().then_some(v)
    }

    /// Grey-level picture for looking at: `lo_px` maps to 1, `hi_px` to 255 (clamped), invalid
    /// pixels to 0. Not for storing data (use PFM).
    pub fn to_gray_image(&self, lo_px: f32, hi_px: f32) -> GrayImage {
        let span = (hi_px - lo_px).max(f32::MIN_POSITIVE);
        let data = self
            .data
            .iter()
            .map(|&v| {
                if v.is_finite() {
                    (1.0 + 254.0 * ((v - lo_px) / span).clamp(0.0, 1.0)).round() as u8
                } else {
                    0
                }
            })
            .collect();
        GrayImage::new(self.width, self.height, data).expect("one value per pixel")
    }

    /// Fraction of pixels holding a valid disparity.
    pub fn density(&self) -> f64 {
        if self.data.is_empty() {
            return 0.0;
        }
        self.data.iter().filter(|v| v.is_finite()).count() as f64 / self.data.len() as f64
    }
}
