//! Ground truth that travels with a frame when it is known: the instance
//! mask, the NOCS coordinate map and one label per instance.
//!
//! The simulator produces it, recordings store it (docs/RECORDING.md), the
//! replay source hands it on (recorded-mask segmentation, evaluation).

use serde::{Deserialize, Serialize};

use crate::math::{round_clamped, Mat3, Vec3};
use crate::pose::{Category, Pose};

/// Mask value of pixels that belong to no instance.
pub const BACKGROUND: u8 = 255;

/// Everything known about one instance in one frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InstanceLabel {
    /// Value of this instance's pixels in the mask (1..=254).
    pub id: u8,
    /// The NOCS category; `None` for a distractor (NOCS class id 0).
    pub category: Option<Category>,
    /// Model name (`meta.txt`'s third column).
    pub model: String,
    /// Canonical → camera rotation, row-major.
    pub rotation: [[f64; 3]; 3],
    /// Tight box centre in the camera frame, metres.
    pub translation: [f64; 3],
    /// Tight box extents, metres.
    pub size: [f64; 3],
    /// NOCS scale: the tight box diagonal, metres.
    pub scale: f64,
    /// Visible 2D box `[x_min, y_min, x_max, y_max]`, inclusive pixels.
    pub bbox: [u32; 4],
    /// Number of mask pixels of this instance.
    pub visible_pixels: u32,
    /// For mugs: whether the handle is visible (decides symmetry).
    pub handle_visible: Option<bool>,
}

impl InstanceLabel {
    /// NOCS class id: 0 for a distractor, 1..=6 for the categories.
    pub fn class_id(&self) -> u8 {
        self.category.map_or(0, Category::nocs_class_id)
    }

    /// The ground-truth pose; `None` for a distractor.
    pub fn pose(&self) -> Option<Pose> {
        self.category.map(|category| Pose {
            category,
            rotation: Mat3::from_rows(self.rotation),
            translation: Vec3::from_array(self.translation),
            size: Vec3::from_array(self.size),
        })
    }

    /// Whether the evaluation treats this instance as symmetric about y.
    pub fn is_symmetric(&self) -> bool {
        self.category
            .is_some_and(|c| c.is_symmetric(self.handle_visible.unwrap_or(false)))
    }
}

#[cfg(test)]
impl InstanceLabel {
    /// A label with an identity pose one metre ahead, for unit tests.
    pub(crate) fn for_test(id: u8, category: Option<Category>, bbox: [u32; 4]) -> InstanceLabel {
        InstanceLabel {
            id,
            category,
            model: String::new(),
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0, 0.0, 1.0],
            size: [0.1; 3],
            scale: 0.17,
            bbox,
            visible_pixels: 1,
            handle_visible: None,
        }
    }
}

/// Per-frame ground truth. Empty buffers mean "unknown" (a camera source).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Annotation {
    /// Instance id per pixel, [`BACKGROUND`] where none.
    pub mask: Vec<u8>,
    /// NOCS map, RGB8 per pixel in the NOCS file convention
    /// (`R = x + ½`, `G = y + ½`, `B = ½ − z`, times 255), black elsewhere.
    pub coord: Vec<u8>,
    pub instances: Vec<InstanceLabel>,
}

impl Annotation {
    pub fn clear(&mut self) {
        self.mask.clear();
        self.coord.clear();
        self.instances.clear();
    }

    pub fn is_known(&self) -> bool {
        !self.mask.is_empty()
    }
}

/// Encodes a NOCS point (each coordinate in [−½, ½]) as coord-map RGB.
pub fn encode_nocs(p: Vec3) -> [u8; 3] {
    let q = |v: f64| round_clamped(v * 255.0, 255.0) as u8;
    [q(p.x + 0.5), q(p.y + 0.5), q(0.5 - p.z)]
}

/// Decodes coord-map RGB back into a NOCS point.
pub fn decode_nocs(rgb: [u8; 3]) -> Vec3 {
    let f = |v: u8| v as f64 / 255.0;
    Vec3::new(f(rgb[0]) - 0.5, f(rgb[1]) - 0.5, 0.5 - f(rgb[2]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nocs_encoding_follows_the_file_convention() {
        // +z maps to a small blue value (NOCS stores 1 − z).
        assert_eq!(encode_nocs(Vec3::new(0.5, -0.5, 0.5)), [255, 0, 0]);
        assert_eq!(encode_nocs(Vec3::new(-0.5, 0.5, -0.5)), [0, 255, 255]);
        let p = Vec3::new(0.1, -0.2, 0.3);
        assert!((decode_nocs(encode_nocs(p)) - p).norm() < 0.5 * 3f64.sqrt() / 255.0);
    }
}
