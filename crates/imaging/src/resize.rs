//! Area-averaging resize (OpenCV's `INTER_AREA`: each output pixel is the mean of the input
//! area it covers, fractional pixels weighted by the part covered) and bilinear sampling.

use crate::error::{ImageError, Result};
use crate::image::{Image, ImageView};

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

impl<const C: usize> ImageView<'_, u8, C> {
    /// Area-averaging resize to `new_width x new_height`. For whole-number factors (the
    /// usual halving) each output pixel is the exactly rounded mean of its block.
    pub fn resize_area(&self, new_width: usize, new_height: usize) -> Result<Image<u8, C>> {
        let (w, h) = self.size();
        if new_width == 0 || new_height == 0 || w == 0 || h == 0 {
            return Err(ImageError::Size(format!(
                "cannot resize {w}x{h} to {new_width}x{new_height}: sizes must be positive"
            )));
        }
        if (w, h) == (new_width, new_height) {
            return Ok(self.to_image());
        }
        let (nw, nh) = (new_width, new_height);
        let wx = area_weights(w, nw);
        let wy = area_weights(h, nh);
        let data = self.data();
        // Horizontal pass into f32 rows, then the vertical pass.
        let mut tmp = vec![0f32; h * nw * C];
        for y in 0..h {
            let src = &data[y * w * C..(y + 1) * w * C];
            let dst = &mut tmp[y * nw * C..(y + 1) * nw * C];
            for (ox, taps) in wx.iter().enumerate() {
                for c in 0..C {
                    dst[ox * C + c] = taps.iter().map(|&(ix, wgt)| src[ix * C + c] as f32 * wgt).sum();
                }
            }
        }
        let mut out = vec![0u8; nh * nw * C];
        for (oy, taps) in wy.iter().enumerate() {
            let dst = &mut out[oy * nw * C..(oy + 1) * nw * C];
            for (i, v) in dst.iter_mut().enumerate() {
                let s: f32 = taps.iter().map(|&(iy, wgt)| tmp[iy * nw * C + i] * wgt).sum();
                *v = s.round().clamp(0.0, 255.0) as u8;
            }
        }
        Image::new(nw, nh, out)
    }
}

impl<const C: usize> Image<u8, C> {
    /// Area-averaging resize; see [`ImageView::resize_area`].
    pub fn resize_area(&self, new_width: usize, new_height: usize) -> Result<Image<u8, C>> {
        self.view().resize_area(new_width, new_height)
    }
}

/// Sample types bilinear interpolation reads as `f64`.
pub trait Sample: Copy {
    fn to_f64(self) -> f64;
}

impl Sample for u8 {
    fn to_f64(self) -> f64 {
        self as f64
    }
}

impl Sample for u16 {
    fn to_f64(self) -> f64 {
        self as f64
    }
}

impl Sample for f32 {
    fn to_f64(self) -> f64 {
        self as f64
    }
}

impl<T: Sample, const C: usize> ImageView<'_, T, C> {
    /// Bilinear interpolation at the continuous position `(x, y)`, pixel centres at whole
    /// coordinates (COCO's and the renderer's convention). Neighbours outside the image count
    /// as zero (black), so the value fades out over the last half pixel of the border.
    pub fn bilinear(&self, x: f64, y: f64) -> [f64; C] {
        let (w, h) = self.size();
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let mut out = [0.0; C];
        if !(x0 >= -1.0 && y0 >= -1.0 && x0 < w as f64 && y0 < h as f64) {
            return out;
        }
        let (x0, y0) = (x0 as i64, y0 as i64);
        for (dy, wy) in [(0, 1.0 - fy), (1, fy)] {
            for (dx, wx) in [(0, 1.0 - fx), (1, fx)] {
                let (u, v) = (x0 + dx, y0 + dy);
                if u < 0 || v < 0 || u >= w as i64 || v >= h as i64 {
                    continue;
                }
                let i = (v as usize * w + u as usize) * C;
                for (c, o) in out.iter_mut().enumerate() {
                    *o += wx * wy * self.data()[i + c].to_f64();
                }
            }
        }
        out
    }

    /// Bilinear interpolation at `(x, y)` with the position clamped into the image (edge
    /// pixels extend outwards), as for remapping where the border should not darken. `None`
    /// when the position is not finite.
    pub fn bilinear_clamped(&self, x: f64, y: f64) -> Option<[f64; C]> {
        let (w, h) = self.size();
        if !(x.is_finite() && y.is_finite()) || w == 0 || h == 0 {
            return None;
        }
        let x = x.clamp(0.0, (w - 1) as f64);
        let y = y.clamp(0.0, (h - 1) as f64);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let d = self.data();
        let mut out = [0.0; C];
        for (c, o) in out.iter_mut().enumerate() {
            let p = |u: usize, v: usize| d[(v * w + u) * C + c].to_f64();
            let top = p(x0, y0) + (p(x1, y0) - p(x0, y0)) * fx;
            let bottom = p(x0, y1) + (p(x1, y1) - p(x0, y1)) * fx;
            *o = top + (bottom - top) * fy;
        }
        Some(out)
    }
}

impl<T: Sample, const C: usize> Image<T, C> {
    /// See [`ImageView::bilinear`].
    pub fn bilinear(&self, x: f64, y: f64) -> [f64; C] {
        self.view().bilinear(x, y)
    }
}
