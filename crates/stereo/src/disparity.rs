//! Disparity maps: left-view disparity `d = x_left - x_right` in pixels, `f32`, `+inf` where
//! no reliable match exists.

use crate::error::Result;
use imaging::{FloatImage, FloatView, GrayImage};

/// A left-view disparity map: a float image whose invalid pixels hold `+inf` (and only
/// those: every non-finite value is normalised to it).
#[derive(Debug, Clone, PartialEq)]
pub struct Disparity {
    image: FloatImage,
}

impl Disparity {
    /// Wraps a buffer (`data[y * width + x]`); any non-finite value becomes `+inf`.
    pub fn new(width: usize, height: usize, mut data: Vec<f32>) -> Result<Self> {
        for v in &mut data {
            if !v.is_finite() {
                *v = f32::INFINITY;
            }
        }
        Ok(Self {
            image: FloatImage::new(width, height, data)?,
        })
    }

    /// A map with every pixel invalid.
    pub fn invalid(width: usize, height: usize) -> Self {
        Self {
            image: FloatImage::filled(width, height, f32::INFINITY),
        }
    }

    pub fn width(&self) -> usize {
        self.image.width()
    }

    pub fn height(&self) -> usize {
        self.image.height()
    }

    pub fn size(&self) -> (usize, usize) {
        self.image.size()
    }

    /// Raw values, `+inf` where invalid.
    pub fn data(&self) -> &[f32] {
        self.image.data()
    }

    /// The values as a float image view (`+inf` where invalid).
    pub fn view(&self) -> FloatView<'_> {
        self.image.view()
    }

    /// Disparity in pixels at `(x, y)`, or `None` where invalid or outside the map.
    pub fn get(&self, x: usize, y: usize) -> Option<f32> {
        let [v] = self.image.pixel(x, y)?;
        v.is_finite().then_some(v)
    }

    /// Grey-level picture for looking at: `lo_px` maps to 1, `hi_px` to 255 (clamped), invalid
    /// pixels to 0. Not for storing data (use PFM).
    pub fn to_gray_image(&self, lo_px: f32, hi_px: f32) -> GrayImage {
        let span = (hi_px - lo_px).max(f32::MIN_POSITIVE);
        self.image.map(|[v]| {
            if v.is_finite() {
                [(1.0 + 254.0 * ((v - lo_px) / span).clamp(0.0, 1.0)).round() as u8]
            } else {
                [0]
            }
        })
    }

    /// Fraction of pixels holding a valid disparity.
    pub fn density(&self) -> f64 {
        let data = self.image.data();
        if data.is_empty() {
            return 0.0;
        }
        data.iter().filter(|v| v.is_finite()).count() as f64 / data.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn get_is_none_where_invalid_or_outside_the_map() {
        let d = Disparity::new(3, 2, vec![1.0, f32::NAN, 2.0, 3.0, 4.0, 5.0]).unwrap();
        assert_eq!(d.get(0, 0), Some(1.0));
        assert_eq!(d.get(1, 0), None);
        assert_eq!(d.get(2, 1), Some(5.0));
        // A window reaching past the map (the loop's windows near its border) reads nothing.
        assert_eq!(d.get(3, 0), None);
        assert_eq!(d.get(0, 2), None);
        assert_eq!(d.get(usize::MAX, usize::MAX), None);
    }
}
