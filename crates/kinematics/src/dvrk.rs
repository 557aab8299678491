//! dVRK nominal models (cisst modified-DH tables of sawIntuitiveResearchKit, Classic arms).
//!
//! The base frame is the remote centre of motion (RCM); the PSM shaft points along -z.

// dVRK's tables hold 1.5708, not pi/2: keep their numbers so FK matches dVRK's to 1e-5.
#![allow(clippy::approx_constant)]

use std::f64::consts::FRAC_PI_2;

use geometry::{Pose, Vector3};
use nalgebra::Matrix3;

use crate::dh::{DhChain, DhJoint};
use crate::joint::JointKind::{Prismatic, Revolute};

/// dVRK stores the +-pi/2 joint offsets rounded to 1.5708 (not snapped to pi/2).
const OFFSET_90: f64 = 1.5708;

/// Instruments mounted on a PSM (they change the wrist length and wrist limits).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PsmTool {
    /// Large Needle Driver 400006.
    Lnd,
    /// Permanent cautery hook 400183.
    Hook,
    /// Fenestrated bipolar forceps 400205.
    Fbf,
}

impl PsmTool {
    pub fn parse(name: &str) -> Option<PsmTool> {
        match name {
            "lnd" | "LND" => Some(PsmTool::Lnd),
            "hook" | "pch" | "PCH" => Some(PsmTool::Hook),
            "fbf" | "FBF" => Some(PsmTool::Fbf),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            PsmTool::Lnd => "lnd",
            PsmTool::Hook => "hook",
            PsmTool::Fbf => "fbf",
        }
    }
}

/// ECM endoscope tips.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EcmScope {
    Straight,
    /// 30 degrees looking up: post-multiplied by RotX(-30 deg).
    Up30,
    /// 30 degrees looking down: post-multiplied by RotX(+30 deg).
    Down30,
}

/// Working point of the permanent cautery hook in dVRK's tip frame (metres): the jaw-tip
/// translation the seed paper's authors used. dVRK's own tip frame sits on the wrist-yaw axis.
pub const HOOK_WORKING_POINT_M: [f64; 3] = [0.002, -0.0035, 0.015];

/// The hook's bend in dVRK's tip frame (metres): the hook runs from here to
/// [`HOOK_WORKING_POINT_M`], 4.5 mm.
pub const HOOK_BEND_M: [f64; 3] = [0.0, 0.0, 0.013];

/// Radius of the hook's wire from [`HOOK_BEND_M`] to [`HOOK_WORKING_POINT_M`] (metres): the
/// working point is the wire's axis, so a camera sees the hook's surface up to this much nearer.
pub const HOOK_TIP_RADIUS_M: f64 = 0.0006;

/// Radius of the hook's wire from the tip frame's origin to [`HOOK_BEND_M`] (metres).
pub const HOOK_STEM_RADIUS_M: f64 = 0.0008;

fn joint(
    name: &'static str,
    kind: crate::JointKind,
    alpha: f64,
    a: f64,
    d: f64,
    offset: f64,
    (q_min, q_max): (f64, f64),
) -> DhJoint {
    DhJoint {
        name,
        kind,
        alpha,
        a,
        theta: 0.0,
        d,
        offset,
        q_min,
        q_max,
    }
}

/// The nominal PSM (Classic) with the given instrument; tip frame as dVRK reports it.
pub fn psm_nominal(tool: PsmTool) -> DhChain {
    let (wrist_a, roll, pitch, yaw) = match tool {
        PsmTool::Lnd => (0.0091, 4.53786, 1.39626, 1.39626),
        PsmTool::Hook => (0.0093, 4.53786, 1.39626, 1.4835),
        PsmTool::Fbf => (0.0107, 4.4506, 1.2217, 1.5708),
    };
    DhChain {
        joints: vec![
            joint("yaw", Revolute, FRAC_PI_2, 0.0, 0.0, OFFSET_90, (-1.588, 1.588)),
            joint(
                "pitch",
                Revolute,
                -FRAC_PI_2,
                0.0,
                0.0,
                -OFFSET_90,
                (-0.925025, 0.925025),
            ),
            joint("insertion", Prismatic, FRAC_PI_2, 0.0, 0.0, -0.4318, (0.0, 0.24)),
            joint("roll", Revolute, 0.0, 0.0, 0.4162, 0.0, (-roll, roll)),
            joint(
                "wrist_pitch",
                Revolute,
                -FRAC_PI_2,
                0.0,
                0.0,
                -OFFSET_90,
                (-pitch, pitch),
            ),
            joint("wrist_yaw", Revolute, -FRAC_PI_2, wrist_a, 0.0, -OFFSET_90, (-yaw, yaw)),
        ],
        tool: Pose::from_rotation(Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, 1.0, -1.0, 0.0, 0.0)),
    }
}

/// The nominal ECM (Classic) with the given scope; tip frame as dVRK reports it.
pub fn ecm_nominal(scope: EcmScope) -> DhChain {
    let base_tip = Matrix3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let tilt = match scope {
        EcmScope::Straight => 0.0,
        EcmScope::Up30 => -30f64.to_radians(),
        EcmScope::Down30 => 30f64.to_radians(),
    };
    let rot_x = geometry::so3_exp(&(Vector3::x() * tilt));
    DhChain {
        joints: vec![
            joint("yaw", Revolute, FRAC_PI_2, 0.0, 0.0, OFFSET_90, (-1.5708, 1.5708)),
            joint("pitch", Revolute, -FRAC_PI_2, 0.0, 0.0, -OFFSET_90, (-0.76794, 1.1344)),
            joint("insertion", Prismatic, FRAC_PI_2, 0.0, 0.0, -0.3822, (0.0, 0.255)),
            joint("roll", Revolute, 0.0, 0.0, 0.3829, 0.0, (-1.552, 1.552)),
        ],
        tool: Pose::from_rotation(base_tip * rot_x),
    }
}

/// The seed paper's calibration sweep ranges (Table "joint limit settings"), per joint.
pub fn calibration_sweep_ranges(arm: crate::ArmKind) -> Vec<(f64, f64)> {
    let d = f64::to_radians;
    match arm {
        crate::ArmKind::Psm => vec![
            (d(-90.0), d(90.0)),
            (d(-45.0), d(45.0)),
            (0.0, 0.24),
            (d(-60.0), d(60.0)),
            (d(-30.0), d(50.0)),
            (d(-80.0), d(80.0)),
        ],
        crate::ArmKind::Ecm => vec![
            (d(-70.0), d(70.0)),
            (d(-45.0), d(40.0)),
            (0.03, 0.23),
            (d(-85.0), d(85.0)),
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_pose(g: &Pose, p: [f64; 3], r: [[f64; 3]; 3], tol: f64) {
        for i in 0..3 {
            assert!(
                (g.translation[i] - p[i]).abs() < tol,
                "position {:?} vs {p:?}",
                g.translation
            );
            for j in 0..3 {
                assert!(
                    (g.rotation[(i, j)] - r[i][j]).abs() < tol,
                    "rotation {:?} vs {r:?}",
                    g.rotation
                );
            }
        }
    }

    #[test]
    fn psm_lnd_matches_the_dvrk_check_values() {
        let chain = psm_nominal(PsmTool::Lnd);
        assert_pose(
            &chain.fk(&[0.0, 0.0, 0.12, 0.0, 0.0, 0.0]),
            [0.0, 0.0, -0.1135],
            [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]],
            1e-5,
        );
        assert_pose(
            &chain.fk(&[0.2, -0.3, 0.15, 0.4, 0.3, -0.2]),
            [0.026278, 0.039921, -0.134903],
            [
                [0.369036, 0.923905, -0.101052],
                [0.927955, -0.360180, 0.095760],
                [0.052077, -0.129110, -0.990262],
            ],
            1e-5,
        );
    }

    #[test]
    fn psm_home_matches_the_reference_product_of_exponentials() {
        // reference/dvrk.md: axes at q = 0 and the home tip pose.
        let poe = psm_nominal(PsmTool::Lnd).to_poe();
        let expected = [
            (Vector3::new(0.0, -1.0, 0.0), Vector3::zeros()),
            (Vector3::new(-1.0, 0.0, 0.0), Vector3::zeros()),
            (Vector3::zeros(), Vector3::zeros()),
            (Vector3::new(0.0, 0.0, -1.0), Vector3::new(0.0, 0.0, 0.0156)),
            (Vector3::new(-1.0, 0.0, 0.0), Vector3::new(0.0, 0.0, 0.0156)),
            (Vector3::new(0.0, -1.0, 0.0), Vector3::new(0.0, 0.0, 0.0065)),
        ];
        for (i, (w, p)) in expected.iter().enumerate() {
            let xi = &poe.twists[i];
            if i == 2 {
                assert!((xi.v - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-5);
                continue;
            }
            assert!((xi.w - w).norm() < 1e-5, "joint {} axis {:?}", i + 1, xi.w);
            // the axis passes through p: w x (p - point) = 0
            assert!(xi.w.cross(&(xi.axis_point() - p)).norm() < 1e-5, "joint {} line", i + 1);
        }
        assert_pose(
            &poe.g_0,
            [0.0, 0.0, 0.0065],
            [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]],
            1e-5,
        );
    }

    #[test]
    fn tool_variants_change_wrist_length_and_limits() {
        let lnd = psm_nominal(PsmTool::Lnd).fk(&[0.0, 0.0, 0.12, 0.0, 0.0, 0.0]);
        let hook = psm_nominal(PsmTool::Hook).fk(&[0.0, 0.0, 0.12, 0.0, 0.0, 0.0]);
        let fbf = psm_nominal(PsmTool::Fbf).fk(&[0.0, 0.0, 0.12, 0.0, 0.0, 0.0]);
        assert!((lnd.translation.z - (-0.1135)).abs() < 1e-5);
        assert!((hook.translation.z - (-0.1137)).abs() < 1e-5);
        assert!((fbf.translation.z - (-0.1151)).abs() < 1e-5);
        assert!((psm_nominal(PsmTool::Hook).limits().upper[5] - 1.4835).abs() < 1e-12);
        assert!((psm_nominal(PsmTool::Fbf).limits().upper[3] - 4.4506).abs() < 1e-12);
    }

    #[test]
    fn ecm_scopes() {
        let straight = ecm_nominal(EcmScope::Straight).fk(&[0.0, 0.0, 0.1, 0.0]);
        // insertion along -z of the base: D = -0.3822 + 0.1 + 0.3829
        assert!((straight.translation - Vector3::new(0.0, 0.0, -0.1007)).norm() < 1e-5);
        let up = ecm_nominal(EcmScope::Up30).fk(&[0.0, 0.0, 0.1, 0.0]);
        let down = ecm_nominal(EcmScope::Down30).fk(&[0.0, 0.0, 0.1, 0.0]);
        let angle = |a: &Pose, b: &Pose| geometry::rotation_angle_between(&a.rotation, &b.rotation);
        assert!((angle(&straight, &up) - 30f64.to_radians()).abs() < 1e-9);
        assert!((angle(&up, &down) - 60f64.to_radians()).abs() < 1e-9);
        assert!((up.translation - straight.translation).norm() < 1e-12);
    }
}
