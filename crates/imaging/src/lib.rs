//! Images for every crate of `dissect`: one type, [`Image<T, C>`] (owned) and [`ImageView<T, C>`]
//! (borrowed), `width * height` pixels of `C` interleaved samples of type `T`, row after row.
//! The aliases are the pixels the project uses: [`GrayImage`] (8-bit grey, or a class id per
//! pixel), [`RgbImage`] (8-bit RGB), [`FloatImage`] (disparity in pixels, depth in metres,
//! `+inf` where unknown) and [`Gray16Image`] (instance labels).
//!
//! Also here, once each for the whole project: the grey conversion ([`luma`], BT.601 as
//! OpenCV), area resizing and bilinear sampling (pixel centres at whole coordinates, COCO's
//! convention), the file codecs (PNG and JPEG in, PNG and PFM out), the atomic file writer
//! ([`write_atomic`]: temp file, then rename) and the connected-component labeller
//! ([`label_components`]).
//!
//! ```
//! use imaging::{GrayImage, RgbImage};
//! // A 4x2 RGB image: red on the left half, white on the right.
//! let rgb = RgbImage::from_fn(4, 2, |x, _| if x < 2 { [255, 0, 0] } else { [255, 255, 255] });
//! let grey: GrayImage = rgb.to_gray();
//! assert_eq!(grey.get(0, 0), 76); // 0.299 * 255, rounded
//! assert_eq!(grey.get(3, 1), 255);
//! // Halving averages 2x2 blocks; bilinear sampling reads between pixel centres.
//! let half = grey.resize_area(2, 1)?;
//! assert_eq!(half.data(), &[76, 255]);
//! assert_eq!(grey.bilinear(1.5, 0.0), [(76.0 + 255.0) / 2.0]);
//! // Files: PNG round trip, written atomically.
//! let path = std::env::temp_dir().join(format!("imaging-lib-doc-{}.png", std::process::id()));
//! imaging::write_png(&path, &rgb)?;
//! assert_eq!(imaging::read_rgb(&path)?, rgb);
//! assert_eq!(imaging::read_gray(&path)?, grey); // the same grey as to_gray
//! # std::fs::remove_file(&path).unwrap();
//! # Ok::<(), imaging::ImageError>(())
//! ```

mod codec;
mod components;
mod error;
mod fsio;
mod image;
mod pfm;
mod resize;

pub use crate::image::{
    luma, FloatImage, FloatView, Gray16Image, GrayImage, GrayView, Image, ImageView, RgbImage, RgbView,
};
pub use codec::{encode_png, read_gray, read_gray16, read_gray_pair, read_rgb, write_png, PngPixels};
pub use components::{label_components, Components, Connectivity};
pub use error::{ImageError, Result};
pub use fsio::write_atomic;
pub use pfm::{encode_pfm, read_pfm, write_pfm};
pub use resize::Sample;
