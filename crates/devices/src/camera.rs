//! Stereo endoscope frames and the camera that delivers them.

use imaging::RgbImage;

use crate::DeviceError;

/// A left/right pair captured at one instant (raw, not rectified).
#[derive(Clone, Debug, PartialEq)]
pub struct StereoFrame {
    /// Capture time on the device's clock, seconds.
    pub stamp_s: f64,
    pub left: RgbImage,
    pub right: RgbImage,
}

/// A stereo endoscope.
pub trait StereoCamera {
    fn name(&self) -> &str;
    /// The newest pair; blocks until one is available on a live camera.
    fn capture(&mut self) -> Result<StereoFrame, DeviceError>;
}

/// A boxed camera and a borrowed one are cameras too.
macro_rules! forward_camera {
    ($($ptr:ty),*) => {$(
        impl<C: StereoCamera + ?Sized> StereoCamera for $ptr {
            fn name(&self) -> &str {
                (**self).name()
            }
            fn capture(&mut self) -> Result<StereoFrame, DeviceError> {
                (**self).capture()
            }
        }
    )*};
}
forward_camera!(Box<C>, &mut C);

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
    fn replay_camera_plays_in_order_then_ends() {
        let frame = |t| StereoFrame {
            stamp_s: t,
            left: RgbImage::filled(2, 2, 0),
            right: RgbImage::filled(2, 2, 0),
        };
        let mut camera = ReplayCamera::new("rec", vec![frame(0.0), frame(0.033)]);
        assert_eq!(camera.capture().unwrap().stamp_s, 0.0);
        assert_eq!(camera.capture().unwrap().stamp_s, 0.033);
        assert_eq!(camera.remaining(), 0);
        assert!(matches!(camera.capture(), Err(DeviceError::Link { .. })));
    }
}
