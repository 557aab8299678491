//! The hook tip's own disparity, matched on the instrument's pixels only.
//!
//! A hook is a few pixels thick: SGM's census windows around its tip hold more tissue than
//! metal, and the smoothness term pulls the tip's disparity towards the tissue behind it
//! (measured on the simulator at 320x256: 0.5-1 px too small, 2-4 mm too deep, when the tip is
//! a few mm above the tissue). Matching only the pixels the perception model calls instrument,
//! near the tip, along the rectified row, has no background in it: zero-mean normalised
//! cross-correlation over those pixels, sampled in the right image with bilinear interpolation
//! at quarter-pixel steps, refined by a parabola through the best three.
//!
//! The pixels are the hook's *surface*, the working point its wire's *axis*: the wire (0.6 mm
//! radius) faces the camera up to a radius nearer, and the pixels behind the tip lie along a
//! wire that slants in depth. Matched as one disparity they gave the tip 0.2-1.4 mm too near
//! on validation seeds 101-108 (`dissect bench tip`). [`HookSurface`] says each pixel's
//! disparity relative to the working point's from the hook's drawing, and the match searches
//! the working point's disparity with every pixel shifted by its own offset.

use imaging::GrayImage;
use nalgebra::Vector3;
use stereo::RectifiedStereo;

/// How the tip is matched.
#[derive(Clone, Debug, PartialEq)]
pub struct TipMatch {
    /// Instrument pixels within this distance of the tip (each axis) are matched, pixels.
    pub radius_px: usize,
    /// Fewer instrument pixels than this near the tip: no disparity.
    pub min_pixels: usize,
    /// Correlation below this at the best disparity: no disparity.
    pub min_zncc: f64,
}

impl Default for TipMatch {
    fn default() -> Self {
        Self {
            radius_px: 6,
            min_pixels: 12,
            min_zncc: 0.85,
        }
    }
}

/// The hook's wire as capsules in C (axis segments with their radii), for the disparity each
/// pixel on it has relative to the working point's.
#[derive(Clone, Debug)]
pub struct HookSurface {
    camera: RectifiedStereo,
    /// The working point, C, metres.
    tip_c: Vector3<f64>,
    /// Axis ends and radius of each piece of wire, C, metres.
    wire: Vec<(Vector3<f64>, Vector3<f64>, f64)>,
}

impl HookSurface {
    /// The hook with its working point at `tip_c` and its wire through `bend_c` and `stem_c`
    /// (the tip frame's origin), with [`kinematics`]' radii.
    pub fn new(camera: &RectifiedStereo, tip_c: Vector3<f64>, bend_c: Vector3<f64>, stem_c: Vector3<f64>) -> Self {
        Self {
            camera: *camera,
            tip_c,
            wire: vec![
                (bend_c, tip_c, kinematics::HOOK_TIP_RADIUS_M),
                (stem_c, bend_c, kinematics::HOOK_STEM_RADIUS_M),
            ],
        }
    }

    /// The disparity of the hook's surface seen at pixel (`x`, `y`) less the working point's,
    /// pixels. A pixel whose ray misses the drawing (the model's pose or mask a little off)
    /// takes the nearest axis point, brought a side-on wire's mean (pi/4 radius) nearer.
    pub fn offset_px(&self, x: f64, y: f64) -> f64 {
        let c = &self.camera;
        let ray = Vector3::from(c.ray(x, y));
        let depth = self
            .hit_depth_m(&ray)
            .unwrap_or_else(|| self.nearest_axis_depth_m(&ray));
        let fb = c.fx_px * c.baseline_m;
        fb / depth - fb / self.tip_c.z
    }

    /// Depth of the first point of the wire on `ray` (z = 1 scaled): the wire as spheres a
    /// quarter radius apart along each axis (the union is within 2 % of a radius of the capsule).
    fn hit_depth_m(&self, ray: &Vector3<f64>) -> Option<f64> {
        let rr = ray.norm_squared();
        let mut best: Option<f64> = None;
        for (a, b, r) in &self.wire {
            let n = ((b - a).norm() / (0.25 * r)).ceil() as usize + 1;
            for k in 0..=n {
                let s = a + (b - a) * (k as f64 / n as f64);
                let us = ray.dot(&s);
                let disc = us * us - rr * (s.norm_squared() - r * r);
                if disc >= 0.0 {
                    let z = (us - disc.sqrt()) / rr;
                    if z > 0.0 && best.is_none_or(|nearest| z < nearest) {
                        best = Some(z);
                    }
                }
            }
        }
        best
    }

    /// Depth of the axis point nearest `ray`, less pi/4 of that wire's radius.
    fn nearest_axis_depth_m(&self, ray: &Vector3<f64>) -> f64 {
        let u = ray.normalize();
        let mut best = (f64::INFINITY, self.tip_c.z);
        for (a, b, r) in &self.wire {
            let n = 16;
            for k in 0..=n {
                let s = a + (b - a) * (k as f64 / n as f64);
                let off = (s - u * u.dot(&s)).norm();
                if off < best.0 {
                    best = (off, s.z - std::f64::consts::FRAC_PI_4 * r);
                }
            }
        }
        best.1
    }
}

/// The disparity a side-on wire of `radius_m` adds at depth `depth_m`, pixels: what is known
/// of the surface before the hook's orientation is (the registration's first poses).
pub fn side_on_offset_px(camera: &RectifiedStereo, depth_m: f64, radius_m: f64) -> f64 {
    let fb = camera.fx_px * camera.baseline_m;
    fb / (depth_m - std::f64::consts::FRAC_PI_4 * radius_m) - fb / depth_m
}

/// The disparity (left column minus right column) at the working point, from the instrument
/// pixels around `centre_px`, each expected at that disparity plus `offset_px(x, y)` (its
/// surface's, [`HookSurface::offset_px`]; `|_, _| 0.0` for one disparity over all), within
/// `range_px` (inclusive); `None` where too few pixels, too weak a match or a best match at
/// the end of the range (the true one may lie beyond).
pub fn match_tip(
    left: &GrayImage,
    right: &GrayImage,
    instrument: &[bool],
    centre_px: [f64; 2],
    range_px: [f64; 2],
    params: &TipMatch,
    offset_px: &dyn Fn(f64, f64) -> f64,
) -> Option<f64> {
    let (w, h) = (left.width(), left.height());
    if !centre_px.iter().all(|v| v.is_finite()) || !range_px.iter().all(|v| v.is_finite()) {
        return None;
    }
    if instrument.len() != w * h || right.size() != (w, h) || range_px[0] >= range_px[1] {
        return None;
    }
    let (u, v) = (centre_px[0].round() as isize, centre_px[1].round() as isize);
    let r = params.radius_px as isize;
    // (column, row, grey level, disparity offset)
    let mut pixels: Vec<(usize, usize, f64, f64)> = Vec::new();
    for y in (v - r).max(0)..=(v + r).min(h as isize - 1) {
        for x in (u - r).max(0)..=(u + r).min(w as isize - 1) {
            let (x, y) = (x as usize, y as usize);
            if instrument[y * w + x] {
                let offset = offset_px(x as f64, y as f64);
                if !offset.is_finite() {
                    return None;
                }
                pixels.push((x, y, f64::from(left.get(x, y)), offset));
            }
        }
    }
    if pixels.len() < params.min_pixels.max(3) {
        return None;
    }
    let n = pixels.len() as f64;
    let mean_l = pixels.iter().map(|p| p.2).sum::<f64>() / n;
    let var_l = pixels.iter().map(|p| (p.2 - mean_l).powi(2)).sum::<f64>();
    if var_l < 1e-6 * n {
        return None;
    }
    let step = 0.25;
    let count = ((range_px[1] - range_px[0]) / step).floor() as usize + 1;
    let mut scores = Vec::with_capacity(count);
    let mut values = vec![0.0; pixels.len()];
    for k in 0..count {
        let d = range_px[0] + k as f64 * step;
        let mut inside = true;
        for (value, &(x, y, _, offset)) in values.iter_mut().zip(&pixels) {
            let xr = x as f64 - d - offset;
            if xr < 0.0 || xr > (w - 1) as f64 {
                inside = false;
                break;
            }
            let x0 = xr.floor() as usize;
            let x1 = (x0 + 1).min(w - 1);
            let t = xr - x0 as f64;
            *value = (1.0 - t) * f64::from(right.get(x0, y)) + t * f64::from(right.get(x1, y));
        }
        if !inside {
            scores.push(f64::NEG_INFINITY);
            continue;
        }
        let mean_r = values.iter().sum::<f64>() / n;
        let (mut cross, mut var_r) = (0.0, 0.0);
        for (value, p) in values.iter().zip(&pixels) {
            cross += (p.2 - mean_l) * (value - mean_r);
            var_r += (value - mean_r).powi(2);
        }
        scores.push(if var_r > 0.0 {
            cross / (var_l * var_r).sqrt()
        } else {
            0.0
        });
    }
    let (best, &score) = scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    if score < params.min_zncc || best == 0 || best + 1 == count {
        return None;
    }
    let (a, b, c) = (scores[best - 1], score, scores[best + 1]);
    let denom = a - 2.0 * b + c;
    let offset = if denom < 0.0 {
        (0.5 * (a - c) / denom).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    Some(range_px[0] + (best as f64 + offset) * step)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A thin bright bar (4 px, soft 1 px edges as a renderer's anti-aliasing leaves them) at
    /// disparity 7.3 px over a textured background at 3 px.
    fn scene() -> (GrayImage, GrayImage, Vec<bool>) {
        let (w, h) = (64, 32);
        let texture = |x: f64, y: f64| 80.0 + 40.0 * (0.7 * x).sin() * (0.45 * y).cos();
        // How much of the pixel at (x, y) the bar covers.
        let cover = |x: f64, y: f64| (2.5 - (x - 30.0 - 0.3 * y).abs()).clamp(0.0, 1.0);
        let intensity = |x: f64, y: f64, d_bar: f64, d_bg: f64| {
            let (xb, xg) = (x + d_bar, x + d_bg);
            let c = cover(xb, y);
            c * (170.0 + 25.0 * (0.9 * xb).sin() + y) + (1.0 - c) * texture(xg, y)
        };
        let left = GrayImage::from_fn(w, h, |x, y| [intensity(x as f64, y as f64, 0.0, 0.0).round() as u8]);
        let right = GrayImage::from_fn(w, h, |x, y| [intensity(x as f64, y as f64, 7.3, 3.0).round() as u8]);
        let mask = (0..w * h)
            .map(|i| cover((i % w) as f64, (i / w) as f64) > 0.5)
            .collect();
        (left, right, mask)
    }

    #[test]
    fn the_bar_is_matched_on_its_own_pixels_not_the_background() {
        let (left, right, mask) = scene();
        let d = match_tip(
            &left,
            &right,
            &mask,
            [35.0, 16.0],
            [4.0, 11.0],
            &TipMatch::default(),
            &|_, _| 0.0,
        )
        .unwrap();
        assert!((d - 7.3).abs() < 0.3, "{d}");
    }

    /// The bar ending at row 16, its disparity growing 0.08 px a row away from its end (a wire
    /// slanting towards the camera behind its tip): 7.3 px at the end.
    fn slanted_scene() -> (GrayImage, GrayImage, Vec<bool>) {
        let (w, h) = (64, 32);
        let d_bar = |y: f64| 7.3 + 0.08 * (16.0 - y);
        let texture = |x: f64, y: f64| 80.0 + 40.0 * (0.7 * x).sin() * (0.45 * y).cos();
        let cover = |x: f64, y: f64| {
            if y > 16.0 {
                0.0
            } else {
                (3.5 - (x - 30.0 - 0.3 * y).abs()).clamp(0.0, 1.0)
            }
        };
        let intensity = |x: f64, y: f64, right: bool| {
            let (xb, xg) = if right { (x + d_bar(y), x + 3.0) } else { (x, x) };
            let c = cover(xb, y);
            c * (150.0 + 40.0 * (0.9 * xb + 0.6 * y).sin()) + (1.0 - c) * texture(xg, y)
        };
        let left = GrayImage::from_fn(w, h, |x, y| [intensity(x as f64, y as f64, false).round() as u8]);
        let right = GrayImage::from_fn(w, h, |x, y| [intensity(x as f64, y as f64, true).round() as u8]);
        let mask = (0..w * h)
            .map(|i| cover((i % w) as f64, (i / w) as f64) > 0.5)
            .collect();
        (left, right, mask)
    }

    #[test]
    fn a_wire_slanting_in_depth_is_matched_at_its_end_with_its_pixels_offsets() {
        let (left, right, mask) = slanted_scene();
        let end = [30.0 + 0.3 * 16.0, 16.0];
        let params = TipMatch::default();
        let flat = match_tip(&left, &right, &mask, end, [4.0, 11.0], &params, &|_, _| 0.0).unwrap();
        let slanted = match_tip(&left, &right, &mask, end, [4.0, 11.0], &params, &|_, y| {
            0.08 * (16.0 - y)
        })
        .unwrap();
        // One disparity over the patch is the patch's middle rows': ~3 rows behind the end.
        assert!(flat - 7.3 > 0.15, "flat {flat}");
        // (Measured: 7.58 flat, 7.38 with the offsets: the bar's soft edges hold some background.)
        assert!((slanted - 7.3).abs() < 0.1, "slanted {slanted}");
    }

    #[test]
    fn the_hook_surface_is_a_radius_nearer_on_the_axis_and_finite_off_it() {
        let camera = RectifiedStereo {
            fx_px: 475.0,
            fy_px: 475.0,
            cx_px: 319.5,
            cy_px: 255.5,
            baseline_m: 0.0045,
            doffs_px: 0.0,
        };
        let fb = camera.fx_px * camera.baseline_m;
        // Side-on: the wire runs across the view at 80 mm, the tip at the centre of the view.
        let z = 0.08;
        let tip = Vector3::new(0.0, 0.0, z);
        let surface = HookSurface::new(
            &camera,
            tip,
            tip + Vector3::new(0.0045, 0.0, 0.0),
            tip + Vector3::new(0.0045, -0.004, 0.0),
        );
        // Two pixels along the wire from the tip: the wire's nearest surface, a radius nearer.
        let on_axis = surface.offset_px(camera.cx_px + 2.0, camera.cy_px);
        let expected = fb / (z - kinematics::HOOK_TIP_RADIUS_M) - fb / z;
        assert!(
            (on_axis - expected).abs() < 0.02 * expected,
            "{on_axis} against {expected}"
        );
        // Beyond the wire's end: no hit, the nearest axis point pi/4 of a radius nearer.
        let off = surface.offset_px(camera.cx_px - 30.0, camera.cy_px + 30.0);
        let side_on = side_on_offset_px(&camera, z, kinematics::HOOK_TIP_RADIUS_M);
        assert!((off - side_on).abs() < 1e-9, "{off} against {side_on}");
        // Slanting away from the camera behind the tip: pixels behind it are deeper.
        let away = HookSurface::new(
            &camera,
            tip,
            tip + Vector3::new(0.003, 0.0, 0.003),
            tip + Vector3::new(0.003, -0.004, 0.003),
        );
        assert!(away.offset_px(camera.cx_px + 10.0, camera.cy_px) < 0.0);
    }

    #[test]
    fn no_pixels_or_a_peak_at_the_range_end_give_none() {
        let (left, right, mask) = scene();
        let none = vec![false; mask.len()];
        assert_eq!(
            match_tip(
                &left,
                &right,
                &none,
                [35.0, 16.0],
                [4.0, 11.0],
                &TipMatch::default(),
                &|_, _| 0.0
            ),
            None
        );
        // The true disparity lies beyond the range searched.
        assert_eq!(
            match_tip(
                &left,
                &right,
                &mask,
                [35.0, 16.0],
                [1.0, 5.0],
                &TipMatch::default(),
                &|_, _| 0.0
            ),
            None
        );
        assert_eq!(
            match_tip(
                &left,
                &right,
                &mask,
                [f64::NAN, 16.0],
                [4.0, 11.0],
                &TipMatch::default(),
                &|_, _| 0.0
            ),
            None
        );
    }
}
