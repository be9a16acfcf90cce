//! Poses on the wire: `Pose::to_message` and `Pose::from_message` around
//! the protocol's quantisation, within the bounds docs/PROTOCOL.md states.

use istnet_edge::math::{Mat3, Vec3};
use istnet_edge::pose::{Category, Pose};

#[test]
fn poses_survive_quantisation_within_the_stated_bounds() {
    let mut seed = 1u64;
    let mut next = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    for _ in 0..2000 {
        let r =
            Mat3::rot_y(next() * 6.3) * Mat3::rot_x(next() * 6.3 - 3.1) * Mat3::rot_z(next() * 6.3);
        let pose = Pose {
            category: Category::Laptop,
            rotation: r,
            translation: Vec3::new(next() - 0.5, next() - 0.5, 0.3 + next() * 3.0),
            size: Vec3::new(
                0.05 + next() * 0.4,
                0.05 + next() * 0.4,
                0.05 + next() * 0.4,
            ),
        };
        let msg = pose.to_message(3, 0.5, 0);
        let back = Pose::from_message(&msg).expect("valid category");
        assert_eq!(back.category, Category::Laptop);
        // Rotation: angle of R_back^T R below 0.01 degrees.
        let angle = back.rotation.angle_to(&r).to_degrees();
        assert!(angle < 0.01, "{angle}");
        assert!((back.translation - pose.translation).norm() <= 0.5e-6 * 3f64.sqrt() + 1e-12);
        assert!((back.size - pose.size).norm() <= 0.5e-4 * 3f64.sqrt() + 1e-12);
        assert!((msg.confidence() - 0.5).abs() <= 1.0 / 65535.0);
    }
}

#[test]
fn half_turns_send_the_quaternion_whose_first_nonzero_is_positive() {
    // 180° about (0, −1, 1)/√2: w = 0 and ±(0, 0, −½√2, ½√2) are the same
    // rotation; the wire carries (0, 0, +23170, −23170).
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let axis = Vec3::new(0.0, -h, h);
    // R = 2·a·aᵀ − I for a half turn about the unit axis a.
    let a = axis.to_array();
    let r = Mat3::from_rows(core::array::from_fn(|i| {
        core::array::from_fn(|j| 2.0 * a[i] * a[j] - if i == j { 1.0 } else { 0.0 })
    }));
    let pose = Pose {
        category: Category::Camera,
        rotation: r,
        translation: Vec3::new(0.0, 0.0, 1.0),
        size: Vec3::new(0.1, 0.1, 0.1),
    };
    let m = pose.to_message(1, 1.0, 0);
    assert_eq!(m.quaternion, [0, 0, 23170, -23170]);
}
