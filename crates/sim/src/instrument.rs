//! Instruments as the endoscope sees them: shaft, wrist and end effector as capsules, placed
//! from an arm's TRUE kinematics, with the five keypoints of the seed paper.
//!
//! Keypoints (paper's names): for the permanent cautery hook (PCH) `TipLeft` is the hook tip
//! (its working point) and `TipRight` the hook start (the bend); for the forceps (LND, FBF)
//! they are the two jaw tips. `TipCenter` is the centre screw on the wrist-yaw axis, `Edge` the
//! end of the shaft (wrist-pitch axis) and `Head` a point on the shaft 10 mm behind its end,
//! marked by a metal collar (the paper's "top screw").

use geometry::{Pose, Vector3};
use kinematics::PoeModel;
use serde::Serialize;

/// Radius of the collar at `Head` (the shaft's is 4.2 mm).
pub const HEAD_COLLAR_RADIUS_M: f64 = 0.0045;
/// Half the length of the collar's axis segment.
pub const HEAD_COLLAR_HALF_LENGTH_M: f64 = 0.0006;

/// Keypoint names in dataset order.
pub const KEYPOINT_NAMES: [&str; 5] = ["TipLeft", "TipRight", "TipCenter", "Edge", "Head"];
/// Keypoint skeleton (1-based, as COCO): tips to centre, centre to edge, edge to head.
pub const KEYPOINT_SKELETON: [[u32; 2]; 4] = [[1, 3], [2, 3], [3, 4], [4, 5]];

/// Which instrument.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum InstrumentKind {
    /// Permanent cautery hook.
    Pch,
    /// Large needle driver.
    Lnd,
    /// Fenestrated bipolar forceps.
    Fbf,
}

impl InstrumentKind {
    pub fn parse(name: &str) -> Option<InstrumentKind> {
        match name {
            "pch" | "PCH" | "hook" => Some(InstrumentKind::Pch),
            "lnd" | "LND" => Some(InstrumentKind::Lnd),
            "fbf" | "FBF" => Some(InstrumentKind::Fbf),
            _ => None,
        }
    }

    /// COCO category name.
    pub fn category(self) -> &'static str {
        match self {
            InstrumentKind::Pch => "PCH",
            InstrumentKind::Lnd => "LND",
            InstrumentKind::Fbf => "FBF",
        }
    }

    pub fn tool(self) -> kinematics::PsmTool {
        match self {
            InstrumentKind::Pch => kinematics::PsmTool::Hook,
            InstrumentKind::Lnd => kinematics::PsmTool::Lnd,
            InstrumentKind::Fbf => kinematics::PsmTool::Fbf,
        }
    }
}

/// Surface look of an instrument part.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PartMaterial {
    /// The black composite shaft.
    Shaft,
    /// Polished steel wrist and end effector.
    Metal,
}

/// A capsule: all points within `radius_m` of the segment `a`-`b`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Capsule {
    pub a: Vector3<f64>,
    pub b: Vector3<f64>,
    pub radius_m: f64,
    pub material: PartMaterial,
}

impl Capsule {
    pub fn transformed(&self, g: &Pose) -> Capsule {
        Capsule {
            a: g.transform_point(&self.a),
            b: g.transform_point(&self.b),
            ..*self
        }
    }

    /// Ray parameter of the first hit of the ray `t * dir` from the origin, if any.
    pub fn intersect(&self, dir: &Vector3<f64>) -> Option<f64> {
        self.rays_from_origin().intersect(dir)
    }

    /// The ray-independent terms of `intersect`, for casting many rays from the origin.
    pub fn rays_from_origin(&self) -> CapsuleRays {
        let ba = self.b - self.a;
        let oa = -self.a;
        let baba = ba.dot(&ba);
        let baoa = ba.dot(&oa);
        let oaoa = oa.dot(&oa);
        let r2 = self.radius_m * self.radius_m;
        CapsuleRays {
            ba,
            oa,
            baba,
            baoa,
            c: baba * oaoa - baoa * baoa - r2 * baba,
            caps: [self.a, self.b].map(|centre| (-centre, centre.dot(&centre) - r2)),
        }
    }

    /// True when `p` lies inside the capsule (or on its surface).
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        let ba = self.b - self.a;
        let t = ((p - self.a).dot(&ba) / ba.norm_squared()).clamp(0.0, 1.0);
        (p - (self.a + ba * t)).norm() <= self.radius_m + 1e-9
    }

    /// Outward normal at a point on the surface.
    pub fn normal_at(&self, p: &Vector3<f64>) -> Vector3<f64> {
        let ba = self.b - self.a;
        let t = ((p - self.a).dot(&ba) / ba.norm_squared()).clamp(0.0, 1.0);
        (p - (self.a + ba * t)).normalize()
    }
}

/// A capsule prepared for ray casts from the origin (`Capsule::rays_from_origin`).
#[derive(Clone, Copy, Debug)]
pub struct CapsuleRays {
    ba: Vector3<f64>,
    oa: Vector3<f64>,
    baba: f64,
    baoa: f64,
    /// The constant term of the cylinder's quadratic.
    c: f64,
    /// Per end cap (sphere): minus its centre, and |centre|^2 - r^2.
    caps: [(Vector3<f64>, f64); 2],
}

impl CapsuleRays {
    /// Ray parameter of the first hit of the ray `t * dir` from the origin, if any.
    pub fn intersect(&self, dir: &Vector3<f64>) -> Option<f64> {
        // Closest approach between the ray and the segment, then solve on the cylinder or caps.
        let (baba, baoa) = (self.baba, self.baoa);
        let bard = self.ba.dot(dir);
        let rdoa = dir.dot(&self.oa);
        let dd = dir.dot(dir);
        let a = baba * dd - bard * bard;
        let b = baba * rdoa - baoa * bard;
        let h = b * b - self.c * a;
        if a > 1e-30 {
            if h < 0.0 {
                // The ray misses the infinite cylinder, so it misses the caps inside it too.
                return None;
            }
            let t = (-b - h.sqrt()) / a;
            let y = baoa + t * bard;
            if y > 0.0 && y < baba && t > 0.0 {
                return Some(t);
            }
        }
        // Caps: spheres at a and b.
        let mut best: Option<f64> = None;
        for (oc, cq) in &self.caps {
            let bq = oc.dot(dir);
            let hq = bq * bq - dd * cq;
            if hq >= 0.0 {
                let t = (-bq - hq.sqrt()) / dd;
                if t > 0.0 && best.is_none_or(|b| t < b) {
                    best = Some(t);
                }
            }
        }
        best
    }
}

/// One jaw from the clevis `root` to its tip `end` (`across`: unit vector across the jaw).
/// The needle driver's jaws are short and stout; the fenestrated forceps' are slender and
/// open in the middle (two rails joined at the tip), as the real instruments are, so that a
/// camera can tell them apart.
fn jaw(kind: InstrumentKind, root: Vector3<f64>, end: Vector3<f64>, across: Vector3<f64>) -> Vec<Capsule> {
    let metal = |a, b, radius_m| Capsule {
        a,
        b,
        radius_m,
        material: PartMaterial::Metal,
    };
    if kind != InstrumentKind::Fbf {
        return vec![metal(root, end, 0.0015)];
    }
    let along = (end - root).normalize();
    let start = root + along * 0.0015;
    let (rail, half_gap) = (0.00045, 0.0009);
    vec![
        metal(root, start, 0.0009),
        metal(start + across * half_gap, end + across * half_gap, rail),
        metal(start - across * half_gap, end - across * half_gap, rail),
        metal(end + across * half_gap, end - across * half_gap, rail),
        metal(start + across * half_gap, start - across * half_gap, rail),
    ]
}

/// An instrument in the world: its parts and keypoints.
#[derive(Clone, Debug, PartialEq)]
pub struct Instrument {
    pub kind: InstrumentKind,
    pub parts: Vec<Capsule>,
    /// Keypoints in the world frame, in [`KEYPOINT_NAMES`] order.
    pub keypoints_w: [Vector3<f64>; 5],
}

impl Instrument {
    /// Builds the instrument from its shaft (a point far back along it, and its end) and the
    /// dVRK tip frame `g_wt` (origin on the wrist-yaw axis, z along the jaws), all in W.
    pub fn new(
        kind: InstrumentKind,
        shaft_back_w: Vector3<f64>,
        shaft_end_w: Vector3<f64>,
        g_wt: &Pose,
        jaw_rad: f64,
    ) -> Self {
        let mut parts = vec![
            Capsule {
                a: shaft_back_w,
                b: shaft_end_w,
                radius_m: 0.0042,
                material: PartMaterial::Shaft,
            },
            Capsule {
                a: shaft_end_w,
                b: g_wt.translation,
                radius_m: 0.0028,
                material: PartMaterial::Metal,
            },
        ];
        let local = |x: f64, y: f64, z: f64| g_wt.transform_point(&Vector3::new(x, y, z));
        let (tip_left, tip_right) = match kind {
            InstrumentKind::Pch => {
                let [wx, wy, wz] = kinematics::HOOK_WORKING_POINT_M;
                let [bx, by, bz] = kinematics::HOOK_BEND_M;
                let bend = local(bx, by, bz);
                let tip = local(wx, wy, wz);
                parts.push(Capsule {
                    a: g_wt.translation,
                    b: bend,
                    radius_m: kinematics::HOOK_STEM_RADIUS_M,
                    material: PartMaterial::Metal,
                });
                parts.push(Capsule {
                    a: bend,
                    b: tip,
                    radius_m: kinematics::HOOK_TIP_RADIUS_M,
                    material: PartMaterial::Metal,
                });
                (tip, bend)
            }
            InstrumentKind::Lnd | InstrumentKind::Fbf => {
                let length = if kind == InstrumentKind::Lnd { 0.0095 } else { 0.0105 };
                let half = 0.5 * jaw_rad.max(0.0);
                let jaw1 = local(0.0, length * half.sin(), length * half.cos());
                let jaw2 = local(0.0, -length * half.sin(), length * half.cos());
                // The jaws open in the tip frame's y-z plane; x runs across them.
                let across = local(1.0, 0.0, 0.0) - g_wt.translation;
                for end in [jaw1, jaw2] {
                    parts.extend(jaw(kind, g_wt.translation, end, across));
                }
                (jaw1, jaw2)
            }
        };
        let axis = (shaft_end_w - shaft_back_w).normalize();
        let head = shaft_end_w - axis * 0.010;
        // A metal collar around the shaft at `Head` stands for the paper's "top screw", seen
        // from every roll angle: a point on a plain shaft could not be placed in an image to
        // better than a fifth of the instrument's size. Just wider than the shaft, it shows as
        // a bright band about 4 mm long centred on `Head`.
        parts.push(Capsule {
            a: head - axis * HEAD_COLLAR_HALF_LENGTH_M,
            b: head + axis * HEAD_COLLAR_HALF_LENGTH_M,
            radius_m: HEAD_COLLAR_RADIUS_M,
            material: PartMaterial::Metal,
        });
        Instrument {
            kind,
            parts,
            keypoints_w: [tip_left, tip_right, g_wt.translation, shaft_end_w, head],
        }
    }

    /// Places the instrument from a PSM's TRUE model and joint readings, with the arm's base
    /// at `g_wb` in the world (ground truth: the renderer draws what really is there).
    pub fn from_arm(kind: InstrumentKind, true_model: &PoeModel, q: &[f64], g_wb: &Pose, jaw_rad: f64) -> Option<Self> {
        let rcm = true_model.rcm_point()?;
        let shaft_end = true_model.shaft_end_point(q)?;
        let g_bt = true_model.clone().with_tip_offset(Pose::identity()).fk(q);
        let axis = (shaft_end - rcm).normalize();
        // Draw the shaft from well behind the RCM so it leaves the image.
        let back = rcm - axis * 0.15;
        Some(Self::new(
            kind,
            g_wb.transform_point(&back),
            g_wb.transform_point(&shaft_end),
            &(g_wb * &g_bt),
            jaw_rad,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capsule_intersection_hits_the_near_side() {
        let c = Capsule {
            a: Vector3::new(-0.01, 0.0, 0.1),
            b: Vector3::new(0.01, 0.0, 0.1),
            radius_m: 0.002,
            material: PartMaterial::Metal,
        };
        let t = c.intersect(&Vector3::new(0.0, 0.0, 1.0)).unwrap();
        assert!((t - 0.098).abs() < 1e-12);
        // through a cap
        let t = c.intersect(&Vector3::new(0.011 / 0.1, 0.0, 1.0)).unwrap();
        assert!(t > 0.097 && t < 0.1);
        assert!(c.intersect(&Vector3::new(0.0, 0.05, 1.0)).is_none());
        let n = c.normal_at(&Vector3::new(0.0, 0.0, 0.098));
        assert!((n - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
    }

    #[test]
    fn hook_keypoints_sit_on_the_hook() {
        let model = kinematics::psm_nominal(kinematics::PsmTool::Hook).to_poe();
        let q = [0.1, -0.2, 0.12, 0.3, 0.2, -0.1];
        let inst = Instrument::from_arm(InstrumentKind::Pch, &model, &q, &Pose::identity(), 0.0).unwrap();
        let [wx, wy, wz] = kinematics::HOOK_WORKING_POINT_M;
        let working = model
            .clone()
            .with_tip_offset(Pose::from_translation(Vector3::new(wx, wy, wz)))
            .fk(&q)
            .translation;
        assert!((inst.keypoints_w[0] - working).norm() < 1e-12);
        // Edge is 9.3 mm (the hook's wrist length) from the centre screw.
        assert!(((inst.keypoints_w[3] - inst.keypoints_w[2]).norm() - 0.0093).abs() < 1e-9);
    }
}
