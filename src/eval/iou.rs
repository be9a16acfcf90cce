//! 3D IoU of a predicted and a ground-truth box, in the three definitions
//! [`IouMode`] names, with the published search over 20 rotations about the
//! prediction's y axis for objects symmetric about y.

use super::clip::{box_intersection_volume, Cuboid};
use super::BoxPose;
use crate::math::{Mat3, Vec3};

/// Number of rotations about y the symmetric search tries (published: 20).
pub const SYMMETRY_STEPS: usize = 20;

/// Which 3D IoU the evaluation uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IouMode {
    /// The published REAL275 computation: per corner the max and min over
    /// its x, y, z coordinates (the reduction runs over the wrong axis of the
    /// 3x8 corner array), then "intersection" and "union" as products of the
    /// 8 per-corner differences. Kept for comparability with every
    /// REAL275 paper's table.
    Legacy,
    /// The corrected computation: the axis-aligned (camera-frame) boxes of
    /// the 8 transformed corners, IoU of those two boxes.
    Aabb,
    /// The true IoU of the two oriented boxes (convex polyhedron
    /// intersection).
    Exact,
}

impl IouMode {
    pub const ALL: [IouMode; 3] = [IouMode::Legacy, IouMode::Aabb, IouMode::Exact];

    pub const fn name(self) -> &'static str {
        match self {
            IouMode::Legacy => "legacy",
            IouMode::Aabb => "aabb",
            IouMode::Exact => "exact",
        }
    }

    pub fn from_name(name: &str) -> Option<IouMode> {
        IouMode::ALL.into_iter().find(|m| m.name() == name)
    }

    /// One line saying what the mode computes, for reports.
    pub const fn description(self) -> &'static str {
        match self {
            IouMode::Legacy => "the published REAL275 computation, reduced over the wrong axis",
            IouMode::Aabb => "corrected: axis-aligned boxes of the transformed corners",
            IouMode::Exact => "exact intersection of the oriented boxes",
        }
    }
}

/// The IoU of `pred` and `gt`; when `symmetric`, the best over
/// [`SYMMETRY_STEPS`] rotations of the prediction about its own y axis
/// (`sRT · R_y(2πi/20)`, as published).
pub fn iou(mode: IouMode, pred: &BoxPose, gt: &BoxPose, symmetric: bool) -> f64 {
    if !symmetric {
        return iou_once(mode, pred, gt);
    }
    let mut best: f64 = 0.0;
    for i in 0..SYMMETRY_STEPS {
        let theta = 2.0 * core::f64::consts::PI * i as f64 / SYMMETRY_STEPS as f64;
        let rotated = BoxPose {
            linear: pred.linear * Mat3::rot_y(theta),
            ..*pred
        };
        // `max` as Python's: a NaN IoU never replaces the running best.
        let v = iou_once(mode, &rotated, gt);
        if v > best {
            best = v;
        }
    }
    best
}

fn iou_once(mode: IouMode, a: &BoxPose, b: &BoxPose) -> f64 {
    match mode {
        IouMode::Legacy => {
            let (amin, amax) = per_corner_extremes(&a.corners());
            let (bmin, bmax) = per_corner_extremes(&b.corners());
            overlap_ratio(&amin, &amax, &bmin, &bmax)
        }
        IouMode::Aabb => {
            let (amin, amax) = axis_extremes(&a.corners());
            let (bmin, bmax) = axis_extremes(&b.corners());
            overlap_ratio(&amin, &amax, &bmin, &bmax)
        }
        IouMode::Exact => {
            let (ca, cb) = (Cuboid::from_box(a), Cuboid::from_box(b));
            let inter = box_intersection_volume(&ca, &cb);
            inter / (ca.volume() + cb.volume() - inter)
        }
    }
}

/// Legacy reduction: for each corner, the min and max of its coordinates.
fn per_corner_extremes(c: &[Vec3; 8]) -> ([f64; 8], [f64; 8]) {
    let mut lo = [0.0; 8];
    let mut hi = [0.0; 8];
    for (k, p) in c.iter().enumerate() {
        lo[k] = p.x.min(p.y).min(p.z);
        hi[k] = p.x.max(p.y).max(p.z);
    }
    (lo, hi)
}

/// Corrected reduction: for each axis, the min and max over the corners.
fn axis_extremes(c: &[Vec3; 8]) -> ([f64; 3], [f64; 3]) {
    let mut lo = c[0].to_array();
    let mut hi = lo;
    for p in &c[1..] {
        for (a, v) in p.to_array().into_iter().enumerate() {
            lo[a] = lo[a].min(v);
            hi[a] = hi[a].max(v);
        }
    }
    (lo, hi)
}

/// The published overlap formula on "boxes" given by per-entry extremes:
/// intersection = Π(min(hi) − max(lo)) unless some factor is negative,
/// union = Π(hi₁ − lo₁) + Π(hi₂ − lo₂) − intersection; products left to right.
fn overlap_ratio<const N: usize>(
    alo: &[f64; N],
    ahi: &[f64; N],
    blo: &[f64; N],
    bhi: &[f64; N],
) -> f64 {
    let mut inter = 1.0;
    let mut any_negative = false;
    for k in 0..N {
        let d = ahi[k].min(bhi[k]) - alo[k].max(blo[k]);
        any_negative |= d < 0.0;
        inter *= d;
    }
    if any_negative {
        inter = 0.0;
    }
    let (mut va, mut vb) = (1.0, 1.0);
    for k in 0..N {
        va *= ahi[k] - alo[k];
        vb *= bhi[k] - blo[k];
    }
    inter / (va + vb - inter)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube(t: [f64; 3], size: [f64; 3], rotation: Mat3) -> BoxPose {
        BoxPose {
            linear: rotation,
            translation: Vec3::from_array(t),
            extent: Vec3::from_array(size),
        }
    }

    /// Two 0.2 m axis-aligned cubes at (0, 0, 1) and (0.1, 0, 1): half a
    /// side apart, true IoU 0.5 / 1.5 = 1/3.
    fn half_side_apart() -> (BoxPose, BoxPose) {
        (
            cube([0.0, 0.0, 1.0], [0.2; 3], Mat3::IDENTITY),
            cube([0.1, 0.0, 1.0], [0.2; 3], Mat3::IDENTITY),
        )
    }

    #[test]
    fn identical_boxes_have_iou_one_in_every_mode() {
        let b = cube(
            [0.1, -0.05, 0.7],
            [0.1, 0.2, 0.15],
            Mat3::rot_y(0.4) * Mat3::rot_x(0.3),
        );
        for mode in IouMode::ALL {
            for symmetric in [false, true] {
                let v = iou(mode, &b, &b, symmetric);
                assert!((v - 1.0).abs() < 1e-12, "{mode:?} {symmetric}: {v}");
            }
        }
    }

    #[test]
    fn half_side_shift_of_axis_aligned_cubes_is_one_third() {
        let (a, b) = half_side_apart();
        for mode in [IouMode::Aabb, IouMode::Exact] {
            let v = iou(mode, &a, &b, false);
            assert!((v - 1.0 / 3.0).abs() < 1e-12, "{mode:?}: {v}");
        }
    }

    #[test]
    fn legacy_reduces_each_corner_over_its_coordinates() {
        // Hand-derived (docs/EVALUATION.md). Corner k of the first cube is
        // (±0.1, ±0.1, 1 ± 0.1): per corner, max = its z (1.1 or 0.9) and
        // min = the smaller of its x and y. In the published corner order
        //  (+,+,+) (+,+,−) (−,+,+) (−,+,−) (+,−,+) (+,−,−) (−,−,+) (−,−,−)
        // first:  min 0.1 0.1 −0.1 −0.1 −0.1 −0.1 −0.1 −0.1, max 1.1 0.9 …
        // second: min 0.1 0.1  0.0  0.0 −0.1 −0.1 −0.1 −0.1, max the same.
        // Overlap per corner = max − the larger min: the second's own
        // extents, 1.0 0.8 1.1 0.9 1.2 1.0 1.2 1.0; the first's are
        // 1.0 0.8 1.2 1.0 1.2 1.0 1.2 1.0.
        let (a, b) = half_side_apart();
        let inter: f64 = [1.0, 0.8, 1.1, 0.9, 1.2, 1.0, 1.2, 1.0].iter().product();
        let va: f64 = [1.0, 0.8, 1.2, 1.0, 1.2, 1.0, 1.2, 1.0].iter().product();
        let expected = inter / (va + inter - inter);
        let v = iou(IouMode::Legacy, &a, &b, false);
        assert!((v - expected).abs() < 1e-12, "{v} vs {expected}");
        assert!((v - 0.825).abs() < 1e-12, "{v}");
    }

    #[test]
    fn disjoint_boxes_have_zero_iou() {
        let a = cube([0.0, 0.0, 1.0], [0.1; 3], Mat3::IDENTITY);
        let b = cube([0.5, 0.0, 1.0], [0.1; 3], Mat3::rot_z(0.3));
        assert_eq!(iou(IouMode::Aabb, &a, &b, false), 0.0);
        assert_eq!(iou(IouMode::Exact, &a, &b, false), 0.0);
        // The published computation does not see it: a small positive IoU.
        let v = iou(IouMode::Legacy, &a, &b, false);
        assert!(v > 0.0, "{v}");
    }

    #[test]
    fn symmetric_search_recovers_a_rotation_about_y() {
        // An elongated footprint turned by 3/20 of a turn about its y axis:
        // only the search (step 17 of 20 undoes it) gives IoU 1 back.
        let gt = cube([0.0, 0.1, 0.8], [0.08, 0.2, 0.12], Mat3::rot_x(0.2));
        let pred = BoxPose {
            linear: gt.linear * Mat3::rot_y(2.0 * core::f64::consts::PI * 3.0 / 20.0),
            ..gt
        };
        for mode in IouMode::ALL {
            let plain = iou(mode, &pred, &gt, false);
            let searched = iou(mode, &pred, &gt, true);
            assert!(plain < 0.9, "{mode:?} plain {plain}");
            assert!(
                (searched - 1.0).abs() < 1e-9,
                "{mode:?} searched {searched}"
            );
        }
    }

    #[test]
    fn mode_names_round_trip() {
        for m in IouMode::ALL {
            assert_eq!(IouMode::from_name(m.name()), Some(m));
        }
        assert_eq!(IouMode::from_name("iou"), None);
    }
}
