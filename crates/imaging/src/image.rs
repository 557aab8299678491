//! The image type: `Image<T, C>` owns `width * height * C` samples of type `T`, row-major,
//! channels interleaved (`data[(y * width + x) * C + c]`); `ImageView<T, C>` borrows the same
//! layout. Grey, RGB and float images are the aliases below.

use crate::error::{ImageError, Result};

/// An owned image: `width * height` pixels of `C` interleaved samples, row after row.
#[derive(Clone, Debug, PartialEq)]
pub struct Image<T, const C: usize> {
    width: usize,
    height: usize,
    data: Vec<T>,
}

/// A borrowed image in the same layout as [`Image`], e.g. a camera buffer that is not copied.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImageView<'a, T, const C: usize> {
    width: usize,
    height: usize,
    data: &'a [T],
}

/// 8-bit grey (or a class id per pixel).
pub type GrayImage = Image<u8, 1>;
/// 8-bit RGB, `r, g, b` interleaved.
pub type RgbImage = Image<u8, 3>;
/// One `f32` per pixel (disparity in pixels, depth in metres, `+inf` where unknown).
pub type FloatImage = Image<f32, 1>;
/// 16-bit grey (instance labels).
pub type Gray16Image = Image<u16, 1>;
/// A borrowed [`GrayImage`].
pub type GrayView<'a> = ImageView<'a, u8, 1>;
/// A borrowed [`RgbImage`].
pub type RgbView<'a> = ImageView<'a, u8, 3>;
/// A borrowed [`FloatImage`].
pub type FloatView<'a> = ImageView<'a, f32, 1>;

fn check_len(width: usize, height: usize, channels: usize, got: usize) -> Result<()> {
    let expected = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels))
        .unwrap_or(usize::MAX);
    if expected != got {
        return Err(ImageError::BufferLength {
            width,
            height,
            channels,
            expected,
            got,
        });
    }
    Ok(())
}

impl<T: Copy, const C: usize> Image<T, C> {
    /// Wraps a sample buffer; fails if its length is not `width * height * C` (buffers come
    /// from outside: decoders, ROS messages, renderers).
    pub fn new(width: usize, height: usize, data: Vec<T>) -> Result<Self> {
        check_len(width, height, C, data.len())?;
        Ok(Self { width, height, data })
    }

    /// Every sample set to `value`.
    pub fn filled(width: usize, height: usize, value: T) -> Self {
        Self {
            width,
            height,
            data: vec![value; width * height * C],
        }
    }

    /// Each pixel from `f(x, y)`.
    pub fn from_fn(width: usize, height: usize, mut f: impl FnMut(usize, usize) -> [T; C]) -> Self {
        let mut data = Vec::with_capacity(width * height * C);
        for y in 0..height {
            for x in 0..width {
                data.extend_from_slice(&f(x, y));
            }
        }
        Self { width, height, data }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// `(width, height)`.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Number of interleaved samples per pixel.
    pub const fn channels(&self) -> usize {
        C
    }

    /// The samples, row-major, channels interleaved.
    pub fn data(&self) -> &[T] {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut [T] {
        &mut self.data
    }

    pub fn into_data(self) -> Vec<T> {
        self.data
    }

    /// The samples of row `y`.
    pub fn row(&self, y: usize) -> &[T] {
        &self.data[y * self.width * C..(y + 1) * self.width * C]
    }

    /// The samples of pixel `(x, y)`, or `None` outside the image.
    pub fn pixel(&self, x: usize, y: usize) -> Option<[T; C]> {
        self.view().pixel(x, y)
    }

    /// Sets pixel `(x, y)`; outside the image nothing happens.
    pub fn put(&mut self, x: usize, y: usize, value: [T; C]) {
        if x < self.width && y < self.height {
            let i = (y * self.width + x) * C;
            self.data[i..i + C].copy_from_slice(&value);
        }
    }

    /// A borrowed view of the whole image.
    pub fn view(&self) -> ImageView<'_, T, C> {
        ImageView {
            width: self.width,
            height: self.height,
            data: &self.data,
        }
    }

    /// Each pixel mapped through `f`.
    pub fn map<U: Copy, const D: usize>(&self, f: impl FnMut([T; C]) -> [U; D]) -> Image<U, D> {
        self.view().map(f)
    }

    /// A copy of the `width` x `height` region whose top-left pixel is `(x, y)`, clipped to
    /// the image (so it may come out smaller, or empty).
    pub fn crop(&self, x: usize, y: usize, width: usize, height: usize) -> Image<T, C> {
        let (x0, y0) = (x.min(self.width), y.min(self.height));
        let (x1, y1) = (
            x.saturating_add(width).min(self.width),
            y.saturating_add(height).min(self.height),
        );
        let mut data = Vec::with_capacity((x1 - x0) * (y1 - y0) * C);
        for row in y0..y1 {
            data.extend_from_slice(&self.row(row)[x0 * C..x1 * C]);
        }
        Image {
            width: x1 - x0,
            height: y1 - y0,
            data,
        }
    }
}

impl<'a, T: Copy, const C: usize> ImageView<'a, T, C> {
    /// Borrows a sample buffer; fails if its length is not `width * height * C`.
    pub fn new(width: usize, height: usize, data: &'a [T]) -> Result<Self> {
        check_len(width, height, C, data.len())?;
        Ok(Self { width, height, data })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// `(width, height)`.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// The samples, row-major, channels interleaved.
    pub fn data(&self) -> &'a [T] {
        self.data
    }

    /// The samples of row `y`.
    pub fn row(&self, y: usize) -> &'a [T] {
        &self.data[y * self.width * C..(y + 1) * self.width * C]
    }

    /// The samples of pixel `(x, y)`, or `None` outside the image.
    pub fn pixel(&self, x: usize, y: usize) -> Option<[T; C]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = (y * self.width + x) * C;
        self.data[i..i + C].try_into().ok()
    }

    /// A copy that owns its samples.
    pub fn to_image(&self) -> Image<T, C> {
        Image {
            width: self.width,
            height: self.height,
            data: self.data.to_vec(),
        }
    }

    /// Each pixel mapped through `f`.
    pub fn map<U: Copy, const D: usize>(&self, mut f: impl FnMut([T; C]) -> [U; D]) -> Image<U, D> {
        let mut data = Vec::with_capacity(self.width * self.height * D);
        for px in self.data.chunks_exact(C) {
            let px: [T; C] = px.try_into().expect("chunks of C samples");
            data.extend_from_slice(&f(px));
        }
        Image {
            width: self.width,
            height: self.height,
            data,
        }
    }
}

impl<T: Copy> Image<T, 1> {
    /// The value at `(x, y)`; panics outside the image (use [`Image::pixel`] to check).
    pub fn get(&self, x: usize, y: usize) -> T {
        self.data[y * self.width + x]
    }

    /// Sets the value at `(x, y)`; panics outside the image.
    pub fn set(&mut self, x: usize, y: usize, value: T) {
        self.data[y * self.width + x] = value;
    }
}

impl<T: Copy> ImageView<'_, T, 1> {
    /// The value at `(x, y)`; panics outside the image.
    pub fn get(&self, x: usize, y: usize) -> T {
        self.data[y * self.width + x]
    }
}

impl<T: Copy> Image<T, 3> {
    /// The three samples at `(x, y)`; panics outside the image.
    pub fn get(&self, x: usize, y: usize) -> [T; 3] {
        self.view().get(x, y)
    }
}

impl<T: Copy> ImageView<'_, T, 3> {
    /// The three samples at `(x, y)`; panics outside the image.
    pub fn get(&self, x: usize, y: usize) -> [T; 3] {
        let i = 3 * (y * self.width + x);
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

/// Luma of one RGB pixel with ITU-R BT.601 weights (OpenCV's `COLOR_RGB2GRAY`), rounded: the
/// one grey conversion of the project, so that every path into the matcher sees the same grey.
pub fn luma(rgb: [u8; 3]) -> u8 {
    let y = 299 * rgb[0] as u32 + 587 * rgb[1] as u32 + 114 * rgb[2] as u32;
    ((y + 500) / 1000) as u8
}

impl RgbImage {
    /// Grey by [`luma`].
    pub fn to_gray(&self) -> GrayImage {
        self.view().to_gray()
    }
}

impl RgbView<'_> {
    /// Grey by [`luma`].
    pub fn to_gray(&self) -> GrayImage {
        self.map(|p| [luma(p)])
    }
}

impl GrayImage {
    /// RGB with the grey value in all three channels.
    pub fn to_rgb(&self) -> RgbImage {
        self.map(|[g]| [g, g, g])
    }
}
