//! From edge samples to goal points: the boundary's depth profile fitted along it (smoothing
//! and rejecting points off it), farthest-first downsampling, ordering into a path, depth-jump
//! rejection and smoothing along the path.

use crate::fit::robust_fit;
use crate::index::PointIndex;
use crate::params::BoundaryParams;

/// An edge point with its window's disparity and confidence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct EdgeSample {
    pub pixel: [f64; 2],
    pub disparity_px: f64,
    pub confidence: f64,
}

/// Outcome of the profile fit for one edge sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Profiled {
    /// Smoothed position and disparity, and the confidence with the profile residual in it.
    Kept(EdgeSample),
    Isolated,
    OffSurface,
}

/// For each sample, fits the disparity of its neighbours within `profile_radius_px` as a
/// quadratic of their position along the boundary (the principal direction of their
/// pixels), robustly; a sample off that profile is rejected, the others move onto it (and
/// onto a quadratic fit of the boundary's course across, which removes the half-pixel steps
/// of the label grid).
pub(crate) fn fit_profile(samples: &[EdgeSample], params: &BoundaryParams) -> Vec<Profiled> {
    let pixels: Vec<[f64; 2]> = samples.iter().map(|s| s.pixel).collect();
    let index = PointIndex::new(&pixels);
    let r = params.profile_radius_px;
    let cluster = cluster_sizes(&pixels, &index, r);
    samples
        .iter()
        .zip(&cluster)
        .map(|(s, &cluster_size)| {
            let near = index.within(&s.pixel, r);
            if near.len() < params.min_neighbours.max(3) || cluster_size < params.min_cluster_points {
                return Profiled::Isolated;
            }
            // Principal direction of the neighbourhood.
            let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
            let (mx, my) = near
                .iter()
                .fold((0.0, 0.0), |(a, b), &j| (a + pixels[j][0], b + pixels[j][1]));
            let (mx, my) = (mx / near.len() as f64, my / near.len() as f64);
            for &j in &near {
                let (dx, dy) = (pixels[j][0] - mx, pixels[j][1] - my);
                sxx += dx * dx;
                sxy += dx * dy;
                syy += dy * dy;
            }
            let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
            let (along, across) = ([angle.cos(), angle.sin()], [-angle.sin(), angle.cos()]);
            let coords = |j: usize| {
                let (dx, dy) = (pixels[j][0] - s.pixel[0], pixels[j][1] - s.pixel[1]);
                (
                    (dx * along[0] + dy * along[1]) / r,
                    (dx * across[0] + dy * across[1]) / r,
                )
            };
            let rows: Vec<([f64; 3], f64)> = near
                .iter()
                .map(|&j| {
                    let (t, _) = coords(j);
                    ([1.0, t, t * t], samples[j].disparity_px)
                })
                .collect();
            let band = (params.outlier_sigmas * params.max_profile_residual_px).max(1.0);
            let Some(fit) = robust_fit(&rows, params.outlier_sigmas, params.min_sigma_px, band) else {
                return Profiled::OffSurface;
            };
            let residual = s.disparity_px - fit.coef[0];
            if fit.inliers < params.min_neighbours.max(3) || residual.abs() > params.max_profile_residual_px {
                return Profiled::OffSurface;
            }
            // The boundary's course across, from the inliers.
            let course: Vec<([f64; 3], f64)> = near
                .iter()
                .zip(&fit.inlier)
                .filter(|(_, &k)| k)
                .map(|(&j, _)| {
                    let (t, n) = coords(j);
                    ([1.0, t, t * t], n)
                })
                .collect();
            let offset =
                robust_fit(&course, params.outlier_sigmas, 0.5 / r, f64::INFINITY).map_or(0.0, |f| f.coef[0] * r);
            let quality = (-(residual / params.max_profile_residual_px).powi(2)).exp();
            Profiled::Kept(EdgeSample {
                pixel: [s.pixel[0] + offset * across[0], s.pixel[1] + offset * across[1]],
                disparity_px: fit.coef[0],
                confidence: s.confidence * quality,
            })
        })
        .collect()
}

/// The boundary's disparity as one quadratic of the image position over the whole boundary,
/// fitted robustly: `true` for the samples within `max_residual_px` of it. A run of wrong
/// samples agrees with itself along the boundary, but not with the rest of the tissue.
pub(crate) fn on_global_surface(samples: &[EdgeSample], params: &BoundaryParams) -> Vec<bool> {
    if samples.len() < 12 {
        return vec![true; samples.len()];
    }
    let n = samples.len() as f64;
    let (mu, mv) = samples
        .iter()
        .fold((0.0, 0.0), |(a, b), s| (a + s.pixel[0] / n, b + s.pixel[1] / n));
    let scale = samples
        .iter()
        .map(|s| (s.pixel[0] - mu).abs().max((s.pixel[1] - mv).abs()))
        .fold(1.0, f64::max);
    let rows: Vec<([f64; 6], f64)> = samples
        .iter()
        .map(|s| {
            let (x, y) = ((s.pixel[0] - mu) / scale, (s.pixel[1] - mv) / scale);
            ([1.0, x, y, x * x, x * y, y * y], s.disparity_px)
        })
        .collect();
    let band = 3.0 * params.max_global_residual_px;
    let Some(fit) = robust_fit(
        &rows,
        params.outlier_sigmas,
        params.max_global_residual_px / params.outlier_sigmas,
        band,
    ) else {
        // A boundary too short or straight for a surface: the depth-jump check remains.
        return vec![true; samples.len()];
    };
    rows.iter()
        .map(|(x, y)| {
            (y - fit.coef.iter().zip(x).map(|(c, xi)| c * xi).sum::<f64>()).abs() <= params.max_global_residual_px
        })
        .collect()
}

/// For each point, the size of its cluster: points joined when within `radius`.
fn cluster_sizes(pixels: &[[f64; 2]], index: &PointIndex, radius: f64) -> Vec<usize> {
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let mut parent: Vec<usize> = (0..pixels.len()).collect();
    for (i, p) in pixels.iter().enumerate() {
        for j in index.within(p, radius) {
            let (a, b) = (root(&mut parent, i), root(&mut parent, j));
            if a != b {
                parent[a.max(b)] = a.min(b);
            }
        }
    }
    let roots: Vec<usize> = (0..pixels.len()).map(|i| root(&mut parent, i)).collect();
    let mut size = vec![0usize; pixels.len()];
    for &r in &roots {
        size[r] += 1;
    }
    roots.iter().map(|&r| size[r]).collect()
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Farthest-first traversal from the point farthest from the centroid (an end of the
/// boundary): indices of points no two closer than `spacing`, every point within `spacing` of
/// one, and for each input point the index (into the result) of its nearest chosen point.
pub(crate) fn farthest_first(points: &[[f64; 3]], spacing: f64) -> (Vec<usize>, Vec<usize>) {
    if points.is_empty() {
        return (Vec::new(), Vec::new());
    }
    let n = points.len() as f64;
    let c = points
        .iter()
        .fold([0.0; 3], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n, a[2] + p[2] / n]);
    let first = (0..points.len())
        .max_by(|&i, &j| dist(&points[i], &c).total_cmp(&dist(&points[j], &c)).then(j.cmp(&i)))
        .unwrap_or(0);
    let mut chosen = vec![first];
    let mut nearest = vec![0usize; points.len()];
    let mut d_min: Vec<f64> = points.iter().map(|p| dist(p, &points[first])).collect();
    loop {
        let (far, &d) = d_min
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(&a.0)))
            .unwrap_or((0, &0.0));
        if d < spacing {
            break;
        }
        let k = chosen.len();
        chosen.push(far);
        for (i, p) in points.iter().enumerate() {
            let di = dist(p, &points[far]);
            if di < d_min[i] {
                d_min[i] = di;
                nearest[i] = k;
            }
        }
    }
    (chosen, nearest)
}

/// Orders points into a path: the longest path through their minimum spanning tree, with the
/// points off it inserted where they lengthen the path least. Starts at the end with the
/// smaller `key` (the image column, so the order does not depend on the traversal).
pub(crate) fn order_path(points: &[[f64; 3]], key: &[f64]) -> Vec<usize> {
    let n = points.len();
    if n <= 2 {
        let mut order: Vec<usize> = (0..n).collect();
        if n == 2 && key[1] < key[0] {
            order.reverse();
        }
        return order;
    }
    // Prim's algorithm, O(n^2): n is the number of goal points.
    let mut parent = vec![usize::MAX; n];
    let mut best = vec![f64::INFINITY; n];
    let mut in_tree = vec![false; n];
    best[0] = 0.0;
    let mut adjacency: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n];
    for _ in 0..n {
        let Some(u) = (0..n)
            .filter(|&i| !in_tree[i])
            .min_by(|&a, &b| best[a].total_cmp(&best[b]))
        else {
            break;
        };
        in_tree[u] = true;
        if parent[u] != usize::MAX {
            let d = dist(&points[u], &points[parent[u]]);
            adjacency[u].push((parent[u], d));
            adjacency[parent[u]].push((u, d));
        }
        for v in 0..n {
            let d = dist(&points[u], &points[v]);
            if !in_tree[v] && d < best[v] {
                best[v] = d;
                parent[v] = u;
            }
        }
    }
    // Tree distances from a node, with the predecessor on the way.
    let sweep = |start: usize| {
        let mut d = vec![f64::INFINITY; n];
        let mut prev = vec![usize::MAX; n];
        d[start] = 0.0;
        let mut stack = vec![start];
        while let Some(u) = stack.pop() {
            for &(v, w) in &adjacency[u] {
                if d[v].is_infinite() {
                    d[v] = d[u] + w;
                    prev[v] = u;
                    stack.push(v);
                }
            }
        }
        (d, prev)
    };
    let farthest = |d: &[f64]| {
        (0..n)
            .filter(|&i| d[i].is_finite())
            .max_by(|&a, &b| d[a].total_cmp(&d[b]).then(b.cmp(&a)))
            .unwrap_or(0)
    };
    let (d0, _) = sweep(0);
    let a = farthest(&d0);
    let (da, prev) = sweep(a);
    let b = farthest(&da);
    let mut path = vec![b];
    while let Some(&last) = path.last() {
        if last == a || prev[last] == usize::MAX {
            break;
        }
        path.push(prev[last]);
    }
    let mut on_path = vec![false; n];
    for &i in &path {
        on_path[i] = true;
    }
    // Cheapest insertion of the rest, in index order (deterministic).
    for i in 0..n {
        if on_path[i] {
            continue;
        }
        let p = &points[i];
        let mut best_pos = 0;
        let mut best_cost = dist(p, &points[path[0]]);
        let end_cost = dist(p, &points[path[path.len() - 1]]);
        if end_cost < best_cost {
            best_pos = path.len();
            best_cost = end_cost;
        }
        for k in 0..path.len() - 1 {
            let (x, y) = (&points[path[k]], &points[path[k + 1]]);
            let cost = dist(x, p) + dist(p, y) - dist(x, y);
            if cost < best_cost {
                best_cost = cost;
                best_pos = k + 1;
            }
        }
        path.insert(best_pos, i);
    }
    if key[path[path.len() - 1]] < key[path[0]] {
        path.reverse();
    }
    path
}

/// Removes, worst first, path points whose depth is more than `max_jump` from what their
/// neighbours predict (interpolated between them; at the ends, extrapolated from the next
/// two). Returns the indices (into `path`) removed.
pub(crate) fn reject_depth_jumps(path: &mut Vec<[f64; 3]>, max_jump: f64) -> Vec<usize> {
    let mut removed_at = Vec::new();
    let mut alive: Vec<usize> = (0..path.len()).collect();
    loop {
        let n = alive.len();
        if n < 3 {
            break;
        }
        let lateral = |a: &[f64; 3], b: &[f64; 3]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let predicted = |i: usize, j: usize, k: usize| {
            // Depth at i along the line through j and k, by lateral distance from j.
            let (pi, pj, pk) = (&path[alive[i]], &path[alive[j]], &path[alive[k]]);
            let djk = lateral(pj, pk).max(1e-9);
            let dji = lateral(pj, pi);
            let s = if i > j.min(k) && i < j.max(k) {
                dji / (dji + lateral(pi, pk)).max(1e-9)
            } else {
                -dji / djk
            };
            pj[2] + s * (pk[2] - pj[2])
        };
        let mut worst: Option<(usize, f64)> = None;
        for i in 0..n {
            let z_hat = if i == 0 {
                predicted(0, 1, 2)
            } else if i == n - 1 {
                predicted(n - 1, n - 2, n - 3)
            } else {
                predicted(i, i - 1, i + 1)
            };
            let e = (path[alive[i]][2] - z_hat).abs();
            if e > max_jump && worst.is_none_or(|(_, w)| e > w) {
                worst = Some((i, e));
            }
        }
        match worst {
            Some((i, _)) => {
                removed_at.push(alive[i]);
                alive.remove(i);
            }
            None => break,
        }
    }
    let kept: Vec<[f64; 3]> = alive.iter().map(|&i| path[i]).collect();
    *path = kept;
    removed_at.sort_unstable();
    removed_at
}

/// `passes` of [1, 2, 1] / 4 over the interior points; the ends stay.
pub(crate) fn smooth(path: &mut [[f64; 3]], passes: usize) {
    for _ in 0..passes {
        if path.len() < 3 {
            return;
        }
        let old = path.to_vec();
        for i in 1..path.len() - 1 {
            for k in 0..3 {
                path[i][k] = 0.25 * old[i - 1][k] + 0.5 * old[i][k] + 0.25 * old[i + 1][k];
            }
        }
    }
}
