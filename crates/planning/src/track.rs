//! Following a planned boundary on later frames (breathing moves the tissue a few mm): the
//! boundary extracted again from a new frame is registered to the planned one by a
//! translation, and the path moves with it.
//!
//! A translation, because over the few centimetres of a boundary and the few millimetres of
//! a breath the tissue moves nearly rigidly, and three numbers estimated from tens of points
//! are far steadier than each point re-extracted on its own (0.3-0.5 mm apiece). Point to
//! polyline: a new extraction samples the boundary at other places along it than the plan
//! did, so each new point is compared with the nearest point ON the planned polyline, not
//! with the nearest planned point. What this cannot see is motion along a straight
//! boundary (a point slid along the line is still on it): the path then stays on the
//! boundary, shifted along it, which is what the cut needs. New points past either end of
//! the plan say nothing about the shift and are left out.

use stereo::GrayImage;

use crate::error::{invalid, Result};

/// How a new frame's boundary is registered to the plan's.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShiftParams {
    /// A new point farther than this from the (shifted) planned boundary is an outlier.
    pub max_residual_m: f64,
    /// Fewer inliers than this: no estimate from this frame.
    pub min_inliers: usize,
    /// The inliers' residual above this (root mean square): no estimate from this frame.
    pub max_rms_m: f64,
    /// One frame's shift from the boundary is this uncertain, per axis, metres
    /// ([`ShiftFilter`]).
    pub measurement_sd_m: f64,
    /// One frame's shift from the tissue's texture ([`match_patch`]) is this uncertain
    /// across the view, metres.
    pub texture_sd_m: f64,
    /// Half the side of the texture patches, pixels (0: no texture tracking).
    pub texture_half_px: usize,
    /// How hard the tissue may accelerate, per axis, m/s² (breathing of amplitude A and
    /// period P peaks at A (2 pi / P)²: 5 mm/s² for 2 mm at 4 s; twice that follows it
    /// with little lag and takes a third off one frame's noise).
    pub accel_sd_m_s2: f64,
}

impl Default for ShiftParams {
    fn default() -> Self {
        Self {
            max_residual_m: 0.0015,
            min_inliers: 4,
            max_rms_m: 0.0006,
            measurement_sd_m: 0.0003,
            texture_sd_m: 0.00015,
            texture_half_px: 10,
            accel_sd_m_s2: 0.01,
        }
    }
}

impl ShiftParams {
    /// Checks every field; the error names the first bad one and its value.
    pub fn validate(&self) -> Result<()> {
        if !(self.max_residual_m > 0.0 && self.max_residual_m.is_finite()) {
            return Err(invalid(
                "max_residual_m",
                self.max_residual_m,
                "must be a positive number",
            ));
        }
        if self.min_inliers < 3 {
            return Err(invalid("min_inliers", self.min_inliers, "must be at least 3"));
        }
        if !(self.max_rms_m > 0.0 && self.max_rms_m.is_finite()) {
            return Err(invalid("max_rms_m", self.max_rms_m, "must be a positive number"));
        }
        if !(self.measurement_sd_m > 0.0 && self.measurement_sd_m.is_finite()) {
            return Err(invalid(
                "measurement_sd_m",
                self.measurement_sd_m,
                "must be a positive number",
            ));
        }
        if !(self.texture_sd_m > 0.0 && self.texture_sd_m.is_finite()) {
            return Err(invalid("texture_sd_m", self.texture_sd_m, "must be a positive number"));
        }
        if !(self.accel_sd_m_s2 >= 0.0 && self.accel_sd_m_s2.is_finite()) {
            return Err(invalid("accel_sd_m_s2", self.accel_sd_m_s2, "must be zero or positive"));
        }
        Ok(())
    }
}

/// How far the boundary moved between the plan's frame and a later one.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct BoundaryShift {
    /// Add to a planned point to get where it is now; camera frame C, metres.
    pub offset_c: [f64; 3],
    /// New points that agreed with the shifted plan.
    pub inliers: usize,
    /// Their distance to it, root mean square, metres.
    pub rms_m: f64,
    /// How uncertain the shift is in the directions seen, metres (the filter's weight).
    pub sd_m: f64,
    /// Which directions the points saw the shift in: the mean over the inliers of the
    /// projection across the planned boundary there (`I - t t^T`, `t` its direction). A
    /// straight boundary leaves the shift along it unseen (an eigenvalue of 0); the filter
    /// ([`ShiftFilter`]) takes the shift only in the directions seen.
    pub seen_c: [[f64; 3]; 3],
}

/// Iterations of the point-to-polyline fit: each takes the mean residual of the inliers.
const ITERATIONS: usize = 20;
/// The fit has converged when an iteration moves the offset by less than this, metres.
const CONVERGED_M: f64 = 1e-7;

/// Registers `observed_c` (a new frame's boundary points) to the planned polyline
/// `planned_c` by a translation, starting from `guess_c` (the last frame's offset: the
/// tissue moves little between frames). `None` when too few points agree or they agree too
/// loosely ([`ShiftParams`]).
///
/// ```
/// use planning::track::{boundary_shift, ShiftParams};
/// // A bent boundary, seen again 1 mm to the right and 2 mm deeper, sampled elsewhere on it.
/// let planned: Vec<[f64; 3]> = (0..20).map(|i| [i as f64 * 1e-3, (i as f64 * 1e-3).powi(2) * 20.0, 0.08]).collect();
/// let observed: Vec<[f64; 3]> = (2..18)
///     .map(|i| {
///         let x = i as f64 * 1e-3 + 0.4e-3;
///         [x + 1e-3, x * x * 20.0, 0.082]
///     })
///     .collect();
/// // The last frame's offset, 0.5 mm short in depth, is where the fit starts.
/// let shift = boundary_shift(&planned, &observed, [1e-3, 0.0, 1.5e-3], &ShiftParams::default())?.expect("they agree");
/// assert!((shift.offset_c[0] - 1e-3).abs() < 2e-5 && (shift.offset_c[2] - 2e-3).abs() < 2e-5);
/// # Ok::<(), planning::PlanningError>(())
/// ```
pub fn boundary_shift(
    planned_c: &[[f64; 3]],
    observed_c: &[[f64; 3]],
    guess_c: [f64; 3],
    params: &ShiftParams,
) -> Result<Option<BoundaryShift>> {
    params.validate()?;
    if planned_c.len() < 2 {
        return Err(invalid(
            "planned_c",
            planned_c.len(),
            "the plan needs at least 2 points",
        ));
    }
    for (name, points) in [("planned_c", planned_c), ("observed_c", observed_c)] {
        if points.iter().flatten().any(|v| !v.is_finite()) {
            return Err(invalid(name, "a non-finite coordinate", "points must be finite"));
        }
    }
    let mut offset = guess_c;
    let mut fit = None;
    for _ in 0..ITERATIONS {
        let mut sum = [0.0; 3];
        let (mut inliers, mut sq) = (0usize, 0.0);
        let mut seen = [[0.0; 3]; 3];
        for o in observed_c {
            let q = [o[0] - offset[0], o[1] - offset[1], o[2] - offset[2]];
            let Some((r, t)) = residual_to_polyline(&q, planned_c) else {
                continue;
            };
            let d2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
            if d2 <= params.max_residual_m * params.max_residual_m {
                inliers += 1;
                sq += d2;
                for k in 0..3 {
                    sum[k] += r[k];
                    for j in 0..3 {
                        seen[k][j] += f64::from(u8::from(k == j)) - t[k] * t[j];
                    }
                }
            }
        }
        if inliers < params.min_inliers {
            return Ok(None);
        }
        let step = sum.map(|s| s / inliers as f64);
        for k in 0..3 {
            offset[k] += step[k];
        }
        let seen = seen.map(|row| row.map(|v| v / inliers as f64));
        fit = Some((inliers, (sq / inliers as f64).sqrt(), seen));
        if step.iter().map(|s| s * s).sum::<f64>().sqrt() < CONVERGED_M {
            break;
        }
    }
    Ok(fit
        .filter(|&(_, rms, _)| rms <= params.max_rms_m)
        .map(|(inliers, rms_m, seen_c)| BoundaryShift {
            offset_c: offset,
            inliers,
            rms_m,
            sd_m: params.measurement_sd_m,
            seen_c,
        }))
}

/// The shift over time: a constant-velocity Kalman filter over the frames' shifts. One
/// frame's shift is a few tenths of a millimetre noisy (SGM, the matching, which part of the
/// boundary the hook hides); breathing is smooth, so the filter averages the noise out and,
/// through the velocity, does not lag behind the motion. A frame's shift counts only in the
/// directions its points saw ([`BoundaryShift::seen_c`]): along a straight boundary the shift
/// stays what it was, rather than taking the guess back as if it were seen and coasting on
/// it. Without frames the velocity fades (`COAST_S`): the path stops where the boundary was
/// last seen instead of running off. Its prediction a cycle ahead is where the path should be
/// when the arm gets there.
///
/// ```
/// use planning::track::{ShiftFilter, ShiftParams, BoundaryShift};
/// let mut filter = ShiftFilter::new(&ShiftParams::default())?;
/// // The tissue moving at 2 mm/s along x, seen in every direction every 1/15 s.
/// let all = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
/// for k in 0..60 {
///     let t = k as f64 / 15.0;
///     let shift = BoundaryShift { offset_c: [0.002 * t, 0.0, 0.0], inliers: 20, rms_m: 2e-4, sd_m: 3e-4, seen_c: all };
///     filter.update(t, &[shift]);
/// }
/// let ahead = filter.predict(4.0);
/// assert!((ahead[0] - 0.008).abs() < 1e-4);
/// # Ok::<(), planning::PlanningError>(())
/// ```
#[derive(Clone, Debug)]
pub struct ShiftFilter {
    accel_var: f64,
    /// Position then velocity, C.
    x: nalgebra::Vector6<f64>,
    p: nalgebra::Matrix6<f64>,
    t_s: Option<f64>,
}

/// Without a frame that placed the boundary, the velocity fades with this time constant,
/// seconds.
const COAST_S: f64 = 0.3;
/// Directions a frame saw with less than this weight (of 1) count as not seen.
const UNSEEN: f64 = 0.1;

impl ShiftFilter {
    /// At rest (no shift, no motion) until frames say otherwise.
    pub fn new(params: &ShiftParams) -> Result<Self> {
        params.validate()?;
        let p0 = params.measurement_sd_m * params.measurement_sd_m;
        // Breathing's peak velocity is a few mm/s: the initial velocity is that uncertain.
        let v0 = 0.005f64.powi(2);
        let mut p = nalgebra::Matrix6::zeros();
        for k in 0..3 {
            p[(k, k)] = p0;
            p[(k + 3, k + 3)] = v0;
        }
        Ok(Self {
            accel_var: params.accel_sd_m_s2 * params.accel_sd_m_s2,
            x: nalgebra::Vector6::zeros(),
            p,
            t_s: None,
        })
    }

    /// Brings the filter to `t_s` and takes this frame's shifts (none: the frame did not place
    /// the boundary; several: e.g. the boundary's and the texture's, each in the directions it
    /// saw). Returns the filtered shift now (C, metres).
    pub fn update(&mut self, t_s: f64, shifts: &[BoundaryShift]) -> [f64; 3] {
        let dt = self.t_s.map_or(0.0, |t0| (t_s - t0).max(0.0));
        self.t_s = Some(self.t_s.map_or(t_s, |t0| t0.max(t_s)));
        let mut f = nalgebra::Matrix6::identity();
        let mut q = nalgebra::Matrix6::zeros();
        let fade = if shifts.is_empty() { (-dt / COAST_S).exp() } else { 1.0 };
        for k in 0..3 {
            f[(k, k + 3)] = dt;
            f[(k + 3, k + 3)] = fade;
            q[(k, k)] = self.accel_var * dt.powi(4) / 4.0;
            q[(k, k + 3)] = self.accel_var * dt.powi(3) / 2.0;
            q[(k + 3, k)] = q[(k, k + 3)];
            q[(k + 3, k + 3)] = self.accel_var * dt * dt;
        }
        self.x = f * self.x;
        self.p = f * self.p * f.transpose() + q;
        for shift in shifts.iter().filter(|s| {
            s.offset_c
                .iter()
                .chain(s.seen_c.iter().flatten())
                .all(|v| v.is_finite())
        }) {
            // One scalar update along each direction the frame saw (the eigenvectors of its
            // `seen_c`), its noise the frame's over how much it saw there; none along the rest.
            let seen = nalgebra::Matrix3::from_fn(|i, j| shift.seen_c[i][j]);
            let eigen = nalgebra::SymmetricEigen::new(seen);
            let z = nalgebra::Vector3::from(shift.offset_c);
            for (i, &weight) in eigen.eigenvalues.iter().enumerate() {
                if weight.is_nan() || weight < UNSEEN {
                    continue;
                }
                let u = eigen.eigenvectors.column(i).into_owned();
                let mut h = nalgebra::Vector6::zeros();
                h.fixed_rows_mut::<3>(0).copy_from(&u);
                let r = shift.sd_m.powi(2) / weight.min(1.0);
                let ph = self.p * h;
                let s = h.dot(&ph) + r;
                let k = ph / s;
                self.x += k * (u.dot(&z) - h.dot(&self.x));
                self.p -= k * ph.transpose();
            }
        }
        self.position()
    }

    fn position(&self) -> [f64; 3] {
        [self.x[0], self.x[1], self.x[2]]
    }

    /// The shift the filter expects at `t_s` (at or after the last update).
    pub fn predict(&self, t_s: f64) -> [f64; 3] {
        let dt = self.t_s.map_or(0.0, |t0| (t_s - t0).max(0.0));
        [0, 1, 2].map(|k| self.x[k] + self.x[k + 3] * dt)
    }
}

/// A patch of the plan's left image around a boundary point: its texture says how far the
/// tissue slid in the image, along the boundary too, which the boundary alone cannot say.
#[derive(Clone, Debug)]
pub struct TexturePatch {
    /// Where its centre was in the plan's frame, pixels.
    pub center_px: [f64; 2],
    /// The boundary point it is centred on, C, metres.
    pub xyz_c: [f64; 3],
    half: usize,
    /// Zero-mean, unit-norm grey values, row after row.
    values: Vec<f64>,
}

/// Patches whose grey values vary less than this (standard deviation, grey levels) have too
/// little texture to be matched.
const MIN_TEXTURE_SD: f64 = 4.0;
/// A match with a normalised cross-correlation below this is not taken.
const MIN_NCC: f64 = 0.8;

/// Patches of `2 half + 1` pixels a side of the plan's left image `grey`, centred on the
/// boundary points' pixels (`points`: pixel and C), where they are fully inside and textured.
pub fn texture_patches(grey: &GrayImage, points: &[([f64; 2], [f64; 3])], half: usize) -> Vec<TexturePatch> {
    points
        .iter()
        .filter_map(|&(px, xyz_c)| {
            let (cx, cy) = (px[0].round() as isize, px[1].round() as isize);
            let values = window(grey, cx, cy, half)?;
            let (mean, norm) = moments(&values);
            (norm / ((values.len() as f64).sqrt()) >= MIN_TEXTURE_SD).then(|| TexturePatch {
                center_px: [cx as f64, cy as f64],
                xyz_c,
                half,
                values: values.iter().map(|v| (v - mean) / norm).collect(),
            })
        })
        .collect()
}

/// Where `patch` is in `grey` now: searched within `search_px` of its centre moved by
/// `predicted_px`; the image shift since the plan (sub-pixel) and its correlation. `None`
/// when the best match is weak (the hook over it) or on the search's edge.
pub fn match_patch(
    grey: &GrayImage,
    patch: &TexturePatch,
    predicted_px: [f64; 2],
    search_px: usize,
) -> Option<([f64; 2], f64)> {
    let s = search_px as isize;
    let (px, py) = (
        (patch.center_px[0] + predicted_px[0]).round() as isize,
        (patch.center_px[1] + predicted_px[1]).round() as isize,
    );
    let side = (2 * s + 1) as usize;
    let mut scores = vec![f64::NEG_INFINITY; side * side];
    for dy in -s..=s {
        for dx in -s..=s {
            let Some(values) = window(grey, px + dx, py + dy, patch.half) else {
                continue;
            };
            let (mean, norm) = moments(&values);
            if norm <= 0.0 {
                continue;
            }
            let ncc: f64 = values
                .iter()
                .zip(&patch.values)
                .map(|(v, p)| (v - mean) * p)
                .sum::<f64>()
                / norm;
            scores[((dy + s) as usize) * side + (dx + s) as usize] = ncc;
        }
    }
    let (best, &ncc) = scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    let (bx, by) = (best % side, best / side);
    if ncc < MIN_NCC || bx == 0 || by == 0 || bx == side - 1 || by == side - 1 {
        return None;
    }
    // A parabola through the peak and its neighbours, each way.
    let vertex = |a: f64, b: f64, c: f64| {
        let d = a - 2.0 * b + c;
        if d.is_finite() && d < 0.0 {
            (0.5 * (a - c) / d).clamp(-0.5, 0.5)
        } else {
            0.0
        }
    };
    let at = |x: usize, y: usize| scores[y * side + x];
    let sub_x = vertex(at(bx - 1, by), ncc, at(bx + 1, by));
    let sub_y = vertex(at(bx, by - 1), ncc, at(bx, by + 1));
    let found = [
        (px + bx as isize - s) as f64 + sub_x,
        (py + by as isize - s) as f64 + sub_y,
    ];
    Some(([found[0] - patch.center_px[0], found[1] - patch.center_px[1]], ncc))
}

fn window(grey: &GrayImage, cx: isize, cy: isize, half: usize) -> Option<Vec<f64>> {
    let h = half as isize;
    if cx - h < 0 || cy - h < 0 || cx + h >= grey.width() as isize || cy + h >= grey.height() as isize {
        return None;
    }
    let mut values = Vec::with_capacity((2 * half + 1).pow(2));
    for y in cy - h..=cy + h {
        let row = grey.row(y as usize);
        values.extend(row[(cx - h) as usize..=(cx + h) as usize].iter().map(|&v| f64::from(v)));
    }
    Some(values)
}

/// Mean, and the norm of the values less their mean.
fn moments(values: &[f64]) -> (f64, f64) {
    let mean = values.iter().sum::<f64>() / values.len() as f64;
    (mean, values.iter().map(|v| (v - mean).powi(2)).sum::<f64>().sqrt())
}

/// `q` minus its nearest point on the polyline, and the polyline's unit direction there;
/// `None` when that nearest point is one of the polyline's two ends (past the ends a point
/// says nothing about the polyline's position along it).
fn residual_to_polyline(q: &[f64; 3], line: &[[f64; 3]]) -> Option<([f64; 3], [f64; 3])> {
    let mut best: Option<(f64, [f64; 3], [f64; 3], bool)> = None;
    let last = line.len() - 2;
    for (i, w) in line.windows(2).enumerate() {
        let (a, b) = (w[0], w[1]);
        let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let aq = [q[0] - a[0], q[1] - a[1], q[2] - a[2]];
        let len2 = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2];
        let t_raw = if len2 > 0.0 {
            (aq[0] * ab[0] + aq[1] * ab[1] + aq[2] * ab[2]) / len2
        } else {
            0.0
        };
        let t = t_raw.clamp(0.0, 1.0);
        let r = [aq[0] - t * ab[0], aq[1] - t * ab[1], aq[2] - t * ab[2]];
        let d2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
        let at_end = (i == 0 && t_raw < 0.0) || (i == last && t_raw > 1.0);
        if best.is_none_or(|(b, ..)| d2 < b) {
            let len = len2.sqrt().max(f64::MIN_POSITIVE);
            best = Some((d2, r, ab.map(|v| v / len), at_end));
        }
    }
    best.filter(|&(.., at_end)| !at_end).map(|(_, r, t, _)| (r, t))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arc(n: usize, from: f64, to: f64, offset: [f64; 3]) -> Vec<[f64; 3]> {
        (0..n)
            .map(|i| {
                let a = from + (to - from) * i as f64 / (n - 1) as f64;
                [
                    0.02 * a.cos() + offset[0],
                    0.02 * a.sin() + offset[1],
                    0.08 + 0.005 * a + offset[2],
                ]
            })
            .collect()
    }

    #[test]
    fn recovers_a_shift_of_a_curved_boundary_sampled_elsewhere_with_outliers() {
        let planned = arc(15, 0.0, 1.5, [0.0; 3]);
        let truth = [0.0012, -0.0008, 0.0025];
        let mut observed = arc(23, 0.1, 1.4, truth);
        // Two gross outliers (a wrong window on the crest) and noise-free otherwise.
        observed[5][2] += 0.01;
        observed[11][0] -= 0.006;
        // From the last frame's offset, a few tenths of a millimetre off.
        let guess = [0.001, -0.001, 0.002];
        let shift = boundary_shift(&planned, &observed, guess, &ShiftParams::default())
            .unwrap()
            .expect("enough agree");
        for k in 0..3 {
            assert!(
                (shift.offset_c[k] - truth[k]).abs() < 5e-5,
                "{:?} vs {truth:?}",
                shift.offset_c
            );
        }
        assert_eq!(shift.inliers, 21);
        assert!(shift.rms_m < 1e-4, "{}", shift.rms_m);
    }

    /// A seeded normal draw (Box-Muller over a small LCG), so the test needs no dependency.
    fn normal(state: &mut u64) -> f64 {
        let mut uniform = || {
            *state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((*state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        let (u, v) = (uniform(), uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    #[test]
    fn the_filter_averages_noise_and_follows_breathing() {
        let params = ShiftParams::default();
        let sd = params.measurement_sd_m;
        let mut rng = 7u64;
        let (mut raw, mut filtered, mut still) = (Vec::new(), Vec::new(), Vec::new());
        let mut filter = ShiftFilter::new(&params).unwrap();
        for k in 0..300 {
            let t = k as f64 / 15.0;
            // 2 mm at 4 s along y; every fifth frame the boundary is not placed.
            let truth = 0.002 * (std::f64::consts::TAU * t / 4.0).sin();
            let all = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
            let seen = (k % 5 != 4).then(|| BoundaryShift {
                offset_c: [sd * normal(&mut rng), truth + sd * normal(&mut rng), 0.0],
                inliers: 20,
                rms_m: 2e-4,
                sd_m: sd,
                seen_c: all,
            });
            let now = filter.update(t, seen.as_slice());
            if k >= 30 {
                if let Some(z) = &seen {
                    raw.push(z.offset_c[1] - truth);
                }
                filtered.push(now[1] - truth);
                still.push(now[0]);
            }
        }
        let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt();
        println!(
            "raw {:.3} mm, filtered {:.3} mm, still axis {:.3} mm",
            rms(&raw) * 1e3,
            rms(&filtered) * 1e3,
            rms(&still) * 1e3
        );
        // Measured: 0.311 mm raw, 0.22 filtered on the moving axis, 0.19 on the still one.
        assert!(rms(&filtered) < 0.8 * rms(&raw), "{} vs {}", rms(&filtered), rms(&raw));
        assert!(rms(&still) < 0.7 * rms(&raw), "{} vs {}", rms(&still), rms(&raw));
    }

    #[test]
    fn points_beyond_the_plans_ends_do_not_pull_it_along() {
        // A straight boundary seen again further along: only the across-line shift is seen.
        let planned: Vec<[f64; 3]> = (0..10).map(|i| [i as f64 * 1e-3, 0.0, 0.08]).collect();
        let observed: Vec<[f64; 3]> = (5..25).map(|i| [i as f64 * 1e-3, 0.5e-3, 0.08]).collect();
        let shift = boundary_shift(&planned, &observed, [0.0; 3], &ShiftParams::default())
            .unwrap()
            .unwrap();
        assert!(shift.offset_c[0].abs() < 1e-9 && (shift.offset_c[1] - 0.5e-3).abs() < 1e-9);
        assert_eq!(shift.inliers, 5);
        // Seen across the line (y, z), not along it (x).
        assert_eq!(shift.seen_c, [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
    }

    #[test]
    fn a_textured_patch_is_found_where_the_image_slid() {
        // A smooth random texture, then the same slid by (2.6, -1.3) px.
        let texture = |x: f64, y: f64| 128.0 + 40.0 * (0.31 * x + 0.17 * y).sin() + 30.0 * (0.23 * x - 0.29 * y).cos();
        let image = |dx: f64, dy: f64| {
            GrayImage::from_fn(120, 100, |x, y| [texture(x as f64 - dx, y as f64 - dy).round() as u8])
        };
        let plan = image(0.0, 0.0);
        let patches = texture_patches(&plan, &[([60.0, 50.0], [0.0, 0.0, 0.08]), ([3.0, 50.0], [0.0; 3])], 8);
        assert_eq!(patches.len(), 1, "the patch at the edge does not fit");
        let now = image(2.6, -1.3);
        let (shift, ncc) = match_patch(&now, &patches[0], [2.0, -1.0], 3).unwrap();
        assert!(ncc > 0.95, "{ncc}");
        assert!(
            (shift[0] - 2.6).abs() < 0.15 && (shift[1] + 1.3).abs() < 0.15,
            "{shift:?}"
        );
        // Searched too far off: the best is on the search's edge, no answer.
        assert!(match_patch(&now, &patches[0], [-4.0, 0.0], 2).is_none());
        // A flat image has no texture to match.
        assert!(texture_patches(&GrayImage::filled(120, 100, 90), &[([60.0, 50.0], [0.0; 3])], 8).is_empty());
    }

    #[test]
    fn the_filter_takes_a_shift_only_where_it_was_seen_and_coasts_to_a_stop() {
        let mut filter = ShiftFilter::new(&ShiftParams::default()).unwrap();
        let across = [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        // A straight boundary along x: the frames' x is the guess handed back, drifting.
        for k in 0..45 {
            let t = k as f64 / 15.0;
            let shift = BoundaryShift {
                offset_c: [0.001 * t, 0.0005, 0.0],
                inliers: 20,
                rms_m: 2e-4,
                sd_m: 3e-4,
                seen_c: across,
            };
            filter.update(t, &[shift]);
        }
        let now = filter.predict(3.0);
        assert!(now[0].abs() < 2e-4 && (now[1] - 0.0005).abs() < 1e-4, "{now:?}");
        // Moving at 3 mm/s along y, then no frame for 2 s: it stops within a millimetre.
        let all = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        for k in 45..90 {
            let t = k as f64 / 15.0;
            let shift = BoundaryShift {
                offset_c: [0.0, 0.0005 + 0.003 * (t - 3.0), 0.0],
                inliers: 20,
                rms_m: 2e-4,
                sd_m: 3e-4,
                seen_c: all,
            };
            filter.update(t, &[shift]);
        }
        let last = filter.predict(6.0)[1];
        for k in 90..120 {
            filter.update(k as f64 / 15.0, &[]);
        }
        let coasted = filter.predict(8.0)[1] - last;
        assert!((0.0..0.0015).contains(&coasted), "{coasted}");
    }

    #[test]
    fn too_few_or_too_loose_agreement_gives_no_estimate() {
        let planned = arc(10, 0.0, 1.0, [0.0; 3]);
        let far = arc(10, 0.1, 0.9, [0.0, 0.0, 0.01]);
        assert_eq!(
            boundary_shift(&planned, &far, [0.0; 3], &ShiftParams::default()).unwrap(),
            None
        );
        // The guess brings them together: the last frame's offset is where the fit starts.
        assert!(
            boundary_shift(&planned, &far, [0.0, 0.0, 0.0095], &ShiftParams::default())
                .unwrap()
                .is_some()
        );
        let three = &arc(10, 0.1, 0.9, [0.0; 3])[..3];
        assert_eq!(
            boundary_shift(&planned, three, [0.0; 3], &ShiftParams::default()).unwrap(),
            None
        );
        let bad = ShiftParams {
            max_residual_m: -1.0,
            ..ShiftParams::default()
        };
        let e = boundary_shift(&planned, &far, [0.0; 3], &bad).unwrap_err().to_string();
        assert!(e.contains("max_residual_m") && e.contains("-1"), "{e}");
        let e = boundary_shift(&planned[..1], &far, [0.0; 3], &ShiftParams::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("planned_c"), "{e}");
    }
}
