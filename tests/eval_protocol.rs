//! The evaluation protocol on hand-derived cases, and the exact IoU against
//! an independent Monte Carlo estimate.

use istnet_edge::eval::clip::{box_intersection_volume, Cuboid};
use istnet_edge::eval::iou::iou;
use istnet_edge::eval::{
    evaluate, pose_errors, BoxPose, Grids, GroundTruth, Image, IouMode, Prediction,
};
use istnet_edge::math::{Mat3, Vec3};
use istnet_edge::pose::Category;
use istnet_edge::sim::rng::Rng;

fn placed(rotation: Mat3, t: [f64; 3], size: [f64; 3]) -> BoxPose {
    BoxPose {
        linear: rotation,
        translation: Vec3::from_array(t),
        extent: Vec3::from_array(size),
    }
}

fn gt(category: Category, b: BoxPose, handle_visible: bool) -> GroundTruth {
    GroundTruth {
        category,
        placement: b,
        symmetric: category.is_symmetric(handle_visible),
    }
}

fn pred(category: Category, score: f64, b: BoxPose) -> Prediction {
    Prediction {
        category,
        score,
        placement: Some(b),
    }
}

fn image(id: &str, ground_truth: Vec<GroundTruth>, predictions: Vec<Prediction>) -> Image {
    Image {
        id: id.into(),
        ground_truth,
        predictions,
    }
}

const T: [f64; 3] = [0.05, -0.02, 0.8];
const SIZE: [f64; 3] = [0.12, 0.09, 0.1];

#[test]
fn symmetric_object_rotated_about_y_has_zero_rotation_error() {
    let g = placed(Mat3::rot_x(0.3), T, SIZE);
    let p = placed(Mat3::rot_x(0.3) * Mat3::rot_y(1.234), T, SIZE);
    let (theta, shift) = pose_errors(&p, &g, true);
    assert!(theta < 1e-6, "{theta}");
    assert_eq!(shift, 0.0);
    // Not symmetric: the full angle.
    let (theta, _) = pose_errors(&p, &g, false);
    assert!((theta - 1.234f64.to_degrees()).abs() < 1e-9, "{theta}");
}

#[test]
fn translation_error_is_in_centimetres() {
    let g = placed(Mat3::IDENTITY, T, SIZE);
    let p = placed(Mat3::IDENTITY, [T[0] + 0.03, T[1] - 0.04, T[2]], SIZE);
    let (_, shift) = pose_errors(&p, &g, false);
    assert!((shift - 5.0).abs() < 1e-9, "{shift}");
}

#[test]
fn mug_handle_visibility_decides_symmetry() {
    // A mug predicted turned 90° about y: with its handle visible that is a
    // 90° error (AP 0 at 10°); with the handle hidden it is no error at all.
    let g_box = placed(Mat3::IDENTITY, T, SIZE);
    let p_box = placed(Mat3::rot_y(std::f64::consts::FRAC_PI_2), T, SIZE);
    let grids = Grids::published();
    for (visible, expected) in [(true, 0.0), (false, 1.0)] {
        let images = [image(
            "m",
            vec![gt(Category::Mug, g_box, visible)],
            vec![pred(Category::Mug, 0.9, p_box)],
        )];
        let e = evaluate(&images, IouMode::Legacy, &grids);
        let mug = &e.classes[Category::Mug.index()];
        assert_eq!(
            e.pose_ap(&mug.curves, 10.0, 2.0),
            Some(expected),
            "handle visible: {visible}"
        );
    }
}

#[test]
fn wrong_class_prediction_matches_nothing() {
    let b = placed(Mat3::IDENTITY, T, SIZE);
    let images = [image(
        "w",
        vec![gt(Category::Camera, b, true)],
        vec![pred(Category::Laptop, 0.9, b)],
    )];
    let e = evaluate(&images, IouMode::Exact, &Grids::published());
    let camera = &e.classes[Category::Camera.index()];
    assert_eq!(e.iou_ap(&camera.curves, 0.25), Some(0.0));
    // The laptop has no ground truth: undefined, not zero, and left out of
    // the mean, which is then the camera's alone.
    let laptop = &e.classes[Category::Laptop.index()];
    assert_eq!(laptop.ground_truth, 0);
    assert_eq!(laptop.predictions, 1);
    assert_eq!(laptop.curves.iou, None);
    assert_eq!(e.iou_ap(&e.mean, 0.25), Some(0.0));
}

#[test]
fn image_without_predictions_halves_recall() {
    let b = placed(Mat3::rot_z(0.2), T, SIZE);
    let images = [
        image(
            "seen",
            vec![gt(Category::Laptop, b, true)],
            vec![pred(Category::Laptop, 0.5, b)],
        ),
        image("missed", vec![gt(Category::Laptop, b, true)], vec![]),
    ];
    let e = evaluate(&images, IouMode::Aabb, &Grids::published());
    let laptop = &e.classes[Category::Laptop.index()];
    assert_eq!(laptop.ground_truth, 2);
    assert_eq!(e.iou_ap(&laptop.curves, 0.5), Some(0.5));
    assert_eq!(e.pose_ap(&laptop.curves, 5.0, 2.0), Some(1.0));
    // Pose recall counts only ground truth matched at IoU 0.1 (as published).
    assert_eq!(laptop.pose_ground_truth, 1);
}

#[test]
fn greedy_matching_by_score_and_iou() {
    // Two 10 cm cans side by side (A at x = 0, B at x = 0.1); one prediction
    // straddles them with the higher score (x = 0.06: IoU 0.4/1.6 with A,
    // 0.6/1.4 with B), one sits exactly on A.
    let a = placed(Mat3::IDENTITY, [0.0, 0.0, 1.0], [0.1, 0.1, 0.1]);
    let b = placed(Mat3::IDENTITY, [0.1, 0.0, 1.0], [0.1, 0.1, 0.1]);
    let straddle = placed(Mat3::IDENTITY, [0.06, 0.0, 1.0], [0.1, 0.1, 0.1]);
    let images = [image(
        "g",
        vec![gt(Category::Can, a, true), gt(Category::Can, b, true)],
        vec![
            pred(Category::Can, 0.6, a),
            pred(Category::Can, 0.9, straddle),
        ],
    )];
    let e = evaluate(&images, IouMode::Exact, &Grids::published());
    let can = &e.classes[Category::Can.index()];
    // At 3D50 the straddle reaches neither (0.43 with B, its best, stops
    // the search): ranked FP, TP, precision ½ up to recall ½: AP ¼.
    assert_eq!(e.iou_ap(&can.curves, 0.5), Some(0.25));
    // At 3D25 the straddle takes B, the exact one A: both TP.
    assert_eq!(e.iou_ap(&can.curves, 0.25), Some(1.0));
    // At 3D40 the straddle takes B (0.43), then the exact one A.
    assert_eq!(e.iou_ap(&can.curves, 0.4), Some(1.0));
}

#[test]
fn non_finite_prediction_is_a_ranked_miss() {
    let b = placed(Mat3::IDENTITY, T, SIZE);
    let images = [image(
        "n",
        vec![gt(Category::Bowl, b, true)],
        vec![
            Prediction {
                category: Category::Bowl,
                score: 0.9,
                placement: None,
            },
            pred(Category::Bowl, 0.5, b),
        ],
    )];
    let e = evaluate(&images, IouMode::Legacy, &Grids::published());
    assert_eq!(e.non_finite_predictions, 1);
    let bowl = &e.classes[Category::Bowl.index()];
    // FP then TP: precision ½ at recall 1.
    assert_eq!(e.iou_ap(&bowl.curves, 0.5), Some(0.5));
}

fn random_rotation(rng: &mut Rng) -> Mat3 {
    Mat3::rot_z(rng.range(0.0, 6.3))
        * Mat3::rot_y(rng.range(0.0, 6.3))
        * Mat3::rot_x(rng.range(0.0, 6.3))
}

/// A box of 5 to 30 cm sides with `rotation`, centred within `spread` of
/// (0, 0, 1) m.
fn random_box(rng: &mut Rng, rotation: Mat3, spread: f64) -> BoxPose {
    let mut v = || rng.range(-spread, spread);
    let t = [v(), v(), 1.0 + v()];
    let size = [
        rng.range(0.05, 0.3),
        rng.range(0.05, 0.3),
        rng.range(0.05, 0.3),
    ];
    placed(rotation, t, size)
}

/// Fraction of points uniform in box `a` that fall inside box `b`, by
/// rejection on local coordinates.
fn monte_carlo_iou(a: &BoxPose, b: &BoxPose, rng: &mut Rng, samples: usize) -> f64 {
    let vol = |x: &BoxPose| x.extent.x * x.extent.y * x.extent.z;
    let mut inside = 0usize;
    for _ in 0..samples {
        let local = Vec3::new(
            rng.range(-0.5, 0.5) * a.extent.x,
            rng.range(-0.5, 0.5) * a.extent.y,
            rng.range(-0.5, 0.5) * a.extent.z,
        );
        let p = a.linear * local + a.translation;
        let q = b.linear.transpose() * (p - b.translation);
        if q.x.abs() <= 0.5 * b.extent.x
            && q.y.abs() <= 0.5 * b.extent.y
            && q.z.abs() <= 0.5 * b.extent.z
        {
            inside += 1;
        }
    }
    let inter = vol(a) * inside as f64 / samples as f64;
    inter / (vol(a) + vol(b) - inter)
}

#[test]
fn exact_iou_agrees_with_monte_carlo_within_one_percent() {
    let mut rng = Rng::new(2024);
    let mut checked = 0;
    while checked < 25 {
        let ra = random_rotation(&mut rng);
        let a = random_box(&mut rng, ra, 0.0);
        let rb = random_rotation(&mut rng);
        let b = random_box(&mut rng, rb, 0.06);
        let exact = iou(IouMode::Exact, &a, &b, false);
        // Below 0.15 the Monte Carlo estimate itself is too noisy for 1 %.
        if exact < 0.15 {
            continue;
        }
        // 2 M samples: the estimate's relative standard error is under
        // 0.25 %, so 1 % is a 4-sigma bound.
        let mc = monte_carlo_iou(&a, &b, &mut rng, 2_000_000);
        assert!(
            (exact - mc).abs() <= 0.01 * mc,
            "pair {checked}: exact {exact:.5}, Monte Carlo {mc:.5}"
        );
        // And the intersection is symmetric in its arguments.
        let (ca, cb) = (Cuboid::from_box(&a), Cuboid::from_box(&b));
        let (ab, ba) = (
            box_intersection_volume(&ca, &cb),
            box_intersection_volume(&cb, &ca),
        );
        assert!((ab - ba).abs() <= 1e-12 * ab.max(1e-9), "{ab} vs {ba}");
        checked += 1;
    }
}

#[test]
fn exact_equals_aabb_for_axis_aligned_boxes() {
    let mut rng = Rng::new(99);
    for _ in 0..200 {
        let a = random_box(&mut rng, Mat3::IDENTITY, 0.1);
        // Quarter turns keep a box axis-aligned.
        let quarter = Mat3::rot_y(std::f64::consts::FRAC_PI_2 * (rng.range(0.0, 4.0).floor()));
        let b = random_box(&mut rng, quarter, 0.1);
        let (e, x) = (
            iou(IouMode::Exact, &a, &b, false),
            iou(IouMode::Aabb, &a, &b, false),
        );
        assert!((e - x).abs() < 1e-9, "exact {e} vs aabb {x}");
    }
}
