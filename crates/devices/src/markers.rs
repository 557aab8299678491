//! A tracker of the fiducial markers the seed paper calibrates the arms with.

use geometry::Pose;

use crate::DeviceError;

/// An external camera watching a marker on the arm's base and one clipped near the instrument
/// tip (the seed paper: ArUco markers and a ZED mini). Arm calibration records what it sees at
/// each stop of the joint sweeps; the loop never uses it.
pub trait MarkerTracker {
    fn name(&self) -> &str;
    /// One frame's pose of the tip marker `T` in the base marker's frame `R` (`g_rt`); an error
    /// when either marker is not seen.
    fn g_rt(&mut self) -> Result<Pose, DeviceError>;
}

impl<T: MarkerTracker + ?Sized> MarkerTracker for Box<T> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn g_rt(&mut self) -> Result<Pose, DeviceError> {
        (**self).g_rt()
    }
}
