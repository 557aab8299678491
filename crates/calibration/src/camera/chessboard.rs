//! Chessboard detection (calib-targets' ChESS grid detector), subpixel refinement of the corners
//! by the gradient-orthogonality method, and ordering to OpenCV's convention: `cols * rows`
//! inner corners, row-major, `cols` corners a row, starting at the corner nearest the image's
//! top-left.

use std::path::Path;

use calib_targets::chessboard::ChessboardParams;
use calib_targets::detect;
use image::GrayImage;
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
}

impl Default for ChessboardOptions {
    fn default() -> Self {
        ChessboardOptions {
            subpixel: true,
            subpixel_half_window: 5,
            subpixel_max_iterations: 40,
            subpixel_epsilon_px: 0.001,
        }
    }
}

/// Reads an image file as 8-bit grey.
pub fn load_gray(path: &Path) -> Result<GrayImage, CameraError> {
    let img = image::ImageReader::open(path)
        .map_err(|e| CameraError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| CameraError::io(path, e))?
        .decode()
        .map_err(|e| CameraError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    Ok(img.to_luma8())
}

/// Finds the chessboard's `board.count()` inner corners in `img`, ordered row-major (see the
/// module doc). `view` names the image in errors.
///
/// Tries the raw image with calib-targets' three-configuration sweep, then a lightly blurred
/// copy and a copy with the illumination flattened (for blur, glare and uneven light), and
/// keeps the first complete detection.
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
    let cfg = detect::default_chess_config();
    let mut last = String::from("no corners");
    let mut try_image = |candidate: &GrayImage| -> Option<(Vec<Vector2<f64>>, f64)> {
        match detect::detect_chessboard_best(candidate, &cfg, &sweep) {
            Ok(det) => {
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
                match order_grid(&labelled, board) {
                    Ok(pts) => {
                        let cell = det.cell_size.map(f64::from).unwrap_or(20.0);
                        Some((pts, cell))
                    }
                    Err(m) => {
                        last = m;
                        None
                    }
                }
            }
            Err(e) => {
                last = e.to_string();
                None
            }
        }
    };
    let found = try_image(img)
        .or_else(|| try_image(&detect::preprocess(img, 1.0)))
        .or_else(|| try_image(&flatten_illumination(img)))
        .or_else(|| try_image(&detect::preprocess(&flatten_illumination(img), 1.5)));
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
        let half = options.subpixel_half_window.min(limit).max(1);
        refine_corners(
            img,
            &mut pts,
            half,
            options.subpixel_max_iterations,
            options.subpixel_epsilon_px,
        );
    }
    Ok(pts)
}

/// Puts labelled grid corners `(u right, v down, position)` into row-major board order. A grid
/// that is `rows` wide and `cols` tall (board turned by about 90 degrees) is rotated, never
/// mirrored, so the board frame stays right-handed.
fn order_grid(labelled: &[(i32, i32, Vector2<f64>)], board: BoardSize) -> Result<Vec<Vector2<f64>>, String> {
    if labelled.len() < board.count() {
        return Err(format!("found {} of {} corners", labelled.len(), board.count()));
    }
    let umin = labelled.iter().map(|c| c.0).min().unwrap_or(0);
    let vmin = labelled.iter().map(|c| c.1).min().unwrap_or(0);
    let umax = labelled.iter().map(|c| c.0).max().unwrap_or(0);
    let vmax = labelled.iter().map(|c| c.1).max().unwrap_or(0);
    // Windows of the board's size (either way round) that are fully labelled; more than
    // one (a grid that runs on past the board) is ambiguous.
    let mut windows = Vec::new();
    for (w, h, transposed) in [(board.cols, board.rows, false), (board.rows, board.cols, true)] {
        let (w, h) = (w as i32, h as i32);
        for u0 in umin..=(umax - w + 1) {
            for v0 in vmin..=(vmax - h + 1) {
                let inside = labelled
                    .iter()
                    .filter(|c| c.0 >= u0 && c.0 < u0 + w && c.1 >= v0 && c.1 < v0 + h)
                    .count();
                if inside == board.count() {
                    windows.push((u0, v0, w, h, transposed));
                }
            }
        }
    }
    let (umin, vmin, _, _, transposed) = match windows.as_slice() {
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
    let labelled: Vec<(i32, i32, Vector2<f64>)> = labelled
        .iter()
        .copied()
        .filter(|c| {
            let (w, h) = if transposed {
                (board.rows as i32, board.cols as i32)
            } else {
                (board.cols as i32, board.rows as i32)
            };
            c.0 >= umin && c.0 < umin + w && c.1 >= vmin && c.1 < vmin + h
        })
        .collect();
    let mut out = vec![None; board.count()];
    for &(u, v, p) in &labelled {
        let (u, v) = ((u - umin) as usize, (v - vmin) as usize);
        // Rotation by 90 degrees: row = rows - 1 - u, col = v.
        let (r, c) = if transposed { (board.rows - 1 - u, v) } else { (v, u) };
        let slot = &mut out[r * board.cols + c];
        if slot.is_some() {
            return Err("duplicate grid label".into());
        }
        *slot = Some(p);
    }
    let mut pts: Vec<Vector2<f64>> = out
        .into_iter()
        .collect::<Option<Vec<_>>>()
        .ok_or("missing grid label")?;
    // Start at the corner nearest the image's top-left: of the two orderings a symmetric board
    // allows (as is and turned by 180 degrees), keep the one whose first corner has the smaller
    // x + y.
    let first = pts[0];
    let last = pts[pts.len() - 1];
    if last.x + last.y < first.x + first.y {
        pts.reverse();
    }
    Ok(pts)
}

/// Divides the image by a heavily blurred copy of itself and stretches the result: removes
/// slow illumination changes (vignetting, uneven light) and tames glare.
pub fn flatten_illumination(img: &GrayImage) -> GrayImage {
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
    GrayImage::from_raw(img.width(), img.height(), data).unwrap_or_else(|| img.clone())
}

fn sample(img: &GrayImage, x: f64, y: f64) -> f64 {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let x = x.clamp(0.0, (w - 1) as f64);
    let y = y.clamp(0.0, (h - 1) as f64);
    let (x0, y0) = (x.floor() as i64, y.floor() as i64);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let raw = img.as_raw();
    let at = |xx: i64, yy: i64| raw[(yy * w + xx) as usize] as f64;
    (1.0 - fy) * ((1.0 - fx) * at(x0, y0) + fx * at(x1, y0)) + fy * ((1.0 - fx) * at(x0, y1) + fx * at(x1, y1))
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
    for q in corners.iter_mut() {
        let start = *q;
        let mut cur = start;
        for _ in 0..max_iterations.max(1) {
            for j in 0..n {
                for i in 0..n {
                    let dx = i as f64 - (hw + 1) as f64;
                    let dy = j as f64 - (hw + 1) as f64;
                    patch[j * n + i] = sample(img, cur.x + dx, cur.y + dy);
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
                    let w = (-(dx * dx + dy * dy) / (2.0 * sigma * sigma)).exp();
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
