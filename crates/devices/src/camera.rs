//! Stereo endoscope frames and the camera that delivers them.

use crate::DeviceError;

/// An 8-bit image, row-major, channels interleaved (`channels = 3` is RGB8, 1 is grey).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    /// `height * width * channels` bytes, row after row.
    pub data: Vec<u8>,
}

impl Image {
    /// An image of the given size filled with zeros.
    pub fn zeros(width: usize, height: usize, channels: usize) -> Self {
        Self {
            width,
            height,
            channels,
            data: vec![0; width * height * channels],
        }
    }

    /// Wraps `data`, checking that its length matches the size (it comes from outside: a
    /// decoder, a ROS message, a renderer).
    pub fn from_data(width: usize, height: usize, channels: usize, data: Vec<u8>) -> Result<Self, DeviceError> {
        let expected = width.checked_mul(height).and_then(|n| n.checked_mul(channels));
        if expected != Some(data.len()) || channels == 0 {
            return Err(DeviceError::Link {
                device: "image".into(),
                message: format!(
                    "{width}x{height}x{channels} image needs {expected:?} bytes, got {}",
                    data.len()
                ),
            });
        }
        Ok(Self {
            width,
            height,
            channels,
            data,
        })
    }

    /// The channels of pixel (`x`, `y`), or `None` outside the image.
    pub fn pixel(&self, x: usize, y: usize) -> Option<&[u8]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let start = (y * self.width + x) * self.channels;
        self.data.get(start..start + self.channels)
    }

    /// Mutable channels of pixel (`x`, `y`), or `None` outside the image.
    pub fn pixel_mut(&mut self, x: usize, y: usize) -> Option<&mut [u8]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let start = (y * self.width + x) * self.channels;
        self.data.get_mut(start..start + self.channels)
    }
}

/// A left/right pair captured at one instant (raw, not rectified).
#[derive(Clone, Debug, PartialEq)]
pub struct StereoFrame {
    /// Capture time on the device's clock, seconds.
    pub stamp_s: f64,
    pub left: Image,
    pub right: Image,
}

/// A stereo endoscope.
pub trait StereoCamera {
    fn name(&self) -> &str;
    /// The newest pair; blocks until one is available on a live camera.
    fn capture(&mut self) -> Result<StereoFrame, DeviceError>;
}

impl<C: StereoCamera + ?Sized> StereoCamera for Box<C> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn capture(&mut self) -> Result<StereoFrame, DeviceError> {
        (**self).capture()
    }
}

/// Plays back recorded frames in order, then fails with [`DeviceError::Link`] ("end of
/// recording"): recorded data drives the loop like a live camera.
#[derive(Clone, Debug)]
pub struct ReplayCamera {
    name: String,
    frames: std::collections::VecDeque<StereoFrame>,
}

impl ReplayCamera {
    pub fn new(name: impl Into<String>, frames: Vec<StereoFrame>) -> Self {
        Self {
            name: name.into(),
            frames: frames.into(),
        }
    }

    /// Frames not yet captured.
    pub fn remaining(&self) -> usize {
        self.frames.len()
    }
}

impl StereoCamera for ReplayCamera {
    fn name(&self) -> &str {
        &self.name
    }

    fn capture(&mut self) -> Result<StereoFrame, DeviceError> {
        self.frames.pop_front().ok_or_else(|| DeviceError::Link {
            device: self.name.clone(),
            message: "end of recording".into(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_size_is_checked_and_pixels_are_row_major() {
        assert!(Image::from_data(4, 3, 3, vec![0; 35]).is_err());
        assert!(Image::from_data(4, 3, 0, vec![]).is_err());
        assert!(Image::from_data(usize::MAX, 2, 3, vec![]).is_err());
        let data: Vec<u8> = (0..36).collect();
        let mut image = Image::from_data(4, 3, 3, data).unwrap();
        assert_eq!(image.pixel(1, 2), Some(&[27u8, 28, 29][..]));
        assert_eq!(image.pixel(4, 0), None);
        image.pixel_mut(0, 1).unwrap()[2] = 200;
        assert_eq!(image.data[14], 200);
    }

    #[test]
    fn replay_camera_plays_in_order_then_ends() {
        let frame = |t| StereoFrame {
            stamp_s: t,
            left: Image::zeros(2, 2, 3),
            right: Image::zeros(2, 2, 3),
        };
        let mut camera = ReplayCamera::new("rec", vec![frame(0.0), frame(0.033)]);
        assert_eq!(camera.capture().unwrap().stamp_s, 0.0);
        assert_eq!(camera.capture().unwrap().stamp_s, 0.033);
        assert_eq!(camera.remaining(), 0);
        assert!(matches!(camera.capture(), Err(DeviceError::Link { .. })));
    }
}
