//! Post-processing: the network's raw outputs for one object
//! ([`Estimate`]) made into an [`ObjectPose`], or the reason it is not one.
//!
//! The exported graph already turns its 6D rotation into a matrix and adds
//! the points' centroid to its translation (docs/MODEL.md), so what is left
//! is checking: every value finite, the matrix a rotation (orthonormal to
//! 1e-3, determinant +1). The size head is unconstrained: an extent under
//! 1 mm, which no box has, is raised to 1 mm (as training/predict.py does).

use crate::estimator::Estimate;
use crate::math::{Mat3, Vec3};
use crate::pose::{Category, Pose};

/// Smallest box extent a pose carries, metres.
pub const MIN_EXTENT_M: f64 = 1e-3;

/// Largest `RᵀR − I` entry of a matrix taken as a rotation.
pub const ROTATION_TOLERANCE: f64 = 1e-3;

/// One object's pose in one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjectPose {
    pub pose: Pose,
    /// The segmenter's confidence in the object, 0 to 1.
    pub score: f32,
    /// Rotation about the object's y axis is undetermined
    /// ([`Category::is_symmetric`]).
    pub symmetric: bool,
    /// The object's value in the frame's instance mask.
    pub instance: u8,
    /// The frame's sequence number and capture time.
    pub frame_sequence: u64,
    pub timestamp_us: u64,
}

/// Why an estimate gave no pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Rejection {
    /// A rotation entry is NaN or infinite.
    NonFiniteRotation,
    /// A translation or size entry is NaN or infinite.
    NonFiniteTranslationOrSize,
    /// Finite, but not a rotation matrix.
    NotARotation,
}

impl Rejection {
    pub const ALL: [Rejection; 3] = [
        Rejection::NonFiniteRotation,
        Rejection::NonFiniteTranslationOrSize,
        Rejection::NotARotation,
    ];

    pub fn describe(self) -> &'static str {
        match self {
            Rejection::NonFiniteRotation => "rotation not finite",
            Rejection::NonFiniteTranslationOrSize => "translation or size not finite",
            Rejection::NotARotation => "rotation matrix not orthonormal",
        }
    }
}

/// The pose of `estimate` for an object of `category`.
pub fn to_pose(estimate: &Estimate, category: Category) -> Result<Pose, Rejection> {
    let r = estimate.rotation;
    if r.iter().flatten().any(|v| !v.is_finite()) {
        return Err(Rejection::NonFiniteRotation);
    }
    let (t, s) = (estimate.translation, estimate.size);
    if t.iter().chain(&s).any(|v| !v.is_finite()) {
        return Err(Rejection::NonFiniteTranslationOrSize);
    }
    let rotation = Mat3::from_rows(r.map(|row| row.map(f64::from)));
    if rotation.orthonormality_error() > ROTATION_TOLERANCE || rotation.det() <= 0.0 {
        return Err(Rejection::NotARotation);
    }
    let v = |a: [f32; 3]| Vec3::new(a[0] as f64, a[1] as f64, a[2] as f64);
    let size = v(s);
    Ok(Pose {
        category,
        rotation,
        translation: v(t),
        size: Vec3::new(
            size.x.max(MIN_EXTENT_M),
            size.y.max(MIN_EXTENT_M),
            size.z.max(MIN_EXTENT_M),
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn estimate(rotation: Mat3) -> Estimate {
        Estimate {
            rotation: rotation.m.map(|row| row.map(|v| v as f32)),
            translation: [0.1, -0.05, 0.8],
            size: [0.08, 0.15, 0.0],
        }
    }

    #[test]
    fn a_rotation_becomes_a_pose_with_sizes_of_at_least_a_millimetre() {
        let r = Mat3::rot_y(0.4) * Mat3::rot_x(-1.1);
        let pose = to_pose(&estimate(r), Category::Mug).expect("a rotation");
        let worst = (0..9)
            .map(|k| (pose.rotation.m[k / 3][k % 3] - r.m[k / 3][k % 3]).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-7, "{worst}");
        assert_eq!(pose.category, Category::Mug);
        assert!((pose.translation.z - 0.8).abs() < 1e-7);
        assert!((pose.size.y - 0.15).abs() < 1e-7);
        assert_eq!(pose.size.z, MIN_EXTENT_M);
    }

    #[test]
    fn non_finite_and_non_rotations_are_rejected_with_their_reason() {
        let mut e = estimate(Mat3::rot_z(0.3));
        e.rotation[1][2] = f32::NAN;
        assert_eq!(
            to_pose(&e, Category::Can),
            Err(Rejection::NonFiniteRotation)
        );
        let mut e = estimate(Mat3::rot_z(0.3));
        e.translation[0] = f32::INFINITY;
        assert_eq!(
            to_pose(&e, Category::Can),
            Err(Rejection::NonFiniteTranslationOrSize)
        );
        let mut e = estimate(Mat3::rot_z(0.3));
        e.rotation[0] = [2.0, 0.0, 0.0];
        assert_eq!(to_pose(&e, Category::Can), Err(Rejection::NotARotation));
        // A reflection is orthonormal but not a rotation.
        let mut e = estimate(Mat3::rot_z(0.0));
        e.rotation[2][2] = -1.0;
        assert_eq!(to_pose(&e, Category::Can), Err(Rejection::NotARotation));
    }
}
