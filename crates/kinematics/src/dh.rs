//! Modified Denavit-Hartenberg chains (Craig convention, as cisst/dVRK use them).

use geometry::{Pose, Twist};
use nalgebra::{Matrix3, Vector3};

use crate::joint::{JointKind, JointLimits};
use crate::poe::PoeModel;

/// One modified-DH joint: `T = RotX(alpha) * TransX(a) * RotZ(theta) * TransZ(d)` with
/// `theta = theta + offset + q` (revolute) or `d = d + offset + q` (prismatic).
#[derive(Clone, Debug, PartialEq)]
pub struct DhJoint {
    pub name: &'static str,
    pub kind: JointKind,
    pub alpha: f64,
    pub a: f64,
    pub theta: f64,
    pub d: f64,
    pub offset: f64,
    pub q_min: f64,
    pub q_max: f64,
}

impl DhJoint {
    /// The joint's transform from the previous frame for reading `q`.
    pub fn transform(&self, q: f64) -> Pose {
        let (theta, d) = match self.kind {
            JointKind::Revolute => (self.theta + self.offset + q, self.d),
            JointKind::Prismatic => (self.theta, self.d + self.offset + q),
        };
        let (sa, ca) = self.alpha.sin_cos();
        let (st, ct) = theta.sin_cos();
        // RotX(alpha) TransX(a) RotZ(theta) TransZ(d), multiplied out.
        let rotation = Matrix3::new(ct, -st, 0.0, st * ca, ct * ca, -sa, st * sa, ct * sa, ca);
        let translation = Vector3::new(self.a, -sa * d, ca * d);
        Pose::new(rotation, translation)
    }
}

/// A serial chain of modified-DH joints followed by a fixed tool transform.
#[derive(Clone, Debug, PartialEq)]
pub struct DhChain {
    pub joints: Vec<DhJoint>,
    /// Fixed transform appended after the last joint (dVRK's tool-tip offset).
    pub tool: Pose,
}

impl DhChain {
    /// Forward kinematics: tip pose in the base frame (the RCM for dVRK arms).
    pub fn fk(&self, q: &[f64]) -> Pose {
        let mut g = Pose::identity();
        for (joint, &qi) in self.joints.iter().zip(q) {
            g = g * joint.transform(qi);
        }
        g * self.tool
    }

    pub fn kinds(&self) -> Vec<JointKind> {
        self.joints.iter().map(|j| j.kind).collect()
    }

    pub fn limits(&self) -> JointLimits {
        JointLimits::new(
            self.joints.iter().map(|j| j.q_min).collect(),
            self.joints.iter().map(|j| j.q_max).collect(),
        )
    }

    /// The same kinematics as a space-frame Product of Exponentials with `alpha = 1`,
    /// `beta = 0`: each joint's screw is read off its frame at `q = 0` (modified DH moves
    /// joint i about, or along, the z axis of frame i), and `g_0` is the tip pose at `q = 0`.
    pub fn to_poe(&self) -> PoeModel {
        let mut g = Pose::identity();
        let mut twists = Vec::with_capacity(self.joints.len());
        for joint in &self.joints {
            g = g * joint.transform(0.0);
            let z = g.rotation.column(2).into_owned();
            twists.push(match joint.kind {
                JointKind::Revolute => Twist::revolute(z, g.translation),
                JointKind::Prismatic => Twist::prismatic(z),
            });
        }
        let n = self.joints.len();
        PoeModel::new(
            self.kinds(),
            twists,
            vec![1.0; n],
            vec![0.0; n],
            g * self.tool,
            Pose::identity(),
            self.limits(),
        )
    }
}
