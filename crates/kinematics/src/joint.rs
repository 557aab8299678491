//! Joint kinds and joint limits.

use crate::KinematicsError;

/// Revolute (R, radians) or prismatic (P, metres).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JointKind {
    Revolute,
    Prismatic,
}

impl JointKind {
    pub fn letter(self) -> char {
        match self {
            JointKind::Revolute => 'R',
            JointKind::Prismatic => 'P',
        }
    }
}

/// Parses a joint pattern such as `"RRPRRR"`.
pub fn parse_joint_pattern(pattern: &str) -> Result<Vec<JointKind>, KinematicsError> {
    pattern
        .chars()
        .enumerate()
        .map(|(i, c)| match c {
            'R' => Ok(JointKind::Revolute),
            'P' => Ok(JointKind::Prismatic),
            other => Err(KinematicsError::BadModel {
                field: "joints".into(),
                message: format!("character {i} is '{other}', expected 'R' or 'P'"),
            }),
        })
        .collect()
}

/// Writes a joint pattern such as `"RRPRRR"`.
pub fn joint_pattern(kinds: &[JointKind]) -> String {
    kinds.iter().map(|k| k.letter()).collect()
}

/// Lower and upper bounds of each joint reading, in the units dVRK reports (rad or m).
#[derive(Clone, Debug, PartialEq)]
pub struct JointLimits {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
}

impl JointLimits {
    pub fn new(lower: Vec<f64>, upper: Vec<f64>) -> Self {
        debug_assert_eq!(lower.len(), upper.len());
        Self { lower, upper }
    }

    pub fn len(&self) -> usize {
        self.lower.len()
    }

    pub fn is_empty(&self) -> bool {
        self.lower.is_empty()
    }

    /// True when every joint lies within its bounds (inclusive, with `tol` slack).
    pub fn contains(&self, q: &[f64], tol: f64) -> bool {
        q.iter()
            .zip(self.lower.iter().zip(&self.upper))
            .all(|(x, (lo, hi))| *x >= lo - tol && *x <= hi + tol)
    }

    /// Clamps every joint into its bounds.
    pub fn clamp(&self, q: &mut [f64]) {
        for (x, (lo, hi)) in q.iter_mut().zip(self.lower.iter().zip(&self.upper)) {
            *x = x.clamp(*lo, *hi);
        }
    }
}
