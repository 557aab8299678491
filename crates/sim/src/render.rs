//! The stereo renderer: rasterises the tissue map and ray-casts the instruments into a
//! G-buffer per rectified view, shades it with the endoscope's own light (concentrated at the
//! image centre, falling off to the edges, wet specular highlights), resamples the raw views
//! through each raw camera's rotation and distortion, adds sensor noise, and reads the ground
//! truth off the same buffers: depth, disparity (occlusions marked), instance labels,
//! keypoints with visibility and the boundary line.
//!
//! Everything is a pure function of its inputs and `frame_seed`.

use geometry::{Pose, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use crate::camera::StereoRig;
use crate::instrument::{Instrument, PartMaterial, KEYPOINT_NAMES};
use crate::noise::NoiseStream;
use crate::scene::Scene;

pub use imaging::RgbImage;

/// Instance ids in the label image: 0 none, then the two tissues, then instruments in order.
pub const BACKGROUND_TISSUE_ID: u16 = 1;
pub const RAISED_TISSUE_ID: u16 = 2;
pub const FIRST_INSTRUMENT_ID: u16 = 3;

/// Light, exposure and noise.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderOptions {
    /// Standard deviation of the sensor noise, in 8-bit grey levels.
    pub noise_levels: f32,
    /// Angle (rad) at which the endoscope light falls to 1/e of its centre value.
    pub light_falloff_rad: f32,
    pub ambient: f32,
    /// Brightness at the working distance.
    pub exposure: f32,
    /// Working distance at which `exposure` applies (inverse-square falloff around it).
    pub working_distance_m: f32,
    /// Extra border rendered around the rectified views so the raw views resample real
    /// content, as a fraction of the width.
    pub margin_frac: f32,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            noise_levels: 2.0,
            light_falloff_rad: 0.55,
            ambient: 0.06,
            exposure: 1.25,
            working_distance_m: 0.08,
            margin_frac: 0.08,
        }
    }
}

/// One instrument's keypoints in the left rectified view.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Keypoints {
    pub instrument: &'static str,
    pub instance_id: u16,
    pub names: [&'static str; 5],
    pub uv: Vec<[f64; 2]>,
    pub xyz_c: Vec<[f64; 3]>,
    pub visible: Vec<bool>,
}

/// The true boundary line in the left rectified camera frame C and in the left image.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Boundary {
    pub xyz_c: Vec<[f64; 3]>,
    pub uv: Vec<[f64; 2]>,
}

/// A rendered stereo frame with its ground truth (all of it in the left rectified view).
#[derive(Clone, Debug)]
pub struct Frame {
    /// The raw views (as the cameras deliver them), when raw maps were given.
    pub left_raw: Option<RgbImage>,
    pub right_raw: Option<RgbImage>,
    pub left_rect: RgbImage,
    pub right_rect: RgbImage,
    /// Depth along the optical axis, metres; +inf where nothing was hit.
    pub depth_m: Vec<f32>,
    /// `fx * baseline / depth`, pixels; +inf where unknown or occluded in the right view.
    pub disparity_px: Vec<f32>,
    /// Instance ids (see the constants); 0 where nothing was hit.
    pub labels: Vec<u16>,
    pub keypoints: Vec<Keypoints>,
    pub boundary: Boundary,
}

/// What a G-buffer pixel holds. Tissue pixels keep only where they hit the tissue map
/// (deferred texturing: attributes are fetched once per visible pixel in the parallel shading
/// pass); instrument pixels keep their normal.
#[derive(Clone, Copy)]
struct Sample {
    z: f32,
    /// Tissue: fractional map coordinates (i, j); instruments: the view-frame normal.
    attr: [f32; 3],
    /// Instance id for instruments (tissue ids are resolved when shading).
    label: u16,
    material: u8,
}

// Sample materials.
const NOTHING: u8 = 0;
const TISSUE: u8 = 1;
const SHAFT: u8 = 2;
const METAL: u8 = 3;

const EMPTY: Sample = Sample {
    z: f32::INFINITY,
    attr: [0.0; 3],
    label: 0,
    material: NOTHING,
};

/// One view's buffers at the rendered (margin-extended) size.
struct View {
    width: usize,
    height: usize,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    buffer: Vec<Sample>,
}

impl View {
    fn ray(&self, u: f32, v: f32) -> Vector3<f64> {
        Vector3::new(((u - self.cx) / self.fx) as f64, ((v - self.cy) / self.fy) as f64, 1.0)
    }
}

/// The tissue mesh uses every `MESH_STRIDE`-th map point at its finest; the map's own
/// resolution carries the texture, normals and the boundary.
const MESH_STRIDE: usize = 2;
/// Finest mesh cells per block (each way): the unit of culling and of mesh coarsening.
const BLOCK: usize = 8;
/// A block is meshed with cells of 2, 4 or 8 finest cells where the flat triangles so made
/// stay within this height of every map point (20 um: well under 0.1 px at the working
/// distance); elsewhere (the ridge, the step at the boundary, strong curvature) it keeps
/// the finest cells. Most of the tissue is smooth, so most triangles go.
const MESH_TOLERANCE_M: f32 = 2e-5;
/// How far (pixels) outside a triangle a pixel centre may be and still be drawn by it.
const EDGE_SLACK_PX: f32 = 1e-3;

/// Mesh vertices along a map side of `n` points.
fn mesh_points(n: usize) -> usize {
    (n - 1).div_ceil(MESH_STRIDE) + 1
}

/// The cell size (in finest mesh cells: 1, 2, 4 or 8) of each block of a height map, row-major
/// over blocks: the largest whose triangulation (each cell split along the diagonal from its
/// (0, 0) to its (1, 1) corner, as the rasteriser does) is within `MESH_TOLERANCE_M` of all
/// map points of the block. Blocks cut by the map's edge keep the finest cells.
pub(crate) fn mesh_block_cells(nx: usize, ny: usize, height: &[f32]) -> Vec<u8> {
    let (mnx, mny) = (mesh_points(nx), mesh_points(ny));
    let (nbx, nby) = ((mnx - 1).div_ceil(BLOCK), (mny - 1).div_ceil(BLOCK));
    let span = BLOCK * MESH_STRIDE; // map cells per block side
    let h = |i: usize, j: usize| height[j * nx + i];
    let fits = |i0: usize, j0: usize, cells: usize| -> bool {
        let c = cells * MESH_STRIDE; // map cells per mesh cell
        for cj in (j0..j0 + span).step_by(c) {
            for ci in (i0..i0 + span).step_by(c) {
                let (a, b, cc, d) = (h(ci, cj), h(ci + c, cj), h(ci, cj + c), h(ci + c, cj + c));
                for j in cj..=cj + c {
                    for i in ci..=ci + c {
                        let (s, t) = ((i - ci) as f32 / c as f32, (j - cj) as f32 / c as f32);
                        let flat = if s >= t {
                            a + s * (b - a) + t * (d - b)
                        } else {
                            a + s * (d - cc) + t * (cc - a)
                        };
                        if (flat - h(i, j)).abs() > MESH_TOLERANCE_M {
                            return false;
                        }
                    }
                }
            }
        }
        true
    };
    (0..nby)
        .into_par_iter()
        .flat_map_iter(|bj| {
            (0..nbx).map(move |bi| {
                let (i0, j0) = (bi * span, bj * span);
                if i0 + span > nx - 1 || j0 + span > ny - 1 {
                    return 1;
                }
                [BLOCK, BLOCK / 2, BLOCK / 4]
                    .into_iter()
                    .find(|&c| fits(i0, j0, c))
                    .unwrap_or(1) as u8
            })
        })
        .collect()
}

#[inline]
fn floor_i32(x: f32) -> i32 {
    crate::noise::fast_floor(x) as i32
}

#[inline]
fn ceil_i32(x: f32) -> i32 {
    -(crate::noise::fast_floor(-x) as i32)
}

fn rasterise_tissue(scene: &Scene, g_vw: &Pose, view: &mut View) {
    let map = &scene.map;
    let (fx, fy, cx, cy) = (view.fx, view.fy, view.cx, view.cy);
    let r = g_vw.rotation.cast::<f32>();
    let t = g_vw.translation.cast::<f32>();
    // Mesh vertex (mi, mj) is map point (mi * stride, mj * stride), clamped to the map.
    let (mnx, mny) = (mesh_points(map.nx), mesh_points(map.ny));
    let nbx = (mnx - 1).div_ceil(BLOCK);
    let map_ij = |mi: usize, mj: usize| ((mi * MESH_STRIDE).min(map.nx - 1), (mj * MESH_STRIDE).min(map.ny - 1));
    let map_height = |mi: usize, mj: usize| {
        let (i, j) = map_ij(mi, mj);
        map.height[j * map.nx + i]
    };
    let cells_of = |bi: usize, bj: usize| map.mesh_cells[bj * nbx + bi] as usize;
    // A vertex on a block edge shared with a coarser block sits on that block's straight edge
    // (its height interpolated between the coarse vertices), so that the finer block's
    // triangles meet the coarser one's without cracks.
    let vertex_height = |mi: usize, mj: usize| -> f32 {
        let (on_i, on_j) = (mi % BLOCK == 0, mj % BLOCK == 0);
        let (along, fixed_i) = match (on_i, on_j) {
            (true, false) => (mj, true),
            (false, true) => (mi, false),
            _ => return map_height(mi, mj), // inside a block, or a block corner
        };
        let (bi, bj) = (mi / BLOCK, mj / BLOCK);
        // The blocks on either side of the edge (those that exist).
        let sides = if fixed_i {
            [(bi.wrapping_sub(1), bj), (bi, bj)]
        } else {
            [(bi, bj.wrapping_sub(1)), (bi, bj)]
        };
        let nby = map.mesh_cells.len() / nbx;
        let c = sides
            .iter()
            .filter(|&&(i, j)| i < nbx && j < nby)
            .map(|&(i, j)| cells_of(i, j))
            .max()
            .unwrap_or(1);
        let r = along % c;
        if r == 0 {
            return map_height(mi, mj);
        }
        let a = along - r;
        let (ha, hb) = if fixed_i {
            (map_height(mi, a), map_height(mi, a + c))
        } else {
            (map_height(a, mj), map_height(a + c, mj))
        };
        ha + (hb - ha) * (r as f32 / c as f32)
    };
    // (u, v, 1/z, i, j); 1/z <= 0 marks a vertex behind the camera.
    let project = |mi: usize, mj: usize| -> [f32; 5] {
        let (i, j) = map_ij(mi, mj);
        let p = nalgebra::Vector3::new(
            (map.x0 + i as f64 * map.step_m) as f32,
            (map.y0 + j as f64 * map.step_m) as f32,
            vertex_height(mi, mj),
        );
        let q = r * p + t;
        if q.z <= 1e-3 {
            [0.0, 0.0, -1.0, i as f32, j as f32]
        } else {
            let iz = 1.0 / q.z;
            [fx * q.x * iz + cx, fy * q.y * iz + cy, iz, i as f32, j as f32]
        }
    };
    let (w, h) = (view.width as i32, view.height as i32);
    let buffer = &mut view.buffer;
    let mut triangle = |a: [f32; 5], b: [f32; 5], c: [f32; 5]| {
        if a[2] <= 0.0 || b[2] <= 0.0 || c[2] <= 0.0 {
            return;
        }
        let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
        if area.abs() < 1e-12 {
            return;
        }
        let x0 = ceil_i32(a[0].min(b[0]).min(c[0])).max(0);
        let x1 = floor_i32(a[0].max(b[0]).max(c[0])).min(w - 1);
        let y0 = ceil_i32(a[1].min(b[1]).min(c[1])).max(0);
        let y1 = floor_i32(a[1].max(b[1]).max(c[1])).min(h - 1);
        if x0 > x1 || y0 > y1 {
            return;
        }
        // Everything interpolated is an affine function of the pixel position: barycentric
        // weights w0, w1, the inverse depth and the depth-weighted map coordinates. Evaluate
        // each as `A dx + B dy + C` about vertex c (about the image origin, the constant
        // terms cancel to a few 1e-5 and neighbouring triangles left pixels between them
        // unfilled) and step it along the row by adding A.
        let inv_area = 1.0 / area;
        let (a0, b0) = ((b[1] - c[1]) * inv_area, (c[0] - b[0]) * inv_area);
        let (a1, b1) = ((c[1] - a[1]) * inv_area, (a[0] - c[0]) * inv_area);
        // f = w0 fa + w1 fb + (1 - w0 - w1) fc
        let plane = |fa: f32, fb: f32, fc: f32| {
            let (da, db) = (fa - fc, fb - fc);
            (a0 * da + a1 * db, b0 * da + b1 * db, fc)
        };
        let iz_plane = plane(a[2], b[2], c[2]);
        let u_plane = plane(a[2] * a[3], b[2] * b[3], c[2] * c[3]);
        let v_plane = plane(a[2] * a[4], b[2] * b[4], c[2] * c[4]);
        // A pixel is inside when within `EDGE_SLACK_PX` of each edge (|A| + |B| bounds the
        // weight's gradient), so that edges shared by two triangles, and the straight edges
        // where finer blocks meet coarser ones, leave no pixel out to rounding.
        let slack = |a: f32, b: f32| -EDGE_SLACK_PX * (a.abs() + b.abs());
        let (t0, t1, t2) = (slack(a0, b0), slack(a1, b1), slack(a0 + a1, b0 + b1));
        for y in y0..=y1 {
            let (dx, dy) = (x0 as f32 - c[0], y as f32 - c[1]);
            let mut w0 = a0 * dx + b0 * dy;
            let mut w1 = a1 * dx + b1 * dy;
            let mut iz = iz_plane.0 * dx + iz_plane.1 * dy + iz_plane.2;
            let mut un = u_plane.0 * dx + u_plane.1 * dy + u_plane.2;
            let mut vn = v_plane.0 * dx + v_plane.1 * dy + v_plane.2;
            let row = &mut buffer[(y * w) as usize..((y + 1) * w) as usize];
            for slot in &mut row[x0 as usize..=x1 as usize] {
                if w0 >= t0 && w1 >= t1 && 1.0 - w0 - w1 >= t2 {
                    let z = 1.0 / iz;
                    if z < slot.z {
                        *slot = Sample {
                            z,
                            attr: [un * z, vn * z, 0.0],
                            label: 0,
                            material: TISSUE,
                        };
                    }
                }
                w0 += a0;
                w1 += a1;
                iz += iz_plane.0;
                un += u_plane.0;
                vn += v_plane.0;
            }
        }
    };
    // Cull in blocks of cells: a block is drawn when the box around its projected corners
    // (padded for the relief inside it) meets the image. Most of the map is out of view.
    let pad = 24.0;
    let mut local = Vec::with_capacity((BLOCK + 1) * (BLOCK + 1));
    for bj in 0..(mny - 1).div_ceil(BLOCK) {
        for bi in 0..(mnx - 1).div_ceil(BLOCK) {
            let (i0, j0) = (bi * BLOCK, bj * BLOCK);
            let (i1, j1) = ((i0 + BLOCK).min(mnx - 1), (j0 + BLOCK).min(mny - 1));
            let corners = [project(i0, j0), project(i1, j0), project(i0, j1), project(i1, j1)];
            let in_front = corners.iter().filter(|c| c[2] > 0.0).count();
            if in_front == 0 {
                continue;
            }
            if in_front == 4 {
                let u0 = corners.iter().map(|c| c[0]).fold(f32::MAX, f32::min) - pad;
                let u1 = corners.iter().map(|c| c[0]).fold(f32::MIN, f32::max) + pad;
                let v0 = corners.iter().map(|c| c[1]).fold(f32::MAX, f32::min) - pad;
                let v1 = corners.iter().map(|c| c[1]).fold(f32::MIN, f32::max) + pad;
                if u1 < 0.0 || v1 < 0.0 || u0 >= w as f32 || v0 >= h as f32 {
                    continue;
                }
            }
            // Full blocks may use coarser cells (then i1 - i0 = j1 - j0 = BLOCK, a multiple).
            let c = cells_of(bi, bj);
            let (ni, nj) = ((i1 - i0) / c, (j1 - j0) / c);
            let stride = ni + 1;
            local.clear();
            for lj in 0..=nj {
                for li in 0..=ni {
                    local.push(project(i0 + li * c, j0 + lj * c));
                }
            }
            for lj in 0..nj {
                for li in 0..ni {
                    let a = lj * stride + li;
                    let (b, c, d) = (a + 1, a + stride, a + stride + 1);
                    triangle(local[a], local[b], local[d]);
                    triangle(local[a], local[d], local[c]);
                }
            }
        }
    }
}

fn raycast_instruments(instruments: &[Instrument], g_vw: &Pose, view: &mut View) {
    for (n, inst) in instruments.iter().enumerate() {
        let id = FIRST_INSTRUMENT_ID + n as u16;
        for part in &inst.parts {
            let cap = part.transformed(g_vw);
            // Screen bounds from points along the segment (clipped to the front), padded.
            let (mut u0, mut u1, mut v0, mut v1) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
            let mut any = false;
            for s in 0..=16 {
                let p = cap.a + (cap.b - cap.a) * (s as f64 / 16.0);
                if p.z <= cap.radius_m + 1e-3 {
                    continue;
                }
                any = true;
                let pad_u = view.fx * (cap.radius_m / (p.z - cap.radius_m)) as f32 + 2.0;
                let pad_v = view.fy * (cap.radius_m / (p.z - cap.radius_m)) as f32 + 2.0;
                let u = view.fx * (p.x / p.z) as f32 + view.cx;
                let v = view.fy * (p.y / p.z) as f32 + view.cy;
                u0 = u0.min(u - pad_u);
                u1 = u1.max(u + pad_u);
                v0 = v0.min(v - pad_v);
                v1 = v1.max(v + pad_v);
            }
            if !any || u1 < 0.0 || v1 < 0.0 {
                continue;
            }
            let x0 = u0.floor().max(0.0) as usize;
            let y0 = v0.floor().max(0.0) as usize;
            let x1 = (u1.ceil() as usize).min(view.width - 1);
            let y1 = (v1.ceil() as usize).min(view.height - 1);
            if x0 > x1 || y0 > y1 {
                continue;
            }
            // The capsule's ray-independent terms, once for all its pixels.
            let rays = cap.rays_from_origin();
            let material = match part.material {
                PartMaterial::Shaft => SHAFT,
                PartMaterial::Metal => METAL,
            };
            for y in y0..=y1 {
                for x in x0..=x1 {
                    let dir = view.ray(x as f32, y as f32);
                    if let Some(t) = rays.intersect(&dir) {
                        let z = t as f32; // dir.z = 1, so t is the depth
                        let slot = &mut view.buffer[y * view.width + x];
                        if z < slot.z {
                            let n = cap.normal_at(&(dir * t));
                            *slot = Sample {
                                z,
                                attr: [n.x as f32, n.y as f32, n.z as f32],
                                label: id,
                                material,
                            };
                        }
                    }
                }
            }
        }
    }
}

/// Bilinear fetch of tissue attributes at fractional map coordinates: albedo (0..3), world
/// normal (3..6), signed distance to the boundary (6) and wetness (7), as
/// `SurfacePoint::to_array`: all eight interpolated in one loop.
#[inline]
fn fetch_tissue(map: &crate::scene::TissueMap, fi: f32, fj: f32) -> [f32; 8] {
    // Truncation is floor once clamped to >= 0 (and `floor` is a libm call on baseline x86-64);
    // via i32, as conversions to 64 bits take several instructions there.
    let i0 = (fi.max(0.0) as i32 as usize).min(map.nx - 2);
    let j0 = (fj.max(0.0) as i32 as usize).min(map.ny - 2);
    let (ti, tj) = (
        (fi - i0 as i32 as f32).clamp(0.0, 1.0),
        (fj - j0 as i32 as f32).clamp(0.0, 1.0),
    );
    let k = j0 * map.nx + i0;
    // One bounds check for the four corners.
    let quad = &map.surface[k..k + map.nx + 2];
    let [a, b, c, d] = [quad[0], quad[1], quad[map.nx], quad[map.nx + 1]].map(|p| p.to_array());
    let ws = [(1.0 - ti) * (1.0 - tj), ti * (1.0 - tj), (1.0 - ti) * tj, ti * tj];
    std::array::from_fn(|n| ws[0] * a[n] + ws[1] * b[n] + ws[2] * c[n] + ws[3] * d[n])
}

/// Shades a view into linear-light RGB (f32) and resolves its instance labels; the light sits
/// at `light_v` in view coordinates and `r_vw` turns world normals into the view.
/// `needed[y]` is the range of columns of row `y` that any output samples (the rest of the
/// margin is never looked at, so it is not shaded).
fn shade(
    view: &View,
    scene: &Scene,
    r_vw: &nalgebra::Matrix3<f32>,
    light_v: [f32; 3],
    options: &RenderOptions,
    needed: &[(usize, usize)],
) -> (Vec<[f32; 3]>, Vec<u16>) {
    let specular = [
        (scene.materials[0].specular, scene.materials[0].shininess),
        (scene.materials[1].specular, scene.materials[1].shininess),
        (0.25, 30.0),
        (0.9, 40.0),
    ];
    let falloff2 = options.light_falloff_rad * options.light_falloff_rad;
    // Spot along +z of the endoscope: exp(-angle^2 / falloff^2), with the small-angle form
    // angle^2 ~ 2 (1 - cos angle), tabulated over 1 - cos angle in [0, 1].
    let spot_table: Vec<f32> = (0..=SPOT_STEPS)
        .map(|i| (-2.0 * (i as f32 / SPOT_STEPS as f32) / falloff2).exp())
        .collect();
    // Specular lobes nh^shininess = (nh^2)^(shininess / 2), tabulated over nh^2 in
    // [SPEC_MIN_NH2, 1] per class and interpolated linearly (error < 1e-4 of the peak for the
    // exponents used): no square root, logarithm or exponential per pixel.
    let spec_tables: Vec<Vec<f32>> = specular
        .iter()
        .map(|&(_, shininess)| {
            (0..=SPEC_STEPS)
                .map(|i| (SPEC_MIN_NH2 + (1.0 - SPEC_MIN_NH2) * i as f32 / SPEC_STEPS as f32).powf(0.5 * shininess))
                .collect()
        })
        .collect();
    let spec_scale = SPEC_STEPS as f32 / (1.0 - SPEC_MIN_NH2);
    let wd2 = options.working_distance_m * options.working_distance_m;
    let (inv_fx, inv_fy) = (1.0 / view.fx, 1.0 / view.fy);
    let mut rgb_out = vec![[0.0f32; 3]; view.buffer.len()];
    let mut labels = vec![0u16; view.buffer.len()];
    rgb_out
        .par_chunks_mut(view.width)
        .zip(labels.par_chunks_mut(view.width))
        .enumerate()
        .for_each(|(y, (rgb_row, label_row))| {
            let (x0, x1) = needed[y];
            let row = &view.buffer[y * view.width..(y + 1) * view.width];
            for x in x0..x1 {
                let s = &row[x];
                if s.material == NOTHING {
                    continue;
                }
                let (albedo, nn, class, wet) = if s.material == TISSUE {
                    let t = fetch_tissue(&scene.map, s.attr[0], s.attr[1]);
                    let n = r_vw * nalgebra::Vector3::new(t[3], t[4], t[5]);
                    let raised = t[6] > 0.0;
                    label_row[x] = if raised { RAISED_TISSUE_ID } else { BACKGROUND_TISSUE_ID };
                    ([t[0], t[1], t[2]], [n.x, n.y, n.z], usize::from(raised), t[7])
                } else {
                    label_row[x] = s.label;
                    let albedo = if s.material == SHAFT {
                        [0.05, 0.05, 0.055]
                    } else {
                        [0.55, 0.55, 0.58]
                    };
                    (albedo, s.attr, s.material as usize, 1.0)
                };
                let p = [
                    (x as f32 - view.cx) * inv_fx * s.z,
                    (y as f32 - view.cy) * inv_fy * s.z,
                    s.z,
                ];
                let l = [light_v[0] - p[0], light_v[1] - p[1], light_v[2] - p[2]];
                let dist2 = l[0] * l[0] + l[1] * l[1] + l[2] * l[2];
                let inv = dist2.sqrt().recip();
                let l = [l[0] * inv, l[1] * inv, l[2] * inv];
                // Normals are unit already (map normals, interpolated and rotated, to < 1%).
                let mut n = nn;
                // Surfaces face the camera (a normal pointing away is the back of a thin part).
                if n[0] * p[0] + n[1] * p[1] + n[2] * p[2] > 0.0 {
                    n = [-n[0], -n[1], -n[2]];
                }
                let diffuse = (n[0] * l[0] + n[1] * l[1] + n[2] * l[2]).max(0.0);
                let spot = spot_table[((1.0 + l[2]).clamp(0.0, 1.0) * SPOT_STEPS as f32) as i32 as usize];
                let irradiance = options.exposure * spot * (wd2 / dist2).min(4.0);
                let inv_v = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt().recip();
                let hv = [l[0] - p[0] * inv_v, l[1] - p[1] * inv_v, l[2] - p[2] * inv_v];
                let n_hv = n[0] * hv[0] + n[1] * hv[1] + n[2] * hv[2];
                let hv2 = hv[0] * hv[0] + hv[1] * hv[1] + hv[2] * hv[2];
                // nh^shininess is negligible below nh = 0.8 for the exponents used (>= 30); the
                // test needs no square root.
                let spec = if n_hv > 0.0 && n_hv * n_hv > SPEC_MIN_NH2 * hv2 {
                    let x = ((n_hv * n_hv / hv2 - SPEC_MIN_NH2) * spec_scale).min(SPEC_STEPS as f32);
                    let i = (x as i32 as usize).min(SPEC_STEPS - 1);
                    let table = &spec_tables[class];
                    let lobe = table[i] + (table[i + 1] - table[i]) * (x - i as f32);
                    wet * specular[class].0 * lobe * irradiance
                } else {
                    0.0
                };
                for c in 0..3 {
                    rgb_row[x][c] = albedo[c] * (options.ambient + diffuse * irradiance) + spec;
                }
            }
        });
    (rgb_out, labels)
}

const GAMMA_STEPS: usize = 4096;
const SPOT_STEPS: usize = 1024;
const SPEC_STEPS: usize = 1024;
/// Below nh = 0.8 the specular lobe is negligible (0.8^30 < 1e-3).
const SPEC_MIN_NH2: f32 = 0.64;

/// Display gamma 1/2.2 sampled on `GAMMA_STEPS` levels of linear light, in grey levels.
fn gamma_table() -> &'static [f32; GAMMA_STEPS + 1] {
    static TABLE: std::sync::OnceLock<[f32; GAMMA_STEPS + 1]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| std::array::from_fn(|i| (i as f32 / GAMMA_STEPS as f32).powf(1.0 / 2.2) * 255.0))
}

/// Where an output image's linear light comes from: the shaded (margin-extended) buffer of a
/// view, `wm` x `hm` pixels with the output at offset `margin`.
#[derive(Clone, Copy)]
struct Shaded<'a> {
    lin: &'a [[f32; 3]],
    wm: usize,
    hm: usize,
    margin: usize,
}

enum Source<'a> {
    /// The rectified view: the buffer's central crop.
    Crop(Shaded<'a>),
    /// A raw view: each pixel resampled at its rectified coordinates (`RawMaps`).
    Resample(Shaded<'a>, &'a [(f32, f32)]),
}

/// Linear light to 8-bit with a display gamma, plus sensor noise, a row at a time (the noise
/// is seeded per row, so it is the same on any number of threads).
fn to_u8(width: usize, height: usize, source: Source, noise_levels: f32, seed: u64) -> Vec<u8> {
    let gamma = gamma_table();
    let mut out = vec![0u8; width * height * 3];
    out.par_chunks_mut(3 * width)
        .enumerate()
        .for_each_init(Vec::new, |scratch, (y, dst)| {
            let src: &[[f32; 3]] = match source {
                Source::Crop(b) => {
                    let start = (y + b.margin) * b.wm + b.margin;
                    &b.lin[start..start + width]
                }
                Source::Resample(b, map) => {
                    let m = b.margin as f32;
                    scratch.clear();
                    scratch.extend(
                        map[y * width..(y + 1) * width]
                            .iter()
                            .map(|&(u, v)| bilinear(b.lin, b.wm, b.hm, u + m, v + m)),
                    );
                    scratch
                }
            };
            let mut noise = NoiseStream::new(seed ^ (y as u64).wrapping_mul(0x9E37_79B9));
            for (px, rgb) in dst.chunks_exact_mut(3).zip(src) {
                for c in 0..3 {
                    // Clamped first, so the conversions need no range fix-ups (NaN goes to 0).
                    let i = (rgb[c] * GAMMA_STEPS as f32).clamp(0.0, GAMMA_STEPS as f32) as i32 as usize;
                    let g = gamma[i.min(GAMMA_STEPS)] + noise.gaussian() * noise_levels + 0.5;
                    px[c] = g.clamp(0.0, 255.0) as u8;
                }
            }
        });
    out
}

fn bilinear(img: &[[f32; 3]], width: usize, height: usize, u: f32, v: f32) -> [f32; 3] {
    // Conversions go through i32: baseline x86-64 converts 64-bit integers in several steps.
    if !(u >= 0.0 && v >= 0.0 && u <= (width - 1) as i32 as f32 && v <= (height - 1) as i32 as f32) {
        return [0.0; 3];
    }
    let (x0, y0) = (u as i32, v as i32); // non-negative: truncation is floor
    let (fx, fy) = (u - x0 as f32, v - y0 as f32);
    let (x0, y0) = (x0 as usize, y0 as usize);
    let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
    let p = |x: usize, y: usize| img[y * width + x];
    let (a, b, c, d) = (p(x0, y0), p(x1, y0), p(x0, y1), p(x1, y1));
    let mut out = [0.0; 3];
    for k in 0..3 {
        let top = a[k] + (b[k] - a[k]) * fx;
        let bottom = c[k] + (d[k] - c[k]) * fx;
        out[k] = top + (bottom - top) * fy;
    }
    out
}

/// Per row of a margin-extended view, the columns `(from, to)` that any output samples: the
/// central `w` x `h` crop, plus (with `map`, rectified coordinates of each raw pixel) the
/// bilinear footprints of the raw view. The rest of the margin is never looked at, so it is
/// not shaded.
fn needed_columns(map: Option<&[(f32, f32)]>, w: usize, h: usize, margin: usize) -> ColumnRanges {
    let (wm, hm) = (w + 2 * margin, h + 2 * margin);
    let mut rows: Vec<(usize, usize)> = (0..hm)
        .map(|y| {
            if y >= margin && y < margin + h {
                (margin, margin + w)
            } else {
                (wm, 0)
            }
        })
        .collect();
    if let Some(map) = map {
        for &(u, v) in map {
            let (u, v) = (u + margin as f32, v + margin as f32);
            if u < 0.0 || v < 0.0 || u > (wm - 1) as f32 || v > (hm - 1) as f32 {
                continue;
            }
            let (x, y) = (u as usize, v as usize);
            for yy in y..(y + 2).min(hm) {
                let r = &mut rows[yy];
                *r = (r.0.min(x), r.1.max((x + 2).min(wm)));
            }
        }
    }
    rows.into_iter()
        .map(|(a, b)| if a < b { (a, b) } else { (0, 0) })
        .collect()
}

/// Per row, a range of columns `(from, to)`.
type ColumnRanges = Vec<(usize, usize)>;
/// The left and right views' `needed_columns` for one margin.
type NeededColumns = (usize, ColumnRanges, ColumnRanges);

/// Precomputed raw-to-rectified sampling maps of a rig (they depend on the rig only).
#[derive(Clone, Debug)]
pub struct RawMaps {
    pub left: Vec<(f32, f32)>,
    pub right: Vec<(f32, f32)>,
    /// `needed_columns` of both maps, kept for the margin they were first asked for (a pass
    /// over every raw pixel, the same every frame).
    needed: std::sync::OnceLock<NeededColumns>,
}

impl RawMaps {
    pub fn new(rig: &StereoRig) -> Self {
        Self {
            left: rig.raw_to_rectified_map(&rig.left),
            right: rig.raw_to_rectified_map(&rig.right),
            needed: std::sync::OnceLock::new(),
        }
    }

    /// `needed_columns` of the left and right maps for a `w` x `h` output with `margin`.
    fn needed_columns(&self, w: usize, h: usize, margin: usize) -> (ColumnRanges, ColumnRanges) {
        let compute = || {
            let (left, right) = rayon::join(
                || needed_columns(Some(&self.left), w, h, margin),
                || needed_columns(Some(&self.right), w, h, margin),
            );
            (margin, left, right)
        };
        match self.needed.get_or_init(compute) {
            (m, left, right) if *m == margin && left.len() == h + 2 * margin => (left.clone(), right.clone()),
            _ => {
                let (_, left, right) = compute();
                (left, right)
            }
        }
    }
}

/// Renders the stereo pair seen from the left rectified camera pose `g_wc`.
pub fn render(
    scene: &Scene,
    rig: &StereoRig,
    maps: Option<&RawMaps>,
    g_wc: &Pose,
    instruments: &[Instrument],
    options: &RenderOptions,
    frame_seed: u64,
) -> Frame {
    // The border only feeds the raw views; without them, render just the rectified image.
    let margin = if maps.is_some() {
        (options.margin_frac * rig.width as f32).round() as usize
    } else {
        0
    };
    let (w, h) = (rig.width, rig.height);
    let (wm, hm) = (w + 2 * margin, h + 2 * margin);
    let k = rig.rectified;
    let new_view = || View {
        width: wm,
        height: hm,
        fx: k.fx as f32,
        fy: k.fy as f32,
        cx: (k.cx + margin as f64) as f32,
        cy: (k.cy + margin as f64) as f32,
        buffer: vec![EMPTY; wm * hm],
    };
    let g_cw = g_wc.inverse();
    let g_rw = rig.g_c_right().inverse() * g_cw;
    // Columns each output row needs: the central crop, plus what the raw views resample.
    let (needed_left, needed_right) = match maps {
        Some(m) => m.needed_columns(w, h, margin),
        None => {
            let crop = needed_columns(None, w, h, 0);
            (crop.clone(), crop)
        }
    };
    let b = rig.baseline_m as f32;
    // Each view's buffer is made (and filled) on the thread that renders it.
    let (left_lin, right_lin) = rayon::join(
        || {
            let mut left = new_view();
            rasterise_tissue(scene, &g_cw, &mut left);
            raycast_instruments(instruments, &g_cw, &mut left);
            let lin = shade(
                &left,
                scene,
                &g_cw.rotation.cast::<f32>(),
                [0.5 * b, 0.0, 0.0],
                options,
                &needed_left,
            );
            (left, lin)
        },
        || {
            let mut right = new_view();
            rasterise_tissue(scene, &g_rw, &mut right);
            raycast_instruments(instruments, &g_rw, &mut right);
            let lin = shade(
                &right,
                scene,
                &g_rw.rotation.cast::<f32>(),
                [-0.5 * b, 0.0, 0.0],
                options,
                &needed_right,
            );
            (right, lin)
        },
    );
    let ((left, (left_lin, left_labels)), (right, (right_lin, _))) = (left_lin, right_lin);

    // Rectified outputs: the central crop; raw outputs: resampled through each raw camera.
    let image = |data: Vec<u8>| RgbImage::new(w, h, data).expect("one RGB pixel per output pixel");
    let s = frame_seed.wrapping_mul(0x2545_F491_4F6C_DD1D);
    let noise = options.noise_levels;
    let shaded = |lin| Shaded { lin, wm, hm, margin };
    let (left_shaded, right_shaded) = (shaded(&left_lin), shaded(&right_lin));
    let left_rect = image(to_u8(w, h, Source::Crop(left_shaded), noise, s ^ 1));
    let right_rect = image(to_u8(w, h, Source::Crop(right_shaded), noise, s ^ 2));
    let left_raw = maps.map(|m| image(to_u8(w, h, Source::Resample(left_shaded, &m.left), noise, s ^ 3)));
    let right_raw = maps.map(|m| image(to_u8(w, h, Source::Resample(right_shaded, &m.right), noise, s ^ 4)));

    // Ground truth in the left rectified view.
    let fxb = (k.fx * rig.baseline_m) as f32;
    let mut depth_m = vec![f32::INFINITY; w * h];
    let mut disparity_px = vec![f32::INFINITY; w * h];
    let mut labels = vec![0u16; w * h];
    depth_m
        .par_chunks_mut(w)
        .zip(disparity_px.par_chunks_mut(w))
        .zip(labels.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, ((depth_row, disparity_row), label_row))| {
            let src = (y + margin) * wm + margin;
            label_row.copy_from_slice(&left_labels[src..src + w]);
            for x in 0..w {
                let z = left.buffer[src + x].z;
                if !z.is_finite() {
                    continue;
                }
                depth_row[x] = z;
                let d = fxb / z;
                // Visible in the right view at x - d (both neighbouring pixels checked)?
                let xr = x as f32 - d;
                if xr < 0.0 || xr > (w - 1) as f32 {
                    continue;
                }
                let xa = xr as usize;
                let tol = 0.0015 + 0.01 * z;
                let visible = [xa, (xa + 1).min(w - 1)]
                    .iter()
                    .any(|&xi| (right.buffer[src + xi].z - z).abs() < tol);
                if visible {
                    disparity_row[x] = d;
                }
            }
        });
    let keypoints = instruments
        .iter()
        .enumerate()
        .map(|(n, inst)| {
            let mut set = Keypoints {
                instrument: inst.kind.category(),
                instance_id: FIRST_INSTRUMENT_ID + n as u16,
                names: KEYPOINT_NAMES,
                uv: Vec::new(),
                xyz_c: Vec::new(),
                visible: Vec::new(),
            };
            let parts_c: Vec<_> = inst.parts.iter().map(|part| part.transformed(&g_cw)).collect();
            for p_w in &inst.keypoints_w {
                let p = g_cw.transform_point(p_w);
                let (u, v) = rig.project_rectified(&p);
                let inside = p.z > 0.0 && u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64;
                // Visible when the first surface along the pixel's ray is a part that holds the
                // keypoint: nothing (tissue, another part) lies in front of it.
                let unoccluded = inside && {
                    let (ur, vr) = (u.round(), v.round());
                    let i = vr as usize * w + ur as usize;
                    let ray = Vector3::new((ur - k.cx) / k.fx, (vr - k.cy) / k.fy, 1.0);
                    let exact = Vector3::new(p.x / p.z, p.y / p.z, 1.0);
                    let first_hit = |dir: &Vector3<f64>| {
                        parts_c
                            .iter()
                            .filter(|part| part.contains(&p))
                            .filter_map(|part| part.intersect(dir))
                            .fold(f64::INFINITY, f64::min)
                    };
                    let mut t = first_hit(&ray);
                    if !t.is_finite() {
                        t = first_hit(&exact); // a part thinner than a pixel
                    }
                    labels[i] == set.instance_id && (depth_m[i] as f64 - t).abs() < 0.001
                };
                set.uv.push([u, v]);
                set.xyz_c.push([p.x, p.y, p.z]);
                set.visible.push(inside && unoccluded);
            }
            set
        })
        .collect();
    let boundary = boundary_in_view(scene, rig, &g_cw);
    Frame {
        left_raw,
        right_raw,
        left_rect,
        right_rect,
        depth_m,
        disparity_px,
        labels,
        keypoints,
        boundary,
    }
}

/// The boundary line sampled every 0.5 mm, kept where it projects inside the left image.
fn boundary_in_view(scene: &Scene, rig: &StereoRig, g_cw: &Pose) -> Boundary {
    let (x_min, y_min, x_max, y_max) = scene.map.bounds();
    // The boundary's parameter is its position along its direction: cover the map's corners.
    let reach = [x_min.abs(), x_max.abs()].iter().fold(0.0f64, |a, b| a.max(*b))
        + [y_min.abs(), y_max.abs()].iter().fold(0.0f64, |a, b| a.max(*b));
    let mut b = Boundary::default();
    let n = (2.0 * reach / 0.0005) as i64;
    for i in 0..=n {
        let along = -reach + i as f64 * 0.0005;
        let [x, y, z] = scene.shape.boundary_point(along);
        let inside_map = x > x_min && y > y_min && x < x_max && y < y_max;
        if !inside_map {
            continue;
        }
        let p = g_cw.transform_point(&Vector3::new(x, y, z));
        if p.z <= 0.0 {
            continue;
        }
        let (u, v) = rig.project_rectified(&p);
        if u >= 0.0 && v >= 0.0 && u <= (rig.width - 1) as f64 && v <= (rig.height - 1) as f64 {
            b.xyz_c.push([p.x, p.y, p.z]);
            b.uv.push([u, v]);
        }
    }
    b
}
