//! Dim, soft-focus, noisy 640x480 views of a small 7x6 (inner corners) chessboard printed on
//! white paper on a dark background: the kind of view our detector used to miss while OpenCV
//! found the board. Each view is rendered deterministically from a seed; the truth is the
//! projection of the inner corners. Shared by the tests and the `chessboard_bench` example
//! through `#[path]`.
#![allow(dead_code)]

use calibration::camera::BoardSize;
use imaging::GrayImage;
use nalgebra::{Matrix3, Rotation3, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

pub const WIDTH: usize = 640;
pub const HEIGHT: usize = 480;

/// The board: 7 corners a row, 6 rows (8x7 squares).
pub fn board() -> BoardSize {
    BoardSize::new(7, 6).expect("7x6 is a valid board")
}

/// A rendered view and what made it.
pub struct DimView {
    pub image: GrayImage,
    /// Inner corners, row-major in board order (`None` for a view without a board).
    pub truth: Option<Vec<Vector2<f64>>>,
    pub blur_sigma_px: f64,
    pub noise_sigma: f64,
    pub tilt_deg: f64,
    /// Longest side of the board's bounding box in the image (px).
    pub span_px: f64,
    /// Grey of the black squares and of the paper.
    pub black: f64,
    pub white: f64,
}

/// Squares of the printed pattern (inner corners + 1), and the paper's margin in squares.
const SQUARES_X: f64 = 8.0;
const SQUARES_Y: f64 = 7.0;
const MARGIN: f64 = 0.8;

/// Ranges the views are drawn from (grey levels of 255, px, degrees).
#[derive(Clone, Debug)]
pub struct DimParams {
    pub black: (f64, f64),
    pub white: (f64, f64),
    pub background: (f64, f64),
    pub blur_sigma_px: (f64, f64),
    pub noise_sigma: (f64, f64),
    pub tilt_deg: f64,
    pub span_px: (f64, f64),
}

impl Default for DimParams {
    fn default() -> Self {
        DimParams {
            black: (40.0, 60.0),
            white: (90.0, 120.0),
            background: (10.0, 30.0),
            blur_sigma_px: (1.5, 2.5),
            noise_sigma: (3.0, 6.0),
            tilt_deg: 40.0,
            span_px: (150.0, 350.0),
        }
    }
}

/// A view of the board from `seed`: tilt up to 40 degrees about a random axis in the board
/// plane, in-plane turn up to 35 degrees, board spanning 150-350 px, black squares at grey
/// 40-60 on paper at 90-120, background 10-30, blur sigma 1.5-2.5 px, vignetting, noise sigma
/// 3-6 grey levels.
pub fn render(seed: u64) -> DimView {
    render_impl(seed, true, &DimParams::default())
}

/// A view drawn from other ranges (harder or easier than [`render`]'s).
pub fn render_with(seed: u64, params: &DimParams) -> DimView {
    render_impl(seed, true, params)
}

/// The same kind of view (background, paper, blur, vignetting, noise) with a blank sheet of
/// paper where the board would be: a detector must find nothing.
pub fn render_blank(seed: u64) -> DimView {
    render_impl(seed, false, &DimParams::default())
}

fn render_impl(seed: u64, with_board: bool, p: &DimParams) -> DimView {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xd1b5_4a32_d192_ed03);
    let mut draw = |r: (f64, f64)| if r.1 > r.0 { rng.random_range(r.0..r.1) } else { r.0 };
    let black = draw(p.black);
    let white = draw(p.white);
    let background = draw(p.background);
    let blur_sigma_px = draw(p.blur_sigma_px);
    let noise_sigma = draw(p.noise_sigma);
    let tilt_deg: f64 = draw((0.0, p.tilt_deg));
    let axis_angle: f64 = draw((0.0, std::f64::consts::TAU));
    let turn_deg: f64 = draw((-35.0, 35.0));
    let target_span: f64 = draw(p.span_px);
    let vignetting = draw((0.3, 0.5));

    // Pose: the board (units of squares, centred) turned in plane, tilted, then placed in
    // front of a 700 px pinhole camera; the distance is then set for the span wanted.
    let f = 700.0;
    let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), turn_deg.to_radians());
    let axis = nalgebra::Unit::new_normalize(Vector3::new(axis_angle.cos(), axis_angle.sin(), 0.0));
    let tilt = Rotation3::from_axis_angle(&axis, tilt_deg.to_radians());
    let rot = (tilt * turn).into_inner();
    let project_at = |z: f64, centre: Vector2<f64>, p: Vector2<f64>| -> Vector2<f64> {
        let q = rot * Vector3::new(p.x - SQUARES_X / 2.0, p.y - SQUARES_Y / 2.0, 0.0) + Vector3::new(0.0, 0.0, z);
        Vector2::new(centre.x + f * q.x / q.z, centre.y + f * q.y / q.z)
    };
    let outline = [
        Vector2::new(0.0, 0.0),
        Vector2::new(SQUARES_X, 0.0),
        Vector2::new(0.0, SQUARES_Y),
        Vector2::new(SQUARES_X, SQUARES_Y),
    ];
    let span_at = |z: f64| {
        let pts: Vec<Vector2<f64>> = outline.iter().map(|p| project_at(z, Vector2::zeros(), *p)).collect();
        let (xs, ys): (Vec<f64>, Vec<f64>) = pts.iter().map(|p| (p.x, p.y)).unzip();
        let ext = |v: &[f64]| v.iter().cloned().fold(f64::MIN, f64::max) - v.iter().cloned().fold(f64::MAX, f64::min);
        ext(&xs).max(ext(&ys))
    };
    // Span falls as 1/z (nearly): two fixed-point steps are plenty.
    let mut z = f * SQUARES_X / target_span;
    for _ in 0..4 {
        z *= span_at(z) / target_span;
    }
    let span_px = span_at(z);
    // Centre somewhere that keeps the paper (board + margin) inside the view.
    let half = span_px / 2.0 * (1.0 + 2.0 * MARGIN / SQUARES_X) + 8.0;
    let cx = rng.random_range(half.min(WIDTH as f64 / 2.0)..(WIDTH as f64 - half).max(WIDTH as f64 / 2.0 + 1.0));
    let cy = rng.random_range(half.min(HEIGHT as f64 / 2.0)..(HEIGHT as f64 - half).max(HEIGHT as f64 / 2.0 + 1.0));
    let centre = Vector2::new(cx, cy);

    // Image -> board homography, from the board -> image one.
    let k = Matrix3::new(f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0);
    let shift = Matrix3::new(1.0, 0.0, -SQUARES_X / 2.0, 0.0, 1.0, -SQUARES_Y / 2.0, 0.0, 0.0, 1.0);
    let mut rt = Matrix3::zeros();
    rt.set_column(0, &rot.column(0));
    rt.set_column(1, &rot.column(1));
    rt.set_column(2, &Vector3::new(0.0, 0.0, z));
    let h = k * rt * shift;
    let hinv = h.try_inverse().expect("a board in front of the camera");
    let to_image = |p: Vector2<f64>| {
        let q = h * Vector3::new(p.x, p.y, 1.0);
        Vector2::new(q.x / q.z, q.y / q.z)
    };
    debug_assert!((to_image(outline[3]) - project_at(z, centre, outline[3])).norm() < 1e-6);

    // Radiance, 4x4 supersampled per pixel.
    let ss = 4;
    let mut radiance = vec![0.0f64; WIDTH * HEIGHT];
    for y in 0..HEIGHT {
        for x in 0..WIDTH {
            let mut acc = 0.0;
            for sy in 0..ss {
                for sx in 0..ss {
                    let px = x as f64 + (sx as f64 + 0.5) / ss as f64 - 0.5;
                    let py = y as f64 + (sy as f64 + 0.5) / ss as f64 - 0.5;
                    let q = hinv * Vector3::new(px, py, 1.0);
                    let (bx, by) = (q.x / q.z, q.y / q.z);
                    let on_paper = q.z > 0.0
                        && (-MARGIN..SQUARES_X + MARGIN).contains(&bx)
                        && (-MARGIN..SQUARES_Y + MARGIN).contains(&by);
                    let on_board = (0.0..SQUARES_X).contains(&bx) && (0.0..SQUARES_Y).contains(&by);
                    acc += if !on_paper {
                        background
                    } else if with_board && on_board && (bx.floor() as i64 + by.floor() as i64) % 2 == 0 {
                        black
                    } else {
                        white
                    };
                }
            }
            radiance[y * WIDTH + x] = acc / (ss * ss) as f64;
        }
    }
    let blurred = gaussian_blur(&radiance, WIDTH, HEIGHT, blur_sigma_px);
    let noise = Normal::new(0.0, noise_sigma).expect("positive sigma");
    let (mx, my) = (WIDTH as f64 / 2.0, HEIGHT as f64 / 2.0);
    let r2max = mx * mx + my * my;
    let mut data = Vec::with_capacity(WIDTH * HEIGHT);
    for y in 0..HEIGHT {
        for x in 0..WIDTH {
            let (dx, dy) = (x as f64 - mx, y as f64 - my);
            let light = 1.0 - vignetting * (dx * dx + dy * dy) / r2max;
            let v = blurred[y * WIDTH + x] * light + noise.sample(&mut rng);
            data.push(v.round().clamp(0.0, 255.0) as u8);
        }
    }
    let image = GrayImage::new(WIDTH, HEIGHT, data).expect("width * height samples");
    let truth = with_board.then(|| {
        let b = board();
        let mut pts = Vec::with_capacity(b.count());
        for r in 0..b.rows {
            for c in 0..b.cols {
                pts.push(to_image(Vector2::new(c as f64 + 1.0, r as f64 + 1.0)));
            }
        }
        pts
    });
    DimView {
        image,
        truth,
        blur_sigma_px,
        noise_sigma,
        tilt_deg,
        span_px,
        black,
        white,
    }
}

/// Separable Gaussian blur of a float image, edges clamped.
fn gaussian_blur(src: &[f64], w: usize, h: usize, sigma: f64) -> Vec<f64> {
    let r = (3.0 * sigma).ceil() as i64;
    let kernel: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f64 = kernel.iter().sum();
    let kernel: Vec<f64> = kernel.iter().map(|k| k / sum).collect();
    let mut tmp = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (i, k) in kernel.iter().enumerate() {
                let xx = (x as i64 + i as i64 - r).clamp(0, w as i64 - 1) as usize;
                acc += k * src[y * w + xx];
            }
            tmp[y * w + x] = acc;
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (i, k) in kernel.iter().enumerate() {
                let yy = (y as i64 + i as i64 - r).clamp(0, h as i64 - 1) as usize;
                acc += k * tmp[yy * w + x];
            }
            out[y * w + x] = acc;
        }
    }
    out
}

/// RMS distance (px) of detected corners from the truth, under the board's one symmetry (a
/// 7x6 board turned by 180 degrees labels the same); `None` if the counts differ.
pub fn corner_rms(found: &[Vector2<f64>], truth: &[Vector2<f64>]) -> Option<f64> {
    if found.len() != truth.len() || truth.is_empty() {
        return None;
    }
    let n = truth.len() as f64;
    let direct: f64 = found.iter().zip(truth).map(|(a, b)| (a - b).norm_squared()).sum();
    let reversed: f64 = found.iter().rev().zip(truth).map(|(a, b)| (a - b).norm_squared()).sum();
    Some((direct.min(reversed) / n).sqrt())
}
