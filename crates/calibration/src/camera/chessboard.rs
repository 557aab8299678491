//! Chessboard detection (calib-targets' ChESS grid detector), subpixel refinement of the corners
//! by the gradient-orthogonality method, and ordering to OpenCV's convention: `cols * rows`
//! inner corners, row-major, `cols` corners a row, starting at the corner nearest the image's
//! top-left.

use calib_targets::chessboard::{ChessboardDetector, ChessboardParams};
use calib_targets::detect;
use chess_corners::{DetectorConfig, MultiscaleConfig};
use imaging::GrayImage;
use nalgebra::{Matrix2, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::CameraError;

/// Inner-corner count of a chessboard: `cols` corners along a row, `rows` rows (9x6 for the
/// OpenCV sample board).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BoardSize {
    pub cols: usize,
    pub rows: usize,
}

impl BoardSize {
    /// Checks the size: at least 3x3 inner corners, not square (a square board has no
    /// unambiguous row direction).
    pub fn new(cols: usize, rows: usize) -> Result<Self, CameraError> {
        if cols < 3 || rows < 3 {
            return Err(CameraError::bad(
                "board",
                format!("{cols}x{rows}"),
                "a chessboard needs at least 3x3 inner corners",
            ));
        }
        if cols == rows {
            return Err(CameraError::bad(
                "board",
                format!("{cols}x{rows}"),
                "a square board has no unambiguous orientation; use one with cols != rows",
            ));
        }
        Ok(BoardSize { cols, rows })
    }

    /// Parses `"9x6"` (cols x rows inner corners).
    pub fn parse(text: &str) -> Result<Self, CameraError> {
        let bad = || CameraError::bad("board", text, "expected COLSxROWS inner corners, e.g. 9x6");
        let (a, b) = text.trim().split_once(['x', 'X']).ok_or_else(bad)?;
        let cols = a.trim().parse().map_err(|_| bad())?;
        let rows = b.trim().parse().map_err(|_| bad())?;
        Self::new(cols, rows)
    }

    /// Number of inner corners.
    pub fn count(&self) -> usize {
        self.cols * self.rows
    }

    /// The board's corners in its own frame (z = 0), row-major, `square` apart: corner
    /// `(r, c)` is at `(c * square, r * square, 0)`.
    pub fn object_points(&self, square: f64) -> Vec<Vector3<f64>> {
        let mut pts = Vec::with_capacity(self.count());
        for r in 0..self.rows {
            for c in 0..self.cols {
                pts.push(Vector3::new(c as f64 * square, r as f64 * square, 0.0));
            }
        }
        pts
    }
}

/// Options of [`find_chessboard`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChessboardOptions {
    /// Refine corners with [`refine_corners`] (default true).
    pub subpixel: bool,
    /// Half size of the refinement window in pixels (default 5, an 11x11 window); it is
    /// reduced on small boards to stay inside a square.
    pub subpixel_half_window: usize,
    /// Iteration limit of the refinement (default 40).
    pub subpixel_max_iterations: usize,
    /// Refinement stops once a corner moves less than this (px, default 0.001).
    pub subpixel_epsilon_px: f64,
    /// Images whose estimated sensor noise (grey levels, [`noise_sigma`]) exceeds this are
    /// refined on a copy smoothed by [`NOISY_SMOOTHING_PX`] with a window of at least
    /// [`NOISY_HALF_WINDOW`]: on dim, noisy views the plain refinement averages too few
    /// gradients and lands further from the corner than the detector's own estimate
    /// (default 2.0; `f64::INFINITY` never smooths).
    #[serde(default = "default_noisy_above_sigma")]
    pub noisy_above_sigma: f64,
}

fn default_noisy_above_sigma() -> f64 {
    2.0
}

/// Smoothing (Gaussian sigma, px) of the refinement image on noisy views.
pub const NOISY_SMOOTHING_PX: f32 = 1.0;
/// Least refinement half window (px) on noisy views.
pub const NOISY_HALF_WINDOW: usize = 7;

impl Default for ChessboardOptions {
    fn default() -> Self {
        ChessboardOptions {
            subpixel: true,
            subpixel_half_window: 5,
            subpixel_max_iterations: 40,
            subpixel_epsilon_px: 0.001,
            noisy_above_sigma: default_noisy_above_sigma(),
        }
    }
}

/// The one conversion into the `image` crate's type, for the kept crates that take it
/// (calib-targets' detector, `image::imageops::blur`).
pub(crate) fn to_image_crate(img: &GrayImage) -> image::GrayImage {
    let (w, h) = img.size();
    image::GrayImage::from_raw(w as u32, h as u32, img.data().to_vec()).expect("buffer of width * height samples")
}

/// Finds the chessboard's `board.count()` inner corners in `img`, ordered row-major (see the
/// module doc). `view` names the image in errors.
///
/// Tries the raw image with calib-targets' three-configuration sweep, coarse-to-fine first
/// (fast) and then at full resolution, then a lightly blurred copy and a copy with the
/// illumination flattened (for blur, glare and uneven light), and keeps the first complete
/// detection. Views with sensor noise above `options.noisy_above_sigma` are refined on a
/// smoothed copy with a larger window.
pub fn find_chessboard(
    img: &GrayImage,
    board: BoardSize,
    options: &ChessboardOptions,
    view: &str,
) -> Result<Vec<Vector2<f64>>, CameraError> {
    if img.width() < 16 || img.height() < 16 {
        return Err(CameraError::bad(
            &format!("{view}.size"),
            format!("{}x{}", img.width(), img.height()),
            "image too small for a chessboard",
        ));
    }
    let sweep = ChessboardParams::sweep_default();
    let single = detect::default_chess_config();
    // Coarse-to-fine: corners found on a 2x (3x on large images: 4x) downsampled copy and
    // relocated in the full image, at a third of the full-image pass's cost; boards with
    // squares too small for the coarse level fall through to the full-resolution passes.
    let levels = if img.width().min(img.height()) >= 960 { 3 } else { 2 };
    let pyramid = single.with_multiscale(MultiscaleConfig::pyramid(levels, 128, 3));
    let raw = to_image_crate(img);
    // The labelled grid of each candidate image (raw, then clean-ups), each detected once:
    // the ChESS corners once, then the sweep's grid configurations in turn until one gives a
    // complete board (else the one labelling the most corners).
    let detect_labelled = |candidate: &image::GrayImage, cfg: &DetectorConfig| -> Result<Labelled, String> {
        let corners = detect::detect_corners(candidate, cfg);
        let mut best: Option<Labelled> = None;
        for params in &sweep {
            let Some(det) = ChessboardDetector::new(params.clone())
                .ok()
                .and_then(|d| d.detect(&corners))
            else {
                continue;
            };
            let labelled: Vec<(i32, i32, Vector2<f64>)> = det
                .corners
                .iter()
                .map(|c| {
                    (
                        c.grid.u,
                        c.grid.v,
                        Vector2::new(c.position.x as f64, c.position.y as f64),
                    )
                })
                .collect();
            let complete = order_grid(&labelled, board, 0).is_ok();
            let cell = det.cell_size.map(f64::from).unwrap_or(20.0);
            if complete || best.as_ref().is_none_or(|b| labelled.len() >= b.0.len()) {
                best = Some((labelled, cell));
            }
            if complete {
                break;
            }
        }
        best.ok_or_else(|| "no chessboard was detected in the image".to_string())
    };
    let candidate = |k: usize| match k {
        0 => detect_labelled(&raw, &pyramid),
        1 => detect_labelled(&raw, &single),
        2 => detect_labelled(&detect::preprocess(&raw, 1.0), &single),
        3 => detect_labelled(&flatten_illumination(&raw), &single),
        _ => detect_labelled(&detect::preprocess(&flatten_illumination(&raw), 1.5), &single),
    };
    let mut detections: Vec<Option<Result<Labelled, String>>> = vec![None; 5];
    let mut last = String::from("no corners");
    // Complete boards first, from the raw image and from each clean-up; then boards with a few
    // corners hidden (glare) or missed, predicted from their neighbours and checked.
    let mut found = None;
    'outer: for max_missing in [0, MAX_MISSING] {
        for (k, slot) in detections.iter_mut().enumerate() {
            let det = slot.get_or_insert_with(|| candidate(k));
            match det {
                Ok((labelled, cell)) => {
                    match order_grid(labelled, board, max_missing).and_then(|s| fill_missing(img, s, board, *cell)) {
                        Ok(mut pts) => {
                            start_top_left(&mut pts);
                            found = Some((pts, *cell));
                            break 'outer;
                        }
                        Err(m) => last = m,
                    }
                }
                Err(m) => last = m.clone(),
            }
        }
    }
    let Some((mut pts, cell)) = found else {
        return Err(CameraError::BoardNotFound {
            view: view.to_string(),
            cols: board.cols,
            rows: board.rows,
            message: last,
        });
    };
    if options.subpixel {
        let limit = ((cell * 0.35).floor() as usize).max(2);
        let (iters, eps) = (options.subpixel_max_iterations, options.subpixel_epsilon_px);
        if noise_sigma(img) > options.noisy_above_sigma {
            let smooth = image::imageops::blur(&raw, NOISY_SMOOTHING_PX);
            let smooth = GrayImage::new(img.width(), img.height(), smooth.into_raw())
                .map_err(|e| CameraError::bad(&format!("{view}.size"), "?", e.to_string()))?;
            let half = options.subpixel_half_window.max(NOISY_HALF_WINDOW).min(limit).max(1);
            refine_corners(&smooth, &mut pts, half, iters, eps);
        } else {
            let half = options.subpixel_half_window.min(limit).max(1);
            refine_corners(img, &mut pts, half, iters, eps);
        }
    }
    Ok(pts)
}

/// Grid corners `(u, v, position)` of one detection and its cell size (px).
type Labelled = (Vec<(i32, i32, Vector2<f64>)>, f64);

/// Puts labelled grid corners `(u right, v down, position)` into row-major board order. A grid
/// that is `rows` wide and `cols` tall (board turned by about 90 degrees) is rotated, never
/// mirrored, so the board frame stays right-handed.
fn order_grid(
    labelled: &[(i32, i32, Vector2<f64>)],
    board: BoardSize,
    max_missing: usize,
) -> Result<Vec<Option<Vector2<f64>>>, String> {
    if labelled.len() + max_missing < board.count() {
        return Err(format!("found {} of {} corners", labelled.len(), board.count()));
    }
    let umin = labelled.iter().map(|c| c.0).min().unwrap_or(0);
    let vmin = labelled.iter().map(|c| c.1).min().unwrap_or(0);
    let umax = labelled.iter().map(|c| c.0).max().unwrap_or(0);
    let vmax = labelled.iter().map(|c| c.1).max().unwrap_or(0);
    // Windows of the board's size (either way round) with the most labelled corners, at most
    // `max_missing` short; two such windows (a grid that runs on past the board) are
    // ambiguous.
    let mut best = 0;
    let mut windows = Vec::new();
    for (w, h, transposed) in [(board.cols, board.rows, false), (board.rows, board.cols, true)] {
        let (w, h) = (w as i32, h as i32);
        for u0 in umin..=(umax - w + 1) {
            for v0 in vmin..=(vmax - h + 1) {
                let inside = labelled
                    .iter()
                    .filter(|c| c.0 >= u0 && c.0 < u0 + w && c.1 >= v0 && c.1 < v0 + h)
                    .count();
                if inside + max_missing < board.count() || inside < best {
                    continue;
                }
                if inside > best {
                    best = inside;
                    windows.clear();
                }
                windows.push((u0, v0, w, h, transposed));
            }
        }
    }
    let (umin, vmin, w, h, transposed) = match windows.as_slice() {
        [one] => *one,
        [] => {
            return Err(format!(
                "{} corners on a {}x{} grid, no complete {}x{} board",
                labelled.len(),
                umax - umin + 1,
                vmax - vmin + 1,
                board.cols,
                board.rows
            ))
        }
        _ => return Err("grid extends past the board: which part is the board is ambiguous".into()),
    };
    let mut out = vec![None; board.count()];
    for &(u, v, p) in labelled {
        if !(u >= umin && u < umin + w && v >= vmin && v < vmin + h) {
            continue;
        }
        let (u, v) = ((u - umin) as usize, (v - vmin) as usize);
        // Rotation by 90 degrees: row = rows - 1 - u, col = v.
        let (r, c) = if transposed { (board.rows - 1 - u, v) } else { (v, u) };
        let slot = &mut out[r * board.cols + c];
        if slot.is_some() {
            return Err("duplicate grid label".into());
        }
        *slot = Some(p);
    }
    Ok(out)
}

/// Most corners a board may lack and still be completed by [`fill_missing`].
const MAX_MISSING: usize = 5;

/// Fills corners the detector missed (hidden by glare, too dim): each is predicted by a
/// homography from the board grid to the image fitted to its labelled neighbours, refined,
/// and kept only if it lands near the prediction on a real saddle (opposite quadrants alike,
/// adjacent ones different).
fn fill_missing(
    img: &GrayImage,
    slots: Vec<Option<Vector2<f64>>>,
    board: BoardSize,
    cell: f64,
) -> Result<Vec<Vector2<f64>>, String> {
    let missing: Vec<usize> = (0..slots.len()).filter(|k| slots[*k].is_none()).collect();
    if missing.is_empty() {
        return Ok(slots.into_iter().flatten().collect());
    }
    let grid = |k: usize| Vector2::new((k % board.cols) as f64, (k / board.cols) as f64);
    let mut filled = slots.clone();
    for &k in &missing {
        let g = grid(k);
        let mut near: Vec<usize> = (0..slots.len())
            .filter(|j| slots[*j].is_some() && (grid(*j) - g).amax() <= 2.0)
            .collect();
        if near.len() < 6 {
            near = (0..slots.len()).filter(|j| slots[*j].is_some()).collect();
        }
        let plane: Vec<Vector2<f64>> = near.iter().map(|j| grid(*j)).collect();
        let image: Vec<Vector2<f64>> = near.iter().filter_map(|j| slots[*j]).collect();
        let h = super::zhang::homography(&plane, &image)
            .ok_or_else(|| format!("corner {k} missing and not predictable"))?;
        let map = |p: Vector2<f64>| {
            let q = h * nalgebra::Vector3::new(p.x, p.y, 1.0);
            Vector2::new(q.x / q.z, q.y / q.z)
        };
        let predicted = map(g);
        let a = map(g + Vector2::new(1.0, 0.0)) - predicted;
        let b = map(g + Vector2::new(0.0, 1.0)) - predicted;
        let step = a.norm().min(b.norm()).min(cell.max(4.0));
        let half = ((step * 0.35).floor() as usize).max(2);
        let mut q = [predicted];
        refine_corners(img, &mut q, half, 40, 0.001);
        let q = q[0];
        if (q - predicted).norm() > 0.3 * step {
            return Err(format!("corner {k} missing; no corner where its neighbours put it"));
        }
        // Quadrant means at a third of a square along the diagonals.
        let at = |d: Vector2<f64>| {
            let p = q + d / 3.0;
            sample(img, p.x, p.y)
        };
        let (i1, i2, i3, i4) = (at(a + b), at(a - b), at(-a - b), at(b - a));
        let contrast = ((i1 + i3) - (i2 + i4)).abs() / 2.0;
        let spread = (i1 - i3).abs().max((i2 - i4).abs());
        if !(contrast > 6.0 && spread < 0.5 * contrast) {
            return Err(format!("corner {k} missing; its predicted place shows no saddle"));
        }
        filled[k] = Some(q);
    }
    Ok(filled.into_iter().flatten().collect())
}

/// Starts at the corner nearest the image's top-left: of the two orderings a symmetric board
/// allows (as is and turned by 180 degrees), keeps the one whose first corner has the smaller
/// x + y.
fn start_top_left(pts: &mut [Vector2<f64>]) {
    if let (Some(first), Some(last)) = (pts.first().copied(), pts.last().copied()) {
        if last.x + last.y < first.x + first.y {
            pts.reverse();
        }
    }
}

/// Divides the image by a heavily blurred copy of itself and stretches the result: removes
/// slow illumination changes (vignetting, uneven light) and tames glare.
fn flatten_illumination(img: &image::GrayImage) -> image::GrayImage {
    if img.width() == 0 || img.height() == 0 {
        return img.clone();
    }
    let sigma = (img.width().min(img.height()) as f32 / 16.0).max(4.0);
    let background = image::imageops::blur(img, sigma);
    let mut ratio = Vec::with_capacity(img.as_raw().len());
    for (p, b) in img.as_raw().iter().zip(background.as_raw()) {
        ratio.push(*p as f32 / (*b as f32 + 8.0));
    }
    let mut sorted = ratio.clone();
    let lo_idx = sorted.len() / 100;
    let hi_idx = sorted.len() - 1 - sorted.len() / 100;
    let (_, lo, _) = sorted.select_nth_unstable_by(lo_idx, f32::total_cmp);
    let lo = *lo;
    let (_, hi, _) = sorted.select_nth_unstable_by(hi_idx, f32::total_cmp);
    let hi = (*hi).max(lo + 1e-3);
    let data = ratio
        .iter()
        .map(|r| (((r - lo) / (hi - lo)) * 255.0).clamp(0.0, 255.0) as u8)
        .collect();
    image::GrayImage::from_raw(img.width(), img.height(), data).unwrap_or_else(|| img.clone())
}

/// Sensor noise sigma (grey levels) by Immerkaer's method: the mean absolute response to a
/// Laplacian-difference mask that cancels smooth image content, on every fourth row.
pub fn noise_sigma(img: &GrayImage) -> f64 {
    let (w, h) = img.size();
    if w < 3 || h < 3 {
        return 0.0;
    }
    let d = img.data();
    let mut sum = 0.0f64;
    let mut n = 0usize;
    for y in (1..h - 1).step_by(4) {
        let (a, b, c) = (
            &d[(y - 1) * w..y * w],
            &d[y * w..(y + 1) * w],
            &d[(y + 1) * w..(y + 2) * w],
        );
        let mut row = 0i64;
        for x in 1..w - 1 {
            let v = i64::from(a[x - 1]) - 2 * i64::from(a[x]) + i64::from(a[x + 1]) - 2 * i64::from(b[x - 1])
                + 4 * i64::from(b[x])
                - 2 * i64::from(b[x + 1])
                + i64::from(c[x - 1])
                - 2 * i64::from(c[x])
                + i64::from(c[x + 1]);
            row += v.abs();
        }
        sum += row as f64;
        n += w - 2;
    }
    sum * (std::f64::consts::PI / 2.0).sqrt() / (6.0 * n as f64)
}

/// Bilinear grey value at `(x, y)`, the position clamped into the image.
fn sample(img: &GrayImage, x: f64, y: f64) -> f64 {
    img.view().bilinear_clamped(x, y).map_or(0.0, |[v]| v)
}

/// Refines saddle-point corners in place: at the true corner q, every image gradient g(p) in
/// a window around it is orthogonal to p - q, so q solves
/// `sum(w g g^T) q = sum(w g g^T p)` (Gaussian weights w, the window resampled bilinearly at
/// the current estimate, the centre pixel excluded). A corner that would move by more than the
/// window is left where it was.
pub fn refine_corners(
    img: &GrayImage,
    corners: &mut [Vector2<f64>],
    half_window: usize,
    max_iterations: usize,
    epsilon_px: f64,
) {
    let hw = half_window.max(1) as i64;
    let sigma = hw as f64;
    let n = (2 * hw + 3) as usize; // samples incl. one ring for gradients
    let mut patch = vec![0.0; n * n];
    // Gaussian weights of the window, the same for every corner and iteration.
    let mut weight = vec![0.0; n * n];
    for j in 1..n - 1 {
        for i in 1..n - 1 {
            let dx = i as f64 - (hw + 1) as f64;
            let dy = j as f64 - (hw + 1) as f64;
            weight[j * n + i] = (-(dx * dx + dy * dy) / (2.0 * sigma * sigma)).exp();
        }
    }
    let (w, h) = img.size();
    let data = img.data();
    for q in corners.iter_mut() {
        let start = *q;
        let mut cur = start;
        for _ in 0..max_iterations.max(1) {
            // Every sample shares the fractional offset: inside the image, bilinear
            // interpolation with fixed weights; near the border, clamped sampling.
            let (bx, by) = (cur.x - (hw + 1) as f64, cur.y - (hw + 1) as f64);
            let (x0, y0) = (bx.floor(), by.floor());
            if x0 >= 0.0 && y0 >= 0.0 && x0 + (n as f64) < w as f64 && y0 + (n as f64) < h as f64 {
                let (fx, fy) = (bx - x0, by - y0);
                let (x0, y0) = (x0 as usize, y0 as usize);
                for j in 0..n {
                    let r0 = &data[(y0 + j) * w + x0..(y0 + j) * w + x0 + n + 1];
                    let r1 = &data[(y0 + j + 1) * w + x0..(y0 + j + 1) * w + x0 + n + 1];
                    for i in 0..n {
                        let (a, b) = (f64::from(r0[i]), f64::from(r0[i + 1]));
                        let (c, d) = (f64::from(r1[i]), f64::from(r1[i + 1]));
                        let top = a + (b - a) * fx;
                        let bottom = c + (d - c) * fx;
                        patch[j * n + i] = top + (bottom - top) * fy;
                    }
                }
            } else {
                for j in 0..n {
                    for i in 0..n {
                        let dx = i as f64 - (hw + 1) as f64;
                        let dy = j as f64 - (hw + 1) as f64;
                        patch[j * n + i] = sample(img, cur.x + dx, cur.y + dy);
                    }
                }
            }
            let mut a = Matrix2::zeros();
            let mut b = Vector2::zeros();
            for j in 1..n - 1 {
                for i in 1..n - 1 {
                    let dx = i as f64 - (hw + 1) as f64;
                    let dy = j as f64 - (hw + 1) as f64;
                    if dx == 0.0 && dy == 0.0 {
                        continue;
                    }
                    let w = weight[j * n + i];
                    let gx = 0.5 * (patch[j * n + i + 1] - patch[j * n + i - 1]);
                    let gy = 0.5 * (patch[(j + 1) * n + i] - patch[(j - 1) * n + i]);
                    let (gxx, gxy, gyy) = (w * gx * gx, w * gx * gy, w * gy * gy);
                    a += Matrix2::new(gxx, gxy, gxy, gyy);
                    b += Vector2::new(gxx * dx + gxy * dy, gxy * dx + gyy * dy);
                }
            }
            if a.determinant().abs() < 1e-9 * (a.trace() * a.trace()).max(1e-30) {
                break;
            }
            let Some(ainv) = a.try_inverse() else { break };
            let step = ainv * b;
            cur += step;
            if step.norm() < epsilon_px {
                break;
            }
        }
        if (cur - start).norm() <= hw as f64 && cur.x.is_finite() && cur.y.is_finite() {
            *q = cur;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CELL: f64 = 30.0;
    const ORIGIN: (f64, f64) = (70.3, 60.7);
    const ANGLE: f64 = 0.12;

    /// Inner corner (c, r) of a synthetic board, 0.12 rad turned.
    fn corner(c: f64, r: f64) -> Vector2<f64> {
        let (s, co) = ANGLE.sin_cos();
        let (x, y) = ((c + 1.0) * CELL, (r + 1.0) * CELL);
        Vector2::new(ORIGIN.0 + co * x - s * y, ORIGIN.1 + s * x + co * y)
    }

    /// A 10x7-square board (9x6 inner corners), 4x4 supersampled, slightly blurred.
    fn render() -> GrayImage {
        let (s, co) = ANGLE.sin_cos();
        let img = image::GrayImage::from_fn(480, 360, |x, y| {
            let mut acc = 0.0;
            for sy in 0..4 {
                for sx in 0..4 {
                    let px = x as f64 + (sx as f64 + 0.5) / 4.0 - 0.5 - ORIGIN.0;
                    let py = y as f64 + (sy as f64 + 0.5) / 4.0 - 0.5 - ORIGIN.1;
                    let (bx, by) = ((co * px + s * py) / CELL, (-s * px + co * py) / CELL);
                    let inside = (0.0..10.0).contains(&bx) && (0.0..7.0).contains(&by);
                    let dark = inside && (bx.floor() as i64 + by.floor() as i64) % 2 == 0;
                    acc += if dark { 30.0 } else { 220.0 };
                }
            }
            image::Luma([(acc / 16.0) as u8])
        });
        let img = image::imageops::blur(&img, 0.8);
        GrayImage::new(480, 360, img.into_raw()).unwrap()
    }

    fn labelled_truth() -> Vec<(i32, i32, Vector2<f64>)> {
        let mut out = Vec::new();
        for r in 0..6 {
            for c in 0..9 {
                out.push((c + 3, r - 2, corner(c as f64, r as f64)));
            }
        }
        out
    }

    #[test]
    fn detects_and_refines_a_synthetic_board() {
        let img = render();
        let board = BoardSize::new(9, 6).unwrap();
        let pts = find_chessboard(&img, board, &ChessboardOptions::default(), "synthetic").unwrap();
        let mut worst: f64 = 0.0;
        for r in 0..6 {
            for c in 0..9 {
                worst = worst.max((pts[r * 9 + c] - corner(c as f64, r as f64)).norm());
            }
        }
        assert!(worst < 0.1, "{worst}");
    }

    #[test]
    fn orders_transposed_and_oversized_grids() {
        let board = BoardSize::new(9, 6).unwrap();
        // A 6-wide, 9-tall labelling (the board turned by 90 degrees) is rotated, not mirrored.
        let t: Vec<(i32, i32, Vector2<f64>)> = labelled_truth()
            .into_iter()
            .map(|(u, v, p)| (5 - (v + 2), u - 3, p))
            .collect();
        let slots = order_grid(&t, board, 0).unwrap();
        let pts: Vec<Vector2<f64>> = slots.into_iter().flatten().collect();
        assert_eq!(pts[0], corner(0.0, 0.0));
        assert_eq!(pts[53], corner(8.0, 5.0));
        // One spurious corner beyond the board: the complete 9x6 window is still unique.
        let mut extra = labelled_truth();
        extra.push((12, -2, corner(9.0, 0.0)));
        let pts: Vec<Vector2<f64>> = order_grid(&extra, board, 0).unwrap().into_iter().flatten().collect();
        assert_eq!(pts.len(), 54);
        assert_eq!(pts[8], corner(8.0, 0.0));
        // A whole extra row makes the board ambiguous.
        let mut row = labelled_truth();
        for c in 0..9 {
            row.push((c + 3, 4, corner(c as f64, 6.0)));
        }
        assert!(order_grid(&row, board, 0).is_err());
    }

    #[test]
    fn fills_a_missed_corner_and_refuses_a_hidden_one() {
        let board = BoardSize::new(9, 6).unwrap();
        let mut img = render();
        let mut labelled = labelled_truth();
        labelled.remove(20); // (r 2, c 2)
        assert!(order_grid(&labelled, board, 0).is_err());
        let slots = order_grid(&labelled, board, MAX_MISSING).unwrap();
        assert!(slots[20].is_none());
        let pts = fill_missing(&img, slots.clone(), board, CELL).unwrap();
        assert!((pts[20] - corner(2.0, 2.0)).norm() < 0.1, "{:?}", pts[20]);
        // Saturate the place of that corner (glare): no saddle there, so no board.
        let p = corner(2.0, 2.0);
        for y in (p.y as usize - 12)..(p.y as usize + 12) {
            for x in (p.x as usize - 12)..(p.x as usize + 12) {
                img.set(x, y, 255);
            }
        }
        assert!(fill_missing(&img, slots, board, CELL).is_err());
    }
}
