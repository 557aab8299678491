//! Procedural tissue scenes: two tissues on a smooth curved surface, the second raised above
//! the first with a ridge along a curved boundary line, with per-seed shapes and colours.
//!
//! The scene lives in the world frame W (z up, towards the endoscope). The surface is a height
//! field `z = h(x, y)` sampled once into a [`TissueMap`] (height, normal, albedo, tissue label
//! per grid point) that the renderer rasterises; cautery marks darken the map in place.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::noise::{fbm, ridges};

/// Which specimen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum SceneKind {
    /// Gallbladder lying on liver (pig specimens).
    Liver,
    /// Skin over muscle (chicken specimens).
    Chicken,
}

impl SceneKind {
    pub fn parse(name: &str) -> Option<SceneKind> {
        match name {
            "liver" => Some(SceneKind::Liver),
            "chicken" => Some(SceneKind::Chicken),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            SceneKind::Liver => "liver",
            SceneKind::Chicken => "chicken",
        }
    }

    /// COCO categories of (background tissue, raised tissue).
    pub fn categories(self) -> [&'static str; 2] {
        match self {
            SceneKind::Liver => ["pig_liver", "pig_gallbladder"],
            SceneKind::Chicken => ["chicken_meat", "chicken_skin"],
        }
    }
}

/// How a tissue looks.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Material {
    pub category: &'static str,
    /// Linear RGB albedo in `[0, 1]`.
    pub base_rgb: [f32; 3],
    /// Amplitude of the colour noise.
    pub mottling: f32,
    /// Colour of vessels or fibres, and how strongly they show.
    pub vessel_rgb: [f32; 3],
    pub vessel_strength: f32,
    /// Anisotropy of the vessel pattern (1: vessels; > 1: parallel fibres).
    pub fibre_stretch: f32,
    /// Specular strength of the wet surface and its shininess exponent.
    pub specular: f32,
    pub shininess: f32,
}

fn jitter_rgb(rng: &mut ChaCha8Rng, rgb: [f32; 3], amount: f32) -> [f32; 3] {
    let s = 1.0 + rng.random_range(-amount..amount);
    rgb.map(|c| (c * s * (1.0 + rng.random_range(-amount..amount) * 0.5)).clamp(0.02, 0.98))
}

/// The geometry parameters of the surface.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Shape {
    /// Curvature of the base surface (1/m): `z = -0.5 (cx x^2 + cy y^2)`.
    pub curvature: [f64; 2],
    /// Gentle undulations: (amplitude m, wave numbers kx, ky rad/m, phase).
    pub waves: Vec<[f64; 4]>,
    /// Direction of the boundary line in the x-y plane (rad).
    pub boundary_angle: f64,
    /// Offset of the boundary from the origin across its direction (m).
    pub boundary_offset: f64,
    /// Meanders of the boundary: (amplitude m, wave number rad/m, phase).
    pub boundary_waves: Vec<[f64; 3]>,
    /// Height of the raised tissue far from the boundary (m).
    pub step_height: f64,
    /// Extra height of the ridge along the boundary (m).
    pub ridge_height: f64,
    /// Width over which the raised tissue rises (m).
    pub edge_width: f64,
    /// Dome of the raised tissue: extra height at large distance from the boundary (m).
    pub dome_height: f64,
}

impl Shape {
    fn boundary_frame(&self, x: f64, y: f64) -> (f64, f64) {
        let (s, c) = self.boundary_angle.sin_cos();
        (x * c + y * s, -x * s + y * c)
    }

    /// Position across the boundary of the boundary line at `along`, and its slope.
    fn boundary_at(&self, along: f64) -> (f64, f64) {
        let mut b = self.boundary_offset;
        let mut db = 0.0;
        for [a, k, ph] in &self.boundary_waves {
            b += a * (k * along + ph).sin();
            db += a * k * (k * along + ph).cos();
        }
        (b, db)
    }

    /// Signed distance (approximately) to the boundary, positive on the raised tissue.
    pub fn signed_distance(&self, x: f64, y: f64) -> f64 {
        let (u, v) = self.boundary_frame(x, y);
        let (b, db) = self.boundary_at(u);
        (v - b) / (1.0 + db * db).sqrt()
    }

    /// Height of the surface at `(x, y)`, metres.
    pub fn height(&self, x: f64, y: f64) -> f64 {
        self.height_and_signed_distance(x, y).0
    }

    /// Distance of the point `(x, y, z)` to the surface (negative below it), metres: the
    /// height above it scaled by the surface's normal there (near enough for points within
    /// a few millimetres of it).
    pub fn distance_to_surface(&self, x: f64, y: f64, z: f64) -> f64 {
        let e = 1e-4;
        let dx = (self.height(x + e, y) - self.height(x - e, y)) / (2.0 * e);
        let dy = (self.height(x, y + e) - self.height(x, y - e)) / (2.0 * e);
        (z - self.height(x, y)) / (1.0 + dx * dx + dy * dy).sqrt()
    }

    /// Height and signed distance to the boundary at `(x, y)`, evaluated together.
    pub fn height_and_signed_distance(&self, x: f64, y: f64) -> (f64, f64) {
        let mut z = -0.5 * (self.curvature[0] * x * x + self.curvature[1] * y * y);
        for [a, kx, ky, ph] in &self.waves {
            z += a * (kx * x + ky * y + ph).sin();
        }
        let sd = self.signed_distance(x, y);
        let t = (sd / self.edge_width).clamp(-1.0, 1.0);
        let rise = 0.5 + 0.75 * t - 0.25 * t * t * t; // smoothstep on [-w, w]
        let ridge = (-(sd / (0.6 * self.edge_width)).powi(2)).exp();
        let dome = if sd > 0.0 {
            self.dome_height * (1.0 - (-sd / 0.02).exp())
        } else {
            0.0
        };
        (z + self.step_height * rise + self.ridge_height * ridge + dome, sd)
    }

    /// A point of the boundary line (on the surface) at parameter `along` (m).
    pub fn boundary_point(&self, along: f64) -> [f64; 3] {
        let (b, _) = self.boundary_at(along);
        let (s, c) = self.boundary_angle.sin_cos();
        let (x, y) = (along * c - b * s, along * s + b * c);
        [x, y, self.height(x, y)]
    }
}

/// The sampled surface: what the renderer draws.
#[derive(Clone, Debug)]
pub struct TissueMap {
    pub x0: f64,
    pub y0: f64,
    pub step_m: f64,
    pub nx: usize,
    pub ny: usize,
    /// Heights, metres (apart: the rasteriser reads only these).
    pub height: Vec<f32>,
    /// Everything shading reads, together in one cache line per point.
    pub surface: Vec<SurfacePoint>,
    /// The rasteriser's mesh cell size per block of the map, derived from `height` (see
    /// `render::mesh_block_cells`); recompute it when changing `height`.
    pub mesh_cells: Vec<u8>,
}

/// What a tissue map point looks like (`repr(C)`: eight packed `f32`s in `to_array` order).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C)]
pub struct SurfacePoint {
    pub albedo: [f32; 3],
    /// Unit normal in the tissue (world) frame.
    pub normal: [f32; 3],
    /// Signed distance to the boundary line, metres: positive on the raised tissue.
    pub signed_distance: f32,
    /// How wet (specular) the surface is, 0 (dry, charred) to about 1.5 (a film of fluid).
    pub wetness: f32,
}

impl SurfacePoint {
    /// Albedo, normal, signed distance and wetness in one array, for interpolating all at once.
    #[inline]
    pub fn to_array(&self) -> [f32; 8] {
        let ([r, g, b], [x, y, z]) = (self.albedo, self.normal);
        [r, g, b, x, y, z, self.signed_distance, self.wetness]
    }
}

impl TissueMap {
    pub fn index(&self, i: usize, j: usize) -> usize {
        j * self.nx + i
    }

    /// The sampled area: `(x_min, y_min, x_max, y_max)`, metres.
    pub fn bounds(&self) -> (f64, f64, f64, f64) {
        (
            self.x0,
            self.y0,
            self.x0 + (self.nx - 1) as f64 * self.step_m,
            self.y0 + (self.ny - 1) as f64 * self.step_m,
        )
    }

    pub fn position(&self, i: usize, j: usize) -> [f64; 3] {
        let k = self.index(i, j);
        [
            self.x0 + i as f64 * self.step_m,
            self.y0 + j as f64 * self.step_m,
            self.height[k] as f64,
        ]
    }
}

/// A generated scene.
#[derive(Clone, Debug)]
pub struct Scene {
    pub kind: SceneKind,
    pub seed: u64,
    pub shape: Shape,
    /// Background tissue and raised tissue.
    pub materials: [Material; 2],
    pub map: TissueMap,
    texture_seed: u64,
}

/// Options of [`Scene::generate`].
#[derive(Clone, Debug, PartialEq)]
pub struct SceneOptions {
    /// Centre of the sampled area, metres (world x, y).
    pub centre_m: [f64; 2],
    /// Half extent of the sampled area around the centre, metres.
    pub half_extent_m: [f64; 2],
    /// Grid spacing, metres.
    pub step_m: f64,
}

impl Default for SceneOptions {
    fn default() -> Self {
        Self {
            centre_m: [0.0, 0.0],
            half_extent_m: [0.09, 0.075],
            step_m: 0.0003,
        }
    }
}

fn materials(kind: SceneKind, rng: &mut ChaCha8Rng) -> [Material; 2] {
    match kind {
        SceneKind::Liver => {
            let liver = Material {
                category: "pig_liver",
                base_rgb: jitter_rgb(rng, [0.42, 0.11, 0.08], 0.2),
                mottling: 0.25,
                vessel_rgb: [0.25, 0.04, 0.04],
                vessel_strength: 0.35,
                fibre_stretch: 1.0,
                specular: 0.35,
                shininess: 60.0,
            };
            // Typical dark green, but atypical yellow and white ones too (the paper's failures).
            let pick: f32 = rng.random();
            let base = if pick < 0.55 {
                [0.12, 0.26, 0.10]
            } else if pick < 0.8 {
                [0.62, 0.55, 0.20]
            } else {
                [0.78, 0.76, 0.66]
            };
            let gallbladder = Material {
                category: "pig_gallbladder",
                base_rgb: jitter_rgb(rng, base, 0.15),
                mottling: 0.15,
                vessel_rgb: [0.45, 0.10, 0.12],
                vessel_strength: 0.3,
                fibre_stretch: 1.0,
                specular: 0.6,
                shininess: 90.0,
            };
            [liver, gallbladder]
        }
        SceneKind::Chicken => {
            let meat = Material {
                category: "chicken_meat",
                base_rgb: jitter_rgb(rng, [0.80, 0.42, 0.38], 0.15),
                mottling: 0.15,
                vessel_rgb: [0.62, 0.25, 0.25],
                vessel_strength: 0.35,
                fibre_stretch: 6.0,
                specular: 0.3,
                shininess: 40.0,
            };
            let skin = Material {
                category: "chicken_skin",
                base_rgb: jitter_rgb(rng, [0.90, 0.80, 0.62], 0.1),
                mottling: 0.2,
                vessel_rgb: [0.70, 0.55, 0.45],
                vessel_strength: 0.25,
                fibre_stretch: 1.0,
                specular: 0.45,
                shininess: 50.0,
            };
            [meat, skin]
        }
    }
}

fn shape(kind: SceneKind, rng: &mut ChaCha8Rng) -> Shape {
    let waves = (0..3)
        .map(|_| {
            let k = rng.random_range(20.0..60.0);
            let dir: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            [
                rng.random_range(0.0003..0.0012),
                k * dir.cos(),
                k * dir.sin(),
                rng.random_range(0.0..6.3),
            ]
        })
        .collect();
    let boundary_waves = (0..2)
        .map(|i| {
            [
                rng.random_range(0.002..0.006) / (i as f64 + 1.0),
                rng.random_range(25.0..60.0) * (i as f64 + 1.0),
                rng.random_range(0.0..6.3),
            ]
        })
        .collect();
    let (step, ridge, edge, dome) = match kind {
        SceneKind::Liver => (
            rng.random_range(0.003..0.006),
            rng.random_range(0.001..0.002),
            rng.random_range(0.002..0.004),
            rng.random_range(0.002..0.006),
        ),
        SceneKind::Chicken => (
            rng.random_range(0.0015..0.003),
            rng.random_range(0.0008..0.0015),
            rng.random_range(0.0015..0.003),
            rng.random_range(0.0..0.002),
        ),
    };
    Shape {
        curvature: [rng.random_range(2.0..8.0), rng.random_range(2.0..8.0)],
        waves,
        boundary_angle: rng.random_range(-0.6..0.6) + if rng.random() { 0.0 } else { std::f64::consts::FRAC_PI_2 },
        boundary_offset: rng.random_range(-0.008..0.008),
        boundary_waves,
        step_height: step,
        ridge_height: ridge,
        edge_width: edge,
        dome_height: dome,
    }
}

impl Scene {
    /// A scene drawn from `seed`.
    pub fn generate(kind: SceneKind, seed: u64, options: &SceneOptions) -> Scene {
        let mut scene = Self::describe(kind, seed);
        scene.sample(options);
        scene
    }

    /// The scene's shape and materials with a tiny placeholder map: enough to plan a view
    /// before sampling the map where the view needs it ([`Scene::sample`]).
    pub fn describe(kind: SceneKind, seed: u64) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0071_550E);
        let materials = materials(kind, &mut rng);
        let shape = shape(kind, &mut rng);
        let texture_seed: u64 = rng.random();
        let placeholder = SceneOptions {
            centre_m: [0.0, 0.0],
            half_extent_m: [0.001, 0.001],
            step_m: 0.001,
        };
        let map = sample_map(&shape, &materials, &placeholder, texture_seed);
        Scene {
            kind,
            seed,
            shape,
            materials,
            map,
            texture_seed,
        }
    }

    /// Samples the tissue map over `options` (the texture is a function of position, so any
    /// area shows the same tissue). Cautery marks made before are lost.
    pub fn sample(&mut self, options: &SceneOptions) {
        self.map = sample_map(&self.shape, &self.materials, options, self.texture_seed);
    }

    /// Darkens the tissue within `radius_m` of a point (cautery): albedo towards a charred
    /// brown, strongest at the centre.
    pub fn cauterise(&mut self, x: f64, y: f64, radius_m: f64) {
        let m = &mut self.map;
        let r_cells = (radius_m / m.step_m).ceil() as i64 + 1;
        let ci = ((x - m.x0) / m.step_m).round() as i64;
        let cj = ((y - m.y0) / m.step_m).round() as i64;
        for j in (cj - r_cells).max(0)..=(cj + r_cells).min(m.ny as i64 - 1) {
            for i in (ci - r_cells).max(0)..=(ci + r_cells).min(m.nx as i64 - 1) {
                let [px, py, _] = m.position(i as usize, j as usize);
                let d = ((px - x).powi(2) + (py - y).powi(2)).sqrt();
                if d <= radius_m {
                    let k = m.index(i as usize, j as usize);
                    let w = (1.0 - d / radius_m) as f32 * 0.6 + 0.35;
                    let charred = [0.04, 0.03, 0.025];
                    let point = &mut m.surface[k];
                    for c in 0..3 {
                        point.albedo[c] = point.albedo[c] * (1.0 - w) + charred[c] * w;
                    }
                    point.wetness *= 1.0 - w; // charred tissue is dry and matte
                }
            }
        }
    }
}

fn sample_map(shape: &Shape, materials: &[Material; 2], options: &SceneOptions, seed: u64) -> TissueMap {
    use rayon::prelude::*;
    let step = options.step_m;
    let nx = (2.0 * options.half_extent_m[0] / step).ceil() as usize + 1;
    let ny = (2.0 * options.half_extent_m[1] / step).ceil() as usize + 1;
    let (x0, y0) = (
        options.centre_m[0] - options.half_extent_m[0],
        options.centre_m[1] - options.half_extent_m[1],
    );
    // Pass 1: the geometry (height and signed distance), one evaluation per point.
    let geometry: Vec<(f64, f64)> = (0..ny)
        .into_par_iter()
        .flat_map_iter(|j| {
            (0..nx).map(move |i| {
                let (x, y) = (x0 + i as f64 * step, y0 + j as f64 * step);
                shape.height_and_signed_distance(x, y)
            })
        })
        .collect();
    // Pass 2: normals from the grid's central differences, texture.
    let mut map = TissueMap {
        x0,
        y0,
        step_m: step,
        nx,
        ny,
        height: geometry.iter().map(|g| g.0 as f32).collect(),
        surface: vec![SurfacePoint::default(); nx * ny],
        mesh_cells: Vec::new(),
    };
    map.mesh_cells = crate::render::mesh_block_cells(nx, ny, &map.height);
    let z = |i: usize, j: usize| geometry[j * nx + i].0;
    map.surface.par_chunks_mut(nx).enumerate().for_each(|(j, points)| {
        let (ja, jb) = (j.saturating_sub(1), (j + 1).min(ny - 1));
        for i in 0..nx {
            let (ia, ib) = (i.saturating_sub(1), (i + 1).min(nx - 1));
            let dzdx = (z(ib, j) - z(ia, j)) / ((ib - ia).max(1) as f64 * step);
            let dzdy = (z(i, jb) - z(i, ja)) / ((jb - ja).max(1) as f64 * step);
            let n = nalgebra::Vector3::new(-dzdx, -dzdy, 1.0).normalize();
            let (x, y) = (x0 + i as f64 * step, y0 + j as f64 * step);
            let sd = geometry[j * nx + i].1;
            let tissue = usize::from(sd > 0.0);
            let (xs, ys) = (x as f32 * 1000.0, y as f32 * 1000.0);
            points[i] = SurfacePoint {
                albedo: albedo_at(&materials[tissue], x, y, seed.wrapping_add(tissue as u64 * 101)),
                normal: [n.x as f32, n.y as f32, n.z as f32],
                signed_distance: sd as f32,
                wetness: 0.3 + 1.2 * fbm(xs * 0.05, ys * 0.05, 3, seed ^ 0x3E7),
            };
        }
    });
    map
}

/// Procedural albedo: base colour, low-frequency mottling, vessels or fibres.
fn albedo_at(m: &Material, x: f64, y: f64, seed: u64) -> [f32; 3] {
    let (xs, ys) = (x as f32 * 1000.0, y as f32 * 1000.0); // millimetres
    let mottle = fbm(xs * 0.12, ys * 0.12, 4, seed) - 0.5;
    let fine = fbm(xs * 0.9, ys * 0.9, 2, seed ^ 0xF1E) - 0.5;
    let vessel = ridges(xs * 0.08 * m.fibre_stretch, ys * 0.08, 6, seed ^ 0xBEEF) * m.vessel_strength;
    let mut rgb = [0.0f32; 3];
    for c in 0..3 {
        let base = m.base_rgb[c] * (1.0 + m.mottling * 2.0 * mottle + 0.25 * fine);
        rgb[c] = (base * (1.0 - vessel) + m.vessel_rgb[c] * vessel).clamp(0.0, 1.0);
    }
    rgb
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raised_tissue_is_higher_and_labels_follow_the_boundary() {
        let scene = Scene::generate(SceneKind::Liver, 3, &SceneOptions::default());
        let s = &scene.shape;
        // Walk across the boundary line: the raised side is higher.
        let [bx, by, bz] = s.boundary_point(0.0);
        let (sin, cos) = s.boundary_angle.sin_cos();
        let across = (-sin, cos);
        let far = 3.0 * s.edge_width;
        let z_in = s.height(bx + across.0 * far, by + across.1 * far);
        let z_out = s.height(bx - across.0 * far, by - across.1 * far);
        assert!(z_in > z_out + 0.5 * s.step_height, "{z_in} {z_out}");
        assert!(s.signed_distance(bx, by).abs() < 1e-6);
        assert!((bz - s.height(bx, by)).abs() < 1e-12);
        let sd: Vec<f32> = scene.map.surface.iter().map(|p| p.signed_distance).collect();
        assert!(sd.iter().any(|d| *d < 0.0) && sd.iter().any(|d| *d > 0.0));
    }

    #[test]
    fn scenes_are_deterministic_and_vary_with_seed() {
        let opts = SceneOptions {
            centre_m: [0.0, 0.0],
            half_extent_m: [0.02, 0.02],
            step_m: 0.0005,
        };
        let a = Scene::generate(SceneKind::Chicken, 8, &opts);
        let b = Scene::generate(SceneKind::Chicken, 8, &opts);
        let c = Scene::generate(SceneKind::Chicken, 9, &opts);
        assert_eq!(a.map.surface, b.map.surface);
        assert_eq!(a.map.height, b.map.height);
        assert_ne!(a.map.surface, c.map.surface);
    }
}
