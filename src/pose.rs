//! Object poses and the six NOCS categories with their symmetry rules.
//!
//! A [`Pose`] maps the object's canonical ("NOCS", world) frame into the
//! camera frame: `p_cam = R · p_canonical + t`, with the canonical frame y up,
//! centred on the tight box, mugs with their handle on +x. `size` holds the
//! three extents of that tight box in metres. Camera frames follow OpenCV:
//! x right, y down, z forward. no_std, no allocation.
//!
//! A pose goes on the serial line as an [`istnet_protocol::PoseMessage`]
//! ([`Pose::to_message`], [`Pose::from_message`]), and into a robot stack
//! as a [`nalgebra::Isometry3`] and the box's size ([`Pose::isometry`],
//! [`Pose::from_isometry`]).

use istnet_protocol::{Placement, PoseMessage};

use crate::math::{Mat3, Vec3};

/// One of the six NOCS categories, 0-indexed in the order of ISTNET.md.
/// Serialised as its lower-case name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(
    feature = "std",
    derive(serde::Serialize, serde::Deserialize),
    serde(rename_all = "lowercase")
)]
pub enum Category {
    Bottle = 0,
    Bowl = 1,
    Camera = 2,
    Can = 3,
    Laptop = 4,
    Mug = 5,
}

impl Category {
    /// All six, in index order.
    pub const ALL: [Category; 6] = [
        Category::Bottle,
        Category::Bowl,
        Category::Camera,
        Category::Can,
        Category::Laptop,
        Category::Mug,
    ];

    /// 0-based index (the network's category input).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The class id NOCS data files use: 1-based, 0 is background/distractor.
    pub const fn nocs_class_id(self) -> u8 {
        self as u8 + 1
    }

    pub fn from_index(i: usize) -> Option<Category> {
        Category::ALL.get(i).copied()
    }

    pub fn from_nocs_class_id(id: u8) -> Option<Category> {
        (id as usize).checked_sub(1).and_then(Category::from_index)
    }

    pub const fn name(self) -> &'static str {
        match self {
            Category::Bottle => "bottle",
            Category::Bowl => "bowl",
            Category::Camera => "camera",
            Category::Can => "can",
            Category::Laptop => "laptop",
            Category::Mug => "mug",
        }
    }

    pub fn from_name(name: &str) -> Option<Category> {
        Category::ALL.iter().copied().find(|c| c.name() == name)
    }

    /// Whether the object's appearance is unchanged by any rotation about its
    /// y axis: bottle, bowl and can always; a mug only when its handle is not
    /// visible (so its orientation about y cannot be told).
    pub const fn is_symmetric(self, handle_visible: bool) -> bool {
        match self {
            Category::Bottle | Category::Bowl | Category::Can => true,
            Category::Mug => !handle_visible,
            Category::Camera | Category::Laptop => false,
        }
    }
}

/// A category-level 6D pose with size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub category: Category,
    /// Canonical → camera rotation.
    pub rotation: Mat3,
    /// Centre of the tight box in the camera frame, metres.
    pub translation: Vec3,
    /// Extents of the tight box along canonical x, y, z, metres.
    pub size: Vec3,
}

impl Pose {
    /// Canonical-frame point → camera frame.
    pub fn to_camera(&self, p: Vec3) -> Vec3 {
        self.rotation * p + self.translation
    }

    /// Camera-frame point → canonical frame.
    pub fn to_canonical(&self, p: Vec3) -> Vec3 {
        self.rotation.transpose() * (p - self.translation)
    }

    /// The NOCS scale: the diagonal of the tight box, metres.
    pub fn scale(&self) -> f64 {
        self.size.norm()
    }

    /// The 8 corners of the tight box in the camera frame, in the order
    /// (±x, ±y, ±z) with x slowest: (+,+,+), (+,+,−), (+,−,+), …
    pub fn box_corners(&self) -> [Vec3; 8] {
        let h = self.size * 0.5;
        let mut out = [Vec3::ZERO; 8];
        for (i, c) in out.iter_mut().enumerate() {
            let sx = if i & 4 == 0 { 1.0 } else { -1.0 };
            let sy = if i & 2 == 0 { 1.0 } else { -1.0 };
            let sz = if i & 1 == 0 { 1.0 } else { -1.0 };
            *c = self.to_camera(Vec3::new(sx * h.x, sy * h.y, sz * h.z));
        }
        out
    }

    /// Object (canonical) frame to camera frame, the rotation and the
    /// translation (the size is not part of an isometry: [`Pose::size`]).
    pub fn isometry(&self) -> nalgebra::Isometry3<f64> {
        let rotation = nalgebra::Rotation3::from_matrix_unchecked(self.rotation.into());
        nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::from(nalgebra::Vector3::from(self.translation)),
            nalgebra::UnitQuaternion::from_rotation_matrix(&rotation),
        )
    }

    /// The pose of a `category` object placed by `isometry` (object to
    /// camera frame), its box's extents `size` in metres.
    pub fn from_isometry(
        category: Category,
        isometry: &nalgebra::Isometry3<f64>,
        size: nalgebra::Vector3<f64>,
    ) -> Pose {
        Pose {
            category,
            rotation: isometry.rotation.to_rotation_matrix().into_inner().into(),
            translation: isometry.translation.vector.into(),
            size: size.into(),
        }
    }

    /// The pose quantised for the wire (docs/PROTOCOL.md).
    pub fn to_message(&self, object_id: u16, confidence: f64, flags: u8) -> PoseMessage {
        let placement = Placement {
            rotation: self.rotation.m,
            translation_m: self.translation.to_array(),
            size_m: self.size.to_array(),
        };
        PoseMessage::quantise(
            object_id,
            self.category.index() as u8,
            flags,
            &placement,
            confidence,
        )
    }

    /// The pose a message describes; `None` for an unknown category or a
    /// zero quaternion.
    pub fn from_message(message: &PoseMessage) -> Option<Pose> {
        let category = Category::from_index(message.category as usize)?;
        let placement = message.placement()?;
        Some(Pose {
            category,
            rotation: Mat3::from_rows(placement.rotation),
            translation: Vec3::from_array(placement.translation_m),
            size: Vec3::from_array(placement.size_m),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_ids_round_trip() {
        for c in Category::ALL {
            assert_eq!(Category::from_name(c.name()), Some(c));
            assert_eq!(Category::from_nocs_class_id(c.nocs_class_id()), Some(c));
            assert_eq!(Category::from_index(c.index()), Some(c));
        }
        assert_eq!(Category::from_nocs_class_id(0), None);
        assert_eq!(Category::from_nocs_class_id(7), None);
        assert_eq!(Category::from_name("cup"), None);
    }

    #[test]
    fn symmetry_rules() {
        assert!(Category::Bottle.is_symmetric(true));
        assert!(Category::Bowl.is_symmetric(false));
        assert!(Category::Can.is_symmetric(true));
        assert!(Category::Mug.is_symmetric(false));
        assert!(!Category::Mug.is_symmetric(true));
        assert!(!Category::Camera.is_symmetric(false));
        assert!(!Category::Laptop.is_symmetric(false));
    }

    /// nalgebra's own quaternion of the rotation against the protocol's
    /// (Shepperd's method), and the isometry against `to_camera`.
    #[test]
    fn isometry_agrees_with_the_pose_and_the_protocol() {
        let pose = Pose {
            category: Category::Laptop,
            rotation: Mat3::rot_y(2.9) * Mat3::rot_x(-1.2) * Mat3::rot_z(0.4),
            translation: Vec3::new(0.3, -0.1, 1.2),
            size: Vec3::new(0.3, 0.2, 0.25),
        };
        let iso = pose.isometry();
        let p = Vec3::new(0.05, -0.02, 0.11);
        let q = iso.transform_point(&nalgebra::Point3::from(nalgebra::Vector3::from(p)));
        assert!((Vec3::new(q.x, q.y, q.z) - pose.to_camera(p)).norm() < 1e-12);
        let ours = istnet_protocol::quaternion_from_matrix(&pose.rotation.m);
        let theirs = iso.rotation.quaternion();
        let sign = if theirs.w < 0.0 { -1.0 } else { 1.0 };
        let theirs = [theirs.w, theirs.i, theirs.j, theirs.k].map(|v| sign * v);
        for (a, b) in ours.iter().zip(theirs) {
            assert!((a - b).abs() < 1e-12, "{ours:?} against {theirs:?}");
        }
        let back = Pose::from_isometry(pose.category, &iso, pose.size.into());
        assert!(back.rotation.angle_to(&pose.rotation) < 1e-9);
        assert_eq!(back.translation, pose.translation);
        assert_eq!(back.size, pose.size);
    }

    #[test]
    fn canonical_round_trip_and_corners() {
        let pose = Pose {
            category: Category::Mug,
            rotation: Mat3::rot_y(0.7) * Mat3::rot_x(-0.2),
            translation: Vec3::new(0.1, -0.05, 0.8),
            size: Vec3::new(0.12, 0.09, 0.08),
        };
        let p = Vec3::new(0.01, 0.02, -0.03);
        assert!((pose.to_canonical(pose.to_camera(p)) - p).norm() < 1e-12);
        let corners = pose.box_corners();
        let centre = corners.iter().fold(Vec3::ZERO, |a, &c| a + c) * 0.125;
        assert!((centre - pose.translation).norm() < 1e-12);
        let d = (corners[0] - corners[7]).norm();
        assert!((d - pose.scale()).abs() < 1e-12);
    }
}
