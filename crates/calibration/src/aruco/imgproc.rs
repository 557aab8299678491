//! Small image-processing pieces for marker detection: float images, smoothing, bilinear
//! sampling, adaptive thresholding, connected components with outer-border tracing, polygon
//! approximation and homographies.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

/// A single-channel float image, row-major; pixel (x, y) has its centre at (x, y).
#[derive(Clone, Debug)]
pub(crate) struct Gray {
    pub w: usize,
    pub h: usize,
    pub data: Vec<f32>,
}

impl Gray {
    pub fn from_luma(img: &imaging::GrayImage) -> Gray {
        Gray {
            w: img.width(),
            h: img.height(),
            data: img.data().iter().map(|&v| f32::from(v)).collect(),
        }
    }

    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.w + x]
    }

    /// Bilinear sample at (x, y), clamped to the image.
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> f64 {
        let xm = (self.w - 1) as f64;
        let ym = (self.h - 1) as f64;
        let x = x.clamp(0.0, xm);
        let y = y.clamp(0.0, ym);
        let x0 = (x.floor() as usize).min(self.w.saturating_sub(2));
        let y0 = (y.floor() as usize).min(self.h.saturating_sub(2));
        let fx = x - x0 as f64;
        let fy = y - y0 as f64;
        let x1 = (x0 + 1).min(self.w - 1);
        let y1 = (y0 + 1).min(self.h - 1);
        let a = f64::from(self.at(x0, y0));
        let b = f64::from(self.at(x1, y0));
        let c = f64::from(self.at(x0, y1));
        let d = f64::from(self.at(x1, y1));
        (a * (1.0 - fx) + b * fx) * (1.0 - fy) + (c * (1.0 - fx) + d * fx) * fy
    }

    /// Separable Gaussian blur with standard deviation `sigma` pixels (borders replicated).
    pub fn gaussian(&self, sigma: f64) -> Gray {
        let r = (3.0 * sigma).ceil().max(1.0) as isize;
        let k: Vec<f32> = (-r..=r)
            .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let s: f32 = k.iter().sum();
        let k: Vec<f32> = k.iter().map(|v| v / s).collect();
        let (w, h) = (self.w as isize, self.h as isize);
        let mut tmp = vec![0f32; self.data.len()];
        for y in 0..h {
            let row = &self.data[(y * w) as usize..((y + 1) * w) as usize];
            for x in 0..w {
                let mut acc = 0f32;
                for (j, kv) in k.iter().enumerate() {
                    let xx = (x + j as isize - r).clamp(0, w - 1);
                    acc += kv * row[xx as usize];
                }
                tmp[(y * w + x) as usize] = acc;
            }
        }
        let mut out = vec![0f32; self.data.len()];
        for y in 0..h {
            for (j, kv) in k.iter().enumerate() {
                let yy = (y + j as isize - r).clamp(0, h - 1);
                let src = &tmp[(yy * w) as usize..((yy + 1) * w) as usize];
                let dst = &mut out[(y * w) as usize..((y + 1) * w) as usize];
                for (d, s) in dst.iter_mut().zip(src) {
                    *d += kv * s;
                }
            }
        }
        Gray {
            w: self.w,
            h: self.h,
            data: out,
        }
    }
}

/// Integral image with one row and column of zeros in front: `ii[(y) * (w + 1) + x]` is the sum
/// of pixels with coordinates below (x, y).
pub(crate) fn integral(img: &Gray) -> Vec<f64> {
    let (w, h) = (img.w, img.h);
    let mut ii = vec![0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0f64;
        for x in 0..w {
            row += f64::from(img.at(x, y));
            ii[(y + 1) * (w + 1) + x + 1] = ii[y * (w + 1) + x + 1] + row;
        }
    }
    ii
}

/// Adaptive threshold, inverted: a pixel is foreground (true, dark) when it is at least
/// `constant` below the mean of the `window` x `window` box around it (box clipped to the image).
pub(crate) fn adaptive_threshold_inv(img: &Gray, ii: &[f64], window: usize, constant: f64) -> Vec<bool> {
    let (w, h) = (img.w, img.h);
    let r = window / 2;
    let mut out = vec![false; w * h];
    for y in 0..h {
        let y0 = y.saturating_sub(r);
        let y1 = (y + r + 1).min(h);
        for x in 0..w {
            let x0 = x.saturating_sub(r);
            let x1 = (x + r + 1).min(w);
            let sum = ii[y1 * (w + 1) + x1] - ii[y0 * (w + 1) + x1] - ii[y1 * (w + 1) + x0] + ii[y0 * (w + 1) + x0];
            let n = ((y1 - y0) * (x1 - x0)) as f64;
            out[y * w + x] = f64::from(img.at(x, y)) <= sum / n - constant;
        }
    }
    out
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let p = parent[parent[i as usize] as usize];
        parent[i as usize] = p;
        i = p;
    }
    i
}

/// The eight neighbour offsets in clockwise order on screen (y down), starting east.
const DIRS: [(i32, i32); 8] = [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)];

/// Outer borders of the 8-connected foreground components with at least `min_pixels` pixels,
/// each a closed chain of pixel positions no longer than `max_len` (longer ones are dropped).
pub(crate) fn outer_contours(
    fg: &[bool],
    w: usize,
    h: usize,
    min_pixels: usize,
    max_len: usize,
) -> Vec<Vec<(i32, i32)>> {
    const NONE: u32 = u32::MAX;
    let mut labels = vec![NONE; w * h];
    let mut parent: Vec<u32> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            if !fg[y * w + x] {
                continue;
            }
            let mut best = NONE;
            let neigh = [
                (x.wrapping_sub(1), y),
                (x.wrapping_sub(1), y.wrapping_sub(1)),
                (x, y.wrapping_sub(1)),
                (x + 1, y.wrapping_sub(1)),
            ];
            for (nx, ny) in neigh {
                if nx >= w || ny >= h {
                    continue;
                }
                let l = labels[ny * w + nx];
                if l == NONE {
                    continue;
                }
                if best == NONE {
                    best = find(&mut parent, l);
                } else {
                    let a = find(&mut parent, l);
                    if a != best {
                        let (lo, hi) = if a < best { (a, best) } else { (best, a) };
                        parent[hi as usize] = lo;
                        best = lo;
                    }
                }
            }
            if best == NONE {
                best = parent.len() as u32;
                parent.push(best);
            }
            labels[y * w + x] = best;
        }
    }
    // Final roots, pixel counts and the first pixel of each component in raster order.
    let n = parent.len();
    let mut count = vec![0usize; n];
    let mut first = vec![usize::MAX; n];
    for (i, l) in labels.iter_mut().enumerate() {
        if *l == NONE {
            continue;
        }
        let root = find(&mut parent, *l);
        *l = root;
        count[root as usize] += 1;
        if first[root as usize] == usize::MAX {
            first[root as usize] = i;
        }
    }
    let fg_at =
        |x: i32, y: i32| x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h && fg[y as usize * w + x as usize];
    let mut out = Vec::new();
    for root in 0..n {
        if count[root] < min_pixels || first[root] == usize::MAX {
            continue;
        }
        let s = ((first[root] % w) as i32, (first[root] / w) as i32);
        // Clockwise from west for the first neighbour.
        let mut p1 = None;
        for k in 1..8 {
            let d = DIRS[(4 + k) % 8];
            let q = (s.0 + d.0, s.1 + d.1);
            if fg_at(q.0, q.1) {
                p1 = Some(q);
                break;
            }
        }
        let Some(p1) = p1 else { continue };
        let mut contour = Vec::new();
        let (mut i2, mut i3) = (p1, s);
        let mut ok = true;
        loop {
            let dd = (i2.0 - i3.0, i2.1 - i3.1);
            let d = DIRS.iter().position(|&v| v == dd).unwrap_or(0);
            let mut i4 = i2;
            for k in 1..=8 {
                let v = DIRS[(d + 8 - k) % 8];
                let q = (i3.0 + v.0, i3.1 + v.1);
                if fg_at(q.0, q.1) {
                    i4 = q;
                    break;
                }
            }
            contour.push(i3);
            if contour.len() > max_len {
                ok = false;
                break;
            }
            if i4 == s && i3 == p1 {
                break;
            }
            i2 = i3;
            i3 = i4;
        }
        if ok {
            out.push(contour);
        }
    }
    out
}

fn point_line_distance(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len = (dx * dx + dy * dy).sqrt();
    if len < 1e-12 {
        return ((p.0 - a.0).powi(2) + (p.1 - a.1).powi(2)).sqrt();
    }
    ((p.0 - a.0) * dy - (p.1 - a.1) * dx).abs() / len
}

/// Douglas-Peucker simplification of the open chain `pts[lo..=hi]`; pushes kept indices
/// (excluding `hi`) to `keep`.
fn dp_chain(pts: &[(f64, f64)], lo: usize, hi: usize, eps: f64, keep: &mut Vec<usize>) {
    let mut stack = vec![(lo, hi)];
    let mut kept = vec![lo];
    while let Some((a, b)) = stack.pop() {
        let mut best = (0.0, a);
        for i in a + 1..b {
            let d = point_line_distance(pts[i], pts[a], pts[b]);
            if d > best.0 {
                best = (d, i);
            }
        }
        if best.0 > eps {
            kept.push(best.1);
            stack.push((a, best.1));
            stack.push((best.1, b));
        }
    }
    kept.sort_unstable();
    keep.extend(kept);
}

/// Simplifies a closed contour with Douglas-Peucker (tolerance `eps` pixels) and returns the
/// vertices in contour order.
pub(crate) fn approx_polygon(contour: &[(i32, i32)], eps: f64) -> Vec<(f64, f64)> {
    let n = contour.len();
    if n < 3 {
        return contour.iter().map(|&(x, y)| (f64::from(x), f64::from(y))).collect();
    }
    let far = |from: usize, pts: &[(i32, i32)]| {
        let (fx, fy) = pts[from];
        (0..pts.len())
            .max_by_key(|&i| (pts[i].0 - fx).pow(2) + (pts[i].1 - fy).pow(2))
            .unwrap_or(0)
    };
    let a = far(0, contour);
    let b = far(a, contour);
    let (a, b) = if a < b { (a, b) } else { (b, a) };
    if a == b {
        return vec![(f64::from(contour[a].0), f64::from(contour[a].1))];
    }
    // Rotate so the chain starts at a; b sits at b - a; chain closes back at a (index n).
    let pts: Vec<(f64, f64)> = (0..=n)
        .map(|i| contour[(a + i) % n])
        .map(|(x, y)| (f64::from(x), f64::from(y)))
        .collect();
    let mid = b - a;
    let mut keep = Vec::new();
    dp_chain(&pts, 0, mid, eps, &mut keep);
    dp_chain(&pts, mid, n, eps, &mut keep);
    keep.into_iter().map(|i| pts[i]).collect()
}

/// The homography mapping `src[i]` to `dst[i]` (four point pairs), or None when degenerate.
pub(crate) fn homography4(src: &[[f64; 2]; 4], dst: &[[f64; 2]; 4]) -> Option<Matrix3<f64>> {
    // Normalise both point sets for conditioning.
    let norm = |p: &[[f64; 2]; 4]| {
        let cx = p.iter().map(|v| v[0]).sum::<f64>() / 4.0;
        let cy = p.iter().map(|v| v[1]).sum::<f64>() / 4.0;
        let d = p
            .iter()
            .map(|v| ((v[0] - cx).powi(2) + (v[1] - cy).powi(2)).sqrt())
            .sum::<f64>()
            / 4.0;
        let s = if d > 1e-12 { std::f64::consts::SQRT_2 / d } else { 1.0 };
        Matrix3::new(s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0)
    };
    let ts = norm(src);
    let td = norm(dst);
    // No three points of either set may be collinear.
    for (t, p) in [(&ts, src), (&td, dst)] {
        let q: Vec<Vector3<f64>> = p.iter().map(|v| t * Vector3::new(v[0], v[1], 1.0)).collect();
        for skip in 0..4 {
            let idx: Vec<usize> = (0..4).filter(|&i| i != skip).collect();
            let (a, b, c) = (q[idx[0]], q[idx[1]], q[idx[2]]);
            let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
            if area.abs() < 1e-9 {
                return None;
            }
        }
    }
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    let mut b = SVector::<f64, 8>::zeros();
    for i in 0..4 {
        let s = ts * Vector3::new(src[i][0], src[i][1], 1.0);
        let d = td * Vector3::new(dst[i][0], dst[i][1], 1.0);
        let (x, y, u, v) = (s.x, s.y, d.x, d.y);
        a.set_row(
            2 * i,
            &nalgebra::RowSVector::<f64, 8>::from_row_slice(&[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y]),
        );
        a.set_row(
            2 * i + 1,
            &nalgebra::RowSVector::<f64, 8>::from_row_slice(&[0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y]),
        );
        b[2 * i] = u;
        b[2 * i + 1] = v;
    }
    let h = a.lu().solve(&b)?;
    let hn = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0);
    let hm = td.try_inverse()? * hn * ts;
    if !hm.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(hm / hm[(2, 2)])
}

/// Applies a homography to a point.
#[inline]
pub(crate) fn apply_h(h: &Matrix3<f64>, x: f64, y: f64) -> (f64, f64) {
    let w = h[(2, 0)] * x + h[(2, 1)] * y + h[(2, 2)];
    (
        (h[(0, 0)] * x + h[(0, 1)] * y + h[(0, 2)]) / w,
        (h[(1, 0)] * x + h[(1, 1)] * y + h[(1, 2)]) / w,
    )
}

/// Otsu's threshold of values in 0..=255.
pub(crate) fn otsu(values: &[f64]) -> f64 {
    let mut hist = [0f64; 256];
    for &v in values {
        hist[v.clamp(0.0, 255.0) as usize] += 1.0;
    }
    let total: f64 = values.len() as f64;
    let sum: f64 = hist.iter().enumerate().map(|(i, c)| i as f64 * c).sum();
    let (mut w0, mut sum0, mut best, mut best_t) = (0.0, 0.0, -1.0, 127.0);
    for (t, c) in hist.iter().enumerate() {
        w0 += c;
        sum0 += t as f64 * c;
        let w1 = total - w0;
        if w0 == 0.0 || w1 == 0.0 {
            continue;
        }
        let m0 = sum0 / w0;
        let m1 = (sum - sum0) / w1;
        let between = w0 * w1 * (m0 - m1).powi(2);
        if between > best {
            best = between;
            best_t = t as f64 + 0.5;
        }
    }
    best_t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outer_contour_of_a_tilted_square_simplifies_to_four_corners() {
        let (w, h) = (60usize, 50usize);
        let centre = (30.0, 25.0);
        let (c, s) = (0.3f64.cos(), 0.3f64.sin());
        let mut fg = vec![false; w * h];
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f64 - centre.0, y as f64 - centre.1);
                let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
                // A ring: square of half-side 15 with a hole of half-side 8.
                fg[y * w + x] = u.abs().max(v.abs()) <= 15.0 && u.abs().max(v.abs()) > 8.0;
            }
        }
        let contours = outer_contours(&fg, w, h, 10, 1000);
        assert_eq!(contours.len(), 1);
        let poly = approx_polygon(&contours[0], 0.03 * contours[0].len() as f64);
        assert_eq!(poly.len(), 4, "{poly:?}");
        for (x, y) in poly {
            let r = ((x - centre.0).powi(2) + (y - centre.1).powi(2)).sqrt();
            assert!((r - 15.0 * 2f64.sqrt()).abs() < 1.5, "{r}");
        }
    }

    #[test]
    fn homography_maps_the_four_points() {
        let src = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        let dst = [[10.0, 12.0], [50.0, 9.0], [55.0, 60.0], [8.0, 49.0]];
        let h = homography4(&src, &dst).unwrap();
        for (s, d) in src.iter().zip(&dst) {
            let (x, y) = apply_h(&h, s[0], s[1]);
            assert!((x - d[0]).abs() < 1e-9 && (y - d[1]).abs() < 1e-9);
        }
        assert!(homography4(&src, &[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]).is_none());
    }
}
