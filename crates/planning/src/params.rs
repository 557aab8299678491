//! What the boundary planner can be told (TOML/JSON: every field optional, unknown fields
//! refused).

use crate::error::{invalid, Result};

/// Settings of [`crate::extract_boundary`]. Pixel quantities are in the left rectified image.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoundaryParams {
    /// Goal point spacing along the boundary: no two goal points are closer, and no kept
    /// boundary point is farther than this from a goal point (farthest-first traversal).
    pub spacing_m: f64,
    /// A pixel of one tissue pairs with the nearest pixel of the other within this distance;
    /// more than one pixel apart only where a mask leaves a gap between the tissues.
    pub max_pair_gap_px: f64,
    /// Side of the sampling window around each edge point (the paper's 10).
    pub window_px: usize,
    /// Fewer valid tissue pixels in the window than this share of it: no sample.
    pub min_valid_fraction: f64,
    /// Disparities farther than this many robust standard deviations from the window's fit
    /// (and from the boundary's depth profile) are outliers.
    pub outlier_sigmas: f64,
    /// Floor on the robust standard deviation of disparity, pixels (SGM's subpixel noise), so
    /// that a clean window does not reject good pixels.
    pub min_sigma_px: f64,
    /// Where the two tissues' own fits in a window differ by more than this at the edge point
    /// (pixels of disparity), the window holds two depth layers and the nearer is taken.
    pub layer_gap_px: f64,
    /// Half side of the matching window of the photometric refinement (when the rectified
    /// pair is given), pixels.
    pub refine_radius_px: usize,
    /// A window whose inliers scatter more than this about the fit (RMS) is rejected.
    pub max_window_rms_px: f64,
    /// Radius of the neighbourhood along the boundary over which its depth profile is fitted
    /// (and positions smoothed), pixels.
    pub profile_radius_px: f64,
    /// Fewer boundary points than this within `profile_radius_px`: the point is isolated.
    pub min_neighbours: usize,
    /// Edge points in a cluster (joined within `profile_radius_px`) of fewer than this are
    /// isolated: a fleck of one tissue in the other, not the boundary.
    pub min_cluster_points: usize,
    /// A point whose disparity is farther than this from its neighbourhood's profile is off
    /// the fitted surface, pixels.
    pub max_profile_residual_px: f64,
    /// A point farther than this from the quadratic fitted to the whole boundary's disparity
    /// (over the image) is off the surface, pixels.
    pub max_global_residual_px: f64,
    /// A goal point farther than this in depth from the line through its two path neighbours
    /// (at the ends: from the next point) is a depth jump.
    pub max_depth_jump_m: f64,
    /// Passes of the [1, 2, 1] / 4 smoothing along the ordered goal points (ends kept).
    pub smoothing_passes: usize,
}

impl Default for BoundaryParams {
    fn default() -> Self {
        Self {
            spacing_m: 0.002,
            max_pair_gap_px: 6.0,
            window_px: 10,
            min_valid_fraction: 0.4,
            outlier_sigmas: 3.0,
            min_sigma_px: 0.1,
            layer_gap_px: 0.2,
            max_window_rms_px: 0.5,
            refine_radius_px: 2,
            profile_radius_px: 12.0,
            min_neighbours: 8,
            min_cluster_points: 40,
            max_profile_residual_px: 0.4,
            max_global_residual_px: 1.0,
            max_depth_jump_m: 0.001,
            smoothing_passes: 1,
        }
    }
}

impl BoundaryParams {
    /// Checks every field; the error names the first bad one and its value.
    pub fn validate(&self) -> Result<()> {
        let positive = |name: &'static str, v: f64| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(invalid(name, v, "must be a positive number"))
            }
        };
        positive("spacing_m", self.spacing_m)?;
        if !(self.max_pair_gap_px >= 1.0 && self.max_pair_gap_px.is_finite()) {
            return Err(invalid(
                "max_pair_gap_px",
                self.max_pair_gap_px,
                "must be at least 1 pixel",
            ));
        }
        if self.window_px < 3 {
            return Err(invalid("window_px", self.window_px, "must be at least 3 pixels"));
        }
        if !(self.min_valid_fraction > 0.0 && self.min_valid_fraction <= 1.0) {
            return Err(invalid(
                "min_valid_fraction",
                self.min_valid_fraction,
                "must be in (0, 1]",
            ));
        }
        positive("outlier_sigmas", self.outlier_sigmas)?;
        positive("min_sigma_px", self.min_sigma_px)?;
        positive("layer_gap_px", self.layer_gap_px)?;
        positive("max_window_rms_px", self.max_window_rms_px)?;
        positive("profile_radius_px", self.profile_radius_px)?;
        positive("max_profile_residual_px", self.max_profile_residual_px)?;
        positive("max_global_residual_px", self.max_global_residual_px)?;
        positive("max_depth_jump_m", self.max_depth_jump_m)?;
        Ok(())
    }
}
