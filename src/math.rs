//! Small fixed-size linear algebra: 3-vectors and 3x3 matrices in `f64`.
//!
//! Everything here is plain IEEE arithmetic plus the pure-Rust `libm`
//! functions, so the same inputs give bit-identical results on x86_64,
//! aarch64 and armv7 (the simulator relies on that). No allocation, no_std.
//! [`nalgebra`]'s types, the Rust robotics convention, convert both ways
//! (`From`), so a pose leaves this crate in the types a robot stack uses.

use core::ops::{Add, Mul, Neg, Sub};

/// 1.5 · 2⁵²: adding it to |x| < 2⁵¹ leaves `x` rounded to the nearest
/// integer (ties to even) in the low mantissa bits.
const ROUNDING_MAGIC: f64 = 6_755_399_441_055_744.0;

/// `x` rounded to the nearest integer, ties to even, for |x| < 2⁵¹. Pure
/// IEEE addition and bit moves: no library call and no saturating-cast
/// checks, the same result on every target.
pub fn round_i64(x: f64) -> i64 {
    ((x + ROUNDING_MAGIC).to_bits() as i64).wrapping_sub(ROUNDING_MAGIC.to_bits() as i64)
}

/// `floor(x)` as an integer, for |x| < 2⁵¹ (see [`round_i64`]).
pub fn floor_i64(x: f64) -> i64 {
    let r = round_i64(x);
    r - ((r as f64) > x) as i64
}

/// `x` clamped to `0..=max` (`max` < 2³¹) and rounded to the nearest
/// integer, ties to even; NaN gives 0. The hot-path replacement for
/// `round().clamp()`.
pub fn round_clamped(x: f64, max: f64) -> u32 {
    let y = if x > 0.0 { x } else { 0.0 };
    let y = if y < max { y } else { max };
    round_i64(y) as u32
}

/// A 3-vector.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Vec3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Vec3 {
    pub const ZERO: Vec3 = Vec3::new(0.0, 0.0, 0.0);

    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Vec3 { x, y, z }
    }

    pub const fn from_array(a: [f64; 3]) -> Self {
        Vec3::new(a[0], a[1], a[2])
    }

    pub const fn to_array(self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }

    pub fn dot(self, o: Vec3) -> f64 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }

    pub fn cross(self, o: Vec3) -> Vec3 {
        Vec3::new(
            self.y * o.z - self.z * o.y,
            self.z * o.x - self.x * o.z,
            self.x * o.y - self.y * o.x,
        )
    }

    pub fn norm(self) -> f64 {
        libm::sqrt(self.dot(self))
    }

    /// The unit vector along `self`; the zero vector stays zero.
    pub fn normalized(self) -> Vec3 {
        let n = self.norm();
        if n > 0.0 {
            self * (1.0 / n)
        } else {
            self
        }
    }

    /// Component-wise product.
    pub fn mul_elem(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x * o.x, self.y * o.y, self.z * o.z)
    }

    pub fn min_elem(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x.min(o.x), self.y.min(o.y), self.z.min(o.z))
    }

    pub fn max_elem(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x.max(o.x), self.y.max(o.y), self.z.max(o.z))
    }
}

impl Add for Vec3 {
    type Output = Vec3;
    fn add(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}

impl Sub for Vec3 {
    type Output = Vec3;
    fn sub(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}

impl Mul<f64> for Vec3 {
    type Output = Vec3;
    fn mul(self, s: f64) -> Vec3 {
        Vec3::new(self.x * s, self.y * s, self.z * s)
    }
}

impl Neg for Vec3 {
    type Output = Vec3;
    fn neg(self) -> Vec3 {
        Vec3::new(-self.x, -self.y, -self.z)
    }
}

/// A 3x3 matrix, row-major: `m[row][col]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mat3 {
    pub m: [[f64; 3]; 3],
}

impl Default for Mat3 {
    fn default() -> Self {
        Mat3::IDENTITY
    }
}

impl Mat3 {
    pub const IDENTITY: Mat3 = Mat3 {
        m: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    };

    pub const fn from_rows(m: [[f64; 3]; 3]) -> Self {
        Mat3 { m }
    }

    /// The matrix whose columns are `x`, `y`, `z`.
    pub fn from_cols(x: Vec3, y: Vec3, z: Vec3) -> Self {
        Mat3::from_rows([[x.x, y.x, z.x], [x.y, y.y, z.y], [x.z, y.z, z.z]])
    }

    pub fn row(&self, i: usize) -> Vec3 {
        Vec3::from_array(self.m[i])
    }

    pub fn col(&self, j: usize) -> Vec3 {
        Vec3::new(self.m[0][j], self.m[1][j], self.m[2][j])
    }

    pub fn transpose(&self) -> Mat3 {
        Mat3::from_cols(self.row(0), self.row(1), self.row(2))
    }

    /// Rotation by `angle` radians about +x (right-handed).
    pub fn rot_x(angle: f64) -> Mat3 {
        let (s, c) = (libm::sin(angle), libm::cos(angle));
        Mat3::from_rows([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    }

    /// Rotation by `angle` radians about +y (right-handed).
    pub fn rot_y(angle: f64) -> Mat3 {
        let (s, c) = (libm::sin(angle), libm::cos(angle));
        Mat3::from_rows([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    }

    /// Rotation by `angle` radians about +z (right-handed).
    pub fn rot_z(angle: f64) -> Mat3 {
        let (s, c) = (libm::sin(angle), libm::cos(angle));
        Mat3::from_rows([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    }

    /// The angle in radians of the rotation taking `self` to `other`
    /// (both rotations): `acos((trace(selfᵀ·other) − 1) / 2)`.
    pub fn angle_to(&self, other: &Mat3) -> f64 {
        let d = self.transpose() * *other;
        let cos = (d.m[0][0] + d.m[1][1] + d.m[2][2] - 1.0) / 2.0;
        libm::acos(cos.clamp(-1.0, 1.0))
    }

    pub fn det(&self) -> f64 {
        self.row(0).dot(self.row(1).cross(self.row(2)))
    }

    /// Largest absolute entry of `RᵀR − I`: zero for an exact rotation.
    pub fn orthonormality_error(&self) -> f64 {
        let p = self.transpose() * *self;
        let mut worst: f64 = 0.0;
        for (i, row) in p.m.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let target = if i == j { 1.0 } else { 0.0 };
                worst = worst.max((v - target).abs());
            }
        }
        worst
    }
}

impl Mul for Mat3 {
    type Output = Mat3;
    fn mul(self, o: Mat3) -> Mat3 {
        let mut m = [[0.0; 3]; 3];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = self.row(i).dot(o.col(j));
            }
        }
        Mat3 { m }
    }
}

impl Mul<Vec3> for Mat3 {
    type Output = Vec3;
    fn mul(self, v: Vec3) -> Vec3 {
        Vec3::new(self.row(0).dot(v), self.row(1).dot(v), self.row(2).dot(v))
    }
}

impl From<Vec3> for nalgebra::Vector3<f64> {
    fn from(v: Vec3) -> Self {
        nalgebra::Vector3::new(v.x, v.y, v.z)
    }
}

impl From<nalgebra::Vector3<f64>> for Vec3 {
    fn from(v: nalgebra::Vector3<f64>) -> Self {
        Vec3::new(v.x, v.y, v.z)
    }
}

impl From<Mat3> for nalgebra::Matrix3<f64> {
    fn from(r: Mat3) -> Self {
        let m = r.m;
        nalgebra::Matrix3::new(
            m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
        )
    }
}

impl From<nalgebra::Matrix3<f64>> for Mat3 {
    fn from(m: nalgebra::Matrix3<f64>) -> Self {
        Mat3::from_rows(core::array::from_fn(|i| {
            core::array::from_fn(|j| m[(i, j)])
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integer_rounding_helpers() {
        for (x, f) in [
            (2.5, 2),
            (-2.5, -3),
            (-3.0, -3),
            (0.0, 0),
            (-0.1, -1),
            (7.9, 7),
        ] {
            assert_eq!(floor_i64(x), f, "floor {x}");
        }
        for (x, r) in [
            (2.5, 2),
            (3.5, 4),
            (-2.5, -2),
            (-2.6, -3),
            (1e12 + 0.4, 1_000_000_000_000),
        ] {
            assert_eq!(round_i64(x), r, "round {x}");
        }
        assert_eq!(round_clamped(2.5, 255.0), 2);
        assert_eq!(round_clamped(2.51, 255.0), 3);
        assert_eq!(round_clamped(-7.0, 255.0), 0);
        assert_eq!(round_clamped(300.0, 255.0), 255);
        assert_eq!(round_clamped(f64::NAN, 255.0), 0);
        assert_eq!(round_clamped(70000.0, 65535.0), 65535);
    }

    #[test]
    fn rotations_are_right_handed() {
        let q = core::f64::consts::FRAC_PI_2;
        let r = Mat3::rot_z(q) * Vec3::new(1.0, 0.0, 0.0);
        assert!((r - Vec3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
        let r = Mat3::rot_x(q) * Vec3::new(0.0, 1.0, 0.0);
        assert!((r - Vec3::new(0.0, 0.0, 1.0)).norm() < 1e-12);
        let r = Mat3::rot_y(q) * Vec3::new(0.0, 0.0, 1.0);
        assert!((r - Vec3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn product_of_rotations_is_orthonormal() {
        let r = Mat3::rot_x(0.3) * Mat3::rot_y(-1.1) * Mat3::rot_z(2.0);
        assert!(r.orthonormality_error() < 1e-12);
        assert!((r.det() - 1.0).abs() < 1e-12);
        let turned = r * Mat3::rot_z(0.25);
        assert!((r.angle_to(&turned) - 0.25).abs() < 1e-9);
        assert!(r.angle_to(&r) < 1e-6);
        let skew = Mat3::from_rows([[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        assert!(skew.orthonormality_error() > 0.05);
    }

    #[test]
    fn from_cols_and_transpose_agree() {
        let a = Vec3::new(1.0, 2.0, 3.0);
        let b = Vec3::new(4.0, 5.0, 6.0);
        let c = Vec3::new(7.0, 8.0, 9.0);
        let m = Mat3::from_cols(a, b, c);
        assert_eq!(m.col(1), b);
        assert_eq!(m.transpose().row(2), c);
    }
}
